"""The ``sm130`` source's configuration: the FBG settings plus the instrument's port and polling."""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from ..fbg.frames import SM130_CHANNELS, SM130_PORT
from ..fbg.params import FbgParams


class Sm130Params(FbgParams):
    max_channel: ClassVar[int] = SM130_CHANNELS
    default_rate_hz: ClassVar[float] = 100.0

    port: int = Field(SM130_PORT, ge=1, le=65535)
    scan_rate_hz: float = Field(100.0, gt=0, le=10000, description="#GET_DATA polling rate")
    data_command: Literal["#GET_DATA", "#GET_UNBUFFERED_DATA"] = Field(
        "#GET_DATA", description="buffered (every scan) or unbuffered (latest scan) data")
