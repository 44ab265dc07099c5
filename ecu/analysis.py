"""Post-start analysis of one start window: resonance (CWT), learning, natural frequency.

Pure numerics: `analyse(window, model, config)` → `StartAnalysis`.  Shared by the live ECU
and tools.analyze.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from . import cwt
from .identify import kinematic_ratio
from .kernels import support_rows
from .learning import (LearningBounds, LearningResult, fit_chain_damping, fit_engine_side, fit_isg_side,
                       shift_means, two_dof_mode)
from .model import DrivetrainModel


@dataclass(frozen=True)
class AnalysisConfig:
    voices_per_octave: int = 15
    f_min_hz: float = 5.0
    f_max_hz: float = 30.0            # drivetrain modes lie in 5…25 Hz; capped at 0.74 × Nyquist too
    learn_interval_s: float = 0.01     # faster inputs are block-averaged to this (exact for means)
    # the CWT's input is decimated (zero-phase FIR low-pass, decimate_fir) by the largest
    # integer q with fs/q >= this: the search band ends at f_max_hz (30 Hz), 200 Hz samples it 6.7x
    # over, and the report validates the CWT at 50-200 Hz; above it the transform's cost grows as
    # N log N with nothing in the band (1 kHz input: CWT 4.2 of the analysis's 6 ms in-process,
    # 18 ms live).  None: the samples as they come.
    cwt_max_rate_hz: float | None = 200.0
    # ISG rows: the teeth loaded on the driving flank, the ISG-side chain torque above this in
    # all three samples of a row.  The chain law over the rows is the continuous two-stage one
    # (ecu.learning, module doc), so rows near and across the stage boundary need no band around
    # it: the version with one intercept per stage and the boundary band ±5 % left out kept
    # 14-37 rows on the stiff dampers (18-22 Hz) where it keeps ~50.  15 drivetrains, mean/max
    # (clean; 8 noise seeds): band version (40 N·m) Keq 0.56/1.37, J_ISG 0.69/1.59, natural
    # frequency 0.27/0.85 % (13 of 15 learned; noisy J_ISG 2.11, Keq 3.12, natural frequency
    # 1.45/10.1 %); continuous, 40 N·m: Keq 0.84/1.80 %, all 15 (noisy J_ISG 1.57, Keq 1.75,
    # natural frequency 0.82/2.89 %, 120 of 120); 25 N·m Keq 1.07 % (the rows by the lash pull
    # Keq down); 60: 0.62; 80: Keq 0.48/1.36, J_ISG 0.43/0.86, natural frequency 0.35/0.92 %
    # (noisy J_ISG 1.56, Keq 1.79, natural frequency 0.85/3.36 %); 100: J_ISG noisy 1.66 %.
    # Without backlash in the design data (backlash_angle 0, the piecewise chain) there is no flank
    # and the threshold does not apply: every unfired row enters, both damper stages either way
    # round (learn()).  foreign-sim, informed, 28 starts (only the 8 lash-free drivetrains'
    # change): mean |error| natural frequency 1.20 -> 0.92 %, Keq 2.19 -> 2.10,
    # J_ISG 4.17 -> 3.82, J_ICE 3.89 -> 3.16 (the 20 Hz one's natural frequency 4.82 -> 0.03 %).
    # The blind model's linear chain only assumes no lash (identify.py): it keeps the threshold.
    loaded_min_nm: float = 80.0
    fit_damping: bool = False
    # the damper's viscous torque C·θ̇ (design datum DrivetrainModel.damper_damping) as a known
    # term of the ISG-side regression: J_ISG·ω̇_ISG = T_ISG + (T_el(θ) + C·θ̇)/i.  Left out, the
    # ±27 N·m it carries at the default start's peak twist rate is model error that the blocks'
    # intercepts absorb unevenly.  15 drivetrains, mean |error| clean Keq 0.67 → 0.53 %, J_ISG
    # 1.00 → 0.62 %; 20 noise seeds each: Keq 3.07 → 2.89 %, J_ISG 2.55 → 2.44 %, J_ICE 4.24 →
    # 4.06 %; default plant with 10 % of the input frames lost (8 seeds × 2 starts) Keq 4.5 → 1.6 %,
    # J_ISG 4.2 → 1.3 %.  It moves i by −0.004 % on the default plant (the sweep's i error was
    # 0.004-0.005 % either way, mostly the ISG's drag: known_isg_damping below).
    known_damper_damping: bool = True
    # the ISG's drag δ·ω_ISG (design datum DrivetrainModel.isg_damping) likewise, on the other
    # side of the equation: 15 drivetrains (ESKF q_T,ISG = 50), clean Keq 0.53 → 0.44 %, i 0.005
    # → 0.002 %, J_ICE 0.61 → 0.48 %, J_ISG 0.64 → 0.70 %; 20 noise seeds each: Keq 2.90 → 2.98 %,
    # J_ISG 2.41 → 2.47 % (their bias under noise, −1.0 %, grows to −1.3 %), the second start's
    # RMSE 1.88 → 1.85 % of the peak.
    known_isg_damping: bool = True
    engine_rows_rpm: tuple[float, float] = (30.0, 1000.0)
    compression_orders: tuple[int, ...] = (2, 4, 6)
    max_fn_vs_peak: float = 0.4        # |f_n − f_peak|/f_peak above this: inconsistent, reject
                                       # (transient peaks sit up to 25 % off f_n: 9.75 Hz mode, 7.3 Hz peak)
    max_model_vs_learned: float = 0.25  # the ESKF's model's mode this far off the identified one:
                                        # the start's torque estimate is not used for its resonance
    detrend: str = "highpass"          # quasi-static torque out before the CWT (see ecu.cwt)
    excitation_order: float | None = None   # search only near this engine order (None: global max)
    main_order: float = 2.0            # the engine's main excitation order (4-cyl, 4-stroke)
    bounds: LearningBounds = field(default_factory=LearningBounds)
    # the chain's damping beyond the damper's own known part (the shafts' own damping, not design
    # data) as one twist-rate regressor of the ISG fit (learning.fit_isg_side,
    # chain_damping_ratio).  The foreign simulator's shafts carry 0.2-0.35 N·m·s/rad on the chain
    # twist against the damper's own 0.01-0.6; with the known part alone (C·share²) the learned
    # Keq was 3.83 % off on average (max 14.2), with the rest fitted 3.48 (8.8); 28 starts, informed
    joint_chain_damping: bool = True
    # s: the largest timing error between the engine and the ISG speeds that the learning looks
    # for (0: the two are sampled at the same instants, as our contract's frames are)
    max_timing_s: float = 0.0
    timing_prior_s: float = 0.0       # σ of the timestamps' timing, s (the senders' latency spread)
    # i from the speeds (the angles both shafts turned while fired, kinematic_ratio), held in the
    # ISG fit, instead of i = α/β from the dynamics.  For two senders (tools.replay sets it): their
    # relative timing biases α/β, on the foreign simulator's 28 starts i was 0.17 % off on average
    # (max 0.66), the speeds' ratio 0.03 % (max 0.14).  Not for one sender: on our plant α/β is
    # 0.002 % off, while the fired window's twist crosses the damper's kink and the backlash and
    # its short loaded stretch gives i 0.09 % off (15 drivetrains: Keq 0.48 -> 1.42 %)
    kinematic_gear_ratio: bool = False


@dataclass(frozen=True)
class Window:
    """Uniformly sampled start window (ts s); `filled` marks interpolated (lost) samples."""
    ts: float
    t: np.ndarray
    engine_speed: np.ndarray      # rad/s, interval means
    isg_speed: np.ndarray         # rad/s
    isg_torque: np.ndarray        # N·m
    damper_torque: np.ndarray     # N·m, ESKF estimate
    fired: np.ndarray             # bool: fuel injection on / engine fired
    filled: np.ndarray            # bool
    valid: np.ndarray | None = None   # bool: the ESKF estimate was trustworthy (not saturated)
    filled_engine: np.ndarray | None = None   # bool: the engine speed is an estimate (None: = filled)
    filled_isg: np.ndarray | None = None      # bool: the ISG speed and torque are estimates
    # N·m, the elastic part T(θ̂) of the estimate (None: damper_torque), searched for the
    # resonance: the viscous part C·θ̇ carries the speed sensors' noise, differentiated (15
    # drivetrains × 20 noise seeds: resonance error mean 0.68 %, max 62 % with it, 0.22 / 13 % without)
    spring_torque: np.ndarray | None = None

    def lost(self) -> tuple[np.ndarray, np.ndarray]:
        """(engine channel lost, ISG channel lost) per sample."""
        f = np.asarray(self.filled, bool)
        return (f if self.filled_engine is None else np.asarray(self.filled_engine, bool),
                f if self.filled_isg is None else np.asarray(self.filled_isg, bool))


@dataclass(frozen=True)
class StartAnalysis:
    resonance: cwt.Resonance
    learning: LearningResult
    natural_frequency_hz: float
    damping_ratio: float
    reasons: tuple[str, ...]
    analysis_time_s: float
    inertia_ice_from_peak: float      # the paper's route (corrected eq. 25 with the CWT peak)

    @property
    def resonance_found(self) -> bool:
        return self.resonance.reason is None and math.isfinite(self.resonance.frequency_hz)


def _block_mean(x: np.ndarray, d: int) -> np.ndarray:
    n = len(x) // d * d
    return x[:n].reshape(-1, d).mean(axis=1)


def _block_any(x: np.ndarray, d: int) -> np.ndarray:
    n = len(x) // d * d
    return x[:n].reshape(-1, d).any(axis=1)


REST_DAMPING_T = 2.0         # |t| of the chain's fitted rest damping below which it is dropped
# the chain's compliance outside the damper (1 − Keq/K2, design data) above which the other shafts'
# damping is looked for: an element with a share s of the compliance damps the chain by C·s², so
# below 0.1 its damping is < 1 % of its own C.  Our plant: 0.009 (the damper is the chain); the
# foreign simulator's drivetrains: 0.23-0.91.  Looked for on our plant anyway, the fit took its 15
# drivetrains' clean Keq error 0.48 -> 0.50 % and the noisy natural frequency max 3.68 -> 3.85 %
REST_COMPLIANCE = 0.1
MAX_CORRECTION_SIGMA = 0.5   # rad/s: about the ESKF fill's own error for a lost engine speed (0.6)


def learn(window: Window, model: DrivetrainModel, config: AnalysisConfig) -> LearningResult:
    bounds = config.bounds
    d = max(1, round(config.learn_interval_s / window.ts))
    ts = window.ts * d
    m_e, m_i, u = (_block_mean(v, d) for v in (window.engine_speed, window.isg_speed, window.isg_torque))
    fired = _block_any(window.fired, d)
    lost_e, lost_i = (_block_any(v, d) for v in window.lost())
    unfired = ~fired
    # Lost samples keep their rows: the errors of their estimates are unknowns of the regressions
    # (ecu.lost_samples, learning.fit_engine_side).  has_both: rows with every value measured
    # (the chain-damping fit, and the count of J_ICE's data).
    has_both = ~lost_i[1:-1] & ~lost_i[2:] & ~lost_e[1:-1] & ~lost_e[2:]
    t_b = model.damper_stiffness_stage1 * model.damper_limit_angle
    # Rows on the driving flank in either damper stage, chosen from the shaft torque the ISG
    # side implies, T_shf = i·(J_ISG·ω̇_ISG − T_ISG) — not from the ESKF, which is only as good as
    # its (possibly 20 % wrong) model.  Each sample instant's stage (its elastic torque against
    # K1·θd) sets its weight ρ = Keq₁/Keq₂ or 1 and its share of the kink torque (fit_isg_side),
    # so a crank that stays in stage 1 (a stiff damper) or straddles both identifies the stage-2
    # Keq.  Pass 1 uses the nominal J_ISG, i, Keq; later passes the estimates, until the rows and
    # stages settle.
    dm_i = np.gradient(m_i, ts)
    j_isg, ratio, keq_est = model.inertia_isg, model.gear_ratio, model.keq
    ratio_fixed = ratio_sigma = None
    if config.kinematic_gear_ratio:
        ratio_fixed, ratio_sigma = kinematic_ratio(m_e, m_i, u, fired, lost_e | lost_i, ts,
                                                    model.inertia_isg, model.gear_ratio,
                                                    backlash=model.backlash_angle > 0)
        ratio = ratio_fixed if ratio_fixed is not None else ratio
    c_design = model.damper_damping if config.known_damper_damping else 0.0
    d_known = model.isg_damping if config.known_isg_damping else 0.0
    # the damper's C on the chain's twist rate, per sample: C·(Keq_s/K_s)² by its stage
    # (DrivetrainModel.chain_damping); pass 1 takes stage 2 and the nominal Keq
    c_sample = np.full(len(m_i), model.chain_damping(True) if config.known_damper_damping else 0.0)
    # the rest of the chain's damping (the shafts' own, not design data) is a regressor of the ISG
    # fit where the damper is not the whole chain (REST_COMPLIANCE) or its damping is not known
    # (blind), kept where the data show it (|t| ≥ 2, tested once the rows settle)
    fit_rest = config.joint_chain_damping and (
        c_design == 0.0 or 1.0 - min(1.0, model.keq / model.damper_stiffness_stage2) > REST_COMPLIANCE)

    def fit_isg(engine_speed, ratio, rows, chain, lost_sigma=None, stats=None, timing=False):
        """The ISG-side fit on T_ISG + C·θ̇/i − δ·ω_ISG (θ̇ = ω_ICE − ω_ISG/i with this pass's i,
        known to ~0.01 % after pass 1): (u_fit, (θ, σ, condition), rows used, rejection or None);
        `stats` and `timing` as fit_isg_side's stats and engine_timing."""
        u_fit = u + (c_sample / ratio) * (engine_speed - m_i / ratio) - d_known * m_i
        (th, std, cond), n_isg = fit_isg_side(ts, engine_speed, m_i, u_fit, rows & (has_both if config.fit_damping else True),
                                              damping=config.fit_damping, sample_weight=chain[0],
                                              sample_torque=chain[1],
                                              lost=lost_e, lost_isg=lost_i, lost_sigma=lost_sigma,
                                              chain_damping_ratio=ratio if fit_rest else None,
                                              stats=stats, engine_timing=timing, gear_ratio=ratio_fixed)
        if ratio_fixed is not None:
            std["gear_ratio"] = ratio_sigma
        rejected = None
        if not (th[1] > 0 and th[2] > 0 and th[0] > 0):
            rejected = LearningResult(False, "non-positive ISG-side estimate (J_ISG %.3g, α %.3g, β %.3g)"
                                      % (th[0], th[1], th[2]), condition=cond, rows_isg=n_isg)
        return u_fit, (th, std, cond), n_isg, rejected

    th = std = cond = None
    previous = None
    no_flank = model.backlash_angle == 0.0 and model.chain == "piecewise"
    for _ in range(6):
        shaft = ratio * (j_isg * dm_i - u)
        sign = -1.0 if np.sum(shaft[unfired]) < 0 else 1.0        # driving flank while cranking
        load = sign * shaft
        k1, k2 = model.damper_stiffness_stage1, model.damper_stiffness_stage2
        rho = 1.0 / (keq_est * (1.0 / keq_est - 1.0 / k2 + 1.0 / k1))   # Keq₁/Keq₂
        # the stage at each sample instant, from the chain's elastic torque (the load less C·θ̇)
        elastic = load - sign * c_sample * (m_e - m_i / ratio)
        elastic_mid = np.r_[0.5 * (elastic[:-1] + elastic[1:]), elastic[-1]]
        stage2 = np.abs(elastic_mid) > t_b
        share2, share1 = min(1.0, keq_est / k2) ** 2, min(1.0, rho * keq_est / k1) ** 2
        c_sample = c_design * np.where(stage2, share2, share1)
        chain = (np.where(stage2, 1.0, rho),
                 sign * np.where(stage2, np.sign(elastic_mid) * t_b * (1.0 - 1.0 / rho), 0.0) / ratio)
        # no backlash in the design data: no flank to stay on, the chain law holds through zero
        # torque (each stage by |T_el| against K1·θd, the kink with T_el's sign), so every unfired
        # row enters (the note at AnalysisConfig.loaded_min_nm)
        rows_isg = support_rows(unfired if no_flank else unfired & (load > config.loaded_min_nm))
        if previous is not None and np.array_equal(rows_isg, previous[0]) and np.array_equal(stage2, previous[1]):
            break
        previous = rows_isg, stage2
        if rows_isg.sum() < bounds.min_rows:
            return LearningResult(False, f"too few unfired samples while cranking ({int(rows_isg.sum())} rows)"
                                  if no_flank else f"too few loaded samples while cranking ({int(rows_isg.sum())} "
                                                   f"rows above {config.loaded_min_nm:g} N·m)")
        u_fit, (th, std, cond), n_isg, rejected = fit_isg(m_e, ratio, rows_isg, chain)
        if rejected is not None:
            return rejected
        j_isg, alpha, beta = th[0], th[1], th[2]
        ratio, keq_est = alpha / beta, alpha * alpha / beta
    if fit_rest:
        stats = {}
        fit_isg(m_e, ratio, rows_isg, chain, stats=stats)
        if not abs(stats.get("rest_damping_t", 0.0)) >= REST_DAMPING_T:
            fit_rest = False
            u_fit, (th, std, cond), n_isg, rejected = fit_isg(m_e, ratio, rows_isg, chain)
            if rejected is not None:
                return rejected
            j_isg, ratio = th[0], th[1] / th[2]
    if config.max_timing_s > 0:
        # two senders: the engine speed's timing against the ISG's, fitted (learning.fit_isg_side,
        # engine_timing), with the timestamps' own say (0) and its σ (the senders' latency spread)
        # as the prior; the speeds are then moved by it (shift_means) for everything after
        stats = {}
        fit_isg(m_e, ratio, rows_isg, chain, stats=stats, timing=True)
        tau, sigma = stats.get("timing_s", math.nan), stats.get("timing_sigma_s", math.inf)
        prior = config.timing_prior_s
        if math.isfinite(tau) and math.isfinite(sigma) and abs(tau) <= config.max_timing_s:
            tau *= prior ** 2 / (prior ** 2 + sigma ** 2)
            sigma_post = prior * sigma / math.hypot(prior, sigma)
            # the parameters' σ carry the timing's: refits at τ ± σ (0.3 ms moved Keq by 12 % on
            # our plant's log, so a timing the data pin down badly must not look certain)
            spread = []
            for t_k in (tau - sigma_post, tau + sigma_post):
                _, (th_k, _, _), _, rej = fit_isg(shift_means(m_e, t_k / ts), ratio, rows_isg, chain)
                spread.append(None if rej is not None else th_k)
            m_e = shift_means(m_e, tau / ts)
            u_fit, (th, std, cond), n_isg, rejected = fit_isg(m_e, ratio, rows_isg, chain)
            if rejected is not None:
                return rejected
            j_isg, ratio = th[0], th[1] / th[2]
            if all(x is not None for x in spread):
                lo_t, hi_t = spread
                half = {"inertia_isg": (hi_t[0] - lo_t[0]) / 2, "gear_ratio": (hi_t[1] / hi_t[2] - lo_t[1] / lo_t[2]) / 2,
                        "keq": (hi_t[1] ** 2 / hi_t[2] - lo_t[1] ** 2 / lo_t[2]) / 2}
                std = {k: math.hypot(v, half[k]) if k in half else v for k, v in std.items()}
            else:
                std = {k: math.inf for k in std}
    lo, hi = config.engine_rows_rpm
    rpm = m_e * 60 / (2 * math.pi)
    # unfired rows; the compression harmonics are functions of the (known) crank angle, so they
    # need no Nyquist limit (the kernel's sinc² attenuation is modelled), but each order costs two
    # unknowns: use the most orders the rows support (50 Hz: 11 rows → orders 2 and 4)
    rows_ice = support_rows(unfired & (rpm > lo) & (rpm < hi))
    orders = tuple(config.compression_orders)
    # each lost engine speed costs the rows it touches one unknown, each lost ISG sample two: the
    # rows without a loss count, the touched ones as far as they outnumber their unknowns
    touching = lambda lost, lo_r, hi_r: sum(bool(rows_ice[max(j + lo_r, 0):max(j + hi_r, 0)].any())
                                            for j in np.flatnonzero(lost))
    touched = int((rows_ice & ~has_both).sum())
    rows_ice_effective = int((rows_ice & has_both).sum()) + \
        max(0, touched - touching(lost_e, -2, 0) - 2 * touching(lost_i, -3, 1))
    while len(orders) > 1 and rows_ice_effective < 3 + 2 * len(orders) + 4:
        orders = orders[:-1]
    # A lost engine speed inside the ISG rows is an angle offset the ISG side cannot pin down (it
    # looks like a change of the chain's offset, and 0.1 rad/s of it moves Keq by ~1 %).  The
    # summed equation, where the speed itself enters, estimates it (fit_engine_side: 0.03 rad/s
    # rms against the ESKF fill's 0.60; 0.06 with ISG frames lost too); the ISG side is refitted
    # with the corrected speeds and each correction's σ as a prior on its offset.
    if not config.fit_damping and rows_ice_effective >= 3 + 2 * len(orders) + 4 \
            and (lost_e[1:-1][rows_isg].any() or lost_e[2:][rows_isg].any()):
        for _ in range(2):
            _, _, (correction, sigma) = fit_engine_side(ts, m_e, m_i, u, j_isg, ratio, rows_ice, orders,
                                                        lost_engine=lost_e, lost_isg=lost_i)
            # only what the summed equation pins down better than the ESKF's fill did
            usable = (sigma < MAX_CORRECTION_SIGMA) & (np.abs(correction) < 5 * MAX_CORRECTION_SIGMA)
            correction, sigma = np.where(usable, correction, 0.0), np.where(usable, sigma, math.inf)
            m_e_fit = m_e + correction
            u_fit, (th, std, cond), n_isg, rejected = fit_isg(m_e_fit, ratio, rows_isg, chain, sigma)
            if rejected is not None:
                return rejected
            j_isg, ratio = th[0], th[1] / th[2]
        m_e = m_e_fit
    j_isg, alpha, beta, _, gamma, delta = th
    if not config.fit_damping:
        # the damping the data show beyond the known C
        c_known = c_design * min(1.0, (alpha * alpha / beta) / model.damper_stiffness_stage2) ** 2
        # (the joint regressor's own value is not used here: on our plant's 15 drivetrains it took
        # the damping ratio's error from 4.4 to 11.8 %, the 1-D fit on the residual keeps it at 4.4)
        gamma = (c_known + fit_chain_damping(ts, m_e, m_i, u_fit, th, rows_isg & has_both, *chain)) \
            / (alpha / beta)
        delta = gamma / (alpha / beta) + d_known
    ratio, keq = alpha / beta, alpha * alpha / beta
    if rows_ice_effective < 3 + 2 * len(orders) + 4:
        # not enough unfired data: J_ICE is left to the resonance peak
        return LearningResult(False, f"too few unfired samples between {lo:.0f} and {hi:.0f} rpm "
                                     f"({rows_ice_effective}) for J_ICE", keq, ratio, j_isg, math.nan,
                              std_errors=dict(std), rows_isg=n_isg, condition=cond, ice_method="none")
    (th2, std2, cond2), n_ice, _ = fit_engine_side(ts, m_e, m_i, u, j_isg, ratio, rows_ice, orders,
                                                   lost_engine=lost_e, lost_isg=lost_i)
    j_ice, engine_damping = th2[0], th2[2]
    std = {**std, **std2}
    values = {"keq": keq, "gear_ratio": ratio, "inertia_isg": j_isg, "inertia_ice": j_ice}
    reason = _rejection(values, std, max(cond, cond2), bounds)
    fn = zeta = math.nan
    if reason is None and not all(map(math.isfinite, (gamma, delta, engine_damping))):
        reason = "non-finite damping estimate"        # a degenerate regression (e.g. most samples lost)
    if reason is None:
        fn, zeta = two_dof_mode(keq, ratio, j_isg, max(j_ice, 1e-12), shaft_damping=gamma * ratio,
                                isg_damping=delta - gamma / ratio, engine_damping=max(engine_damping, 0.0))
    return LearningResult(reason is None, reason, keq, ratio, j_isg, j_ice, fn, zeta, std,
                          n_isg, n_ice, max(cond, cond2))


