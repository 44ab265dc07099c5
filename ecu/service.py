"""The ECU's 20 ms tick loop: bus in, estimator, bus out.  The thin I/O edge of the pipeline.

Between ticks (run(), `_idle`) the ECU waits on the bus, and each frame is checked, decoded
and aligned (ecu.frames) when it arrives, as a COM stack's reception does; at most DRAIN_BUDGET
of the period's CPU goes to it, what comes after that waits in the socket for the tick.
Each tick, against absolute monotonic deadlines (t0 + k·tick, no sleep accumulation):
1. drain every frame still in the socket (non-blocking recv, capped per tick; live, at most
   DRAIN_BUDGET of the period: a backlog is drained over the next ticks), checked, decoded
   and aligned likewise;
2. feed the samples received since the last tick, in sequence order, to the pipeline (the
   ESKF's steps) — the estimator runs on the frames' own time base, so a late tick delays
   results but does not change them;
3. input timeouts (no accepted frame for 3 cycles): fault flag and the estimate marked invalid;
   a running start is bridged over a gap the E2E counter can still count (the estimator
   predicts across it, the window marks the cycles lost, the learning takes them as unknowns)
   and aborted once the silence outlasts frames.RESTART_GAP_CYCLES; at rest the estimate
   restarts when data returns, the start detector stays armed over a short gap, and re-arms
   (needs the engine at rest again) when a stream restarts after a longer silence (a sample
   with `resync`);
4. at deadline + SEND_OFFSET_S, send EcuTorqueEstimate (every tick) and EcuStatus (every
   100 ms), so that their send times do not move with the work steps 1-3 found (encoded before
   the wait; the wait sleeps, then spins its last SPIN_S, ecu.realtime; the garbage collector
   runs right after these sends and nowhere else); then a start
   that ended in this tick is analysed and its result frames sent (the pipeline defers the
   analysis to here, EcuPipeline.complete_analysis), each written to the store (when there is
   one) before its frames are sent; a start's begin or abort found in steps 1-3 is written
   to the store here too, after the cyclic sends;
5. count an overrun when the work ends after the deadline (and apart, as `overruns_starved`,
   those whose tick used less CPU time than one period: the OS ran something else meanwhile).
"""
from __future__ import annotations

import json
import math
import time

import can

import dbc
from dbc import EcuState, FaultFlag, secoc
from dbc.codec import ProtectedEncoder

from .frames import RESTART_GAP_CYCLES, InputDecoder
from .pipeline import EcuPipeline, StartAborted, StartBegun, StartReport
from .realtime import SPIN_S, DeadlineWait, QuietCollector
from .store import Store, StoreError

MAX_FRAMES_PER_TICK = 20000
# the cyclic frames leave this long after the tick's deadline: time for the receive and the
# estimator steps (p99 0.3 ms of CPU at 10 ms input, 1.4 ms at 1 ms input), which then do not
# move the send; the heavier work (a start's analysis, its result frames) comes after the send
SEND_OFFSET_S = 0.002
DRAIN_BUDGET = 0.4          # live: at most this fraction of the tick period spent receiving
SATURATE_16 = 0xFFFF
_FAILED = object()          # EcuService._recv: the receive failed
TIMINGS_KEPT = 100000       # run()'s per-tick timings: the first this many of each (summary()'s percentiles)


def _keep(timings: list, value: float) -> None:
    """One of run()'s timings noted, while fewer than TIMINGS_KEPT are."""
    if len(timings) < TIMINGS_KEPT:
        timings.append(value)


class ClampingEncoder(ProtectedEncoder):
    """ProtectedEncoder that clamps values into each signal's DBC range (counting clamps)."""

    def __init__(self, db, name):
        super().__init__(db, name)
        self.limits = {s.name: (s.minimum, s.maximum) for s in self.message.signals}
        self.clamped = 0

    def frame(self, signals: dict) -> can.Message:
        values = {}
        for name, value in signals.items():
            lo, hi = self.limits[name]
            v = 0.0 if value is None or not math.isfinite(value) else float(value)
            if lo is not None and v < lo:
                v, self.clamped = lo, self.clamped + 1
            if hi is not None and v > hi:
                v, self.clamped = hi, self.clamped + 1
            values[name] = v
        return can.Message(arbitration_id=self.frame_id, is_extended_id=False, data=self.encode(values))


