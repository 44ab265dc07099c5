"""Input frames → estimator samples: validation, decoding, E2E checks, alignment, timeouts.

Used by the live ECU (frames from the bus) and by tools.analyze (frames from a log), so both
feed the estimator the same samples for the same frames.

Validation, in order (each rejection is counted by reason, never decoded as data): error and
remote frames, CAN FD frames, IDs that are not an input of this ECU (contract outputs and
PlantTruth are ignored and counted apart), wrong DLC (with `verifier`, SecOC instead: the
frame must be a 20-byte CAN FD frame whose MAC and freshness verify, dbc.secoc), E2E CRC, a non-finite timestamp, E2E
alive counter (invalid, repeated, wrong sequence), decoding, non-finite or out-of-range values
(outside the DBC's min/max).

Alignment: EngineData and IsgData are sent by different nodes, each with its own alive
counter.  The receiver unwraps each counter into a sequence number (E2E tells how many frames
were lost in between) and pairs the two streams by sequence: the offset between the streams is
the one whose pairs have the smallest mean timestamp difference (below half a cycle) over at
least MIN_PAIRS pairs — one pair is not enough when arrival jitter approaches half a cycle — and
is kept until a stream restarts.  A sample is the pair (ω_ICE, ω_ISG, T_ISG) of one cycle,
stamped with the later frame's timestamp; its interval dt is the sequence step × the DBC cycle
time.  So arrival jitter, reordering within the hold-back and late ticks change nothing, and
lost frames give dt = n·cycle.  Samples leave in sequence order; a slot whose partner never
comes leaves as a partial sample (the missing channel NaN, counted `unpaired`) once a later
frame of the partner's stream is there.

A rejected frame never changes the receiver's state: a frame that fails the range check after
passing the counter check gives its counter back (the sender's next frame is then "one lost",
not "repeated"), and a counter jump beyond max_delta (WRONG_SEQUENCE) is not adopted from one
frame — a forged or stale frame would otherwise cost the genuine stream its next frames and
shift its sequence.  The receiver resynchronises to a new counter sequence when a second frame
continues it, at least half a cycle later (a sender that restarted its counter, or more than
max_delta − 1 frames lost); the sequence step is then the counter difference, unless the time
elapsed says the counter restarted, in which case it comes from the time.  A silence longer
than RESTART_GAP_CYCLES (more than the 15-value counter can bridge) is a restart of that stream:
the counter starts afresh, the offset is found again, and the next sample has `resync` set and
dt = one cycle (the estimator restarts; nothing is interpolated across the silence).
"""
from __future__ import annotations

import bisect
import math
import statistics
from collections import Counter
from dataclasses import dataclass

import dbc
from dbc import e2e

from .input_guard import (FLOOD_BURST, FLOOD_FACTOR, FLOOD_WINDOW_S, MIN_CYCLE_S, PHASE_GAIN, PHASE_WINDOW,
                          ConflictMonitor, RateMonitor)
from .payload import range_checks, rows_reader, signal_reader
from .sample import Sample

RAD_S_PER_RPM = 2.0 * math.pi / 60.0
MAX_PENDING = 4096           # frames held per input while its partner is awaited (4 s at 1 kHz)
CYCLE_INTERVALS = 8         # intervals per stream that measure the actual input cycle
# pairs whose mean timestamp difference decides the stream offset: with ±5 ms uniform jitter
# on each frame of a 10 ms cycle one pair is a coin toss, the mean of 10 is wrong 3 times in 10⁵
MIN_PAIRS = 10
RESTART_GAP_CYCLES = 7.5    # a longer silence restarts the stream (the counter cannot bridge it)
# the alive counter's verdicts, as module constants (an Enum member per lookup costs, per frame)
_OK, _OK_SOME_LOST, _REPEATED, _WRONG_SEQUENCE, _INVALID = (
    e2e.E2EStatus.OK, e2e.E2EStatus.OK_SOME_LOST, e2e.E2EStatus.REPEATED, e2e.E2EStatus.WRONG_SEQUENCE,
    e2e.E2EStatus.INVALID)


