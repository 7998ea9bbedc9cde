"""Simulated CiA 402 drives: CANopen slaves that answer SYNC with TPDOs computed from a plant.

Each emulated node is a ``canopen.LocalNode`` loaded from the project's EDS of its profile
(config/devices/gatewayd-epos4.eds, gatewayd-elmo.eds; generic nodes use the Elmo one): its SDO
server answers the daemon's requests (0x600+n, fed from the emulator's receive loop), and the
motor-data objects are filled from the node's config, so SDO reads and TPDO encoding agree. The
TPDOs are sent **as currently mapped in the object dictionary** (0x1800..0x1803, 0x1A00..0x1A03):
a mapping change recompiles the node's ``struct`` layouts once (drivers.cia402_frames), the
per-SYNC path only packs. Mapping writes are checked like a real slave does (PDO invalid first,
0x1Axx:00 = 0 before entries, mappable objects of the right size, ≤ 64 bits, the profile's
transmission types): see :func:`pdo_mapping_guard`.

A node sends a heartbeat at the period of its 0x1017, obeys NMT start/stop/pre-operational/reset
(boot-up message on reset), sends an EMCY (0x80+n) when it enters or leaves a fault
(:meth:`Cia402Emulator.fault` / :meth:`Cia402Emulator.clear_fault`, or a statusword set to a
fault state), and sends its event-driven TPDOs on change and at least every 100 ms. The emulator
either produces SYNC itself at the cycle rate (absolute deadlines) or follows an external one.

``preconfigured=True`` (default) starts every node operational with its TPDOs mapped as its config
says (a drive commissioned beforehand); ``preconfigured=False`` starts it pre-operational with
the EDS factory mapping, for a daemon that configures it (``configure: true``).
"""
from __future__ import annotations

import functools
import importlib.resources
import io
import logging
import math
import threading
import time
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Callable

import can
import canopen
from canopen.objectdictionary import eds as _eds
from canopen.sdo import SdoAbortedError

from gatewayd.canio import MAX_BATCH, Frame, frame_io
from gatewayd.units import drive_scales

from .params import NodeParams
from .frames import (
    CURRENT_UNIT, EMCY_BASE, HB_BOOTUP, HB_OPERATIONAL, HB_PREOPERATIONAL, HB_STOPPED,
    HEARTBEAT_BASE, HEARTBEAT_PRODUCER, NMT_ID, NMT_PREOP, NMT_RESET_COMM, NMT_RESET_NODE,
    NMT_START, NMT_STOP, PDO_COB_INVALID, PDO_COB_NO_RTR, PROFILES, RATED_TORQUE_UNIT,
    SDO_REQUEST_BASE, SYNC_ID, TPDO_COMM_BASE, TPDO_MAP_BASE, TRANSMISSION_TYPES, VELOCITY_UNIT,
    PdoLayout, encode_emcy, layout_from_mapping, lookup_object, split_mapping_entry,
    statusword_state, tpdo_cob_id,
)

log = logging.getLogger("gatewayd.sim.cia402")

STATUSWORD_ENABLED = 0x0237          # ready, switched on, operation enabled, voltage, quick stop off
STATUSWORD_FAULT = 0x0218            # fault (bit 3), voltage enabled, remote
_LIMITS = {"b": (-128, 127), "B": (0, 255), "h": (-32768, 32767), "H": (0, 65535),
           "i": (-2**31, 2**31 - 1), "I": (0, 2**32 - 1)}
EDS_FILES = {"epos4": "gatewayd-epos4.eds", "elmo": "gatewayd-elmo.eds", "generic": "gatewayd-elmo.eds"}
_FAULT_STATES = ("fault", "fault_reaction_active")

# SDO abort codes (CiA 301) of the mapping checks
ABORT_CANNOT_MAP = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_VALUE_RANGE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022
ABORT_NOT_IN_OD = 0x06020000


@functools.lru_cache(maxsize=None)
def eds_text(profile: str) -> str:
    """The project's EDS of a profile (package data gatewayd.setups/devices)."""
    res = importlib.resources.files("gatewayd.setups") / "devices" / EDS_FILES[profile]
    return res.read_text(encoding="utf-8")


