"""Simulated CiA 402 drives: answer SYNC with TPDOs computed from a plant.

Each emulated node encodes its TPDOs with the same compiled layouts and unit factors as the
driver (drivers.cia402_frames, gatewayd.units), sends a heartbeat, obeys NMT start/stop/
pre-operational, and sends its event-driven TPDOs on change and at least every 100 ms. The
emulator either produces SYNC itself at the cycle rate (absolute deadlines) or follows an
external SYNC producer.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Any, Callable

import can
import numpy as np

from gatewayd.units import drive_scales

from .cia402 import NodeParams
from .cia402_frames import (
    CURRENT_UNIT, HB_OPERATIONAL, HB_PREOPERATIONAL, HB_STOPPED, HEARTBEAT_BASE, NMT_ID, NMT_PREOP,
    NMT_RESET_COMM, NMT_RESET_NODE, NMT_START, NMT_STOP, SYNC_ID, VELOCITY_UNIT, compile_layout,
    lookup_object, tpdo_cob_id,
)

log = logging.getLogger("gatewayd.sim.cia402")

STATUSWORD_ENABLED = 0x0237          # ready, switched on, operation enabled, voltage, quick stop off
_LIMITS = {"b": (-128, 127), "B": (0, 255), "h": (-32768, 32767), "H": (0, 65535),
           "i": (-2**31, 2**31 - 1), "I": (0, 2**32 - 1)}


class EmulatedDrive:
    """One node: encodes plant values (SI, joint side) into its TPDO frames."""

    def __init__(self, p: NodeParams):
        self.p = p
        self.node_id = p.node_id
        self.scales = drive_scales(
            counts_per_turn=p.counts_per_turn, gear_ratio=p.gear_ratio,
            velocity_unit=p.velocity_unit or VELOCITY_UNIT[p.profile],
            current_unit=CURRENT_UNIT[p.profile], torque_constant=p.torque_constant,
            rated_current_ma=p.rated_current_ma, rated_torque_nm=p.rated_torque,
            direction=p.direction, offset_rad=p.offset)
        self.tpdos = []
        for t in p.effective_tpdos():
            objs = [lookup_object(p.profile, o) for o in t.objects]
            self.tpdos.append((t, compile_layout(t.cob_id or tpdo_cob_id(t.number, p.node_id), objs)))
        self.nmt = HB_OPERATIONAL
        self.statusword = STATUSWORD_ENABLED
        self._last_event: dict[int, tuple[bytes, float]] = {}

    def raw_values(self, q: float, dq: float, tau: float) -> dict[str, float]:
        sc = self.scales
        current = tau / sc.current_to_torque
        return {"position": (q - sc.offset) / sc.position, "velocity": dq / sc.velocity,
                "current": current / sc.current,
                "torque": tau / sc.torque if np.isfinite(sc.torque) else 0.0,
                "statusword": self.statusword, "mode": 10}

    def encode(self, layout, values: dict[str, float]) -> bytes:
        out = []
        for o in layout.objects:
            lo, hi = _LIMITS[o.fmt]
            out.append(min(hi, max(lo, int(round(values[o.quantity])))))
        return layout.struct.pack(*out)

    def frames(self, q: float, dq: float, tau: float, now: float, *, sync: bool) -> list[can.Message]:
        """Frames due now: synchronous TPDOs on SYNC, event TPDOs on change or every 100 ms."""
        if self.nmt != HB_OPERATIONAL:
            return []
        vals = self.raw_values(q, dq, tau)
        msgs = []
        for t, lay in self.tpdos:
            if t.synchronous:
                if sync:
                    msgs.append(can.Message(arbitration_id=lay.cob_id, data=self.encode(lay, vals),
                                            is_extended_id=False))
            else:
                data = self.encode(lay, vals)
                last = self._last_event.get(lay.cob_id)
                if last is None or last[0] != data or now - last[1] >= 0.1:
                    self._last_event[lay.cob_id] = (data, now)
                    msgs.append(can.Message(arbitration_id=lay.cob_id, data=data, is_extended_id=False))
        return msgs

    def on_nmt(self, command: int) -> None:
        if command == NMT_START:
            self.nmt = HB_OPERATIONAL
        elif command == NMT_STOP:
            self.nmt = HB_STOPPED
        elif command in (NMT_PREOP, NMT_RESET_NODE, NMT_RESET_COMM):
            self.nmt = HB_PREOPERATIONAL


class Cia402Emulator:
    """Drives of one bus, fed by a plant exposing ``step()``, ``q_meas``, ``dq_meas``, ``tau_joint_meas``.

    With ``steps_plant`` (the first CiA 402 emulator of a simulation) each SYNC advances the plant
    and then calls ``after_step(t, plant)``; a second emulator on another bus only sends what
    the plant shows when its own SYNC comes.
    """

    def __init__(self, bus: can.BusABC, nodes: list[NodeParams], plant: Any, *, period_s: float,
                 sync: str = "produce", heartbeat_s: float = 0.1,
                 on_step: Callable[[float, Any], None] | None = None, joint_offset: int = 0,
                 steps_plant: bool = True):
        self.bus = bus
        self.steps_plant = steps_plant
        self.after_step = on_step
        self.joint_offset = joint_offset
        self.drives = [EmulatedDrive(n) for n in nodes]
        self.plant = plant
        self.period_s = period_s
        self.sync_mode = sync
        self.heartbeat_s = heartbeat_s
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._next_hb = 0.0
        self.cycles = 0
        self.send_errors = 0
        self.heartbeat_enabled = True
        self._lock = threading.Lock()
        bus.set_filters([{"can_id": NMT_ID, "can_mask": 0x7FF, "extended": False},
                         {"can_id": SYNC_ID, "can_mask": 0x7FF, "extended": False}])

    def start(self) -> None:
        self._threads.append(threading.Thread(target=self._rx_loop, name="emu-rx", daemon=True))
        if self.sync_mode == "produce":
            self._threads.append(threading.Thread(target=self._sync_loop, name="emu-sync", daemon=True))
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=0.01)
        except can.CanError:
            self.send_errors += 1

    def cycle(self, now: float, *, sync_sent: bool) -> None:
        """One SYNC period: step the plant, send the TPDOs, heartbeats when due."""
        with self._lock:
            if self.steps_plant:
                self.plant.step()
            q, dq, tau = self.plant.q_meas, self.plant.dq_meas, self.plant.tau_joint_meas
            for j, d in enumerate(self.drives, start=self.joint_offset):
                for m in d.frames(float(q[j]), float(dq[j]), float(tau[j]), now, sync=sync_sent):
                    self._send(m)
            self.cycles += 1
            if self.steps_plant and self.after_step is not None:
                self.after_step(now, self.plant)
        if self.heartbeat_enabled and now >= self._next_hb:
            self._next_hb = now + self.heartbeat_s
            for d in self.drives:
                self._send(can.Message(arbitration_id=HEARTBEAT_BASE + d.node_id, data=[d.nmt],
                                       is_extended_id=False))

    def on_step(self, t: float, plant: Any) -> None:
        """Nothing to do between SYNCs: TPDOs go out when a SYNC comes."""

    def _sync_loop(self) -> None:
        period_ns = int(self.period_s * 1e9)
        next_ns = time.perf_counter_ns()
        sync = can.Message(arbitration_id=SYNC_ID, data=b"", is_extended_id=False)
        while not self._stop.is_set():
            next_ns += period_ns
            self._send(sync)
            self.cycle(time.time(), sync_sent=True)
            delay = next_ns - time.perf_counter_ns()
            if delay > 0:
                time.sleep(delay * 1e-9)
            elif delay < -10 * period_ns:      # far behind (machine stalled): do not burst
                next_ns = time.perf_counter_ns()

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(0.05)
            except can.CanError:
                time.sleep(0.05)
                continue
            if msg is None:
                continue
            if msg.arbitration_id == NMT_ID and len(msg.data) == 2:
                cmd, node = msg.data[0], msg.data[1]
                for d in self.drives:
                    if node in (0, d.node_id):
                        d.on_nmt(cmd)
            elif msg.arbitration_id == SYNC_ID and self.sync_mode == "follow":
                self.cycle(time.time(), sync_sent=True)
