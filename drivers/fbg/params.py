"""What the FBG interrogator sources share in their configuration: gratings, reconnect backoff.

Validated with the rest of the config (pydantic), with ``LocatedError`` paths for FILE:LINE.
"""
from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from gatewayd.errors import LocatedError



class GratingParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, description="grating (signal) name, e.g. f1_g3")
    channel: int = Field(ge=1, le=64, description="interrogator channel, 1-based")
    nominal_nm: float = Field(gt=0, description="nominal (unstrained) Bragg wavelength, nm")


class BackoffParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    min: float = Field(100.0, gt=0, description="first retry delay, ms")
    max: float = Field(5000.0, gt=0, description="longest retry delay, ms (doubling from min)")

    @model_validator(mode="after")
    def _order(self) -> "BackoffParams":
        if self.max < self.min:
            raise LocatedError(("max",), f"max ({self.max:g} ms) is shorter than min ({self.min:g} ms)")
        return self


class FbgParams(BaseModel):
    """Keys shared by every FBG interrogator source."""

    model_config = ConfigDict(extra="forbid")
    #: highest channel number the device type has
    max_channel: ClassVar[int] = 64
    #: scan rate assumed when ``scan_rate_hz`` is not set (for the default max age)
    default_rate_hz: ClassVar[float] = 1000.0

    host: str = Field("127.0.0.1", min_length=1, description="interrogator address")
    gratings: list[GratingParams] = Field(min_length=1, description="gratings, in signal order")
    window_nm: float = Field(1.5, gt=0, le=50, description="a peak belongs to the grating of its "
                                                           "channel with the nearest nominal "
                                                           "wavelength within ± window_nm")
    max_age_ms: float | None = Field(None, gt=0, description="samples older than this are stale "
                                                             "(default: two scan periods)")
    timeout_ms: float = Field(1000.0, gt=0, le=60000, description="connect / reply / silence "
                                                                  "timeout: then reconnect")
    reconnect_backoff_ms: BackoffParams = Field(default_factory=BackoffParams)
    cycle: bool = Field(True, description="every scan is a cycle input")
    timestamp: Literal["auto", "device", "receive"] = Field(
        "auto", description="sample time: the interrogator's scan time when plausible (auto), "
                            "always the interrogator's (device), or the receive time (receive)")
    clock_tolerance_ms: float = Field(50.0, gt=0, description="auto: the scan time is plausible "
                                                              "when within this of the receive time")
    stream: str = Field("fbg/peaks", pattern=r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$",
                        description="key suffix of the raw peaks stream")
    peaks_stream: Literal["scan", "cycle"] = Field(
        "scan", description="scan: publish each new scan once (at the first cycle after it "
                            "arrived: the interrogator rate); cycle: the latest scan every cycle")

    @property
    def nominal_rate_hz(self) -> float:
        rate = getattr(self, "scan_rate_hz", None)
        return float(rate) if rate else self.default_rate_hz

    @property
    def max_age_s(self) -> float:
        if self.max_age_ms is not None:
            return self.max_age_ms * 1e-3
        return 2.0 / self.nominal_rate_hz

    @model_validator(mode="after")
    def _check_gratings(self) -> "FbgParams":
        names: dict[str, int] = {}
        by_ch: dict[int, list[tuple[float, int]]] = {}
        for i, g in enumerate(self.gratings):
            if g.name in names:
                raise LocatedError(("gratings", i, "name"),
                                   f"grating name {g.name!r} already used by gratings[{names[g.name]}]")
            names[g.name] = i
            if g.channel > self.max_channel:
                raise LocatedError(("gratings", i, "channel"),
                                   f"channel {g.channel}: this interrogator has channels "
                                   f"1..{self.max_channel}")
            by_ch.setdefault(g.channel, []).append((g.nominal_nm, i))
        for ch, lst in by_ch.items():
            lst.sort()
            for (a, ia), (b, ib) in zip(lst, lst[1:]):
                if b - a < 2 * self.window_nm:
                    raise LocatedError(("gratings", ib, "nominal_nm"),
                                       f"{b:g} nm is {b - a:g} nm from gratings[{ia}] ({a:g} nm) on "
                                       f"channel {ch}: windows of ±{self.window_nm:g} nm overlap "
                                       "(space nominal wavelengths by at least 2 × window_nm)")
        return self
