"""Replay one recording into the ECU's pipeline: the engine of tools.analyze.

``Analyzer.run(source, chunks)`` feeds the log chunks (tools.logio) of one source after the other:
with our DBC through ecu.service.EcuService itself, ticking on the log's clock; with another DBC,
every role moved to one sample clock (ecu.resample) and fed to the pipeline as samples.  It keeps
the starts, the aborted ones, the frame statistics and the warnings; tools.analyze turns them
into its API results, its table and its JSON.

With our DBC the log is streamed: the service sends no cyclic frames (nobody reads them here),
each report goes into the results at the tick that made it, and of the decoded frames only the
truth that a report still to come may need is kept, so the memory does not grow with the log.
"""
from __future__ import annotations

import dataclasses
import math
from collections import Counter

import numpy as np

from dbc.errors import UsageError
from tools.logio.base import KIND_DATA, KIND_ERROR, KIND_FD, KIND_REMOTE
from tools.logio.units import INPUTS, REQUIRED, Extract
from tools.plot import Recorder, aligned_truth, truth_of
from tools.rig.replay_bus import ReplayBus

TIMEOUT_CYCLES = 3.0
# s: how far two senders' sample instants may be off what their timestamps say (a frame's latency,
# queueing and transmission on a busy bus: 0.15-2 ms); where the engine and the motor speed come
# from two messages the learning looks for the engine speed's timing within it (ecu.analysis,
# AnalysisConfig.max_timing_s; --no-estimate-timing: the timestamps as they are) and takes i from
# the speeds' ratio (AnalysisConfig.kinematic_gear_ratio: the timing biases i = α/β).  foreign-sim,
# 28 starts, timestamps as they are -> timing fitted: informed Keq 3.52 -> 2.19 %, J_ISG 4.31 ->
# 4.17, J_ICE 4.29 -> 3.89, natural frequency 1.09 -> 1.20; blind Keq 3.76 -> 1.84, J_ISG 3.24 ->
# 4.28, natural 1.43 -> 1.69 (the estimate 0.15-0.23 ms against the true 0.13-0.23).  With i = α/β
# instead, the timing fit had made the 14 noisy starts worse (Keq 3.11 -> 4.98 %)
MAX_TIMING_S = 2e-3
# how a mapped role's signal was sampled (ecu.resample): speeds from tooth counts are means over
# the sender's period; a torque on the bus is the controller's value at the sample instant.
# Our own DBC's IsgTorque is a mean (its comment): the contract path does not resample.
DEFAULT_SAMPLING = {"engine_speed": "mean", "motor_speed": "mean", "motor_torque": "point"}


TRUTH_KEEP_S = 1.0      # s: truth frames kept before the oldest sample a report may still need
PERIOD_FRAMES = 4096    # timestamps of the torque's message that measure its period (the cycle warning)
SAME_INSTANT_S = 1e-4    # two messages' sample grids this close (and of one period) are one sampling


def two_senders(a, b, grid_a, grid_b) -> bool:
    """Whether two messages (cantools, with their ecu.resample grids) are sampled on two clocks:
    not the same message, and their fitted sample instants differ (period, or phase by more than
    SAME_INSTANT_S).  From the timestamps, not the DBC's transmitters: a .sym or .kcd may not name
    them, and two nodes on one time base sample like one (our plant's EngineData and IsgData)."""
    if a is b or a.name == b.name:
        return False
    if abs(grid_a.period - grid_b.period) > 1e-3 * grid_a.period:
        return True
    offset = (grid_a.t0 - grid_b.t0) % grid_a.period
    return min(offset, grid_a.period - offset) > SAME_INSTANT_S


def sampling_of(roles: dict, given: dict) -> dict:
    """The sampling kind of each input role: --sampling, else "mean" for our contract's signals
    (dbc/powertrain.dbc: speeds and IsgTorque are means over the cycle), else DEFAULT_SAMPLING."""
    from ecu.resample import KINDS
    from tools.logio.units import CONTRACT
    out = {}
    for r, kind in DEFAULT_SAMPLING.items():
        role = roles.get(r)
        ours = role is not None and CONTRACT[r] == (role.message.name, role.signal.name)
        out[r] = given.get(r, "mean" if ours else kind)
    for r, kind in given.items():
        if r not in DEFAULT_SAMPLING:
            raise UsageError(f"--sampling: {r!r} is not a sampled input role ({', '.join(DEFAULT_SAMPLING)})")
        if kind not in KINDS:
            raise UsageError(f"--sampling {r}={kind}: the kind must be one of {', '.join(KINDS)}")
    return out


