"""The raw-input events of serial and interrogator sources (``gatewayd.raw.v1``): the plugin-side
half of ``run --record FILE.mcap`` and ``replay`` (gatewayd/mcaplog.py has the file format).

A driver that records its raw input calls ``self.raw_tap(event, t, payload)`` (None when not
recording) for every read; replay hands each record back through its
``replay_raw(event, t, payload)``. One event byte, then its payload (table: gatewayd/mcaplog.py):
RX (bytes received), OPEN (JSON of what a link's set-up established), END (JSON
``{"error", "timeout", "was_up"}``), REPLY (one Modbus exchange: ``reply_payload``).
"""
from __future__ import annotations

import struct
from typing import Any

#: raw events (the first byte of a ``gatewayd.raw.v1`` message)
RX, OPEN, END, REPLY = 0, 1, 2, 3
EVENTS = {RX: "rx", OPEN: "open", END: "end", REPLY: "reply"}
RAW_ENCODING = "gatewayd.raw.v1"

_REPLY_HEAD = struct.Struct("<IB")


def reply_payload(discarded: int, request: bytes, reply: bytes) -> bytes:
    """The payload of a REPLY event (one Modbus exchange)."""
    return _REPLY_HEAD.pack(int(discarded), len(request)) + bytes(request) + bytes(reply)


def split_reply(payload: bytes) -> tuple[int, bytes, bytes]:
    """(discarded, request, reply) of a REPLY event's payload."""
    discarded, n = _REPLY_HEAD.unpack_from(payload)
    head = _REPLY_HEAD.size
    return discarded, bytes(payload[head:head + n]), bytes(payload[head + n:])


def json_payload(obj: Any) -> bytes:
    from .codec import encode_json
    return encode_json(obj)
