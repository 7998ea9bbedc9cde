"""Wiring: a config's sources built into drivers, their state blocks, and their cycle inputs bound
to a trigger — the step the runtime, the tests and the benchmarks share (none of them rebuilds it
by hand).

``build_sources`` makes the drivers (in config order, or only the sources given) and their blocks
in one frozen :class:`StateStore`; ``Wired.bind(mark)`` then tells input k of the whole set to call
``mark(k, t)`` — the runtime passes ``CycleTrigger.mark``, a test anything that records. A plugin
that cannot be built is a ConfigError at its config entry's line (:func:`located`).
"""
from __future__ import annotations

import contextlib
import functools
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from . import plugins
from .drivers.base import BusPort, Driver, DriverContext
from .errors import ConfigError
from .settings import Settings
from .state import StateStore


@contextlib.contextmanager
def located(settings: Settings, loc: tuple, what: str):
    """Turn a plugin's failure to build (a missing URDF, a parameter of the wrong shape) into a
    ConfigError at the config entry's line, so that check-config, run and demo say FILE:LINE."""
    try:
        yield
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError([settings.problem(loc, f"{what} cannot be built: {e}")]) from e


@dataclass
class Wired:
    drivers: list[Driver]
    blocks: list[list[Any]]                # per driver, its state blocks (order of signals())
    state: StateStore
    input_names: list[str] = field(default_factory=list)   # every driver's cycle inputs, in order

    def bind(self, mark: Callable[[int, float], None]) -> None:
        """Input k of the whole set (the drivers' cycle inputs, in order) calls ``mark(k, t)``."""
        bind_inputs(self.drivers, mark)


def bind_inputs(drivers: Sequence[Driver], mark: Callable[[int, float], None], first: int = 0) -> int:
    """Bind each driver's cycle inputs to ``mark(bit, t)``, bits counted from ``first`` across the
    drivers; returns the next free bit."""
    bit = first
    for d in drivers:
        n = len(d.cycle_inputs())
        d.bind([functools.partial(mark, bit + k) for k in range(n)])
        bit += n
    return bit


def build_sources(settings: Settings, bus: Callable[[str], BusPort], *,
                  clock: Callable[[], float] = time.time, sources: Sequence[Any] | None = None) -> Wired:
    """The drivers of ``settings.sources`` (or of ``sources``, a subset of them) with their state
    blocks in one frozen store; ``bus(name)`` gives each driver its bus port."""
    ctx = DriverContext(bus=bus, cycle_period_s=settings.cycle.period_s, clock=clock,
                        config_dir=settings.config_dir)
    state = StateStore()
    drivers, blocks = [], []
    chosen = settings.sources if sources is None else sources
    for src in chosen:
        i = settings.sources.index(src)
        cls = plugins.driver(src.driver)
        with located(settings, ("sources", i), f"source {src.name!r}"):
            drv = cls(src.name, src.params, ctx)
        drivers.append(drv)
        blocks.append(state.blocks_for(drv.signals()))
    state.freeze()
    return Wired(drivers, blocks, state, [n for d in drivers for n in d.cycle_inputs()])