_WARMED_ANALYSES: set = set()     # EcuService._warm_analysis: (cycle s, settings) done
# run()'s prewarm (EcuService._prewarm): this long before each tick, unless woken later than
# PREWARM_MIN_S before it (a prewarm then would delay the tick).  tools.bench --only live, 3 × 15 s
# each, plant + ECU under SCHED_FIFO: tick wall p50 / p99 at 10 ms input 0.68 / 1.15 ms without,
# 0.39 / 0.79 with it (1.5 ms); at 1 ms input p99 2.35 → 2.16 ms (the rest of a live tick beyond
# the in-process one: the udp_multicast bus's per-frame recv and send).  0.8 ms and a spin to
# the tick instead of the sleep: 0.78 / 2.16 ms, no better.
PREWARM_S = 0.0015
PREWARM_MIN_S = 0.0005
# run()'s reception between ticks (EcuService._idle): plant + ECU under SCHED_FIFO, 2 x 12 s each,
# against the tick's own receiving (--no-idle-rx) in the same run (2026-12-20 08:08): tick wall p99
# at 10 ms input 0.85 / 0.60 ms against 1.20 / 1.48, at 1 ms input 1.26 / 1.46 against 2.69 / 3.36.
# Frames only taken off the socket between ticks and decoded in the tick (08:03): 0.83-1.06 /
# 2.14-2.46 ms, against 0.77-0.78 / 1.22-1.65 decoded as they came.


