"""The JSON store of earlier versions (version 1: {"version": 1, "learned": {…} | null,
"history": [{…}, …]}), read only to import it into the SQLite store (ecu.store.db).

Read through dbc.files.read_text_file (a regular file only, never past MAX_STORE_BYTES + 1
bytes), parsed with `json` only (no pickle/eval), the learned set checked as the SQLite
store's own (ecu.store.base.check_learned)."""
from __future__ import annotations

import json

from dbc.files import FileTooLarge, NotARegularFile, read_text_file

from .base import StoreError, check_learned

VERSION = 1
MAX_STORE_BYTES = 4 << 20


def read_json_store(path) -> tuple[dict | None, list[dict]]:
    """(learned set or None, history entries) of the version-1 JSON store at `path`; StoreError
    (naming the file) when it is none."""
    try:
        text = read_text_file(path, MAX_STORE_BYTES)
    except (NotARegularFile, FileTooLarge) as exc:
        raise StoreError(f"{path}: {exc.strerror}, not loaded") from None
    except OSError as exc:
        raise StoreError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise StoreError(f"{path}: corrupt store ({exc.__class__.__name__}: {exc})") from None
    try:
        data = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise StoreError(f"{path}: corrupt store ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(data, dict) or type(data.get("version")) is not int or data["version"] != VERSION:
        raise StoreError(f"{path}: neither an SQLite ECU store nor a version-{VERSION} JSON store")
    learned, history = data.get("learned"), data.get("history", [])
    if learned is not None:
        learned = check_learned(path, learned)
    if not isinstance(history, list) or not all(isinstance(h, dict) for h in history):
        raise StoreError(f"{path}: 'history' must be a list of objects")
    return learned, history
