"""Read CAN logs into chunks of numpy arrays (shared by tools.decode and tools.analyze): the
reader registry of tools.logio, which picks the format module by suffix.

Sources are file paths (any suffix python-can's ``can.LogReader`` reads, plus their
``.gz`` variants), directories (every supported file in it, sorted by name) and ``-``
(candump text on stdin).  Candump text (``.log``, ``.log.gz``, stdin) goes through an own
parser (:mod:`tools.logio.candump`) that is several times faster than python-can's; the other
formats are read with python-can, whose exceptions become :class:`LogError`.

Frame semantics, per row of a :class:`FrameChunk`:

* ``timestamp`` -- float64 seconds as written in the log (epoch seconds for ``candump -L``
  and ``-t a``; relative for ``-t z``; per-frame deltas for ``-t d``; ``-t A`` dates are
  read as local time).  Candump lines without a timestamp give **NaN**: analyses that need
  time (tools.analyze) must report such logs instead of inventing times.
* ``arbitration_id`` -- 11/29-bit identifier; for error frames the error class bits
  (``can_id & CAN_ERR_MASK``), as SocketCAN delivers them.
* ``kind`` -- 0 data, 1 error, 2 remote, 3 CAN FD (when a log sets several flags: error
  wins over FD, FD over remote).  Kind-3 rows are counted but not decoded.  Any ID with the
  ``CAN_ERR_FLAG`` bit (0x20000000) is an error frame, unlike python-can 4.6.1's candump
  reader, which also wants ``CAN_ERR_BUSERROR``.
* ``dlc`` -- payload length in bytes (requested length for remote frames, up to 64 for FD).
* ``data`` -- (n, 8) uint8, zero padded; rows with more than 8 payload bytes are all zero
  there and keep their full payload in ``long_payloads[row]``.
* Candump IDs with more than 3 hex digits are extended (29-bit) even when the value is below
  0x800, as candump prints them; standard IDs above 0x7FF are malformed.

Malformed candump lines (including lines over :data:`tools.logio.base.MAX_LINE` bytes and binary junk) are
counted in :attr:`FrameCounts.malformed_lines` and skipped; blank lines are ignored; a first
line over MAX_LINE bytes is not candump text (LogError at once).  A log that python-can fails
on yields the frames read before the failure, then raises :class:`LogError`; a BLF shorter
than its header says adds a line to ``LogSource.warnings``.  Memory stays bounded: candump text
is parsed in 1 MiB blocks, python-can's text readers (``.asc .csv .trc``) get their lines
through :class:`tools.logio.textlines.BoundedLines` (a line over
:data:`tools.logio.base.MAX_TEXT_LINE` characters ends the log with LogError), everything is
chunked.
"""
from __future__ import annotations

import gzip
import locale
import os
import sys
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from .base import (COLS, KIND_DATA, KIND_ERROR, KIND_FD, KIND_REMOTE, FrameChunk, FrameCounts, LogError,
                   make_chunk)
from .candump import read_candump
from .textlines import BoundedLines, LineTooLong

_PYCAN = (".asc", ".blf", ".csv", ".db", ".trc")
_GZIPPABLE = (".asc", ".blf", ".csv", ".log", ".trc")


def _mf4_available() -> bool:
    """asammdf is installed (found, not imported: its import costs 0.3 s, which a listing of
    the readable suffixes, e.g. tools.fleet's discovery, need not pay; a broken install then
    fails where an .mf4 is read, with read()'s message)."""
    from importlib.util import find_spec
    return find_spec("asammdf") is not None


def supported_suffixes() -> list[str]:
    """Suffixes readable here (``.mf4`` only when asammdf is importable)."""
    plain = sorted(_PYCAN + (".log",) + ((".mf4",) if _mf4_available() else ()))
    return plain + [s + ".gz" for s in _GZIPPABLE]


def _rechunk(pieces: Iterable[FrameChunk], size: int) -> Iterator[FrameChunk]:
    """Merge/split the pieces of one source into chunks of ``size`` frames (last shorter)."""
    pending, total = [], 0

    def merged(parts):
        cols = [np.concatenate([getattr(p, c) for p in parts]) for c in COLS]
        longs, off = {}, 0
        for p in parts:
            longs.update({off + k: v for k, v in p.long_payloads.items()})
            off += len(p)
        return make_chunk(cols, parts[0].source, longs)

    try:
        for piece in pieces:
            if len(piece):
                pending.append(piece); total += len(piece)
            while total >= size:
                whole = merged(pending) if len(pending) > 1 else pending[0]
                cols = [getattr(whole, c) for c in COLS]
                longs = {k: v for k, v in whole.long_payloads.items() if k < size}
                rest = {k - size: v for k, v in whole.long_payloads.items() if k >= size}
                yield make_chunk([c[:size] for c in cols], whole.source, longs)
                pending = [make_chunk([c[size:] for c in cols], whole.source, rest)]
                total -= size
    except LogError:                      # hand out what was read before the corruption
        if total:
            yield merged(pending) if len(pending) > 1 else pending[0]
        raise
    if total:
        yield merged(pending) if len(pending) > 1 else pending[0]


