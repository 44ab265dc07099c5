"""The script a python-can + cantools user writes instead of tools.decode (bench reference).

    python -m tools.bench.baseline LOG DBC OUTDIR

Per frame: ``can.LogReader`` → ``db.decode_message(..., decode_choices=False)`` → one
``csv.writer`` per message (``timestamp,<signals>``), the same files tools.decode writes.
Unknown IDs and undecodable frames are skipped.  Prints ``frames=N seconds=S`` on stderr.
"""
from __future__ import annotations

import csv
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    t0 = time.perf_counter()
    import can
    import cantools

    log, dbc, out = (argv or sys.argv[1:])[:3]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    db = cantools.database.load_file(dbc, strict=True)
    writers, files, n = {}, [], 0
    for msg in can.LogReader(log):
        n += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
            continue
        try:
            values = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
            message = db.get_message_by_frame_id(msg.arbitration_id)
        except (KeyError, cantools.database.DecodeError):
            continue
        w = writers.get(message.name)
        if w is None:
            f = open(out / f"{message.name}.csv", "w", newline="", encoding="utf-8")
            files.append(f)
            w = writers[message.name] = csv.writer(f, lineterminator="\n")
            w.writerow(["timestamp"] + [s.name for s in message.signals])
        w.writerow([msg.timestamp] + [values.get(s.name, "") for s in message.signals])
    for f in files:
        f.close()
    print(f"frames={n} seconds={time.perf_counter() - t0:.3f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
