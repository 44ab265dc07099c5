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
    J_ISG·(m_I[k+1] − m_I[k])/T = ū[k] + α·Ā_E[k] − β·Ā_I[k] + c + γ·m̄_E[k] − δ·m̄_I[k]
with α = Keq/i, β = Keq/i², Ā = (a[k−1] + 10·a[k] + a[k+1])/12 (the kernel average of an angle,
exact for cubics), ū the kernel average of the torque from its interval means
(interval_kernel_mean), m̄ = ½(m[k] + m[k+1]), c the chain's offset (initial twist, lash flank,
damper stage-2 offset) and γ, δ the chain and ISG dampings (the damper's own C·θ̇ is known
design data and enters with ū: ecu.analysis, AnalysisConfig.known_damper_damping).  No
differentiation of noisy speeds beyond one difference, no bias at 14.5 Hz (the kernel is
applied to both sides).  Only rows with the teeth loaded on the driving flank enter; there the
chain law is continuous and piecewise affine with its kink at the damper's stage torque T_b =
K1·θd (design data): T = Keq·w·(θ − θ0) + s·T_b·(1 − 1/ρ), w = ρ = Keq₁/Keq₂ and s = 0 in stage
1, w = s = 1 in stage 2, so with per-sample weights on the angles (Ā → kernel average of w·a)
and the known kink torque with ū, both stages identify the one Keq, and a block of rows has one
unknown offset θ0 whichever stages it spans (fit_isg_side: sample_weight, sample_torque).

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

from .kernels import interval_kernel_mean, kernel_average, sinc2
from .lost_samples import (difference_rows, independent_columns, lost_isg_columns, step_columns, step_rows,
                           torque_rows)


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


MIN_DOF = 3     # rows beyond the unknowns below which a fit's σ is not estimated (reported inf)


def lstsq(x: np.ndarray, y: np.ndarray, adjacent: np.ndarray | None = None):
    """Column-scaled least squares: (θ, covariance of θ, condition number of the scaled X).

    adjacent[q] (rows that are sums of adjacent samples' rows, row_operator): rows q and q+1
    share a sample, so their residuals correlate (ρ = ½ for white noise); the covariance is then
    the sandwich (XᵀX)⁻¹·XᵀΩX·(XᵀX)⁻¹ with Ω = σ²(I + ρ̂·(S + Sᵀ)), ρ̂ the residuals' own lag-1
    correlation over adjacent rows (in [−½, ½]).  (tests/test_learning.py checks it against a
    Monte Carlo of white noise.)"""
    if x.shape[0] == 0:
        n = x.shape[1]
        return np.full(n, math.nan), np.full((n, n), math.inf), math.inf
    scale = np.sqrt(np.sum(x * x, axis=0))
    scale[scale == 0] = 1.0
    xs = x / scale
    theta_s, _, _, sv = np.linalg.lstsq(xs, y, rcond=None)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    resid = y - xs @ theta_s
    dof = len(y) - x.shape[1]
    if dof < MIN_DOF:        # (nearly) as many unknowns as rows: the residual says nothing of σ
        return theta_s / scale, np.full((x.shape[1], x.shape[1]), math.inf), cond
    sigma2 = float(resid @ resid) / dof
    try:
        inv = np.linalg.inv(xs.T @ xs)
    except np.linalg.LinAlgError:
        return theta_s / scale, np.full((x.shape[1], x.shape[1]), math.inf), cond
    cov = inv * sigma2
    if adjacent is not None and np.any(adjacent):
        adj = np.asarray(adjacent, bool)
        rho = float(np.sum(resid[:-1][adj] * resid[1:][adj]) / max(float(resid @ resid), 1e-300))
        rho = min(max(rho, -0.5), 0.5)
        cross = xs[:-1][adj].T @ xs[1:][adj]
        cov = inv @ (xs.T @ xs + rho * (cross + cross.T)) @ inv * sigma2
    return theta_s / scale, cov / np.outer(scale, scale), cond


