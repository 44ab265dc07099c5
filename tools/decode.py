"""Decode CAN logs with a DBC into one table per message.

    python -m tools.decode LOG [LOG ...] --dbc PATH --out DIR [--format csv|parquet]
                           [--chunk-size N] [-q] [--debug]

LOG is a file (.asc .blf .log .trc .csv .db, .mf4 with asammdf, and .gz variants), a
directory, or ``-`` for candump text on stdin.  For every message with decoded frames,
``DIR/<MessageName>.csv`` gets a header ``timestamp,<signals in DBC order>`` and one row per
frame in log order: timestamp in seconds as in the log, physical signal values (enums as
numbers), written so that ``float(cell)`` gives back exactly the decoded float; an empty
cell is a signal that the frame's multiplexer value does not carry.

Frame matching: data frames only (error, remote and FD frames are counted, not decoded), by
(arbitration id, extended flag).  candump prints some 11-bit IDs with 8 digits, which reads
as extended; such a frame with id < 0x800 matches a *standard* DBC message of the same id
(as ``cantools`` ``decode_message`` does) and is counted as ``extended_flag_mismatch``.
Frames shorter than the message length are rejected (``dlc_mismatch``); frames that
cantools cannot decode (unknown multiplexer value) are ``decode_errors``.

Exit status: 0 ok, 1 nothing decodable (the reason is printed), 2 bad input (unreadable
log, DBC error, bad arguments).  Errors are one ``error:`` line on stderr (tracebacks only
with ``--debug``); statistics go to stderr as one line at the end.
"""
from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np

from tools.bulkdecode import MessageDecoder
from tools.logs import KIND_DATA, LogError, LogSource

_STAT_KEYS = ("read", "decoded", "unknown_id", "dlc_mismatch", "decode_errors",
              "extended_flag_mismatch", "error_frames", "remote_frames", "fd_frames",
              "malformed_lines")


class UsageError(Exception):
    """Bad input other than a log: exit 2 with this message."""


def load_database(path: str):
    """Load any database cantools reads (strict); UsageError("<path>: <reason>") on failure."""
    import cantools
    try:
        db = cantools.database.load_file(path, strict=True)
    except Exception as exc:  # noqa: BLE001 - cantools raises many types
        raise UsageError(f"{path}: {' '.join(str(exc).split()) or type(exc).__name__}") from exc
    if not getattr(db, "messages", None):
        raise UsageError(f"{path}: no CAN messages in this database")
    return db


# ---------------------------------------------------------------------- formatting
def format_column(values: np.ndarray, present: np.ndarray | None = None,
                  is_int: bool = False) -> list[str]:
    """Cells of one column: ints as ints, floats round-trip exact, '' where not present."""
    if present is not None and not present.all():
        cells = np.full(values.size, "", dtype=object)
        cells[present] = format_column(values[present], None, is_int)
        return cells.tolist()
    if values.dtype == object:
        return [repr(v) if isinstance(v, float) else str(v) for v in values.tolist()]
    if is_int and values.dtype.kind == "f":
        values = values.astype(np.int64)
    if values.size > 64:                         # few distinct values: format each once
        bits = np.ascontiguousarray(values).view(f"u{values.itemsize}")   # keeps -0.0, NaNs
        uniq, first, inverse = np.unique(bits, return_index=True, return_inverse=True)
        if uniq.size * 4 <= values.size:
            return np.array(list(map(repr, values[first].tolist())), dtype=object)[inverse].tolist()
    return list(map(repr, values.tolist()))     # repr: shortest string that round-trips


class _CsvSink:
    """Appends rows to DIR/<name>.csv (truncated on first use in this run)."""

    def __init__(self, out: Path):
        self.out, self.started = out, set()

    def write(self, name: str, header: list[str], columns: list[list[str]]) -> None:
        path = self.out / (re.sub(r"[^A-Za-z0-9_.-]", "_", name) + ".csv")
        first = name not in self.started
        self.started.add(name)
        with open(path, "w" if first else "a", encoding="utf-8", newline="") as f:
            if first:
                f.write(",".join(header) + "\n")
            f.write("\n".join(map(",".join, zip(*columns))) + "\n")

    def close(self) -> None:
        pass


