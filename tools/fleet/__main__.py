"""python -m tools.fleet — analyse a fleet's logs on all cores or on a Dask cluster into one table.

    python -m tools.fleet [DIR] [--manifest CSV] --out TABLE.parquet|.csv
                          [--dbc PATH --map ROLE=MESSAGE.SIGNAL ... --unit ROLE=UNIT ... --sampling ROLE=mean|point ...]
                          [--identify] [--estimate-timing/--no-estimate-timing] [--params PATH] [--no-learn]
                          [--vpo N] [--tick-ms MS] [--gear-ratio-tolerance PCT]
                          [--workers N | --dask ADDRESS|local] [--cache PATH | --no-cache] [--report DIR] [-q] [--debug]

DIR: every log under it (any format tools.analyze reads), the vehicle id = the first folder
below DIR.  --manifest: a CSV ``path,vehicle[,dbc,map,unit,sampling,params]`` (paths relative
to it; see tools/fleet/discover.py), with DIR or alone.  Each log is analysed as
``python -m tools.analyze LOG`` with the options given (each log on its own: nothing learned
carries from one log into the next), a few consecutive logs a task (about 4 tasks a worker:
tools.fleet.engines.batches).  A log that fails is its row with ``error`` set.

Exit status: 0 table written; 1 table written but no log held a complete start; 2 bad input
(one ``error:`` line).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dbc.errors import UsageError
from tools.cli import UsageParser


def build_parser() -> argparse.ArgumentParser:
    p = UsageParser(prog="python -m tools.fleet", description=__doc__.split("\n")[0].split(" — ")[1])
    p.add_argument("dir", nargs="?", metavar="DIR", help="folder of logs, one sub-folder per vehicle")
    p.add_argument("--manifest", metavar="CSV", help="path,vehicle[,dbc,map,unit,sampling,params] per log")
    p.add_argument("--out", required=True, metavar="TABLE", help="the table: .parquet (pyarrow) or .csv")
    a = p.add_argument_group("analysis (as python -m tools.analyze)")
    a.add_argument("--dbc", metavar="PATH", help="database (.dbc .kcd .arxml .sym; default: ours)")
    a.add_argument("--map", action="append", metavar="ROLE=MESSAGE.SIGNAL", help="signal of a role (repeat)")
    a.add_argument("--unit", action="append", metavar="ROLE=UNIT", help="unit of a role's signal (repeat)")
    a.add_argument("--sampling", action="append", metavar="ROLE=mean|point", help="how a role was sampled (repeat)")
    a.add_argument("--identify", action="store_true", help="blind: identify the drivetrain from each log")
    a.add_argument("--estimate-timing", action=argparse.BooleanOptionalAction, default=None,
                   help="fit the engine speed's timing against the motor's")
    a.add_argument("--params", metavar="PATH", help="nominal observer model (JSON/TOML)")
    a.add_argument("--no-learn", action="store_true", help="keep the nominal parameters")
    a.add_argument("--vpo", type=int, default=15, help="CWT voices per octave (default 15)")
    a.add_argument("--tick-ms", type=float, default=20.0, help="ECU tick replayed with our DBC (default 20)")
    a.add_argument("--gear-ratio-tolerance", type=float, default=0.3, metavar="PCT",
                   help="a learned gear ratio more than PCT %% off the nominal one is not learned (default 0.3)")
    r = p.add_argument_group("where it runs")
    eng = r.add_mutually_exclusive_group()
    eng.add_argument("--dask", metavar="ADDRESS", help="a Dask scheduler (tcp://HOST:8786) or 'local' "
                                                        "(a LocalCluster of --workers processes); needs the fleet extra")
    r.add_argument("--workers", type=int, metavar="N", help="worker processes (default: every core)")
    c = p.add_argument_group("cache and report")
    cache = c.add_mutually_exclusive_group()
    cache.add_argument("--cache", metavar="PATH", help="SQLite cache of analysed logs (default: TABLE.cache.sqlite)")
    cache.add_argument("--no-cache", action="store_true", help="analyse everything, keep nothing")
    c.add_argument("--report", metavar="DIR", help="per-vehicle trends and report (tools.fleet.trend)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def options_of(args):
    from tools.fleet.discover import AnalysisOptions
    from tools.logio.units import parse_pairs
    pairs = lambda items, opt, what: tuple(sorted(parse_pairs(items, opt, what).items()))
    for path, opt in ((args.dbc, "--dbc"), (args.params, "--params")):
        if path is not None and not Path(path).is_file():
            raise UsageError(f"{opt} {path}: no such file")
    return AnalysisOptions(
        dbc=str(Path(args.dbc).resolve()) if args.dbc else None,
        mapping=pairs(args.map, "--map", "MESSAGE.SIGNAL"), units=pairs(args.unit, "--unit", "UNIT"),
        sampling=pairs(args.sampling, "--sampling", "mean|point"),
        params=str(Path(args.params).resolve()) if args.params else None, identify=args.identify or None,
        estimate_timing=args.estimate_timing, learn=not args.no_learn, vpo=args.vpo, tick_ms=args.tick_ms,
        gear_ratio_tolerance=args.gear_ratio_tolerance)


def _report_writer():
    try:
        from tools.fleet.trend import write_report
    except ImportError as exc:
        raise UsageError(f"--report is not available in this build (tools.fleet.trend: {exc})") from None
    return write_report


def run(args) -> int:
    from tools.fleet import discover
    if args.dir is None and args.manifest is None:
        raise UsageError("give DIR, --manifest CSV or both")
    out = Path(args.out)
    if out.suffix.lower() not in (".parquet", ".csv"):
        raise UsageError(f"--out {args.out}: the table is .parquet or .csv")
    if not out.parent.is_dir():
        raise UsageError(f"--out {args.out}: no such folder {out.parent}")
    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be >= 1")
    if args.dask:
        from tools.fleet.engines import require_dask
        require_dask()
    write_report = _report_writer() if args.report else None
    cache_path = None if args.no_cache else Path(args.cache or str(out) + ".cache.sqlite")
    options = options_of(args)
    skip = [out, out.with_suffix(".csv")] + ([cache_path] if cache_path else [])
    entries = discover.discover(args.dir, options, skip) if args.dir else []
    if args.manifest:
        entries = discover.merge(entries, discover.read_manifest(args.manifest, options, skip))
    if not entries:
        raise UsageError(f"{args.dir}: no log found (formats: see python -m tools.analyze --help)")
    from tools.fleet.runner import run_fleet
    progress = not args.quiet and sys.stderr.isatty()
    fleet = run_fleet(entries, cache_path, "dask" if args.dask else "pool", args.workers,
                      args.dask or "local", progress=progress, check=options)
    from tools.fleet.cache import record_table, table_up_to_date
    # nothing new (the same results, vehicles and sources): the table already written stays
    digest = fleet.rows_digest if cache_path else None
    written = table_up_to_date(cache_path, out, digest) if digest else None
    up_to_date = written is not None
    if not up_to_date:
        from tools.fleet.table import write_table
        try:
            written = write_table(fleet.rows, out)
        except OSError as exc:
            raise UsageError(f"--out {args.out}: cannot write: {exc.strerror or exc}") from None
        if digest:
            record_table(cache_path, out, written, digest)
    if write_report is not None:
        write_report(fleet.rows, Path(args.report))
    if not args.quiet:
        rss = max(fleet.worker_peak_rss_mb.values(), default=None)
        print(f"fleet: {fleet.logs} logs of {fleet.vehicles} vehicles ({fleet.analysed} analysed, {fleet.cached} "
              f"from the cache), {fleet.starts} starts, {fleet.aborted} aborted, {fleet.errors} logs without a "
              f"start; {fleet.wall_s:.1f} s" + (f", worker peak RSS {rss} MB" if rss else "") + f" -> {written}"
              + (" (up to date)" if up_to_date else ""),
              file=sys.stderr)
        if fleet.version_mismatch:
            print(f"warning: {fleet.version_mismatch} results came from workers running other code "
                  "(not cached)", file=sys.stderr)
    return 0 if fleet.starts else 1


def main(argv=None) -> int:
    from tools.cli import run_main
    from tools.logio.base import LogError
    return run_main(run, build_parser().parse_args(argv), (LogError, UsageError))


if __name__ == "__main__":
    sys.exit(main())
