"""Extended-state Kalman filter (ESKF) on the 2-DOF observer model, eqs. (6)-(13).

State x = [ω_ICE, ω_ISG, θ_shf, f]  (rad/s, rad/s, rad, N·m), input u = T_ISG (N·m):
    J_ICE·ω̇_ICE = −T_shf(θ_shf) + f        f: engine torque + model error, a random walk
    J_ISG·ω̇_ISG = T_shf(θ_shf)/i + T_ISG − δ·ω_ISG   δ: the ISG's drag (design datum)
    θ̇_shf = ω_ICE − ω_ISG/i
and T̂_shf = T_shf(θ̂_shf) (eq. 13; = Keq·θ̂ for the paper's linear chain).  T_shf is the chain
characteristic of `ecu.model` (lash + two damper stages; piecewise affine), so within one
segment the model is linear and the filter is a Kalman filter on that segment's model (an
extended KF whose Jacobian is exact): predictions that cross a segment boundary are split into
`SUBSTEPS` sub-steps.

Corrections to the paper, each selectable so that its variant stays comparable:
* `discretisation="exact"` (default): zero-order hold via the matrix exponential per actual
  sample interval, Q by Van Loan.  The paper's forward Euler (eq. 10-11, `"euler"`) maps the
  undamped 14.5 Hz mode to eigenvalues 1 ± j·ω·Ts, |·| = 2.1 at 50 Hz (ω·Ts = 1.83): the
  discrete model is unstable there.
* `speed_model="mean"` (default): a crank or resolver speed reading is the mean over the last
  interval (Δφ/Ts).  Two interval-integral states ξ̇ = ω make y_k = (1/Ts)·∫ω dt exact.  At 50 Hz
  a 14.5 Hz oscillation reads 13 % smaller and 10 ms late as a mean; `"point"` is the paper's.
* `DrivetrainModel.chain="piecewise"` (default) vs the paper's `"linear"`; the piecewise chain
  carries the damper's viscous torque C·θ̇ while the teeth are in contact (`ecu.discrete.damped`), as the
  plant's true damper torque does.
Covariance update in Joseph form, symmetrised.

Tuning (default drivetrain, 100 Hz, three consecutive starts, damper-torque RMSE over the
start windows): q_f = 2.5e6 (N·m)²/s random-walk density of f (the engine torque pulsates at
twice the crank frequency by ±100 N·m; flat for 1e5…1e8); model-error torques q_T = 300 on
J_ICE and 50 (N·m)²/s on J_ISG (below); twist random walk q_θ = 0.01 rad²/s (the kinematics
θ̇ = ω_ICE − ω_ISG/i amplify a gear-ratio error by the ISG speed: 0.02 % of i is 0.03 rad/s at
3000 rpm); σ = 0.5 rpm per speed (quantisation 0.125 rpm is 0.036 rpm rms).
Measured RMSE, starts 1/2/3: q_T,ISG = 100, q_θ = 0.01: 2.58/4.58/2.93 N·m; q_θ = 0.001:
2.63/5.49/12.05; q_T,ISG = 300, q_θ = 0.01: 2.59/5.34/15.59; q_T,ISG = 10: 4.66/4.62/2.50.
Retuned once the model carried the ISG's drag (DrivetrainModel.isg_damping), which had been an
ISG-side torque error of ~1 N·m that a loose q_T,ISG let the ISG speed absorb: 15 drivetrains,
first start, mean RMSE % of the peak clean / noisy (8 seeds): (q_T,ISG, q_θ) = (100, 0.01)
0.69 / 1.54; (50, 0.01) 0.87 / 1.37 (chosen); (30, 0.01) 1.07 / 1.31; (200, 0.01) 0.64 / 1.84;
(100, 0.03) 0.83 / 1.37 (but the clean resonance max 1.02 → 1.07 %); (100, 0.003) 0.66 / 1.76;
(70, 0.02) 0.86 / 1.35; (50, 0.005) 0.80 / 1.46.  Default drivetrain, three starts, 0.4 / 0.8 s
idle, clean: q_T,ISG = 100 1.60/3.67/4.07 and 1.60/4.94/3.35 N·m; 50 1.84/3.11/5.88 and
1.84/4.30/3.02 (noisy, seed 1: 4.72/3.55/7.97, 4.72/4.64/2.72 → 4.38/3.10/5.55, 4.38/3.68/2.68).
"""
from __future__ import annotations

