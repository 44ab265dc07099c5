"""A DBC message's payload → its signal values, without cantools' per-frame machinery: per frame
(signal_reader), for a batch of frames at once (rows_reader, numpy), and which signals a payload
can put outside their DBC range (range_checks).  Pure functions of the cantools message and the
bytes; ecu.frames.InputDecoder uses them, cantools decodes what they cannot read."""
from __future__ import annotations

import math

import numpy as np


def _signal_fields(message):
    """(name, start, mask, sign bit, span, scale, offset) of each signal (see signal_reader),
    or None where cantools' own decoding is needed."""
    if message.is_multiplexed() or getattr(message, "is_container", False):
        return None
    fields = []
    for s in message.signals:
        if s.byte_order != "little_endian" or s.conversion.is_float or s.start + s.length > 8 * message.length:
            return None
        fields.append((s.name, s.start, (1 << s.length) - 1, (1 << (s.length - 1)) if s.is_signed else 0,
                       1 << s.length, s.conversion.scale, s.conversion.offset))
    return fields


def signal_reader(message):
    """A decoder of one message's payload: ``read(data) -> {signal: value}``, the values of
    ``db.decode_message(frame_id, data, decode_choices=False)`` (cantools' conversion of each
    integer signal, raw·scale + offset, computed as cantools does: the same numbers and types),
    read from one little-endian integer: raw = (payload >> start) & (2^len − 1), two's
    complement for signed signals.  None where cantools' path is needed: a multiplexed or
    container message, a big-endian or IEEE float signal (the caller then decodes with cantools)."""
    fields = _signal_fields(message)
    if fields is None:
        return None
    length = message.length

    def read(data: bytes) -> dict | None:
        if len(data) != length:
            return None
        payload = int.from_bytes(data, "little")
        values = {}
        for name, start, mask, sign, span, scale, offset in fields:
            raw = (payload >> start) & mask
            if raw & sign:
                raw -= span
            values[name] = raw * scale + offset
        return values

    return read


def rows_reader(message):
    """signal_reader's decoding for the rows of an (n, 8) uint8 array at once: ``read_rows(rows)
    -> ([{signal: value}, …], {signal: numpy column})``, each dict equal to read(row) in numbers and types (raw·scale
    computed in the type Python's arithmetic takes: int64 for int factors, else float64, then +
    offset likewise; two separate IEEE operations either way).  None where signal_reader is, for
    a message that is not 8 bytes, or where int64 could overflow (a raw of over 32 bits, an
    integer factor beyond 2^20)."""
    fields = _signal_fields(message)
    if fields is None or message.length != 8:
        return None
    for _, _, mask, _, _, scale, offset in fields:
        if mask >= 1 << 32 or not all(isinstance(v, float) or (isinstance(v, int) and abs(v) < 1 << 20)
                                      for v in (scale, offset)):
            return None

    def read_rows(rows) -> tuple[list[dict], dict]:
        payload = np.ascontiguousarray(rows, dtype=np.uint8).reshape(-1, 8).view("<u8").ravel()
        columns, arrays = [], {}
        for name, start, mask, sign, span, scale, offset in fields:
            raw = ((payload >> np.uint64(start)) & np.uint64(mask)).astype(np.int64)
            if sign:
                raw = np.where(raw & sign, raw - span, raw)
            value = raw * scale if isinstance(scale, int) else raw.astype(np.float64) * scale
            value = value + offset if isinstance(offset, int) or value.dtype == np.float64 \
                else value.astype(np.float64) + offset
            arrays[name] = value
            columns.append(value.tolist())
        names = [f[0] for f in fields]
        return [dict(zip(names, row)) for row in zip(*columns)], arrays

    return read_rows


def range_checks(message) -> tuple:
    """(signal, minimum, maximum) of the message's signals whose decoded value can be non-finite
    or outside its DBC range (None: unbounded): IEEE float signals, and integer signals whose
    raw extremes convert beyond it.  cantools' conversion of an integer signal is raw·scale +
    offset, monotonic in raw (also in floating point), so every other signal's values lie
    within its range whatever the payload: the range check need not read them."""
    checks = []
    for s in message.signals:
        lo, hi = s.minimum, s.maximum
        if not s.conversion.is_float:
            raw_min = -(1 << (s.length - 1)) if s.is_signed else 0
            raw_max = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
            ends = [s.conversion.raw_to_scaled(raw, False) for raw in (raw_min, raw_max)]
            if all(map(math.isfinite, ends)) and (lo is None or min(ends) >= lo) and (hi is None or max(ends) <= hi):
                continue
        checks.append((s.name, lo, hi))
    return tuple(checks)
