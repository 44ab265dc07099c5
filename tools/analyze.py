"""Find the engine starts in CAN logs and run the live ECU's estimator on each of them.

    python -m tools.analyze LOG [LOG ...] [--dbc PATH] [--map ROLE=MESSAGE.SIGNAL ...]
                            [--unit ROLE=UNIT ...] [--sampling ROLE=mean|point ...]
                            [--json PATH] [--plot PATH.png]
                            [--params PATH] [--no-learn] [--vpo N] [--tick-ms MS] [-q] [--debug]

LOG: a file (.asc .blf .log .trc .csv .db, .mf4 with asammdf, .gz variants), a directory or
``-`` (candump text on stdin), read with tools.logio.  Each source is one recording: a fresh
input decoder per source, a start still running at its end is aborted; the estimator (and
what it learned) carries on into the next source, as the ECU does with its store.

Roles (tools.logio.units): engine_speed, motor_speed, motor_torque (required), fuel_injection,
damper_torque_true (optional, the truth to validate against).  With our DBC (the default, or
--dbc with the contract messages, and no --map/--unit other than the contract signals) the log
is replayed into ecu.service.EcuService itself (InputDecoder + EcuPipeline) on the log's clock:
ticks every --tick-ms, each draining the frames stamped up to it, so samples, input timeouts
and results are those of the live ECU for the same frames.

Another DBC needs --map for the required roles; units come from its unit strings unless
--unit ROLE=UNIT overrides them.  Alignment (ecu.resample): each role's message has its own sample
clock, a regular grid fitted to its frames' timestamps (phase at their lower envelope: frames are
late, never early); every role is moved to the clock of the slowest required message as interval
means: a speed is a mean over its sender's period (its angle is interpolated), a torque the value
at its sample instant (interpolated and integrated), --sampling ROLE=mean|point overrides (our
contract's signals are means).  Timestamps cannot tell a sender's latency from its sampling
phase: an unknown extra latency of one sender is a timing error between the shafts (0.3 ms moved
Keq by +12 % on our plant's log).  A target interval that a role's frames do not cover is a lost
sample of that channel; more than 3 in a row is an input timeout as in the ECU (a running start
is aborted, the estimate restarts).

Frame hygiene: error, remote and CAN FD frames, wrong DLC, unknown IDs, E2E failures (our DBC),
values outside the DBC range are counted and reported, never decoded as data.
Exit status: 0 results written; 1 no complete start (the reason is printed); 2 bad input.
Errors: one ``error:`` line on stderr (a traceback only with --debug).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from dbc.cli import prog
from dbc.errors import UsageError
from tools.logio.units import INPUTS, REQUIRED, Extract, parse_pairs, resolve_roles
from tools.plot import Recorder, aligned_truth, plot_starts, print_table, require_matplotlib, truth_of
from tools.rig.replay_bus import ReplayBus

TIMEOUT_CYCLES = 3.0
# s: how far two senders' sample instants may be off what their timestamps say (a frame's latency,
# queueing and transmission on a busy bus: 0.15-2 ms); with --estimate-timing the learning looks
# for the engine speed's timing within it (ecu.analysis, AnalysisConfig.max_timing_s).  Off by
# default: foreign-sim, 14 clean starts, mean Keq 3.74 -> 0.98 %, J_ISG 7.10 -> 3.28 %, i 0.14 ->
# 0.05 % (the estimate 0.17-0.23 ms against the true 0.19-0.22); 14 noisy starts Keq 3.22 -> 5.00 %,
# max 6.5 -> 18.4 % (the speed noise biases the estimate: up to 1.2 ms)
MAX_TIMING_S = 2e-3
# how a mapped role's signal was sampled (ecu.resample): speeds from tooth counts are means over
# the sender's period; a torque on the bus is the controller's value at the sample instant.
# Our own DBC's IsgTorque is a mean (its comment): the contract path does not resample.
DEFAULT_SAMPLING = {"engine_speed": "mean", "motor_speed": "mean", "motor_torque": "point"}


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


def _messages(chunk):
    import can
    from tools.logio.base import KIND_ERROR, KIND_FD, KIND_REMOTE
    ts, ids, ext = chunk.timestamp.tolist(), chunk.arbitration_id.tolist(), chunk.is_extended.tolist()
    for i, (kind, dlc) in enumerate(zip(chunk.kind.tolist(), chunk.dlc.tolist())):
        if math.isfinite(ts[i]):
            yield can.Message(timestamp=ts[i], arbitration_id=ids[i], is_extended_id=ext[i],
                              is_error_frame=kind == KIND_ERROR, is_remote_frame=kind == KIND_REMOTE,
                              is_fd=kind == KIND_FD, dlc=dlc, data=chunk.payload(i), check=False)


class Analyzer:
    """Runs the ECU pipeline over the frames of one source after the other."""

    def __init__(self, db, roles: dict, contract: bool, pipeline: Recorder, tick_s: float = 0.02,
                 sampling: dict | None = None, estimate_timing: bool = False):
        self.db, self.roles, self.contract, self.pipe, self.tick_s = db, roles, contract, pipeline, tick_s
        self.extract = Extract(db, roles, strict=contract)
        self.starts, self.aborted, self.faults, self.warnings = [], [], [], []
        self.frames, self.ever_rx = Counter(), set()     # ever_rx: input messages the ECU accepted
        self.sampling = sampling_of(roles, sampling or {})
        self.estimate_timing = estimate_timing

    def run(self, source: str, chunks, progress=lambda n: None) -> None:
        self.source, first = source, len(self.pipe.reports)
        if self.contract:
            self._service(chunks, progress)
        else:
            for chunk in chunks:
                self.extract.feed(chunk)
                progress(len(chunk))
        cols = {name: self.extract.take(name) for name in self.extract.msgs}
        if not self.contract:
            self._mapped(cols)
        elif (period := _period(cols[self.roles["motor_torque"].message.name][0])) and \
                abs(period / self.service.decoder.nominal_cycle_s - 1) > 0.25:
            self.warnings.append(f"{source}: the input frames come every {1e3 * period:g} ms, the DBC's cycle "
                                 f"time is {1e3 * self.service.decoder.nominal_cycle_s:g} ms: the ECU measured "
                                 f"the cycle and used {1e3 * self.service.decoder.cycle_s:g} ms")
        self._aborted(self.pipe.abort(self.pipe.last_t or 0.0, "the log ended during the start"))
        truth = self.roles.get("damper_torque_true")
        ts, vals = cols[truth.message.name] if truth else (None, {})
        for report in self.pipe.reports[first:]:
            window = report.window
            true = aligned_truth(window, ts, vals[truth.name]) if truth else None
            t = truth_of(window, true, self.pipe.analysis_config) if truth else None
            self.starts.append((report, source, t, true))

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
        svc = self.service = EcuService(bus, self.pipe, db=self.db, tick_s=self.tick_s, emit=self._emit)
        t0, k, idle = None, 0, 0
        tick = lambda k: t0 + (k + 0.5) * self.tick_s      # drains the frames stamped up to it
        for chunk in chunks:
            self.extract.feed(chunk)
            for msg in _messages(chunk):
                t0 = msg.timestamp if t0 is None else t0
                while msg.timestamp > tick(k):
                    idle = 0 if bus else idle + 1
                    svc.tick(tick(k))
                    k += 1
                    if idle >= 4:                # a quiet bus: the timeout state has settled
                        k = max(k, math.floor((msg.timestamp - t0) / self.tick_s - 0.5))
                bus.append(msg)
            progress(len(chunk))
        if t0 is not None:
            svc.tick(tick(k))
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
        if self.estimate_timing and roles["engine_speed"].message.name != roles["motor_speed"].message.name:
            # two senders: their relative timing is known only to the latency spread of the bus
            spread = math.hypot(*(grids[roles[r].message.name].jitter_s for r in ("engine_speed", "motor_speed")))
            pipe.analysis_config = dataclasses.replace(pipe.analysis_config, max_timing_s=MAX_TIMING_S,
                                                       timing_prior_s=max(spread / 2, 1e-5))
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


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.print_usage(sys.stderr)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog=prog("tools.analyze"), description=__doc__.split("\n")[0])
    p.add_argument("logs", nargs="+", metavar="LOG", help="log file, directory or - (candump on stdin)")
    p.add_argument("--dbc", metavar="PATH", help="database (.dbc .kcd .arxml .sym; default: ours)")
    p.add_argument("--map", action="append", metavar="ROLE=MESSAGE.SIGNAL",
                   help="signal of a role: engine_speed, motor_speed, motor_torque, fuel_injection, "
                        "damper_torque_true (repeat)")
    p.add_argument("--unit", action="append", metavar="ROLE=UNIT", help="unit of a role's signal (repeat)")
    p.add_argument("--sampling", action="append", metavar="ROLE=mean|point",
                   help="how a mapped role was sampled: mean over the sender's period (default for speeds) "
                        "or the value at the sample instant (default for motor_torque); repeat")
    p.add_argument("--identify", action="store_true",
                   help="blind: identify the drivetrain from the log (default with another DBC and no --params)")
    p.add_argument("--estimate-timing", action="store_true",
                   help="fit the engine speed's timing against the motor's (two senders; clean logs: see README)")
    p.add_argument("--json", metavar="PATH", help="write the results as JSON")
    p.add_argument("--plot", metavar="PATH.png", help="one figure per start (-startN added when several)")
    p.add_argument("--params", metavar="PATH", help="nominal observer model (JSON/TOML), as python -m ecu")
    p.add_argument("--no-learn", action="store_true", help="keep the nominal parameters, as python -m ecu")
    p.add_argument("--vpo", type=int, default=15, help="CWT voices per octave (default 15)")
    p.add_argument("--tick-ms", type=float, default=20.0, help="ECU tick replayed with our DBC (default 20)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def parse_args(argv):
    return build_parser().parse_args(argv)


def load_db(db=None):
    """The database: ours (None), a cantools Database as given, or any file cantools reads."""
    import dbc
    if db is None:
        return dbc.load()
    if hasattr(db, "messages"):
        return db
    from tools.decode import load_database
    return load_database(str(db))


def load_params_model(params=None):
    """The nominal observer model: None (the default), an ecu.model.DrivetrainModel, a dict of its
    fields, or a JSON/TOML path (as python -m ecu --params); UsageError when it is not valid."""
    from ecu.model import DrivetrainModel, ModelError, load_model, model_from_dict
    try:
        if params is None:
            return DrivetrainModel()
        if isinstance(params, DrivetrainModel):
            return params
        if isinstance(params, dict):
            return model_from_dict(params, "params")
        return load_model(params)
    except ModelError as exc:
        raise UsageError(str(exc)) from None


def make_pipeline(model, learn: bool = True, vpo: int = 15, tick_ms: float = 20.0, identify: bool = False) -> Recorder:
    from ecu.analysis import AnalysisConfig
    if vpo < 1 or not 1.0 <= tick_ms <= 1000.0:
        raise UsageError("--vpo must be >= 1 and --tick-ms between 1 and 1000")
    return Recorder(model=model, learn=learn, identify=identify,
                    analysis_config=dataclasses.replace(AnalysisConfig(), voices_per_octave=vpo))


def _plain(o):
    """JSON-ready: NaN/inf → null, numpy scalars → Python numbers."""
    if isinstance(o, dict):
        return {k: _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    o = o.item() if isinstance(o, np.generic) else o
    return None if isinstance(o, float) and not math.isfinite(o) else o


@dataclasses.dataclass(frozen=True)
class StartResult:
    """One analysed engine start of a log: the fields of the ``--json`` start entry, plus the
    ECU's ``report`` (ecu.pipeline.StartReport, with the analysed ``window``) and, when the log
    carries the truth (damper_torque_true), the true torque at each window sample."""

    start_id: int
    t_start: float
    t_end: float
    resonance_frequency_hz: float | None
    resonance_amplitude_nm: float | None
    band_hz: list
    paper_frequency_hz: float | None
    paper_band_hz: list
    natural_frequency_hz: float | None
    damping_ratio: float | None
    keq: float | None
    gear_ratio: float | None
    inertia_isg: float | None
    inertia_ice: float | None
    std_errors: dict
    params_accepted: bool
    reasons: list
    samples: int
    analysis_ms: float
    model_source: str
    assumptions: list
    source: str
    truth: dict | None = None
    report: object = dataclasses.field(default=None, repr=False, compare=False)
    true_torque: object = dataclasses.field(default=None, repr=False, compare=False)

    @classmethod
    def of(cls, report, source: str, truth: dict | None = None, true_torque=None) -> "StartResult":
        return cls(**report.to_dict(), source=source, truth=truth, report=report, true_torque=true_torque)

    def to_dict(self) -> dict:
        """Exactly the start entry of ``tools.analyze --json`` (``truth`` only when known)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in ("truth", "report", "true_torque")}
        return _plain({**out, **({"truth": self.truth} if self.truth else {})})


