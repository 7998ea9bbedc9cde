"""``loadcell`` driver: one CAN load cell per source, a signal in the ``loadcell`` group.

The receive path stores the raw frame and says "input 0 arrived"; the cycle converts it into
newtons; health reports age, status and counters. Counter jumps are counted as ``gaps``.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

from pydantic import BaseModel, ConfigDict, Field

from gatewayd.drivers.base import Arrived, Driver, DriverContext, SignalSpec, SourceHealth
from gatewayd.state import is_fresh, sample_age

from . import frames


class LoadCellParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    bus: str = Field(description="name of a bus in `buses`")
    node_id: int = Field(ge=1, le=127)
    counts_per_newton: float = Field(gt=0)
    max_age_ms: float = Field(5.0, gt=0)


class LoadCellDriver(Driver):
    params_model = LoadCellParams

    def __init__(self, name: str, params: LoadCellParams, ctx: DriverContext):
        super().__init__(name, params, ctx)
        self.max_age_s = params.max_age_ms * 1e-3
        self._raw: tuple[int, int, int] | None = None     # written by the receive thread
        self._t = -math.inf
        self.frames = self.malformed = self.gaps = 0

    def signals(self) -> list[SignalSpec]:
        return [SignalSpec("loadcell", [self.name], ("f",), self.max_age_s)]

    def cycle_inputs(self) -> list[str]:
        return [f"{self.name}/0x{frames.cob_id(self.params.node_id):03X}"]

    def bind(self, arrived: Sequence[Arrived]) -> None:
        done = arrived[0]

        def on_frame(msg: Any) -> None:               # receive thread: store, convert nothing
            v = frames.decode(msg.data)
            if v is None:
                self.malformed += 1
                return
            if self._raw is not None and v[1] != (self._raw[1] + 1) & 0xFF:
                self.gaps += 1
            self._raw, self._t = v, msg.timestamp
            self.frames += 1
            done(msg.timestamp)
        self.ctx.bus(self.params.bus).register(frames.cob_id(self.params.node_id), on_frame)

    def update(self, blocks: list[Any], now: float) -> None:   # cycle thread: raw → SI
        raw = self._raw
        if raw is None:
            return
        blk = blocks[0]
        blk.field("f")[0] = raw[0] / self.params.counts_per_newton
        blk.stamp[0] = self._t
        blk.ok[0] = raw[2] == 0                                # a sensor fault: invalid

    def health(self, now: float) -> SourceHealth:               # health thread: read only
        age = sample_age(self._t, now)
        problems = []
        if age is None:
            problems.append("no data")
        elif not is_fresh(age, self.max_age_s):
            problems.append("stale")
        if self._raw is not None and self._raw[2]:
            problems.append(f"sensor status {self._raw[2]}")
        return {"state": "error" if problems else "ok", "problems": problems,
                "counters": {"frames": self.frames, "malformed": self.malformed, "gaps": self.gaps}}

    def has_data(self) -> bool:
        return self._raw is not None
