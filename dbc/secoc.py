"""SecOC-style authentication of the input frames on CAN FD (AUTOSAR SecOC, issue 17 point 2).

A secured frame is a CAN FD frame of 20 bytes (DLC 11), described for tools by
``dbc/powertrain_secoc.dbc`` (``SECOC_DBC_PATH``):

  bytes 0..7    the authentic PDU: the classic 8-byte frame of powertrain.dbc, unchanged
                (E2E CRC and alive counter included)
  bytes 8..11   the truncated freshness value: the low 32 bits of the sender's 64-bit
                freshness counter for this message, big-endian
  bytes 12..19  the truncated MAC: the leftmost 64 bits of
                AES-128-CMAC(key, Data ID (2 bytes, big-endian) | authentic PDU | the full
                64-bit freshness value (big-endian))

Data ID = the CAN ID, as in the E2E protection.  64 MAC bits: NIST SP 800-38B's floor for a
tag without a limit on forgery attempts (AUTOSAR's classic-CAN profiles carry 24 or 28).

Freshness.  The sender keeps one counter per message, +1 per frame; it starts at the sender's
wall clock in ms, so that a restarted sender continues ahead of what it sent before without a
non-volatile store, as long as it sends at most one frame per ms per message (the plant's cycle
is 1..20 ms).  The receiver rebuilds the full value as the smallest one above the last value it
accepted that ends in the frame's 32 bits (for the first frame: the one nearest to its own clock
in ms, which is right while the sender has run less than ~24 days).  It accepts a frame only
when the MAC verifies and the value is at most WINDOW ahead of the last accepted one; so a
replayed frame (its value is at or behind the last accepted one) is rejected, and a forged one
(no key) too.  An authentic frame further ahead (a restarted sender, a long loss) is rejected
once and followed when the next authentic frame continues it within WINDOW, as the E2E
supervision resynchronises.  Rejection reasons: ``auth_format`` (not a 20-byte CAN FD frame),
``auth_mac`` (the MAC does not verify: forged, corrupted, or another key), ``auth_replayed``
(an authentic frame already accepted, or older), ``auth_freshness_window`` (authentic, too far
ahead).  Not covered: the first frames after the receiver starts are trusted on first use (a
recording from the last ~24 days replayed to a freshly started ECU is taken until the genuine
sender's next frame, which is ahead, resynchronises it); frames are not encrypted.

The CMAC is the `cryptography` package's (an optional extra: ``pip install 'torsion-ecu[auth]'``);
nothing here is hand-written crypto.
"""
from __future__ import annotations

import hmac
import time
from pathlib import Path

from .errors import UsageError
from .files import read_file_bytes

__all__ = ["SECOC_DBC_PATH", "PROFILE", "FRAME_BYTES", "PDU_BYTES", "WINDOW", "AuthError",
           "load_key", "Signer", "Verifier", "REASONS"]

SECOC_DBC_PATH = Path(__file__).resolve().parent / "powertrain_secoc.dbc"
PDU_BYTES = 8                   # the authentic PDU: the classic frame
FRESHNESS_BYTES = 4             # truncated freshness value in the frame (of 8)
MAC_BYTES = 8                   # truncated MAC in the frame (of AES-CMAC's 16)
FRAME_BYTES = PDU_BYTES + FRESHNESS_BYTES + MAC_BYTES       # 20: a CAN FD length (DLC 11)
KEY_BYTES = 16                  # AES-128
# how far ahead of the last accepted value a frame is taken at once: 100 frames, 1 s of loss at
# the 10 ms cycle (the E2E supervision's input timeout is 3 cycles; a longer silence restarts)
WINDOW = 100
PROFILE = (f"SecOC AES-128-CMAC, MAC {8 * MAC_BYTES} bit, freshness {8 * FRESHNESS_BYTES} of 64 bit, "
           f"CAN FD {FRAME_BYTES} bytes")
REASONS = ("auth_format", "auth_mac", "auth_replayed", "auth_freshness_window")
_LOW = (1 << (8 * FRESHNESS_BYTES)) - 1
_MAX_KEY_FILE = 256             # 32 hex digits and some white space


class AuthError(UsageError):
    """A key file that cannot be used, or --auth without the cryptography package."""


def _cmac_of(key: bytes):
    """A keyed AES-CMAC object (`cryptography`), copied for each frame."""
    try:
        from cryptography.hazmat.primitives import cmac
        from cryptography.hazmat.primitives.ciphers import algorithms
    except ImportError:
        raise AuthError("--auth needs the 'cryptography' package: pip install 'torsion-ecu[auth]' "
                        "(or pip install cryptography)") from None
    return cmac.CMAC(algorithms.AES(key))


