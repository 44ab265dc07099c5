"""6-DOF drivetrain model, eq. (1)-(5): matrices, nonlinear elements, modal analysis, 2-DOF reduction.

Coordinates φ1…φ6 (rad): engine, primary flywheel, secondary flywheel, engine-side shaft,
motor-side shaft, ISG rotor.  Each connection is a spring-damper on a twist G·φ:
    s12: φ1 − φ2     s23 (damper): φ2 − φ3     s34: φ3 − φ4
    s45 (gear mesh): φ4 − φ5/i   (so in mesh ω5 = i·ω4)     s56: φ5 − φ6
Its torque T acts as the generalised force −Gᵀ·T.  K = Σ k·GᵀG is the paper's stiffness matrix
of eq. (4) (the printed one has K45·i where the kinematics give K45/i; the matrix here is
derived from the twists and is symmetric).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import Drivetrain

N_DOF = 6
ENGINE, PRIMARY, SECONDARY, SHAFT_ENGINE, SHAFT_MOTOR, ISG = range(N_DOF)


def twist_vectors(dt: Drivetrain) -> dict[str, np.ndarray]:
    """Row vectors G with twist = G·φ for each connection."""
    e = np.eye(N_DOF)
    return {
        "s12": e[0] - e[1],
        "s23": e[1] - e[2],
        "s34": e[2] - e[3],
        "s45": e[3] - e[4] / dt.gear_ratio,
        "s56": e[4] - e[5],
    }


def inertia_matrix(dt: Drivetrain) -> np.ndarray:
    return np.diag(dt.inertias)


def damper_stiffness(dt: Drivetrain, stage: int) -> float:
    if stage not in (1, 2):
        raise ValueError("damper stage is 1 or 2")
    return dt.K23_stage1 if stage == 1 else dt.K23_stage2


def stiffness_matrix(dt: Drivetrain, stage: int = 2, gear_engaged: bool = True) -> np.ndarray:
    """K of eq. (4) for damper stage 1 or 2 (gear in mesh unless told otherwise)."""
    g = twist_vectors(dt)
    k = {"s12": dt.K12, "s23": damper_stiffness(dt, stage), "s34": dt.K34,
         "s45": dt.K45 if gear_engaged else 0.0, "s56": dt.K56}
    return sum(k[n] * np.outer(g[n], g[n]) for n in g)


def damping_matrix(dt: Drivetrain, gear_engaged: bool = True) -> np.ndarray:
    g = twist_vectors(dt)
    c = {"s12": dt.C12, "s23": dt.C23, "s34": dt.C34,
         "s45": dt.C45 if gear_engaged else 0.0, "s56": dt.C56}
    out = sum(c[n] * np.outer(g[n], g[n]) for n in g)
    out[ENGINE, ENGINE] += dt.Ce1
    out[ISG, ISG] += dt.Ce6
    return out


def damper_torque(dt: Drivetrain, twist: float) -> float:
    """Spring torque of the two-stage damper, N·m (continuous piecewise-linear law).

    |θ| ≤ θd: K1·θ;  |θ| > θd: sign(θ)·(K1·θd + K2·(|θ| − θd)).  The printed eq. (2) is garbled
    (it mixes φ1 − φ2 into the damper law); this is the continuous curve of Fig. 4.
    """
    theta_d = dt.damper_limit_angle
    if abs(twist) <= theta_d:
        return dt.K23_stage1 * twist
    sign = 1.0 if twist > 0 else -1.0
    return sign * (dt.K23_stage1 * theta_d + dt.K23_stage2 * (abs(twist) - theta_d))


def mesh_torque(dt: Drivetrain, twist: float) -> float:
    """Spring torque of the gear mesh with backlash, eq. (3) made continuous: 0 inside ±θg."""
    gap = dt.backlash_angle
    if abs(twist) <= gap:
        return 0.0
    return dt.K45 * (twist - gap if twist > 0 else twist + gap)


def natural_frequencies(dt: Drivetrain, stage: int = 2) -> np.ndarray:
    """Undamped natural frequencies (Hz) of J⁻¹K, ascending; the first is the rigid-body 0."""
    w2 = np.linalg.eigvals(np.linalg.solve(inertia_matrix(dt), stiffness_matrix(dt, stage)))
    return np.sort(np.sqrt(np.clip(w2.real, 0.0, None))) / (2 * np.pi)


@dataclass(frozen=True)
class Mode:
    natural_frequency_hz: float   # undamped, |λ|/2π
    damping_ratio: float          # −Re λ / |λ|
    damped_frequency_hz: float    # Im λ / 2π


def damped_modes(dt: Drivetrain, stage: int = 2) -> list[Mode]:
    """Oscillatory modes of the damped linear model (gear in mesh), ascending."""
    jinv = np.linalg.inv(inertia_matrix(dt))
    a = np.block([[np.zeros((N_DOF, N_DOF)), np.eye(N_DOF)],
                  [-jinv @ stiffness_matrix(dt, stage), -jinv @ damping_matrix(dt)]])
    lam = np.linalg.eigvals(a)
    lam = lam[lam.imag > 1e-6]
    modes = [Mode(abs(v) / (2 * np.pi), -v.real / abs(v), v.imag / (2 * np.pi)) for v in lam]
    return sorted(modes, key=lambda m: m.natural_frequency_hz)


def drivetrain_mode(dt: Drivetrain, stage: int = 2) -> Mode:
    """The torsional-damper mode (the paper's "second order"): lowest oscillatory mode."""
    return damped_modes(dt, stage)[0]


def critical_speeds_rpm(dt: Drivetrain, order: float = 2.0, stage: int = 2) -> np.ndarray:
    """Engine speeds at which the excitation order meets a natural frequency, eq. (5): 60·f/ν."""
    f = natural_frequencies(dt, stage)[1:]
    return 60.0 * f / order


@dataclass(frozen=True)
class ReducedParams:
    """Parameters of the 2-DOF observer model, eq. (6)."""

    keq: float          # N·m/rad, referred to the engine-side twist θ_shf
    gear_ratio: float
    inertia_isg: float  # kg·m², referred to the ISG (motor) speed
    inertia_ice: float  # kg·m²

    @property
    def natural_frequency_hz(self) -> float:
        """ω_n² = Keq·(1/J_ICE + 1/(i²·J_ISG)) — the eigenfrequency of eq. (6).

        The paper's eq. (25), ω_n² = Keq/(J_ICE + i²·J_ISG), is not the eigenfrequency of its
        own model (with Table 3's values it gives 14.6 Hz where eq. (6) has 29.7 Hz).
        """
        i = self.gear_ratio
        w2 = self.keq * (1.0 / self.inertia_ice + 1.0 / (i * i * self.inertia_isg))
        return float(np.sqrt(w2) / (2 * np.pi))

    def scaled(self, keq=1.0, inertia_isg=1.0, gear_ratio=1.0, inertia_ice=1.0) -> "ReducedParams":
        return ReducedParams(self.keq * keq, self.gear_ratio * gear_ratio,
                             self.inertia_isg * inertia_isg, self.inertia_ice * inertia_ice)

    def as_dict(self) -> dict:
        return {"keq": self.keq, "gear_ratio": self.gear_ratio,
                "inertia_isg": self.inertia_isg, "inertia_ice": self.inertia_ice}


def reduce_to_2dof(dt: Drivetrain, stage: int = 2) -> ReducedParams:
    """Eq. (6) with the gear reflection done right.

    J_ICE = J1 + J2;  J_ISG = (J3 + J4)/i² + J5 + J6  (J3, J4 turn at ω_ISG/i, so their kinetic
    energy is ½·(J3+J4)·(ω_ISG/i)²; the paper prints J4·i²);
    1/Keq = 1/K12 + 1/K23 + 1/K34 + 1/K45 + 1/(i²·K56): the motor shaft carries T/i and twists
    by i·θ on the motor side, so it is i²·K56 stiff seen from the engine side (the paper prints
    i²/K56, which is 0.33 % off for the defaults and 22 % for K56 = 1e4).
    Consistent with θ̇_shf = ω_ICE − ω_ISG/i and J_ISG·ω̇_ISG − Keq·θ_shf/i = T_ISG.
    """
    i = dt.gear_ratio
    compliance = (1 / dt.K12 + 1 / damper_stiffness(dt, stage) + 1 / dt.K34 + 1 / dt.K45
                  + 1 / (i * i * dt.K56))
    return ReducedParams(keq=1.0 / compliance, gear_ratio=i,
                         inertia_isg=(dt.J3 + dt.J4) / i ** 2 + dt.J5 + dt.J6,
                         inertia_ice=dt.J1 + dt.J2)


def solve_unknowns(dt: Drivetrain, f_stage1_hz: float = 13.64, f_stage2_hz: float = 14.53) -> Drivetrain:
    """Solve J3 (stage-2 frequency) then K23_stage1 (stage-1 frequency): how the defaults were made."""
    from dataclasses import replace

    from scipy.optimize import brentq

    j3 = brentq(lambda j: natural_frequencies(replace(dt, J3=j), 2)[1] - f_stage2_hz, 1e-4, 10.0)
    dt = replace(dt, J3=j3)
    k1 = brentq(lambda k: natural_frequencies(replace(dt, K23_stage1=k), 1)[1] - f_stage1_hz,
                1.0, dt.K23_stage2)
    return replace(dt, K23_stage1=k1)


def describe(dt: Drivetrain) -> dict:
    """The `python -m plant --describe` numbers."""
    red = reduce_to_2dof(dt, 2)
    mode = drivetrain_mode(dt, 2)
    return {
        "natural_frequencies_hz": {"stage1": natural_frequencies(dt, 1).tolist(),
                                   "stage2": natural_frequencies(dt, 2).tolist()},
        "critical_speed_rpm": float(critical_speeds_rpm(dt, 2.0, 2)[0]),
        "drivetrain_mode": {"natural_frequency_hz": mode.natural_frequency_hz,
                            "damping_ratio": mode.damping_ratio},
        "reduced": red.as_dict(),
        "reduced_natural_frequency_hz": red.natural_frequency_hz,
    }