import copy
import math
from bisect import bisect_right
from dataclasses import dataclass

import numpy as np

from .discrete import discretised, path_form, segment_damping, segment_model, step_form, transition
from .model import DrivetrainModel

RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
SUBSTEPS = 4
# The lash anchor's ISG-side torque is an average acceleration over at least this span: the
# teeth's impact as the lash closes decelerates the ISG for a few ms, and over one 5 ms interval
# (200 Hz) it read −200 N·m where the chain carried −37 (the anchor then put θ̂ deep in damper
# stage 2 and the start's RMSE went from 5 to 36 N·m).  One 10 ms interval at 100 Hz, as before.
ANCHOR_SPAN_S = 0.01
# …and its converse (_unload) over at least this span, two intervals at any rate: the impact as
# the teeth close reads as a near-zero torque over one span that straddles it (at 200 Hz over
# 10 ms it moved θ̂ back into the gap after contact: RMSE 3.2 → 13.9 N·m)
UNLOAD_SPAN_S = 0.02


@dataclass(frozen=True)
class EskfTuning:
    q_disturbance: float = 2.5e6     # (N·m)²/s, random-walk density of f
    q_torque: float = 300.0          # (N·m)²/s, model-error torque on J_ICE
    q_torque_isg: float = 50.0       # (N·m)²/s, model-error torque on J_ISG
    q_twist: float = 1e-2            # rad²/s, kinematic model error of θ̇ (e.g. a wrong gear ratio)
    speed_sigma_rpm: float = 0.5     # measurement noise σ of each speed
    discretisation: str = "exact"    # exact | euler
    speed_model: str = "mean"        # mean | point
    torque_limit_nm: float = 1500.0  # |T̂_shf| beyond this is not physical: θ̂ is held at the limit
    lash_anchor_nm: float = 40.0     # in the gap while the ISG side carries more than this: re-anchor θ̂
    unloaded_nm: float = 10.0        # loaded θ̂, but the ISG side carries less than this while …
    unloaded_push_nm: float = 30.0   # … the ISG pushes with more (i·T_ISG): θ̂ goes into the gap

    def __post_init__(self):
        if self.discretisation not in ("exact", "euler"):
            raise ValueError("discretisation must be 'exact' or 'euler'")
        if self.speed_model not in ("mean", "point"):
            raise ValueError("speed_model must be 'mean' or 'point'")
        if min(self.q_disturbance, self.q_torque, self.q_twist, self.speed_sigma_rpm) <= 0:
            raise ValueError("noise densities must be positive")


