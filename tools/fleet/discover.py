"""Which logs a fleet run analyses, for which vehicle, with which options.

``discover(root, options)``: every log under ``root`` (recursively, any suffix tools.analyze
reads; hidden names skipped), sorted by path; the vehicle id is the first folder below
``root`` (``root/veh_a/2024/day1.log`` → ``veh_a``), a log directly in ``root`` takes the
name of ``root`` itself.

``read_manifest(csv, options)``: a CSV with a header, one row per log (or folder of logs):

    path,vehicle,dbc,map,unit,sampling,params
    veh_a/day1.log,veh_a,,,,,
    oem/veh_b,veh_b,oem.dbc,engine_speed=EMS_1.EMS_EngSpd;motor_speed=MCU_1.MCU_Spd,,,

``path`` and ``vehicle`` are required, the other columns optional.  Relative paths (path, dbc,
params) are relative to the manifest's folder; pairs (map, unit, sampling) are ROLE=VALUE
separated by ``;``.  An empty cell takes the command line's value, except that a row naming
its own ``dbc`` takes map, unit and sampling only from its own cells (another DBC's mapping
would not fit).  A bad manifest (missing column, unknown column, empty vehicle, missing file,
bad pair, a log listed twice) is a UsageError naming the line.
"""
from __future__ import annotations

import csv
import dataclasses
import os
from pathlib import Path

from dbc.errors import UsageError

MANIFEST_COLUMNS = ("path", "vehicle", "dbc", "map", "unit", "sampling", "params")


@dataclasses.dataclass(frozen=True)
class AnalysisOptions:
    """The arguments of ``tools.analyze.analyze_logs`` for one log (hashable, picklable).
    Pairs are sorted tuples of (role, value); dbc/params are absolute paths or None."""

    dbc: str | None = None
    mapping: tuple = ()
    units: tuple = ()
    sampling: tuple = ()
    params: str | None = None
    identify: bool | None = None
    estimate_timing: bool | None = None
    learn: bool = True
    vpo: int = 15
    tick_ms: float = 20.0
    gear_ratio_tolerance: float = 0.3

    def kwargs(self) -> dict:
        """Keyword arguments of analyze_logs (dbc and params apart)."""
        return {"mapping": dict(self.mapping), "units": dict(self.units), "sampling": dict(self.sampling),
                "identify": self.identify, "estimate_timing": self.estimate_timing, "learn": self.learn,
                "vpo": self.vpo, "tick_ms": self.tick_ms, "gear_ratio_tolerance": self.gear_ratio_tolerance}


@dataclasses.dataclass(frozen=True)
class LogEntry:
    """One log of the fleet: its file, its name in the table (``source``: the path relative to
    the fleet's root, with /), its vehicle and the options it is analysed with."""

    path: Path
    source: str
    vehicle: str
    options: AnalysisOptions


def _is_log(path: Path, suffixes: tuple) -> bool:
    return path.name.lower().endswith(suffixes)


def _walk(folder: Path, skip: set) -> list[tuple[Path, Path]]:
    """(path, resolved path) of every log file under folder (sorted, hidden names and the skip
    paths left out)."""
    from tools.logio.readers import supported_suffixes
    suffixes = tuple(supported_suffixes())
    found = []
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in filenames:
            p = Path(dirpath, name)
            if not name.startswith(".") and _is_log(p, suffixes):
                real = p.resolve()
                if real not in skip and p.is_file():
                    found.append((p, real))
    return sorted(found)


def _source(path: Path, root: Path) -> str:
    """path relative to root (symbolic links not followed), else absolute."""
    path, root = Path(os.path.abspath(path)), Path(os.path.abspath(root))
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.as_posix()


