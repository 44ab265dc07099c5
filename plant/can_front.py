"""The plant's CAN edge: `Sample`s → DBC frames → a python-can bus or a log file.

Thin I/O around the pure simulation (`plant.simulate`).  Per sample three frames are sent,
always in the order EngineData, IsgData, PlantTruth (all with the DBC's 10 ms cycle by default):

    EngineData   EngineSpeed [rpm], FuelInjection [0/1], AliveCounter, Crc (E2E)
    IsgData      IsgSpeed [rpm], IsgTorque [N·m], AliveCounter, Crc (E2E)
    PlantTruth   DamperTorqueTrue [N·m], EngineTorqueTrue [N·m], StartId (mod 65536),
                 DamperTwistTrue [rad]   (validation only)

With a SecOC signer (`--fd --auth KEYFILE`) EngineData and IsgData leave as 20-byte CAN FD
frames (dbc.secoc: the same payload, then a truncated freshness value and MAC); PlantTruth stays
classic and unauthenticated (validation only).

Values are quantised by cantools (rounded to the signal's resolution); values outside a
signal's [min, max] are clamped to it and counted in `FrameEncoder.clamped` (never raised).
"""
from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import can

import dbc
from dbc.codec import ProtectedEncoder

from .simulate import Sample

START_ID_MODULO = 1 << 16
EventSink = Callable[[dict], None]


class FrontError(RuntimeError):
    """The CAN front could not do its I/O (e.g. the log file cannot be opened)."""


class FrameEncoder:
    """Encodes one `Sample` into its three `can.Message`s (counters and E2E CRC filled)."""

    def __init__(self, db=None, signer=None):
        db = dbc.load() if db is None else db
        # SecOC (python -m plant --fd --auth): a dbc.secoc.Signer; EngineData and IsgData then
        # leave as 20-byte CAN FD frames, their classic payload followed by freshness and MAC
        self._signer = signer
        dbc.require_messages(db, {n: dbc.CONTRACT[n] for n in
                                  (dbc.ENGINE_DATA, dbc.ISG_DATA, dbc.PLANT_TRUTH)})
        self._encoders = [ProtectedEncoder(db, n)
                          for n in (dbc.ENGINE_DATA, dbc.ISG_DATA, dbc.PLANT_TRUTH)]
        self._limits = {e.message.name: {s.name: (s.minimum, s.maximum) for s in e.message.signals}
                        for e in self._encoders}
        self.clamped = 0    # signal values clamped to their DBC range so far
        self.frames = 0     # frames encoded so far

    @staticmethod
    def signals(sample: Sample) -> dict[str, dict[str, float]]:
        """Physical signal values (DBC units) per message name, before quantisation."""
        return {
            dbc.ENGINE_DATA: {"EngineSpeed": sample.engine_speed_rpm,
                              "FuelInjection": 1 if sample.fuel_injection else 0},
            dbc.ISG_DATA: {"IsgSpeed": sample.isg_speed_rpm, "IsgTorque": sample.isg_torque_nm},
            dbc.PLANT_TRUTH: {"DamperTorqueTrue": sample.damper_torque_true,
                              "EngineTorqueTrue": sample.engine_torque_true,
                              "StartId": sample.start_id % START_ID_MODULO,
                              "DamperTwistTrue": sample.damper_twist_true},
        }

    def _clamp(self, message: str, values: dict[str, float]) -> dict[str, float]:
        out = {}
        for name, value in values.items():
            low, high = self._limits[message][name]
            if math.isnan(value):
                value, self.clamped = 0.0, self.clamped + 1
            elif low is not None and value < low:
                value, self.clamped = low, self.clamped + 1
            elif high is not None and value > high:
                value, self.clamped = high, self.clamped + 1
            out[name] = value
        return out

    def encode(self, sample: Sample) -> list[can.Message]:
        """[EngineData, IsgData, PlantTruth] frames stamped with `sample.t` (s)."""
        values = self.signals(sample)
        frames = []
        for enc in self._encoders:
            data = enc.encode(self._clamp(enc.message.name, values[enc.message.name]))
            secured = self._signer is not None and enc.message.name in dbc.E2E_MESSAGES
            if secured:
                data = self._signer.secure(enc.frame_id, data)
            frames.append(can.Message(arbitration_id=enc.frame_id, is_extended_id=False,
                                      is_rx=False, data=data, timestamp=sample.t, is_fd=secured))
        self.frames += len(frames)
        return frames


