"""CAN contract between the drivetrain PLANT and the ECU.

The bundled ``powertrain.dbc`` is the single source of truth for IDs, layouts,
scalings (physical units: rpm, Nm, rad, Hz, Nm/rad, kg.m2) and cycle times.
Use the name constants below instead of hard-coding message names.
"""

from __future__ import annotations

import enum
import functools
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

# cantools (and through it python-can, which imports asammdf when it is installed: 0.3 s) is
# imported where a DBC is loaded, so that what needs only the names and errors starts fast
# (tools.fleet's re-run, when every log is in its cache, loads no DBC)
if TYPE_CHECKING:
    import cantools

__all__ = [
    "DBC_PATH", "DbcError", "load", "cycle_time_s", "check_input_cycles", "require_messages",
    "EcuState", "FaultFlag", "CONTRACT", "E2E_MESSAGES", "CRC", "ALIVE_COUNTER",
    "ENGINE_DATA", "ISG_DATA", "PLANT_TRUTH", "ECU_TORQUE_ESTIMATE",
    "ECU_RESONANCE", "ECU_RESONANCE_BAND", "ECU_LEARNED_PARAMS_1",
    "ECU_LEARNED_PARAMS_2", "ECU_STATUS",
]

DBC_PATH: Path = Path(__file__).resolve().parent / "powertrain.dbc"

# Message names.
ENGINE_DATA = "EngineData"                  # 0x100, PLANT, 10 ms, E2E
ISG_DATA = "IsgData"                        # 0x101, PLANT, 10 ms, E2E
PLANT_TRUTH = "PlantTruth"                  # 0x1F0, PLANT, 10 ms, validation only
ECU_TORQUE_ESTIMATE = "EcuTorqueEstimate"   # 0x200, ECU, 20 ms
ECU_RESONANCE = "EcuResonance"              # 0x210, ECU, event
ECU_RESONANCE_BAND = "EcuResonanceBand"     # 0x211, ECU, event
ECU_LEARNED_PARAMS_1 = "EcuLearnedParams1"  # 0x212, ECU, event
ECU_LEARNED_PARAMS_2 = "EcuLearnedParams2"  # 0x213, ECU, event
ECU_STATUS = "EcuStatus"                    # 0x220, ECU, 100 ms

E2E_MESSAGES = (ENGINE_DATA, ISG_DATA)
CRC = "Crc"
ALIVE_COUNTER = "AliveCounter"

# Every contract message and the signals the code relies on.
CONTRACT: dict[str, tuple[str, ...]] = {
    ENGINE_DATA: (CRC, ALIVE_COUNTER, "FuelInjection", "EngineSpeed"),
    ISG_DATA: (CRC, ALIVE_COUNTER, "IsgSpeed", "IsgTorque"),
    PLANT_TRUTH: ("DamperTorqueTrue", "EngineTorqueTrue", "StartId", "DamperTwistTrue"),
    ECU_TORQUE_ESTIMATE: ("DamperTorqueEst", "DisturbanceEst", ALIVE_COUNTER, "EstimateValid"),
    ECU_RESONANCE: ("ResonanceFrequency", "ResonanceAmplitude", "NaturalFrequency",
                    "DampingRatio", "StartId"),
    ECU_RESONANCE_BAND: ("FrequencyBandLow", "FrequencyBandHigh", "StartId"),
    ECU_LEARNED_PARAMS_1: ("Keq", "GearRatio", "StartId", "ParamsAccepted"),
    ECU_LEARNED_PARAMS_2: ("InertiaIsg", "InertiaIce", "StartId"),
    ECU_STATUS: ("EcuState", "FaultFlags", "RejectedFrames", "TickOverruns",
                 ALIVE_COUNTER, "StartsReported"),
}


class EcuState(enum.IntEnum):
    """``EcuStatus.EcuState`` value table."""

    WAITING_FOR_START = 0
    START_IN_PROGRESS = 1
    ANALYSING = 2
    REPORTED = 3
    FAULT = 4


class FaultFlag(enum.IntFlag):
    """``EcuStatus.FaultFlags`` bits."""

    NONE = 0
    ENGINE_DATA_TIMEOUT = 1 << 0
    ISG_DATA_TIMEOUT = 1 << 1
    E2E_ERROR = 1 << 2
    START_ABORTED = 1 << 3
    LEARNING_REJECTED = 1 << 4
    STORE_ERROR = 1 << 5
    NO_RESONANCE = 1 << 6
    INPUT_RANGE = 1 << 7
    INPUT_FRAMES_LOST = 1 << 8          # an input alive counter skipped (frames lost on the bus)
    INPUT_CONFLICT = 1 << 9             # two senders on one input ID (interleaved alive counters)
    INPUT_FLOOD = 1 << 10               # an input ID above 3x its cycle rate (shed before decoding)