@dataclass
class _Stream:
    name: str
    frame_id: int
    range_checks: tuple                # frames.range_checks of its message
    counter: e2e.CounterCheck
    seq: int = -1
    last_t: float | None = None        # timestamp of the last accepted frame
    candidate: tuple | None = None     # (counter, t) of a rejected out-of-sequence frame
    intervals: list = None             # first frame intervals per counter step (cycle measurement)
    last_data: bytes = b""             # payload of the last accepted frame (a duplicate is no conflict)
    conflict: ConflictMonitor = None
    rate: RateMonitor = None
    grid_t: float | None = None        # a time on the sender's cycle grid (smoothed over accepted frames)
    crowded_t: float | None = None     # the last frame accepted within half a cycle of the one before
    read: object = None                # signal_reader of its message (None: cantools decodes)
    crc_ok: object = None              # e2e.crc_checker of its ID: check_crc(frame_id, data)
    read_rows: object = None           # rows_reader of its message (screen)

    def reset(self):
        self.counter.reset()
        self.seq = -1
        self.last_t = None
        self.candidate = None
        self.grid_t = None


class InputDecoder:
    """Feed can.Message objects with `accept`, take aligned samples with `pop_samples`."""

    INPUTS = (dbc.ENGINE_DATA, dbc.ISG_DATA)

    def __init__(self, db=None, max_delta: int = 3, verifier=None):
        self.db = db if db is not None else dbc.load()
        # SecOC (python -m ecu --fd --auth): a dbc.secoc.Verifier; input frames are then 20-byte
        # CAN FD frames whose authentic PDU (bytes 0..7) goes on through the checks below
        self.verifier = verifier
        dbc.require_messages(self.db, {dbc.ENGINE_DATA: ("EngineSpeed", "FuelInjection"),
                                       dbc.ISG_DATA: ("IsgSpeed", "IsgTorque")})
        # The DBC's cycle time is the nominal one; the actual cycle is measured from the first
        # CYCLE_INTERVALS frame intervals of each input (median per counter step) and adopted
        # when it differs by more than 25 % (a plant at --cycle-ms 1 or 20): the sequence step
        # then stands for the measured interval.  Samples wait until the cycle is known.
        self.nominal_cycle_s = dbc.cycle_time_s(self.db, dbc.ISG_DATA) or 0.01
        self.cycle_s = self.nominal_cycle_s
        self.cycle_measured = False
        self.streams = {}
        for name in self.INPUTS:
            msg = self.db.get_message_by_name(name)
            self.streams[msg.frame_id] = _Stream(name, msg.frame_id, range_checks(msg), e2e.CounterCheck(max_delta),
                                                 conflict=ConflictMonitor(), rate=RateMonitor(),
                                                 read=signal_reader(msg), crc_ok=e2e.crc_checker(msg.frame_id),
                                                 read_rows=rows_reader(msg))
        self._engine = self.streams[self.db.get_message_by_name(dbc.ENGINE_DATA).frame_id]
        self._isg = self.streams[self.db.get_message_by_name(dbc.ISG_DATA).frame_id]
        # the contract's other IDs (outputs, PlantTruth): counted as ignored, not rejected
        self.ignored_ids = frozenset({m.frame_id for m in self.db.messages} - set(self.streams))
        self.rejected = Counter()
        self.counts = Counter()
        self.lost_frames = 0
        self._pending = {self._engine.frame_id: {}, self._isg.frame_id: {}}
        self._offset = None
        self._last_sample_seq = None
        self._resync = False
        self.last_rx = {name: None for name in self.INPUTS}   # caller's clock at accept()

    # ---- validation -------------------------------------------------------------------
    def screen(self, arbitration_id, is_extended, kind_is_data, dlc, data) -> dict:
        """For a replay of recorded frames: the CRC check and the decoding of the input frames
        among the rows of these arrays (numpy; data (n, 8) uint8), done in bulk, as {row:
        (crc_ok, values, in_range)}; values and in_range None where the CRC fails or the message
        needs cantools.  accept() takes them from a frame's ``screened`` attribute instead of
        computing them: the same pure functions of the payload (e2e.crc_ok_rows, rows_reader,
        _in_range's comparisons on the columns), every other check and all the state as for any
        frame.  {} with a SecOC verifier (it rewrites the payload)."""
        import numpy as np
        out = {}
        if self.verifier is not None:
            return out
        ids = np.asarray(arbitration_id)
        plain = np.asarray(kind_is_data, bool) & ~np.asarray(is_extended, bool) & (np.asarray(dlc) == 8)
        for frame_id, stream in self.streams.items():
            rows = np.flatnonzero(plain & (ids == frame_id))
            if rows.size == 0:
                continue
            payload = np.asarray(data)[rows, :8]
            ok = e2e.crc_ok_rows(frame_id, payload)
            values, in_range = [None] * rows.size, [None] * rows.size
            if stream.read_rows is not None and ok.any():
                good = np.flatnonzero(ok)
                dicts, columns = stream.read_rows(payload[good])
                fine = np.ones(good.size, bool)
                with np.errstate(invalid="ignore"):
                    for name, lo, hi in stream.range_checks:    # as _in_range, on the columns
                        v = columns.get(name)
                        if v is not None:
                            fine &= np.isfinite(v) & (v >= lo if lo is not None else True) \
                                & (v <= hi if hi is not None else True)
                for j, d, f in zip(good.tolist(), dicts, fine.tolist()):
                    values[j], in_range[j] = d, f
            out.update(zip(rows.tolist(), zip(ok.tolist(), values, in_range)))
        return out

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def _reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def accept(self, msg, now: float | None = None) -> bool:
        """Validate one frame; True if it was an accepted input frame."""
        self.counts["read"] += 1
        if msg.is_error_frame:
            self._reject("error_frame")
            return False
        if msg.is_remote_frame:
            self._reject("remote_frame")
            return False
        if getattr(msg, "is_fd", False) and self.verifier is None:
            self._reject("fd_frame")
            return False
        stream = self.streams.get(msg.arbitration_id) if not msg.is_extended_id else None
        if stream is None:
            if not msg.is_extended_id and msg.arbitration_id in self.ignored_ids:
                self.counts["ignored"] += 1
            else:
                self._reject("unknown_id")
            return False
        t = float(msg.timestamp)
        timed = math.isfinite(t)
        if timed:                               # the flood gate, before the CRC and the decoding
            rate = stream.rate
            if rate.over(t, FLOOD_BURST + FLOOD_FACTOR * FLOOD_WINDOW_S /
                         (self.cycle_s if self.cycle_measured else MIN_CYCLE_S)):
                return self._flooded_frame(stream, msg, t, now)
            if rate.grid_t is not None:         # the flood is over: its last slot goes in first
                if rate.slot is not None:
                    self._close_slot(stream)
                rate.grid_t = None
        data = bytes(msg.data)
        if self.verifier is not None:
            data, reason = self.verifier.verify(stream.frame_id, data, bool(getattr(msg, "is_fd", False)))
            if reason is not None:
                self._reject(reason)            # dbc.secoc.REASONS
                return False
        elif len(data) != 8 or msg.dlc != 8:
            self._reject("dlc")
            return False
        # (crc_ok, values, in_range) of a replayed frame, checked and decoded in bulk (screen)
        screened = getattr(msg, "screened", None) if self.verifier is None else None
        if not (screened[0] if screened is not None else stream.crc_ok(data)):
            self._reject("crc")
            return False
        if not timed:
            self._reject("timestamp")           # (a log line without a time) cannot be aligned
            return False
        counter = data[1] & 0x0F
        alive = stream.counter
        if stream.last_t is not None and abs(t - stream.last_t) > RESTART_GAP_CYCLES * self.cycle_s:
            alive.reset()                       # a long silence: the sender (re)starts
            stream.candidate = None
        previous = alive.last_counter
        status = alive.check(counter)
        if status is _OK:
            step = 1                            # sequence step; None: (re)start
        elif status is _INVALID:
            self._reject("counter_invalid")
            return False
        elif status is _REPEATED:
            stream.conflict.note(data != stream.last_data)     # other data: a second sender
            self._reject("counter_repeated")
            return False
        elif status is _WRONG_SEQUENCE:
            stream.conflict.note(True)
            alive.last_counter = previous       # not adopted from one frame
            cand, stream.candidate = stream.candidate, (counter, t)
            if cand is None or (counter - cand[0]) % e2e.COUNTER_MODULO != 1 or t - cand[1] < 0.5 * self.cycle_s:
                self._reject("counter_sequence")
                return False
            alive.last_counter = counter        # a second frame continues it: follow
            step = self._resync_step(stream, counter, previous, t)
        elif status is _OK_SOME_LOST:
            step = 1 + alive.last_lost
        else:
            step = None
        if screened is not None and screened[1] is not None:
            values, in_range = screened[1], screened[2]
        else:
            values, in_range = self._decode(stream, data), None
        if values is None:
            alive.last_counter = previous
            self._reject("decode")
            return False
        if stream.range_checks and not (in_range if in_range is not None else self._in_range(stream, values)):
            alive.last_counter = previous       # as if lost: the next frame is not "repeated"
            self._reject("range")
            return False
        if step is not None:
            stream.conflict.note(False)
        stream.last_data = data
        return self._commit(stream, t, values, step, now)

    def _decode(self, stream: _Stream, data: bytes) -> dict | None:
        """The frame's signal values (cantools' decode_message, decode_choices=False); None when
        it does not decode."""
        if stream.read is not None:
            values = stream.read(data)
            if values is not None:
                return values
        try:
            return self.db.decode_message(stream.frame_id, data, decode_choices=False)
        except Exception:
            return None

    @staticmethod
    def _in_range(stream: _Stream, values: dict) -> bool:
        """Every decoded value finite and within its DBC range (the signals of range_checks: the
        others always are)."""
        isfinite = math.isfinite
        for name, lo, hi in stream.range_checks:
            value = values.get(name)
            if value is not None and (not isfinite(value) or (lo is not None and value < lo)
                                      or (hi is not None and value > hi)):
                return False
        return True

    def _commit(self, stream: _Stream, t: float, values: dict, step: int | None, now) -> bool:
        """An accepted frame into its stream's sequence and the pending slots."""
        stream.candidate = None
        crowded = stream.last_t is not None and t - stream.last_t < 0.5 * self.cycle_s
        if crowded:
            stream.crowded_t = t                # two accepted within half a cycle: a flood's frames
        if stream.grid_t is None or (step is None and (stream.last_t is None or
                                                       t - stream.last_t > RESTART_GAP_CYCLES * self.cycle_s)):
            stream.grid_t = t                   # (a counter restart alone moves it only as any frame)
        elif stream.rate.grid_t is None and not crowded:    # (a flood's slots keep their own grid)
            on_grid = stream.grid_t + round((t - stream.grid_t) / self.cycle_s) * self.cycle_s
            stream.grid_t = on_grid + PHASE_GAIN * (t - on_grid)
        if step is None or stream.seq < 0:
            # (re)start of this stream: sequence continued from the time since its last frame
            if stream.seq < 0 or stream.last_t is None:
                stream.seq = 0
            else:
                stream.seq += max(1, round((t - stream.last_t) / self.cycle_s))
            self._restart(stream)
        else:
            self.lost_frames += step - 1
            stream.seq += step
            if not self.cycle_measured and stream.last_t is not None:
                stream.intervals = (stream.intervals or []) + [(t - stream.last_t) / step]
                self._measure_cycle()
        stream.last_t = t
        self.last_rx[stream.name] = now
        self.counts["accepted"] += 1
        pending = self._pending[stream.frame_id]
        pending[stream.seq] = (t, values)
        if len(pending) > MAX_PENDING:
            del pending[min(pending)]
            self.counts["pending_overflow"] += 1
        return True

    # ---- a flooded ID (ecu.input_guard) ------------------------------------------------
    def _flooded_frame(self, stream: _Stream, msg, t: float, now) -> bool:
        """A frame of a flooded ID: shed unless it falls in the followed sender's next slot; a
        slot's frames are compared on their raw bytes and one goes in once the slot is over."""
        rate, cycle = stream.rate, self.cycle_s
        if rate.slot is not None and t > rate.grid_t + (rate.slot[0] + PHASE_WINDOW) * cycle:
            self._close_slot(stream)
        if rate.grid_t is None:
            if stream.grid_t is None:
                self._reject("flood")           # no sender followed yet: nothing to keep
                return False
            rate.grid_t = stream.grid_t
            if stream.crowded_t is not None and t - stream.crowded_t < 10 * cycle:
                # the flood's first frames went in before it was seen (counters in sequence): the
                # sequence numbers are not the sender's, so the stream restarts (pairing found anew)
                stream.seq = -1
        phase = (t - rate.grid_t) / cycle
        n = round(phase)
        data = msg.data
        if len(data) != 8 or msg.dlc != 8 or msg.is_extended_id:
            self._reject("flood")
            return False
        if n < 1 or abs(phase - n) > PHASE_WINDOW:
            # off the followed sender's grid: shed unread, unless its signal bytes are not the
            # flood's own (one comparison) and its CRC is valid: then the grid was lost (the flood
            # began before it was seen, the sender's clock moved) and this frame finds it again
            if rate.dominant is None or data[2:] == rate.dominant or not stream.crc_ok(data):
                self._reject("flood")
                return False
            if rate.slot is not None:
                self._close_slot(stream)
            n = max(1, n)
            rate.grid_t = t - n * cycle
            self.counts["flood_regrid"] += 1
        data = bytes(data)
        if not stream.crc_ok(data):
            self._reject("flood")
            return False
        if rate.slot is None or rate.slot[0] != n:
            rate.slot = [n, Counter(), []]
        key = data[2:]                          # the signals' bytes (not the counter and CRC)
        rate.slot[1][key] += 1
        rate.slot[2].append((abs(phase - n), t, data, now, key))
        return False

    def _close_slot(self, stream: _Stream) -> None:
        """One frame of the flood's slot goes in, the others are shed: one whose signal bytes no
        other frame of the slot has (the flood repeats its content), nearest the slot's time."""
        rate = stream.rate
        n, keys, frames = rate.slot
        rate.slot = None
        self.rejected["flood"] += len(frames) - 1
        rate.grid_t += n * self.cycle_s
        off, t, data, now, key = min(frames, key=lambda f: (keys[f[4]] > 1, f[0]))
        common, count = keys.most_common(1)[0]
        rate.dominant = common if count > 1 else rate.dominant
        if keys[key] == 1:                      # a frame of its own: the followed sender's grid
            rate.grid_t += PHASE_GAIN * (t - rate.grid_t)
        elif key != stream.last_data[2:]:
            # only the flood's content, and the sender's last frame said otherwise: its frame is
            # late or lost, the slot is left empty (a lost frame) rather than filled with the flood's
            self.rejected["flood"] += 1
            return
        values = self._decode(stream, data)
        if values is None:
            self._reject("flood")
            return
        if not self._in_range(stream, values):
            self._reject("flood")
            return
        stream.counter.last_counter = data[1] & 0x0F
        stream.last_data = data
        # the sequence step from the time since the last frame taken (the flood's counters are its own)
        self._commit(stream, t, values, max(1, round((t - stream.last_t) / self.cycle_s)), now)

    @property
    def conflicts(self) -> list[str]:
        """Input messages with two senders on their ID now (InputConflict)."""
        return [s.name for s in self.streams.values() if s.conflict.active]

    @property
    def floods(self) -> list[str]:
        """Input messages flooded now (InputFlood)."""
        return [s.name for s in self.streams.values() if s.rate.flooded]

    def prewarm(self) -> None:
        """The CRC check and the decoding of each input's last accepted payload once more, changing
        nothing (see EcuPipeline.prewarm)."""
        for stream in self.streams.values():
            data = stream.last_data
            if data and stream.crc_ok(data) and stream.read is not None:
                stream.read(data)

    def alarmed(self) -> bool:
        """Whether any input has a conflict or a flood now (`conflicts` or `floods` not empty)."""
        for s in self.streams.values():
            if s.conflict.active or s.rate.flooded:
                return True
        return False

    def _measure_cycle(self) -> None:
        got = [sorted(s.intervals or []) for s in (self._engine, self._isg)]
        if min(len(g) for g in got) < CYCLE_INTERVALS:
            return
        median = statistics.median(got[0] + got[1])
        self.cycle_measured = True
        if median > 0 and abs(median / self.nominal_cycle_s - 1.0) > 0.25:
            self.cycle_s = round(median / 0.0005) * 0.0005 or median     # input cycles are 0.5 ms multiples
            self.counts["cycle_adopted"] += 1

    def _resync_step(self, stream: _Stream, counter: int, previous: int | None, t: float) -> int | None:
        """Sequence step when following a new counter sequence; None: unknown (restart)."""
        if previous is None or stream.last_t is None:
            return None
        elapsed = (t - stream.last_t) / self.cycle_s
        delta = (counter - previous) % e2e.COUNTER_MODULO
        by_counter = delta + e2e.COUNTER_MODULO * round((elapsed - delta) / e2e.COUNTER_MODULO)
        if by_counter >= 1 and abs(by_counter - elapsed) <= 1.0:
            self.counts["resync"] += 1
            return by_counter               # frames were lost: the counter says how many
        self.counts["counter_restart"] += 1
        return None                         # the sender restarted its counter

    def _restart(self, stream: _Stream) -> None:
        self._offset = None
        self._pending[stream.frame_id].clear()
        self._last_sample_seq = None
        self._resync = True

    # ---- alignment --------------------------------------------------------------------
    def _find_offset(self):
        """Stream offset (ISG seq − engine seq) agreed by at least MIN_PAIRS pairs, or None."""
        eng, isg = self._pending[self._engine.frame_id], self._pending[self._isg.frame_id]
        if not eng or not isg:
            return None
        e_seqs = sorted(eng)
        e_times = [eng[s][0] for s in e_seqs]
        votes = set()
        for s_i, (t_i, _) in isg.items():
            k = bisect.bisect_left(e_times, t_i)
            for j in (k - 1, k):
                if 0 <= j < len(e_seqs) and abs(e_times[j] - t_i) < self.cycle_s:
                    votes.add(s_i - e_seqs[j])
        best = None
        for off in votes:
            diffs = [t_i - eng[s_i - off][0] for s_i, (t_i, _) in isg.items() if s_i - off in eng]
            if len(diffs) < min(MIN_PAIRS, len(isg), len(eng)) or not diffs:
                continue
            bias = abs(sum(diffs) / len(diffs))     # the mean: jitter averages out (see MIN_PAIRS)
            if bias < 0.5 * self.cycle_s and (best is None or bias < best[0]):
                best = (bias, off)
        if best is None:
            return None
        waiting = min(len(isg), len(eng)) < MIN_PAIRS and max(len(isg), len(eng)) < MAX_PENDING // 2
        return None if waiting else best[1]

    def pop_samples(self) -> list[Sample]:
        """Complete samples in sequence order (call after each batch of accepts)."""
        if not self.cycle_measured:
            if sum(len(p) for p in self._pending.values()) < 2 * CYCLE_INTERVALS + 8:
                return []
            self.cycle_measured = True           # could not be measured (gaps): the nominal one
        eng, isg = self._pending[self._engine.frame_id], self._pending[self._isg.frame_id]
        if self._offset is None:
            self._offset = self._find_offset()
            if self._offset is None:
                return []
        out = []
        # walk the slots of both streams in sequence order (ISG sequence numbers); a slot whose
        # partner frame is lost for good (a later frame of the partner's stream is there) leaves
        # as a partial sample: the missing channel is NaN, the estimator and the learning treat
        # it as unknown rather than dropping the half that arrived
        slots = sorted(set(isg) | {s_e + self._offset for s_e in eng})
        for s_i in slots:
            s_e = s_i - self._offset
            have_i, have_e = s_i in isg, s_e in eng
            if self._last_sample_seq is not None and s_i <= self._last_sample_seq:
                isg.pop(s_i, None)              # too late: its slot has left already
                eng.pop(s_e, None)
                self.counts["unpaired"] += 1
                continue
            if not (have_i and have_e):
                partner = eng if have_i else isg
                later = bool(partner) and max(partner) > (s_e if have_i else s_i)
                if not later:
                    break                       # the partner may still come
                self.counts["unpaired"] += 1
            t_i, v_i = isg.pop(s_i) if have_i else (-math.inf, None)
            t_e, v_e = eng.pop(s_e) if have_e else (-math.inf, None)
            prev = self._last_sample_seq
            dt = self.cycle_s * (s_i - prev if prev is not None and s_i > prev else 1)
            self._last_sample_seq = s_i
            # (t, dt, engine_speed, isg_speed, isg_torque, fuel_injection, seq, resync, cycle); t is
            # the later of the pair's timestamps
            out.append(Sample(t_e if t_e > t_i else t_i, dt,
                              v_e["EngineSpeed"] * RAD_S_PER_RPM if v_e else math.nan,
                              v_i["IsgSpeed"] * RAD_S_PER_RPM if v_i else math.nan,
                              float(v_i["IsgTorque"]) if v_i else math.nan,
                              bool(v_e["FuelInjection"]) if v_e else None, s_i, self._resync, self.cycle_s))
            self._resync = False
        return out

    def timed_out(self, now: float, cycles: float = 3.0) -> list[str]:
        """Input messages whose last accepted frame is older than `cycles` cycles (caller's clock)."""
        limit = cycles * self.cycle_s
        return [name for name, t in self.last_rx.items() if t is not None and now - t > limit]

    def summary(self) -> dict:
        return {"read": self.counts["read"], "accepted": self.counts["accepted"],
                "ignored": self.counts["ignored"], "unpaired": self.counts["unpaired"],
                "lost_frames": self.lost_frames, "resyncs": self.counts["resync"],
                "counter_restarts": self.counts["counter_restart"], "rejected": dict(self.rejected),
                "conflicts_raised": sum(s.conflict.raised for s in self.streams.values()),
                "floods_raised": sum(s.rate.raised for s in self.streams.values()),
                "rejected_total": self.rejected_total,
                **({"auth_resyncs": self.verifier.resyncs} if self.verifier is not None else {})}
