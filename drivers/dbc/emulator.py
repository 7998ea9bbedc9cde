"""Simulated DBC sensor nodes: encode a plant's pressures and joint angles with the same DBC.

Plant contract (read after every plant step, in :meth:`DbcEmulator.on_step`):

``plant.pressures``
    array of chamber pressures in Pa, in the order of the config's ``pressures`` list; or, when
    the plant has ``pressure_names`` (a sequence of str) holding every item's ``name``, looked
    up by name (drivers.emulator_util: names partly found are refused).
``plant.q_meas``
    array of joint angles in rad, element ``joint_offset + k`` for the config's ``joints[k]``;
    or, when the plant has ``joint_names`` holding every item's ``name``, looked up by name.

Each used message is encoded with cantools ``message.encode`` (drivers.dbc_frames.MessageSpec.
encode): mapped signals from the plant, converted from SI to the signal's unit with the same
factors as the driver (an item's ``sign``/``offset`` undone), every other signal at its DBC
initial value (0 if none), the ``Status`` signal from :attr:`DbcEmulator.status` (0 = OK), the
rolling counter incremented per frame, the checksum computed. Values are clamped to the
signals' ranges. A message is sent every ``round(GenMsgCycleTime / step_period_s)`` plant steps
(at least every step; every step when it has no cycle time). The emulator does not step the
plant (``steps_plant = False``); the simulator steps it and calls :meth:`on_step`.

Fault injection for tests: :attr:`muted` (node or message names that stop sending) and
:attr:`status` (message name → status value).
"""
from __future__ import annotations

import logging
import threading
from typing import Any

import can

from .frames import MessageSpec, load_dbc, message_spec
from ..emulator_util import plant_indices
from ..sensor_units import angle_factor, pressure_factor

log = logging.getLogger("gatewayd.sim.dbc")


class DbcEmulator:
    steps_plant = False

    def __init__(self, params: Any, bus: can.BusABC | None, plant: Any, *, step_period_s: float,
                 joint_offset: int = 0, config_dir: str = "."):
        self.params = params
        self.bus = bus
        self.plant = plant
        db = load_dbc(params.dbc_path(config_dir), config_dir)
        self.db = db
        self.specs: list[MessageSpec] = [message_spec(db.get_message_by_name(m), db)
                                         for m in params.used_messages()]
        by_name = {s.name: k for k, s in enumerate(self.specs)}
        p_idx = plant_indices([it.name for it in params.pressures], plant, "pressure_names",
                              range(len(params.pressures)))
        j_idx = plant_indices([it.name for it in params.joints], plant, "joint_names",
                              range(joint_offset, joint_offset + len(params.joints)))
        # per message: [(signal, source, index, a, b)] with physical = value · a + b
        self._sources: list[list[tuple[str, str, int, float, float]]] = [[] for _ in self.specs]
        for k, it in enumerate(params.pressures):
            sig = db.get_message_by_name(it.message).get_signal_by_name(it.signal)
            f = pressure_factor(it.unit if it.unit is not None else sig.unit)
            self._sources[by_name[it.message]].append((it.signal, "pressures", p_idx[k], 1.0 / f, 0.0))
        for k, it in enumerate(params.joints):
            sig = db.get_message_by_name(it.message).get_signal_by_name(it.signal)
            f = angle_factor(it.unit if it.unit is not None else sig.unit) * it.sign
            self._sources[by_name[it.message]].append((it.signal, "q_meas", j_idx[k], 1.0 / f, -it.offset / f))
        self.every = [max(1, round(s.period_s / step_period_s)) if s.period_s else 1 for s in self.specs]
        self.counters = [0] * len(self.specs)
        self.steps = 0
        self.sent = 0
        self.send_errors = 0
        self.muted: set[str] = set()
        self.status: dict[str, int] = {}
        self._running = False
        self._lock = threading.Lock()

    def start(self) -> None:
        self._running = True

    def stop(self) -> None:
        self._running = False

    def frames(self, plant: Any) -> list[can.Message]:
        """One frame of every used message from the plant's current values (counters advance)."""
        return [self._frame(k, plant) for k in range(len(self.specs))]

    def _frame(self, k: int, plant: Any) -> can.Message:
        spec = self.specs[k]
        values = {}
        arrays: dict[str, Any] = {}
        for sig, src, i, a, b in self._sources[k]:
            arr = arrays.get(src)
            if arr is None:
                arr = arrays[src] = getattr(plant, src)
            values[sig] = float(arr[i]) * a + b
        data = spec.encode(values, self.counters[k], status=self.status.get(spec.name, 0))
        self.counters[k] = (self.counters[k] + 1) % spec.counter_mod
        return can.Message(arbitration_id=spec.frame_id, data=data, is_extended_id=False)

    def on_step(self, t: float, plant: Any) -> None:
        if not self._running or self.bus is None:
            return
        with self._lock:
            n = self.steps
            self.steps += 1
            for k, spec in enumerate(self.specs):
                if n % self.every[k] or spec.node in self.muted or spec.name in self.muted:
                    continue
                msg = self._frame(k, plant)
                try:
                    self.bus.send(msg, timeout=0.01)
                    self.sent += 1
                except can.CanError:
                    self.send_errors += 1