class EcuService:
    def __init__(self, bus, pipeline: EcuPipeline, db=None, store: Store | None = None,
                 max_starts: int | None = None, tick_s: float = 0.02, emit=None,
                 send_offset_s: float = SEND_OFFSET_S, verifier=None, cyclic_output: bool = True):
        self.bus = bus
        # False: no EcuTorqueEstimate/EcuStatus (a replay of a log, where nobody reads them: their
        # encoding was a fifth of tools.analyze's time); the estimator and the results are the same
        self.cyclic_output = cyclic_output
        self.db = db if db is not None else dbc.load()
        self.pipeline = pipeline
        self.decoder = InputDecoder(self.db, verifier=verifier)     # verifier: SecOC (--auth)
        # scipy's expm stays off the ticks
        pipeline.set_input_cycle(pipeline.cycle_s or self.decoder.cycle_s)
        self._warm_analysis()
        self._warmed_cycle_s = pipeline.cycle_s
        self.store = store
        if store is not None:       # start ids go on from the last one the store has seen
            pipeline.start_id = max(pipeline.start_id, store.last_start_id)
        self.store_pending: list = []    # begun/aborted starts, written after the tick's sends
        self.max_starts = max_starts
        self.tick_s = tick_s
        self.send_offset_s = send_offset_s
        self.emit = emit or (lambda event: print(json.dumps(event), flush=True))
        names = (dbc.ECU_TORQUE_ESTIMATE, dbc.ECU_STATUS, dbc.ECU_RESONANCE, dbc.ECU_RESONANCE_BAND,
                 dbc.ECU_LEARNED_PARAMS_1, dbc.ECU_LEARNED_PARAMS_2)
        self.enc = {n: ClampingEncoder(self.db, n) for n in names}
        self.ticks = self.overruns = self.send_errors = self.recv_errors = 0
        self.slot = 0                # the tick's slot on the schedule (ticks + skipped_ticks)
        self.skipped_ticks = 0       # slots given up after an overrun (their frames are not sent)
        self.reports = 0
        self.timed_out: set[str] = set()
        self.distrusted: dict[str, str] = {}     # fault text -> detail: two senders or a flood, now
        self.stop_requested = False
        self.tick_cost_s: list[float] = []
        self.tick_cpu_s: list[float] = []       # CPU time of each tick (this thread)
        self.prewarm_s = 0.0                     # run(): the tick's prewarm this long before it (0: none)
        self.prewarm_cpu_s: list[float] = []    # CPU time of each prewarm (this thread)
        self.prewarms = self.prewarms_late = 0  # prewarms run, and those that ran past their tick
        self.prewarms_skipped = 0               # woken too late for one: the tick came first
        self.prewarm_stopped = None             # ms the last prewarm ran past its tick, where run() then
        # stopped them (3 or more late, over 1 % of those run)
        self.overruns_starved = 0                # overruns whose tick needed less CPU than a period
        # run() sets this to the clock of the bus's receive timestamps (time.time for python-can's
        # live interfaces): a frame then counts as received when it arrived, not when the tick
        # drained it, so an input timeout is flagged at the first tick after 3 silent cycles
        self.rx_clock = None
        # run() also bounds the time a tick spends receiving (a flood, or a backlog after the OS
        # kept the ECU off the CPU) to this, so that the estimator and the sends still fit
        self.drain_budget_s = None
        self.drain_deferred = 0
        # run(): frames received and decoded between ticks (_idle), within DRAIN_BUDGET of the
        # period's CPU (idle_rx False: the tick receives them all)
        self.idle_rx = False
        self.idle_rx_frames = 0
        self.idle_rx_stopped = 0                 # intervals whose budget ran out (a flood)
        self.idle_rx_cpu_s: list[float] = []     # CPU time received between two ticks (this thread)
        self._idle_cpu_s = 0.0                   # ... so far in this interval
        self._clock = time.monotonic             # run() sets the one it uses
        self._wait = DeadlineWait(spin_s=0.0)    # run() sets the one it uses (sleep, then spin)
        self.waited_s = 0.0                      # the last tick's wait for its send point
        self.send_late_s: list[float] = []       # each cyclic send's time after its send point
        self.wake_late_s: list[float] = []       # each tick's start after its deadline (the OS's wake-up)
        self.collector: QuietCollector | None = None     # run(): GC only right after the sends
        pipeline.defer_analysis = True           # a start's analysis runs after the tick's sends

    def _warm_analysis(self) -> None:
        """Run the post-start analysis once on a dummy window (first-call costs off the tick):
        once per process, input cycle and analysis settings (what it warms, the imports and
        the CWT's and the filters' caches, is the process's; a replay makes a service per log)."""
        import numpy as np

        from .analysis import Window, analyse

        key = (self.pipeline.cycle_s, repr(self.pipeline.analysis_config))
        if key in _WARMED_ANALYSES:
            return
        _WARMED_ANALYSES.add(key)
        n = int(round(1.2 / self.pipeline.cycle_s))
        t = np.arange(n) * self.pipeline.cycle_s
        x = np.sin(2 * np.pi * 14.5 * t)
        analyse(Window(self.pipeline.cycle_s, t, 50 + t, 100 + t, x, 100 * x, t > 0.8, np.zeros(n, bool)),
                self.pipeline.model, self.pipeline.analysis_config)

    def _prewarm(self) -> None:
        """The tick's work once more on scratch copies, changing nothing, shortly before the tick
        (run()'s prewarm_s): the last inputs decoded, an ESKF step, the cyclic frames encoded
        (not sent; the encoders' alive counters and clamp counts put back), so that the tick
        finds its code and data in the CPU's caches.  After the live period's sleep a tick costs
        ~5x its back-to-back CPU (tools.bench's ecu row): the sleep evicts them (a spin before the
        tick does not help; touching them does)."""
        self.decoder.prewarm()
        self.pipeline.prewarm()
        saved = [(enc, enc.counter, enc.clamped) for enc in self.enc.values()]
        errors = self.send_errors
        self._cyclic_frames()
        for enc, counter, clamped in saved:
            enc.counter, enc.clamped = counter, clamped
        self.send_errors = errors

    # ---- output ------------------------------------------------------------------------
    def _encode(self, name: str, signals: dict) -> can.Message | None:
        try:
            return self.enc[name].frame(signals)
        except ValueError:
            self.send_errors += 1
            return None

    def _send_frame(self, msg: can.Message | None) -> None:
        if msg is None:
            return
        try:
            self.bus.send(msg)
        except (can.CanError, OSError, ValueError):
            self.send_errors += 1

    def _send(self, name: str, signals: dict) -> None:
        self._send_frame(self._encode(name, signals))

    def _send_results(self, report: StartReport) -> None:
        a = report.analysis
        sid = report.start_id % 64
        if a.resonance_found:
            self._send(dbc.ECU_RESONANCE, {
                "ResonanceFrequency": a.resonance.frequency_hz, "ResonanceAmplitude": a.resonance.amplitude,
                "NaturalFrequency": a.natural_frequency_hz if math.isfinite(a.natural_frequency_hz) else 0.0,
                "DampingRatio": a.damping_ratio if math.isfinite(a.damping_ratio) else 0.0, "StartId": sid})
            lo, hi = a.resonance.band_hz
            self._send(dbc.ECU_RESONANCE_BAND, {"FrequencyBandLow": lo, "FrequencyBandHigh": hi, "StartId": sid})
        m = report.model_after
        accepted = 1 if a.learning.accepted else 0
        self._send(dbc.ECU_LEARNED_PARAMS_1, {"Keq": m.keq, "GearRatio": m.gear_ratio, "StartId": sid,
                                              "ParamsAccepted": accepted})
        self._send(dbc.ECU_LEARNED_PARAMS_2, {"InertiaIsg": m.inertia_isg, "InertiaIce": m.inertia_ice, "StartId": sid})

    def _status_signals(self) -> dict:
        p = self.pipeline
        state = EcuState.FAULT if self.timed_out or self.distrusted else p.state
        return {
            "EcuState": int(state), "FaultFlags": int(self.fault_flags()),
            "RejectedFrames": min(self.decoder.rejected_total, SATURATE_16),
            "TickOverruns": min(self.overruns, SATURATE_16), "StartsReported": self.reports % 256}

    def fault_flags(self) -> FaultFlag:
        flags = self.pipeline.faults
        if dbc.ENGINE_DATA in self.timed_out:
            flags |= FaultFlag.ENGINE_DATA_TIMEOUT
        if dbc.ISG_DATA in self.timed_out:
            flags |= FaultFlag.ISG_DATA_TIMEOUT
        bad = self.decoder.rejected
        if bad["crc"] or bad["counter_repeated"] or bad["counter_sequence"] or bad["counter_invalid"] \
                or any(bad[r] for r in secoc.REASONS):          # the input protection failed
            flags |= FaultFlag.E2E_ERROR
        if bad["range"]:
            flags |= FaultFlag.INPUT_RANGE
        if self.decoder.lost_frames:
            flags |= FaultFlag.INPUT_FRAMES_LOST
        if self.decoder.conflicts:
            flags |= FaultFlag.INPUT_CONFLICT
        if self.decoder.floods:
            flags |= FaultFlag.INPUT_FLOOD
        return flags

    # ---- events ------------------------------------------------------------------------
    def _handle(self, event) -> None:
        if isinstance(event, StartBegun):
            if self.store is not None:
                self.store_pending.append(lambda store, sid=event.start_id: store.begin(sid))
            self.emit({"event": "start_begun", "start_id": event.start_id, "t": event.t})
        elif isinstance(event, StartAborted):
            if self.store is not None:
                self.store_pending.append(lambda store, e=event: store.record_aborted(e.start_id, e.t, e.reason))
            self.emit({"event": "start_aborted", "start_id": event.start_id, "t": event.t, "reason": event.reason})
        elif isinstance(event, StartReport):
            self.reports += 1
            info = event.to_dict()
            self._store_write()
            if self.store is not None:      # persisted before its result frames are sent
                learned = event.model_after.learned() if event.analysis.learning.accepted else None
                self._store_write(lambda store: store.record(info, learned))
            self._send_results(event)
            self.emit({"event": "report", **info})

    def _store_write(self, write=None) -> None:
        """The pending writes (a begun or aborted start), then `write`: one transaction each;
        a failure is a STORE_ERROR fault and a `fault` line, the ECU goes on."""
        pending, self.store_pending = self.store_pending + ([write] if write else []), []
        for w in pending:
            try:
                w(self.store)
            except (OSError, StoreError) as exc:
                self.pipeline.faults |= FaultFlag.STORE_ERROR
                self.emit({"event": "fault", "fault": f"store write failed: {' '.join(str(exc).split())}"})

    # ---- the tick ----------------------------------------------------------------------
    def _feed(self, samples) -> None:
        for sample in samples:
            if sample.resync:                   # a stream (re)started after a silence: the estimate
                self.pipeline.reset_estimator()     # restarts, the start detector re-arms at rest
                aborted = self.pipeline.abort(self.pipeline.last_t or sample.t, "input restarted")
                if aborted is not None:
                    self._handle(aborted)
            for event in self.pipeline.feed(sample):
                self._handle(event)

    def _cyclic_frames(self) -> list:
        """EcuTorqueEstimate every tick, EcuStatus every 100 ms, encoded with the state as of now
        (none where cyclic_output is off: a replay, whose frames nobody reads)."""
        if not self.cyclic_output:
            return []
        # blind (--identify) before the first start identified a model: the ESKF runs on a placeholder
        valid = 0 if self.timed_out or self.distrusted or not self.pipeline.estimating or \
            self.pipeline.model_source == "blind" else 1
        frames = [self._encode(dbc.ECU_TORQUE_ESTIMATE, {"DamperTorqueEst": self.pipeline.eskf.damper_torque,
                                                         "DisturbanceEst": self.pipeline.eskf.disturbance,
                                                         "EstimateValid": valid})]
        if self.slot % max(1, round(0.1 / self.tick_s)) == 0:      # on the schedule's grid, so
            # skipped ticks (run()) do not shift EcuStatus's 100 ms phase
            frames.append(self._encode(dbc.ECU_STATUS, self._status_signals()))
        return frames

    def _send_cyclic_at(self, send_at: float | None) -> None:
        """Encode the cyclic frames, wait for `send_at` (run()'s DeadlineWait: a sleep, then a
        spin), send them, note how late they left, then let the garbage collector run (run(): automatic
        collection is off, so that it never runs between the deadline and the send)."""
        frames = self._cyclic_frames()      # encoded first: nothing changes the state until the send
        self.waited_s = 0.0
        if send_at is not None:
            self.waited_s = self._wait(send_at)       # idle, not the tick's cost
        for msg in frames:
            self._send_frame(msg)
        if send_at is not None:
            _keep(self.send_late_s, self._clock() - send_at)
        if self.collector is not None:
            self.collector.collect()

    def tick(self, now: float, send_at: float | None = None) -> None:
        """One tick: receive and estimate; send the cyclic frames at `send_at` (clock of `now`;
        None: right away); then the deferred work (the store writes of starts begun or aborted
        in this tick; a finished start's analysis, its store write, then its result frames), so
        that it never moves the cyclic frames."""
        self._receive(now)
        self._send_cyclic_at(send_at)
        if self.store_pending:
            self._store_write()
        for event in self.pipeline.complete_analysis():
            self._handle(event)
        if self.pipeline.cycle_s != self._warmed_cycle_s:
            # the input cycle was measured other than the DBC's (a plant at --cycle-ms 1): the
            # analysis's first-call costs at that rate (its filter bank) here, after the sends,
            # not in the first start's report tick
            self._warmed_cycle_s = self.pipeline.cycle_s
            self._warm_analysis()
        self.ticks += 1
        self.slot += 1

    def _receive(self, now: float) -> None:
        decoder = self.decoder
        wall = self.rx_clock() if self.rx_clock is not None else None
        budget_end = time.perf_counter() + self.drain_budget_s if self.drain_budget_s else None
        for n in range(MAX_FRAMES_PER_TICK):
            if budget_end is not None and n % 32 == 31 and time.perf_counter() > budget_end:
                self.drain_deferred += 1        # the rest waits in the socket for the next tick
                break
            msg = self._recv(0)
            if msg is _FAILED:
                continue
            if msg is None:
                break
            received = now
            if wall is not None:     # how long ago it arrived (0 … one tick; else unknown: 0)
                age = wall - msg.timestamp
                received = now - (age if 0.0 < age <= self.tick_s else 0.0)
            decoder.accept(msg, received)
            if n % 64 == 63:                    # a backlog (a stalled tick) is fed as it drains, so
                self._feed(decoder.pop_samples())   # the pending frames stay few and none is lost
        self._feed(decoder.pop_samples())
        self._watch_inputs()
        late = decoder.timed_out(now)
        if not (late or self.timed_out):
            return                              # (the usual tick: no input late, none before)
        late = set(late)
        for name in sorted(late - self.timed_out):
            silent = now - decoder.last_rx[name]
            self.emit({"event": "fault", "fault": f"{name} timeout", "t": self.pipeline.last_t,
                       "silent_ms": round(1e3 * silent, 3)})
        if late and self.pipeline.in_progress:
            # a running start is bridged while the counter can still count the lost frames
            # (10 % random loss puts three in a row into ~1 in 4 starts); longer, it is over
            gone = [name for name in sorted(late)
                    if now - decoder.last_rx[name] > RESTART_GAP_CYCLES * decoder.cycle_s]
            if gone:
                aborted = self.pipeline.abort(self.pipeline.last_t or 0.0, f"{gone[0]} timeout")
                if aborted is not None:
                    self._handle(aborted)
        if self.timed_out and not late:
            self.emit({"event": "fault_cleared", "t": self.pipeline.last_t})
        if late and not self.pipeline.in_progress:
            self.pipeline.reset_estimator()     # never run on stale data: restart when data returns
        self.timed_out = late

    def _recv(self, timeout: float):
        """One frame off the bus, None where none came within `timeout` s; _FAILED where the
        receive failed (counted as a malformed frame)."""
        try:
            return self.bus.recv(timeout=timeout)
        except (can.CanError, OSError, ValueError):
            self.recv_errors += 1
            self.decoder.rejected["malformed"] += 1
            return _FAILED

    def _watch_inputs(self) -> None:
        """Two senders on an input ID or a flood (ecu.input_guard): a fault line when it begins,
        `fault_cleared` when it ends; a start during it is not learned (EcuPipeline.taint)."""
        if not (self.distrusted or self.decoder.alarmed()):
            return                              # (the usual tick: nothing now, nothing before)
        conflicts, floods = self.decoder.conflicts, self.decoder.floods
        now = {f"{name} input conflict": "two senders on one ID (interleaved alive counters)"
               for name in conflicts}
        now.update({f"{name} input flood": "frames above 3x the input's rate, shed before decoding"
                    for name in floods})
        for fault in sorted(set(now) - set(self.distrusted)):
            self.emit({"event": "fault", "fault": fault, "t": self.pipeline.last_t, "detail": now[fault],
                       "frames": self.decoder.summary()["rejected"]})
        for fault in sorted(set(self.distrusted) - set(now)):
            self.emit({"event": "fault_cleared", "fault": fault, "t": self.pipeline.last_t})
        self.distrusted = now
        if now:
            self.pipeline.taint(f"{', '.join(sorted(now))} during the start: its inputs are not trusted "
                                "(a second sender with valid CRCs?), nothing learned from it")

    def run(self, clock=time.monotonic, sleep=time.sleep, rx_clock=time.time,
            cpu_clock=time.thread_time, spin_s: float = SPIN_S, quiet_gc: bool = True,
            prewarm_s: float = PREWARM_S, idle_rx: bool = True) -> int:
        """The tick loop until stopped; `spin_s`: the send point's wait spins its last this many
        seconds (0: sleep only); `quiet_gc`: the garbage collector runs only after the sends;
        `prewarm_s`: wake this long before each tick for `_prewarm` (0: sleep to the tick);
        `idle_rx`: between ticks, wait on the bus and take in each frame as it arrives (`_idle`;
        False: sleep, and the tick receives them all)."""
        self.rx_clock = rx_clock
        self.prewarm_s = prewarm_s
        self.idle_rx = idle_rx
        self._clock = clock
        self._wait = DeadlineWait(clock, sleep, spin_s)
        self.drain_budget_s = DRAIN_BUDGET * self.tick_s
        if quiet_gc:
            self.collector = QuietCollector()
            self.collector.start()
        try:
            return self._loop(clock, sleep, cpu_clock)
        finally:
            if self.collector is not None:
                self.collector.stop()

    def _loop(self, clock, sleep, cpu_clock) -> int:
        deadline = clock()
        while not self.stop_requested:
            start, cpu = clock(), cpu_clock()
            _keep(self.wake_late_s, start - deadline)
            self.tick(start, send_at=deadline + self.send_offset_s)
            end, cpu = clock(), cpu_clock() - cpu
            _keep(self.tick_cost_s, end - start - self.waited_s)
            _keep(self.tick_cpu_s, cpu)
            deadline += self.tick_s
            if end > deadline:
                self.overruns += 1
                if cpu < self.tick_s:
                    self.overruns_starved += 1      # its work fitted: the OS ran something else
                missed = math.floor((end - deadline) / self.tick_s)
                deadline += missed * self.tick_s     # skip ticks we cannot catch up with
                self.slot += missed
                self.skipped_ticks += missed
            if self.max_starts is not None and self.reports >= self.max_starts:
                break
            if self.idle_rx:
                _keep(self.idle_rx_cpu_s, self._idle_cpu_s)
            self._idle_cpu_s = 0.0
            if self.prewarm_s:
                self._idle(deadline - self.prewarm_s, clock, sleep, cpu_clock)
                if clock() < deadline - PREWARM_MIN_S:
                    c0 = cpu_clock()
                    self._prewarm()
                    _keep(self.prewarm_cpu_s, cpu_clock() - c0)
                    if clock() > deadline:          # it delayed the tick
                        self.prewarms_late += 1
                        if self.prewarms_late >= 3 and self.prewarms_late > 0.01 * self.prewarms:
                            # a machine too slow for it (the vcan VM's emulated CPU): no more
                            self.prewarm_s, self.prewarm_stopped = 0.0, round(1e3 * (clock() - deadline), 3)
                    self.prewarms += 1
                else:
                    self.prewarms_skipped += 1
            self._idle(deadline, clock, sleep, cpu_clock)
        return 0

    def _idle(self, until: float, clock, sleep, cpu_clock) -> None:
        """Wait until `until` (the ticks' clock).  With idle_rx, on the bus: each frame that
        arrives meanwhile is checked, decoded and aligned at once (InputDecoder.accept, with its
        arrival time), until DRAIN_BUDGET of the period's CPU is used (then what comes waits in
        the socket for the tick's drain) or a receive fails (counted; the rest of the wait is a
        sleep)."""
        if self.idle_rx:
            recv, accept = self._recv, self.decoder.accept
            budget, c0, n = DRAIN_BUDGET * self.tick_s - self._idle_cpu_s, cpu_clock(), 0
            while budget > 0:
                left = until - clock()
                if left <= 0:
                    break
                msg = recv(left)
                if msg is None or msg is _FAILED:
                    break
                accept(msg, clock())
                n += 1
                if n % 16 == 0 and cpu_clock() - c0 > budget:
                    self.idle_rx_stopped += 1
                    break
            self.idle_rx_frames += n
            self._idle_cpu_s += cpu_clock() - c0
        sleep(max(0.0, until - clock()))

    def summary(self) -> dict:
        def pct(values, q):
            values = sorted(values)
            return 1e3 * values[min(len(values) - 1, int(q * len(values)))] if values else None

        costs, cpu = self.tick_cost_s, self.tick_cpu_s
        return {"ticks": self.ticks, "overruns": self.overruns, "overruns_starved": self.overruns_starved,
                "skipped_ticks": self.skipped_ticks,
                "reports": self.reports, "send_errors": self.send_errors, "recv_errors": self.recv_errors,
                "drain_deferred": self.drain_deferred,
                "tick_ms_p50": pct(costs, 0.5), "tick_ms_p99": pct(costs, 0.99), "tick_ms_max": pct(costs, 1.0),
                "tick_cpu_ms_p99": pct(cpu, 0.99), "tick_cpu_ms_max": pct(cpu, 1.0),
                "prewarm_cpu_ms_p50": pct(self.prewarm_cpu_s, 0.5), "prewarm_cpu_ms_p99": pct(self.prewarm_cpu_s, 0.99),
                "prewarms": self.prewarms, "prewarms_late": self.prewarms_late, "prewarms_skipped": self.prewarms_skipped,
                "prewarm_stopped_ms": self.prewarm_stopped,
                "idle_rx_frames": self.idle_rx_frames, "idle_rx_stopped": self.idle_rx_stopped,
                "idle_rx_cpu_ms_p50": pct(self.idle_rx_cpu_s, 0.5), "idle_rx_cpu_ms_p99": pct(self.idle_rx_cpu_s, 0.99),
                "send_late_ms_p50": pct(self.send_late_s, 0.5), "send_late_ms_p99": pct(self.send_late_s, 0.99),
                "send_late_ms_max": pct(self.send_late_s, 1.0),
                "wake_late_ms_p50": pct(self.wake_late_s, 0.5), "wake_late_ms_p99": pct(self.wake_late_s, 0.99),
                "wake_late_ms_max": pct(self.wake_late_s, 1.0),
                "gc_collections": self.collector.collections if self.collector is not None else None,
                "frames": self.decoder.summary()}
