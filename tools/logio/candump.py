"""Candump text parser (``candump -L``/``-l`` log format and the default view): lines
to :class:`tools.logio.base.FrameChunk` arrays, in blocks, with a vectorised fast path for the
usual ``(sec.frac) iface ID#DATA`` layout and a per-line parser for everything else.

Frame semantics are those described in :mod:`tools.logio.readers`; the ``KIND_*`` codes that
:func:`parse_candump_line` returns are those of :mod:`tools.logio.base`.
"""
from __future__ import annotations

import datetime
import re
from typing import Iterator

import numpy as np

from .base import (BLOCK, CAN_EFF_MASK, CAN_ERR_FLAG, DTYPES, KIND_DATA, KIND_ERROR, KIND_FD, KIND_REMOTE, MAX_LINE,
                   FrameChunk, FrameCounts, LogError, make_chunk)


_HEXCHARS = b"0123456789abcdefABCDEF"
_TS_RX = re.compile(rb"\d+(?:\.\d*)?|\.\d+")
_DATE_RX = re.compile(rb"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d(?:\.\d+)?")
_LEN_RX = re.compile(rb"\[(\d{1,2})\]")


def _hex(tok: bytes) -> bool:
    return bool(tok) and not tok.translate(None, _HEXCHARS)


def _parse_id(tok: bytes):
    """-> (id, extended, is_error) or None."""
    if not _hex(tok) or len(tok) > 8:
        return None
    val, ext = int(tok, 16), len(tok) > 3
    if ext and val & CAN_ERR_FLAG:
        return val & CAN_EFF_MASK, True, True
    if val > (CAN_EFF_MASK if ext else 0x7FF):
        return None
    return val, ext, False


def _parse_ts(text: bytes):
    if _TS_RX.fullmatch(text):
        return float(text)
    if _DATE_RX.fullmatch(text):
        fmt = "%Y-%m-%d %H:%M:%S" + (".%f" if b"." in text else "")
        return datetime.datetime.strptime(text.decode(), fmt).timestamp()
    return None


def parse_candump_line(line: bytes):
    """Parse one candump line (``-L``/``-l`` log format or the default view, with or
    without ``(timestamp)``, ``-x``, ``-a``).  Returns ``(timestamp, id, extended, kind,
    dlc, payload)``, ``False`` for a blank line, ``None`` for a malformed one.  Never raises."""
    try:
        return _parse_line(line)
    except Exception:  # noqa: BLE001 - any oddity in a text line means "malformed"
        return None


def _parse_line(line: bytes):
    if len(line) > MAX_LINE:
        return None
    toks = line.split()
    if not toks:
        return False
    ts, i = float("nan"), 0
    if toks[0][:1] == b"(":
        while not toks[i].endswith(b")"):
            i += 1
            if i > 1:
                return None
        ts = _parse_ts(b" ".join(toks[:i + 1])[1:-1])
        if ts is None:
            return None
        i += 1
    if len(toks) < i + 2:
        return None
    tok = toks[i + 1]                     # toks[i] is the interface name
    if b"#" in tok:                       # compact log format: ID#DATA, ID#R, ID##F...
        extra = toks[i + 2:]
        if len(extra) > 1 or (extra and extra[0] not in (b"R", b"T", b"r", b"t")):
            return None
        return _parse_compact(ts, tok)
    if tok in (b"RX", b"TX"):             # candump -x: "RX - -" / "TX B E"
        i += 3
    return _parse_view(ts, toks[i + 1:])


def _parse_compact(ts, tok):
    idtok, _, rest = tok.partition(b"#")
    ident = _parse_id(idtok)
    if ident is None:
        return None
    kind, dlc = KIND_DATA, None
    if rest[:1] == b"#":                  # CAN FD: ID##<flags><data>
        if not _hex(rest[1:2]):
            return None
        kind, rest = KIND_FD, rest[2:]
    elif rest[:1] in (b"R", b"r"):        # remote frame, optional DLC digit
        if len(rest) > 2 or (len(rest) == 2 and not _hex(rest[1:])):
            return None
        kind, dlc, rest = KIND_REMOTE, int(rest[1:] or b"0", 16), b""
    elif b"_" in rest:                    # classic 8 byte frame with len8_dlc suffix
        rest, _, raw_dlc = rest.partition(b"_")
        if len(rest) != 16 or len(raw_dlc) != 1 or not _hex(raw_dlc):
            return None
    if len(rest) % 2 or len(rest) > (128 if kind == KIND_FD else 16) or (rest and not _hex(rest)):
        return None
    payload = bytes.fromhex(rest.decode())
    return _result(ts, ident, kind, len(payload) if dlc is None else dlc, payload)


