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
from typing import Any, Callable, ClassVar, Literal, Protocol, Sequence, TypedDict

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


#: what a driver is told when one of its cycle inputs arrived: ``arrived(t)``, t = source time
Arrived = Callable[[float], None]


class NodeHealth(TypedDict, total=False):
    """One device of a source (a drive, a sensor address, a CAN message) in its health record."""

    state: Literal["ok", "degraded", "error"]
    problems: list[str]          # why it is not ok, in words ("stale", "heartbeat missing", …)
    age_s: float | None          # age of its newest sample (None: never measured)


class SourceHealth(TypedDict, total=False):
    """What ``Driver.health`` returns: the source's part of ``<prefix>/health`` (docs/topics.md).

    ``state`` is the worst of its devices'; ``counters`` are monotonic counts whose names stay
    stable (frames, malformed, implausible, reconnects, …: docs/config.md and docs/drivers.md
    name them per driver); the
    runtime adds the bus's state and counters. Drivers may add fields of their own."""

    state: Literal["ok", "degraded", "error"]
    problems: list[str]
    counters: dict[str, int]
    nodes: dict[str, NodeHealth]


_RANK = {"ok": 0, "degraded": 1, "error": 2}


def worse(a: str, b: str) -> str:
    """The worse of two health states (an unknown state counts as error)."""
    return a if _RANK.get(a, 2) >= _RANK.get(b, 2) else b


class HealthBuilder:
    """One source's health record, assembled the same way by every driver.

    Devices (drives, sensor nodes, bus addresses) are added with :meth:`node`: their
    ``problems`` make them ``error``, their ``notes`` alone ``degraded``. The source's own
    problems and notes (a link down, a setup warning) are added with :meth:`error` /
    :meth:`degraded`. :meth:`build` returns the :class:`SourceHealth`: ``state`` the worst of
    all, ``problems`` the source's own list, the devices under ``nodes_key``, the counters, and
    any driver-specific fields.
    """

    def __init__(self) -> None:
        self.state = "ok"
        self.problems: list[str] = []
        self.nodes: dict[str, dict[str, Any]] = {}

    def _worse(self, state: str) -> None:
        self.state = worse(self.state, state)

    def error(self, problem: str) -> None:
        self.problems.append(problem)
        self._worse("error")

    def degraded(self, note: str) -> None:
        self.problems.append(note)
        self._worse("degraded")

    def node(self, name: str, problems: list[str], notes: Sequence[str] = (), *,
             degraded: bool = False, **fields: Any) -> dict[str, Any]:
        """Add device ``name``: ``error`` with problems, ``degraded`` with notes or ``degraded``,
        else ``ok``; ``fields`` follow ``state`` and ``problems`` in its record."""
        state = "error" if problems else "degraded" if (notes or degraded) else "ok"
        self._worse(state)
        rec: dict[str, Any] = {"state": state, "problems": list(problems) + list(notes), **fields}
        self.nodes[name] = rec
        return rec

    def build(self, counters: dict[str, int], *, nodes_key: str | None = "nodes",
              problems: bool = True, **extra: Any) -> "SourceHealth":
        h: dict[str, Any] = {"state": self.state}
        if problems:
            h["problems"] = self.problems
        if nodes_key is not None:
            h[nodes_key] = self.nodes
        h["counters"] = counters
        h.update(extra)
        return h  # type: ignore[return-value]


class Driver(ABC):
    """The driver plugin interface; every method and attribute the core uses is declared here.

    Lifecycle, in the order the core calls it, and from which thread (ros2_control's
    ``SensorInterface``; python-can's ``BusABC``):

    ``__init__(name, params, ctx)`` — **build**, main thread. ``params`` is an instance of
        :attr:`params_model`, already validated with the rest of the config. No I/O here: a
        reload builds the new runtime before the old one stops.
    :meth:`signals`, :meth:`cycle_inputs`, :meth:`streams` — **declare**, main thread, once.
    :meth:`bind` — **bind**, main thread, once: register frame handlers on the bus port(s)
        ``ctx.bus(name)`` gives, and keep ``arrived[k]`` to call when cycle input ``k`` arrived.
    :meth:`start` — **start**, main thread, once the buses run (e.g. an SDO/NMT start-up thread).
    frame handlers, :meth:`on_sync` — **receive**, in the bus's receive thread (the hot path:
        store raw values and call ``arrived[k](t)``; convert nothing).
    :meth:`update`, :meth:`stream_values` — **cycle**, in the thread that fires the cycle (the
        receive thread of the last input, or the deadline thread), never two at once; they
        convert the raw registers into the state blocks (validity is the state store's).
    :meth:`health`, :meth:`has_data` — **health**, health thread, 1–10 Hz. Read-only: they must
        not write state that the receive or cycle path writes.
    :meth:`stop` — **stop**, main thread, before the buses close.
    :meth:`make_emulator` — ``gatewayd sim``/``demo``: the simulated device (classmethod).
    """

    #: pydantic model validating this driver's part of a source's config
    params_model: ClassVar[type[Any]]

    def __init__(self, name: str, params: Any, ctx: DriverContext):
        self.name = name
        self.params = params
        self.ctx = ctx

    @staticmethod
    def bus_of(params: Any) -> str | None:
        """The name of the CAN bus (``buses.<name>``) a source's params use; None: no CAN bus."""
        return getattr(params, "bus", None)

    @property
    def bus(self) -> str | None:
        """The CAN bus this driver's frames arrive on (None for TCP/serial drivers)."""
        return self.bus_of(self.params)

    @classmethod
    def make_emulator(cls, params: Any, bus: Any, plant: Any, sim: Any, cycle_period_s: float,
                      *, joint_offset: int = 0, may_step: bool = True) -> Any:
        """The simulated device(s) of one source for ``gatewayd sim``, or None (no emulator).

        ``bus`` is an open python-can bus (None for drivers without one), ``plant`` the
        simulation's plant, ``sim`` the config's ``sim`` section; ``joint_offset`` is the index
        of this source's first joint in the plant's arrays; ``may_step`` is True for the first
        emulator, which may advance the plant (then its ``steps_plant`` is True). The emulator
        has ``start()`` and ``stop()``."""
        return None

    @abstractmethod
    def signals(self) -> list[SignalSpec]:
        """The signal blocks this driver fills, in order."""

    @abstractmethod
    def cycle_inputs(self) -> list[str]:
        """Names of the frames that complete a cycle, e.g. ``joint1/0x181``."""

    @abstractmethod
    def bind(self, arrived: Sequence[Arrived]) -> None:
        """Register handlers; call ``arrived[k](t)`` when cycle input ``k`` (of
        :meth:`cycle_inputs`) arrived with source time ``t``."""

    def on_sync(self, t: float, counter: int) -> None:
        """A SYNC was seen (or produced) at ``t``; ``counter`` counts SYNCs since start."""

    @abstractmethod
    def update(self, blocks: list[Any], now: float) -> None:
        """Convert raw registers into the state blocks (same order as :meth:`signals`)."""

    @abstractmethod
    def health(self, now: float) -> SourceHealth:
        """The source's health record (:class:`SourceHealth`) at ``now``; called by the health
        thread, so it reads the state the other threads write and changes none of it."""

    def streams(self) -> dict[str, Any]:
        """Extra streams this driver publishes each cycle: ``{name: StreamSpec}``
        (gatewayd.streams), e.g. ``{"fbg/peaks": StreamSpec("peaks")}``; keys become
        ``<prefix>/<name>``, the publisher builds the codecs."""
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