class DbcError(ValueError):
    """A DBC file is missing, unreadable, invalid or lacks contract items."""


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 300 else text[:297] + "..."


MAX_DBC_BYTES = 32 << 20       # the largest public DBCs are a few MB


def _load_file(path: Path, strict: bool) -> cantools.database.can.Database:
    if not path.is_file():
        raise DbcError(f"DBC file {path}: not found")
    if path.stat().st_size > MAX_DBC_BYTES:
        raise DbcError(f"DBC file {path}: larger than {MAX_DBC_BYTES >> 20} MiB, not loaded")
    import cantools

    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=strict)
    except (OSError, UnicodeError, cantools.database.UnsupportedDatabaseFormatError,
            cantools.database.Error, ValueError, KeyError, IndexError, TypeError) as exc:
        raise DbcError(f"DBC file {path}: {_one_line(exc)}") from exc
    if not db.messages:
        raise DbcError(f"DBC file {path}: no messages defined")
    return db


@functools.lru_cache(maxsize=2)
def _load_default(strict: bool) -> cantools.database.can.Database:
    return _load_file(DBC_PATH, strict)


def load(path: str | Path | None = None, strict: bool = True) -> cantools.database.can.Database:
    """Load a DBC. ``None`` gives the bundled contract (cached: do not mutate it).

    Raises DbcError (one line, naming the file) on a missing/unreadable/invalid file.
    """
    if path is None:
        return _load_default(bool(strict))
    return _load_file(Path(path), strict)


def _message(db, message_name: str):
    try:
        return db.get_message_by_name(message_name)
    except KeyError:
        raise DbcError(f"DBC has no message {message_name!r}") from None


MAX_CYCLE_MS = 10000           # the contract's own GenMsgCycleTime definition (INT 0 10000)
# an input's cycle: 0.5 ms is the plant's integration step and about the time two 8-byte frames
# take on a 1 Mbit/s bus; beyond 50 ms (20 Hz) the damper mode (10-25 Hz) is past Nyquist
INPUT_CYCLE_MS = (0.5, 50.0)


def cycle_time_s(db, message_name: str) -> float | None:
    """GenMsgCycleTime of a message in seconds; None for event (non-periodic) messages (0 or no
    attribute).  DbcError for a negative or absurd one (above MAX_CYCLE_MS)."""
    ms = _message(db, message_name).cycle_time
    if not ms:
        return None
    if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not 0 < ms <= MAX_CYCLE_MS:
        raise DbcError(f"DBC message {message_name}: GenMsgCycleTime {ms!r} ms: must be a cycle of "
                       f"0 … {MAX_CYCLE_MS} ms (0: an event message)")
    return ms / 1000.0


def check_input_cycles(db, names: Iterable[str] = E2E_MESSAGES) -> None:
    """The ECU's input messages need a cycle time within INPUT_CYCLE_MS (the sequence step of
    their alive counters is one cycle): DbcError naming the message and its value otherwise."""
    lo, hi = INPUT_CYCLE_MS
    for name in names:
        seconds = cycle_time_s(db, name)
        if seconds is None or not lo <= seconds * 1000.0 <= hi:
            given = "none (0: an event message)" if seconds is None else f"{seconds * 1000.0:g} ms"
            raise DbcError(f"DBC message {name}: GenMsgCycleTime {given}: an input of the ECU needs "
                           f"its cycle time, {lo:g} … {hi:g} ms")


def require_messages(db, names: Iterable[str] | Mapping[str, Iterable[str]] | None = None) -> None:
    """Check ``db`` has the given messages (and signals); default: the whole CONTRACT.

    ``names`` is either an iterable of message names or a mapping
    message name -> signal names. Raises DbcError listing everything missing.
    """
    if names is None:
        names = CONTRACT
    if isinstance(names, str):
        names = (names,)
    wanted = names if isinstance(names, Mapping) else {n: () for n in names}
    available = {m.name: m for m in db.messages}
    missing = []
    for msg_name, signals in wanted.items():
        msg = available.get(msg_name)
        if msg is None:
            missing.append(msg_name)
            continue
        have = {s.name for s in msg.signals}
        missing.extend(f"{msg_name}.{s}" for s in signals if s not in have)
    if missing:
        raise DbcError("DBC lacks contract items: " + ", ".join(missing))