def _parse_view(ts, toks):
    ident = _parse_id(toks[0])
    m = _LEN_RX.fullmatch(toks[1]) if len(toks) > 1 else None
    if ident is None or m is None:
        return None
    n, rest = int(m.group(1)), toks[2:]
    fd = len(m.group(1)) == 2 or n > 8    # candump prints FD lengths as [%02d]
    if n > 64:
        return None
    if rest == [b"remote", b"request"]:
        return _result(ts, ident, KIND_REMOTE, n, b"")
    body, tail = rest[:n], rest[n:]
    if tail and not (tail[0][:1] == b"'" or tail[0] == b"ERRORFRAME"):
        return None
    payload = bytes.fromhex(b" ".join(body).decode())   # n tokens giving n bytes: all "HH"
    if len(body) != n or len(payload) != n:
        return None
    return _result(ts, ident, KIND_FD if fd else KIND_DATA, n, payload)


def _result(ts, ident, kind, dlc, payload):
    can_id, ext, err = ident
    return ts, can_id, ext, KIND_ERROR if err else kind, dlc, payload


_MAX_FAST_LINE = 128      # longer lines always take the per-line parser
_TEMPLATES_PER_LENGTH = 4


def _template(line: bytes):
    """Column positions of a ``(sec.frac) iface ID#DATA[ R|T]`` line, or None.  Rows that fit
    them are checked byte by byte (_fixed_layout), so they mean exactly what the per-line
    parser makes of them."""
    close = line.find(b")")
    if line[:1] != b"(" or close < 0 or line[close + 1:close + 2] != b" ":
        return None
    dot = line.find(b".", 1, close)
    sp2 = line.find(b" ", close + 2)
    hsh = line.find(b"#", sp2 + 1) if sp2 > close + 2 else -1
    if dot < 2 or dot > close - 2 or close > 18 or hsh < 0:
        return None
    end = len(line)
    dend = end - 2 if end - hsh > 2 and line[end - 2:end - 1] == b" " else end
    if not (1 <= hsh - sp2 - 1 <= 8 and 0 <= dend - hsh - 1 <= 16 and (dend - hsh - 1) % 2 == 0):
        return None
    return dot, close, sp2, hsh, dend, end


def _hex_values(x: np.ndarray):
    """(values, all-hex per column) of hex digit bytes, rows = digit positions."""
    y = x | np.uint8(0x20)                    # 'A'-'F' -> 'a'-'f'; digits unchanged
    y -= np.uint8(48)                         # digits 0-9, 'a'-'f' 49-54
    value = y - np.uint8(39)                  # letters 10-15; digits wrap above 216
    np.minimum(y, value, out=value)
    # '`' and '@' (y == 48) would pass as 9; every other non-hex byte ends up above 15
    return value, (value.max(axis=0, initial=0) < 16) & ~(y == 48).any(axis=0)


def _decimal(digits: np.ndarray) -> np.ndarray:
    """int64 value of decimal digit rows (values 0..9), most significant first."""
    num = None
    for a in range(0, digits.shape[0], 9):          # 9 digits at a time in uint32
        part = digits[a].astype(np.uint32)
        for row in digits[a + 1:a + 9]:
            part *= np.uint32(10)
            part += row
        num = part.astype(np.int64) if num is None else num * 10 ** len(digits[a:a + 9]) + part
    return num


