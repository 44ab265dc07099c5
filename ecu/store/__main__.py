"""python -m ecu.store — look inside an ECU store (read only, no lock: works while the ECU runs).

    python -m ecu.store dump PATH                                  # the learned set and every start, as text
    python -m ecu.store export PATH --format csv|json [-o FILE]    # the start history as a table / JSON

Exit status 0, or 2 with one `error:` line (no such store, not an ECU store, bad arguments)."""
from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import time
from pathlib import Path

from .base import LEARNED, StoreError
from .db import COLUMNS, read_store


def _utc(t) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t)) if isinstance(t, (int, float)) else "-"


def _num(v) -> str:
    return "-" if v is None else f"{v:.6g}"


def dump(data: dict) -> str:
    starts = data["starts"]
    counts = {s: sum(r["status"] == s for r in starts) for s in ("accepted", "rejected", "aborted")}
    out = [f"store {data['path']}: {len(starts)} starts ({', '.join(f'{n} {s}' for s, n in counts.items())}), "
           f"last start id {data['last_start_id']}"]
    if data["meta"].get("imported_from"):
        out.append(f"imported from a JSON store: {data['meta']['imported_from']}")
    learned = data["learned"]
    out.append("learned (start %s): %s" % (data["learned_start_id"], ", ".join(f"{k} {_num(learned[k])}" for k in LEARNED))
               if learned else "learned: none yet (no accepted start)")
    out.append("")
    out.append(f"{'start':>6}  {'time (UTC)':<19}  {'status':<8}  " + "  ".join(f"{k:>11}" for k in LEARNED) + "  reasons")
    for r in starts:
        out.append(f"{r['start_id']:>6}  {_utc(r['time']):<19}  {r['status']:<8}  "
                   + "  ".join(f"{_num(r[k]):>11}" for k in LEARNED) + "  " + "; ".join(r["reasons"]))
    return "\n".join(out) + "\n"


def export_csv(data: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in data["starts"]:
        w.writerow([("" if r[c] is None else int(r[c]) if c == "params_accepted" else
                     json.dumps(r[c]) if c in ("reasons", "report") else r[c]) for c in COLUMNS])
    return buf.getvalue()


def export_json(data: dict) -> str:
    return json.dumps(data, indent=1) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m ecu.store", description=__doc__.split("\n\n")[0].split(" — ")[1])
    sub = p.add_subparsers(dest="command", required=True, metavar="{dump,export}")
    d = sub.add_parser("dump", help="the learned set and every start, as text")
    d.add_argument("path", metavar="PATH", help="the ECU's store (python -m ecu --store PATH)")
    e = sub.add_parser("export", help="the start history as CSV or JSON")
    e.add_argument("path", metavar="PATH", help="the ECU's store (python -m ecu --store PATH)")
    e.add_argument("--format", choices=("csv", "json"), required=True,
                   help="csv: one row per start (reasons and report as JSON); json: learned set, meta and starts")
    e.add_argument("-o", "--output", metavar="FILE", help="write to FILE (default: standard output)")
    for q in (d, e):
        q.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        data = read_store(args.path)
        text = dump(data) if args.command == "dump" else (
            export_csv(data) if args.format == "csv" else export_json(data))
        if getattr(args, "output", None):
            Path(args.output).write_text(text, encoding="utf-8")
        else:
            sys.stdout.write(text)
    except (StoreError, OSError) as exc:
        if args.debug:
            raise
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
