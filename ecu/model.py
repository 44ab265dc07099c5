"""The ECU's 2-DOF observer model, eq. (6), and its shaft (chain) characteristic.

Learned parameters: Keq (N·m/rad, stage-2 stiffness of the whole chain, engine-side twist),
gear ratio i, J_ISG (kg·m², referred to the ISG speed), J_ICE (kg·m²).

Design data that the ECU is configured with and does not learn: the gear backlash θg, the
damper's two stages (K1, K2, limit θd) and its viscous damping C, all from Table 1 / the damper
drawing, and the ISG rotor's drag δ (N·m·s/rad: bearing and windage loss, δ·ω_ISG, from the
motor's loss data; the torque the ISG reports is its air-gap torque).  The drag is ~1 N·m at
3000 rpm, but left out it is an ISG-side torque error that the observer and the learning can
only put on the twist (see `isg_damping` below).  The damper torque is T(θ) + C·θ̇ while the
teeth are in contact: the plant's true damper torque includes the damping term (C·θ̇ peaks at
~15 N·m during a start), which an undamped model can only follow through the dynamics
(15-drivetrain sweep, clean, first start: RMSE 1.12 → 0.91 % of the peak, see
ecu.discrete.damped).  They give the
torque of the chain as a function of its total twist θ_shf (lash + elastic twist):
    e = dead-zone(θ_shf, θg)                     (no torque while the teeth are in the gap)
    T = Keq1·e                   for |e| ≤ e_b   (damper stage 1)
    T = sign(e)·(T_b + Keq·(|e| − e_b))  beyond  (damper stage 2)
with T_b = K1·θd, Keq1 = 1/(1/Keq − 1/K2 + 1/K1), e_b = T_b/Keq1.  The paper's model is the
linear special case T = Keq·θ (`chain="linear"`).  Why the ECU needs it: from rest the ISG
first takes up the lash, which shifts θ_shf by up to 2·θg = 0.035 rad, i.e. 55 N·m at
Keq = 1575; the disturbance f acts on the engine side only and cannot absorb it (measured on
the default start at 100 Hz: damper-torque RMSE 18.8 N·m with the linear chain, see
tools/paper/ for the current figure with the piecewise chain).
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from dbc.files import read_text_file


class ModelError(ValueError):
    """Invalid observer-model parameters (message names the file and key)."""


@dataclass(frozen=True)
class DrivetrainModel:
    keq: float = 1585.89           # N·m/rad (eq. 6 reduction of the default plant, stage 2)
    gear_ratio: float = 2.1
    inertia_isg: float = 0.0875574
    inertia_ice: float = 0.38
    backlash_angle: float = 0.0175          # θg, rad (Table 1)
    damper_limit_angle: float = 0.08        # θd, rad (Table 1)
    damper_stiffness_stage1: float = 1409.602   # N·m/rad (damper drawing)
    damper_stiffness_stage2: float = 1600.0     # N·m/rad (Table 1)
    damper_damping: float = 1.7             # N·m·s/rad, the damper's viscous damping C (damper drawing)
    # N·m·s/rad, the ISG rotor's drag δ·ω_ISG (motor loss data).  Without it (default plant, the
    # same data): the learned i is 41 ppm off (5 ppm with it), which the twist integral turns into
    # ~1 N·m at idle; damper-torque RMSE of three starts 2.35 / 3.83 / 6.27 → 1.84 / 3.11 / 5.88 N·m;
    # with δ 50 % off (0.0015 / 0.0045) 1.95 / 3.34 / 5.99 and 2.03 / 3.31 / 6.00 N·m.  Fitting δ
    # as a regressor instead is collinear with the angle terms (clean Keq 0.44 → 1.03 %, sweep).
    isg_damping: float = 0.003
    chain: str = "piecewise"                # piecewise | linear (paper)

    LEARNED = ("keq", "gear_ratio", "inertia_isg", "inertia_ice")

    def __post_init__(self):
        for f in fields(self):
            if f.name == "chain":
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ModelError(f"{f.name}: expected a finite number, got {v!r}")
            try:
                finite = math.isfinite(v)
            except OverflowError:             # an int beyond any float (a 4000-digit literal)
                raise ModelError(f"{f.name}: {_short(v)} is beyond any float") from None
            if not finite:
                raise ModelError(f"{f.name}: expected a finite number, got {v!r}")
            if v < 0 or (v == 0 and f.name in self.LEARNED + ("damper_stiffness_stage1", "damper_stiffness_stage2")):
                raise ModelError(f"{f.name}: must be > 0, got {v!r}")
        if self.chain not in ("piecewise", "linear"):
            raise ModelError(f"chain: must be 'piecewise' or 'linear', got {self.chain!r}")

    @property
    def natural_frequency_hz(self) -> float:
        """ω_n² = Keq·(1/J_ICE + 1/(i²·J_ISG)): the eigenfrequency of eq. (6).

        The paper's eq. (25) ω_n² = Keq/(J_ICE + i²·J_ISG) is not: it is the frequency of a
        single inertia J_ICE + i²J_ISG on a grounded spring.  With Table 3's values it gives
        14.6 Hz where the model of eq. (6) oscillates at 29.7 Hz.
        """
        i = self.gear_ratio
        return math.sqrt(self.keq * (1 / self.inertia_ice + 1 / (i * i * self.inertia_isg))) / (2 * math.pi)

    def stage1_keq(self) -> float:
        """Keq₁ = 1/(1/Keq − 1/K2 + 1/K1): the chain's stiffness with the damper in stage 1."""
        other = max(1.0 / self.keq - 1.0 / self.damper_stiffness_stage2, 0.0)
        return 1.0 / (other + 1.0 / self.damper_stiffness_stage1)

    def chain_damping(self, stage2: bool = True) -> float:
        """The damper's viscous damping seen on the chain's whole twist, N·m·s/rad: C·(Keq_s/K_s)².

        The damper is one Kelvin-Voigt element of a series chain (crank, damper, shaft, gear,
        motor shaft) that carries one torque T: each element twists T/K_j − C_j·Ṫ/K_j², so to
        first order in the dampings T = Keq·θ + Keq²·Σ(C_j/K_j²)·θ̇; the damper's term is
        C·(Keq_s/K_s)², K_s its stiffness in stage s.  On our plant the damper is nearly all of
        the chain's compliance (1586/1600: 0.98); on the independent simulator's drivetrains a
        soft shaft behind it takes most of the twist (share 0.09-0.42), and C·θ̇ on the whole
        twist over-stated this torque 6-100×.  The other elements' dampings are not design
        data: the learning fits them (AnalysisConfig.joint_chain_damping)."""
        if stage2:
            return self.damper_damping * min(1.0, self.keq / self.damper_stiffness_stage2) ** 2
        return self.damper_damping * min(1.0, self.stage1_keq() / self.damper_stiffness_stage1) ** 2

    def learned(self) -> dict:
        return {k: getattr(self, k) for k in self.LEARNED}

    def with_learned(self, **values) -> "DrivetrainModel":
        return replace(self, **{k: float(v) for k, v in values.items() if k in self.LEARNED})

    def scaled(self, keq=1.0, inertia_isg=1.0, gear_ratio=1.0, inertia_ice=1.0) -> "DrivetrainModel":
        return replace(self, keq=self.keq * keq, inertia_isg=self.inertia_isg * inertia_isg,
                       gear_ratio=self.gear_ratio * gear_ratio, inertia_ice=self.inertia_ice * inertia_ice)

    def segments(self) -> list[tuple[float, float, float, float]]:
        """Chain characteristic as (θ_lo, θ_hi, slope, offset): T = slope·θ + offset on [θ_lo, θ_hi)."""
        if self.chain == "linear":
            return [(-math.inf, math.inf, self.keq, 0.0)]
        g = self.backlash_angle
        other = max(1.0 / self.keq - 1.0 / self.damper_stiffness_stage2, 0.0)
        keq1 = 1.0 / (other + 1.0 / self.damper_stiffness_stage1)
        t_b = self.damper_stiffness_stage1 * self.damper_limit_angle
        e_b = t_b / keq1
        k2 = self.keq
        return [
            (-math.inf, -g - e_b, k2, -t_b + k2 * e_b + k2 * g),
            (-g - e_b, -g, keq1, keq1 * g),
            (-g, g, 0.0, 0.0),
            (g, g + e_b, keq1, -keq1 * g),
            (g + e_b, math.inf, k2, t_b - k2 * e_b - k2 * g),
        ]

    def as_dict(self) -> dict:
        return asdict(self)


