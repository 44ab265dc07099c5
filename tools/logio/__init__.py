"""Log I/O of the offline tools: CAN logs in, numpy chunks out.

``base`` holds the shared definitions (frame kinds, FrameChunk, FrameCounts, LogError,
make_chunk) and imports no other module here; the format modules (``candump``; ``blfcheck``,
the BLF pre-scan) import it; ``readers`` owns the choice of reader by suffix (LogSource,
read_frames, iter_can_messages); ``bulkdecode`` decodes many frames of one message at once and
``units`` maps DBC signals to the estimator's roles and units.
"""
