"""The driver plugin interface (entry-point group ``gatewayd.drivers``).

A driver turns one kind of device traffic into timestamped samples in SI units. It registers
frame handlers on the transports the runtime gives it (see :class:`DriverContext`), keeps raw
registers updated from its receive path, and on every cycle converts them into the state store's
signal groups with :meth:`Driver.update`. Wire formats live in the driver's own module, shared by
its parser and its emulator.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Protocol

import can


class BusPort(Protocol):
    """What a driver sees of a CAN bus: handler registration and sending."""

    name: str

    def register(self, arbitration_id: int, handler: Callable[[can.Message], None]) -> None: ...

    def send(self, msg: can.Message) -> None: ...


@dataclass
class SignalSpec:
    """A block of signals a driver contributes to a state-store group (e.g. 7 joints of ``joints``)."""

    group: str
    names: list[str]
    fields: tuple[str, ...]
    max_age_s: float


@dataclass
class DriverContext:
    bus: Callable[[str], BusPort]
    cycle_period_s: float
    clock: Callable[[], float]
    config_dir: str = "."
    extra: dict[str, Any] = field(default_factory=dict)


class Driver(ABC):
    #: pydantic model validating this driver's part of a source's config
    params_model: ClassVar[type[Any]]

    def __init__(self, name: str, params: Any, ctx: DriverContext):
        self.name = name
        self.params = params
        self.ctx = ctx

    @abstractmethod
    def signals(self) -> list[SignalSpec]:
        """The signal blocks this driver fills, in order."""

    @abstractmethod
    def cycle_inputs(self) -> list[str]:
        """Names of the frames that complete a cycle (each gets a bit in the cycle trigger)."""

    @abstractmethod
    def bind(self, mark: Callable[[int], None], first_bit: int) -> None:
        """Register handlers; call ``mark(first_bit + k)`` when cycle input ``k`` arrives."""

    def on_sync(self, t: float, counter: int) -> None:
        """A SYNC was seen (or produced) at ``t``; ``counter`` counts SYNCs since start."""

    @abstractmethod
    def update(self, blocks: list[Any], now: float) -> None:
        """Convert raw registers into the state blocks (same order as :meth:`signals`)."""

    @abstractmethod
    def health(self, now: float) -> dict[str, Any]:
        """{"state", "counters", ...} for the health stream."""

    def streams(self) -> dict[str, Any]:
        """Extra streams this driver publishes each cycle: ``{name: codec}`` (gatewayd.codec),
        e.g. ``{"fbg/peaks": PeaksCodec()}``; keys become ``<prefix>/<name>``."""
        return {}

    def stream_values(self, now: float) -> dict[str, dict[str, Any]]:
        """Keyword arguments (all but ``seq``) of each stream's codec for this cycle; omit a
        stream to publish nothing for it this cycle."""
        return {}

    def has_data(self) -> bool:
        """True once every device of this source has delivered data (gates READY=1)."""
        return True

    def start(self) -> None:
        """Called once the buses run (e.g. to send NMT commands)."""

    def stop(self) -> None:
        """Called before the buses close."""
