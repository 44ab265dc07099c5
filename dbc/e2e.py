"""AUTOSAR E2E Profile 1 style protection (variant 1A). Pure functions, no I/O.

Layout of a protected 8-byte frame:
  byte 0        CRC-8-SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF) over
                [Data ID low byte, Data ID high byte] + payload bytes 1..7
  byte 1 bits 0..3  alive counter 0..14, +1 per transmission, wraps 14 -> 0
                    (15 is invalid)
Data ID = CAN frame ID.
"""

from __future__ import annotations

import enum

__all__ = [
    "COUNTER_MODULO", "COUNTER_INVALID", "crc8_sae_j1850", "e2e_crc", "protect",
    "check_crc", "crc_checker", "crc_ok_rows", "next_counter", "E2EStatus", "CounterCheck",
]

_POLY = 0x1D
COUNTER_MODULO = 15     # valid counters 0..14
COUNTER_INVALID = 15


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc8_sae_j1850(data: bytes, init: int = 0xFF) -> int:
    """CRC-8-SAE-J1850: poly 0x1D, no reflection, ``init`` (0xFF), xorout 0xFF.

    Check value: ``crc8_sae_j1850(b"123456789") == 0x4B``.
    """
    crc = init & 0xFF
    for byte in data:
        crc = _TABLE[crc ^ byte]
    return crc ^ 0xFF


def e2e_crc(data_id: int, payload: bytes) -> int:
    """CRC over Data ID (low, high byte) followed by payload bytes 1..7 (byte 0 = CRC slot)."""
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E data_id {data_id!r} out of range 0..0xFFFF")
    if len(payload) < 2:
        raise ValueError(f"E2E payload too short: {len(payload)} bytes, need >= 2")
    # AUTOSAR E2E_P01 chains Crc_CalculateCRC8 with start value 0x00 ^ 0xFF and XORs the result
    # with 0xFF again, so in effect: poly 0x1D, init 0x00, no final XOR (as in vsomeip profile_01).
    buf = bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)) + bytes(payload[1:8])
    return crc8_sae_j1850(buf, init=0x00) ^ 0xFF


def protect(data_id: int, data: bytes | bytearray) -> bytes:
    """Copy of ``data`` with byte 0 set to the E2E CRC (counter must already be in byte 1)."""
    out = bytearray(data)
    out[0] = e2e_crc(data_id, out)
    return bytes(out)


def check_crc(data_id: int, data: bytes | bytearray) -> bool:
    """True when byte 0 of ``data`` holds the correct E2E CRC (False for frames < 2 bytes)."""
    if len(data) < 2:
        return False
    return data[0] == e2e_crc(data_id, data)


_TABLE2: tuple[int, ...] = ()     # CRC-8 of two bytes: _TABLE2[(c ^ a) << 8 | b] == _TABLE[_TABLE[c ^ a] ^ b]


def crc_checker(data_id: int):
    """``check(data) -> bool``, equal to ``check_crc(data_id, data)`` for every payload, faster
    for 8-byte frames: the CRC state after the Data ID bytes is computed once, the payload's
    bytes 1..7 go through a two-byte table."""
    global _TABLE2
    if not _TABLE2:
        _TABLE2 = tuple([_TABLE[y ^ b] for y in _TABLE for b in range(256)])     # 1.6 ms, once
    state = crc8_sae_j1850(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)), init=0x00) ^ 0xFF
    table, table2 = _TABLE, _TABLE2

    def check(data) -> bool:
        if len(data) != 8:
            return check_crc(data_id, data)
        _, d1, d2, d3, d4, d5, d6, d7 = data
        c = table2[(state ^ d1) << 8 | d2]
        c = table2[(c ^ d3) << 8 | d4]
        c = table2[(c ^ d5) << 8 | d6]
        return data[0] == table[c ^ d7]

    return check


_NP_TABLES = None                 # crc_ok_rows: _TABLE and _TABLE2 as numpy arrays


def crc_ok_rows(data_id: int, rows):
    """check_crc(data_id, row) for each row of an (n, 8) uint8 array, as a bool array: the
    same two-byte table walk as crc_checker, on numpy columns (a replayed log's frames checked
    in bulk instead of one by one)."""
    import numpy as np
    global _NP_TABLES
    if _NP_TABLES is None:
        crc_checker(data_id)                    # builds the two-byte table
        _NP_TABLES = np.array(_TABLE, np.uint8), np.array(_TABLE2, np.uint8)
    rows = np.asarray(rows, dtype=np.uint8).reshape(-1, 8)
    table, table2 = _NP_TABLES
    state = crc8_sae_j1850(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)), init=0x00) ^ 0xFF
    d = rows.astype(np.intp)
    c = table2[(state ^ d[:, 1]) << 8 | d[:, 2]].astype(np.intp)
    c = table2[(c ^ d[:, 3]) << 8 | d[:, 4]].astype(np.intp)
    c = table2[(c ^ d[:, 5]) << 8 | d[:, 6]].astype(np.intp)
    return rows[:, 0] == table[c ^ d[:, 7]]


def next_counter(c: int) -> int:
    """Next alive counter value: 0..14, wraps 14 -> 0."""
    return (c + 1) % COUNTER_MODULO


class E2EStatus(enum.Enum):
    """Result of an alive-counter check."""

    INITIAL = "initial"                # first valid frame after construction/reset
    OK = "ok"                          # delta 1
    OK_SOME_LOST = "ok_some_lost"      # delta 2..max_delta (see CounterCheck.last_lost)
    REPEATED = "repeated"              # delta 0
    WRONG_SEQUENCE = "wrong_sequence"  # delta > max_delta; resynchronised on this frame
    INVALID = "invalid"                # counter value 15; state unchanged

    @property
    def accepted(self) -> bool:
        """True when the frame's data may be used."""
        return self in (E2EStatus.INITIAL, E2EStatus.OK, E2EStatus.OK_SOME_LOST)


class CounterCheck:
    """Receiver-side alive-counter supervision, one instance per received message."""

    def __init__(self, max_delta: int = 3) -> None:
        if not 1 <= max_delta < COUNTER_MODULO:
            raise ValueError(f"max_delta {max_delta!r} must be in 1..{COUNTER_MODULO - 1}")
        self.max_delta = max_delta
        self.reset()

    def reset(self) -> None:
        """Forget the previous counter; the next valid frame is INITIAL."""
        self.last_counter: int | None = None
        self.last_lost = 0

    def check(self, counter: int) -> E2EStatus:
        """Classify ``counter`` (0..15) against the previous one; ``last_lost`` = frames lost."""
        if not 0 <= counter <= COUNTER_INVALID:
            raise ValueError(f"alive counter {counter!r} out of range 0..15")
        self.last_lost = 0
        if counter == COUNTER_INVALID:
            return E2EStatus.INVALID
        prev, self.last_counter = self.last_counter, counter
        if prev is None:
            return E2EStatus.INITIAL
        delta = (counter - prev) % COUNTER_MODULO
        if delta == 0:
            return E2EStatus.REPEATED
        if delta == 1:
            return E2EStatus.OK
        if delta <= self.max_delta:
            self.last_lost = delta - 1
            return E2EStatus.OK_SOME_LOST
        return E2EStatus.WRONG_SEQUENCE
