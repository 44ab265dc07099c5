"""Vectorised decoding of many frames of one cantools message at once.

``MessageDecoder(message).decode(data)`` returns, for an (n, L) uint8 payload array, one
numpy array per signal whose values are *identical* to what
``db.decode_message(frame_id, bytes(row), decode_choices=False, scaling=True)`` returns for
each row: physical values (raw * scale + offset evaluated with the same Python number types
as cantools), enums as numbers, IEEE float signals reinterpreted bit-exactly.

Result dtypes: int64 (uint64 for unsigned 64-bit raw values) for integer signals, float64
for scaled or float signals, ``object`` (exact Python ints) when an integer result could
overflow int64.  Signals that a frame's multiplexer value does not select are NaN (the
column is then float64, or ``object`` if ints beyond 2**53 are possible) and False in
``result.present[name]``.

The fast path handles plain and simply multiplexed messages (one multiplexer signal; a
signal may belong to several multiplexer values) whose signals each fit in a 64-bit window.
Anything else -- nested/extended multiplexing, multiplexer signals that are float, signals
crossing a 64-bit window in long frames, container messages -- is decoded frame by frame
with cantools (``decoder.fast`` is False, ``decoder.fallback_reason`` says why).
"""
from __future__ import annotations

import numpy as np
from cantools.database.conversion import (BaseConversion, IdentityConversion,
                                          LinearConversion, LinearIntegerConversion,
                                          NamedSignalConversion)
from cantools.database.utils import start_bit

_I64 = (-2 ** 63, 2 ** 63 - 1)
CODE_BITS = 20
_EXACT_FLOAT_INT = 2 ** 53


class Decoded(dict):
    """``{signal name: values}`` for all n frames, plus per-frame masks:

    * ``valid``   -- cantools would decode the frame (long enough, known multiplexer value);
      values of invalid frames are unspecified.
    * ``short``   -- payload shorter than the message length (``dlc_mismatch``).
    * ``present`` -- ``{name: mask}`` for signals that depend on a multiplexer value.
    * ``fast``    -- which path produced the values.
    * ``codes``   -- ``{name: raw - minimum raw}`` (int64 >= 0) for integer signals of at
      most ``CODE_BITS`` bits on the fast path: equal codes, equal values (for formatting
      each distinct value once).
    """

    def __init__(self, values, valid, short, present, fast, codes=None):
        super().__init__(values)
        self.valid, self.short, self.present, self.fast = valid, short, present, fast
        self.codes = codes or {}


class _Fallback(Exception):
    """The fast path cannot reproduce cantools for this message."""


def _conversion(signal):
    """The numeric conversion cantools applies with ``decode_choices=False``."""
    conv = signal.conversion
    if isinstance(conv, NamedSignalConversion):
        conv = BaseConversion.factory(conv.scale, conv.offset, None, conv.is_float)
    return conv


