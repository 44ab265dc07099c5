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

from dbc.cli import prog
from dbc.errors import UsageError
from tools.cli import UsageParser
from tools.logio.base import KIND_DATA, LogError
from tools.logio.bulkdecode import MessageDecoder
from tools.logio.readers import LogSource

_STAT_KEYS = ("read", "decoded", "unknown_id", "dlc_mismatch", "decode_errors",
              "extended_flag_mismatch", "error_frames", "remote_frames", "fd_frames",
              "malformed_lines")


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
# Cells are NUL-padded byte rows, (n, width) uint8; a table is its cell blocks and separators
# side by side with the NULs dropped.  Floats get the text repr() gives (the shortest string
# that round-trips), computed with numpy where that is provably the same string, by repr()
# itself for the rest; values that repeat are formatted once.
_POW10_U64 = [np.uint64(10 ** j) for j in range(20)]
_REPR_MIN, _REPR_MAX = 1e-4, 1e16       # repr() writes fixed-point in [1e-4, 1e16)
_EXACT = float(2 ** 52)                 # candidates n0-2 … n0+2 stay exact integers
_PAIRS = np.frombuffer(b"".join(b"%02d" % i for i in range(100)), np.uint16)   # "00".."99"
_RIGHT = np.frombuffer(b"\0\xff", np.uint16)[0]          # mask: keep a pair's right char