# Sum adjacent rows before solving: the plant's next mode (249 Hz, the crankshaft) is excited
# by the teeth's impact at crank start and aliases to 49 Hz in 100 Hz interval means, so the
# residuals of both equations alternate in sign from row to row (±3 N·m in the ISG equation,
# ±7 N·m in the summed one, decaying over the crank).  r + (r+1) has a zero at the Nyquist
# frequency and keeps the drivetrain mode (×cos(πf/fs) = 0.90 at 14.5 Hz); both sides get it, so
# the equations stay exact.
# Used for the summed (engine-side) equation only: on the ISG side, 15 drivetrains × 20 noise
# seeds, the starts learned either way gave Keq 2.93 → 3.22 % mean |error| with pairs (J_ISG
# 2.44 → 2.46, J_ICE unchanged), while pairs on the engine side alone took J_ICE 4.10 → 3.61 %
# (266 and 275 of 300 starts learned; clean 0.63 → 0.61 %) and the lost engine speeds'
# estimates from 0.10 to 0.03 rad/s rms.


class RowOperator:
    """Map a per-row array (n or n×p) to the regression's rows: the selected rows, or with `pairs`
    the sums of adjacent selected rows (r, r+1); `adjacent` says which result rows share a
    sample (for lstsq's covariance), None for plain rows."""

    def __init__(self, sel, pairs: bool):
        self.sel = np.asarray(sel, bool)
        self.pairs = pairs
        self.both = self.sel[:-1] & self.sel[1:]
        self.adjacent = np.diff(np.flatnonzero(self.both)) == 1 if pairs else None

    def __call__(self, a):
        a = np.asarray(a)
        if not self.pairs:
            return a[self.sel]
        return a[:-1][self.both] + a[1:][self.both]


def row_operator(sel, pairs: bool = False) -> RowOperator:
    return RowOperator(sel, pairs)


def _std(jacobian: np.ndarray, cov: np.ndarray) -> float:
    """Delta-method standard error of a function with gradient `jacobian` (inf: not estimated)."""
    if not np.all(np.isfinite(cov)):
        return math.inf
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


def _isg_rows(ts, m_e, m_i, u, sel, sample_weight=None, sample_torque=None):
    """The ISG-side equation's per-row terms (rows k = 1…n−2): the differenced ISG speed
    (m_I[k+1] − m_I[k])/T, ū (with the known chain torque), the weighted angles Ā_E, Ā_I, each
    row's weight and its block's offset column.
    sample_weight[j] (default 1): the chain's slope at sample instant j relative to Keq (ρ in
    damper stage 1), on the angles before the kernel average and on each block's offset term
    (−α·w·θ0); sample_torque[j]: the known part of T_shf/i at j (the kink's s·T_b·(1 − 1/ρ)/i),
    kernel-averaged into ū.  One offset per contiguous block of rows: between blocks the teeth
    may have crossed the backlash gap (the chain's offset then changes by 2·θg·Keq ≈ 55 N·m).
    See the module doc."""
    a_e, a_i = np.cumsum(m_e) * ts, np.cumsum(m_i) * ts
    ws = np.ones(len(m_i)) if sample_weight is None else np.asarray(sample_weight, float)
    u_bar = interval_kernel_mean(u)
    if sample_torque is not None:
        u_bar = u_bar + kernel_average(np.asarray(sample_torque, float))
    w = kernel_average(ws)
    return ((m_i[2:] - m_i[1:-1]) / ts, u_bar, kernel_average(ws * a_e), kernel_average(ws * a_i), w,
            block_indicators(sel) * w[:, None])