MAX_FILE_BYTES = 1 << 20

# The physical range of each configured value (inclusive; unit as in DrivetrainModel): wide
# enough for any road drivetrain, narrow enough that no value reaches a float's limits in the
# observer (keq = 5e-324 divided by zero, keq = 1e308 sent 0.0 as a valid estimate).
#   real drivetrains: the independent simulator (../shared/foreign-sim) Keq 200-2000, J_ISG
#   0.01-0.1, J_ICE 0.05-0.5, i 1.8-2.7, damper K 600-2300, θd 0.08, θg 0-0.0175; our plant 1586,
#   0.088, 0.38, 2.1, K 1410/1600, θd 0.08, θg 0.0175, C 1.7, δ 0.003.
RANGES = {
    # Keq and the damper's stages: 10 N·m/rad puts the mode of 0.05 kg·m² inertias near 3 Hz,
    # 1e5 near 230 Hz, beyond any CAN speed signal's Nyquist frequency
    "keq": (10.0, 1e5),
    "damper_stiffness_stage1": (10.0, 1e5),
    "damper_stiffness_stage2": (10.0, 1e5),
    "gear_ratio": (0.2, 10.0),            # ISG : crank speed; belt drives 1.8-2.7, on the crank 1
    "inertia_isg": (1e-4, 10.0),          # kg·m², a small rotor to a heavy-duty ISG with pulley
    "inertia_ice": (1e-3, 10.0),          # kg·m², a small engine to a truck diesel with flywheel
    "backlash_angle": (0.0, 0.2),         # rad, half gap; 0.2 rad = 11° of play
    "damper_limit_angle": (0.0, 1.5),     # rad; a dual-mass flywheel's arc springs travel ≤ ~60°
    "damper_damping": (0.0, 1e3),         # N·m·s/rad; critical for Keq 1e5, J 10 is ~2000
    "isg_damping": (0.0, 1.0),            # N·m·s/rad; 1.0 is 314 N·m of drag at 3000 rpm
}