def _fixed_layout(g: np.ndarray, layout):
    """Values of the rows of ``g`` (m, L) that fit ``layout``: (ok, ts, id, ext, dlc, data, kind).
    Works on the transposed block (one contiguous row per column: vectorised column checks)."""
    dot, close, sp2, hsh, dend, end = layout
    t = g.T.copy()
    ok = (t[0] == 40) & (t[dot] == 46) & (t[close] == 41) & (t[close + 1] == 32) & (t[sp2] == 32) \
        & (t[hsh] == 35)
    digits = np.concatenate((t[1:dot], t[dot + 1:close])) - np.uint8(48)
    ok &= digits.max(axis=0) < 10
    iface = t[close + 2:sp2]
    ok &= (((iface - np.uint8(9)) > 4) & (iface != 32)).all(axis=0)     # not bytes.isspace()
    idv, id_hex = _hex_values(t[sp2 + 1:hsh])
    d, data_hex = _hex_values(t[hsh + 1:dend])
    ok &= id_hex & data_hex
    if dend < end:                                       # " R" / " T" after the data
        flag = t[dend + 1] | np.uint8(0x20)
        ok &= (t[dend] == 32) & ((flag == 114) | (flag == 116))
    num = _decimal(digits)
    ok &= num < 2 ** 53
    val = idv[0].astype(np.int64)
    for row in idv[1:]:
        val = (val << 4) | row
    ext = hsh - sp2 - 1 > 3
    err = ext & ((val & CAN_ERR_FLAG) != 0)
    ok &= err | (val <= (CAN_EFF_MASK if ext else 0x7FF))
    rows = None if ok.all() else np.flatnonzero(ok)
    pick = (lambda a: a) if rows is None else (lambda a: a[..., rows])
    n = (dend - hsh - 1) // 2
    data = np.zeros((8, ok.size if rows is None else rows.size), np.uint8)
    d = pick(d)
    data[:n] = (d[0::2] << 4) | d[1::2]
    ts = pick(num).astype(np.float64) / float(10 ** (close - dot - 1))
    val, err = pick(val), pick(err)
    if ext:
        val = np.where(err, val & CAN_EFF_MASK, val)
    return (ok, ts, val, np.full(ts.size, ext), np.full(ts.size, n, np.uint8), data.T,
            np.where(err, KIND_ERROR, KIND_DATA).astype(np.uint8))


def _fast_block(arr, buf, starts, ends):
    """Vectorised parse of the lines in the usual ``candump -L`` layout, grouped by length:
    per group a layout is taken from its first line and every row checked against it.
    Returns (ok mask, ts, ids, ext, dlc, data, kind) for the ok rows, in row order."""
    n = starts.size
    lengths = ends - starts
    ok = np.zeros(n, bool)
    parts = []
    fits = np.flatnonzero((lengths >= 8) & (lengths <= _MAX_FAST_LINE))
    if fits.size == 0:
        return ok, *_empty_cols()
    by_len = fits[np.argsort(lengths[fits].astype(np.uint8), kind="stable")]
    lens = lengths[by_len]
    cuts = np.flatnonzero(np.diff(lens)) + 1
    for group in np.split(by_len, cuts):
        width = int(lengths[group[0]])
        stride = int(starts[group[-1]] - starts[group[0]]) // max(group.size - 1, 1)
        if group.size > 1 and stride >= width and starts[group[-1]] + width <= arr.size and \
                np.array_equal(starts[group], starts[group[0]] + stride * np.arange(group.size)):
            g = np.lib.stride_tricks.as_strided(arr[starts[group[0]]:], (group.size, width), (stride, 1))
        else:
            g = np.lib.stride_tricks.sliding_window_view(arr, width)[starts[group]]   # (not np.take:
            # that copies the whole overlapping view first)
        todo = np.arange(group.size)
        for _ in range(_TEMPLATES_PER_LENGTH):
            s = int(starts[group[todo[0]]])
            layout = _template(buf[s:s + width])
            if layout is None:            # this line is for the per-line parser
                todo = todo[1:]
                if todo.size == 0:
                    break
                continue
            res = _fixed_layout(g[todo] if todo.size < group.size else g, layout)
            hit = todo[res[0]]
            ok[group[hit]] = True
            parts.append((group[hit], res[1:]))
            todo = todo[~res[0]]
            if todo.size == 0:
                break
    if not parts:
        return ok, *_empty_cols()
    rows = np.concatenate([p[0] for p in parts])
    cols = [np.concatenate([p[1][k] for p in parts]) for k in range(6)]
    if len(parts) > 1 or not np.all(rows[1:] > rows[:-1]):
        order = np.argsort(rows, kind="stable")
        cols = [c[order] for c in cols]
    return ok, *cols