def fit_isg_side(ts: float, engine_speed, isg_speed, isg_torque, rows_mask, damping: bool = False,
                 sample_weight=None, sample_torque=None, lost=None, lost_isg=None, iterations: int = 4,
                 lost_sigma=None, chain_damping_ratio: float | None = None, stats: dict | None = None,
                 engine_timing: bool = False, gear_ratio: float | None = None):
    """LS of the ISG-side equation (see module doc).  Speeds rad/s, torque N·m, ts s.

    rows_mask[k] (k = 1…n−2 of the samples) selects the rows.  Returns ((J_ISG, α, β, c, γ, δ),
    standard errors of J_ISG, Keq and i, condition number), rows used.  `damping` adds the
    chain and ISG damping regressors γ·m̄_E − δ·m̄_I (nearly collinear with the angle terms
    over one crank: they make Keq and J_ISG scatter by ±8 % between starts; off by default).
    Lost frames keep their rows.  lost[j]: the engine speed at j is an estimate; its error is an
    angle offset for the later rows (step_columns), free, or bounded by lost_sigma[j] (rad/s, the
    estimate's σ) through pseudo-rows.  lost_isg[j]: the ISG speed and torque at j are estimates;
    their errors are unknowns tied to the rows around j (lost_isg_columns; iterated, since their
    coefficients hold J_ISG and β).
    gear_ratio: i known (the speeds' kinematic ratio, ecu.identify.kinematic_ratio), so
    β = α/i and one twist regressor Ā_E − Ā_I/i replaces the two angles; the results keep the
    free layout (β's σ follows α's; i's standard error is 0 here, the caller's estimate holds it).
    """
    m_e, m_i, u = (np.asarray(v, float) for v in (engine_speed, isg_speed, isg_torque))
    sel = np.asarray(rows_mask, bool)
    fixed = gear_ratio is not None and math.isfinite(gear_ratio) and gear_ratio > 0
    # the differenced speed (the noisy term) is the dependent variable, so speed noise does not
    # bias the estimate (errors-in-variables): ω̇_ISG = (ū + α·Ā_E − β·Ā_I + c + γ·m̄_E − δ·m̄_I)/J_ISG.
    dm_i, u_bar, angle_e, angle_i, w, blocks = _isg_rows(ts, m_e, m_i, u, sel, sample_weight, sample_torque)
    cols = [u_bar, angle_e - angle_i / gear_ratio] if fixed else [u_bar, angle_e, -angle_i]
    if damping:
        cols += [0.5 * (m_e[1:-1] + m_e[2:]), -0.5 * (m_i[1:-1] + m_i[2:])]
    elif chain_damping_ratio is not None:
        # one regressor, the chain's twist rate θ̇ = m̄_E − m̄_I/i (i from the previous pass): the
        # chain's damping beyond the known part, (C_x/i)·θ̇ on the ISG side
        cols += [0.5 * (m_e[1:-1] + m_e[2:]) - 0.5 * (m_i[1:-1] + m_i[2:]) / chain_damping_ratio]
    if engine_timing:
        # the engine angle's timing error τ (s) against the ISG's: a_E(t + τ) ≈ a_E(t) + τ·ω_E(t),
        # so α·τ times the weighted kernel average of the instantaneous engine speed; linear in
        # the fit (a shifted, re-interpolated speed would trade the timing against the smoothing
        # of the speed noise the interpolation does)
        ws = np.ones(len(m_e)) if sample_weight is None else np.asarray(sample_weight, float)
        cols += [kernel_average(ws * np.r_[0.5 * (m_e[:-1] + m_e[1:]), m_e[-1]])]
    steps = step_columns(np.asarray(lost, bool), blocks, sel, with_samples=True) if lost is not None else []
    rows = row_operator(sel)
    # summing adjacent rows can make a short block's intercept or a step redundant: keep what adds rank
    block_cols = independent_columns(np.column_stack(cols), list(blocks.T), rows) or [blocks[:, 0]]
    base = np.column_stack(cols + block_cols)
    step_cols = independent_columns(base, [c for _, _, c in steps], rows)
    steps = [st for st in steps if any(st[2] is c for c in step_cols)]
    x = np.column_stack([base] + step_cols) if step_cols else base
    y = rows(dm_i)
    g, cov, cond = lstsq(rows(x), y)
    final = [rows(x), y]                      # the last solve's design and target (stats)
    prior = None
    if lost_sigma is not None and steps and np.all(np.isfinite(g[:3])):
        # a lost engine speed's estimate with a known σ_j (rad/s) bounds its angle offset: the step
        # coefficient is g_α·w·T·δ_j, δ_j ~ N(0, σ_j²); pseudo-rows weigh it against the rows'
        # residual σ (from the unconstrained solve)
        resid = y - rows(x) @ g
        sigma_rows = math.sqrt(float(resid @ resid) / max(len(y) - x.shape[1], 1))
        first = x.shape[1] - len(steps)
        prior = np.zeros((len(steps), x.shape[1]))
        for q, (j, b, _) in enumerate(steps):
            wb = float(np.max(w[sel & (blocks[:, b] > 0)]))
            sig = abs(g[1]) * wb * ts * float(lost_sigma[j])
            if math.isfinite(sig) and sig > 0:
                prior[q, first + q] = sigma_rows / sig
        prior = prior[np.any(prior != 0, axis=1)] if np.any(prior) else None

    def solve(extra):
        xs = rows(np.column_stack([x] + extra))
        if prior is None:
            final[:] = [xs, y]
            return lstsq(xs, y)
        pr = np.zeros((len(prior), xs.shape[1]))
        pr[:, :x.shape[1]] = prior
        final[:] = [np.vstack([xs, pr]), np.r_[y, np.zeros(len(pr))]]
        return lstsq(*final)

    if prior is not None:
        g, cov, cond = solve([])

    if lost_isg is not None and np.any(lost_isg) and np.all(np.isfinite(g[:3])):
        for _ in range(iterations):
            extra = independent_columns(x, lost_isg_columns(np.asarray(lost_isg, bool), sel, ts, g[0],
                                                                 g[1] / gear_ratio if fixed else g[2], w), rows)
            g_new, cov, cond = solve(extra)
            done = np.allclose(g_new[:3], g[:3], rtol=1e-6)
            g = g_new
            if done:
                break
    if stats is not None:      # the residual of the last solve (ω̇_ISG rows, (rad/s²)²) and its dof
        resid = final[1] - final[0] @ g
        stats.update(rss=float(resid @ resid), dof=len(resid) - final[0].shape[1])
    if fixed:
        # back to the free layout (J⁻¹, α, β, …): β = α/i, its covariance through the same map
        jac = np.insert(np.eye(len(g)), 2, 0.0, axis=0)
        jac[2, 1] = 1.0 / gear_ratio
        g, cov = jac @ g, jac @ cov @ jac.T
    n_cols = len(cols) + fixed               # the regressors in the free layout (β's column back)
    j = 1.0 / g[0]
    gamma, delta = (g[3] * j, g[4] * j) if damping else ((g[3] * j, 0.0) if chain_damping_ratio is not None
                                                         else (0.0, 0.0))
    theta = np.array([j, g[1] * j, g[2] * j, g[n_cols] * j, gamma, delta])
    keq = g[1] ** 2 / (g[0] * g[2])
    z = np.zeros(len(g) - 3)
    std = {
        "inertia_isg": _std(np.r_[-1.0 / g[0] ** 2, 0.0, 0.0, z], cov),
        "keq": _std(np.r_[-keq / g[0], 2 * keq / g[1], -keq / g[2], z], cov),
        "gear_ratio": _std(np.r_[0.0, 1.0 / g[2], -g[1] / g[2] ** 2, z], cov),
    }
    if stats is not None:
        if chain_damping_ratio is not None and not damping:
            z = np.zeros(len(g))
            z[3] = 1.0
            stats.update(rest_damping_t=float(g[3] / max(_std(z, cov), 1e-300)))
        if engine_timing:
            q = n_cols - 1
            tau = g[q] / g[1]
            jac = np.zeros(len(g))
            jac[1], jac[q] = -tau / g[1], 1.0 / g[1]
            stats.update(timing_s=float(tau), timing_sigma_s=_std(jac, cov))
    return (theta, std, cond), int(sel.sum())


