"""The ESKF's model on each segment of the chain characteristic (ecu.model: lash and damper
stages, piecewise affine): the continuous system (A, B, G) of one segment and its discretisation
(Φ, Γ, Q) over an interval, shared by every filter of the process.  Pure numerics, no I/O.
(ecu.eskf: the filter that steps through them.)"""
from __future__ import annotations

import numpy as np

from .model import DrivetrainModel


def damped(model: DrivetrainModel, slope: float) -> bool:
    """Whether the damper's viscous term C·θ̇ enters on a chain segment: wherever the teeth are in
    contact (in the gap the chain carries no torque).  15-drivetrain sweep (clean / 20 noise
    seeds): damper-torque RMSE 1.12 / 1.86 % of the peak undamped, 0.96 / 1.75 % damped in stage
    2 only, 0.91 / 1.65 % in both stages.  The resonance search uses the elastic part alone
    (`Eskf.spring_torque`); with C·θ̇ in it, the stage-1 term overshoots the impact as the teeth
    close (the chain's twist rate is then the mesh's closing speed) and moved the default start's
    peak by +1.3 %."""
    return model.chain == "piecewise" and slope > 0


def segment_damping(model: DrivetrainModel, slope: float) -> float:
    """The damper's viscous damping on the chain's twist in the segment of this slope (N·m·s/rad):
    C·(Keq_s/K_s)² (DrivetrainModel.chain_damping), 0 where the chain is undamped (`damped`)."""
    if not damped(model, slope):
        return 0.0
    return model.chain_damping(stage2=abs(slope - model.keq) <= 1e-9 * model.keq)


def segment_model(model: DrivetrainModel, slope: float, offset: float):
    """Continuous [x; ξ] system of one chain segment: A (6×6), B (6×2, inputs [T_ISG, 1]), G Qc Gᵀ shape."""
    i, ji, je = model.gear_ratio, model.inertia_isg, model.inertia_ice
    a = np.zeros((6, 6))
    a[0, 2], a[0, 3] = -slope / je, 1.0 / je
    a[1, 2] = slope / (ji * i)
    a[2, 0], a[2, 1] = 1.0, -1.0 / i
    c = segment_damping(model, slope)
    # T_shf = slope·θ + offset + C_s·θ̇, θ̇ = ω_ICE − ω_ISG/i; the ISG's drag −δ·ω_ISG
    a[0, 0], a[0, 1] = -c / je, c / (i * je)
    a[1, 0], a[1, 1] = c / (ji * i), -c / (ji * i * i) - model.isg_damping / ji
    a[4, 0] = a[5, 1] = 1.0                     # ξ̇ = ω (interval integrals)
    b = np.zeros((6, 2))
    b[1, 0] = 1.0 / ji
    b[0, 1], b[1, 1] = -offset / je, offset / (ji * i)
    g = np.zeros((6, 4))
    g[0, 0], g[1, 1], g[3, 2], g[2, 3] = 1.0 / je, 1.0 / ji, 1.0, 1.0
    return a, b, g


def discretise(a, b, g, qc, h: float, method: str):
    """Φ, Γ, Q of ẋ = A x + B u + G w over h (ZOH input; Van Loan for Q) or by forward Euler.
    (One exponential of [[−A, G Qc Gᵀ, 0], [0, Aᵀ, 0], [0, Bᵀ, 0]]·h would give all three for
    0.75× the cost, but its 14 × 14 products round differently with the number of BLAS threads
    — results would then depend on OPENBLAS_NUM_THREADS; these two, 8 × 8 and 12 × 12, do not.)"""
    n = a.shape[0]
    gqg = g @ qc @ g.T
    if method == "euler":
        return np.eye(n) + h * a, h * b, gqg * h
    from scipy.linalg import expm

    m = np.zeros((n + b.shape[1], n + b.shape[1]))
    m[:n, :n], m[:n, n:] = a, b
    e = expm(m * h)
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n], vl[:n, n:], vl[n:, n:] = -a, gqg, a.T
    ev = expm(vl * h)
    q = ev[n:, n:].T @ ev[:n, n:]
    return e[:n, :n], e[:n, n:], 0.5 * (q + q.T)


_DISCRETE: dict = {}          # discretised(): (A, B, G, Qc, h, method) bytes → (Φ, Γ, Q, Φᵀ)
_STEP_FORMS: dict = {}        # step_form(): (id of a _DISCRETE entry, ts) → its step form
_DISCRETE_MAX = 512


def discretised(a, b, g, qc, h: float, method: str):
    """discretise's (Φ, Γ, Q) and Φᵀ, read-only, shared by every filter of the process: a new
    Eskf on a model already seen (the nominal one, for each log of a fleet worker, or a live
    ECU's reset) reuses them instead of computing the exponentials again (the same inputs give
    the same bits either way)."""
    key = (a.tobytes(), b.tobytes(), g.tobytes(), qc.tobytes(), float(h), method)
    mats = _DISCRETE.get(key)
    if mats is None:
        if len(_DISCRETE) >= _DISCRETE_MAX:
            _DISCRETE.clear()
            _STEP_FORMS.clear()                 # (keyed by the ids of the entries just dropped)
        phi, gam, q = discretise(a, b, g, qc, h, method)
        mats = (phi, gam, q, phi.T)
        for x in mats:
            x.setflags(write=False)
        _DISCRETE[key] = mats
    return mats


def step_form(mats, ts: float):
    """discretised()'s (Φ, Γ, Q, Φᵀ) of one whole step ts in the form Eskf.step uses: M = D·[Φ₄ | Γ]
    (6×6, on [x; T_ISG; 1]), D·Φ₄ (6×4), D·Q·D and (D·Φ₄)ᵀ, where Φ₄ = Φ[:, :4] (the interval
    integrals ξ restart at 0 each step, so Φ's last two columns never act) and D = diag(1, 1, 1,
    1, 1/ts, 1/ts) turns the integrals into mean speeds.  Read-only, shared like `mats`."""
    key = (id(mats), ts)
    form = _STEP_FORMS.get(key)
    if form is None or form[4] is not mats:      # (the entry holds `mats`: its id stays its own)
        phi, gam, q, _ = mats
        d = np.ones(6)
        d[4:] = 1.0 / ts
        m = np.hstack([phi[:, :4], gam]) * d[:, None]
        phi4 = np.ascontiguousarray(m[:, :4])
        qd = q * np.outer(d, d)
        for x in (m, phi4, qd):
            x.setflags(write=False)
        form = _STEP_FORMS[key] = (m, phi4, qd, phi4.T, mats)
    return form[:4]
