"""Start-up of CiA 402 drives over SDO and NMT, with the ``canopen`` library.

The 1 kHz receive path never goes through ``canopen`` (its PDO decoding costs ~50× a precompiled
``struct``); start-up does, once, from a dedicated thread that :class:`Cia402Driver.start` runs
when a source sets ``configure: true``. Per node, in order (docs/canopen.md):

1. probe: SDO upload of 0x1000 device type (retried while the bus is not open yet), then the
   0x1018 identity; a node that does not answer is reported ``failed`` and left untouched;
2. NMT pre-operational;
3. the motor data the unit conversion needs (EPOS4 0x3001:01/:05, 0x3010:01, 0x3003:01/:02,
   0x6076; Elmo/generic 0x6075, 0x6076), cross-checked against the config: a difference of more
   than 1 % is a warning, and the config value is used unless the node sets ``trust_device``;
4. the TPDOs of the config, remapped by SDO (invalidate 0x18xx:01 → :02 transmission type →
   :03 inhibit → 0x1Axx:00 = 0 → entries → 0x1Axx:00 = n → COB-ID valid); TPDOs 1..4 that the
   config does not list are invalidated (bus budget);
5. 0x1017 heartbeat producer time;
6. NMT start (also after a failure past step 2, so that a node is never left pre-operational).

``canopen.Network`` runs without its Notifier: it sends through :class:`PortBus` (the driver's
BusPort) and the driver feeds the 0x580+n responses it receives to :meth:`Cia402Setup.on_frame`.
"""
from __future__ import annotations

import logging
import struct
import threading
import time
from dataclasses import dataclass, field, fields
from typing import Any, Callable

import can
import canopen
from canopen.objectdictionary import ObjectDictionary
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from gatewayd.errors import SetupError
from gatewayd.units import rated_torque_from_object

from .frames import (
    HEARTBEAT_PRODUCER, NMT_PREOP, NMT_START, PDO_COB_INVALID, PDO_COB_NO_RTR, RATED_TORQUE_UNIT,
    SDO_RESPONSE_BASE, TPDO_COMM_BASE, TPDO_MAP_BASE, lookup_object, tpdo_cob_id,
)

log = logging.getLogger("gatewayd.cia402.setup")

#: CiA 301 vendor ids, for the identity cross-check of a profile
VENDOR_IDS = {"epos4": (0x000000FB, "maxon"), "elmo": (0x0000009A, "Elmo")}
CIA402_DEVICE_TYPE = 402          # low 16 bits of 0x1000
TOLERANCE = 0.01                  # motor data cross-check: relative difference that warns


class SetupFailed(SetupError):
    """A step of the start-up could not be done (the message is the health reason)."""


class BusUnavailable(SetupFailed):
    """Nothing can be sent on the bus (not open, e.g. log replay): the other nodes fail alike."""


class PortBus:
    """The part of a python-can bus that ``canopen.Network`` uses, over a driver's BusPort."""

    def __init__(self, port: Any):
        self.port = port
        self.channel_info = f"gatewayd bus {getattr(port, 'name', '?')}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.port.send(msg)

    def send_periodic(self, *args: Any, **kwargs: Any) -> Any:
        raise can.CanOperationError("no periodic transmission over a gatewayd BusPort")


# -- motor data -----------------------------------------------------------------------------------
@dataclass
class MotorData:
    """What the conversion needs of a motor, in config units (NodeParams)."""

    counts_per_turn: float | None = None     # position increments per motor turn (quadrature)
    gear_ratio: float | None = None
    torque_constant: float | None = None     # N·m/A
    rated_current_ma: float | None = None    # mA
    rated_torque: float | None = None        # N·m at the motor

    @classmethod
    def of_config(cls, p: Any) -> "MotorData":
        return cls(p.counts_per_turn, p.gear_ratio, p.torque_constant, p.rated_current_ma,
                   p.rated_torque)

    def as_dict(self) -> dict[str, float | None]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


MOTOR_FIELDS = tuple(f.name for f in fields(MotorData))


@dataclass(frozen=True)
class SdoRead:
    index: int
    sub: int
    fmt: str            # struct code of the object
    what: str
    required: bool = True

    @property
    def key(self) -> str:
        return f"0x{self.index:04X}:{self.sub:02X}"


