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
_PATH_FORMS: dict = {}        # path_form(): (ids of _DISCRETE entries, scale) → its composition
_TRANSITIONS: dict = {}       # transition(): id of a _DISCRETE entry → its [[Φ, Γ], [0, I]]
_DISCRETE_MAX = 512
# path_form()'s compositions and transition()'s maps kept at most (a model's crossings take ~16
# paths over its 5 segments; a live ECU that learns a model a start kept ~400 and ~130 of them
# between clears of _DISCRETE: its RSS grew by 1.16 MB over 200 starts against 0.38 before them,
# tools.bench's memory row; with these bounds 0.55-0.6)
_PATH_FORMS_MAX = 64
_TRANSITIONS_MAX = 64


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
            _PATH_FORMS.clear()
            _TRANSITIONS.clear()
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


def path_form(path: list, scale: float | None):
    """A path of sub-steps (discretised()'s (Φ, Γ, Q, Φᵀ) of each, in order) as one step of the
    covariance: Φ = Φ_n⋯Φ_1 and Q = Σ_k (Φ_n⋯Φ_{k+1}) Q_k (Φ_n⋯Φ_{k+1})ᵀ (the recursion p ← Φ_k p Φ_kᵀ
    + Q_k, composed), so that p = Φ₄·P·Φ₄ᵀ + Q with Φ₄ = Φ[:, :4] (p starts as blockdiag(P, 0));
    scale (s): the mean-speed scaling D = diag(1, 1, 1, 1, 1/scale, 1/scale) folded in as D·Φ₄ and
    D·Q·D (None: none).  (Φ₄, Q, Φ₄ᵀ), read-only, shared like the entries."""
    key = (tuple(id(mats) for mats in path), scale)
    form = _PATH_FORMS.get(key)
    if form is None or any(a is not b for a, b in zip(form[3], path)):   # (the entries' ids are their own)
        if len(_PATH_FORMS) >= _PATH_FORMS_MAX:
            _PATH_FORMS.clear()
        phi, q = np.eye(6), np.zeros((6, 6))
        for phi_k, _, q_k, phi_k_t in path:
            phi = phi_k.dot(phi)
            q = phi_k.dot(q).dot(phi_k_t) + q_k
        if scale is not None:
            d = np.ones(6)
            d[4:] = 1.0 / scale
            phi, q = phi * d[:, None], q * np.outer(d, d)
        phi4 = np.ascontiguousarray(phi[:, :4])
        for x in (phi4, q):
            x.setflags(write=False)
        form = _PATH_FORMS[key] = (phi4, q, phi4.T, tuple(path))
    return form[:3]


def transition(mats):
    """discretised()'s (Φ, Γ, Q, Φᵀ) as one map of [s; T_ISG; 1]: [[Φ, Γ], [0, I]] (8×8), so that a
    sub-step of the mean is one product.  Read-only, shared like `mats`."""
    form = _TRANSITIONS.get(id(mats))
    if form is None or form[1] is not mats:
        if len(_TRANSITIONS) >= _TRANSITIONS_MAX:
            _TRANSITIONS.clear()
        phi, gam = mats[0], mats[1]
        n, m = phi.shape[0], gam.shape[1]
        a = np.eye(n + m)
        a[:n, :n], a[:n, n:] = phi, gam
        a.setflags(write=False)
        form = _TRANSITIONS[id(mats)] = (a, mats)
    return form[0]
