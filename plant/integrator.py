"""Fixed-step integrator for the piecewise-linear 6-DOF drivetrain (pure numerics, no I/O).

The damper (two stiffness stages) and the gear mesh (backlash) make the system piecewise
affine: inside each of the 3×3 regimes (damper stage −/1/+, gear −flank/gap/+flank) it is
    ẋ = A_r·x + B·u + b_r,   x = [φ1…φ6, ω1…ω6],  u = [T_ICE, T_ISG]  (N·m).
Each regime is discretised exactly for a zero-order-held input with one matrix exponential of
the augmented matrix [[A_r, B, b_r], [0, 0, 0]] (Van Loan), so the stiff high modes (up to
1.7 kHz for the defaults) cost nothing in stability.  A step whose end lies in another regime
is redone as `SUBSTEPS` sub-steps, so a regime change is located to step/SUBSTEPS.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from .model import N_DOF, damping_matrix, inertia_matrix, twist_vectors
from .params import Drivetrain

N_STATE = 2 * N_DOF
SUBSTEPS = 16


def _regime_system(dt: Drivetrain, damper_region: int, gear_region: int):
    """A (12×12), B (12×2), b (12) of one regime."""
    g = twist_vectors(dt)
    k23 = dt.K23_stage1 if damper_region == 0 else dt.K23_stage2
    # affine offsets of the spring laws (continuous piecewise-linear, see model.damper_torque)
    damper_offset = damper_region * (dt.K23_stage1 - dt.K23_stage2) * dt.damper_limit_angle
    k45 = 0.0 if gear_region == 0 else dt.K45
    mesh_offset = -gear_region * dt.K45 * dt.backlash_angle
    stiff = (dt.K12 * np.outer(g["s12"], g["s12"]) + k23 * np.outer(g["s23"], g["s23"])
             + dt.K34 * np.outer(g["s34"], g["s34"]) + k45 * np.outer(g["s45"], g["s45"])
             + dt.K56 * np.outer(g["s56"], g["s56"]))
    damp = damping_matrix(dt, gear_engaged=gear_region != 0)
    force_offset = -(g["s23"] * damper_offset + g["s45"] * mesh_offset)
    jinv = np.linalg.inv(inertia_matrix(dt))
    a = np.zeros((N_STATE, N_STATE))
    a[:N_DOF, N_DOF:] = np.eye(N_DOF)
    a[N_DOF:, :N_DOF] = -jinv @ stiff
    a[N_DOF:, N_DOF:] = -jinv @ damp
    b = np.zeros((N_STATE, 2))
    b[N_DOF + 0, 0] = 1.0 / dt.J1
    b[N_DOF + 5, 1] = 1.0 / dt.J6
    offset = np.zeros(N_STATE)
    offset[N_DOF:] = jinv @ force_offset
    return a, b, offset


def _discretise(a, b, offset, h):
    n = N_STATE
    m = np.zeros((n + 3, n + 3))
    m[:n, :n] = a
    m[:n, n:n + 2] = b
    m[:n, n + 2] = offset
    return expm(m * h)[:n, :]          # maps [x; u; 1] → x(t + h)


class Integrator:
    """Steps the drivetrain state by `step_s` with torques held over the step."""

    def __init__(self, dt: Drivetrain, step_s: float):
        if not step_s > 0:
            raise ValueError("step must be positive")
        self.dt = dt
        self.step_s = step_s
        self.inv_ratio = 1.0 / dt.gear_ratio
        self._full = []
        self._sub = []
        for d in (-1, 0, 1):
            for g in (-1, 0, 1):
                sysm = _regime_system(dt, d, g)
                self._full.append(_discretise(*sysm, step_s))
                self._sub.append(_discretise(*sysm, step_s / SUBSTEPS))
        self.v = np.zeros(N_STATE + 3)   # [x; u; 1]
        self.v[-1] = 1.0
        self.switches = 0                # steps that needed sub-stepping

    @property
    def x(self) -> np.ndarray:
        return self.v[:N_STATE]

    def set_state(self, angles, speeds) -> None:
        self.v[:N_DOF] = angles
        self.v[N_DOF:N_STATE] = speeds

    def regime(self, x) -> int:
        theta_damper = x[1] - x[2]
        theta_mesh = x[3] - x[4] * self.inv_ratio
        limit, gap = self.dt.damper_limit_angle, self.dt.backlash_angle
        d = 0 if -limit <= theta_damper <= limit else (1 if theta_damper > 0 else -1)
        g = 0 if -gap <= theta_mesh <= gap else (1 if theta_mesh > 0 else -1)
        return (d + 1) * 3 + (g + 1)

    def step(self, engine_torque: float, isg_torque: float) -> None:
        v = self.v
        v[N_STATE] = engine_torque
        v[N_STATE + 1] = isg_torque
        r = self.regime(v)
        new = self._full[r] @ v
        if self.regime(new) == r:
            v[:N_STATE] = new
            return
        self.switches += 1
        for _ in range(SUBSTEPS):
            v[:N_STATE] = self._sub[self.regime(v)] @ v