class _ParquetSink:
    """One parquet file per message, written in row groups of one chunk each."""

    def __init__(self, out: Path):
        import pyarrow  # noqa: F401  (checked by the caller)
        self.out, self.writers = out, {}

    def write(self, name: str, header: list[str], arrays: list) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq
        table = pa.table(dict(zip(header, arrays)))
        if name not in self.writers:
            path = self.out / (re.sub(r"[^A-Za-z0-9_.-]", "_", name) + ".parquet")
            self.writers[name] = pq.ParquetWriter(str(path), table.schema)
        writer = self.writers[name]
        writer.write_table(table if table.schema == writer.schema else table.cast(writer.schema))

    def close(self) -> None:
        for w in self.writers.values():
            w.close()


def _arrow_column(values, present, is_int):
    """A pyarrow array, null where the signal is not present."""
    import pyarrow as pa
    if is_int and values.dtype.kind == "f":
        values = (values if present is None else np.where(present, values, 0)).astype(np.int64)
    if values.dtype == object:
        items = values.tolist()
        return pa.array(items if present is None else
                         [v if p else None for v, p in zip(items, present.tolist())])
    return pa.array(values, mask=None if present is None else ~present)


# ------------------------------------------------------------------------ decoding
class LogDecoder:
    """Matches frames of each chunk to DBC messages and writes the decoded rows."""

    def __init__(self, db, sink, parquet: bool = False):
        self.sink, self.parquet = sink, parquet
        self.by_key = {(m.frame_id, bool(m.is_extended_frame)): m for m in db.messages}
        self.decoders: dict[str, MessageDecoder] = {}
        self.stats = dict.fromkeys(_STAT_KEYS, 0)
        self.unknown: dict[tuple[int, bool], int] = {}

    def _lookup(self, can_id: int, ext: bool):
        msg = self.by_key.get((can_id, ext))
        if msg is None and ext and can_id < 0x800:
            msg = self.by_key.get((can_id, False))
            return msg, msg is not None
        return msg, False

    def feed(self, chunk) -> None:
        rows = np.flatnonzero(chunk.kind == KIND_DATA)
        key = chunk.arbitration_id[rows].astype(np.int64) | (chunk.is_extended[rows].astype(np.int64) << 32)
        uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        messages, target = [], np.full(uniq.size, -1, np.int64)
        index = {}
        for u, (k, c) in enumerate(zip(uniq.tolist(), counts.tolist())):
            can_id, ext = k & 0xFFFFFFFF, bool(k >> 32)
            msg, mismatch = self._lookup(can_id, ext)
            if msg is None:
                self.stats["unknown_id"] += c
                if len(self.unknown) < 4096 or (can_id, ext) in self.unknown:
                    self.unknown[(can_id, ext)] = self.unknown.get((can_id, ext), 0) + c
                continue
            self.stats["extended_flag_mismatch"] += c if mismatch else 0
            target[u] = index.setdefault(msg.name, len(messages))
            if target[u] == len(messages):
                messages.append(msg)
        which = target[inverse]
        order = np.argsort(which, kind="stable")           # log order within each message
        bounds = np.searchsorted(which[order], np.arange(len(messages) + 1))
        for i, msg in enumerate(messages):
            self._decode(msg, chunk, rows[order[bounds[i]:bounds[i + 1]]])

    def _decode(self, msg, chunk, rows) -> None:
        dec = self.decoders.get(msg.name) or self.decoders.setdefault(msg.name, MessageDecoder(msg))
        res = dec.decode(chunk.data[rows], dlc=chunk.dlc[rows])
        ok = res.valid
        self.stats["dlc_mismatch"] += int(res.short.sum())
        self.stats["decode_errors"] += int((~ok & ~res.short).sum())
        self.stats["decoded"] += int(ok.sum())
        if not ok.any():
            return
        header = ["timestamp"] + dec.names
        fmt = _arrow_column if self.parquet else format_column
        cols = [fmt(chunk.timestamp[rows][ok], None, False)]
        for name in dec.names:
            present = res.present.get(name)
            cols.append(fmt(res[name][ok], None if present is None else present[ok], dec.is_int[name]))
        self.sink.write(msg.name, header, cols)

    def nothing_decodable(self) -> str | None:
        """Why nothing was decoded, or None when something was."""
        s = self.stats
        if s["decoded"]:
            return None
        if not s["read"]:
            return "no CAN frames in the input"
        data = s["read"] - s["error_frames"] - s["remote_frames"] - s["fd_frames"]
        if not data:
            return "no classic data frames in the input (only error, remote or CAN FD frames)"
        if s["unknown_id"] == data:
            top = sorted(self.unknown.items(), key=lambda kv: -kv[1])[:5]
            ids = ", ".join(f"0x{i:X}{'x' if e else ''}" for (i, e), _ in top)
            return (f"no frame matched the DBC: all {data} data frames have IDs that are not "
                    f"in it ({len(self.unknown)} distinct, most frequent: {ids})")
        return (f"frames matched the DBC but none could be decoded "
                f"(dlc_mismatch={s['dlc_mismatch']}, decode_errors={s['decode_errors']})")


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.print_usage(sys.stderr)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)