def shift_means(means: np.ndarray, shift: float) -> np.ndarray:
    """Interval means (uniform interval) moved by `shift` intervals: the means over the intervals
    ending at t_k + shift·T, from the cubic spline of the cumulative sum (the angle) at the
    interval ends; exact for shift = 0, extrapolated by the spline at the ends."""
    from scipy.interpolate import CubicSpline
    m = np.asarray(means, float)
    if shift == 0.0:
        return m.copy()
    k = np.arange(-1, len(m))
    f = CubicSpline(k, np.r_[0.0, np.cumsum(m)])
    j = np.arange(len(m)) + shift
    return f(j) - f(j - 1.0)


def fit_chain_damping(ts: float, engine_speed, isg_speed, isg_torque, theta, rows_mask,
                      sample_weight=None, sample_torque=None) -> float:
    """Chain damping C (N·m·s/rad) from the ISG-side residual with J_ISG, α, β held fixed (the
    blocks' offsets refitted; sample_weight, sample_torque as in fit_isg_side):
    J_ISG·ω̇_ISG − ū − α·Ā_E + β·Ā_I − c = (C/i)·θ̇, θ̇ ≈ m̄_E − m̄_I/i.  One regressor, so the
    collinearity that spoils a joint fit does not arise."""
    m_e, m_i, u = (np.asarray(v, float) for v in (engine_speed, isg_speed, isg_torque))
    j, alpha, beta = theta[0], theta[1], theta[2]
    i = alpha / beta
    sel = np.asarray(rows_mask, bool)
    dm_i, u_bar, angle_e, angle_i, _, blocks = _isg_rows(ts, m_e, m_i, u, sel, sample_weight, sample_torque)
    resid = j * dm_i - u_bar - alpha * angle_e + beta * angle_i
    if sel.sum() < blocks.shape[1] + 2:
        return 0.0                          # no rows to tell it (e.g. every other engine speed lost)
    twist_rate = 0.5 * (m_e[1:-1] + m_e[2:]) - 0.5 * (m_i[1:-1] + m_i[2:]) / i
    x = np.column_stack([twist_rate, blocks])
    rows = row_operator(sel)
    g, _, _ = lstsq(rows(x), rows(resid))
    return float(g[0] * i)