def _short(v) -> str:
    text = f"{v:.10g}" if isinstance(v, float) else repr(v)
    return text if len(text) <= 40 else f"{text[:12]}…({len(text)} digits)"


def check_ranges(model: DrivetrainModel, source: str = "model") -> DrivetrainModel:
    """`model`, or ModelError naming `source`, the key, the value and its range (RANGES)."""
    for name, (lo, hi) in RANGES.items():
        v = getattr(model, name)
        if not lo <= v <= hi:
            raise ModelError(f"{source}: {name} = {_short(v)} is outside its physical range "
                             f"{lo:g} … {hi:g}")
    return model


def model_from_dict(data: dict, source: str = "model") -> DrivetrainModel:
    """A DrivetrainModel from a mapping of its fields (missing ones: the defaults), each within
    its physical range (RANGES); ModelError names `source` and the key."""
    if not isinstance(data, dict):
        raise ModelError(f"{source}: expected a JSON object")
    names = {f.name for f in fields(DrivetrainModel)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ModelError(f"{source}: unknown key(s) {', '.join(unknown)}")
    try:
        model = DrivetrainModel(**data)
    except ModelError as exc:
        raise ModelError(f"{source}: {exc}") from None
    return check_ranges(model, source)


def load_model(path: str | Path) -> DrivetrainModel:
    """Nominal observer parameters from JSON (or TOML by suffix); missing keys take defaults."""
    import tomllib

    path = Path(path)
    try:
        text = read_text_file(path, MAX_FILE_BYTES)
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except OSError as exc:
        raise ModelError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ModelError(f"{path}: not a valid parameter file: {exc}") from None
    return model_from_dict(data, str(path))
