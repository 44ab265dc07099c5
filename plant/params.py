"""Plant parameters: the 6-DOF drivetrain (eq. 1-3 of the paper) and the start-up scenario.

Units: inertias kg·m², stiffnesses N·m/rad, dampings N·m·s/rad, angles rad, torques N·m,
speeds rpm where the name says so, times s.

Default drivetrain (how it was chosen)
--------------------------------------
Known from Table 1: motor (ISG rotor) inertia J6 = 0.02, engine output shaft J4 = 0.0136,
backlash θg = 0.0175 rad, gear ratio i = 2.1, damper limit angle θd = 0.08 rad, second-stage
damper stiffness K23₂ = 1600 N·m/rad.  Chosen by us (plausible for a 2.0 L four-cylinder
with a dual-mass flywheel): J1 = 0.16, J2 = 0.22, J5 = 0.025; crankshaft, intermediate shaft,
gear mesh and motor shaft much stiffer than the damper (K12 = K45 = K56 = 1e6, K34 = 3e5),
so that the damper is the drivetrain's compliance and the 2-DOF reduction of eq. (6) is good
(its natural frequency is within 0.7 % of the 6-DOF one).  Solved for: the secondary-flywheel
inertia J3 so that the second natural frequency of J⁻¹K is 14.53 Hz in damper stage 2, then the
first-stage stiffness K23₁ so that it is 13.64 Hz in stage 1 (Table 2); see
`plant.model.solve_unknowns`.  The second-order critical speed is then 60·14.53/2 = 435.9 rpm
(eq. 5, paper: 436 rpm).  The paper's Table 3 values (Keq 1584, J_ISG 0.0248, J_ICE 0.078,
i 2.1) are not consistent with its own Table 2: they give 29.7 Hz (see ecu.learning).
Dampings give the damper mode a modal damping ratio of about 5 %.
"""
from __future__ import annotations

import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from dbc.files import read_text_file


class ParamsError(ValueError):
    """A parameter file or value is invalid; the message names the file and key."""


@dataclass(frozen=True)
class Drivetrain:
    """6-DOF lumped-mass drivetrain, Figure 3 / eq. (1)."""

    J1: float = 0.16      # engine (crank train), kg·m²
    J2: float = 0.22      # primary flywheel
    J3: float = 0.174078  # secondary flywheel (solved, see module doc)
    J4: float = 0.0136    # engine-side shaft (Table 1)
    J5: float = 0.025     # motor-side shaft
    J6: float = 0.02      # ISG rotor (Table 1)
    K12: float = 1.0e6    # crankshaft, N·m/rad
    K23_stage1: float = 1409.602  # damper first stage (solved)
    K23_stage2: float = 1600.0   # damper second stage (Table 1)
    K34: float = 3.0e5    # intermediate shaft
    K45: float = 1.0e6    # gear mesh, referred to the engine-side angle φ4 − φ5/i
    K56: float = 1.0e6    # motor shaft
    C12: float = 2.0      # N·m·s/rad
    C23: float = 1.7      # damper (modal damping ratio of the damper mode ≈ 4.9 %)
    C34: float = 2.0
    C45: float = 2.0      # mesh damping, only while the teeth are in contact
    C56: float = 2.0
    Ce1: float = 0.05     # engine internal (absolute) damping
    Ce6: float = 0.003    # ISG internal damping (≈1 N·m drag at 3000 rpm; the ECU's DrivetrainModel.isg_damping)
    gear_ratio: float = 2.1      # i: ω5 = i·ω4 in mesh
    damper_limit_angle: float = 0.08   # θd, rad
    backlash_angle: float = 0.0175     # θg, rad (half gap: no torque for |φ4 − φ5/i| ≤ θg)

    @property
    def inertias(self) -> tuple[float, ...]:
        return (self.J1, self.J2, self.J3, self.J4, self.J5, self.J6)