def _period(ts) -> float | None:
    d = np.diff(np.unique(ts))
    return round(float(np.median(d)), 6) if d.size else None


def _run_length(lost: np.ndarray) -> np.ndarray:
    """Per sample: how many samples in a row up to and including it are lost (0 where present)."""
    count = np.cumsum(lost)
    return count - np.maximum.accumulate(np.where(~lost, count, 0))


class LogFrame:
    """One frame of a log, with the attributes of a can.Message that ecu.frames.InputDecoder
    reads (a can.Message costs 4x as much to make, and a log holds millions)."""

    __slots__ = ("timestamp", "arbitration_id", "is_extended_id", "is_error_frame", "is_remote_frame", "is_fd",
                 "dlc", "data", "screened")

    def __init__(self, timestamp, arbitration_id, is_extended_id, kind, dlc, data, screened=None):
        self.timestamp, self.arbitration_id, self.is_extended_id = timestamp, arbitration_id, is_extended_id
        self.is_error_frame, self.is_remote_frame, self.is_fd = kind == KIND_ERROR, kind == KIND_REMOTE, kind == KIND_FD
        self.dlc, self.data = dlc, data
        self.screened = screened     # (CRC ok, decoded values, in range) from InputDecoder.screen, or None


SCREEN_ROWS = 4096         # _frames: rows screened at once (64K-frame chunks held ~20 MB of decoded values)


def _frames(chunk, ignored_ids=frozenset(), decoder=None):
    """(timestamp, frame) for each row of the chunk with a finite timestamp, in log order; frame is
    None for a classic data frame on a standard ID in `ignored_ids` (counted, never decoded).
    decoder: an ecu.frames.InputDecoder whose input frames are checked and decoded in bulk, a
    block of SCREEN_ROWS rows at a time (InputDecoder.screen; the frames carry the results; a
    block's decoded values are what the replay holds beyond the frames it is at)."""
    screened, base = {}, 0
    ts, ids, ext = chunk.timestamp.tolist(), chunk.arbitration_id.tolist(), chunk.is_extended.tolist()
    rows, width = chunk.data.tobytes(), chunk.data.shape[1]     # row i: rows[i·width:(i+1)·width]
    long_payloads = chunk.long_payloads
    isfinite = math.isfinite
    for i, (kind, dlc) in enumerate(zip(chunk.kind.tolist(), chunk.dlc.tolist())):
        if decoder is not None and i % SCREEN_ROWS == 0:
            block = slice(i, i + SCREEN_ROWS)
            screened, base = decoder.screen(chunk.arbitration_id[block], chunk.is_extended[block],
                                            chunk.kind[block] == KIND_DATA, chunk.dlc[block], chunk.data[block]), i
        t = ts[i]
        if not isfinite(t):
            continue
        if kind == KIND_DATA and not ext[i] and ids[i] in ignored_ids:
            yield t, None
        else:
            start = i * width
            payload = rows[start:start + min(dlc, width)] if kind == KIND_DATA and i not in long_payloads \
                else chunk.payload(i)           # (data[i, :dlc].tobytes(), without numpy per frame)
            yield t, LogFrame(t, ids[i], ext[i], kind, dlc, payload, screened.get(i - base))


