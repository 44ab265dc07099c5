"""The shared definitions of the log I/O: frame kinds, the chunk types, the error type.

Every format module (tools.logio.candump, tools.logio.readers) imports this one; it imports
none of them.  Frame semantics, per row of a :class:`FrameChunk`, are described in
:mod:`tools.logio.readers`.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
KIND_DATA, KIND_ERROR, KIND_REMOTE, KIND_FD = 0, 1, 2, 3
MAX_LINE = 4096            # longer candump lines are malformed (a first line this long: not candump text)
# python-can's text formats (.asc .csv .trc): a frame line is at most ~400 characters (an ASC CAN FD
# frame of 64 bytes), comments and headers a few hundred; a longer line ends the log (LogError)
MAX_TEXT_LINE = 1 << 16
BLOCK = 1 << 20            # candump text is parsed in blocks of about this many bytes


class LogError(ValueError):
    """An unreadable log: ``str(err) == "<path>: <reason>"`` (one line)."""

    def __init__(self, path, reason: str):
        self.path, self.reason = str(path), " ".join(str(reason).split())
        super().__init__(f"{self.path}: {self.reason}")


@dataclass
class FrameCounts:
    """Running totals over everything read so far (frames, not lines, except the last)."""
    read: int = 0
    data: int = 0
    error_frames: int = 0
    remote_frames: int = 0
    fd_frames: int = 0
    malformed_lines: int = 0

    def add(self, kind: np.ndarray) -> None:
        c = np.bincount(kind, minlength=4)
        self.read += int(kind.size)
        self.data += int(c[0]); self.error_frames += int(c[1])
        self.remote_frames += int(c[2]); self.fd_frames += int(c[3])

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class FrameChunk:
    """Frames in log order as parallel numpy arrays (semantics: see tools.logio.readers)."""
    timestamp: np.ndarray        # float64, s
    arbitration_id: np.ndarray   # uint32
    is_extended: np.ndarray      # bool
    dlc: np.ndarray              # uint8, payload bytes
    data: np.ndarray             # uint8 (n, 8)
    kind: np.ndarray             # uint8
    source: str = ""
    long_payloads: dict[int, bytes] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.kind.size)

    def payload(self, i: int) -> bytes:
        """Full payload of row ``i`` (b"" for remote frames)."""
        if i in self.long_payloads:
            return self.long_payloads[i]
        return b"" if self.kind[i] == KIND_REMOTE else self.data[i, :self.dlc[i]].tobytes()


COLS = ("timestamp", "arbitration_id", "is_extended", "dlc", "data", "kind")
DTYPES = (np.float64, np.uint32, np.bool_, np.uint8, np.uint8, np.uint8)


def make_chunk(cols, source, long_payloads=None) -> FrameChunk:
    """A FrameChunk from the six columns in COLS order (any array-likes; data flattened or (n, 8))."""
    arrays = [np.asarray(c, dtype=t) for c, t in zip(cols, DTYPES)]
    arrays[4] = arrays[4].reshape(-1, 8)
    return FrameChunk(*arrays, source=source, long_payloads=long_payloads or {})