@dataclass(frozen=True)
class Scenario:
    """Engine start-up (section 2.1, Fig. 5) and the stop between starts."""

    idle_speed_rpm: float = 1450.0
    ramp_time_s: float = 0.5            # ISG speed reference 0 → idle (smooth S-curve)
    fuel_on_delay_s: float = 0.05       # injection starts this long after the ramp ends
    isg_release_time_s: float = 0.35    # ISG torque fades to zero over this after fuel on
    isg_torque_limit_nm: float = 200.0  # Table 1
    isg_speed_kp: float = 4.0           # ISG speed loop, N·m per rad/s (engine side)
    isg_speed_ki: float = 40.0          # N·m per rad
    isg_torque_lag_s: float = 0.002     # current-loop lag of the applied torque
    drag_torque_nm: float = 40.0        # friction + pumping while cranking
    drag_viscous_nms: float = 0.05      # N·m·s/rad
    compression_amplitude_nm: float = 45.0   # 2nd-order compression torque amplitude
    compression_4th_nm: float = 8.0          # 4th-order part
    firing_pulsation_nm: float = 60.0        # 2nd-order gas-torque amplitude when fired
    firing_rise_time_s: float = 0.1
    idle_kp: float = 4.0                # engine idle governor, N·m per rad/s
    idle_ki: float = 60.0
    settle_time_s: float = 0.6          # start window length after fuel on
    stop_time_s: float = 0.6            # ISG brakes the engine to rest
    rest_time_s: float = 0.4            # engine at rest before the next start
    initial_crank_angle_rad: float = 0.3


@dataclass(frozen=True)
class PlantParams:
    drivetrain: Drivetrain = field(default_factory=Drivetrain)
    scenario: Scenario = field(default_factory=Scenario)

    def to_dict(self) -> dict:
        return {"drivetrain": asdict(self.drivetrain), "scenario": asdict(self.scenario)}


# The physical range of every parameter (inclusive; units as above): wide enough for any road
# drivetrain, narrow enough that no value reaches a float's limits or runs for ever (scenario
# durations of 1e308 s with --log never ended).  Real drivetrains: the independent simulator
# (../shared/foreign-sim) J1 0.05-0.11, J2 0.002-0.04, J3 1e-4-0.005, J4 2e-4-0.017, J5 3e-5-0.001,
# J6 0.016-0.03, K12 6e4, K23 600-2300, K34 160-7300, K45 5e4, K56 1.5e4, C 0.3-2, i 1.8-2.7,
# θd 0.08, θg 0-0.0175; ours as the defaults above.
_INERTIA = (1e-6, 10.0)        # kg·m²: a gear's own inertia to a truck engine with its flywheel
_SHAFT = (10.0, 1e8)           # N·m/rad: the softest shaft seen 160, our stiff ones 1e6
_DAMPER = (10.0, 1e5)          # N·m/rad: damper stages (as the ECU's ecu.model.RANGES)
_DAMPING = (0.0, 1e3)          # N·m·s/rad between two masses (critical for 1e5 and 10 kg·m²: ~2000)
_DURATION = (0.0, 60.0)        # s: a start-up's phase lasts seconds; a minute bounds every run
_GAIN = (0.0, 1e4)             # controller gains, N·m per rad/s or per rad
_TORQUE = (0.0, 1e4)           # N·m: engine and ISG torques (ours ≤ 200)
RANGES = {
    "drivetrain": {
        **dict.fromkeys(("J1", "J2", "J3", "J4", "J5", "J6"), _INERTIA),
        **dict.fromkeys(("K12", "K34", "K45", "K56"), _SHAFT),
        "K23_stage1": _DAMPER, "K23_stage2": _DAMPER,
        **dict.fromkeys(("C12", "C23", "C34", "C45", "C56"), _DAMPING),
        "Ce1": (0.0, 1.0), "Ce6": (0.0, 1.0),   # absolute dampings; 1.0: 314 N·m at 3000 rpm
        "gear_ratio": (0.2, 10.0),               # belt drives 1.8-2.7, on the crank 1
        "damper_limit_angle": (1e-3, 1.5),       # rad; dual-mass flywheel arc springs ≤ ~60°
        "backlash_angle": (0.0, 0.2),            # rad, half gap; 11° of play
    },
    "scenario": {
        "idle_speed_rpm": (100.0, 8000.0),
        "ramp_time_s": (1e-3, 60.0), "isg_release_time_s": (1e-3, 60.0), "settle_time_s": (1e-3, 60.0),
        **dict.fromkeys(("fuel_on_delay_s", "stop_time_s", "rest_time_s", "firing_rise_time_s"), _DURATION),
        "isg_torque_lag_s": (0.0, 1.0),          # a current loop's lag: ms, not seconds
        "isg_torque_limit_nm": (1.0, 1e4),
        **dict.fromkeys(("isg_speed_kp", "isg_speed_ki", "idle_kp", "idle_ki"), _GAIN),
        **dict.fromkeys(("drag_torque_nm", "compression_amplitude_nm", "compression_4th_nm",
                         "firing_pulsation_nm"), _TORQUE),
        "drag_viscous_nms": (0.0, 100.0),
        "initial_crank_angle_rad": (-4 * math.pi, 4 * math.pi),     # one 4-stroke cycle either way
    },
}


