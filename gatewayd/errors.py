"""gatewayd's exceptions: one tree, one base every caller can catch (python-can's ``can.exceptions``).

::

    GatewaydError
     ├── ConfigError             a configuration refused as a whole: every problem as FILE:LINE
     ├── LocatedError            a config validator's error at a sub-location (→ FILE:LINE)
     ├── DecodeError             bytes that are not a well-formed payload / frame of their format
     │    └── (per protocol: drivers.fbg.frames.ParseError, …)
     ├── LinkDown                a link or peer went away (a reconnect is due)
     ├── DeviceError             a device refused a request (e.g. a non-zero interrogator status)
     └── SetupError              a start-up step could not be done (drivers.cia402.setup.SetupFailed)

The leaves keep the builtin base their callers catch today: ``LocatedError`` and
``DecodeError`` are ``ValueError`` (pydantic turns a validator's ``ValueError`` into a located
message), ``LinkDown`` is a ``ConnectionError``, ``DeviceError`` a ``RuntimeError``. This module
is part of the plugin API: drivers and estimators import their errors from here, never from
the config loader or the codec.
"""
from __future__ import annotations

Loc = tuple  # a location inside a config mapping: ("nodes", 3, "node_id")


class GatewaydError(Exception):
    """Base of every gatewayd error."""


class ConfigError(GatewaydError):
    """One or more configuration problems, each formatted ``FILE:LINE: message``."""

    def __init__(self, problems: list[str] | str) -> None:
        self.problems: list[str] = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n".join(self.problems))

    def __str__(self) -> str:
        return "\n".join(self.problems)


class LocatedError(GatewaydError, ValueError):
    """A ``ValueError`` for validators that points at a sub-location.

    ``loc`` is relative to the location of the model (``model_validator``) or
    field (``field_validator``) whose validator raises it.
    """

    def __init__(self, loc: Loc | list | str | int, message: str) -> None:
        self.loc: Loc = tuple(loc) if isinstance(loc, (tuple, list)) else (loc,)
        self.message = message
        super().__init__(message)


class DecodeError(GatewaydError, ValueError):
    """A payload that is not a well-formed sample of the encoding it claims."""


class LinkDown(GatewaydError, ConnectionError):
    """The peer closed the connection or stopped answering (a reconnect is due)."""


class DeviceError(GatewaydError, RuntimeError):
    """The device refused a request (e.g. a non-zero interrogator status)."""


class SetupError(GatewaydError):
    """A start-up step could not be done (the message is the health reason)."""