#: the motor-data objects read per profile (../shared/notes/canopen.md)
MOTOR_READS: dict[str, tuple[SdoRead, ...]] = {
    "epos4": (SdoRead(0x3001, 1, "I", "nominal current (mA)"),
              SdoRead(0x3001, 5, "I", "torque constant (µN·m/A)"),
              SdoRead(0x3010, 1, "I", "encoder pulses per turn"),
              SdoRead(0x3003, 1, "I", "gear numerator"),
              SdoRead(0x3003, 2, "I", "gear denominator"),
              SdoRead(0x6076, 0, "I", "motor rated torque (µN·m)", required=False)),
    "elmo": (SdoRead(0x6075, 0, "I", "motor rated current (mA)"),
             SdoRead(0x6076, 0, "I", "motor rated torque (mN·m)")),
    "generic": (SdoRead(0x6075, 0, "I", "motor rated current (mA)", required=False),
                SdoRead(0x6076, 0, "I", "motor rated torque (mN·m)", required=False)),
}


def device_motor_data(profile: str, raw: dict[tuple[int, int], int]) -> MotorData:
    """Motor data from raw SDO values (zero means "not set" on these devices)."""
    def v(index: int, sub: int = 0) -> int | None:
        x = raw.get((index, sub))
        return x if x else None

    md = MotorData()
    if profile == "epos4":
        nominal, kt, pulses = v(0x3001, 1), v(0x3001, 5), v(0x3010, 1)
        num, den = v(0x3003, 1), v(0x3003, 2)
        md.rated_current_ma = float(nominal) if nominal else None
        md.torque_constant = kt * 1e-6 if kt else None
        md.counts_per_turn = 4.0 * pulses if pulses else None      # quadrature: 4 × pulses
        md.gear_ratio = num / den if num and den else None
        t = v(0x6076)
        if t:
            md.rated_torque = rated_torque_from_object(t, RATED_TORQUE_UNIT[profile])
        elif nominal and kt:
            md.rated_torque = nominal * 1e-3 * kt * 1e-6
    else:
        rc, t = v(0x6075), v(0x6076)
        md.rated_current_ma = float(rc) if rc else None
        md.rated_torque = rated_torque_from_object(t, RATED_TORQUE_UNIT[profile]) if t else None
    return md


@dataclass
class Reconciled:
    used: MotorData
    source: dict[str, str]               # field → "config" | "device"
    mismatches: list[str]                # messages of the fields off by more than the tolerance
    notes: list[str]


def reconcile(config: MotorData, device: MotorData, *, trust_device: bool = False,
              tolerance: float = TOLERANCE) -> Reconciled:
    """Config values are the fallback when the device gave none and the cross-check otherwise:
    a relative difference above ``tolerance`` is a mismatch; the config value is used unless
    ``trust_device``. A value only the device has is used (nothing to check it against)."""
    used = MotorData()
    source: dict[str, str] = {}
    mismatches: list[str] = []
    notes: list[str] = []
    for f in MOTOR_FIELDS:
        c, d = getattr(config, f), getattr(device, f)
        if d is None:
            val, src = c, "config"
        elif c is None:
            val, src = d, "device"
            notes.append(f"{f}: not configured, device value {d:.6g} used")
        else:
            rel = (d - c) / c
            val, src = (d, "device") if trust_device else (c, "config")
            if abs(rel) > tolerance:
                mismatches.append(f"{f}: device {d:.6g} vs config {c:.6g} ({rel * 100:+.1f} %), "
                                  + ("device value used (trust_device)" if trust_device
                                     else "config value used"))
        setattr(used, f, val)
        source[f] = src
    return Reconciled(used, source, mismatches, notes)


