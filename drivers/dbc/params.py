"""The ``dbc`` source's configuration: the DBC file, the signals mapped to pressures and joints.

Validated with the rest of the config (pydantic), with ``LocatedError`` paths for FILE:LINE.
"""
from __future__ import annotations

import os
import sys
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationInfo, model_validator

from gatewayd.errors import LocatedError

from .frames import load_dbc, message_spec, resolve_dbc
from ..sensor_units import angle_factor, pressure_factor


JOINT_FIELDS = ("q", "dq", "tau", "current")


class PressureItem(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, description="chamber name (pressures stream)")
    message: str = Field(description="DBC message name")
    signal: str = Field(description="DBC signal name in that message")
    unit: str | None = Field(None, description="override of the DBC signal's unit")


class JointItem(PressureItem):
    name: str = Field(min_length=1, description="joint name (joints stream)")
    offset: float = Field(0.0, description="rad added after scaling and sign")
    sign: Literal[1, -1] = Field(1, description="-1 flips the angle")


def _validation_config_dir(info: ValidationInfo | None) -> str:
    """Directory of the config file being validated.

    Taken from the validation context (``{"config_dir": …}``) when the caller gives one; else
    from the ``path`` of gatewayd.settings' loader on the call stack (load_settings validates
    driver parameters without a context); else the working directory.
    """
    ctx = getattr(info, "context", None)
    if isinstance(ctx, dict) and ctx.get("config_dir"):
        return str(ctx["config_dir"])
    f = sys._getframe(1)
    while f is not None:
        if f.f_globals.get("__name__") == "gatewayd.settings":
            p = f.f_locals.get("path")
            if isinstance(p, (str, os.PathLike)) and str(p):
                return os.path.dirname(os.path.abspath(str(p)))
        f = f.f_back
    return os.getcwd()


class DbcParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    bus: str = Field(description="name of a configured CAN bus")
    dbc: str = Field(description="DBC file, relative to the config's directory, or package:NAME")
    max_age_ms: float | None = Field(None, gt=0, description="default 3 × the longest GenMsgCycleTime")
    messages: list[str] | None = Field(None, description="messages to use (default: all with mapped signals)")
    pressures: list[PressureItem] = Field(default_factory=list)
    joints: list[JointItem] = Field(default_factory=list)
    cycle: bool = Field(True, description="each used message is a cycle input")
    velocity: Literal["differentiate", "none"] = "differentiate"
    check_counter: bool = True
    check_checksum: bool = True
    max_counter_jump: int = Field(3, ge=1, description="largest counter step still accepted (frames lost)")

    _dbc_path: str | None = PrivateAttr(None)

    def dbc_path(self, config_dir: str) -> str:
        """The DBC's resolved location (fixed when the config was validated)."""
        return self._dbc_path or resolve_dbc(self.dbc, config_dir)

    def used_messages(self) -> list[str]:
        if self.messages is not None:
            return list(self.messages)
        out: list[str] = []
        for it in [*self.pressures, *self.joints]:
            if it.message not in out:
                out.append(it.message)
        return out

    @model_validator(mode="after")
    def _check_against_dbc(self, info: ValidationInfo) -> "DbcParams":
        config_dir = _validation_config_dir(info)
        path = resolve_dbc(self.dbc, config_dir)
        try:
            db = load_dbc(path, config_dir)
        except FileNotFoundError:
            raise LocatedError(("dbc",), f"DBC file not found: {path}") from None
        except OSError as e:
            raise LocatedError(("dbc",), f"cannot read DBC {path}: {e.strerror or e}") from None
        except ValueError as e:
            raise LocatedError(("dbc",), f"invalid DBC {path}: {e}") from None
        self._dbc_path = path
        names = {m.name for m in db.messages}
        have = ", ".join(sorted(names)) or "none"
        if not self.pressures and not self.joints and not self.messages:
            raise LocatedError((), "a dbc source needs `pressures`, `joints` or `messages`")
        seen: set[str] = set()
        for i, m in enumerate(self.messages or []):
            if m not in names:
                raise LocatedError(("messages", i), f"no message {m!r} in {self.dbc} (have: {have})")
            if m in seen:
                raise LocatedError(("messages", i), f"message {m!r} listed twice")
            seen.add(m)
        for key, items, factor, kind in (("pressures", self.pressures, pressure_factor, "pressure"),
                                         ("joints", self.joints, angle_factor, "angle")):
            seen = set()
            for i, it in enumerate(items):
                if it.name in seen:
                    raise LocatedError((key, i, "name"), f"{key[:-1]} name {it.name!r} used twice")
                seen.add(it.name)
                if it.message not in names:
                    raise LocatedError((key, i, "message"), f"no message {it.message!r} in {self.dbc} "
                                                            f"(have: {have})")
                if self.messages is not None and it.message not in self.messages:
                    raise LocatedError((key, i, "message"), f"message {it.message!r} is not in `messages`")
                msg = db.get_message_by_name(it.message)
                sig = next((s for s in msg.signals if s.name == it.signal), None)
                if sig is None:
                    raise LocatedError((key, i, "signal"), f"no signal {it.signal!r} in message {it.message} "
                                                           f"(have: {', '.join(s.name for s in msg.signals)})")
                unit = it.unit if it.unit is not None else sig.unit
                try:
                    factor(unit)
                except ValueError as e:
                    where = "unit" if it.unit is not None else "signal"
                    raise LocatedError((key, i, where), f"{it.message}.{it.signal}: {e}") from None
        for i, m in enumerate(self.used_messages()):
            msg = db.get_message_by_name(m)
            loc = ("messages", i) if self.messages is not None else ()
            if msg.is_extended_frame:
                raise LocatedError(loc, f"message {m} has a 29-bit id; the CAN transport handles 11-bit ids only")
            if msg.is_container:
                raise LocatedError(loc, f"message {m} is an AUTOSAR container, which is not supported")
            try:
                message_spec(msg, db)
            except ValueError as e:
                raise LocatedError(loc, str(e)) from None
        if self.max_age_ms is None:
            periods = [db.get_message_by_name(m).cycle_time for m in self.used_messages()]
            if not periods or not all(periods):
                raise LocatedError((), "max_age_ms is required: not every used message has a "
                                       "GenMsgCycleTime in the DBC")
        if len(self.used_messages()) > 63 and self.cycle:
            raise LocatedError(("cycle",), "more than 63 cycle inputs; set cycle: false")
        return self
