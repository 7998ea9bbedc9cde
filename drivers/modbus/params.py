"""The ``serial_pressure`` (Modbus RTU) source's configuration: the serial line and its channels.

Validated with the rest of the config (pydantic), with ``LocatedError`` paths for FILE:LINE.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from gatewayd.errors import LocatedError

from . import frames as mb
from ..sensor_units import pressure_factor


class ChannelParams(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    name: str = Field(min_length=1, description="chamber name (pressures stream)")
    address: int = Field(1, ge=1, le=247, description="Modbus slave address")
    reg: int = Field(alias="register", ge=0, le=0xFFFF,
                     description="first register (0-based, as on the wire)")
    function: Literal[3, 4] = Field(3, description="0x03 holding / 0x04 input registers")
    format: Literal["float32", "int32", "uint32", "int16", "uint16"] = "float32"
    word_order: Literal["big", "little"] = Field("big", description="32-bit values: high word first (big)")
    unit: str = Field("bar", description="unit of value · scale + offset")
    scale: float = 1.0
    offset: float = 0.0

    @property
    def count(self) -> int:
        return mb.FORMATS[self.format]


class SerialPressureParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    port: str = Field(description="serial device path (or pty path, or pyserial URL)")
    baudrate: int = Field(9600, gt=0, le=4_000_000)
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    channels: list[ChannelParams] = Field(min_length=1)
    rate_hz: float = Field(20.0, gt=0, le=1000, description="poll rounds per second")
    timeout_ms: float = Field(100.0, gt=0, le=10000, description="response timeout per request")
    max_age_ms: float | None = Field(None, gt=0, description="default 3 poll periods + timeout_ms")
    max_register_gap: int = Field(0, ge=0, le=120, description="unused registers one request may span")
    cycle: bool = Field(False, description="a complete poll round is a cycle input")

    @property
    def char_bits(self) -> int:
        return 1 + 8 + (0 if self.parity == "N" else 1) + self.stopbits

    @property
    def silence_s(self) -> float:
        """RTU inter-frame silence t3.5 (fixed 1.75 ms above 19200 baud)."""
        return 1.75e-3 if self.baudrate > 19200 else 3.5 * self.char_bits / self.baudrate

    def plan(self) -> list["ReadBlock"]:
        return plan_reads(self.channels, self.max_register_gap)

    def round_time_s(self) -> float:
        """Estimated duration of one poll round on the wire: requests, responses and one
        inter-frame silence per request (the slaves' reply latency is not included)."""
        return sum((mb.REQUEST_LENGTH + mb.response_length(b.count)) * self.char_bits / self.baudrate
                   + self.silence_s for b in self.plan())

    @model_validator(mode="after")
    def _check(self) -> "SerialPressureParams":
        seen: dict[str, int] = {}
        regs: dict[tuple[int, int, int], int] = {}
        for i, ch in enumerate(self.channels):
            if ch.name in seen:
                raise LocatedError(("channels", i, "name"), f"channel name {ch.name!r} used twice")
            seen[ch.name] = i
            if ch.reg + ch.count > 0x10000:
                raise LocatedError(("channels", i, "register"), "register range ends past 0xFFFF")
            for r in range(ch.reg, ch.reg + ch.count):
                k = (ch.address, ch.function, r)
                if k in regs:
                    raise LocatedError(("channels", i, "register"),
                                       f"register {r} of slave {ch.address} is already read by "
                                       f"channel {self.channels[regs[k]].name!r}")
                regs[k] = i
            try:
                pressure_factor(ch.unit)
            except ValueError as e:
                raise LocatedError(("channels", i, "unit"), str(e)) from None
        t = self.round_time_s()
        if t > 1.0 / self.rate_hz:
            raise LocatedError(("rate_hz",), f"a poll round takes ≈ {t * 1e3:.1f} ms at {self.baudrate} "
                                             f"baud: at most {1.0 / t:.1f} Hz")
        return self


@dataclass
class ReadBlock:
    """One read request: registers ``start … start + count − 1`` of one slave and function."""

    address: int
    function: int
    start: int
    count: int
    channels: list[tuple[int, int]] = field(default_factory=list)   # (channel index, register offset)

    def request(self) -> bytes:
        return mb.encode_read_request(self.address, self.function, self.start, self.count)


def plan_reads(channels: list[ChannelParams], max_gap: int = 0) -> list[ReadBlock]:
    """Group channels into read requests: per slave and function, runs of registers no further
    than ``max_gap`` apart and at most 125 registers long; in slave-address order."""
    by_key: dict[tuple[int, int], list[int]] = {}
    for i, ch in enumerate(channels):
        by_key.setdefault((ch.address, ch.function), []).append(i)
    blocks: list[ReadBlock] = []
    for (addr, fc), idx in sorted(by_key.items()):
        idx.sort(key=lambda i: channels[i].reg)
        cur: ReadBlock | None = None
        for i in idx:
            ch = channels[i]
            end = ch.reg + ch.count
            if cur is not None and ch.reg - (cur.start + cur.count) <= max_gap \
                    and end - cur.start <= mb.MAX_READ_COUNT:
                cur.count = max(cur.count, end - cur.start)
            else:
                cur = ReadBlock(addr, fc, ch.reg, ch.count)
                blocks.append(cur)
            cur.channels.append((i, ch.reg - cur.start))
    return blocks
