"""Learned-parameter store: the model in use and a per-start history, in one JSON file.

Written atomically: a temporary file in the same directory (mode 0600), flushed and fsynced,
then `os.replace`d over the store and the directory fsynced — a reader (or the ECU after a
SIGKILL mid-write) sees the old file or the new one, never a half-written one.  Loaded with
`json` only (no pickle/eval), size-limited, learned values checked against the learner's own
plausibility bounds; a corrupt store is reported and the ECU falls back to its nominal
parameters.  A writer killed mid-write leaves only its temporary file, which the next `load()`
removes (the store has one writer: the ECU that owns it).
"""
from __future__ import annotations

import json
import math
import os
import tempfile
import time
from pathlib import Path

from dbc.files import FileTooLarge, NotARegularFile, read_text_file

from .learning import LearningBounds
from .model import DrivetrainModel, ModelError

VERSION = 1
MAX_STORE_BYTES = 4 << 20
MAX_HISTORY = 1000


class StoreError(ValueError):
    """The store file is unreadable or corrupt (message names the file)."""


def _finite(value):
    return value if isinstance(value, (int, float)) and math.isfinite(value) else None


class Store:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.history: list[dict] = []
        self.learned: dict | None = None

    def _remove_stale_temporaries(self) -> None:
        directory = self.path.parent if str(self.path.parent) else Path(".")
        try:
            for tmp in directory.glob(f".{self.path.name}.*.tmp"):
                tmp.unlink(missing_ok=True)
        except OSError:
            pass

    def load(self) -> dict | None:
        """Read the store; returns the learned parameter dict (or None if the file is absent)."""
        self._remove_stale_temporaries()
        try:
            text = read_text_file(self.path, MAX_STORE_BYTES)
        except FileNotFoundError:
            return None
        except (NotARegularFile, FileTooLarge) as exc:
            raise StoreError(f"{self.path}: {exc.strerror}, not loaded") from None
        except OSError as exc:
            raise StoreError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        except UnicodeDecodeError as exc:
            raise StoreError(f"{self.path}: corrupt store ({exc.__class__.__name__}: {exc})") from None
        try:
            data = json.loads(text)
        except (UnicodeDecodeError, ValueError, RecursionError) as exc:
            raise StoreError(f"{self.path}: corrupt store ({exc.__class__.__name__}: {exc})") from None
        if not isinstance(data, dict) or type(data.get("version")) is not int or data["version"] != VERSION:
            raise StoreError(f"{self.path}: not a version-{VERSION} ECU store")
        learned, history = data.get("learned"), data.get("history", [])
        if learned is not None:
            if not isinstance(learned, dict) or set(learned) != set(DrivetrainModel.LEARNED):
                raise StoreError(f"{self.path}: 'learned' must hold exactly {', '.join(DrivetrainModel.LEARNED)}")
            for name, value in learned.items():
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise StoreError(f"{self.path}: learned {name} must be a number, got {value!r:.40}")
            try:
                DrivetrainModel().with_learned(**learned)
            except (ModelError, TypeError, ValueError, OverflowError) as exc:
                raise StoreError(f"{self.path}: invalid learned parameters: {exc}") from None
            bounds = LearningBounds()
            for name, value in learned.items():
                lo, hi = getattr(bounds, name)
                if not lo <= value <= hi:     # what the learner itself would never accept
                    raise StoreError(f"{self.path}: implausible learned {name} = {value!r} "
                                     f"(plausible: {lo:g} … {hi:g})")
        if not isinstance(history, list) or not all(isinstance(h, dict) for h in history):
            raise StoreError(f"{self.path}: 'history' must be a list of objects")
        self.learned, self.history = learned, history[-MAX_HISTORY:]
        return learned

    def apply(self, model: DrivetrainModel) -> DrivetrainModel:
        return model.with_learned(**self.learned) if self.learned else model

    def record(self, report: dict, learned: dict | None) -> None:
        """Append one start to the history (and the new learned set) and write atomically."""
        entry = {"time": time.time(), **{k: report.get(k) for k in (
            "start_id", "t_start", "t_end", "resonance_frequency_hz", "resonance_amplitude_nm",
            "band_hz", "natural_frequency_hz", "damping_ratio", "keq", "gear_ratio", "inertia_isg",
            "inertia_ice", "std_errors", "params_accepted", "reasons")}}
        self.history = (self.history + [entry])[-MAX_HISTORY:]
        if learned is not None:
            self.learned = {k: float(v) for k, v in learned.items()}
        self.write()

    def write(self) -> None:
        data = {"version": VERSION, "learned": self.learned, "history": self.history}
        text = json.dumps(data, indent=1, allow_nan=False, default=_finite)
        directory = self.path.parent if str(self.path.parent) else Path(".")
        directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=directory)
        try:
            os.fchmod(fd, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
        dir_fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