def make_local_node(profile: str, node_id: int) -> canopen.LocalNode:
    """A ``canopen.LocalNode`` with the object dictionary of the profile's EDS."""
    od = _eds.import_eds(io.StringIO(eds_text(profile)), node_id)
    return canopen.LocalNode(node_id, od)


def _od_var(node: canopen.LocalNode, index: int, sub: int):
    obj = node.object_dictionary[index]
    return obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]


def od_get(node: canopen.LocalNode, index: int, sub: int = 0) -> Any:
    """A value of a LocalNode's object dictionary (stored value, else DCF/EDS value, else default)."""
    return _od_var(node, index, sub).decode_raw(node.get_data(index, sub))


def od_put(node: canopen.LocalNode, index: int, sub: int, value: Any) -> None:
    """Store a value without the SDO write checks and callbacks (the device's own doing)."""
    node.data_store.setdefault(index, {})[sub] = _od_var(node, index, sub).encode_raw(value)


def pdo_mapping_guard(node: canopen.LocalNode, *, transmission_types: tuple[int, ...] | None = None,
                      on_change: Callable[[], None] | None = None):
    """A LocalNode write callback that refuses the TPDO writes a real slave refuses (SDO abort):

    * 0x1Axx entries or count while the TPDO is valid (0x18xx:01 bit 31 clear): 0x08000022;
    * 0x1Axx entries while 0x1Axx:00 != 0: 0x08000022;
    * an entry naming a missing object (0x06020000), an object that is not PDO-mappable, only
      RPDO-mappable (access ``rww``/``wo``) or of another size (0x06040041);
    * 0x1Axx:00 = n over the entries' total of 64 bits (0x06040042) or over 8 (0x06090030);
    * a transmission type outside ``transmission_types`` (0x06090030);
    * a new COB-ID while the PDO stays valid (0x06090030).

    ``on_change`` is called (before the value is stored) for every accepted TPDO write."""
    def u32(index: int, sub: int) -> int:
        return int.from_bytes(node.get_data(index, sub), "little")

    def check(index: int, subindex: int, od: Any, data: bytes) -> None:
        if TPDO_MAP_BASE <= index < TPDO_MAP_BASE + 0x200:
            comm = index - TPDO_MAP_BASE + TPDO_COMM_BASE
            if comm in node.object_dictionary and not u32(comm, 1) & PDO_COB_INVALID:
                raise SdoAbortedError(ABORT_DEVICE_STATE)
            if subindex == 0:
                n = data[0]
                if n > 8:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
                bits = sum(u32(index, k) & 0xFF for k in range(1, n + 1))
                if bits > 64:
                    raise SdoAbortedError(ABORT_PDO_LENGTH)
            else:
                if int.from_bytes(node.get_data(index, 0), "little"):
                    raise SdoAbortedError(ABORT_DEVICE_STATE)
                entry = int.from_bytes(data, "little")
                if entry:
                    mi, ms, mbits = split_mapping_entry(entry)
                    if mi not in node.object_dictionary:
                        raise SdoAbortedError(ABORT_NOT_IN_OD)
                    obj = node.object_dictionary[mi]
                    if not isinstance(obj, canopen.objectdictionary.ODVariable):
                        if ms not in obj:
                            raise SdoAbortedError(ABORT_CANNOT_MAP)
                        obj = obj[ms]
                    # "rww" (written by RPDOs) and "wo" objects cannot go into a TPDO
                    if not obj.pdo_mappable or obj.access_type in ("wo", "rww") \
                            or len(obj) != mbits:
                        raise SdoAbortedError(ABORT_CANNOT_MAP)
            if on_change is not None:
                on_change()
        elif TPDO_COMM_BASE <= index < TPDO_COMM_BASE + 0x200:
            value = int.from_bytes(data, "little")
            if subindex == 1:
                old = u32(index, 1)
                if not old & PDO_COB_INVALID and not value & PDO_COB_INVALID \
                        and (old ^ value) & 0x1FFFFFFF:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
            elif subindex == 2 and transmission_types is not None and value not in transmission_types:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if on_change is not None:
                on_change()
    return check