class _Sig:
    """Precompiled bit extraction and scaling of one signal."""

    def __init__(self, signal, length: int):
        self.name, self.n, self.signed = signal.name, signal.length, signal.is_signed
        self.is_float, self.big = signal.is_float, signal.byte_order == "big_endian"
        first = start_bit(signal)                 # network bit of MSB (BE) / LSB (LE)
        if self.n < 1 or first < 0 or first + self.n > 8 * length:
            raise _Fallback(f"signal {self.name} does not fit in the message")
        self.window = 0 if length <= 8 else first // 8      # first byte of a 64-bit window
        bit = first - 8 * self.window
        self.shift = 64 - bit - self.n if self.big else bit
        if self.shift < 0 or bit + self.n > 64:
            raise _Fallback(f"signal {self.name} crosses a 64-bit window")
        if self.is_float and self.n not in (16, 32, 64):
            raise _Fallback(f"float signal {self.name} has {self.n} bits")
        conv = _conversion(signal)
        if type(conv) not in (IdentityConversion, LinearIntegerConversion, LinearConversion) \
                or not all(type(v) in (int, float) for v in (conv.scale, conv.offset)):
            raise _Fallback(f"signal {self.name} has an unsupported conversion {conv!r}")
        self.conv = conv
        lo, hi = (-2 ** (self.n - 1), 2 ** (self.n - 1) - 1) if self.signed else (0, 2 ** self.n - 1)
        self.int_result = not self.is_float and type(conv) is not LinearConversion
        if type(conv) is LinearIntegerConversion:
            lo, hi = sorted((lo * conv.scale + conv.offset, hi * conv.scale + conv.offset))
        self.bounds = (lo, hi)                    # of the result, when int_result

    def raw(self, windows) -> np.ndarray:
        word = windows[(self.window, self.big)]
        raw = word >> np.uint64(self.shift) if self.shift else word.copy()
        if self.n < 64:
            raw &= np.uint64((1 << self.n) - 1)
        if self.is_float:                          # IEEE bits; NaN payloads stay NaN
            view = {16: (np.uint16, np.float16), 32: (np.uint32, np.float32),
                    64: (np.uint64, np.float64)}[self.n]
            with np.errstate(invalid="ignore"):
                return raw.astype(view[0]).view(view[1]).astype(np.float64)
        if self.signed:
            pad = np.uint64(64 - self.n)
            return (raw << pad).view(np.int64) >> pad.astype(np.int64)
        return raw.astype(np.int64) if self.n < 64 else raw

    def scale(self, raw: np.ndarray) -> np.ndarray:
        """raw * scale + offset, bit-identical to cantools' Python arithmetic."""
        conv = self.conv
        if type(conv) is IdentityConversion:
            return raw
        s, o = conv.scale, conv.offset
        if type(conv) is LinearIntegerConversion:
            if _I64[0] <= self.bounds[0] and self.bounds[1] <= _I64[1]:
                return raw.astype(np.int64) * s + o
            return raw.astype(object) * s + o
        if raw.dtype.kind == "f" or type(s) is float:       # float(raw) * scale + offset
            with np.errstate(over="ignore", invalid="ignore"):  # inf/nan, as in Python
                return raw.astype(np.float64) * float(s) + float(o)
        lo, hi = sorted((self.bounds[0] * s, self.bounds[1] * s))   # exact int product
        if _I64[0] <= lo and hi <= _I64[1]:
            return (raw.astype(np.int64) * s).astype(np.float64) + float(o)
        return (raw.astype(object) * s + o).astype(np.float64)


def _to_array(values: list, is_int: bool) -> np.ndarray:
    """Per-frame cantools values (None = absent) -> array with the fast path's dtypes."""
    if None in values:
        big = is_int and any(v is not None and abs(v) >= _EXACT_FLOAT_INT for v in values)
        return np.array([np.nan if v is None else v for v in values],
                        dtype=object if big else np.float64)
    if not is_int:
        return np.array(values, dtype=np.float64)
    try:
        return np.array(values, dtype=np.int64)
    except OverflowError:
        try:
            return np.array(values, dtype=np.uint64)
        except OverflowError:
            return np.array(values, dtype=object)