def _rejection(values: dict, std: dict, condition: float, bounds: LearningBounds) -> str | None:
    """Why a learned set is not to be used (outside the plausible range, too uncertain, an
    ill-conditioned regression; a missing or NaN standard error counts as too uncertain), or None."""
    for name, value in values.items():
        lo_b, hi_b = getattr(bounds, name)
        if not (math.isfinite(value) and lo_b <= value <= hi_b):
            return f"{name} = {value:.4g} outside the plausible range [{lo_b:g}, {hi_b:g}]"
        sigma = std.get(name, math.inf)
        if not sigma <= bounds.max_relative_std * abs(value):
            return f"{name} too uncertain (±{100 * sigma / abs(value):.1f} %)"
    if not condition <= bounds.max_condition:
        return f"ill-conditioned regression (condition {condition:.2g})"
    return None


# σ of the CWT peak as an estimate of the natural frequency (the report's "resonance peak vs
# eigenfrequency" row: 4.7 % mean |difference| over 15 drivetrains, up to 25 %)
PEAK_VS_NATURAL_SIGMA = 0.05


def _ice_from_peak(lr: LearningResult, f_peak: float, config: AnalysisConfig) -> LearningResult:
    """The paper's route for J_ICE (eq. 26 with the corrected eq. 25), used when the engine
    equation has too few unfired samples: J_ICE = 1/(ω²/Keq − 1/(i²·J_ISG)) with ω the CWT
    peak.  Its σ: dJ_ICE/J_ICE = (ω²/Keq)·J_ICE · 2·dω/ω with dω/ω = PEAK_VS_NATURAL_SIGMA (the
    default drivetrain: ×4, so ±20 %), which the plausibility rule then judges like any other."""
    w2 = (2 * math.pi * f_peak) ** 2
    denom = w2 / lr.keq - 1.0 / (lr.gear_ratio ** 2 * lr.inertia_isg)
    if not denom > 0:
        return lr
    j_ice = 1.0 / denom
    std = {**lr.std_errors, "inertia_ice": j_ice * (w2 / lr.keq) * j_ice * 2.0 * PEAK_VS_NATURAL_SIGMA}
    # the ISG side's checks too (its set was not checked: learn stopped at the engine side)
    values = {"keq": lr.keq, "gear_ratio": lr.gear_ratio, "inertia_isg": lr.inertia_isg, "inertia_ice": j_ice}
    reason = _rejection(values, std, lr.condition, config.bounds)
    return LearningResult(reason is None, reason,
                          lr.keq, lr.gear_ratio, lr.inertia_isg, j_ice, f_peak, math.nan,
                          std, lr.rows_isg, 0, lr.condition, "resonance peak")


