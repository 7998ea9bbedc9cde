"""Modbus RTU framing of the ``serial_pressure`` driver: pure functions of bytes, shared by the
driver (master) and its emulator (slave).

Frames (Modbus over serial line V1.02, RTU mode; every 16-bit field big-endian except the CRC):

read request, function 0x03 (holding registers) or 0x04 (input registers), 8 bytes::

    [address] [function] [start hi] [start lo] [count hi] [count lo] [crc lo] [crc hi]

normal response, 5 + 2·count bytes::

    [address] [function] [byte count = 2·count] [reg0 hi] [reg0 lo] … [crc lo] [crc hi]

exception response, 5 bytes::

    [address] [function | 0x80] [exception code] [crc lo] [crc hi]

CRC-16/MODBUS: polynomial 0xA001 (reflected 0x8005), initial value 0xFFFF, no final XOR, over
every byte before the CRC, sent low byte first (check value of ``b"123456789"`` is 0x4B37).

Register values: ``uint16``/``int16`` one register; ``uint32``/``int32``/``float32`` (IEEE 754)
two registers, high word first (``word_order: big``, "ABCD", e.g. KELLER Series 30) or low word
first (``little``, "CDAB").

The scanners never raise: any byte string yields a result that says where a valid frame lies,
whether more bytes could still complete one, and how many bytes are garbage.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Sequence

FC_READ_HOLDING = 0x03
FC_READ_INPUT = 0x04
READ_FUNCTIONS = (FC_READ_HOLDING, FC_READ_INPUT)
MAX_READ_COUNT = 125                    # registers per read (Modbus application protocol §6.3)
REQUEST_LENGTH = 8
EXCEPTION_LENGTH = 5

EXCEPTION_NAMES = {
    0x01: "illegal function",
    0x02: "illegal data address",
    0x03: "illegal data value",
    0x04: "slave device failure",
    0x05: "acknowledge",
    0x06: "slave device busy",
    0x08: "memory parity error",
    0x0A: "gateway path unavailable",
    0x0B: "gateway target device failed to respond",
}

#: format → number of registers
FORMATS = {"uint16": 1, "int16": 1, "uint32": 2, "int32": 2, "float32": 2}


def _crc_table() -> tuple[int, ...]:
    out = []
    for b in range(256):
        c = b
        for _ in range(8):
            c = (c >> 1) ^ 0xA001 if c & 1 else c >> 1
        out.append(c)
    return tuple(out)


_CRC = _crc_table()


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/MODBUS; ``crc16(b"123456789") == 0x4B37``."""
    crc = 0xFFFF
    t = _CRC
    for b in data:
        crc = (crc >> 8) ^ t[(crc ^ b) & 0xFF]
    return crc


def with_crc(pdu: bytes) -> bytes:
    c = crc16(pdu)
    return pdu + bytes((c & 0xFF, c >> 8))


def crc_ok(frame: bytes | bytearray | memoryview) -> bool:
    if len(frame) < 4:
        return False
    c = crc16(frame[:-2])
    return frame[-2] == (c & 0xFF) and frame[-1] == (c >> 8)


# -- encoding ---------------------------------------------------------------------------------
def encode_read_request(address: int, function: int, start: int, count: int) -> bytes:
    if not 1 <= address <= 247:
        raise ValueError(f"slave address {address} outside 1..247")
    if function not in READ_FUNCTIONS:
        raise ValueError(f"function 0x{function:02X} is not a register read (0x03/0x04)")
    if not 1 <= count <= MAX_READ_COUNT or not 0 <= start <= 0xFFFF or start + count > 0x10000:
        raise ValueError(f"cannot read {count} registers from {start}")
    return with_crc(struct.pack(">BBHH", address, function, start, count))


def encode_read_response(address: int, function: int, registers: Sequence[int]) -> bytes:
    regs = [int(r) & 0xFFFF for r in registers]
    return with_crc(struct.pack(f">BBB{len(regs)}H", address, function, 2 * len(regs), *regs))


def encode_exception(address: int, function: int, code: int) -> bytes:
    return with_crc(bytes((address, (function | 0x80) & 0xFF, code & 0xFF)))


def response_length(count: int) -> int:
    return 5 + 2 * count


# -- register values --------------------------------------------------------------------------
def decode_value(regs: Sequence[int], fmt: str, word_order: str = "big") -> float:
    """The number in ``regs`` (``FORMATS[fmt]`` registers)."""
    if fmt == "uint16":
        return float(regs[0] & 0xFFFF)
    if fmt == "int16":
        v = regs[0] & 0xFFFF
        return float(v - 0x10000 if v & 0x8000 else v)
    hi, lo = (regs[0], regs[1]) if word_order == "big" else (regs[1], regs[0])
    b = struct.pack(">HH", hi & 0xFFFF, lo & 0xFFFF)
    if fmt == "float32":
        return struct.unpack(">f", b)[0]
    if fmt == "uint32":
        return float(struct.unpack(">I", b)[0])
    if fmt == "int32":
        return float(struct.unpack(">i", b)[0])
    raise ValueError(f"unknown register format {fmt!r}")