def load_key(path) -> bytes:
    """The 16-byte AES-128 key in the file at `path`: 16 raw bytes, or 32 hex digits (white space
    around them allowed).  The file must be a regular file that only its owner may read.
    Raises AuthError naming the file and what is wrong."""
    try:
        raw = read_file_bytes(path, _MAX_KEY_FILE, private=True)
    except OSError as exc:
        raise AuthError(f"key file {path}: {exc.strerror or exc}") from None
    if len(raw) == KEY_BYTES:
        return raw
    text = raw.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise AuthError(f"key file {path}: 32 characters but not hex digits") from None
    raise AuthError(f"key file {path}: {len(raw)} bytes; an AES-128 key is 16 raw bytes "
                    f"or 32 hex digits")


class _Mac:
    def __init__(self, key: bytes):
        if len(key) != KEY_BYTES:
            raise AuthError(f"an AES-128 key is {KEY_BYTES} bytes, not {len(key)}")
        self._keyed = _cmac_of(bytes(key))

    def tag(self, data_id: int, pdu: bytes, freshness: int) -> bytes:
        """The truncated MAC over Data ID | PDU | full freshness value (module docstring)."""
        c = self._keyed.copy()
        c.update(data_id.to_bytes(2, "big") + pdu + freshness.to_bytes(8, "big"))
        return c.finalize()[:MAC_BYTES]


class Signer:
    """Sender side: `secure(data_id, pdu)` gives the 20-byte secured payload, one freshness
    counter per Data ID (started at `clock()` in ms, +1 per frame)."""

    def __init__(self, key: bytes, clock=time.time):
        self._mac = _Mac(key)
        self._clock = clock
        self.freshness: dict[int, int] = {}       # data ID -> last full freshness value sent

    def secure(self, data_id: int, pdu: bytes) -> bytes:
        pdu = bytes(pdu)
        if len(pdu) != PDU_BYTES or not 0 <= data_id <= 0x7FF:
            raise ValueError(f"SecOC: a {PDU_BYTES}-byte PDU on an 11-bit ID, not {len(pdu)} bytes "
                             f"on {data_id!r}")
        last = self.freshness.get(data_id)
        fv = int(self._clock() * 1000.0) if last is None else last + 1
        self.freshness[data_id] = fv
        return pdu + (fv & _LOW).to_bytes(FRESHNESS_BYTES, "big") + self._mac.tag(data_id, pdu, fv)


class Verifier:
    """Receiver side: `verify(data_id, data, is_fd)` → (authentic PDU, None) or (None, reason),
    the freshness supervised per Data ID (module docstring).  Only an accepted frame moves the
    state, apart from remembering one authentic frame beyond the window."""

    def __init__(self, key: bytes, window: int = WINDOW, clock=time.time):
        if window < 1:
            raise ValueError(f"SecOC window {window!r} must be >= 1")
        self._mac = _Mac(key)
        self.window = window
        self._clock = clock
        self.last: dict[int, int] = {}            # data ID -> last accepted full freshness value
        self._ahead: dict[int, int] = {}          # data ID -> an authentic value beyond the window
        self.resyncs = 0

    def _authentic(self, data_id: int, pdu: bytes, fv: int, tag: bytes) -> bool:
        return fv >= 0 and hmac.compare_digest(self._mac.tag(data_id, pdu, fv), tag)

    def verify(self, data_id: int, data: bytes, is_fd: bool = True):
        if not is_fd or len(data) != FRAME_BYTES:
            return None, "auth_format"
        data = bytes(data)
        pdu, tag = data[:PDU_BYTES], data[PDU_BYTES + FRESHNESS_BYTES:]
        low = int.from_bytes(data[PDU_BYTES:PDU_BYTES + FRESHNESS_BYTES], "big")
        last = self.last.get(data_id)
        if last is None:                          # trust on first use, the sender's clock in ms
            ref = int(self._clock() * 1000.0)
            fv = (ref & ~_LOW) | low
            fv = min((fv - _LOW - 1, fv, fv + _LOW + 1), key=lambda v: abs(v - ref))
            if not self._authentic(data_id, pdu, fv, tag):
                return None, "auth_mac"
            self.last[data_id] = fv
            return pdu, None
        fv = (last & ~_LOW) | low
        if fv <= last:
            fv += _LOW + 1                        # the smallest value above the last accepted one
        if not self._authentic(data_id, pdu, fv, tag):
            # the same 32 bits at or behind the last accepted value: a replay (one more CMAC,
            # only on a frame that is rejected anyway), else forged or another key
            if self._authentic(data_id, pdu, fv - _LOW - 1, tag):
                return None, "auth_replayed"
            return None, "auth_mac"
        if fv - last > self.window:
            ahead, self._ahead[data_id] = self._ahead.get(data_id), fv
            if ahead is None or not 0 < fv - ahead <= self.window:
                return None, "auth_freshness_window"
            self.resyncs += 1                     # a second authentic frame continues it: follow
        self._ahead.pop(data_id, None)
        self.last[data_id] = fv
        return pdu, None