@dataclass(frozen=True)
class EmulatedTpdo:
    """A TPDO as mapped in the node's object dictionary."""

    number: int
    transmission: int

    @property
    def synchronous(self) -> bool:
        return 0 <= self.transmission <= 240

    @property
    def every(self) -> int:
        return max(1, self.transmission) if self.synchronous else 1


class EmulatedDrive:
    """One node: a LocalNode (SDO server, object dictionary) that encodes plant values (SI, joint
    side) into its TPDO frames as currently mapped."""

    def __init__(self, p: NodeParams, *, preconfigured: bool = True, heartbeat_s: float = 0.1):
        self.p = p
        self.node_id = p.node_id
        self.profile = p.profile
        self.scales = drive_scales(
            counts_per_turn=p.counts_per_turn, gear_ratio=p.gear_ratio,
            velocity_unit=p.velocity_unit or VELOCITY_UNIT[p.profile],
            current_unit=CURRENT_UNIT[p.profile], torque_constant=p.torque_constant,
            rated_current_ma=p.rated_current_ma, rated_torque_nm=p.rated_torque,
            direction=p.direction, offset_rad=p.offset)
        self.node = make_local_node(p.profile, p.node_id)
        self._fill_motor_data()
        self.heartbeat_s = heartbeat_s
        self.next_hb = 0.0
        od_put(self.node, HEARTBEAT_PRODUCER, 0, int(round(heartbeat_s * 1e3)))
        if preconfigured:
            self._map_from_params()
        self.nmt = HB_OPERATIONAL if preconfigured else HB_PREOPERATIONAL
        self.statusword = STATUSWORD_ENABLED
        self.sdo_enabled = True              # False: the node ignores SDO requests (tests)
        self.sdo_drop: tuple[int, int] = (0, 0)   # (skip, drop): answer `skip` more, then ignore `drop` (tests)
        self.tpdos: list[tuple[EmulatedTpdo, PdoLayout]] = []
        self._mapping_changed = True
        self._sync_n = 0
        self._last_event: dict[int, tuple[bytes, float]] = {}
        self._last_vals: dict[str, float] = {}
        self._plans: dict[int, tuple] = {}          # layout → its encode plan (quantity, lo, hi)
        self._fault_announced = False
        self._vocab = {(o.index, o.sub): o for o in PROFILES[p.profile].values()}
        self.node.add_write_callback(pdo_mapping_guard(
            self.node, transmission_types=TRANSMISSION_TYPES.get(p.profile),
            on_change=self._on_mapping_change))
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self._compile()

    # -- object dictionary ------------------------------------------------------------------
    def _fill_motor_data(self) -> None:
        """Motor-data objects from the config, so the SDO reads agree with the encoding."""
        p, n = self.p, self.node
        kt = p.torque_constant
        rated_ma = p.rated_current_ma or (p.rated_torque / kt * 1e3 if p.rated_torque else None)
        if self.profile == "epos4":
            if rated_ma:
                od_put(n, 0x3001, 1, int(round(rated_ma)))
            else:                            # the EDS default; 0x6076 follows from it
                rated_ma = od_get(n, 0x3001, 1)
            od_put(n, 0x3001, 5, int(round(kt * 1e6)))                    # µN·m/A
            od_put(n, 0x3010, 1, int(round(p.counts_per_turn / 4)))       # pulses: counts / 4
            g = Fraction(p.gear_ratio).limit_denominator(10000)
            od_put(n, 0x3003, 1, g.numerator)
            od_put(n, 0x3003, 2, g.denominator)
        elif rated_ma:
            od_put(n, 0x6075, 0, int(round(rated_ma)))
        rated_nm = p.rated_torque or (rated_ma * 1e-3 * kt if rated_ma else None)
        if rated_nm:
            unit = {"mNm": 1e3, "uNm": 1e6}[RATED_TORQUE_UNIT[self.profile]]
            od_put(n, 0x6076, 0, int(round(rated_nm * unit)))

    def _map_from_params(self) -> None:
        """The config's TPDOs, as if commissioned beforehand; the others invalid."""
        n = self.node
        configured = {t.number: t for t in self.p.effective_tpdos()}
        for number in range(1, 5):
            comm, mapi = TPDO_COMM_BASE + number - 1, TPDO_MAP_BASE + number - 1
            if comm not in n.object_dictionary:
                continue
            keep = od_get(n, comm, 1) & PDO_COB_NO_RTR
            t = configured.get(number)
            if t is None:
                od_put(n, comm, 1, (od_get(n, comm, 1) | PDO_COB_INVALID))
                continue
            objs = [lookup_object(self.profile, o) for o in t.objects]
            od_put(n, comm, 1, (t.cob_id or tpdo_cob_id(number, self.node_id)) | keep)
            od_put(n, comm, 2, t.transmission)
            for k, o in enumerate(objs, start=1):
                od_put(n, mapi, k, o.mapping_entry)
            od_put(n, mapi, 0, len(objs))

    def _on_mapping_change(self) -> None:
        self._mapping_changed = True

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes, **_: Any) -> None:
        if index == HEARTBEAT_PRODUCER:
            self.heartbeat_s = int.from_bytes(data, "little") * 1e-3
            self.next_hb = 0.0

    def _on_read(self, index: int, subindex: int, od: Any, **_: Any) -> Any:
        """Process values (statusword, actual values) come from the plant, not the store."""
        if index == 0x6041:
            return self.statusword
        o = self._vocab.get((index, subindex))
        if o is None:
            return None
        lo, hi = _LIMITS[o.fmt]
        return min(hi, max(lo, int(round(self._last_vals.get(o.quantity, 0)))))

    def _compile(self) -> None:
        """Layouts of the valid TPDOs from 0x18xx/0x1Axx (on mapping change only)."""
        self._mapping_changed = False
        n = self.node
        tpdos = []
        for number in range(1, 5):
            comm, mapi = TPDO_COMM_BASE + number - 1, TPDO_MAP_BASE + number - 1
            if comm not in n.object_dictionary:
                continue
            cob = od_get(n, comm, 1)
            if cob & PDO_COB_INVALID:
                continue
            count = od_get(n, mapi, 0)
            entries = [od_get(n, mapi, k) for k in range(1, count + 1)]
            try:
                lay = layout_from_mapping(self.profile, cob & 0x7FF, [e for e in entries if e])
            except ValueError as e:
                log.warning("node %d TPDO%d not sent: %s", self.node_id, number, e)
                continue
            tpdos.append((EmulatedTpdo(number, od_get(n, comm, 2)), lay))
        self.tpdos = tpdos
        self._sched = [(lay, t.synchronous, t.every, t.transmission) for t, lay in tpdos]
        self._plans.clear()
        self._last_event.clear()

    # -- plant → frames ---------------------------------------------------------------------
    def raw_values(self, q: float, dq: float, tau: float) -> dict[str, float]:
        sc = self.scales
        current = tau / sc.current_to_torque
        return {"position": (q - sc.offset) / sc.position, "velocity": dq / sc.velocity,
                "current": current / sc.current,
                "torque": tau / sc.torque if math.isfinite(sc.torque) else 0.0,
                "statusword": self.statusword, "mode": 10, "other": 0}

    def encode(self, layout, values: dict[str, float]) -> bytes:
        """The layout's frame of ``values`` (raw units), each object rounded and saturated."""
        plan = self._plans.get(id(layout))
        if plan is None or plan[0] is not layout:
            plan = self._plans[id(layout)] = (layout, tuple((o.quantity, *_LIMITS[o.fmt])
                                                            for o in layout.objects))
        return layout.struct.pack(*[min(hi, max(lo, int(round(values[k])))) for k, lo, hi in plan[1]])

    def frames(self, q: float, dq: float, tau: float, now: float, *, sync: bool) -> list[Frame]:
        """Frames due now: synchronous TPDOs on (every n-th) SYNC, event TPDOs on change or every
        100 ms."""
        if self._mapping_changed:
            self._compile()
        vals = self.raw_values(q, dq, tau)
        self._last_vals = vals
        if sync:
            self._sync_n += 1
        if self.nmt != HB_OPERATIONAL:
            return []
        msgs = []
        for lay, synchronous, every, transmission in self._sched:
            if synchronous:
                if sync and self._sync_n % every == 0:
                    data = self.encode(lay, vals)
                    if transmission == 0:            # acyclic synchronous: on change only
                        last = self._last_event.get(lay.cob_id)
                        if last is not None and last[0] == data:
                            continue
                        self._last_event[lay.cob_id] = (data, now)
                    msgs.append(Frame(lay.cob_id, data))
            else:
                data = self.encode(lay, vals)
                last = self._last_event.get(lay.cob_id)
                if last is None or last[0] != data or now - last[1] >= 0.1:
                    self._last_event[lay.cob_id] = (data, now)
                    msgs.append(Frame(lay.cob_id, data))
        return msgs

    # -- NMT, faults --------------------------------------------------------------------------
    def on_nmt(self, command: int) -> list[can.Message]:
        """Apply an NMT command; returns the frames it causes (boot-up after a reset)."""
        if command == NMT_START:
            self.nmt = HB_OPERATIONAL
        elif command == NMT_STOP:
            self.nmt = HB_STOPPED
        elif command == NMT_PREOP:
            self.nmt = HB_PREOPERATIONAL
        elif command in (NMT_RESET_NODE, NMT_RESET_COMM):
            self.nmt = HB_PREOPERATIONAL
            return [can.Message(arbitration_id=HEARTBEAT_BASE + self.node_id, data=[HB_BOOTUP],
                                is_extended_id=False)]
        return []

    def set_fault(self, code: int, register: int, manufacturer: bytes = b"\0" * 5) -> can.Message:
        """Enter the fault state; the EMCY frame to send (error register bit 0 always set)."""
        register |= 0x01
        self.statusword = STATUSWORD_FAULT
        od_put(self.node, 0x1001, 0, register)
        self._fault_announced = True
        return can.Message(arbitration_id=EMCY_BASE + self.node_id,
                           data=encode_emcy(code, register, manufacturer), is_extended_id=False)

    def reset_fault(self) -> can.Message:
        """Leave the fault state (operation enabled again); the "error reset" EMCY to send."""
        self.statusword = STATUSWORD_ENABLED
        od_put(self.node, 0x1001, 0, 0)
        self._fault_announced = False
        return can.Message(arbitration_id=EMCY_BASE + self.node_id, data=encode_emcy(0, 0),
                           is_extended_id=False)

    def emcy_due(self) -> can.Message | None:
        """An EMCY for a fault entered (or left) by setting the statusword directly."""
        faulted = statusword_state(self.statusword) in _FAULT_STATES
        if faulted == self._fault_announced:
            return None
        self._fault_announced = faulted
        od_put(self.node, 0x1001, 0, 0x01 if faulted else 0)
        return can.Message(arbitration_id=EMCY_BASE + self.node_id,
                           data=encode_emcy(0x1000, 0x01) if faulted else encode_emcy(0, 0),
                           is_extended_id=False)


