"""Structural check of a Vector BLF file before python-can reads it.

python-can's BLFReader loops forever on an object whose size is smaller than its header (a
200-byte corrupt file hangs it) and inflates a LOG_CONTAINER in one zlib call whatever its
declared size (a 0.5 MB file can take 1 GB).  This walks the file's objects — inflating one
container at a time, with a bound — and raises ValueError with the offset of the first object
python-can could not survive.  Reads the file once; memory bounded by MAX_CONTAINER_BYTES.
"""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

OBJ_HEADER = struct.Struct("<4sHHLL")          # signature, header size, version, object size, type
CONTAINER = struct.Struct("<H6xL4x")           # compression method, uncompressed size
LOG_CONTAINER = 10
MAX_CONTAINER_BYTES = 16 << 20                  # writers use 128 KiB containers


def check_blf(path: Path) -> None:
    with open(path, "rb") as fh:
        head = fh.read(8)
        if len(head) < 8 or head[:4] != b"LOGG":
            raise ValueError("not a BLF file (no LOGG signature)")
        header_size = struct.unpack_from("<L", head, 4)[0]
        fh.seek(header_size)
        pos, tail = header_size, b""
        while True:
            raw = fh.read(OBJ_HEADER.size)
            if len(raw) < OBJ_HEADER.size:
                return
            sig, _, _, size, kind = OBJ_HEADER.unpack(raw)
            if sig != b"LOBJ":
                return                       # python-can stops (or resynchronises) here itself
            if size < OBJ_HEADER.size:
                raise ValueError(f"corrupt BLF: object of size {size} at offset {pos}")
            body = fh.read(size - OBJ_HEADER.size)
            if kind == LOG_CONTAINER and len(body) >= CONTAINER.size:
                method, inflated = CONTAINER.unpack_from(body)
                if inflated > MAX_CONTAINER_BYTES:
                    raise ValueError(f"corrupt BLF: container at offset {pos} declares {inflated} bytes "
                                     f"(limit {MAX_CONTAINER_BYTES})")
                data = body[CONTAINER.size:]
                if method == 2:
                    try:
                        data = zlib.decompressobj().decompress(data, inflated + 1)
                    except zlib.error as exc:
                        raise ValueError(f"corrupt BLF: container at offset {pos}: {exc}") from None
                tail = _inner_objects(tail + data, pos)
            pos += size + size % 4
            fh.seek(pos)


def _inner_objects(data: bytes, container_pos: int) -> bytes:
    """Check the objects inside container data; returns the incomplete tail (spans containers)."""
    p = 0
    while p + OBJ_HEADER.size <= len(data):
        sig, _, _, size, _ = OBJ_HEADER.unpack_from(data, p)
        if sig != b"LOBJ":
            return b""
        if size < OBJ_HEADER.size:
            raise ValueError(f"corrupt BLF: object of size {size} in the container at offset {container_pos}")
        if p + size > len(data):
            return data[p:]
        p += size + size % 4
    return data[p:]