def _digit_cells(mag: np.ndarray, zeros: int = 1) -> np.ndarray:
    """Decimal digits of uint64 ``mag``, at least ``zeros`` of them (leading zeros)."""
    top = int(mag.max()) if mag.size else 0
    width = max(len(str(top)), zeros)
    width += width % 2                                   # whole digit pairs
    out = np.zeros((mag.size, width), np.uint8)
    pairs = out.view(np.uint16)
    q = mag
    for j in range(width // 2):
        q, r = np.divmod(q, _POW10_U64[2])
        cell = _PAIRS[r]
        # digit p is written when p < zeros or mag >= 10**p; a pair is (left 2j+1, right 2j)
        if 2 * j + 1 >= zeros:
            cell = np.where(mag < _POW10_U64[2 * j + 1], cell & _RIGHT, cell)
            if 2 * j >= zeros:
                cell = np.where(mag < _POW10_U64[2 * j], np.uint16(0), cell)
        pairs[:, width // 2 - 1 - j] = cell
    return out


def _int_cells(mag: np.ndarray, neg: np.ndarray | None, zeros: int = 1) -> np.ndarray:
    """``[-]mag`` in decimal; dense small ranges through a table of their values."""
    mag = mag.astype(np.uint64, copy=False)
    if mag.size > 512:
        lo, hi = int(mag.min()), int(mag.max())
        if hi - lo < mag.size // 4:
            table = _int_cells(np.arange(lo, hi + 1, dtype=np.uint64), None, zeros)
            cells = _rows(table, (mag - np.uint64(lo)).astype(np.intp))
            return cells if neg is None else _signed(cells, neg)
    cells = _digit_cells(mag, zeros)
    return cells if neg is None else _signed(cells, neg)


def _rows(table: np.ndarray, index: np.ndarray) -> np.ndarray:
    """table[index] for a contiguous 2-D table (np.take is several times faster at this;
    not for strided views, which it copies whole first)."""
    return np.take(table, index, axis=0)


def _merge(parts: list, n: int) -> np.ndarray:
    """Cells of n rows from [(rows, cells)] (rows not in any part stay empty)."""
    width = max(c.shape[1] for _, c in parts)
    stack = [np.pad(c, ((0, 0), (0, width - c.shape[1]))) if c.shape[1] < width else c
             for _, c in parts] + [np.zeros((1, width), np.uint8)]
    index = np.full(n, sum(len(r) for r, _ in parts), np.intp)
    at = 0
    for rows, _ in parts:
        index[rows] = np.arange(at, at + rows.size)
        at += rows.size
    return _rows(np.concatenate(stack), index)


def _signed(cells: np.ndarray, neg: np.ndarray) -> np.ndarray:
    if not neg.any():
        return cells
    return np.hstack([np.where(neg, np.uint8(45), np.uint8(0))[:, None], cells])


def _bytes_cells(strings: list) -> np.ndarray:
    """Cells of arbitrary strings (no NUL or newline in them)."""
    if not strings:
        return np.zeros((0, 0), np.uint8)
    text = np.frombuffer(("\n".join(strings) + "\n").encode(), np.uint8)
    ends = np.flatnonzero(text == 10)
    starts = np.concatenate(([0], ends[:-1] + 1))
    width = int((ends - starts).max())
    padded = np.concatenate((text, np.zeros(width, np.uint8)))
    cells = np.lib.stride_tricks.sliding_window_view(padded, max(width, 1))[starts, :width]
    cells[np.arange(width) >= (ends - starts)[:, None]] = 0
    return cells


def _python_cells(values: np.ndarray) -> np.ndarray:
    """repr() of floats, str() of anything else; repeated floats formatted once."""
    if values.dtype == np.float64 and values.size > 64:
        uniq, first, inverse = np.unique(values.view(np.uint64), return_index=True, return_inverse=True)
        if uniq.size * 2 <= values.size:
            return _rows(_python_cells(values[first]), inverse.reshape(-1))
    items = values.tolist()
    if values.dtype == np.float64:
        return _bytes_cells(list(map(repr, items)))
    return _bytes_cells([repr(v) if isinstance(v, float) else str(v) for v in items])


def _round_trip(x: np.ndarray, p):
    """(how many of n0-2 … n0+2 give n/p == x, the one that does), n0 = rint(x·p), p = 10**k.

    n/10**k is the correctly rounded float of the decimal n·10**-k (both exact below 2**53),
    so it equals x exactly when that decimal string round-trips.  The integers that
    round-trip form a run around x·10**k that n0 is within 1 of: if any exist, one is in
    n0-1 … n0+1, and if two exist, two are in n0-2 … n0+2.  Broadcasts x against p."""
    n0 = np.rint(x * p)
    count = np.zeros(n0.shape, np.uint8)
    step = np.zeros(n0.shape)
    for d in (-2.0, -1.0, 1.0, 2.0, 0.0):
        hit = (n0 + d) / p == x
        count += hit.view(np.uint8)
        if d:
            step += d * hit
    count[n0 >= _EXACT] = 5                 # too many digits: left to repr()
    return count, n0 + step


_P10 = 10.0 ** np.arange(19)                # exact powers of ten


def _first_decimals(x: np.ndarray, k_from: int, k_to: int):
    """(k, n) of the smallest k in [k_from, k_to] where any n round-trips, k = -1 where
    none or more than one does; all k at once, in blocks."""
    k_out = np.full(x.size, -1, np.int8)
    n_out = np.zeros(x.size)
    p = _P10[k_from:k_to + 1]
    for at in range(0, x.size, 4096):
        count, n = _round_trip(x[at:at + 4096, None], p)
        first = (count > 0).argmax(axis=1)
        rows = np.arange(first.size)
        ok = count[rows, first] == 1
        k_out[at:at + 4096] = np.where(ok, first + k_from, -1)
        n_out[at:at + 4096] = np.where(ok, n[rows, first], 0)
    return k_out, n_out


def _shortest_decimals(a: np.ndarray):
    """(k, n) with a == n / 10**k for the smallest such k, or k = -1 where repr() must decide.

    Unique is the point: when exactly one integer n round-trips at k, a string with fewer
    decimals that round-trips is n with its trailing zeros cut (it would be a second
    candidate otherwise), so repr()'s digits are n's without them; when none does, none
    with fewer decimals does either.  So a k guessed from a sample is tested first, and only
    the values it leaves open are searched (upwards from k+1, or from 0 where k was
    ambiguous)."""
    if a.size == 0:
        return np.zeros(0, np.int8), np.zeros(0)
    sample, _ = _first_decimals(a[::max(1, a.size // 16)], 0, 18)
    found = sample[sample >= 0]
    guess = int(np.bincount(found).argmax()) if found.size else 0
    count, n = _round_trip(a, _P10[guess])
    k = np.where(count == 1, guess, -1).astype(np.int8)
    n[count != 1] = 0
    for _ in range(guess):                  # cut trailing zeros
        cut = (k > 0) & (n == 10 * np.floor(n / 10))       # (exact below 2**53; fmod is slow)
        if not cut.any():
            break
        k -= cut.view(np.int8)
        n = np.where(cut, n / 10, n)
    if (count == 1).all():
        return k, n
    for idx, k_from, k_to in ((np.flatnonzero(count == 0), guess + 1, 18),
                              (np.flatnonzero(count > 1), 0, guess - 1)):
        if idx.size and k_from <= k_to:
            k[idx], n[idx] = _first_decimals(a[idx], k_from, k_to)
    return k, n


def _fixed_cells(n: np.ndarray, k: int, neg: np.ndarray) -> np.ndarray:
    """Cells of ``[-]n / 10**k`` as repr() writes it (k >= 1 decimals, "12.0" for k = 0)."""
    n = n.astype(np.uint64)
    if k == 0:
        whole, frac = n, None
    else:
        whole, frac = np.divmod(n, _POW10_U64[k])
    parts = [_int_cells(whole, None), np.full((n.size, 2), 46, np.uint8)]
    parts[1][:, 1] = 0
    parts.append(_int_cells(frac, None, k) if k else np.full((n.size, 1), 48, np.uint8))
    return _signed(np.hstack(parts), neg)


def _float_cells(values: np.ndarray) -> np.ndarray:
    a = np.abs(values)
    fast = (a == 0) | ((a >= _REPR_MIN) & (a < _REPR_MAX))      # NaN: False
    neg = np.signbit(values)
    if fast.all():
        k, n = _shortest_decimals(a)
    else:
        idx = np.flatnonzero(fast)
        k = np.full(values.size, -1, np.int8)
        n = np.zeros(values.size)
        k[idx], n[idx] = _shortest_decimals(a[idx])
    ks = np.bincount(k.astype(np.int64) + 1, minlength=20)
    if ks[1:].max() == values.size:                               # one k for all
        kk = int(ks[1:].argmax())
        return _fixed_cells(n, kk, neg)
    parts = []
    for kk in np.flatnonzero(ks).tolist():
        rows = np.flatnonzero(k == kk - 1)
        cells = _python_cells(values[rows]) if kk == 0 else _fixed_cells(n[rows], kk - 1, neg[rows])
        parts.append((rows, cells))
    return _merge(parts, values.size)


def column_cells(values: np.ndarray, present: np.ndarray | None = None,
                 is_int: bool = False, codes: np.ndarray | None = None) -> np.ndarray:
    """Cells of one column: ints as ints, floats as repr() writes them, empty where not present.

    ``codes`` (small non-negative ints, equal where the values are equal, e.g. the raw
    signal values) let repeated values be formatted once."""
    if present is not None and not present.all():
        sub = column_cells(values[present], None, is_int, None if codes is None else codes[present])
        return _merge([(np.flatnonzero(present), sub)], values.size)
    if codes is not None and values.size > 64:
        seen = np.zeros(int(codes.max()) + 1, np.intp)
        seen[codes] = np.arange(codes.size)                 # one row per distinct code
        first = np.flatnonzero(np.bincount(codes))
        if first.size * 3 <= values.size:
            index = np.zeros(seen.size, np.intp)
            index[first] = np.arange(first.size)
            return _rows(column_cells(values[seen[first]], None, is_int), index[codes])
    if values.dtype == object:
        return _python_cells(values)
    if is_int and values.dtype.kind == "f":
        values = values.astype(np.int64)
    if values.dtype.kind == "u":
        return _int_cells(values, None)
    if values.dtype.kind in "ib":
        v = values.astype(np.int64)
        neg = v < 0
        mag = np.where(neg, (-(v + 1)).astype(np.uint64) + np.uint64(1), v.astype(np.uint64))
        return _int_cells(mag, neg)
    return _float_cells(values.astype(np.float64, copy=False))


def table_bytes(columns: list) -> bytes:
    """CSV rows (``a,b,c\\n``) of equally long cell columns."""
    n = columns[0].shape[0]
    width = sum(c.shape[1] + 1 for c in columns)
    out = np.empty((n, width), np.uint8)
    at = 0
    for c in columns:
        out[:, at:at + c.shape[1]] = c
        at += c.shape[1] + 1
        out[:, at - 1] = 44
    out[:, -1] = 10
    return out.tobytes().translate(None, b"\0")


def format_column(values: np.ndarray, present: np.ndarray | None = None,
                  is_int: bool = False) -> list[str]:
    """Cells of one column as strings: ints as ints, floats round-trip exact (repr), ''
    where not present."""
    if np.asarray(values).size == 0:
        return []
    return table_bytes([column_cells(np.asarray(values), present, is_int)]).decode().split("\n")[:-1]


class CsvSink:
    """Appends rows to DIR/<name>.csv (truncated on first use in this run)."""

    MAX_OPEN = 64

    def __init__(self, out: Path):
        self.out, self.files, self.started = out, {}, set()

    def write(self, name: str, header: list[str], columns: list[np.ndarray]) -> None:
        f = self.files.get(name)
        if f is None:
            if len(self.files) >= self.MAX_OPEN:       # many messages: reopen on demand
                self.close()
            path = self.out / (re.sub(r"[^A-Za-z0-9_.-]", "_", name) + ".csv")
            f = self.files[name] = open(path, "ab" if name in self.started else "wb")
            if name not in self.started:
                f.write((",".join(header) + "\n").encode())
                self.started.add(name)
        f.write(table_bytes(columns))

    def close(self) -> None:
        for f in self.files.values():
            f.close()
        self.files = {}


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


def _array_column(values, present, is_int):
    """The decoded values as they are (NaN where a multiplexed signal is not present)."""
    return values


class ArraySink:
    """Collects the decoded columns per message in memory (decode_arrays)."""

    def __init__(self):
        self.parts: dict[str, tuple[list, list]] = {}

    def write(self, name: str, header: list[str], columns: list) -> None:
        self.parts.setdefault(name, (header, []))[1].append(columns)

    def close(self) -> None:
        pass

    def arrays(self) -> dict:
        out = {}
        for name, (header, chunks) in self.parts.items():
            out[name] = {h: np.concatenate([c[i] for c in chunks]) if len(chunks) > 1 else chunks[0][i]
                         for i, h in enumerate(header)}
        return out


def decode_arrays(paths, dbc, *, as_dataframes: bool = False, chunk_size: int = 262144, stdin=None) -> dict:
    """Decode CAN logs with a DBC into numpy arrays, one dict per message.

    paths: a log file, directory or ``"-"`` (candump on stdin), or a list of them (as the CLI);
    dbc: a path or a cantools Database.  Returns ``{message name: {"timestamp": float64 s,
    signal: values, ...}}`` for every message with decoded frames, rows in log order; values
    are identical to cantools' ``decode_message(..., decode_choices=False)`` (the vectorised
    tools.logio.bulkdecode), ints as int64, NaN where the frame's multiplexer value does not
    carry the signal.  ``as_dataframes=True``: ``{message name: pandas.DataFrame}`` instead
    (ImportError with the pip line when pandas is missing).  Raises UsageError (DBC) and
    LogError (unreadable log)."""
    if as_dataframes:
        try:
            import pandas as pd
        except ImportError:
            raise ImportError("decode_arrays(as_dataframes=True) needs pandas: pip install pandas "
                              "(or use the numpy arrays: as_dataframes=False)") from None
    db = dbc if hasattr(dbc, "messages") else load_database(str(dbc))
    if chunk_size < 1:
        raise UsageError("chunk_size must be >= 1")
    sink = ArraySink()
    decoder = LogDecoder(db, sink, arrays=True)
    for chunk in LogSource(paths, chunk_size=chunk_size, stdin=stdin):
        decoder.feed(chunk)
    out = sink.arrays()
    return {name: pd.DataFrame(cols) for name, cols in out.items()} if as_dataframes else out


# ------------------------------------------------------------------------ decoding
class LogDecoder:
    """Matches frames of each chunk to DBC messages and writes the decoded rows."""

    def __init__(self, db, sink, parquet: bool = False, arrays: bool = False):
        self.sink, self.parquet, self.arrays = sink, parquet, arrays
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
        data = chunk.kind == KIND_DATA
        rows = np.arange(data.size) if data.all() else np.flatnonzero(data)
        ids = chunk.arbitration_id[rows]
        if ids.size and ids.max() < 0x800 and not chunk.is_extended[rows].any():   # 11-bit: no sort
            counts = np.bincount(ids, minlength=0x800)
            uniq = np.flatnonzero(counts)
            counts = counts[uniq]
            slot = np.zeros(0x800, np.intp)
            slot[uniq] = np.arange(uniq.size)
            inverse = slot[ids]
        else:
            key = ids.astype(np.int64) | (chunk.is_extended[rows].astype(np.int64) << 32)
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
        which = target[inverse].astype(np.int16 if len(messages) < 2 ** 15 else np.int64)
        order = np.argsort(which, kind="stable")           # log order within each message (radix)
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
        fmt = _arrow_column if self.parquet else _array_column if self.arrays else column_cells
        cols = [fmt(chunk.timestamp[rows][ok], None, False)]
        for name in dec.names:
            present = res.present.get(name)
            args = (res[name][ok], None if present is None else present[ok], dec.is_int[name])
            code = res.codes.get(name)
            cols.append(fmt(*args) if self.parquet or self.arrays or code is None else fmt(*args, code[ok]))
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


def build_parser() -> argparse.ArgumentParser:
    p = UsageParser(prog=prog("tools.decode"), description=__doc__.split("\n")[0])
    p.add_argument("logs", nargs="+", metavar="LOG", help="log file, directory or - (stdin)")
    p.add_argument("--dbc", required=True, metavar="PATH", help="database (.dbc .kcd .arxml .sym)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--format", choices=("csv", "parquet"), default="csv")
    p.add_argument("--chunk-size", type=int, default=262144, metavar="N",
                   help="frames decoded per batch (memory bound; default %(default)s)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    return p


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
    sink = _ParquetSink(out) if args.format == "parquet" else CsvSink(out)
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
    from tools.cli import run_main

    return run_main(run, build_parser().parse_args(argv), (LogError, UsageError))


if __name__ == "__main__":
    sys.exit(main())