class Analyzer:
    """Runs the ECU pipeline over the frames of one source after the other."""

    def __init__(self, db, roles: dict, contract: bool, pipeline: Recorder, tick_s: float = 0.02,
                 sampling: dict | None = None, estimate_timing: bool | None = None, keep_windows: bool = True):
        self.db, self.roles, self.contract, self.pipe, self.tick_s = db, roles, contract, pipeline, tick_s
        # False: a start's report keeps no window (nor its aligned truth): the table and the JSON
        # need neither, and a long log's memory then does not grow with its starts
        self.keep_windows = keep_windows
        self.extract = Extract(db, roles, strict=contract)
        self.starts, self.aborted, self.faults, self.warnings = [], [], [], []
        self.frames, self.ever_rx = Counter(), set()     # ever_rx: input messages the ECU accepted
        self.sampling = sampling_of(roles, sampling or {})
        self.estimate_timing = estimate_timing

    def run(self, source: str, chunks, progress=lambda n: None) -> None:
        self.source = source
        truth = self.roles.get("damper_torque_true")
        self._truth = (np.empty(0), np.empty(0))         # the truth frames a report may still need
        if self.contract:
            self._period_ts = []
            self._service(chunks, progress)
            self._keep_frames()
            period = _period(np.concatenate(self._period_ts)) if self._period_ts else None
            if period and abs(period / self.service.decoder.nominal_cycle_s - 1) > 0.25:
                self.warnings.append(f"{source}: the input frames come every {1e3 * period:g} ms, the DBC's cycle "
                                     f"time is {1e3 * self.service.decoder.nominal_cycle_s:g} ms: the ECU measured "
                                     f"the cycle and used {1e3 * self.service.decoder.cycle_s:g} ms")
        else:
            for chunk in chunks:
                self.extract.feed(chunk)
                progress(len(chunk))
            cols = {name: self.extract.take(name) for name in self.extract.msgs}
            self._mapped(cols)
            if truth:
                self._truth = (cols[truth.message.name][0], cols[truth.message.name][1][truth.name])
        self._aborted(self.pipe.abort(self.pipe.last_t or 0.0, "the log ended during the start"))
        self._collect(final=True)

    def _keep_frames(self) -> None:
        """Our DBC, streamed: of the frames Extract decoded, keep only the truth frames that a
        report still to come may need (from TRUTH_KEEP_S before the pipeline's oldest kept
        sample on) and the first PERIOD_FRAMES timestamps of the torque's message (the cycle
        warning); so the memory does not grow with the log."""
        truth = self.roles.get("damper_torque_true")
        torque = self.roles["motor_torque"].message.name
        for name in self.extract.msgs:
            ts, vals = self.extract.take(name)
            if name == torque and sum(map(len, self._period_ts)) < PERIOD_FRAMES:
                self._period_ts.append(ts[:PERIOD_FRAMES])
            if truth and name == truth.message.name and ts.size:
                old_ts, old_v = self._truth
                both_ts, both_v = np.concatenate([old_ts, ts]), np.concatenate([old_v, vals[truth.name]])
                order = np.argsort(both_ts, kind="stable")      # as one stable sort of the whole log
                self._truth = both_ts[order], both_v[order]
        self._collect(final=False)
        oldest = [r.window.t[0] for r in self.pipe.reports] + [self.pipe.oldest_kept_t]
        oldest = [t for t in oldest if t is not None]
        if oldest and self._truth[0].size:
            keep = self._truth[0] >= min(oldest) - TRUTH_KEEP_S
            if not keep.all():
                self._truth = self._truth[0][keep], self._truth[1][keep]

    def _collect(self, final: bool) -> None:
        """The pipeline's new reports into `starts`, each with its truth (when the log has it);
        not final: only those whose window ended TRUTH_KEEP_S before the last truth frame read
        (a frame stamped inside the window may come a little later in the log)."""
        truth = self.roles.get("damper_torque_true")
        ts, vals = self._truth
        reports = self.pipe.reports
        while reports:
            report = reports[0]
            if not final and truth and not (ts.size and ts[-1] > report.t_end + TRUTH_KEEP_S):
                break
            reports.popleft()
            window = report.window
            true = aligned_truth(window, ts, vals) if truth else None
            t = truth_of(window, true, self.pipe.analysis_config) if truth else None
            if not self.keep_windows:
                report, true = dataclasses.replace(report, window=None), None
            self.starts.append((report, self.source, t, true))

    def _emit(self, event: dict) -> None:
        if event["event"] in ("start_aborted", "fault"):
            (self.aborted if event["event"] == "start_aborted" else self.faults).append(
                {k: v for k, v in event.items() if k != "event"} | {"source": self.source})

    def _aborted(self, ev) -> None:
        if ev is not None:
            self._emit({"event": "start_aborted", "start_id": ev.start_id, "t": ev.t, "reason": ev.reason})

    # ---- our DBC: ecu.service itself, ticking on the log's clock --------------------
    def _service(self, chunks, progress) -> None:
        from ecu.service import EcuService
        bus = ReplayBus(record=False)        # recv() hands out the frames of the tick
        # the cyclic frames are not encoded (nobody reads them here); frames on the contract's
        # other IDs (PlantTruth, the ECU's outputs) are counted as the decoder would, unread
        svc = self.service = EcuService(bus, self.pipe, db=self.db, tick_s=self.tick_s, emit=self._emit,
                                        cyclic_output=False)
        ignored, counts = svc.decoder.ignored_ids, svc.decoder.counts
        t0, k, idle, busy = None, 0, 0, False
        tick_s = self.tick_s
        next_tick = None                     # t0 + (k + 0.5)·tick: drains the frames stamped up to it
        for chunk in chunks:
            self.extract.feed(chunk)
            for t, msg in _frames(chunk, ignored, svc.decoder):
                if t0 is None:
                    t0, next_tick = t, t + 0.5 * tick_s
                while t > next_tick:
                    idle = 0 if busy else idle + 1
                    reports = svc.reports
                    svc.tick(next_tick)
                    if svc.reports != reports:       # a report: into `starts` now, its window freed
                        self._collect(final=False)
                    busy = False
                    k += 1
                    if idle >= 4:                # a quiet bus: the timeout state has settled
                        k = max(k, math.floor((t - t0) / tick_s - 0.5))
                    next_tick = t0 + (k + 0.5) * tick_s
                busy = True
                if msg is None:
                    counts["read"] += 1
                    counts["ignored"] += 1
                else:
                    bus.append(msg)
            progress(len(chunk))
            self._keep_frames()
        if t0 is not None:
            svc.tick(next_tick)
        self.ever_rx |= {name for name, t in svc.decoder.last_rx.items() if t is not None}
        summary = svc.decoder.summary()
        self.frames.update({f"rejected:{r}": n for r, n in summary.pop("rejected").items()})
        self.frames.update({k: v for k, v in summary.items() if k not in ("read", "rejected_total")})

    # ---- another DBC: every role moved to one sample clock (ecu.resample) -------------
    def _mapped(self, cols) -> None:
        """Each role's message has its own sample clock (period, phase, latency); the roles are
        moved to the clock of the slowest required message (ties: engine_speed's) as interval
        means (ecu.resample: a speed is a mean over its period, a torque a value at its sample
        instant unless --sampling says otherwise).  A target interval that a role's frames do not
        cover (a lost frame) is a lost sample of that channel; more than TIMEOUT_CYCLES in a row
        is an input timeout, as in the ECU (a running start is aborted, the estimate restarts)."""
        from ecu.sample import Sample
        from ecu.resample import fit_grid, hold_to_clock, to_clock
        roles, pipe = self.roles, self.pipe
        grids = {}
        for name, (ts, _) in cols.items():
            if ts.size >= 2 and np.any(np.diff(ts) > 0):
                grids[name] = fit_grid(ts)
        if not all(roles[r].message.name in grids for r in REQUIRED):
            return
        need = [roles[r].message.name for r in REQUIRED]
        clock = max(need, key=lambda n: (round(grids[n].period, 6), n == roles["engine_speed"].message.name))
        ref = grids[clock]
        cycle = round(ref.period, 6)
        self.clock = (clock, cycle)
        pipe.set_input_cycle(cycle)
        engine_msg, motor_msg = roles["engine_speed"].message, roles["motor_speed"].message
        if two_senders(engine_msg, motor_msg, grids[engine_msg.name], grids[motor_msg.name]):
            # two senders: i from the speeds' ratio, and (unless told not to) their relative timing
            # fitted, known only to the latency spread of the bus
            cfg = dataclasses.replace(pipe.analysis_config, kinematic_gear_ratio=True)
            if self.estimate_timing is not False:
                spread = math.hypot(grids[engine_msg.name].jitter_s, grids[motor_msg.name].jitter_s)
                cfg = dataclasses.replace(cfg, max_timing_s=MAX_TIMING_S, timing_prior_s=max(spread / 2, 1e-5))
            pipe.analysis_config = cfg
        target = ref.t0 + ref.period * np.arange(ref.seq[0], ref.seq[-1] + 1)
        for name in sorted(set(need) - {clock}):
            if grids[name].period < ref.period / 1.5:
                self.warnings.append(f"{name} ({1e3 * grids[name].period:.3g} ms) is averaged to the sample clock "
                                     f"of {clock} ({1e3 * ref.period:.3g} ms)")
        series = {}
        for r in (x for x in INPUTS if x in roles):
            name = roles[r].message.name
            g, vals = grids.get(name), cols[name][1][r]
            if g is None:
                series[r] = np.full(target.size, np.nan)
            elif r == "fuel_injection":
                series[r] = hold_to_clock(g, vals, target, TIMEOUT_CYCLES * g.period)
            else:
                series[r] = to_clock(g, vals, self.sampling[r], target, ref.period)
        engine = series["engine_speed"]
        isg = np.where(np.isfinite(series["motor_torque"]), series["motor_speed"], np.nan)
        lost_e, lost_i = ~np.isfinite(engine), ~np.isfinite(isg)
        late_e, late_i = _run_length(lost_e) > TIMEOUT_CYCLES, _run_length(lost_i) > TIMEOUT_CYCLES
        prev, restart, timed_out = None, True, set()
        for k, tk in enumerate(target.tolist()):
            late = {roles["engine_speed"].message.name} if late_e[k] else set()
            late |= {roles["motor_speed"].message.name} if late_i[k] else set()
            for name in sorted(late - timed_out):
                self._aborted(pipe.abort(pipe.last_t or 0.0, f"{name} timeout"))
            timed_out = late
            if late:
                pipe.reset_estimator()
                restart = True
                continue
            if lost_e[k] and lost_i[k]:
                continue
            n = 1 if restart or prev is None else k - prev
            prev, restart = k, False
            fuel = series.get("fuel_injection")
            fuel = None if fuel is None or not math.isfinite(fuel[k]) else bool(fuel[k])
            torque = float(series["motor_torque"][k]) if not lost_i[k] else math.nan
            for ev in pipe.feed(Sample(tk, n * cycle, float(engine[k]), float(isg[k]), torque, fuel, k)):
                if type(ev).__name__ == "StartAborted":
                    self._aborted(ev)

    # ---- results ---------------------------------------------------------------------
    def why_no_start(self, counts) -> str:
        """One line: why the log gave no complete start."""
        p, c = self.pipe, self.pipe.start_config
        if not counts["read"]:
            return "no CAN frames in the input"
        if not counts["data"]:
            return "no classic data frames in the input (only error, remote or CAN FD frames)"
        missing = [f"{r} ({self.roles[r].ref}, ID 0x{self.roles[r].message.frame_id:X})" for r in INPUTS
                   if r in self.roles and not self.extract.seen[self.roles[r].message.name]]
        if missing:
            return "no frame in the log for " + ", ".join(missing)
        if not p.samples:
            rejected = self.frame_counts(counts)["rejected_by_reason"]
            rejected = ", ".join(f"{k} {v}" for k, v in rejected.items()) or "none"
            ok = (lambda n: n in self.ever_rx) if self.contract else (lambda n: self.extract.good[n] > 0)
            never = sorted(n for n, (_, _, rs) in self.extract.msgs.items()
                           if not ok(n) and {r.name for r in rs} & set(INPUTS))
            return ("no usable input sample: " + (f"no {' or '.join(never)} frame passed the checks" if never
                    else "the input streams never lined up in time") + f" (rejected frames: {rejected})")
        if self.aborted:
            return "; ".join(f"start {a['start_id']} aborted at t = {a['t']:.3f} s: {a['reason']}"
                             for a in self.aborted)
        if p.rpm[1] <= c.crank_speed_rpm:
            return f"the engine never started: engine speed stayed at or below {p.rpm[1]:.0f} rpm"
        if not p.armed:
            return (f"the engine was never at rest (below {c.rest_speed_rpm:g} rpm for "
                    f"{c.rest_hold_s:g} s; speed {p.rpm[0]:.0f} … {p.rpm[1]:.0f} rpm)")
        return (f"the ISG torque never exceeded {c.crank_torque_nm:g} N·m while the engine "
                f"turned from rest (max |torque| {p.torque:.1f} N·m, speed up to {p.rpm[1]:.0f} rpm)")

    def frame_counts(self, counts) -> dict:
        """The frame statistics of the JSON: the log's, then the ECU decoder's or Extract's."""
        ex = self.extract.stats
        f = self.frames if self.contract else Counter(
            {"accepted": ex["decoded"], "ignored": ex["ignored"], "rejected:unknown_id": ex["unknown_id"],
             **{f"rejected:{k}": ex[k] for k in ("dlc", "decode", "range") if ex[k]}})
        apart = ("error_frame", "remote_frame", "fd_frame", "unknown_id")     # counted on their own
        by_reason = {k[9:]: v for k, v in f.items() if k.startswith("rejected:") and k[9:] not in apart}
        return {**counts, "decoded": f["accepted"], "rejected": sum(by_reason.values()),
                "rejected_by_reason": by_reason, "unknown_id": f["rejected:unknown_id"], "ignored": f["ignored"],
                "samples": self.pipe.samples, "no_timestamp": ex["no_timestamp"],
                **({k: f[k] for k in ("unpaired", "lost_frames")} if self.contract else {})}