# -- reports ----------------------------------------------------------------------------------------
@dataclass
class NodeSetupReport:
    node_id: int
    name: str
    status: str = "pending"              # pending | running | ok | failed: <reason>
    degraded: bool = False               # a warning that makes the decoded data doubtful
    warnings: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    device_type: int | None = None
    identity: dict[str, int] = field(default_factory=dict)
    raw: dict[str, int] = field(default_factory=dict)          # "0x3001:05" → raw SDO value
    config: MotorData = field(default_factory=MotorData)
    device: MotorData = field(default_factory=MotorData)
    used: MotorData = field(default_factory=MotorData)
    source: dict[str, str] = field(default_factory=dict)
    remapped: list[int] = field(default_factory=list)          # TPDO numbers written
    disabled: list[int] = field(default_factory=list)          # TPDO numbers invalidated
    heartbeat_producer_ms: int | None = None
    sdo_retried: int = 0                 # requests sent again after a timeout (not the probe's)
    duration_s: float | None = None

    @property
    def failed(self) -> bool:
        return self.status.startswith("failed")

    def warn(self, msg: str, *, degrade: bool = True) -> None:
        self.warnings.append(msg)
        self.degraded |= degrade
        log.warning("node %d (%s): %s", self.node_id, self.name, msg)

    def note(self, msg: str) -> None:
        self.notes.append(msg)
        log.info("node %d (%s): %s", self.node_id, self.name, msg)

    def health(self) -> dict[str, Any]:
        """The node's ``setup`` fields of the health stream."""
        h: dict[str, Any] = {"setup": self.status}
        if self.warnings:
            h["setup_warnings"] = list(self.warnings)
        if self.status not in ("pending", "running"):
            h["motor_data"] = {f: {"used": getattr(self.used, f), "config": getattr(self.config, f),
                                   "device": getattr(self.device, f),
                                   "source": self.source.get(f, "config")}
                               for f in MOTOR_FIELDS}
            h["setup_detail"] = {"device_type": None if self.device_type is None
                                 else f"0x{self.device_type:08X}",
                                 "identity": {k: f"0x{v:08X}" for k, v in self.identity.items()},
                                 "remapped_tpdos": list(self.remapped),
                                 "disabled_tpdos": list(self.disabled),
                                 "heartbeat_producer_ms": self.heartbeat_producer_ms,
                                 "sdo_retried": self.sdo_retried,
                                 "notes": list(self.notes), "duration_s": self.duration_s}
        return h


def _decode(data: bytes, fmt: str) -> int:
    size = struct.calcsize("<" + fmt)
    if len(data) >= size:
        return struct.unpack_from("<" + fmt, data)[0]
    return int.from_bytes(data, "little", signed=fmt.islower())   # short answer: as sent


