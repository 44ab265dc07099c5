"""Thin encode/decode helpers over cantools, used by the plant and the ECU.

Signal values are physical (scaled) values in the DBC units (rpm, Nm, rad, Hz, ...).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from . import ALIVE_COUNTER, CRC, DbcError, e2e

__all__ = ["EncodeError", "DecodeError", "ProtectedEncoder", "decode"]


class EncodeError(ValueError):
    """Signals could not be encoded (missing signal, value out of range, ...)."""


class DecodeError(ValueError):
    """A frame could not be decoded (unknown ID, wrong length, ...)."""


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def signal_writer(message):
    """A packer of one message's signals, ``write(values) -> bytes``, equal to
    ``message.encode(values, scaling=True, strict=True)`` where that succeeds: each value to its
    raw integer by the signal's own cantools conversion (numeric_scaled_to_raw, so the same
    rounding), ORed into one little-endian integer at its start bit.  None from write() where
    cantools must decide (a value missing, not a finite number, outside its DBC range, a raw that does
    not fit its bits): the caller then encodes with cantools, which raises its own error.  None
    instead of a packer for a multiplexed or container message, a big-endian or float signal."""
    if message.is_multiplexed() or getattr(message, "is_container", False):
        return None
    fields = []
    for sig in message.signals:
        if sig.byte_order != "little_endian" or sig.conversion.is_float or \
                sig.start + sig.length > 8 * message.length:
            return None
        lo_raw = -(1 << (sig.length - 1)) if sig.is_signed else 0
        fields.append((sig.name, sig.conversion.numeric_scaled_to_raw, sig.start, (1 << sig.length) - 1,
                       lo_raw, lo_raw + (1 << sig.length) - 1, sig.minimum, sig.maximum))
    length = message.length

    def write(values: Mapping[str, float]) -> bytes | None:
        payload = 0
        for name, to_raw, start, mask, lo_raw, hi_raw, lo, hi in fields:
            value = values.get(name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or \
                    (lo is not None and value < lo) or (hi is not None and value > hi):
                return None
            raw = to_raw(value)
            if not lo_raw <= raw <= hi_raw:
                return None
            payload |= (raw & mask) << start
        return payload.to_bytes(length, "little")

    return write


class ProtectedEncoder:
    """Encoder for one message; fills ``AliveCounter`` and, for E2E messages, ``Crc``.

    A message is E2E-protected when it has both a ``Crc`` signal at bits 0|8 and an
    ``AliveCounter`` at bits 8|4 (Data ID = frame ID). The counter starts at 0 and
    advances 0..14 per ``encode`` call. Passing ``AliveCounter`` explicitly in the
    signals uses that value once without advancing the sequence (fault injection).
    """

    def __init__(self, db, message_name: str) -> None:
        try:
            self.message = db.get_message_by_name(message_name)
        except KeyError:
            raise DbcError(f"DBC has no message {message_name!r}") from None
        self.frame_id: int = self.message.frame_id
        sigs = {s.name: s for s in self.message.signals}
        self.has_counter = ALIVE_COUNTER in sigs
        self.is_e2e = CRC in sigs and self.has_counter
        if self.is_e2e:
            crc, cnt = sigs[CRC], sigs[ALIVE_COUNTER]
            if (crc.start, crc.length, cnt.start, cnt.length) != (0, 8, 8, 4) or \
                    crc.byte_order != "little_endian" or cnt.byte_order != "little_endian":
                raise DbcError(f"{message_name}: E2E layout must be Crc 0|8 and AliveCounter 8|4 (Intel)")
        self.counter = 0  # next alive counter value to send
        self._write = signal_writer(self.message)
        self._names = frozenset(sigs)

    def encode(self, signals: Mapping[str, float]) -> bytes:
        """Encode physical ``signals`` (strict range check); returns the frame payload."""
        values = dict(signals)
        explicit = ALIVE_COUNTER in values
        if self.has_counter and not explicit:
            values[ALIVE_COUNTER] = self.counter
        if self.is_e2e:
            values[CRC] = 0
        # the packer where it can (a fifth of cantools' time); cantools for the rest and for
        # every error, which is then its own (a signal the message lacks is one too)
        data = self._write(values) if self._write is not None and values.keys() <= self._names else None
        if data is None:
            try:
                data = self.message.encode(values, scaling=True, strict=True)
            except Exception as exc:  # cantools raises several types (EncodeError, KeyError, ...)
                raise EncodeError(f"{self.message.name}: cannot encode: {_one_line(exc)}") from exc
        if self.is_e2e:
            data = e2e.protect(self.frame_id, data)
        if self.has_counter and not explicit:
            self.counter = e2e.next_counter(self.counter)
        return bytes(data)


def decode(db, frame_id: int, data: bytes) -> dict:
    """Decode a frame to physical values (no choice strings); raises DecodeError."""
    try:
        return db.decode_message(frame_id, bytes(data), decode_choices=False)
    except Exception as exc:  # unknown ID (KeyError), wrong length, bad type, ...
        reason = "unknown frame ID" if isinstance(exc, KeyError) else _one_line(exc)
        fid = f"0x{frame_id:03X}" if isinstance(frame_id, int) else repr(frame_id)
        raise DecodeError(f"frame {fid}: cannot decode: {reason}") from exc
