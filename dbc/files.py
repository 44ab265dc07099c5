"""Bounded reading of the small input files (parameter files, the ECU's store): only a regular
file is read, and never more than its limit plus one byte.  A size check alone is not enough:
``/dev/zero`` and ``/proc`` files report 0 bytes and never end, and opening a FIFO for reading
waits for a writer (an ECU or plant that hangs at start).

It lives in dbc because dbc is the one package that plant, ecu and tools may all import."""
from __future__ import annotations

import os
import stat

__all__ = ["FileTooLarge", "NotARegularFile", "NotPrivate", "read_file_bytes", "read_text_file"]


class NotARegularFile(OSError):
    """A FIFO, a device, a socket or a directory where a file was expected."""


class FileTooLarge(OSError):
    """More bytes than the reader's limit."""


class NotPrivate(OSError):
    """A secret (a key file) that its group or others may read."""


def read_text_file(path, limit: int) -> str:
    """The UTF-8 text of the regular file at `path`, of at most `limit` bytes.

    Raises FileNotFoundError / PermissionError (and other OSErrors) as open() does,
    NotARegularFile, FileTooLarge (at most limit + 1 bytes are read, whatever stat says) or
    UnicodeDecodeError; each OSError's strerror says what was wrong."""
    return read_file_bytes(path, limit).decode("utf-8")


def read_file_bytes(path, limit: int, private: bool = False) -> bytes:
    """The bytes of the regular file at `path`, of at most `limit` bytes (read_text_file's
    rules).  `private`: refuse, with NotPrivate, a file that its group or others may read or
    write (a key file), checked on the opened file, not on the path."""
    # O_NONBLOCK: a FIFO's open returns at once instead of waiting for a writer; it is then
    # refused by the fstat below, so nothing is ever read in non-blocking mode
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = ("a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode)
                    else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode) else "not a regular file")
            raise NotARegularFile(0, f"{kind}, not a regular file", str(path))
        if private and mode & 0o077:
            raise NotPrivate(0, f"mode {stat.S_IMODE(mode):04o}: group or others may read it "
                                f"(chmod 600 it)", str(path))
        os.set_blocking(fd, True)
        chunks, size = [], 0
        while size <= limit:
            chunk = os.read(fd, min(1 << 16, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > limit:
            raise FileTooLarge(0, f"larger than {limit} bytes", str(path))
    finally:
        os.close(fd)
    return b"".join(chunks)
