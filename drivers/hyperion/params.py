"""The ``hyperion`` source's configuration: the FBG settings plus the instrument's ports and rate."""
from __future__ import annotations

from typing import ClassVar

from pydantic import Field

from ..fbg.frames import HYPERION_COMMAND_PORT, HYPERION_PEAKS_PORT
from ..fbg.params import FbgParams


class HyperionParams(FbgParams):
    max_channel: ClassVar[int] = 64
    default_rate_hz: ClassVar[float] = 1000.0

    command_port: int = Field(HYPERION_COMMAND_PORT, ge=1, le=65535)
    stream_port: int = Field(HYPERION_PEAKS_PORT, ge=1, le=65535, description="peak stream port")
    scan_rate_hz: int | None = Field(None, ge=1, le=100000,
                                     description="#SetLaserScanSpeed at start-up (null: leave the "
                                                 "instrument's; 1000 Hz assumed for the max age)")