class MessageDecoder:
    """Decode all frames of one cantools ``Message`` at once (see module docstring)."""

    def __init__(self, message):
        self.message, self.length = message, message.length
        self.names = [s.name for s in message.signals]
        self.is_int = {s.name: not s.is_float and type(_conversion(s)) is not LinearConversion
                       for s in message.signals}
        self.fast, self.fallback_reason = True, ""
        try:
            self._compile()
        except _Fallback as exc:
            self.fast, self.fallback_reason = False, str(exc)

    def _compile(self) -> None:
        msg = self.message
        if msg.is_container:
            raise _Fallback("container message")
        self.sigs = [_Sig(s, self.length) for s in msg.signals]
        self.mux, self.mux_ids, self.members = None, None, {}
        tree = msg.signal_tree
        muxes = [node for node in tree if isinstance(node, dict)]
        if not muxes:
            return
        if len(muxes) > 1 or len(muxes[0]) != 1:
            raise _Fallback("more than one multiplexer")
        (mux_name, groups), = muxes[0].items()
        for mux_value, names in groups.items():
            if not all(isinstance(n, str) for n in names):
                raise _Fallback("nested multiplexing")
            for n in names:
                self.members.setdefault(n, []).append(mux_value)
        self.mux = next(s for s in self.sigs if s.name == mux_name)
        if self.mux.is_float or (self.mux.int_result and not
                                 _I64[0] <= self.mux.bounds[0] <= self.mux.bounds[1] <= _I64[1]):
            raise _Fallback("multiplexer signal is float or exceeds int64")
        self.mux_ids = np.array(sorted(groups), dtype=np.int64)

    def decode(self, data: np.ndarray, dlc: np.ndarray | None = None) -> Decoded:
        """Decode (n, >=L) uint8 payloads; ``dlc`` (payload lengths) marks short frames.
        Bytes beyond the message length are ignored, as cantools does."""
        data = np.asarray(data, dtype=np.uint8).reshape(len(data), -1)
        n = data.shape[0]
        if data.shape[1] < self.length and dlc is None:
            raise ValueError(f"payloads have {data.shape[1]} bytes, {self.message.name} "
                             f"needs {self.length}")
        if dlc is None:
            short = np.zeros(n, bool)
        else:
            short = np.asarray(dlc) < self.length
        return self._fast(data, short) if self.fast else self._slow(data, short)

    def _fast(self, data, short) -> Decoded:
        n, width = data.shape[0], max(self.length, 8) + 8
        padded = np.zeros((n, width), np.uint8)
        used = min(self.length, data.shape[1])
        padded[:, :used] = data[:, :used]
        windows = {}
        for s in self.sigs:
            key = (s.window, s.big)
            if key not in windows:
                raw = np.ascontiguousarray(padded[:, s.window:s.window + 8]).view(">u8" if s.big else "<u8")
                windows[key] = raw.reshape(n).astype(np.uint64)
        out, present = {}, {}
        valid = ~short
        if self.mux is not None:
            key = self.mux.scale(self.mux.raw(windows))
            if key.dtype.kind == "f":                # cantools: int(scaled value)
                with np.errstate(invalid="ignore"):
                    key = np.trunc(key).astype(np.int64)
            valid &= np.isin(key, self.mux_ids)
        codes = {}
        for s in self.sigs:
            raw = s.raw(windows)
            if not s.is_float and s.n <= CODE_BITS:
                codes[s.name] = raw + (1 << (s.n - 1)) if s.signed else raw
            values = s.scale(raw)
            if s.name in self.members:
                mask = np.isin(key, self.members[s.name]) & valid
                big = s.int_result and max(abs(s.bounds[0]), abs(s.bounds[1])) >= _EXACT_FLOAT_INT
                values = values.astype(object if big else np.float64)
                values[~mask] = np.nan
                present[s.name] = mask
            out[s.name] = values
        return Decoded(out, valid, short, present, True, codes)

    def _slow(self, data, short) -> Decoded:
        n = data.shape[0]
        cols = {name: [None] * n for name in self.names}
        valid = np.zeros(n, bool)
        decode = self.message.decode
        for i in np.flatnonzero(~short).tolist():
            try:
                res = decode(data[i, :self.length].tobytes(), decode_choices=False, scaling=True)
            except Exception:  # noqa: BLE001 - cantools raises several types for bad frames
                continue
            if not isinstance(res, dict):
                continue
            valid[i] = True
            for name, value in res.items():
                if name in cols:
                    cols[name][i] = value
        out = {name: _to_array(v, self.is_int[name]) for name, v in cols.items()}
        present = {name: np.array([x is not None for x in v], bool) for name, v in cols.items()}
        return Decoded(out, valid, short, present, False)