def encode_value(value: float, fmt: str, word_order: str = "big") -> list[int]:
    """Registers carrying ``value`` (integers rounded and saturated; NaN → 0, or NaN for float32)."""
    n = FORMATS[fmt]
    if fmt == "float32":
        b = struct.pack(">f", value if math.isfinite(value) or math.isnan(value)
                        else math.copysign(3.4028234663852886e38, value))
    else:
        lo, hi = {"uint16": (0, 0xFFFF), "int16": (-0x8000, 0x7FFF), "uint32": (0, 0xFFFFFFFF),
                  "int32": (-0x80000000, 0x7FFFFFFF)}[fmt]
        v = 0 if math.isnan(value) else int(round(min(max(value, lo), hi)))
        b = v.to_bytes(2 * n, "big", signed=fmt.startswith("int"))
    words = list(struct.unpack(f">{n}H", b))
    if n == 2 and word_order != "big":
        words.reverse()
    return words


# -- scanning ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scan:
    """Result of scanning a receive buffer.

    ``kind``: ``data`` / ``exception`` (a CRC-valid frame at ``buf[start:end]``, the earliest
    one; ``value`` the register tuple or the exception code); otherwise the earliest place where
    a frame could start decides: ``bad_crc`` (complete frame-shaped bytes at ``buf[start:end]``
    that fail the CRC; a later frame might still follow), ``incomplete`` (a frame may still
    complete from ``start`` on), ``none`` (no frame can start anywhere in the buffer).
    ``start`` bytes before the frame (or all bytes for ``none``) are garbage.
    """

    kind: str
    start: int
    end: int
    value: tuple[int, ...] | int | None = None


def scan_response(buf: bytes | bytearray, address: int, function: int, count: int) -> Scan:
    """Find the response to a read of ``count`` registers from slave ``address``."""
    n = len(buf)
    need = response_length(count)
    first_incomplete = -1
    first_bad: tuple[int, int] | None = None
    efn = (function | 0x80) & 0xFF
    for i in range(n):
        if buf[i] != address:
            continue
        if i + 1 >= n:
            if first_incomplete < 0:
                first_incomplete = i
            continue
        fc = buf[i + 1]
        if fc == function:
            if i + 2 < n and buf[i + 2] != 2 * count:
                continue
            if n - i < need:
                if first_incomplete < 0:
                    first_incomplete = i
                continue
            frame = buf[i:i + need]
            if crc_ok(frame):
                regs = struct.unpack(f">{count}H", bytes(frame[3:3 + 2 * count]))
                return Scan("data", i, i + need, regs)
            if first_bad is None:
                first_bad = (i, i + need)
        elif fc == efn:
            if n - i < EXCEPTION_LENGTH:
                if first_incomplete < 0:
                    first_incomplete = i
                continue
            frame = buf[i:i + EXCEPTION_LENGTH]
            if crc_ok(frame):
                return Scan("exception", i, i + EXCEPTION_LENGTH, frame[2])
            if first_bad is None:
                first_bad = (i, i + EXCEPTION_LENGTH)
    if first_incomplete >= 0 and (first_bad is None or first_incomplete < first_bad[0]):
        return Scan("incomplete", first_incomplete, n)
    if first_bad is not None:               # the earliest candidate is complete and bad
        return Scan("bad_crc", first_bad[0], first_bad[1])
    return Scan("none", n, n)


@dataclass(frozen=True)
class Request:
    address: int
    function: int
    start: int
    count: int


def scan_request(buf: bytes | bytearray) -> tuple[Request | None, int, int]:
    """The first CRC-valid read request (0x03/0x04) in ``buf`` (slave side).

    Returns ``(request, garbage, consumed)``: ``consumed`` bytes may be dropped from the buffer,
    ``garbage`` of them were not part of a request. ``request`` is None when no complete request
    is in the buffer (the last up to 7 bytes are kept as a possible partial request).
    """
    n = len(buf)
    i = 0
    while i + REQUEST_LENGTH <= n:
        a, fc = buf[i], buf[i + 1]
        if 1 <= a <= 247 and fc in READ_FUNCTIONS and crc_ok(buf[i:i + REQUEST_LENGTH]):
            start, count = struct.unpack(">HH", bytes(buf[i + 2:i + 6]))
            return Request(a, fc, start, count), i, i + REQUEST_LENGTH
        i += 1
    keep_from = max(i, n - (REQUEST_LENGTH - 1))
    return None, keep_from, keep_from
