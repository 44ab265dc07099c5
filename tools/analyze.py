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
from pathlib import Path

import numpy as np

from dbc.cli import prog
from dbc.errors import UsageError
from tools.cli import UsageParser
from tools.logio.units import parse_pairs, resolve_roles
from tools.plot import Recorder, plot_starts, print_table, require_matplotlib
from tools.replay import Analyzer

# frames per chunk read (tools.logio): a chunk's decoded columns are what the replay holds at once
# (65,536 frames: about 70 starts of a 10 ms plant log, ~10 MB)
CHUNK_FRAMES = 65536


def build_parser() -> argparse.ArgumentParser:
    p = UsageParser(prog=prog("tools.analyze"), description=__doc__.split("\n")[0])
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
    p.add_argument("--estimate-timing", action=argparse.BooleanOptionalAction, default=None,
                   help="fit the engine speed's timing against the motor's (default where the two speeds "
                        "come from two messages; --no-estimate-timing: trust the timestamps)")
    p.add_argument("--json", metavar="PATH", help="write the results as JSON")
    p.add_argument("--plot", metavar="PATH.png", help="one figure per start (-startN added when several)")
    p.add_argument("--params", metavar="PATH", help="nominal observer model (JSON/TOML), as python -m ecu")
    p.add_argument("--no-learn", action="store_true", help="keep the nominal parameters, as python -m ecu")
    p.add_argument("--vpo", type=int, default=15, help="CWT voices per octave (default 15)")
    p.add_argument("--gear-ratio-tolerance", type=float, default=0.3, metavar="PCT",
                   help="a learned gear ratio more than PCT %% off the nominal one is not learned, as "
                        "python -m ecu (default 0.3; 0: off)")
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


def make_pipeline(model, learn: bool = True, vpo: int = 15, tick_ms: float = 20.0, identify: bool = False,
                  gear_ratio_tolerance: float = 0.3) -> Recorder:
    from ecu.analysis import AnalysisConfig
    from ecu.plausibility import Plausibility
    if vpo < 1 or not 1.0 <= tick_ms <= 1000.0:
        raise UsageError("--vpo must be >= 1 and --tick-ms between 1 and 1000")
    if not 0.0 <= gear_ratio_tolerance <= 100.0:
        raise UsageError("--gear-ratio-tolerance must be between 0 and 100 (%)")
    return Recorder(model=model, learn=learn, identify=identify, keep_reports=None,     # every start of the log
                    analysis_config=dataclasses.replace(AnalysisConfig(), voices_per_octave=vpo),
                    plausibility=Plausibility(gear_ratio_tolerance=gear_ratio_tolerance / 100.0 or None))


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


def analyze_logs(paths, dbc=None, mapping=None, params=None, *, units=None, sampling=None, estimate_timing=None,
                 identify=None, learn=True,
                 vpo=15, tick_ms=20.0, gear_ratio_tolerance=0.3, progress=None, stdin=None,
                 keep_windows=True) -> LogAnalysis:
    """Analyse the logs and return all of it (starts, aborted starts, frame counts, warnings);
    ``analyze`` returns only the starts.  Arguments as ``analyze``; ``progress(n)`` is called
    with the number of frames of each chunk read; keep_windows=False: the starts' reports keep
    no window and no true torque (what the table and the JSON need: the memory of a long log
    then stays flat)."""
    from tools.logio.base import FrameCounts
    from tools.logio.readers import LogSource, expand_sources
    db = load_db(dbc)
    contract, roles = resolve_roles(db, dict(mapping or {}), dict(units or {}))
    if contract:                # the ECU's own decoder reads the inputs' cycle from the DBC
        import dbc as contract_dbc
        try:
            contract_dbc.check_input_cycles(db)
        except contract_dbc.DbcError as exc:
            raise UsageError(f"{dbc if dbc is not None and not hasattr(dbc, 'messages') else 'DBC'}: {exc}") from None
    if identify is None:        # blind where nothing describes the drivetrain: another DBC, no params
        identify = params is None and dbc is not None and not contract
    analyzer = Analyzer(db, roles, contract, make_pipeline(load_params_model(params), learn, vpo, tick_ms,
                                                           bool(identify), gear_ratio_tolerance),
                        tick_ms / 1000.0, dict(sampling or {}), estimate_timing, keep_windows=keep_windows)
    counts, warnings = FrameCounts().as_dict(), []
    for src in expand_sources(paths):
        source = LogSource([src], stdin=stdin, chunk_size=CHUNK_FRAMES)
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
    a dict or an ecu.model.DrivetrainModel.  options: units={role: unit}, estimate_timing=None (two senders: fit their timing; False: the timestamps), identify=None (blind: identify the
    drivetrain from the log; default: with another DBC and no params), sampling={role:
    "mean"|"point"}, learn=True, vpo=15, tick_ms=20.0, gear_ratio_tolerance=0.3 (%, 0: off; as python -m ecu).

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
                              learn=not args.no_learn, vpo=args.vpo, tick_ms=args.tick_ms,
                              gear_ratio_tolerance=args.gear_ratio_tolerance, progress=bar.update,
                              keep_windows=bool(args.plot))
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
