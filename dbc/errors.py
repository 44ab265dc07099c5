"""The one usage-error type of the command-line tools (``python -m plant``, ``tools.decode``,
``tools.analyze``, ``tools.inject``): bad command-line input or a bad input file other than a log,
reported as one ``error:`` line with exit status 2.

It lives in dbc because dbc is the one package that both plant and tools may import (plant
imports dbc only; ecu never imports tools or plant)."""
from __future__ import annotations

__all__ = ["UsageError"]


class UsageError(Exception):
    """Bad command-line input: reported as one `error:` line, exit 2."""