def _short(value) -> str:
    text = f"{value:.10g}" if isinstance(value, float) else repr(value)
    return text if len(text) <= 40 else f"{text[:12]}…({len(text)} digits)"


def _build(cls, data, where: str, ranges: dict):
    if not isinstance(data, dict):
        raise ParamsError(f"{where}: expected a table of keys, got {type(data).__name__}")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ParamsError(f"{where}: unknown key(s) {', '.join(unknown)}")
    values = {}
    for name, value in data.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamsError(f"{where}.{name}: expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:                 # an int beyond any float (a 4000-digit literal)
            raise ParamsError(f"{where}.{name}: {_short(value)} is beyond any float") from None
        if not math.isfinite(value):
            raise ParamsError(f"{where}.{name}: must be finite, got {value!r}")
        lo, hi = ranges[name]
        if not lo <= value <= hi:
            raise ParamsError(f"{where}.{name} = {_short(value)} is outside its physical range {lo:g} … {hi:g}")
        values[name] = value
    return cls(**values)


def params_from_dict(data: dict, source: str = "params", require_all: bool = False) -> PlantParams:
    """Validate a parameter mapping {"drivetrain": {...}, "scenario": {...}}.

    Missing keys take the defaults unless `require_all`; unknown keys, non-numbers and values
    outside their physical range (RANGES) raise ParamsError naming the file, the key, the value
    and the range.
    """
    if not isinstance(data, dict):
        raise ParamsError(f"{source}: expected a table with 'drivetrain' and/or 'scenario'")
    unknown = sorted(set(data) - {"drivetrain", "scenario"})
    if unknown:
        raise ParamsError(f"{source}: unknown section(s) {', '.join(unknown)}")
    parts = {}
    for section, cls in (("drivetrain", Drivetrain), ("scenario", Scenario)):
        given = data.get(section, {})
        if require_all:
            missing = sorted({f.name for f in fields(cls)} - set(given))
            if missing:
                raise ParamsError(f"{source}: {section}: missing key(s) {', '.join(missing)}")
        parts[section] = _build(cls, given, f"{source}: {section}", RANGES[section])
    dt = parts["drivetrain"]
    if dt.K23_stage2 < dt.K23_stage1:
        raise ParamsError(f"{source}: drivetrain.K23_stage2 must be ≥ K23_stage1")
    return PlantParams(**parts)


MAX_PARAMS_BYTES = 1 << 20


def load_params(path: str | Path) -> PlantParams:
    """Load parameters from a JSON or TOML file (by suffix); size-limited, no code execution."""
    path = Path(path)
    try:
        text = read_text_file(path, MAX_PARAMS_BYTES)
    except OSError as exc:
        raise ParamsError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ParamsError(f"{path}: not UTF-8 text") from None
    try:
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except RecursionError:
        raise ParamsError(f"{path}: nested too deeply") from None
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ParamsError(f"{path}: not valid {'TOML' if path.suffix == '.toml' else 'JSON'}: {exc}") from None
    return params_from_dict(data, source=str(path))


def with_drivetrain(params: PlantParams, **changes) -> PlantParams:
    return replace(params, drivetrain=replace(params.drivetrain, **changes))


def with_scenario(params: PlantParams, **changes) -> PlantParams:
    return replace(params, scenario=replace(params.scenario, **changes))