# ------------------------------------------------------------- python-can based formats
def _message_kind(m) -> int:
    if m.is_error_frame:
        return KIND_ERROR
    if m.is_fd or len(m.data) > 8:
        return KIND_FD
    return KIND_REMOTE if m.is_remote_frame else KIND_DATA


_TEXT_READERS = {".asc": "ASCReader", ".csv": "CSVReader", ".trc": "TRCReader"}


def _open_pycan(path: Path):
    import can

    fmt = _log_format(path)
    if fmt in _TEXT_READERS:              # python-can's own reader on bounded lines
        encoding = locale.getpreferredencoding(False)      # what can.LogReader opens them with
        try:
            stream = (gzip.open(path, "rt", encoding=encoding) if path.suffix.lower() == ".gz"
                      else open(path, encoding=encoding))
        except OSError as exc:
            raise LogError(path, f"cannot open: {exc.strerror or exc}") from exc
        try:
            return getattr(can, _TEXT_READERS[fmt])(BoundedLines(stream))
        except Exception as exc:  # noqa: BLE001
            stream.close()
            raise LogError(path, _reason(exc, 0)) from exc
    if path.suffix.lower() == ".blf":
        from .blfcheck import check_blf

        try:
            check_blf(path)
        except (OSError, ValueError) as exc:
            raise LogError(path, str(exc)) from None
    try:
        return can.LogReader(str(path))
    except Exception as exc:  # noqa: BLE001
        raise LogError(path, f"cannot open: {type(exc).__name__}: {exc}") from exc


def _read_pycan(path: Path, size: int, warnings: list[str]) -> Iterator[FrameChunk]:
    """Convert python-can messages; corruption yields what was read, then LogError."""
    reader = _open_pycan(path)
    cols, longs, total = [[] for _ in range(6)], {}, 0
    ts_a, id_a, ext_a, dlc_a, data_a, kind_a = (c.append for c in cols)
    try:
        for m in reader:
            if not 0 <= m.arbitration_id <= 0x1FFFFFFF:
                raise ValueError(f"arbitration ID 0x{m.arbitration_id:X} beyond 29 bits")
            kind, payload = _message_kind(m), bytes(m.data or b"")
            if len(payload) > 8:
                longs[len(cols[0])] = payload
            ts_a(m.timestamp); id_a(m.arbitration_id); ext_a(m.is_extended_id); kind_a(kind)
            dlc_a(min(m.dlc if kind == KIND_REMOTE else len(payload), 255))
            data_a(payload.ljust(8, b"\0") if len(payload) <= 8 else bytes(8))
            total += 1
            if len(cols[0]) >= size:
                yield _chunk_from_lists(cols, longs, path)
                longs = {}
    except Exception as exc:  # noqa: BLE001
        if cols[0]:
            yield _chunk_from_lists(cols, longs, path)
        raise LogError(path, _reason(exc, total)) from exc
    finally:
        try:
            reader.stop()
        except Exception:  # noqa: BLE001
            pass
    if cols[0]:
        yield _chunk_from_lists(cols, longs, path)
    declared = getattr(reader, "file_size", None)
    if path.suffix.lower() == ".blf" and declared and declared > path.stat().st_size:
        warnings.append(f"{path}: truncated BLF: header says {declared} bytes, "
                        f"file has {path.stat().st_size}; frames after the cut are lost")


def _reason(exc: Exception, frames: int) -> str:
    if isinstance(exc, LineTooLong):
        return f"{exc}; {frames} frames read before it"
    return f"corrupt or unsupported content after frame {frames}: {type(exc).__name__}: {exc}"


def _chunk_from_lists(cols, longs, path) -> FrameChunk:
    data = np.frombuffer(b"".join(cols[4]), np.uint8)
    chunk = make_chunk(cols[:4] + [data, cols[5]], str(path), dict(longs))
    for c in cols:
        c.clear()
    return chunk


# ------------------------------------------------------------------------ public API
def _log_format(path: Path) -> str:
    """Lower-case format suffix of ``path`` (``.log`` for ``x.log.gz``); LogError if unknown."""
    suffixes = [s.lower() for s in path.suffixes]
    fmt = suffixes[-2] if len(suffixes) >= 2 and suffixes[-1] == ".gz" else path.suffix.lower()
    gz = path.suffix.lower() == ".gz"
    if fmt == ".mf4" and not gz and not _mf4_available():
        raise LogError(path, "reading .mf4 needs asammdf: pip install asammdf")
    if fmt not in (_GZIPPABLE if gz else _PYCAN + (".log", ".mf4")):
        raise LogError(path, "unsupported log format; supported: " + " ".join(supported_suffixes()))
    return fmt


