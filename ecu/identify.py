"""Blind identification: a drivetrain model from one start window, with no nominal model.  Pure
numerics, no I/O.

An engineer with a vehicle log has the speeds, the motor torque and perhaps a fuel flag, but no
design data.  `identify(window)` builds the first model from the start itself:

1. the gear ratio from the speeds: the ratio of the angles the two shafts turned while fired
   (the chain's twist changes by a fraction of a radian against hundreds of radians turned);
2. J_ISG, α = Keq/i, β = Keq/i² from the ISG-side equation over every unfired sample that turns
   (ecu.learning.fit_isg_side with a linear chain and one offset: wide priors, no thresholds);
3. then the regular learning (ecu.analysis.learn) from that model: loaded rows, the chain's
   damping fitted, J_ICE from the engine equation.

What one start cannot tell, the model assumes and says so (`Identified.assumptions`): the chain
is linear (no backlash, no damper stages: the linear fallback; a lash or a stage change shows in
the learning only as a change of offset between row blocks), the damper's and the ISG's damping
are not known apart from what the learning's chain-damping regressor takes up.

`reestimate(window, model)` runs the ESKF over the window's samples again on the identified
model: the first start's torque estimate ran on a placeholder, so its scalogram is not the
drivetrain's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .eskf import Eskf, EskfTuning
from .kernels import support_rows
from .learning import fit_isg_side, lstsq
from .model import DrivetrainModel, ModelError

# the linear fallback: no backlash, no damper stages (K1 = K2, no stage limit), no known damping
LINEAR = dict(backlash_angle=0.0, damper_limit_angle=0.0, damper_damping=0.0, isg_damping=0.0, chain="linear")
ASSUMED = ("chain linear: no gear backlash, one damper stage (the linear fallback)",
           "damper and ISG damping not known: the chain's damping fitted with the learning")


@dataclass(frozen=True)
class Identified:
    """A first model of the drivetrain (None where it could not be identified) and why."""
    model: DrivetrainModel | None
    reason: str | None = None
    assumptions: tuple[str, ...] = ASSUMED
    gear_ratio_from_speeds: float = math.nan
    details: dict = field(default_factory=dict)


MAX_TWIST_RAD = 1.0   # no chain twists by more than this (a start's is ~0.1-0.6 rad)


def gear_ratio_from_speeds(engine_speed, isg_speed, fired, lost=None, ts: float = 1.0):
    """(i, reason): i = Σω_ISG / Σω_ICE over the fired samples both measured (rad/s), and why it
    is not a gear ratio (None if it is).  The two shafts' angles differ only by the chain's twist,
    so the ratio of the angles each half of the samples turned may differ by at most
    MAX_TWIST_RAD over the smaller angle; a speed of another shaft (a wheel), a sign or a unit
    error breaks that."""
    me, mi = np.asarray(engine_speed, float), np.asarray(isg_speed, float)
    use = np.asarray(fired, bool) & np.isfinite(me) & np.isfinite(mi) & (me > 0)
    if lost is not None:
        use &= ~np.asarray(lost, bool)
    if use.sum() < 10 or not me[use].sum() > 0:
        return math.nan, "the engine never turned fired with both speeds measured"
    ratio = float(mi[use].sum() / me[use].sum())
    idx = np.flatnonzero(use)
    halves = np.array_split(idx, 2)
    turned = [float(me[h].sum() * ts) for h in halves]
    ratios = [float(mi[h].sum() / me[h].sum()) for h in halves]
    bound = MAX_TWIST_RAD * max(abs(ratio), 1e-9) / max(min(turned), 1e-9) * 2
    if not ratio > 0 or abs(ratios[0] - ratios[1]) > bound:
        return ratio, (f"the speed ratio is not constant: motor/engine {ratios[0]:.4g} then {ratios[1]:.4g} "
                       f"while fired (a gear allows {bound / max(abs(ratio), 1e-9):.2%}): is motor_speed "
                       "the motor's and engine_speed the crank's, in the right unit?")
    return ratio, None


# the gear's flank is known where the shaft torque exceeds this share of the window's largest:
# near zero torque the teeth may float in the backlash gap, the angles then differ by up to 2·θg
FLANK_LOAD_SHARE = 0.1


def kinematic_ratio(m_e, m_i, u, fired, lost, ts: float, inertia_isg: float, gear_ratio: float,
                    backlash: bool = True):
    """(i, σ_i): the gear ratio from the angles the two shafts turned while fired, or (None, None)
    where the speeds do not give one (ecu.identify.gear_ratio_from_speeds: a ratio that is not
    constant; fewer than 20 usable samples).

    The angles differ by the chain's twist, a_I = i·(a_E − θ) + c, and a fired window of ~0.6 s
    starts under the crank's load: its twist changes by ~0.1 rad over ~50 rad turned (0.2-0.4 %
    of i on the foreign simulator's starts).  The twist is the shaft torque over Keq plus the
    backlash flank's offset, and the shaft torque is T_shf = i·(J_ISG·ω̇_ISG − T_ISG), so a_I is
    regressed on a_E, T_ISG, ω̇_ISG and one offset per flank (the twist's coefficients free: the
    model's J_ISG and i only say which flank is loaded); with `backlash` only over the samples
    whose |T_shf| is above FLANK_LOAD_SHARE of the window's largest.  i is a_E's coefficient, σ_i
    its standard error."""
    _, why = gear_ratio_from_speeds(m_e, m_i, fired, lost, ts)
    lost = np.asarray(lost, bool)
    dm_i = np.r_[0.0, (m_i[2:] - m_i[:-2]) / (2 * ts), 0.0]
    shaft = gear_ratio * (inertia_isg * dm_i - u)
    shaft = np.convolve(shaft, np.ones(3) / 3, mode="same")      # the flank, not the rattle
    ok = np.asarray(fired, bool) & ~lost & (np.asarray(m_e) > 0)
    ok[0] = ok[-1] = False                  # ω̇ needs both neighbours
    ok[1:-1] &= ~lost[:-2] & ~lost[2:]
    peak = float(np.max(np.abs(shaft[1:-1]))) if len(shaft) > 2 else 0.0
    if backlash:
        ok &= np.abs(shaft) > FLANK_LOAD_SHARE * peak
    if why is not None or ok.sum() < 20:
        return None, None
    a_e, a_i = np.cumsum(m_e) * ts, np.cumsum(m_i) * ts
    flanks = [f for f in (shaft > 0, shaft < 0) if f[ok].any()]
    x = np.column_stack([a_e, u, dm_i] + [f.astype(float) for f in flanks])[ok]
    g, cov, _ = lstsq(x, a_i[ok])
    if not (np.isfinite(g[0]) and g[0] > 0 and np.isfinite(cov[0, 0])):
        return None, None
    return float(g[0]), float(math.sqrt(max(cov[0, 0], 0.0)))


def identify(window, rest_speed: float = 3.0) -> Identified:
    """First model from a start window (ecu.analysis.Window).  rest_speed (rad/s): samples of an
    engine turning slower than this carry no information on the chain (noise, rocking)."""
    m_e, m_i, u = (np.asarray(v, float) for v in (window.engine_speed, window.isg_speed, window.isg_torque))
    lost_e, lost_i = window.lost()
    fired = np.asarray(window.fired, bool)
    i0, why = gear_ratio_from_speeds(m_e, m_i, fired, lost_e | lost_i, window.ts)
    if why is not None:
        return Identified(None, f"the gear ratio cannot be identified: {why}", gear_ratio_from_speeds=i0)
    turning = ~fired & (m_e > rest_speed) & ~lost_e & ~lost_i
    rows = support_rows(turning)
    if rows.sum() < 12:
        return Identified(None, f"too few unfired samples with the engine turning ({int(rows.sum())}) to "
                                "identify the chain", gear_ratio_from_speeds=i0)
    (th, _, _), _ = fit_isg_side(window.ts, m_e, m_i, u, rows, chain_damping_ratio=i0)
    j_isg, alpha, beta = th[0], th[1], th[2]
    if not (j_isg > 0 and alpha > 0 and beta > 0):
        return Identified(None, "the ISG-side equation gives no positive inertia and stiffness (J_ISG "
                                f"{j_isg:.3g}, α {alpha:.3g}, β {beta:.3g}): the mapping or the units may "
                                "be wrong", gear_ratio_from_speeds=i0)
    keq = alpha * alpha / beta
    # J_ICE: a first guess only (the learning's engine equation replaces it): the inertia that
    # gives the model the mode the ISG side implies if both sides shared the chain equally
    j_ice = i0 * i0 * j_isg
    try:
        model = DrivetrainModel(keq=keq, gear_ratio=alpha / beta, inertia_isg=j_isg, inertia_ice=j_ice,
                                damper_stiffness_stage1=keq, damper_stiffness_stage2=keq, **LINEAR)
    except ModelError as exc:
        return Identified(None, f"no plausible first model: {exc}", gear_ratio_from_speeds=i0)
    return Identified(model, None, gear_ratio_from_speeds=i0,
                      details={"first_pass": {"keq": keq, "gear_ratio": alpha / beta, "inertia_isg": j_isg}})


def placeholder() -> DrivetrainModel:
    """The model a blind ECU starts with (the ESKF needs one; its estimate is marked invalid and
    not used until a start identified the drivetrain): the default values on the linear chain."""
    m = DrivetrainModel()
    return replace(m, damper_stiffness_stage1=m.keq, damper_stiffness_stage2=m.keq, **LINEAR)


def with_learned(model: DrivetrainModel, learned: dict) -> DrivetrainModel:
    """The identified model with the learning's values; a linear chain keeps K1 = K2 = Keq."""
    m = model.with_learned(**learned)
    if model.chain == "linear":
        m = replace(m, damper_stiffness_stage1=m.keq, damper_stiffness_stage2=m.keq)
    return m


def reestimate(window, model: DrivetrainModel, tuning: EskfTuning = EskfTuning()):
    """The window with its torque estimate (damper_torque, spring_torque, valid) run again by an
    ESKF on `model` over the window's own samples (lost samples as lost)."""
    eskf = Eskf(model, tuning)
    eskf.warm(window.ts)
    lost_e, lost_i = window.lost()
    m_e, m_i, u = (np.asarray(v, float) for v in (window.engine_speed, window.isg_speed, window.isg_torque))
    eskf.reset(float(m_e[0]), float(m_i[0]))
    damper, spring, valid = (np.empty(len(m_e)) for _ in range(3))
    for k in range(len(m_e)):
        if k:
            eskf.step(window.ts, float(u[k]), math.nan if lost_e[k] else float(m_e[k]),
                      math.nan if lost_i[k] else float(m_i[k]))
        damper[k], spring[k], valid[k] = eskf.damper_torque, eskf.spring_torque, eskf.valid
    return replace(window, damper_torque=damper, spring_torque=spring, valid=valid.astype(bool))
