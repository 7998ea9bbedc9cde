"""The ``cia402`` source's configuration: nodes, their TPDOs and the supervision settings.

Validated as a whole when the config is loaded (pydantic), with ``LocatedError`` paths so that
every problem is reported as ``FILE:LINE``. Shared by the driver, its start-up and its emulator.
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from gatewayd.errors import LocatedError

from .frames import CURRENT_UNIT, TRANSMISSION_TYPES, compile_layout, lookup_object, tpdo_cob_id


class TpdoParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    number: int = Field(ge=1, le=4, description="TPDO number 1..4")
    objects: list[str] = Field(min_length=1, max_length=8,
                               description="mapped objects, by name or 0xINDEX[:SUB]")
    cob_id: int | None = Field(None, ge=1, le=0x7FF, description="default 0x180/0x280/… + node id")
    transmission: int = Field(1, ge=0, le=255, description="1..240 every n-th SYNC, 254/255 event")
    cycle: bool | None = Field(None, description="part of the cycle's inputs (default: synchronous)")
    inhibit_ms: float | None = Field(None, ge=0, le=6553.5,
                                     description="configure: 0x18xx:03 inhibit time (default 0 for "
                                                 "synchronous, 1 ms for event TPDOs)")

    @property
    def synchronous(self) -> bool:
        return 1 <= self.transmission <= 240


class NodeParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(description="joint name")
    node_id: int = Field(ge=1, le=127)
    profile: Literal["epos4", "elmo", "generic"] = "generic"
    counts_per_turn: float = Field(gt=0, description="position increments per motor turn (quadrature)")
    gear_ratio: float = Field(1.0, gt=0)
    torque_constant: float = Field(gt=0, description="k_t, N·m/A at the motor")
    rated_current_ma: float | None = Field(None, gt=0, description="0x6075, mA (Elmo per-thousand base)")
    rated_torque: float | None = Field(None, gt=0, description="0x6076 as N·m at the motor")
    velocity_unit: Literal["rpm", "milli_rpm", "counts_per_s"] | None = None
    direction: Literal[1, -1] = 1
    offset: float = Field(0.0, description="rad added to the joint angle")
    tpdos: list[TpdoParams] | None = None
    trust_device: bool = Field(False, description="configure: use the motor data read from the "
                                                  "drive when it differs from this config by > 1 %")
    max_velocity: float | None = Field(None, gt=0, description="rad/s at the joint: a position step "
                                       "faster than this is implausible (default: the source's "
                                       "limits_urdf velocity limit of the joint of this name)")

    def effective_tpdos(self) -> list[TpdoParams]:
        if self.tpdos is not None:
            return self.tpdos
        if self.profile == "epos4":   # EPOS4: i32 current leaves no room for the statusword
            return [TpdoParams(number=1, objects=["position_actual", "current_actual"]),
                    TpdoParams(number=2, objects=["statusword", "modes_display"], transmission=255)]
        return [TpdoParams(number=1, objects=["position_actual", "current_actual", "statusword"])]

    @model_validator(mode="after")
    def _check(self) -> "NodeParams":
        quantities = set()
        for k, t in enumerate(self.effective_tpdos()):
            objs = []
            for j, name in enumerate(t.objects):
                try:
                    objs.append(lookup_object(self.profile, name))
                except KeyError as e:
                    raise LocatedError(("tpdos", k, "objects", j), str(e.args[0])) from None
            try:
                compile_layout(t.cob_id or tpdo_cob_id(t.number, self.node_id), objs)
            except ValueError as e:
                raise LocatedError(("tpdos", k, "objects"), str(e)) from None
            quantities |= {o.quantity for o in objs}
        if "position" not in quantities:
            raise LocatedError(("tpdos",), "no TPDO maps the position (position_actual)")
        if "current" in quantities and CURRENT_UNIT[self.profile] == "per_thousand" \
                and not self.rated_current_ma:
            raise LocatedError((), f"profile {self.profile} maps current per-thousand of the rated "
                                   "current: set rated_current_ma (0x6075)")
        if "torque" in quantities and not self.rated_torque:
            raise LocatedError((), "torque_actual is per-thousand of the rated torque: set rated_torque")
        return self


class Cia402Params(BaseModel):
    model_config = ConfigDict(extra="forbid")
    bus: str = Field(description="name of a bus in `buses`")
    max_age_ms: float = Field(5.0, gt=0, description="samples older than this are invalid")
    heartbeat_timeout_ms: float | None = Field(350.0, gt=0, description="null: no heartbeat consumer")
    configure: bool = Field(False, description="start-up over SDO/NMT: read motor data, remap the "
                                               "TPDOs, set 0x1017, NMT start (docs/canopen.md)")
    heartbeat_producer_ms: int | None = Field(100, ge=0, le=65535,
                                              description="configure: 0x1017 written to every node "
                                                          "(null: left as it is)")
    sdo_timeout_ms: float = Field(100.0, gt=0, le=5000, description="configure: per SDO request")
    sdo_retries: int = Field(2, ge=0, le=10, description="configure: a request without a response "
                                                         "in sdo_timeout_ms is sent again up to this "
                                                         "many times (not the probe's)")
    setup_timeout_s: float = Field(5.0, gt=0, le=120, description="configure: whole start-up")
    limits_urdf: str | None = Field(None, description="URDF (package:…, or a path relative to the "
                                    "config) whose joint velocity limits bound a plausible position "
                                    "step per sample, for nodes without max_velocity")
    nodes: list[NodeParams] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique(self) -> "Cia402Params":
        seen_id: dict[int, int] = {}
        seen_name: dict[str, int] = {}
        seen_cob: dict[int, int] = {}
        for i, n in enumerate(self.nodes):
            if n.node_id in seen_id:
                raise LocatedError(("nodes", i, "node_id"),
                                   f"node id {n.node_id} already used by nodes[{seen_id[n.node_id]}]")
            seen_id[n.node_id] = i
            if n.name in seen_name:
                raise LocatedError(("nodes", i, "name"), f"joint name {n.name!r} used twice")
            seen_name[n.name] = i
            for t in n.effective_tpdos():
                cob = t.cob_id or tpdo_cob_id(t.number, n.node_id)
                if cob in seen_cob:
                    raise LocatedError(("nodes", i, "tpdos"), f"COB-ID 0x{cob:03X} used twice")
                seen_cob[cob] = i
        if self.configure:
            for i, n in enumerate(self.nodes):
                allowed = TRANSMISSION_TYPES.get(n.profile)
                for k, t in enumerate(n.effective_tpdos()):
                    if allowed is not None and t.transmission not in allowed:
                        raise LocatedError(("nodes", i, "tpdos", k, "transmission"),
                                           f"profile {n.profile} accepts transmission types "
                                           f"{', '.join(map(str, allowed))} only")
            if self.heartbeat_producer_ms and self.heartbeat_timeout_ms is not None \
                    and self.heartbeat_timeout_ms <= self.heartbeat_producer_ms:
                raise LocatedError(("heartbeat_timeout_ms",),
                                   "heartbeat_timeout_ms must be longer than heartbeat_producer_ms")
            if self.heartbeat_producer_ms == 0 and self.heartbeat_timeout_ms is not None:
                raise LocatedError(("heartbeat_producer_ms",),
                                   "heartbeat_producer_ms 0 switches the drives' heartbeat off: "
                                   "set heartbeat_timeout_ms: null too")
        return self