# -- the start-up --------------------------------------------------------------------------------------
class Cia402Setup:
    """Start-up of the nodes of one source: one canopen ``RemoteNode`` (SDO client, NMT) per node
    on a Notifier-less ``canopen.Network`` that sends through ``port``."""

    def __init__(self, port: Any, nodes: list[Any], *, sdo_timeout_s: float = 0.1, sdo_retries: int = 2,
                 heartbeat_producer_ms: int | None = 100, time_budget_s: float = 5.0,
                 probe_wait_s: float = 1.0,
                 on_motor_data: Callable[[int, MotorData], None] | None = None):
        self.nodes = list(nodes)
        self.sdo_timeout_s = sdo_timeout_s
        self.sdo_retries = sdo_retries
        self.heartbeat_producer_ms = heartbeat_producer_ms
        self.time_budget_s = time_budget_s
        self.probe_wait_s = probe_wait_s
        self.on_motor_data = on_motor_data
        self.network = canopen.Network(PortBus(port))
        self.remotes: dict[int, canopen.RemoteNode] = {}
        self.reports: dict[int, NodeSetupReport] = {}
        for p in self.nodes:
            rn = canopen.RemoteNode(p.node_id, ObjectDictionary())
            rn.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
            rn.sdo.MAX_RETRIES = 1           # one request per call: the retries are ours (_sdo)
            self.network.add_node(rn)
            self.remotes[p.node_id] = rn
            self.reports[p.node_id] = NodeSetupReport(p.node_id, p.name, config=MotorData.of_config(p),
                                                      used=MotorData.of_config(p))
        self._stop = threading.Event()
        self.done = threading.Event()

    # receive side (called from the bus receive thread: only queues the response) --------------
    def response_ids(self) -> list[int]:
        return [SDO_RESPONSE_BASE + p.node_id for p in self.nodes]

    def on_frame(self, msg: can.Message) -> None:
        if not msg.is_remote_frame and not msg.is_error_frame:
            self.network.notify(msg.arbitration_id, bytes(msg.data), msg.timestamp)

    # thread side ------------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()

    def run(self) -> dict[int, NodeSetupReport]:
        """Configure every node in turn within the time budget; never raises."""
        deadline = time.monotonic() + self.time_budget_s
        no_bus: str | None = None
        try:
            for p in self.nodes:
                rep = self.reports[p.node_id]
                if no_bus is not None:
                    rep.status = no_bus
                    continue
                if self._stop.is_set():
                    rep.status = "failed: stopped before set-up"
                    continue
                if time.monotonic() >= deadline:
                    rep.status = f"failed: set-up time budget ({self.time_budget_s:g} s) exhausted"
                    continue
                try:
                    self.configure_node(p, deadline)
                    if rep.status.startswith("failed: probe: cannot send"):
                        no_bus = rep.status
                except Exception as e:       # a bug here must not take the driver down
                    rep.status = f"failed: internal error: {e}"
                    log.exception("set-up of node %d failed", p.node_id)
        finally:
            self.done.set()
        return self.reports

    def _check(self, deadline: float) -> None:
        if self._stop.is_set():
            raise SetupFailed("stopped")
        if time.monotonic() > deadline:
            raise SetupFailed(f"set-up time budget ({self.time_budget_s:g} s) exhausted")

    def _sdo(self, rn: canopen.RemoteNode, what: str, transfer: Callable[[], Any], deadline: float,
             retries: int | None) -> Any:
        """One SDO transfer; one whose response did not come in ``sdo_timeout_s`` is sent again
        up to ``retries`` times (canopen has aborted the timed-out one: expedited transfers are
        idempotent), each try within the time budget. ``None``: ``sdo_retries`` (a node that
        answered its probe is there, and a response lost under load must not fail its set-up)."""
        left = self.sdo_retries if retries is None else retries
        while True:
            self._check(deadline)
            try:
                return transfer()
            except SdoCommunicationError:
                if left <= 0:
                    raise
                left -= 1
                self.reports[rn.id].sdo_retried += 1
                log.warning("node %d: no SDO response to %s in %g ms (aborted), sent again (%d of %d)",
                            rn.id, what, self.sdo_timeout_s * 1e3, self.sdo_retries - left, self.sdo_retries)

    def _read(self, rn: canopen.RemoteNode, index: int, sub: int, fmt: str, deadline: float,
              retries: int | None = None) -> int:
        return _decode(self._sdo(rn, f"upload 0x{index:04X}:{sub:02X}", lambda: rn.sdo.upload(index, sub),
                                 deadline, retries), fmt)

    def _write(self, rn: canopen.RemoteNode, index: int, sub: int, fmt: str, value: int,
               deadline: float) -> None:
        data = struct.pack("<" + fmt, value)
        self._sdo(rn, f"download 0x{index:04X}:{sub:02X}", lambda: rn.sdo.download(index, sub, data),
                  deadline, None)

    def _probe(self, rn: canopen.RemoteNode, deadline: float) -> int:
        """0x1000 device type; waits (bounded) for the bus to open, tries twice for an answer."""
        bus_wait_until = min(deadline, time.monotonic() + self.probe_wait_s)
        attempts = 0
        while True:
            try:
                return self._read(rn, 0x1000, 0, "I", deadline, retries=0)
            except can.CanError as e:          # bus not open (yet), send buffer full, …
                if time.monotonic() >= bus_wait_until:
                    raise BusUnavailable(f"cannot send on the bus: {e}") from None
                self._stop.wait(0.02)
            except SdoCommunicationError:
                attempts += 1
                if attempts >= 2:
                    raise SetupFailed(f"no SDO response from node {rn.id} (0x1000:00, "
                                      f"{attempts} × {self.sdo_timeout_s * 1e3:g} ms)") from None

    def configure_node(self, p: Any, deadline: float) -> NodeSetupReport:
        rep = self.reports[p.node_id]
        rn = self.remotes[p.node_id]
        rep.status = "running"
        t0 = time.monotonic()
        stage = "probe"
        nmt_touched = False
        try:
            rep.device_type = self._probe(rn, deadline)
            if rep.device_type & 0xFFFF != CIA402_DEVICE_TYPE:
                rep.warn(f"0x1000 device type 0x{rep.device_type:08X} is not a CiA 402 drive")
            stage = "identity"
            for sub, key in ((1, "vendor_id"), (2, "product_code"), (3, "revision")):
                try:
                    rep.identity[key] = self._read(rn, 0x1018, sub, "I", deadline)
                except SdoAbortedError as e:
                    rep.note(f"0x1018:{sub:02X} {key} not readable ({e})")
            want = VENDOR_IDS.get(p.profile)
            got = rep.identity.get("vendor_id")
            if want is not None and got is not None and got != want[0]:
                rep.warn(f"vendor id 0x{got:08X} is not {want[1]} (0x{want[0]:08X}) "
                         f"of profile {p.profile}")

            stage = "NMT pre-operational"
            rn.nmt.send_command(NMT_PREOP)
            nmt_touched = True

            stage = "motor data"
            raw: dict[tuple[int, int], int] = {}
            for r in MOTOR_READS[p.profile]:
                try:
                    raw[(r.index, r.sub)] = val = self._read(rn, r.index, r.sub, r.fmt, deadline)
                    rep.raw[r.key] = val
                except SdoAbortedError as e:
                    msg = f"{r.key} {r.what} not readable ({e}): config value used"
                    if r.required:
                        rep.warn(msg)
                    else:
                        rep.note(msg)
            rep.device = device_motor_data(p.profile, raw)
            rc = reconcile(rep.config, rep.device, trust_device=p.trust_device)
            rep.used, rep.source = rc.used, rc.source
            for m in rc.mismatches:
                rep.warn(m, degrade=not p.trust_device)
            for n in rc.notes:
                rep.note(n)
            if self.on_motor_data is not None:
                self.on_motor_data(p.node_id, rep.used)

            stage = "TPDO remap"
            self._remap(rn, p, rep, deadline)

            if self.heartbeat_producer_ms is not None:
                stage = "heartbeat producer (0x1017)"
                self._write(rn, HEARTBEAT_PRODUCER, 0, "H", self.heartbeat_producer_ms, deadline)
                rep.heartbeat_producer_ms = self.heartbeat_producer_ms

            stage = "NMT start"
            rn.nmt.send_command(NMT_START)
            nmt_touched = False
            rep.status = "ok"
        except Exception as e:           # never raises: the daemon keeps the config's values
            if isinstance(e, SdoCommunicationError):
                reason = f"SDO: {e}"
            elif isinstance(e, (SetupFailed, SdoAbortedError, can.CanError)):
                reason = str(e)
            else:                        # a bug: logged with its traceback
                reason = f"internal error: {type(e).__name__}: {e}"
                log.exception("set-up of node %d", p.node_id)
            rep.status = f"failed: {stage}: {reason}"
            log.error("node %d (%s) set-up failed at %s: %s", p.node_id, p.name, stage, reason)
            if nmt_touched:                 # never leave a node pre-operational
                try:
                    rn.nmt.send_command(NMT_START)
                    rep.note("NMT start sent after the failure")
                except can.CanError as e2:
                    rep.note(f"NMT start after the failure not sent: {e2}")
        finally:
            rep.duration_s = round(time.monotonic() - t0, 4)
        return rep

    def _remap(self, rn: canopen.RemoteNode, p: Any, rep: NodeSetupReport, deadline: float) -> None:
        configured = {t.number: t for t in p.effective_tpdos()}
        for number in range(1, 5):
            comm, mapi = TPDO_COMM_BASE + number - 1, TPDO_MAP_BASE + number - 1
            t = configured.get(number)
            if t is None:                    # not in the config: invalidate (bus budget)
                try:
                    old = self._read(rn, comm, 1, "I", deadline)
                except SdoAbortedError:
                    continue                 # the device has no such TPDO
                if not old & PDO_COB_INVALID:
                    self._write(rn, comm, 1, "I", old | PDO_COB_INVALID, deadline)
                    rep.disabled.append(number)
                continue
            objs = [lookup_object(p.profile, o) for o in t.objects]
            cob = t.cob_id or tpdo_cob_id(number, p.node_id)
            where = f"TPDO{number}"
            try:
                keep = self._read(rn, comm, 1, "I", deadline) & PDO_COB_NO_RTR
                self._write(rn, comm, 1, "I", cob | PDO_COB_INVALID | keep, deadline)
                self._write(rn, comm, 2, "B", t.transmission, deadline)
                inhibit = t.inhibit_ms if t.inhibit_ms is not None else (0.0 if t.synchronous else 1.0)
                try:
                    self._write(rn, comm, 3, "H", int(round(inhibit * 10)), deadline)
                except SdoAbortedError as e:
                    rep.note(f"{where}: inhibit time 0x{comm:04X}:03 not written ({e})")
                self._write(rn, mapi, 0, "B", 0, deadline)
                for k, o in enumerate(objs, start=1):
                    where = f"TPDO{number} entry {k} ({o.name} 0x{o.mapping_entry:08X})"
                    self._write(rn, mapi, k, "I", o.mapping_entry, deadline)
                where = f"TPDO{number}"
                self._write(rn, mapi, 0, "B", len(objs), deadline)
                self._write(rn, comm, 1, "I", cob | keep, deadline)
            except SdoAbortedError as e:
                raise SetupFailed(f"{where}: {e}") from None
            rep.remapped.append(number)