def fit_engine_side(ts: float, engine_speed, isg_speed, isg_torque, inertia_isg, gear_ratio,
                    rows_mask, orders=(2, 4, 6), lost_engine=None, lost_isg=None, iterations: int = 4):
    """LS of J_ICE from the summed equations while unfired (see module doc).

    Lost samples (lost_engine / lost_isg: the speed, or the ISG speed and torque, are estimates)
    keep their rows, with the estimates' errors as unknowns: a lost m_E[j] = estimate + δ_j enters
    rows j−2 and j−1 through J_ICE·(±δ_j/T), their w̄ through the drag c1·δ_j/2 and every later
    row through the crank angle of the compression harmonics (T·δ_j·Λ(H_j), linearised); a lost
    ISG sample through i·J_ISG·(∓δ/T) and i·ε in ū.  The products with J_ICE, c1 and the
    harmonics' coefficients come from the previous solve (first: the rows without losses).
    Returns ((θ = [J_ICE, c0, c1, harmonics…], {"inertia_ice": σ}, condition), rows used,
    (δ̂_E, σ_E) per sample in rad/s: the lost engine speeds' corrections, 0 and inf where none).
    """
    m_e, m_i, u = (np.asarray(v, float) for v in (engine_speed, isg_speed, isg_torque))
    i = gear_ratio
    n = len(m_e) - 2
    sel = np.asarray(rows_mask, bool)
    lost_e = np.zeros(len(m_e), bool) if lost_engine is None else np.asarray(lost_engine, bool)
    lost_i = np.zeros(len(m_e), bool) if lost_isg is None else np.asarray(lost_isg, bool)
    a_e = np.cumsum(m_e) * ts
    dm_e = (m_e[2:] - m_e[1:-1]) / ts
    dm_i = (m_i[2:] - m_i[1:-1]) / ts
    # y = −(i·J_ISG·ω̇_ISG − i·T_ISG) = J_ICE·ω̇_ICE − T_ICE.  (Making ω̇_ICE the dependent
    # variable instead was tried: J_ICE 1.7 % off without noise instead of 0.3 %, no gain with it.)
    y = -(i * inertia_isg * dm_i - i * interval_kernel_mean(u))
    phi = kernel_average(a_e)
    w_bar = 0.5 * (m_e[1:-1] + m_e[2:])
    cols = [dm_e, -np.ones_like(dm_e), -w_bar]
    atts = [sinc2(k * w_bar * ts / 2.0) for k in orders]
    for k, att in zip(orders, atts):
        cols += [-np.sin(k * phi) * att, -np.cos(k * phi) * att]
    x = np.column_stack(cols)
    p = x.shape[1]
    touched = np.zeros(n, bool)                 # rows that hold a lost sample's value
    for j in np.flatnonzero(lost_e | lost_i):
        touched[max(j - 3, 0):min(j + 1, n)] = True
    clean_rows = sel & ~touched
    first = row_operator(clean_rows, pairs=True)
    theta, cov, cond = lstsq(first(x), first(y), first.adjacent)
    delta = np.zeros(len(m_e))
    sigma = np.full(len(m_e), math.inf)
    near_e = [j for j in np.flatnonzero(lost_e) if sel[max(j - 2, 0):min(j, n)].any()]
    near_i = [j for j in np.flatnonzero(lost_i) if sel[max(j - 3, 0):min(j + 1, n)].any()]
    sigma_ice = lambda cov: {"inertia_ice": float(math.sqrt(max(cov[0, 0], 0.0)))}
    if not (near_e or near_i) or not np.all(np.isfinite(theta)):
        return (theta, sigma_ice(cov), cond), int(clean_rows.sum()), (delta, sigma)
    rows = row_operator(sel, pairs=True)
    full, keep = theta, []
    for _ in range(iterations):
        j_ice, c1 = theta[0], theta[2]
        dphase = np.zeros(n)                       # ∂(−T_ICE)/∂φ per row
        for q, (k, att) in enumerate(zip(orders, atts)):
            a_n, b_n = theta[3 + 2 * q], theta[4 + 2 * q]
            dphase += k * (-a_n * np.cos(k * phi) + b_n * np.sin(k * phi)) * att
        extra = []
        for j in near_e:
            diff = difference_rows(j, len(m_e))
            extra.append(j_ice * diff / ts - 0.5 * c1 * np.abs(diff) + dphase * ts * step_rows(j, len(m_e)))
        for j in near_i:
            extra += [i * inertia_isg * difference_rows(j, len(m_e)) / ts, -i * torque_rows(j, len(m_e))]
        kept = independent_columns(x, extra, rows)
        keep = [any(c is k for k in kept) for c in extra]
        full, cov, cond = lstsq(rows(np.column_stack([x] + kept)), rows(y), rows.adjacent)
        if not np.all(np.isfinite(full[:p])):
            break
        done = np.allclose(full[:p], theta, rtol=1e-6)
        theta = full[:p]
        if done:
            break
    var = np.diag(cov)
    index = np.cumsum(keep) - 1 + p                  # the solution's entry of each extra column
    for q, j in enumerate(near_e):
        if not keep[q]:
            continue
        d, v = full[index[q]], var[index[q]]
        if math.isfinite(d) and math.isfinite(v):
            delta[j], sigma[j] = d, math.sqrt(max(v, 0.0))
    return (theta, sigma_ice(cov), cond), int(sel.sum()), (delta, sigma)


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