class _EmulatorBus:
    """What the emulator-side ``canopen.Network`` sends through: the emulator's bus. Heartbeats are
    the emulator's own (0x1017 of each node), so canopen's periodic heartbeat task is a no-op."""

    channel_info = "gatewayd emulator"

    def __init__(self, send: Callable[[can.Message], None]):
        self._send = send

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send(msg)

    def send_periodic(self, *args: Any, **kwargs: Any) -> "_NoTask":
        return _NoTask()


class _NoTask:
    def stop(self) -> None:
        pass

    def modify_data(self, msg: can.Message) -> None:
        pass


class Cia402Emulator:
    """Drives of one bus, fed by a plant exposing ``step()``, ``q_meas``, ``dq_meas``, ``tau_joint_meas``.

    With ``steps_plant`` (the first CiA 402 emulator of a simulation) each SYNC advances the plant,
    calls ``before_send(t, plant)`` (observers of the step: ground truth), sends SYNC and TPDOs,
    then calls ``after_step(t, plant)`` (the emulators of further buses); a second emulator on
    another bus only sends what the plant shows when its own SYNC comes.
    """

    def __init__(self, bus: can.BusABC, nodes: list[NodeParams], plant: Any, *, period_s: float,
                 sync: str = "produce", heartbeat_s: float = 0.1,
                 on_step: Callable[[float, Any], None] | None = None, joint_offset: int = 0,
                 steps_plant: bool = True, preconfigured: bool = True):
        self.bus = bus
        self.steps_plant = steps_plant
        self.after_step = on_step
        self.before_send: Callable[[float, Any], None] | None = None
        self.joint_offset = joint_offset
        self.preconfigured = preconfigured
        self.drives = [EmulatedDrive(n, preconfigured=preconfigured, heartbeat_s=heartbeat_s)
                       for n in nodes]
        self._by_id = {d.node_id: d for d in self.drives}
        self.plant = plant
        self.period_s = period_s
        self.sync_mode = sync
        self.heartbeat_s = heartbeat_s
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.cycles = 0
        self.send_errors = 0
        self.sdo_requests = 0
        self.rx_errors = 0                   # received frames that raised in their handler
        self._sync_frame = Frame(SYNC_ID, b"")
        self.heartbeat_enabled = True
        self._lock = threading.Lock()
        # the CANopen side: one Network (no Notifier) holding every node's LocalNode
        self.io = frame_io(bus)              # batch receive, cheap send (gatewayd.canio)
        self.network = canopen.Network(_EmulatorBus(self._send))
        for d in self.drives:
            self.network[d.node_id] = d.node
        ids = [NMT_ID, SYNC_ID] + [SDO_REQUEST_BASE + d.node_id for d in self.drives]
        self.io.accept_only(ids)             # (udp_multicast: its drain skips our own TPDOs)

    def drive(self, node_id: int) -> EmulatedDrive:
        return self._by_id[node_id]

    def start(self) -> None:
        if not self.preconfigured:                    # power-on: boot-up, then pre-operational
            for d in self.drives:
                self._send(can.Message(arbitration_id=HEARTBEAT_BASE + d.node_id, data=[HB_BOOTUP],
                                       is_extended_id=False))
        # one thread holds the GIL on the hot path: the SYNC producer also reads the bus between
        # cycles (NMT, SDO, and our own frames that multicast loops back); a follower reads in
        # its receive thread and runs its cycles there
        if self.sync_mode == "produce" and self.steps_plant:
            self._threads.append(threading.Thread(target=self._sync_loop, name="emu-sync", daemon=True))
        elif self.sync_mode == "follow":
            self._threads.append(threading.Thread(target=self._rx_loop, name="emu-rx", daemon=True))
        # else: a SYNC producer on a further bus that does not step the plant is driven by the
        # stepping emulator (on_step), so that every bus's SYNC follows the same plant step in
        # the same thread
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self.io.close()

    def _send(self, msg: Any) -> None:
        try:
            self.io.send_frame(msg)
        except can.CanError:
            self.send_errors += 1

    # -- faults (tests) ---------------------------------------------------------------------
    def fault(self, node_id: int, code: int = 0x1000, register: int = 0x01,
              manufacturer: bytes = b"\0" * 5) -> None:
        """Put a drive into fault: statusword fault, 0x1001 = register | 1, EMCY (code, register)."""
        with self._lock:
            msg = self.drive(node_id).set_fault(code, register, manufacturer)
        self._send(msg)

    def clear_fault(self, node_id: int) -> None:
        """Fault reset: statusword operation enabled, 0x1001 = 0, EMCY 0x0000 (error reset)."""
        with self._lock:
            msg = self.drive(node_id).reset_fault()
        self._send(msg)

    # -- cycle ----------------------------------------------------------------------------------
    def cycle(self, now: float, *, sync_sent: bool, sync_frame: Any = None) -> None:
        """One SYNC period: step the plant, send the TPDOs, EMCYs and heartbeats when due.

        With ``sync_frame`` (this emulator produces SYNC) the SYNC goes out right before the
        TPDOs it triggers, after the plant step: the daemon sees SYNC and TPDOs as one burst,
        as on a real bus where the drives answer within microseconds. The step's observers
        (``before_send``) run before the burst, so that the simulator's own work is done when
        the daemon's begins (on a robot the drives do not share the PC's cores)."""
        out: list[Any] = []
        with self._lock:
            if self.steps_plant:
                self.plant.step()
            q, dq, tau = self.plant.q_meas, self.plant.dq_meas, self.plant.tau_joint_meas
            for j, d in enumerate(self.drives, start=self.joint_offset):
                em = d.emcy_due()
                if em is not None:
                    out.append(em)
                out += d.frames(float(q[j]), float(dq[j]), float(tau[j]), now, sync=sync_sent)
            self.cycles += 1
        if sync_frame is not None:
            out.insert(0, sync_frame)
        if self.heartbeat_enabled:
            for d in self.drives:
                if d.heartbeat_s > 0 and now >= d.next_hb:
                    d.next_hb = now + d.heartbeat_s
                    out.append(Frame(HEARTBEAT_BASE + d.node_id, bytes((d.nmt,))))
        if self.steps_plant and self.before_send is not None:
            self.before_send(now, self.plant)
        self.send_errors += self.io.send_frames(out)       # one burst (one sendmmsg on udp_multicast)
        if self.steps_plant and self.after_step is not None:
            self.after_step(now, self.plant)

    def on_step(self, t: float, plant: Any) -> None:
        """After the plant stepped (in the stepping emulator's thread): a SYNC producer that does
        not step the plant sends its bus's SYNC and TPDOs now and reads its bus; a follower
        waits for its SYNC."""
        if self.sync_mode == "produce" and not self.steps_plant and not self._stop.is_set():
            self._drain()
            self.cycle(t, sync_sent=True, sync_frame=self._sync_frame)

    def _sync_loop(self) -> None:
        period_ns = int(self.period_s * 1e9)
        next_ns = time.perf_counter_ns()
        sync = self._sync_frame
        while not self._stop.is_set():
            next_ns += period_ns
            # the bus is read before the cycle, not after it: what the drives hear (their own
            # frames looped back on udp_multicast, SDO, NMT) waits at most one period, and the
            # time right after the TPDOs — when the daemon turns them into samples — stays free
            self._drain()
            self.cycle(time.time(), sync_sent=True, sync_frame=sync)
            delay = next_ns - time.perf_counter_ns()
            if delay > 0:
                time.sleep(delay * 1e-9)
            elif delay < -10 * period_ns:      # far behind (machine stalled): do not burst
                next_ns = time.perf_counter_ns()

    def _drain(self) -> None:
        """Handle every frame queued on the bus, without waiting."""
        try:
            while True:
                batch = self.io.read(0.0)
                for msg in batch:
                    self._on_frame(msg)
                if len(batch) < MAX_BATCH:
                    return
        except can.CanError:
            return

    def _on_sdo(self, msg: can.Message) -> None:
        d = self._by_id.get(msg.arbitration_id - SDO_REQUEST_BASE)
        if d is None or not d.sdo_enabled or len(msg.data) != 8:
            return
        self.sdo_requests += 1
        skip, drop = d.sdo_drop
        if msg.data[0] == 0x80:          # an abort expects no response: neither answered nor lost
            pass
        elif skip > 0:
            d.sdo_drop = (skip - 1, drop)
        elif drop > 0:                   # a lost response (a bus or a machine under load)
            d.sdo_drop = (0, drop - 1)
            return
        with self._lock:                 # atomic against the cycle (mapping changes, values)
            self.network.notify(msg.arbitration_id, bytes(msg.data), msg.timestamp)

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            try:
                batch = self.io.read(0.05)
            except can.CanError:
                time.sleep(0.05)
                continue
            for msg in batch:
                self._on_frame(msg)

    def _on_frame(self, msg: Any) -> None:
        """One received frame; a frame the handlers choke on is counted, never fatal."""
        try:
            self._handle(msg)
        except Exception as e:          # e.g. a malformed SDO request inside canopen's server
            self.rx_errors += 1
            log.warning("emulator: frame 0x%03X %s not handled: %s", msg.arbitration_id,
                        bytes(msg.data).hex(), e)

    def _handle(self, msg: Any) -> None:
        if msg.is_extended_id or msg.is_remote_frame:
            return
        aid = msg.arbitration_id
        if aid == NMT_ID and len(msg.data) == 2:
            cmd, node = msg.data[0], msg.data[1]
            out = []
            with self._lock:
                for d in self.drives:
                    if node in (0, d.node_id):
                        out += d.on_nmt(cmd)
            for m in out:
                self._send(m)
        elif aid == SYNC_ID and self.sync_mode == "follow":
            self.cycle(time.time(), sync_sent=True)
        elif SDO_REQUEST_BASE < aid <= SDO_REQUEST_BASE + 0x7F:
            self._on_sdo(msg)