def decimation_filter(q: int) -> np.ndarray:
    """The low-pass FIR of scipy.signal.decimate(x, q, ftype="fir"): 20q + 1 taps, a Hamming-
    windowed sinc with its cut-off at the new Nyquist frequency, unit gain at DC
    (firwin(20q + 1, 1/q, window="hamming"))."""
    m = np.arange(20 * q + 1) - 10 * q
    h = np.sinc(m / q) / q * np.hamming(20 * q + 1)
    return h / h.sum()


def decimate_fir(x: np.ndarray, q: int) -> np.ndarray:
    """x low-passed by decimation_filter(q) with its delay (10q samples) taken out, kept at the
    samples 0, q, 2q, …: y[k] = Σ_j h[j]·x[kq + 10q − j], zeros beyond the ends — what
    scipy.signal.decimate(x, q, ftype="fir", zero_phase=True) returns (its resample_poly; equal
    to 1e-15, tests/test_cwt.py).  numpy only: importing scipy.signal costs 0.5-1.4 s on this
    machine, and the live ECU paid it in the tick of its first 1 kHz start (a 731 ms tick, 36
    cyclic slots skipped)."""
    h = decimation_filter(q)
    return np.convolve(np.asarray(x, dtype=float), h)[10 * q::q][:-(-len(x) // q)]


def cwt_input(torque, excitation_hz, fs: float, max_rate_hz: float | None):
    """(torque, excitation_hz, fs) decimated by q = floor(fs / max_rate_hz) where q >= 2: the
    torque through decimate_fir's zero-phase FIR low-pass (order 20q, Hamming; flat in the
    search band, which ends far below the new Nyquist frequency), the excitation (a smooth
    per-sample frequency) sampled at the same instants 0, q, 2q, ...; else as they are."""
    q = int(fs // max_rate_hz) if max_rate_hz else 1
    if q < 2 or len(torque) < 8 * q:
        return torque, excitation_hz, fs
    torque = decimate_fir(torque, q)
    if excitation_hz is not None:
        excitation_hz = np.asarray(excitation_hz, dtype=float)[::q][:len(torque)]
    return torque, excitation_hz, fs / q


def analyse(window: Window, model: DrivetrainModel, config: AnalysisConfig = AnalysisConfig()) -> StartAnalysis:
    """The start's analysis; a numerical failure inside (a corner case of the regressions on a
    degenerate window) is a start without results and a named reason, never an ECU that stops."""
    t0 = time.perf_counter()
    try:
        return _analyse(window, model, config, t0)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        why = f"analysis failed: {type(exc).__name__}: {' '.join(str(exc).split())}"
        nan2 = (math.nan, math.nan)
        res = cwt.Resonance(math.nan, math.nan, math.nan, nan2, math.nan, nan2, math.nan, (), why)
        return StartAnalysis(res, LearningResult(False, why), math.nan, math.nan, (why,),
                             time.perf_counter() - t0, math.nan)


def _analyse(window: Window, model: DrivetrainModel, config: AnalysisConfig, t0: float) -> StartAnalysis:
    fs = 1.0 / window.ts
    f_max = min(config.f_max_hz, 0.74 * fs / 2)
    reasons = []
    estimate_ok = window.valid is None or bool(np.all(window.valid))
    try:
        if not estimate_ok:
            raise ValueError("the torque estimate was invalid during the start (the model contradicts "
                             "the sensors, e.g. a wrong gear ratio)")
        exc = None
        if config.excitation_order is not None:
            exc = config.excitation_order * window.engine_speed / (2 * math.pi)
        torque = window.damper_torque if window.spring_torque is None else window.spring_torque
        torque, exc, fs_cwt = cwt_input(torque, exc, fs, config.cwt_max_rate_hz)
        res = cwt.find_resonance(torque, fs_cwt, voices_per_octave=config.voices_per_octave,
                                 f_min=config.f_min_hz, f_max=f_max, detrend=config.detrend,
                                 excitation_hz=exc)
    except ValueError as exc:
        res = cwt.Resonance(math.nan, math.nan, math.nan, (math.nan, math.nan), math.nan,
                            (math.nan, math.nan), math.nan, (), str(exc))
    if res.reason is None and config.main_order:
        # a resonance of the start-up must have been excited: the main engine order has to
        # sweep past it (2 × crank frequency for a four-cylinder four-stroke engine)
        top = config.main_order * float(np.max(window.engine_speed)) / (2 * math.pi)
        if top < res.frequency_hz:
            res = cwt.Resonance(math.nan, math.nan, math.nan, (math.nan, math.nan), math.nan,
                                (math.nan, math.nan), res.peak_bin_hz, res.grid_hz,
                                f"the engine's order {config.main_order:g} never reached the peak at "
                                f"{res.frequency_hz:.2f} Hz (max {top:.2f} Hz)")
    if res.reason:
        reasons.append(f"no resonance: {res.reason}")
    learning = learn(window, model, config)
    if learning.ice_method == "none" and res.reason is None and estimate_ok:
        learning = _ice_from_peak(learning, res.frequency_hz, config)
    fn = learning.natural_frequency_hz
    if learning.accepted and not (config.f_min_hz / 1.15 <= fn <= f_max * 1.15):
        # the identified mode lies outside the search range: a peak inside it is a forced
        # response (where the 2nd order passes), not the drivetrain's resonance; and a mode
        # near the sample-rate limit is not identified reliably either
        if res.reason is None:
            why = (f"the identified drivetrain mode ({fn:.2f} Hz) lies outside the search range "
                   f"{config.f_min_hz:g}-{f_max:g} Hz: the peak at {res.frequency_hz:.2f} Hz is a forced response")
            reasons.append(f"no resonance: {why}")
            res = cwt.Resonance(math.nan, math.nan, math.nan, (math.nan, math.nan), math.nan,
                                (math.nan, math.nan), res.peak_bin_hz, res.grid_hz, why)
        if fn > 0.74 * fs / 2:
            learning = replace(learning, accepted=False,
                               reason=f"the identified mode ({fn:.2f} Hz) is too close to the sample-rate limit")
    elif learning.accepted and res.reason is None and \
            abs(fn / model.natural_frequency_hz - 1.0) > config.max_model_vs_learned:
        # the torque estimate ran on a model whose mode is far from the one this start shows: its
        # scalogram is not the drivetrain's (a damper 10x softer than the nominal one, 4.6 Hz
        # against 14.5: the nominal ESKF's estimate, 130 % RMSE, peaked at 5.96 Hz); the next
        # start runs on the learned set
        why = (f"the torque estimate ran on a model with its mode at {model.natural_frequency_hz:.2f} Hz, "
               f"{100 * abs(fn / model.natural_frequency_hz - 1):.0f} % off the identified {fn:.2f} Hz")
        reasons.append(f"no resonance: {why}")
        res = cwt.Resonance(math.nan, math.nan, math.nan, (math.nan, math.nan), math.nan,
                            (math.nan, math.nan), res.peak_bin_hz, res.grid_hz, why)
    elif learning.accepted and res.reason is None and estimate_ok and abs(fn - res.frequency_hz) > config.max_fn_vs_peak * res.frequency_hz:
        learning = replace(learning, accepted=False, reason=f"natural frequency {fn:.2f} Hz inconsistent with "
                                                            f"the resonance at {res.frequency_hz:.2f} Hz")
    fn, zeta = learning.natural_frequency_hz, learning.damping_ratio
    if not learning.accepted:
        reasons.append(f"learning rejected: {learning.reason}")
        fn, zeta = math.nan, math.nan
    j_peak = math.nan
    if res.reason is None and learning.accepted:
        w2 = (2 * math.pi * res.frequency_hz) ** 2
        denom = w2 / learning.keq - 1.0 / (learning.gear_ratio ** 2 * learning.inertia_isg)
        j_peak = 1.0 / denom if denom > 0 else math.nan
    return StartAnalysis(res, learning, fn, zeta, tuple(reasons), time.perf_counter() - t0, j_peak)
