"""Wire format of the example load cell: one 6-byte frame per sample on COB-ID 0x1A0 + node.

    bytes 0–3  force, i32 little-endian, in counts (``counts_per_newton`` per N)
    byte  4    rolling counter 0–255 (+1 per sample)
    byte  5    status: 0 ok, otherwise a sensor fault code

Pure functions shared by the driver and anything that makes frames (a test, an emulator).
"""
from __future__ import annotations

import struct

BASE_ID = 0x1A0
_FRAME = struct.Struct("<iBB")
SIZE = _FRAME.size


def cob_id(node_id: int) -> int:
    return BASE_ID + node_id


def encode(counts: int, counter: int, status: int = 0) -> bytes:
    return _FRAME.pack(counts, counter & 0xFF, status)


def decode(data: bytes) -> tuple[int, int, int] | None:
    """(counts, counter, status), or None when the frame is not one of ours (wrong length)."""
    if len(data) != SIZE:
        return None
    return _FRAME.unpack(data)
