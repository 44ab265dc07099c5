"""The ECU's store of what it learned: an SQLite database (ecu.store.db) with the append-only
start history, the learned set as a view, a persistent start id and an exclusive lock; a JSON
store of earlier versions (ecu.store.jsonv1) is imported.  ``python -m ecu.store dump|export``
shows what is inside."""
from __future__ import annotations

from .base import StoreCorrupt, StoreError, StoreLocked
from .db import SCHEMA_VERSION, STATUSES, Store, read_store
from .jsonv1 import MAX_STORE_BYTES

__all__ = ["Store", "StoreError", "StoreCorrupt", "StoreLocked", "read_store", "SCHEMA_VERSION", "STATUSES",
           "MAX_STORE_BYTES"]