class StartTracker:
    """Turns the sample stream into start_begun / start_ended events (simulated time, s).

    A start has begun at the first sample with a new `start_id`; it has ended at the first
    sample whose phase is back to 'rest' after a non-rest phase.  `t` is that sample's time.
    """

    def __init__(self, on_event: EventSink | None):
        self.on_event = on_event
        self.start_id = 0
        self.running = False

    def update(self, sample: Sample) -> None:
        if self.on_event is None:
            return
        t = round(sample.t, 9)
        if sample.start_id != self.start_id:
            if self.running:
                self.on_event({"event": "start_ended", "start_id": self.start_id, "t": t})
            self.start_id, self.running = sample.start_id, True
            self.on_event({"event": "start_begun", "start_id": sample.start_id, "t": t})
        elif self.running and sample.phase == "rest":
            self.running = False
            self.on_event({"event": "start_ended", "start_id": sample.start_id, "t": t})


@dataclass
class SendStats:
    cycles: int = 0        # samples sent / written
    frames: int = 0        # frames sent / written
    late_cycles: int = 0   # cycle slots skipped because the sender fell behind


def send_realtime(bus: can.BusABC, samples: Iterable[Sample], encoder: FrameEncoder,
                  cycle_s: float, on_event: EventSink | None = None,
                  should_stop: Callable[[], bool] = lambda: False) -> SendStats:
    """Send each sample's frames at absolute monotonic deadlines t0 + k·cycle_s (s).

    Sleeps until each deadline (no accumulating `sleep(period)` drift).  When the sender is
    more than one cycle behind, it sends the current sample at once and skips the schedule
    ahead to the next slot (no catch-up burst); the skipped slots count as `late_cycles`, and
    the simulated time then lags the wall clock by that many cycles.  `should_stop()` is
    polled once per cycle (signal handlers set it), so stopping takes at most one cycle.
    """
    stats = SendStats()
    tracker = StartTracker(on_event)
    samples = iter(samples)
    first = next(samples, None)     # the first sample builds the integrator: not on the clock
    if first is None:
        return stats
    t0 = time.monotonic()
    k = 0
    for sample in itertools.chain((first,), samples):
        if should_stop():
            break
        deadline = t0 + k * cycle_s
        now = time.monotonic()
        if now < deadline:
            time.sleep(max(0.0, deadline - now))
        elif now - deadline > cycle_s:
            missed = int((now - deadline) / cycle_s)
            stats.late_cycles += missed
            k += missed
        if should_stop():
            break
        for msg in encoder.encode(sample):
            msg.timestamp = time.time()     # wall-clock send time (buses restamp on receive)
            bus.send(msg)
            stats.frames += 1
        stats.cycles += 1
        tracker.update(sample)
        k += 1
    return stats


def write_log(path, samples: Iterable[Sample], encoder: FrameEncoder,
              on_event: EventSink | None = None,
              should_stop: Callable[[], bool] = lambda: False,
              on_open: Callable[[], None] | None = None) -> SendStats:
    """Write all frames to a log file (format by suffix, see `can.Logger`) as fast as possible.

    Frame timestamps are the simulated times `sample.t` (s; the simulation starts at 0, the
    first frames are stamped one cycle later).  `on_open()` is called once the file is open.
    The logger is stopped (flushed, closed) even when an exception escapes.
    """
    stats = SendStats()
    tracker = StartTracker(on_event)
    try:
        logger = can.Logger(str(path))
    except (OSError, ValueError) as exc:
        raise FrontError(f"cannot open log {path}: {exc}") from exc
    except (NotImplementedError, ImportError) as exc:     # python-can: a format whose optional package is missing
        raise FrontError(f"cannot write {path}: {exc}") from exc
    try:
        if on_open is not None:
            on_open()
        for sample in samples:
            if should_stop():
                break
            for msg in encoder.encode(sample):
                logger.on_message_received(msg)
                stats.frames += 1
            stats.cycles += 1
            tracker.update(sample)
    finally:
        logger.stop()
    return stats