@dataclasses.dataclass
class LogAnalysis:
    """Everything ``tools.analyze`` finds in its logs (what ``--json`` writes, as objects)."""

    starts: list            # [StartResult]
    aborted: list           # [{start_id, t, reason, source}]
    frames: dict            # the frame statistics
    faults: list
    inputs: dict            # {mode, cycle_s, roles}
    warnings: list          # one-line strings
    why_no_start: str | None    # the reason when there is no complete start
    config: object = None   # the pipeline's AnalysisConfig (for the figures)
    no_timestamps: bool = False

    def check_input(self) -> None:
        """UsageError when the logs cannot be analysed at all (no timestamps)."""
        if self.no_timestamps:
            raise UsageError("the log has no timestamps (candump without -t/-L?): cannot analyse")

    def to_dict(self) -> dict:
        """The ``--json`` document."""
        return _plain({"starts": [s.to_dict() for s in self.starts], "aborted": self.aborted,
                       "frames": self.frames, "faults": self.faults, "inputs": self.inputs,
                       "warnings": self.warnings})


def analyze_logs(paths, dbc=None, mapping=None, params=None, *, units=None, sampling=None, estimate_timing=False,
                 identify=None, learn=True,
                 vpo=15, tick_ms=20.0, progress=None, stdin=None) -> LogAnalysis:
    """Analyse the logs and return all of it (starts, aborted starts, frame counts, warnings);
    ``analyze`` returns only the starts.  Arguments as ``analyze``; ``progress(n)`` is called
    with the number of frames of each chunk read."""
    from tools.logio.base import FrameCounts
    from tools.logio.readers import LogSource, expand_sources
    db = load_db(dbc)
    contract, roles = resolve_roles(db, dict(mapping or {}), dict(units or {}))
    if identify is None:        # blind where nothing describes the drivetrain: another DBC, no params
        identify = params is None and dbc is not None and not contract
    analyzer = Analyzer(db, roles, contract, make_pipeline(load_params_model(params), learn, vpo, tick_ms,
                                                           bool(identify)),
                        tick_ms / 1000.0, dict(sampling or {}), estimate_timing)
    counts, warnings = FrameCounts().as_dict(), []
    for src in expand_sources(paths):
        source = LogSource([src], stdin=stdin)
        try:
            analyzer.run("<stdin>" if src == "-" else str(src), source, progress or (lambda n: None))
        finally:
            counts = {k: counts[k] + v for k, v in source.counts.as_dict().items()}
            warnings += source.warnings
    warnings += analyzer.warnings
    starts = [StartResult.of(r, src, t, true) for r, src, t, true in analyzer.starts]
    no_ts = bool(counts["data"]) and analyzer.extract.stats["no_timestamp"] == counts["data"]
    return LogAnalysis(
        starts=starts, aborted=analyzer.aborted, frames=analyzer.frame_counts(counts), faults=analyzer.faults,
        inputs={"mode": "contract" if contract else "mapped", "cycle_s": analyzer.pipe.cycle_s,
                "roles": {r: role.ref for r, role in roles.items()}},
        warnings=warnings, why_no_start=None if starts or no_ts else analyzer.why_no_start(counts),
        config=analyzer.pipe.analysis_config, no_timestamps=no_ts)


