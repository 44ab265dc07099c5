"""Log I/O of the offline tools: CAN logs in, numpy chunks out.

``base`` holds the shared definitions (frame kinds, FrameChunk, FrameCounts, LogError,
make_chunk) and imports no other module here; the format modules (``candump``; ``blfcheck``,
the BLF pre-scan) import it; ``readers`` owns the choice of reader by suffix (LogSource,
read_frames, iter_can_messages); ``bulkdecode`` decodes many frames of one message at once and
``units`` maps DBC signals to the estimator's roles and units.

From Python::

    from tools.logio import read_frames
    for chunk in read_frames("plant.log"):        # FrameChunk: timestamp, arbitration_id, data …
        ...
"""
from __future__ import annotations

from .base import FrameChunk, FrameCounts, LogError
from .readers import LogSource, iter_can_messages, read_frames, supported_suffixes

__all__ = ["LogError", "FrameChunk", "FrameCounts", "LogSource", "read_frames", "iter_can_messages",
           "supported_suffixes"]
