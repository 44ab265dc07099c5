"""The fleet table: one row per engine start, Parquet (pyarrow) or CSV.

Columns: ``vehicle``, ``source``, then the keys of the ``tools.analyze --json`` start entry in
its order (``start_id``, ``t_start``, …, ``natural_frequency_hz``, …, ``params_accepted``,
``reasons``, …) with two rules: a nested object's keys become ``parent.key`` columns
(``std_errors.keq``, ``truth.damper_torque_rmse_nm``; the start entry's own ``source`` is
replaced by the fleet's), a list is one cell holding its JSON (``band_hz`` = ``"[12.1, 18.7]"``,
``reasons`` = ``"[]"``).  Then ``error`` (why the log gave no start: a corrupt log, a bad DBC,
"no complete engine start: …"; such a row has the vehicle and source only), ``log_warnings``
(the log's warnings, JSON) and ``tool_version``.  ``analysis_ms`` is the only column that
changes between two runs of the same logs (it is a CPU time).

Rows are sorted by (vehicle, source, t_start, start_id), so the table does not depend on the
order in which the workers finished.
"""
from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

LEAD = ("vehicle", "source")
TAIL = ("error", "log_warnings", "tool_version")
VARYING = ("analysis_ms",)          # measured CPU time: differs from run to run


def flatten(entry: dict, prefix: str = "") -> dict:
    """{key: value} with nested dicts as ``parent.key`` and lists as JSON strings."""
    out = {}
    for k, v in entry.items():
        name = prefix + k
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        elif isinstance(v, (list, tuple)):
            out[name] = json.dumps(v, allow_nan=False)
        else:
            out[name] = v
    return out


def rows_of(result: dict, vehicle: str, source: str) -> list[dict]:
    """The table rows of one task result (tools.fleet.engines.analyse_log)."""
    tail = {"log_warnings": json.dumps(result.get("warnings") or []) if result.get("warnings") else None,
            "tool_version": result.get("tool_version")}
    if result.get("error") or not result.get("starts"):
        error = result.get("error") or f"no complete engine start: {result.get('why_no_start')}"
        return [{"vehicle": vehicle, "source": source, "error": error, **tail}]
    rows = []
    for s in result["starts"]:
        body = flatten({k: v for k, v in s.items() if k != "source"})
        rows.append({"vehicle": vehicle, "source": source, **body, "error": None, **tail})
    return rows


def _order(v):
    return (v is None, v if isinstance(v, (int, float)) else 0)


def sort_rows(rows: list[dict]) -> list[dict]:
    return sorted(rows, key=lambda r: (r["vehicle"], r["source"], _order(r.get("t_start")),
                                       _order(r.get("start_id"))))


def columns(rows: list[dict]) -> list[str]:
    """vehicle, source, the result keys in order of first appearance over the rows, the tail."""
    seen = dict.fromkeys(LEAD)
    for r in rows:
        seen.update(dict.fromkeys(k for k in r if k not in TAIL))
    return list(seen) + list(TAIL)


def complete(rows: list[dict]) -> tuple[list[str], list[dict]]:
    """(columns, rows) sorted, every row with every column (None where it has no value)."""
    rows = sort_rows(rows)
    cols = columns(rows)
    return cols, [{c: r.get(c) for c in cols} for r in rows]


def have_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def _arrow_column(values):
    import pyarrow as pa
    if any(isinstance(v, float) for v in values) and all(v is None or isinstance(v, (int, float))
                                                         and not isinstance(v, bool) for v in values):
        values = [None if v is None else float(v) for v in values]
    try:
        return pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError):   # mixed kinds in one column: keep them as JSON text
        return pa.array([None if v is None else json.dumps(v) for v in values], pa.string())


def write_table(rows: list[dict], out, quiet: bool = False) -> Path:
    """Write the rows to ``out`` (.parquet or .csv); a .parquet without pyarrow is written as
    CSV beside it (said on stderr).  Returns the path written."""
    out = Path(out)
    cols, rows = complete(rows)
    if out.suffix.lower() == ".parquet":
        if have_pyarrow():
            import pyarrow as pa
            import pyarrow.parquet as pq
            table = pa.table({c: _arrow_column([r[c] for r in rows]) for c in cols})
            tmp = out.with_name(out.name + ".tmp")
            pq.write_table(table, tmp)
            tmp.replace(out)
            return out
        out = out.with_suffix(".csv")
        print(f"warning: pyarrow is not installed: writing CSV to {out} (pip install -e '.[parquet]')",
              file=sys.stderr)
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        w.writerows([_csv_cell(r[c]) for c in cols] for r in rows)
    tmp.replace(out)
    return out


def _csv_cell(v):
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return v


def read_table(path) -> list[dict]:
    """The rows of a fleet table (.parquet with pyarrow, .csv with the csv module: numbers,
    true/false and empty cells converted back)."""
    path = Path(path)
    if path.suffix.lower() == ".parquet":
        import pyarrow.parquet as pq
        return pq.read_table(path).to_pylist()
    with open(path, newline="", encoding="utf-8") as f:
        return [{k: _csv_value(k, v) for k, v in r.items()} for r in csv.DictReader(f)]


def _csv_value(col: str, v: str):
    if v == "":
        return None
    if col in LEAD or col in TAIL:
        return v
    if v in ("true", "false"):
        return v == "true"
    for kind in (int, float):
        try:
            return kind(v)
        except ValueError:
            pass
    return v
