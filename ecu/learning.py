"""Partitioned parameter learning (section 2.4), corrected.  Pure numerics, no I/O.

Inputs per sample k (uniform interval T): mean speeds m_E[k], m_I[k] (rad/s) and mean ISG
torque u[k] (N·m) over (t_{k−1}, t_k] — what the sensors report.  Angles a[k] = T·Σ m[j] are
then exact at the sample instants.

Why not the paper's regression: eq. (18)-(22) differentiate the model once and use
R_k(ω) = ω_k − ω_{k−2} where the differentiated equation needs 2Δt·ω itself, so the printed
regression does not identify (J_ISG, α, β); and central differences of 50 Hz samples lose
~25 % of ẍ at 14.5 Hz (a least-squares run that way recovers only 50-76 % of Keq).  Instead we
apply the exact triangle kernel Λ_k (the second difference of the angle) to the ISG equation
J_ISG·ω̇_ISG = T_ISG + T_shf/i, which turns it into an identity between sampled quantities:
    J_ISG·(m_I[k+1] − m_I[k])/T = ½(u[k] + u[k+1]) + α·Ā_E[k] − β·Ā_I[k] + c + γ·m̄_E[k] − δ·m̄_I[k]
with α = Keq/i, β = Keq/i², Ā = (a[k−1] + 10·a[k] + a[k+1])/12 (the kernel average of an angle,
exact for cubics), m̄ = ½(m[k] + m[k+1]), c the chain's offset (initial twist, lash flank,
damper stage-2 offset) and γ, δ the chain and ISG dampings.  No differentiation of noisy
speeds beyond one difference, no bias at 14.5 Hz (the kernel is applied to both sides).  Only
rows where the chain stays in one segment (damper stage 2, teeth on the driving flank) enter,
so the chain law is affine there.

J_ICE: the paper takes it from eq. (26) with the CWT peak and the wrong eq. (25).  We use the
engine equation while the engine is unfired: adding both equations eliminates the shaft,
    J_ICE·ω̇_ICE + i·J_ISG·ω̇_ISG − i·T_ISG = T_ICE(φ, ω),
and an unfired engine's torque is periodic in crank angle: drag c0 + c1·ω plus compression
harmonics of orders 2, 4, 6 (sin/cos in φ = a_E, so the unknown phase needs no sensor).  The
kernel average of sin(nφ) at a crank speed ω is sin(nφ_k)·sinc²(nωT/2).  With J_ISG and i
known, this is linear in J_ICE.  Then ω_n follows from eq. (6) (the corrected eq. (25)) and the
damping ratio from the damped 2-DOF model.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class LearningResult:
    accepted: bool
    reason: str | None
    keq: float = math.nan
    gear_ratio: float = math.nan
    inertia_isg: float = math.nan
    inertia_ice: float = math.nan
    natural_frequency_hz: float = math.nan
    damping_ratio: float = math.nan
    std_errors: dict = field(default_factory=dict)
    rows_isg: int = 0
    rows_ice: int = 0
    condition: float = math.nan
    ice_method: str = "engine equation"   # or "resonance peak" (the paper's route, eq. 26 corrected)

    def params(self) -> dict:
        return {"keq": self.keq, "gear_ratio": self.gear_ratio,
                "inertia_isg": self.inertia_isg, "inertia_ice": self.inertia_ice}


@dataclass(frozen=True)
class LearningBounds:
    """Plausibility limits: outside them a result is rejected and the previous set kept."""
    keq: tuple[float, float] = (50.0, 1e6)
    gear_ratio: tuple[float, float] = (0.2, 20.0)
    inertia_isg: tuple[float, float] = (1e-4, 10.0)
    inertia_ice: tuple[float, float] = (1e-3, 20.0)
    max_relative_std: float = 0.1       # reject a parameter known worse than ±10 % (1σ)
    max_condition: float = 1e12
    min_rows: int = 12


def _lstsq(x: np.ndarray, y: np.ndarray):
    """Column-scaled least squares: (θ, covariance of θ, condition number of the scaled X)."""
    if x.shape[0] == 0:
        n = x.shape[1]
        return np.full(n, math.nan), np.full((n, n), math.inf), math.inf
    scale = np.sqrt(np.sum(x * x, axis=0))
    scale[scale == 0] = 1.0
    xs = x / scale
    theta_s, _, _, sv = np.linalg.lstsq(xs, y, rcond=None)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    resid = y - xs @ theta_s
    sigma2 = float(resid @ resid) / max(len(y) - x.shape[1], 1)
    try:
        cov = np.linalg.inv(xs.T @ xs) * sigma2 / np.outer(scale, scale)
    except np.linalg.LinAlgError:
        cov = np.full((x.shape[1], x.shape[1]), math.inf)
    return theta_s / scale, cov, cond


def _std(jacobian: np.ndarray, cov: np.ndarray) -> float:
    """Delta-method standard error of a function with gradient `jacobian`."""
    return float(math.sqrt(max(jacobian @ cov @ jacobian, 0.0)))


def block_indicators(mask: np.ndarray) -> np.ndarray:
    """Columns of 0/1: one per contiguous run of True in mask (at least one column)."""
    mask = np.asarray(mask, bool)
    starts = np.flatnonzero(mask & ~np.r_[False, mask[:-1]])
    ids = np.cumsum(mask & ~np.r_[False, mask[:-1]]) - 1
    cols = np.zeros((len(mask), max(len(starts), 1)))
    rows = np.flatnonzero(mask)
    cols[rows, ids[rows]] = 1.0
    return cols


def kernel_average(a: np.ndarray) -> np.ndarray:
    """(a[k−1] + 10·a[k] + a[k+1])/12 for k = 1…n−2."""
    return (a[:-2] + 10.0 * a[1:-1] + a[2:]) / 12.0


def _sinc2(x):
    out = np.ones_like(x)
    nz = np.abs(x) > 1e-9
    out[nz] = (np.sin(x[nz]) / x[nz]) ** 2
    return out


def step_columns(lost: np.ndarray, blocks: np.ndarray, sel: np.ndarray) -> list[np.ndarray]:
    """Columns for the angle offsets that lost samples leave: a speed lost at sample j is an
    estimate, and its error δ shifts every later angle by T·δ, so in kernel rows the angle
    regressors carry δ·Λ(H_j), H_j the unit step at j: 1/12 in row j−1, 11/12 in row j, 1 after.
    One unknown per lost sample whose step falls inside a block of rows (elsewhere the blocks'
    own intercepts absorb it), restricted to that block; only columns that add rank are kept."""
    n = len(lost) - 2
    out = []
    for b in range(blocks.shape[1]):
        rows = np.flatnonzero(sel & (blocks[:, b] > 0))
        if len(rows) < 2:
            continue
        basis = [np.ones(len(rows))]
        for j in np.flatnonzero(lost):
            step = np.zeros(len(lost))
            step[j:] = 1.0
            col = kernel_average(step)[rows]
            if np.ptp(col) == 0.0 or np.linalg.matrix_rank(np.column_stack(basis + [col])) <= len(basis):
                continue
            basis.append(col)
            full = np.zeros(n)
            full[rows] = col
            out.append(full)
    return out


def fit_isg_side(ts: float, engine_speed, isg_speed, isg_torque, rows_mask, damping: bool = False,
                 stiffness_weight=None, lost=None):
    """LS of the ISG-side equation (see module doc).  Speeds rad/s, torque N·m, ts s.

    rows_mask[k] (k = 1…n−2 of the samples) selects the rows.  Returns ((J_ISG, α, β, c, γ, δ),
    standard errors of J_ISG, Keq and i, condition number), rows used.  `damping` adds the
    chain and ISG damping regressors γ·m̄_E − δ·m̄_I (nearly collinear with the angle terms
    over one crank: they make Keq and J_ISG scatter by ±8 % between starts; off by default).
    lost[j] marks samples whose speeds are estimates (a frame lost): rows k need real ISG data
    at k and k+1 (the caller's mask), and each lost sample adds an angle-offset unknown
    (step_columns) instead of ending the block of rows.
    """
    m_e, m_i, u = (np.asarray(v, float) for v in (engine_speed, isg_speed, isg_torque))
    a_e = np.cumsum(m_e) * ts
    a_i = np.cumsum(m_i) * ts
    dm_i = (m_i[2:] - m_i[1:-1]) / ts
    u_bar = 0.5 * (u[1:-1] + u[2:])
    sel = np.asarray(rows_mask, bool)
    # the differenced speed (the noisy term) is the dependent variable, so speed noise does not
    # bias the estimate (errors-in-variables): ω̇_ISG = (ū + α·Ā_E − β·Ā_I + c + γ·m̄_E − δ·m̄_I)/J_ISG.
    # One intercept per contiguous block of rows: between blocks the teeth may have crossed the
    # backlash gap (the chain's offset then changes by 2·θg·Keq ≈ 55 N·m).
    # stiffness_weight[k] (default 1): rows where the chain runs on a segment of slope ρ·Keq
    # (damper stage 1: ρ = Keq₁/Keq₂ from the damper design) carry ρ on the angle regressors, so
    # both stages identify one Keq (stage 2); each stage's blocks get their own intercepts.
    w = np.ones_like(u_bar) if stiffness_weight is None else np.asarray(stiffness_weight, float)
    cols = [u_bar, w * kernel_average(a_e), -w * kernel_average(a_i)]
    if damping:
        cols += [0.5 * (m_e[1:-1] + m_e[2:]), -0.5 * (m_i[1:-1] + m_i[2:])]
    blocks = np.column_stack([block_indicators(sel & (w == v)) for v in np.unique(w[sel])]) \
        if sel.any() else block_indicators(sel)
    steps = step_columns(np.asarray(lost, bool), blocks, sel) if lost is not None else []
    x = np.column_stack(cols + [blocks] + steps)
    g, cov, cond = _lstsq(x[sel], dm_i[sel])
    j = 1.0 / g[0]
    gamma, delta = (g[3] * j, g[4] * j) if damping else (0.0, 0.0)
    theta = np.array([j, g[1] * j, g[2] * j, g[len(cols)] * j, gamma, delta])
    keq = g[1] ** 2 / (g[0] * g[2])
    z = np.zeros(len(g) - 3)
    std = {
        "inertia_isg": _std(np.r_[-1.0 / g[0] ** 2, 0.0, 0.0, z], cov),
        "keq": _std(np.r_[-keq / g[0], 2 * keq / g[1], -keq / g[2], z], cov),
        "gear_ratio": _std(np.r_[0.0, 1.0 / g[2], -g[1] / g[2] ** 2, z], cov),
    }
    return (theta, std, cond), int(sel.sum())


def fit_chain_damping(ts: float, engine_speed, isg_speed, isg_torque, theta, rows_mask) -> float:
    """Chain damping C (N·m·s/rad) from the ISG-side residual with J_ISG, α, β, c held fixed:
    J_ISG·ω̇_ISG − ū − α·Ā_E + β·Ā_I − c = (C/i)·θ̇, θ̇ ≈ m̄_E − m̄_I/i.  One regressor, so the
    collinearity that spoils a joint fit does not arise."""
    m_e, m_i, u = (np.asarray(v, float) for v in (engine_speed, isg_speed, isg_torque))
    j, alpha, beta = theta[0], theta[1], theta[2]
    i = alpha / beta
    sel = np.asarray(rows_mask, bool)
    a_e, a_i = np.cumsum(m_e) * ts, np.cumsum(m_i) * ts
    dm_i = (m_i[2:] - m_i[1:-1]) / ts
    u_bar = 0.5 * (u[1:-1] + u[2:])
    resid = j * dm_i - u_bar - alpha * kernel_average(a_e) + beta * kernel_average(a_i)
    blocks = block_indicators(sel)
    if sel.sum() < blocks.shape[1] + 2:
        return 0.0                          # no rows to tell it (e.g. every other engine speed lost)
    twist_rate = 0.5 * (m_e[1:-1] + m_e[2:]) - 0.5 * (m_i[1:-1] + m_i[2:]) / i
    x = np.column_stack([twist_rate, blocks])
    g, _, _ = _lstsq(x[sel], resid[sel])
    return float(g[0] * i)


def fit_engine_side(ts: float, engine_speed, isg_speed, isg_torque, inertia_isg, gear_ratio,
                    rows_mask, orders=(2, 4, 6)):
    """LS of J_ICE from the summed equations while unfired (see module doc)."""
    m_e, m_i, u = (np.asarray(v, float) for v in (engine_speed, isg_speed, isg_torque))
    i = gear_ratio
    a_e = np.cumsum(m_e) * ts
    dm_e = (m_e[2:] - m_e[1:-1]) / ts
    dm_i = (m_i[2:] - m_i[1:-1]) / ts
    u_bar = 0.5 * (u[1:-1] + u[2:])
    # y = −(i·J_ISG·ω̇_ISG − i·T_ISG) = J_ICE·ω̇_ICE − T_ICE.  (Making ω̇_ICE the dependent
    # variable instead was tried: J_ICE 1.7 % off without noise instead of 0.3 %, no gain with it.)
    y = -(i * inertia_isg * dm_i - i * u_bar)
    phi = kernel_average(a_e)
    w_bar = 0.5 * (m_e[1:-1] + m_e[2:])
    cols = [dm_e, -np.ones_like(dm_e), -w_bar]
    for n in orders:
        att = _sinc2(n * w_bar * ts / 2.0)
        cols += [-np.sin(n * phi) * att, -np.cos(n * phi) * att]
    x = np.column_stack(cols)
    sel = np.asarray(rows_mask, bool)
    theta, cov, cond = _lstsq(x[sel], y[sel])
    return (theta, {"inertia_ice": float(math.sqrt(max(cov[0, 0], 0.0)))}, cond), int(sel.sum())


def two_dof_mode(keq, gear_ratio, inertia_isg, inertia_ice, shaft_damping=0.0,
                 isg_damping=0.0, engine_damping=0.0):
    """(natural frequency Hz, damping ratio) of the damped 2-DOF model (engine-side coordinates)."""
    i = gear_ratio
    jm = np.diag([inertia_ice, i * i * inertia_isg])
    k = keq * np.array([[1.0, -1.0], [-1.0, 1.0]])
    c = shaft_damping * np.array([[1.0, -1.0], [-1.0, 1.0]]) + np.diag([engine_damping, i * i * isg_damping])
    jinv = np.linalg.inv(jm)
    a = np.block([[np.zeros((2, 2)), np.eye(2)], [-jinv @ k, -jinv @ c]])
    lam = np.linalg.eigvals(a)
    osc = lam[np.abs(lam.imag) > 1e-9]
    if len(osc) == 0:
        return math.nan, math.nan
    v = osc[np.argmax(np.abs(osc))]
    return abs(v) / (2 * math.pi), -v.real / abs(v)