def analyze(paths, dbc=None, mapping=None, params=None, **options) -> list[StartResult]:
    """Find the engine starts in CAN logs and run the ECU's estimator on each (as the CLI).

    paths: a log file, directory or ``"-"`` (candump text on stdin), or a list of them; each file
    is one recording.  dbc: None (ours), a path or a cantools Database.  mapping: {role:
    "MESSAGE.SIGNAL"} for another DBC (roles: engine_speed, motor_speed, motor_torque,
    fuel_injection, damper_torque_true).  params: the nominal observer model, a JSON/TOML path,
    a dict or an ecu.model.DrivetrainModel.  options: units={role: unit}, estimate_timing=False, identify=None (blind: identify the
    drivetrain from the log; default: with another DBC and no params), sampling={role:
    "mean"|"point"}, learn=True, vpo=15, tick_ms=20.0.

    Returns one StartResult per complete start (``.to_dict()`` is the --json entry); the log's
    warnings go to ``warnings.warn``.  Raises dbc.errors.UsageError (bad DBC, mapping, params,
    a log without timestamps) and tools.logio.base.LogError (unreadable log)."""
    import warnings as _warnings
    result = analyze_logs(paths, dbc, mapping, params, **options)
    for w in result.warnings:
        _warnings.warn(w, stacklevel=2)
    result.check_input()
    return result.starts