def expand_sources(sources) -> list:
    """Paths, directories (their supported files, sorted), ``-`` and binary streams, in order.
    Raises LogError for a missing path, an unknown suffix or a directory without logs."""
    if isinstance(sources, (str, os.PathLike)) or hasattr(sources, "read"):
        sources = [sources]
    out = []
    for src in sources:
        if hasattr(src, "read") or src == "-":
            out.append(src)
            continue
        path = Path(src)
        if path.is_dir():
            found = []
            for p in sorted(path.iterdir()):
                try:
                    if p.is_file():
                        _log_format(p)
                        found.append(p)
                except LogError:
                    continue
            if not found:
                raise LogError(path, "directory holds no supported log file ("
                               + " ".join(supported_suffixes()) + ")")
            out.extend(found)
        elif not path.exists():
            raise LogError(path, "no such file or directory")
        else:
            _log_format(path)
            out.append(path)
    return out


class LogSource:
    """Iterator of :class:`FrameChunk` over several sources, with totals in ``counts``.

    ``LogSource(paths)`` validates every source at once (LogError); iteration reads them in
    order, one after the other, at most ``chunk_size`` frames per chunk (chunks never span
    two sources).  ``counts`` (:class:`FrameCounts`) and ``warnings`` (one-line strings,
    e.g. a truncated BLF) grow while iterating.  ``stdin`` replaces ``sys.stdin.buffer``
    for the ``-`` source.
    """

    def __init__(self, sources, chunk_size: int = 262144, stdin=None):
        if chunk_size < 1:
            raise ValueError("chunk_size must be >= 1")
        self.sources = expand_sources(sources)
        self.chunk_size = chunk_size
        self.counts = FrameCounts()
        self.warnings: list[str] = []
        self._stdin = stdin
        self._gen = None

    def __iter__(self) -> "LogSource":
        return self

    def __next__(self) -> FrameChunk:
        if self._gen is None:
            self._gen = self._generate()
        return next(self._gen)

    def _generate(self) -> Iterator[FrameChunk]:
        for src in self.sources:
            for chunk in _rechunk(self._pieces(src), self.chunk_size):
                self.counts.add(chunk.kind)
                yield chunk

    def _pieces(self, src) -> Iterator[FrameChunk]:
        if src == "-" or hasattr(src, "read"):
            stream = src if src != "-" else (self._stdin or sys.stdin.buffer)
            yield from read_candump(stream, self.counts, "<stdin>" if src == "-" else "<stream>")
            return
        if _log_format(src) != ".log":
            yield from _read_pycan(src, self.chunk_size, self.warnings)
            return
        gz = src.suffix.lower() == ".gz"
        try:
            with (gzip.open(src, "rb") if gz else open(src, "rb")) as stream:
                yield from read_candump(stream, self.counts, str(src))
        except (OSError, EOFError, gzip.BadGzipFile) as exc:
            raise LogError(src, f"{type(exc).__name__}: {exc}") from exc


def read_frames(sources, chunk_size: int = 262144, stdin=None) -> LogSource:
    """Chunks of frames from ``sources``; the returned iterator carries ``.counts``."""
    return LogSource(sources, chunk_size=chunk_size, stdin=stdin)


def iter_can_messages(sources, stdin=None) -> Iterator["can.Message"]:  # noqa: F821
    """``can.Message`` objects in log order (for replay).  Candump text goes through the
    fast parser (error frames classified as described above; no channel kept); other
    formats yield python-can's own messages.  Raises LogError like :class:`LogSource`."""
    import can
    for src in expand_sources(sources):
        if src != "-" and not hasattr(src, "read") and _log_format(src) != ".log":
            reader = _open_pycan(src)
            n = 0
            try:
                for n, m in enumerate(reader, 1):
                    yield m
            except Exception as exc:  # noqa: BLE001
                raise LogError(src, _reason(exc, n) if isinstance(exc, LineTooLong)
                               else f"{type(exc).__name__}: {exc}") from exc
            finally:
                reader.stop()
            continue
        for chunk in LogSource([src], chunk_size=65536, stdin=stdin):
            ts, ids, ext = chunk.timestamp.tolist(), chunk.arbitration_id.tolist(), chunk.is_extended.tolist()
            for i, (kind, dlc) in enumerate(zip(chunk.kind.tolist(), chunk.dlc.tolist())):
                yield can.Message(timestamp=ts[i], arbitration_id=ids[i], is_extended_id=ext[i],
                                  is_error_frame=kind == KIND_ERROR, is_remote_frame=kind == KIND_REMOTE,
                                  is_fd=kind == KIND_FD, dlc=dlc, data=chunk.payload(i),
                                  check=False)