def discover(root, options: AnalysisOptions, skip=()) -> list[LogEntry]:
    """The logs under root, vehicle = first folder below root (see the module docstring)."""
    root = Path(root)
    if not root.is_dir():
        raise UsageError(f"{root}: not a directory")
    skip = {Path(s).resolve() for s in skip}
    out = []
    root_name = root.resolve().name
    for p, real in _walk(root, skip):
        rel = p.relative_to(root)
        vehicle = rel.parts[0] if len(rel.parts) > 1 else root_name
        out.append(LogEntry(real, rel.as_posix(), vehicle, options))
    return out


def _pairs(cell: str, what: str, where: str) -> tuple:
    from tools.logio.units import parse_pairs
    items = [x for x in cell.replace(";", " ").split() if x]
    try:
        return tuple(sorted(parse_pairs(items, what, "VALUE").items()))
    except UsageError as exc:
        raise UsageError(f"{where}: {exc}") from None


def read_manifest(path, options: AnalysisOptions, skip=()) -> list[LogEntry]:
    """The manifest's logs (see the module docstring); UsageError naming the line when bad."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"{path}: cannot read the manifest: {getattr(exc, 'strerror', None) or exc}") from None
    rows = csv.reader(text.splitlines())
    header = [h.strip().lower() for h in next(rows, [])]
    missing = [c for c in ("path", "vehicle") if c not in header]
    unknown = [c for c in header if c not in MANIFEST_COLUMNS]
    if missing or unknown or len(set(header)) != len(header):
        raise UsageError(f"{path}: line 1: the header needs path and vehicle, may have "
                         f"{', '.join(MANIFEST_COLUMNS[2:])}; "
                         + (f"missing {', '.join(missing)}" if missing else
                            f"unknown column {', '.join(unknown)}" if unknown else "a column repeated"))
    base, skip = Path(os.path.abspath(path)).parent, {Path(s).resolve() for s in skip}
    out, seen = [], {}
    for line, cells in enumerate(rows, start=2):
        if not any(c.strip() for c in cells):
            continue
        where = f"{path}: line {line}"
        if len(cells) > len(header):
            raise UsageError(f"{where}: {len(cells)} cells for {len(header)} columns")
        row = {h: (cells[i].strip() if i < len(cells) else "") for i, h in enumerate(header)}
        if not row["path"] or not row["vehicle"]:
            raise UsageError(f"{where}: path and vehicle must not be empty")
        target = base / row["path"]
        if not target.exists():
            raise UsageError(f"{where}: {row['path']}: no such file or directory")
        opts = options
        if row.get("dbc"):
            dbc = base / row["dbc"]
            if not dbc.is_file():
                raise UsageError(f"{where}: dbc {row['dbc']}: no such file")
            opts = dataclasses.replace(opts, dbc=str(dbc.resolve()), mapping=(), units=(), sampling=())
        for col, what, field in (("map", "map", "mapping"), ("unit", "unit", "units"),
                                 ("sampling", "sampling", "sampling")):
            if row.get(col):
                opts = dataclasses.replace(opts, **{field: _pairs(row[col], what, where)})
        if row.get("params"):
            params = base / row["params"]
            if not params.is_file():
                raise UsageError(f"{where}: params {row['params']}: no such file")
            opts = dataclasses.replace(opts, params=str(params.resolve()))
        files = _walk(target, skip) if target.is_dir() else [(target, target.resolve())]
        if target.is_dir() and not files:
            raise UsageError(f"{where}: {row['path']}: the folder holds no log")
        for p, real in files:
            if real in seen:
                raise UsageError(f"{where}: {_source(p, base)} is listed already (line {seen[real]})")
            seen[real] = line
            out.append(LogEntry(real, _source(p, base), row["vehicle"], opts))
    if not out:
        raise UsageError(f"{path}: the manifest lists no log")
    return sorted(out, key=lambda e: e.source)


def merge(found: list[LogEntry], listed: list[LogEntry]) -> list[LogEntry]:
    """DIR and --manifest together: the manifest's entry wins for a log both name."""
    by_path = {e.path: e for e in found}
    by_path.update({e.path: e for e in listed})
    return sorted(by_path.values(), key=lambda e: (e.source, str(e.path)))
