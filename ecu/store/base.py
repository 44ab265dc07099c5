"""What the store's modules share: its errors, the check of a learned set, and the file
operations that never overwrite (moving a file aside, a UTC stamp for the new name)."""
from __future__ import annotations

import math
import os
import stat
import time
from pathlib import Path

from ..learning import LearningBounds
from ..model import DrivetrainModel, ModelError

LEARNED = DrivetrainModel.LEARNED


class StoreError(ValueError):
    """The store cannot be used (the message names the file and says why, on one line)."""


class StoreCorrupt(StoreError):
    """The file at the store's path is not a readable ECU store.  The ECU moved it aside
    (`moved_to`, never overwritten); a fresh store can be opened at the path."""

    def __init__(self, message: str, moved_to: Path | None = None):
        super().__init__(message)
        self.moved_to = moved_to


class StoreLocked(StoreError):
    """Another ECU (process or Store object) holds the store's lock."""


def finite(value):
    """A finite int/float as a float, anything else None (what the store keeps of a number)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        value = float(value)
    except OverflowError:
        return None
    return value if math.isfinite(value) else None


def clean(value, depth: int = 0):
    """A JSON-able copy of `value` with non-finite numbers as None (JSON has no NaN)."""
    if depth > 20:
        return None
    if isinstance(value, dict):
        return {str(k): clean(v, depth + 1) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean(v, depth + 1) for v in value]
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    return value if value is None or isinstance(value, (str, int, bool)) else str(value)


def check_learned(path, learned) -> dict:
    """The learned set as floats, or StoreError: exactly LEARNED, numbers the model takes and
    the learner itself would accept (its plausibility bounds)."""
    if not isinstance(learned, dict) or set(learned) != set(LEARNED):
        raise StoreError(f"{path}: 'learned' must hold exactly {', '.join(LEARNED)}")
    for name, value in learned.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise StoreError(f"{path}: learned {name} must be a number, got {value!r:.40}")
    try:
        DrivetrainModel().with_learned(**learned)
    except (ModelError, TypeError, ValueError, OverflowError) as exc:
        raise StoreError(f"{path}: invalid learned parameters: {exc}") from None
    bounds = LearningBounds()
    for name, value in learned.items():
        lo, hi = getattr(bounds, name)
        if not lo <= value <= hi:
            raise StoreError(f"{path}: implausible learned {name} = {value!r} (plausible: {lo:g} … {hi:g})")
    return {k: float(learned[k]) for k in LEARNED}


def file_kind(mode: int) -> str:
    return ("a symbolic link" if stat.S_ISLNK(mode) else "a directory" if stat.S_ISDIR(mode)
            else "a FIFO" if stat.S_ISFIFO(mode) else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
            else "a socket" if stat.S_ISSOCK(mode) else "a regular file" if stat.S_ISREG(mode)
            else "not a regular file")


def utc_stamp() -> str:
    """The UTC time for a file name: 20261219T190543Z."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())


def fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def keep_as(path: Path, label: str, move: bool) -> Path:
    """Give the file at `path` the new name `<path>.<label>-<UTC time>` (`-2`, `-3` … if taken):
    moved (`move`) or kept there too (a hard link; a copy where links are not supported).
    Never replaces an existing file; returns the new name."""
    stamp = utc_stamp()
    for n in range(1, 1000):
        target = path.with_name(f"{path.name}.{label}-{stamp}" + (f"-{n}" if n > 1 else ""))
        try:
            os.link(path, target, follow_symlinks=False)
        except FileExistsError:
            continue
        except OSError:             # no hard links here: an exclusive copy, then the rename
            if target.exists() or target.is_symlink():
                continue
            if move:
                os.rename(path, target)     # checked free just above; one writer (the lock)
            else:
                with open(path, "rb") as src, open(target, "xb") as dst:
                    while chunk := src.read(1 << 20):
                        dst.write(chunk)
                    dst.flush()
                    os.fsync(dst.fileno())
            fsync_dir(path.parent)
            return target
        if move:
            os.unlink(path)
        fsync_dir(path.parent)
        return target
    raise StoreError(f"{path}: no free name to keep it as {path.name}.{label}-{stamp}")
