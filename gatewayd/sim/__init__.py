"""Simulated plants (ground-truth robots) for the drive emulators, the demo and benchmarks.

``make_plant(settings)`` builds the plant named by a config's ``sim.plant``; ``Simulator``
wires it to the emulators of every source of the config on the given buses.
"""
from __future__ import annotations

import logging
from typing import Any, Callable

import can

log = logging.getLogger("gatewayd.sim")

SCENARIO_LENGTH_S = 3600.0


def make_plant(sim: Any) -> Any:
    """The plant of ``sim`` (SimSettings): ``arm7``; ``sim.params`` are passed to its parameters."""
    if sim.plant == "arm7":
        from .arm7 import Arm7Plant, Arm7SimParams, default_scenario, free_motion_scenario
        scen = {"default": default_scenario, "free": free_motion_scenario}.get(sim.scenario)
        if scen is None:
            raise ValueError(f"arm7 has no scenario {sim.scenario!r} (default, free)")
        params = Arm7SimParams(seed=sim.seed, wrench=scen(SCENARIO_LENGTH_S, sim.seed), **sim.params)
        return Arm7Plant(params)
    raise ValueError(f"unknown plant {sim.plant!r}")


class Simulator:
    """Emulators for every source of a config, on buses from ``bus_factory(name, BusConfig)``."""

    def __init__(self, settings: Any, bus_factory: Callable[[str, Any], can.BusABC],
                 on_step: Callable[[float, Any], None] | None = None):
        from gatewayd.drivers.cia402_emulator import Cia402Emulator
        if settings.sim is None:
            raise ValueError(f"{settings.path}: no `sim` section: nothing to emulate")
        self.settings = settings
        self.plant = make_plant(settings.sim)
        self.buses: list[can.BusABC] = []
        self.emulators = []
        first = True
        offset = 0
        for src in settings.sources:
            if src.driver != "cia402":
                log.warning("no emulator for driver %s (source %s)", src.driver, src.name)
                continue
            bus = bus_factory(src.params.bus, settings.buses[src.params.bus])
            self.buses.append(bus)
            # the first emulator steps the plant; the others would double-step it
            emu = Cia402Emulator(bus, src.params.nodes, self.plant if first else _Frozen(self.plant),
                                 period_s=settings.cycle.period_s, sync=settings.sim.sync,
                                 heartbeat_s=settings.sim.heartbeat_ms * 1e-3,
                                 on_step=on_step if first else None, joint_offset=offset)
            offset += len(src.params.nodes)
            self.emulators.append(emu)
            first = False

    def start(self) -> None:
        for e in self.emulators:
            e.start()

    def stop(self) -> None:
        for e in self.emulators:
            e.stop()
        for b in self.buses:
            try:
                b.shutdown()
            except Exception:
                pass


class _Frozen:
    """A plant view that does not advance (for a second bus fed by the same plant)."""

    def __init__(self, plant: Any):
        self._p = plant

    def step(self) -> None:
        pass

    def __getattr__(self, k: str) -> Any:
        return getattr(self._p, k)
