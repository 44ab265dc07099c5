"""Bounded lines for python-can's text log readers (``.asc``, ``.csv``, ``.trc``).

python-can's readers iterate ``for line in file``: a file without a newline is then read as one
string, decoded, copied and split (a 2 GB sparse ``.asc``/``.csv`` peaked at 4.1 GiB, a ``.trc``
above 6 GiB).  :class:`BoundedLines` is the file object they get instead: it hands out the lines
of a text stream through ``readline(limit + 1)``, so no line costs more than
:data:`tools.logio.base.MAX_TEXT_LINE` characters of memory, and a longer one raises
:class:`LineTooLong` (the reader's caller keeps the frames read before it).
"""
from __future__ import annotations

from .base import MAX_TEXT_LINE


class LineTooLong(ValueError):
    """A text log line above the limit: ``line`` is its 1-based number."""

    def __init__(self, line: int, limit: int):
        self.line, self.limit = line, limit
        super().__init__(f"line {line} is longer than {limit} characters (not a text log?)")


class BoundedLines:
    """A read-only text file for ``for line in f``: at most ``limit`` characters per line
    (the newline aside), else LineTooLong.  ``close()`` closes the stream it wraps."""

    def __init__(self, stream, limit: int = MAX_TEXT_LINE):
        self.stream, self.limit, self.lines = stream, limit, 0

    def __iter__(self) -> "BoundedLines":
        return self

    def __next__(self) -> str:
        line = self.stream.readline(self.limit + 1)
        if not line:
            raise StopIteration
        self.lines += 1
        if len(line) > self.limit and not line.endswith("\n"):
            raise LineTooLong(self.lines, self.limit)
        return line

    @property
    def closed(self) -> bool:
        return self.stream.closed

    def close(self) -> None:
        self.stream.close()