class Eskf:
    """`step(ts, isg_torque, engine_speed, isg_speed)`: speeds in rad/s, torque in N·m, ts in s.

    Names follow filterpy: x, P, Q, R, K, y (innovation), S; x_prior/x_post after each step.
    """

    def __init__(self, model: DrivetrainModel, tuning: EskfTuning = EskfTuning()):
        self.tuning = tuning
        sigma = tuning.speed_sigma_rpm / RPM_PER_RAD_S
        self.R = np.eye(2) * sigma ** 2
        self.H = np.zeros((2, 6))
        if tuning.speed_model == "mean":
            self.H[0, 4] = self.H[1, 5] = 1.0
        else:
            self.H[0, 0] = self.H[1, 1] = 1.0
        self._measured = (4, 5) if tuning.speed_model == "mean" else (0, 1)    # the states H reads
        self._hsl = slice(self._measured[0], self._measured[1] + 1)
        self._r = sigma ** 2
        # the update's buffers: J = [I − K H | K] and blockdiag(P, R) of the Joseph product
        # J·blockdiag(P, R)·Jᵀ, Jᵀ, the views the step writes I − K₄ (where H reads), K₄ and P into,
        # P Hᵀ (P's columns that H reads), S⁻¹
        jac, big = np.eye(4, 8), np.zeros((8, 8))
        big[6:, 6:] = self.R
        self._buffers = (jac, jac.T, big, jac[:, self._hsl], jac[:, 6:], big[:6, :6], big[:6, self._hsl],
                         np.empty((2, 2)))
        self._half = np.full((4, 4), 0.5)   # (an array operand: 0.5·X costs less than with the scalar)
        # I's columns where H reads, from which the step subtracts K₄: zeros for mean speeds (H reads
        # the speed states 4, 5, outside the kept block), I's own columns for point speeds (0, 1)
        self._jac_h_identity = np.eye(4, 8)[:, self._hsl].copy()
        self._h_in_block = bool(self._jac_h_identity.any())
        self._qc = np.diag([tuning.q_torque, tuning.q_torque_isg, tuning.q_disturbance, tuning.q_twist])
        self.set_model(model)
        self.reset()

    def set_model(self, model: DrivetrainModel) -> None:
        """Switch to another parameter set (e.g. the learned one); the estimate is kept."""
        self.model = model
        self._segments = model.segments()
        self._bounds = [s[1] for s in self._segments[:-1]]
        # ascending bounds (any physical model): the segment is a bisection, as the loop would find it
        self._bounds_sorted = all(a <= b for a, b in zip(self._bounds, self._bounds[1:]))
        # per segment (slope, offset, C_s): the chain torque T(θ) + C_s·θ̇ without re-deriving C_s
        self._chain = [(slope, offset, segment_damping(model, slope)) for _, _, slope, offset in self._segments]
        # the matrices this filter uses, one lookup by the exact interval per step (computed, or
        # taken from the ones every filter of the process shares, ecu.discrete, on first use)
        self._steps_by_ts: dict = {}   # ts → per segment, _step_matrices(seg, ts) (None until used)
        self._subs_by_h: dict = {}     # h → per segment, _matrices(seg, h) (None until used)
        self._spans: dict = {}         # ts → (ANCHOR_SPAN_S, UNLOAD_SPAN_S) in intervals
        self._last_ts = None           # the last step's interval, and its _steps_by_ts list and spans
        self._last_steps = self._last_spans = None

    @property
    def x(self) -> np.ndarray:
        """[ω_ICE, ω_ISG, θ_shf, f]: a view of the step's input vector [x; T_ISG; 1]."""
        return self._v[:4]

    @x.setter
    def x(self, value) -> None:
        self._v[:4] = value

    def reset(self, engine_speed: float = 0.0, isg_speed: float = 0.0, twist: float = 0.0) -> None:
        self._v = np.zeros(6)
        self._v[5] = 1.0
        self._v[0], self._v[1], self._v[2] = engine_speed, isg_speed, twist
        sigma_w = 20.0 / RPM_PER_RAD_S
        self.P = np.diag([sigma_w ** 2, sigma_w ** 2, 0.05 ** 2, 200.0 ** 2])
        self.x_prior = self.x_post = np.concatenate([self.x, [engine_speed, isg_speed]])
        self.y = np.zeros(2)
        self.nis = 2.0
        self.saturated = 0
        self.saturated_steps = 0
        self.anchors = 0
        self._isg_history: list = []

    def widen_twist(self, sigma_rad: float) -> None:
        """Add σ² to the twist variance (e.g. the lash position is unknown when cranking begins)."""
        self.P[2, 2] += sigma_rad ** 2

    def warm(self, ts: float) -> None:
        """Precompute the matrices of every segment for interval ts (keeps scipy off the tick)."""
        steps, subs = self._per_segment(self._steps_by_ts, ts), self._per_segment(self._subs_by_h, ts / SUBSTEPS)
        for seg in range(len(self._segments)):
            steps[seg] = self._step_matrices(seg, ts)
            subs[seg] = self._matrices(seg, ts / SUBSTEPS)

    def segment(self, theta: float) -> int:
        """Index of the chain segment of twist θ (rad): the first whose upper bound exceeds θ
        (the last for NaN)."""
        if self._bounds_sorted:
            return bisect_right(self._bounds, theta)
        for k, bound in enumerate(self._bounds):
            if theta < bound:
                return k
        return len(self._bounds)

    def _per_segment(self, table: dict, h: float) -> list:
        """The list in `table` (_steps_by_ts or _subs_by_h) of interval h (s): per segment its
        matrices, None until first used; one lookup by the exact interval per step."""
        mats = table.get(h)
        if mats is None:
            if len(table) > 64:
                table.clear()
            mats = table[h] = [None] * len(self._segments)
        return mats

    def _matrices(self, seg: int, h: float):
        """Φ, Γ, Q of segment seg over h (s), and Φᵀ (ecu.discrete.discretised)."""
        _, _, slope, offset = self._segments[seg]
        a, b, g = segment_model(self.model, slope, offset)
        return discretised(a, b, g, self._qc, h, self.tuning.discretisation)

    def _step_matrices(self, seg: int, ts: float):
        """One whole step's Φ, Γ, Q in the form the step uses (ecu.discrete.step_form)."""
        return step_form(self._matrices(seg, ts), ts)

    def _predict(self, ts: float, isg_torque: float, n_sub: int, scale: float | None = None):
        """The prediction (s, p) over ts in n_sub sub-steps, each on the segment of the twist at
        its start (s = [x; ξ], p its 6×6 covariance).  The mean by the sub-steps (one product
        each: ecu.discrete.transition); the covariance in one product from the composition of
        the path of segments they took (ecu.discrete.path_form).
        scale: the interval (s) over which the integrals ξ become mean speeds (ξ/scale), or None."""
        z = np.zeros(8)                    # [x; ξ; T_ISG; 1], ξ from 0
        z[:4] = self.x
        z[6], z[7] = isg_torque, 1.0
        h = ts / n_sub
        by_segment = self._per_segment(self._subs_by_h, h)
        path = []
        for _ in range(n_sub):
            seg = self.segment(z.item(2))
            mats = by_segment[seg]
            if mats is None:
                mats = by_segment[seg] = self._matrices(seg, h)
            path.append(mats)
            z = transition(mats).dot(z)
        phi4, q, phi4_t = path_form(path, scale)
        p = phi4.dot(self.P).dot(phi4_t)
        p += q
        s = z[:6]
        if scale is not None:
            s[4:] /= scale
        return s, p

    def predict(self, ts: float, isg_torque: float) -> None:
        """Advance over ts without a measurement (a lost sample): x and P only."""
        s, p = self._predict(ts, isg_torque, SUBSTEPS)
        self.x = s[:4]
        self.P = 0.5 * (p[:4, :4] + p[:4, :4].T)

    def step(self, ts: float, isg_torque: float, engine_speed: float, isg_speed: float) -> None:
        """Predict over ts with the interval's mean ISG torque, then update with the speeds; a
        NaN speed (its frame lost) is left out of the update.

        Within one chain segment (the usual case) the prediction is s = M·[x; T_ISG; 1] and
        p = Φ₄·P·Φ₄ᵀ + Q with the mean-speed scaling folded into the cached matrices
        (_step_matrices); across a segment boundary it is split into SUBSTEPS sub-steps."""
        v = self._v
        segment = self.segment
        seg0 = segment(v.item(2))
        if ts != self._last_ts:                 # (the input cycle: one lookup per change, not per step)
            self._last_ts, self._last_steps = ts, self._per_segment(self._steps_by_ts, ts)
            self._last_spans = self._spans_of(ts)
        by_segment = self._last_steps
        mats = by_segment[seg0]
        if mats is None:
            mats = by_segment[seg0] = self._step_matrices(seg0, ts)
        m, phi4, q, phi4_t = mats
        v[4] = isg_torque
        s = m.dot(v)
        jac, jac_t, big, jac_h, jac_r, big_p, big_ph, s_inv = self._buffers
        if segment(s.item(2)) != seg0:
            s, p = self._predict(ts, isg_torque, SUBSTEPS, scale=ts)
        else:
            p = phi4.dot(self.P).dot(phi4_t)
            p += q
        self.x_prior = s
        isfinite = math.isfinite
        if isfinite(engine_speed) and isfinite(isg_speed):             # both measured
            ia, ib = self._measured
            r = self._r
            # (Python floats: the same IEEE arithmetic as numpy's scalars, without their overhead)
            y0, y1 = engine_speed - s.item(ia), isg_speed - s.item(ib)
            a, b, d = p.item(ia, ia) + r, p.item(ia, ib), p.item(ib, ib) + r
            det = a * d - b * b
            # −S⁻¹ (2×2), so that the product below is −K (the signs are exact; see the Joseph form)
            s_inv[0, 0], s_inv[0, 1], s_inv[1, 0], s_inv[1, 1] = -d / det, b / det, b / det, -a / det
            big_p[...] = p
            minus_k = big_ph.dot(s_inv)                 # −K = −P Hᵀ S⁻¹
            self.y = np.array((y0, y1))
            self.nis = float((y0 * (d * y0 - b * y1) + y1 * (a * y1 - b * y0)) / det)
            s = s - minus_k.dot(self.y)                 # x + K y (a new array: x_prior stays the prior)
            # Joseph form, (I − K H) P (I − K H)ᵀ + K R Kᵀ, of the 4×4 block that is kept, as one
            # product J·blockdiag(P, R)·Jᵀ with J = [I − K H | −K]: the sign of J's R columns does not
            # change the product (blockdiag(P, R) does not couple them to the rest), and with it
            # both parts of J are copies of −K (H reads the two states of _hsl; the identity's
            # columns there are 0 for mean speeds, and np.add is 1 µs against 0.2 for a copy)
            minus_k4 = minus_k[:4]
            if self._h_in_block:
                np.add(self._jac_h_identity, minus_k4, out=jac_h)
            else:
                jac_h[...] = minus_k4
            jac_r[...] = minus_k4
            p4 = jac.dot(big).dot(jac_t)
            self.x_post = s
            v[:4] = s[:4]
            # ½·(P + Pᵀ), the same bits as 0.5 * (p4 + p4.T): adding a contiguous copy of the
            # transpose is cheaper than adding the strided view (4 × 4: 0.7 against 1.8 µs)
            p4 += p4.T.copy()
            p4 *= self._half
            self.P = p4
        else:
            z = np.array((engine_speed, isg_speed))
            seen = np.isfinite(z)
            if not seen.any():      # nothing measured: the prediction stands
                self.x_post = s
                v[:4] = s[:4]
                self.P = 0.5 * (p[:4, :4] + p[:4, :4].T)
                self._isg_history = []
                return
            # one speed lost: update with the other (scalar innovation)
            hm, r = self.H[seen], self.R[np.ix_(seen, seen)]
            self.y = z[seen] - hm @ s
            s_inv = 1.0 / (hm @ p @ hm.T + r)
            k = p @ hm.T @ s_inv                        # K = P Hᵀ S⁻¹
            self.nis = float(self.y @ s_inv @ self.y)
            s = s + k @ self.y
            ikh = np.eye(6) - k @ hm
            p = ikh @ p @ ikh.T + k @ r @ k.T           # Joseph form
            self.x_post = s
            v[:4] = s[:4]
            self.P = 0.5 * (p[:4, :4] + p[:4, :4].T)
        seg = self._limit_twist()
        if isfinite(isg_speed) and isfinite(isg_torque):
            self._check_lash(ts, isg_torque, isg_speed, seg, self._last_spans)
        else:
            self._isg_history = []

    def dry_step(self, ts: float, isg_torque: float, engine_speed: float, isg_speed: float) -> None:
        """`step` on a scratch copy of the filter: this filter's estimate and counters are left as
        they are; the matrices it would use are the same objects (and filled where missing)."""
        scratch = copy.copy(self)
        scratch._v, scratch.P, scratch._isg_history = self._v.copy(), self.P.copy(), list(self._isg_history)
        scratch.step(ts, isg_torque, engine_speed, isg_speed)

    @property
    def mean_speeds(self) -> tuple[float, float]:
        """Posterior mean speeds over the last interval (ω̄_ICE, ω̄_ISG), rad/s: the estimate of a
        lost speed."""
        w_ice, w_isg = self.x_post[4:6].tolist()
        return w_ice, w_isg

    def _spans_of(self, ts: float) -> tuple[int, int]:
        """(ANCHOR_SPAN_S, UNLOAD_SPAN_S) in intervals of ts (s)."""
        spans = self._spans.get(ts)
        if spans is None:
            spans = self._spans[ts] = (max(1, round(ANCHOR_SPAN_S / ts)), max(2, round(UNLOAD_SPAN_S / ts)))
        return spans

    def _check_lash(self, ts: float, isg_torque: float, isg_speed: float, seg: int, spans=None) -> None:
        """Where the teeth are in the lash, from the ISG side.  Inside the backlash gap the chain
        torque does not depend on θ, so no innovation can move θ̂ (zero Jacobian): a wrong flank
        at crank start would persist.  When θ̂ is in the gap but the ISG side clearly carries
        torque, T = i·(J_ISG·ω̇_ISG − T_ISG) from the mean speeds ANCHOR_SPAN_S apart (and the
        mean torque between), θ̂ is re-anchored on the characteristic at that torque.  Outside
        the gap, the converse check (_unload).  seg: θ̂'s segment; spans: _spans_of(ts)."""
        span, long_span = spans or self._spans_of(ts)
        history = self._isg_history
        history.append((isg_speed, isg_torque))
        if len(history) > long_span + 1:
            del history[0]
        if self._chain[seg][0] != 0.0:
            if len(history) == long_span + 1:
                self._unload(*self._implied_over(long_span, ts))
            return
        if len(history) < span + 1:
            return
        implied, _ = self._implied_over(span, ts)
        if abs(implied) < self.tuning.lash_anchor_nm:
            return
        for a, b, slope, offset in self._segments:
            if slope > 0:
                th = (implied - offset) / slope
                if a <= th <= b:
                    self._v[2] = th
                    self.P[2, 2] = max(self.P[2, 2], (0.2 * abs(implied) / slope) ** 2)
                    self.anchors += 1
                    return

    def _implied_over(self, n: int, ts: float) -> tuple[float, float]:
        """(ISG-side chain torque, mean T_ISG) over the last n intervals of ts (s) in the ISG
        history, N·m."""
        history, m = self._isg_history, self.model
        mean_u = sum([h[1] for h in history[-n:]]) / n
        return m.gear_ratio * (m.inertia_isg * (history[-1][0] - history[-n - 1][0]) / (n * ts) - mean_u), mean_u

    def _unload(self, implied: float, isg_torque: float) -> None:
        """The converse of the anchor: θ̂ says the teeth are loaded, but the ISG accelerates as if
        nothing held it (the ISG side carries < unloaded_nm while it pushes with more than
        unloaded_push_nm): the teeth are crossing the gap.  After a run-down they may rest on the
        far flank, which θ̂ (reset on the flank of the last torque) cannot know; θ̂ then goes to the
        gap's edge on the flank the push drives them to (the chain then carries T ≈ −i·T_ISG),
        with the gap's half-width as σ.  Default plant, 3 starts with 0.8 s idle: third start's
        RMSE 9.32 → 3.64 N·m with the true parameters (9.81 → 4.20 learned); 5 drivetrains × 4
        idle times (0.3-1.2 s), starts 2-3: 2.06 → 1.88 % of the peak (noisy 2.39 → 2.32 %); the
        15 drivetrains' first starts unchanged."""
        t = self.tuning
        if abs(implied) >= t.unloaded_nm or abs(isg_torque) * self.model.gear_ratio <= t.unloaded_push_nm \
                or abs(self.shaft_torque(self.x[2])) <= t.lash_anchor_nm:
            return
        for a, b, slope, _ in self._segments:
            if slope == 0.0:
                self.x[2] = a if isg_torque > 0 else b
                self.P[2, 2] = max(self.P[2, 2], (0.5 * (b - a)) ** 2)
                self.anchors += 1
                return

    def _limit_twist(self) -> int:
        """Hold θ̂ where |T_shf| = torque_limit; returns θ̂'s segment then.  A model that
        contradicts the sensors (a gear ratio 20 % off makes ω_ISG/i disagree with ω_ICE by 20 %,
        so the twist integral runs away at ~25 rad/s at idle) otherwise drives the estimate to
        10⁴ N·m; held, it stays bounded and `saturated_steps` says the estimate is not to be
        trusted."""
        theta = self._v.item(2)
        seg = self.segment(theta)
        slope, offset, _ = self._chain[seg]
        torque = slope * theta + offset             # shaft_torque(θ̂)
        if abs(torque) <= self.tuning.torque_limit_nm:
            if self.saturated:
                self.saturated -= 1
            return seg
        lo = -math.inf
        target = math.copysign(self.tuning.torque_limit_nm, torque)
        for a, b, slope, offset in self._segments:
            if slope > 0:
                th = (target - offset) / slope
                if a <= th <= b:
                    lo = th
        if math.isfinite(lo):
            self._v[2] = lo
        self.saturated = 50
        self.saturated_steps += 1
        return self.segment(self._v.item(2))

    @property
    def valid(self) -> bool:
        """False while the twist estimate sits at (or recently left) the physical limit."""
        return self.saturated == 0

    def shaft_torque(self, theta: float) -> float:
        slope, offset, _ = self._chain[self.segment(theta)]
        return slope * theta + offset

    @property
    def damper_torque(self) -> float:
        """T̂_shf = T(θ̂) + C·(ω̂_ICE − ω̂_ISG/i), N·m (eq. 13 with the damper's damping, see `ecu.discrete.damped`)."""
        v = self._v
        theta = float(v[2])
        slope, offset, c = self._chain[self.segment(theta)]
        torque = slope * theta + offset
        if c:
            torque += c * (float(v[0]) - float(v[1]) / self.model.gear_ratio)
        return torque

    def torques(self) -> tuple[float, float]:
        """(damper_torque, spring_torque), N·m, from one segment lookup."""
        w_ice, w_isg, theta = self._v.tolist()[:3]
        slope, offset, c = self._chain[self.segment(theta)]
        spring = slope * theta + offset
        return (spring + c * (w_ice - w_isg / self.model.gear_ratio) if c else spring), spring

    @property
    def spring_torque(self) -> float:
        """T(θ̂), N·m: the elastic part of the damper torque (what the resonance search uses: the
        viscous part C·θ̇ carries the speed sensors' noise, differentiated)."""
        return self.shaft_torque(float(self._v[2]))

    @property
    def disturbance(self) -> float:
        """f̂, N·m."""
        return float(self.x[3])
