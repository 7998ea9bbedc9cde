"""Simulated plants (ground-truth robots) for the emulators, the demo and benchmarks.

``make_plant(sim)`` builds the plant named by a config's ``sim.plant``; :class:`Simulator` wires
it to the emulator of every source of the config (each driver class offers ``make_emulator``,
see docs/plugins.md). An emulator that steps the plant itself (the CiA 402 drives, on SYNC)
drives the simulation; otherwise a plant clock thread steps it at ``sim.rate_hz``. After each
step the simulator's own ``on_step`` (ground truth) runs first, then every other emulator's
``on_step``; the stepping emulator sends its frames between the two, so that the frames of
every bus leave in SYNC-bus-first order and the simulator's work is over when they do.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

import can

from gatewayd import plugins
from gatewayd.drivers.base import Driver

log = logging.getLogger("gatewayd.sim")

SCENARIO_LENGTH_S = 3600.0

#: plant name → factory(sim_settings) ; more setups register here
PLANTS: dict[str, Callable[[Any], Any]] = {}
#: plant name → its scenario names (checked by `gatewayd check-config`)
SCENARIOS: dict[str, tuple[str, ...]] = {"arm7": ("default", "free", "step", "paper_force", "paper_torque")}


def _arm7(sim: Any) -> Any:
    from .arm7 import (Arm7Plant, Arm7SimParams, default_scenario, free_motion_scenario, paper_force_scenario,
                       paper_torque_scenario, step_scenario)
    scen = {"default": default_scenario, "free": free_motion_scenario, "step": step_scenario,
            "paper_force": paper_force_scenario, "paper_torque": paper_torque_scenario}.get(sim.scenario)
    if scen is None:
        raise ValueError(f"arm7 has no scenario {sim.scenario!r} ({', '.join(SCENARIOS['arm7'])})")
    params = Arm7SimParams(seed=sim.seed, wrench=scen(SCENARIO_LENGTH_S, sim.seed), **sim.params)
    return Arm7Plant(params)


PLANTS["arm7"] = _arm7


def _soft_arm(sim: Any) -> Any:
    from .soft_arm import make_plant as _make_soft_arm
    return _make_soft_arm(sim)


PLANTS["soft_arm"] = _soft_arm


def _fbg_tendon(sim: Any) -> Any:
    from .fbg_tendon import make_plant as _make_fbg_tendon
    return _make_fbg_tendon(sim)


PLANTS["fbg_tendon"] = _fbg_tendon


def _joints(sim: Any) -> Any:
    from .joints import make_plant as _make_joints
    return _make_joints(sim)


PLANTS["joints"] = _joints                 # synthetic N-joint plant (scaling runs)
SCENARIOS["fbg_tendon"] = ("default", "free", "random")   # = fbg_tendon.SCENARIOS (heavy: not imported here)
SCENARIOS["soft_arm"] = ("default", "free", "contacts")


def make_plant(sim: Any) -> Any:
    """The plant of ``sim`` (SimSettings); ``sim.params`` go to the plant's parameters."""
    factory = PLANTS.get(sim.plant)
    if factory is None:
        raise ValueError(f"unknown plant {sim.plant!r} (have: {', '.join(sorted(PLANTS))})")
    return factory(sim)


class Simulator:
    """Emulators for every source of a config, on buses from ``bus_factory(name, BusConfig)``."""

    def __init__(self, settings: Any, bus_factory: Callable[[str, Any], can.BusABC],
                 on_step: Callable[[float, Any], None] | None = None):
        if settings.sim is None:
            raise ValueError(f"{settings.path}: no `sim` section: nothing to emulate")
        self.settings = settings
        self.plant = make_plant(settings.sim)
        self.on_step = on_step
        self.buses: list[can.BusABC] = []
        self.emulators: list[Any] = []
        stepper = None
        offset = 0
        for src in settings.sources:
            cls = plugins.driver(src.driver)
            if cls.make_emulator.__func__ is Driver.make_emulator.__func__:
                log.warning("no emulator for driver %s (source %s)", src.driver, src.name)
                continue
            bus_name = Driver.bus_of(src.params)
            bus = None
            if bus_name is not None:
                bus = bus_factory(bus_name, settings.buses[bus_name])
                self.buses.append(bus)
            emu = cls.make_emulator(src.params, bus, self.plant, settings.sim, settings.cycle.period_s,
                                    joint_offset=offset, may_step=stepper is None)
            offset += len(getattr(src.params, "nodes", []))
            if emu.steps_plant and stepper is None:
                stepper = emu
            self.emulators.append(emu)
        self.stepper = stepper
        if stepper is not None:
            stepper.before_send = self._observe
            stepper.after_step = self._after_step
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.steps = 0

    def _observe(self, t: float, plant: Any) -> None:
        """The step's observers (ground truth), before any emulator reports the step."""
        self.steps += 1
        if self.on_step is not None:
            self.on_step(t, plant)

    def _after_step(self, t: float, plant: Any) -> None:
        """The emulators that do not step the plant report it (after the stepping one)."""
        for e in self.emulators:
            if e is not self.stepper:
                e.on_step(t, plant)

    def _clock(self) -> None:
        rate = self.settings.sim.rate_hz or self.settings.cycle.rate_hz
        period_ns = int(1e9 / rate)
        next_ns = time.perf_counter_ns()
        while not self._stop.is_set():
            next_ns += period_ns
            self.plant.step()
            t = time.time()
            self._observe(t, self.plant)
            self._after_step(t, self.plant)
            delay = next_ns - time.perf_counter_ns()
            if delay > 0:
                time.sleep(delay * 1e-9)
            elif delay < -10 * period_ns:
                next_ns = time.perf_counter_ns()

    def start(self) -> None:
        for e in self.emulators:
            e.start()
        if self.stepper is None:
            self._thread = threading.Thread(target=self._clock, name="sim-plant", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        for e in self.emulators:
            e.stop()
        for b in self.buses:
            try:
                b.shutdown()
            except Exception:
                pass