def run(args) -> int:
    if args.plot:
        require_matplotlib()
    from tqdm import tqdm
    with tqdm(unit=" frames", unit_scale=True, file=sys.stderr, leave=False,
              disable=args.quiet or not sys.stderr.isatty()) as bar:
        result = analyze_logs(args.logs, args.dbc, parse_pairs(args.map, "--map", "MESSAGE.SIGNAL"),
                              args.params, units=parse_pairs(args.unit, "--unit", "UNIT"),
                              sampling=parse_pairs(args.sampling, "--sampling", "mean|point"),
                              estimate_timing=args.estimate_timing, identify=args.identify or None,
                              learn=not args.no_learn, vpo=args.vpo, tick_ms=args.tick_ms, progress=bar.update)
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    result.check_input()
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(result.to_dict(), indent=1, allow_nan=False), encoding="utf-8")
        except OSError as exc:
            raise UsageError(f"{args.json}: cannot write: {exc.strerror or exc}") from None
    if args.plot and result.starts:
        try:
            for path in plot_starts(args.plot, result.starts, result.config):
                print(f"plot: {path}", file=sys.stderr)
        except OSError as exc:
            raise UsageError(f"{args.plot}: cannot write: {exc.strerror or exc}") from None
    print_table([s.to_dict() for s in result.starts], result.aborted)
    print("frames: " + " ".join(f"{k}={v}" for k, v in result.frames.items() if not isinstance(v, dict)),
          file=sys.stderr)
    if not result.starts:
        print(f"error: no complete engine start: {result.why_no_start}", file=sys.stderr)
        return 1
    return 0


def main(argv=None) -> int:
    from tools.logio.base import LogError
    from tools.cli import run_main

    return run_main(run, parse_args(argv), (LogError, UsageError))


if __name__ == "__main__":
    sys.exit(main())