def _parse_args(argv):
    p = _Parser(prog="python -m tools.decode", description=__doc__.split("\n")[0])
    p.add_argument("logs", nargs="+", metavar="LOG", help="log file, directory or - (stdin)")
    p.add_argument("--dbc", required=True, metavar="PATH", help="database (.dbc .kcd .arxml .sym)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv")
    p.add_argument("--chunk-size", type=int, default=262144, metavar="N",
                   help="frames decoded per batch (memory bound; default %(default)s)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p.parse_args(argv)


def run(args) -> int:
    t0 = time.perf_counter()
    if args.format == "parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise UsageError("pyarrow is not installed: pip install pyarrow") from None
    db = load_database(args.dbc)
    if args.chunk_size < 1:
        raise UsageError("--chunk-size must be >= 1")
    source = LogSource(args.logs, chunk_size=args.chunk_size)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{out}: cannot create output directory: {exc.strerror or exc}") from exc
    sink = _ParquetSink(out) if args.format == "parquet" else _CsvSink(out)
    decoder = LogDecoder(db, sink, parquet=args.format == "parquet")
    from tqdm import tqdm
    bar = tqdm(unit=" frames", unit_scale=True, file=sys.stderr, leave=False,
               disable=args.quiet or not sys.stderr.isatty())
    try:
        for chunk in source:
            decoder.feed(chunk)
            bar.update(len(chunk))
    finally:
        bar.close()
        sink.close()
        for w in source.warnings:
            print(f"warning: {w}", file=sys.stderr)
    counts = source.counts.as_dict()
    decoder.stats.update({k: counts[k] for k in ("read", "error_frames", "remote_frames",
                                                 "fd_frames", "malformed_lines")})
    secs = time.perf_counter() - t0
    stats = " ".join(f"{k}={v}" for k, v in decoder.stats.items())
    print(f"stats: {stats} seconds={secs:.3f} frames/s={decoder.stats['read'] / max(secs, 1e-9):.0f}",
          file=sys.stderr)
    why = decoder.nothing_decodable()
    if why:
        print(f"error: {why}", file=sys.stderr)
        return 1
    return 0


def main(argv=None) -> int:
    args = _parse_args(argv)
    try:
        return run(args)
    except (LogError, UsageError) as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - one line, never a traceback without --debug
        if args.debug:
            raise
        print(f"error: unexpected {type(exc).__name__}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