def _empty_cols():
    return (np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0, np.uint8),
            np.zeros((0, 8), np.uint8), np.zeros(0, np.uint8))


def _parse_block(buf: bytes, counts: FrameCounts, source: str) -> FrameChunk:
    """Parse complete candump lines in ``buf`` (ending with a newline, except at EOF)."""
    arr = np.frombuffer(buf, np.uint8)
    nl = np.flatnonzero(arr == 10)
    starts = np.concatenate(([0], nl + 1))
    ends = np.concatenate((nl, [arr.size]))
    if starts[-1] == arr.size:            # no partial last line
        starts, ends = starts[:-1], ends[:-1]
    ends = ends - ((ends > starts) & (arr[np.maximum(ends - 1, 0)] == 13))
    ok, *fast = _fast_block(arr, buf, starts, ends)
    rest = np.flatnonzero(~ok & (ends > starts))       # empty lines: skipped
    if rest.size == 0:
        return make_chunk(fast, source)
    n = starts.size
    cols = [np.zeros(n, t) for t in DTYPES[:4]] + [np.zeros((n, 8), np.uint8), np.zeros(n, np.uint8)]
    for col, vals in zip(cols, fast):
        col[ok] = vals
    rows, results, err_rows = [], [], set()
    for i in rest.tolist():
        line = buf[starts[i]:ends[i]]
        res = parse_candump_line(line)
        if res:
            rows.append(i); results.append(res)
            if res[3] == KIND_ERROR:
                err_rows.add(i)
        elif res is None and not (line[:1] == b"\t" and i and (
                i - 1 in err_rows or (ok[i - 1] and cols[5][i - 1] == KIND_ERROR))):
            counts.malformed_lines += 1   # (a tab line after an error frame: candump -e text)
    keep, longs = ok, {}
    if rows:
        idx = np.array(rows)
        ts, ids, ext, kind, dlc, payloads = zip(*results)
        for col, vals in zip(cols, (ts, ids, ext, dlc)):
            col[idx] = vals
        cols[5][idx] = kind
        cols[4][idx] = np.frombuffer(b"".join(p.ljust(8, b"\0") if len(p) <= 8 else bytes(8)
                                              for p in payloads), np.uint8).reshape(-1, 8)
        keep = ok.copy()
        keep[idx] = True
        new_row = np.cumsum(keep) - 1
        longs = {int(new_row[i]): p for i, p in zip(rows, payloads) if len(p) > 8}
    return make_chunk([c[keep] for c in cols], source, longs)


def read_candump(stream, counts: FrameCounts, source: str) -> Iterator[FrameChunk]:
    """Chunks of the candump text in ``stream``, read in blocks: an over-long or binary line is
    counted as malformed and skipped, but a first line longer than MAX_LINE is not candump text
    (a line-less file, a binary log under a ``.log`` name): LogError, before the rest is read."""
    read = getattr(stream, "read1", stream.read)
    carry, skipping, first = b"", False, True
    while True:
        block = read(BLOCK)
        if not block:
            break
        if skipping:                      # inside an over-long line: drop up to newline
            j = block.find(b"\n")
            if j < 0:
                continue
            block, skipping = block[j + 1:], False
        buf = carry + block
        j = buf.rfind(b"\n")
        carry = buf[j + 1:]
        if first and len(buf) > MAX_LINE and buf.find(b"\n", 0, MAX_LINE + 1) < 0:
            raise LogError(source, f"no line end in the first {MAX_LINE + 1} bytes: not candump text")
        first = first and j < 0
        if len(carry) > MAX_LINE:
            counts.malformed_lines += 1
            carry, skipping = b"", True
        if j >= 0:
            yield _parse_block(buf[:j + 1], counts, source)
    if carry:
        yield _parse_block(carry, counts, source)
