"""CAN sensor nodes described by a DBC file (chamber pressures, joint angles), decoded with cantools.

The DBC is the single source of truth: layouts, scaling and units come from it, and the emulator
(drivers.dbc_emulator) encodes with the same database. The config maps DBC signals onto the
state store: ``pressures`` (group ``pressures``, field ``p``, Pa) and ``joints`` (group
``joints``: ``q`` in rad, ``dq`` by differentiation, ``tau`` and ``current`` NaN).

Receive path (the bus's receive thread, one handler per used message): DLC check, checksum check
(a message with a ``Checksum`` signal, see drivers.dbc_frames), cantools decode of the raw
(unscaled) values, rolling-counter check, then the raw sample and its receive time are stored in
the message's slot and the message's cycle input is marked. Frames with a wrong length, remote
frames and checksum failures are counted as ``malformed`` and skipped. A counter that did not
advance (a repeated or frozen frame) or that jumped by more than ``max_counter_jump`` is counted
in ``counter_errors`` and the frame is ``dropped``; a jump of 2..``max_counter_jump`` is accepted
and the missing frames are counted as ``gaps``. After a silence longer than ``max_age_ms`` the
counter is not checked on the first frame (resynchronisation).

Decoding cost (measured, docs/drivers.md): cantools ``decode_simple`` of one 8-byte soft-arm
frame takes ≈ 3–4 µs, the whole handler ≈ 6 µs, so no separate bit-extraction path is generated;
everything per message (roles, checksum byte, factors) is computed once at load.

Cycle (``update``): every slot's newest raw sample is converted to SI in a few vectorised
operations: p = (raw · scale + offset) · Pa-per-unit; q = sign · (raw · scale + offset) ·
rad-per-unit + offset. Units come from the DBC (or the item's ``unit`` override) through
drivers.sensor_units; unknown units are refused when the config is loaded. dq is the difference
of consecutive samples of the angle's message divided by the time between them: the counter
difference times the message's ``GenMsgCycleTime`` when the message has both, else the difference
of receive times; 0 on the first sample and after a resynchronisation (``velocity: none``: NaN).
A signal's stamp is the receive time of its message; it is invalid (``ok`` false) while the
message's ``Status`` signal is non-zero.

Health: per node (the DBC transmitter of a message) state, problems (``no data``, ``stale:
MSG``, ``status NAME``), age and counters. A node whose message is older than ``max_age_ms`` has
timed out: its signals are stale and the node is in error.
"""
from __future__ import annotations

import logging
import math
from typing import Any, Callable, Sequence

import can
import numpy as np

from gatewayd.state import is_fresh, sample_age

from ..base import Arrived, Driver, DriverContext, HealthBuilder, SignalSpec, SourceHealth
from .frames import MessageSpec, load_dbc, message_spec
from ..sensor_units import angle_factor, pressure_factor
from .params import JOINT_FIELDS, DbcParams

log = logging.getLogger("gatewayd.dbc")

class MessageState:
    """One used message (opendbc's ``MessageState``): its layout, its checks, its newest sample
    and counters. ``receive(msg)`` is the frame handler: length, checksum and rolling counter
    are checked here, and a frame that fails one is counted and dropped before it is decoded
    into the sample (raw, t, seq, epoch) the cycle reads."""

    __slots__ = ("spec", "sample", "frames", "malformed", "checksum_errors", "counter_errors",
                 "dropped", "gaps", "last_counter", "last_counter_t", "seq", "epoch",
                 "_check_crc", "_check_counter", "_max_jump", "_max_age", "_arrived")

    def __init__(self, spec: MessageSpec):
        self.spec = spec
        self.sample: tuple[dict, float, int, int] | None = None   # (raw, t, seq, epoch)
        self.frames = 0
        self.malformed = 0
        self.checksum_errors = 0
        self.counter_errors = 0
        self.dropped = 0
        self.gaps = 0
        self.last_counter = -1
        self.last_counter_t = -math.inf
        self.seq = 0          # message periods since start (counter steps, or frames)
        self.epoch = 0        # +1 at every resynchronisation (derivatives restart)
        self.configure(check_checksum=True, check_counter=True, max_counter_jump=1, max_age_s=math.inf)

    def configure(self, *, check_checksum: bool, check_counter: bool, max_counter_jump: int,
                  max_age_s: float, arrived: Arrived | None = None) -> None:
        spec = self.spec
        self._check_crc = check_checksum and spec.checksum is not None
        self._check_counter = check_counter and spec.counter is not None
        self._max_jump = min(max_counter_jump, spec.counter_mod - 1)
        self._max_age = max_age_s
        self._arrived = arrived

    def receive(self, msg: can.Message) -> None:
        """The frame handler (receive thread, hot path)."""
        spec = self.spec
        data = msg.data
        if len(data) != spec.length or msg.is_remote_frame:
            self.malformed += 1
            return
        if self._check_crc and not spec.checksum_ok(data):
            self.checksum_errors += 1
            self.malformed += 1
            return
        try:
            raw = spec.message.decode_simple(bytes(data), False, False)
        except Exception:
            self.malformed += 1
            return
        t = msg.timestamp
        step = 1
        if spec.counter is not None:
            c = raw[spec.counter]
            if self.last_counter >= 0 and t - self.last_counter_t <= self._max_age:
                step = (c - self.last_counter) % spec.counter_mod
                self.last_counter, self.last_counter_t = c, t
                if self._check_counter and (step == 0 or step > self._max_jump):
                    self.counter_errors += 1
                    self.dropped += 1
                    self.epoch += 1            # the time base is lost: restart derivatives
                    return
                if step == 0:
                    step = 1
                elif step > 1:
                    self.gaps += step - 1
            else:                              # first frame, or after a silence: resynchronise
                self.last_counter, self.last_counter_t = c, t
                self.epoch += 1
        self.seq += step
        self.frames += 1
        self.sample = (raw, t, self.seq, self.epoch)
        if self._arrived is not None:
            self._arrived(t)


class DbcDriver(Driver):
    params_model = DbcParams

    def __init__(self, name: str, params: DbcParams, ctx: DriverContext):
        super().__init__(name, params, ctx)
        p = params
        self.db = load_dbc(p.dbc_path(ctx.config_dir), ctx.config_dir)
        self.slots = [MessageState(message_spec(self.db.get_message_by_name(m), self.db)) for m in p.used_messages()]
        index = {sl.spec.name: k for k, sl in enumerate(self.slots)}
        periods = [sl.spec.period_s for sl in self.slots]
        self.max_age_s = p.max_age_ms * 1e-3 if p.max_age_ms is not None else 3 * max(periods)
        # pressures: p = raw · k + o (Pa)
        self._p_src = [(index[it.message], it.signal) for it in p.pressures]
        k, o = [], []
        for it in p.pressures:
            sig = self.db.get_message_by_name(it.message).get_signal_by_name(it.signal)
            f = pressure_factor(it.unit if it.unit is not None else sig.unit)
            k.append(sig.scale * f)
            o.append(sig.offset * f)
        self._p_k, self._p_o = np.array(k, float), np.array(o, float)
        self._p_raw = np.zeros(len(p.pressures))
        self._p_slot = np.array([s for s, _ in self._p_src], dtype=int)
        # joints: q = raw · k + o (rad)
        self._q_src = [(index[it.message], it.signal) for it in p.joints]
        k, o = [], []
        for it in p.joints:
            sig = self.db.get_message_by_name(it.message).get_signal_by_name(it.signal)
            f = angle_factor(it.unit if it.unit is not None else sig.unit) * it.sign
            k.append(sig.scale * f)
            o.append(sig.offset * f + it.offset)
        self._q_k, self._q_o = np.array(k, float), np.array(o, float)
        nj = len(p.joints)
        self._q_raw = np.zeros(nj)
        self._q = np.zeros(nj)
        self._q_prev = np.zeros(nj)
        self._q_prev_t = np.full(nj, -math.inf)
        self._q_prev_seq = np.full(nj, -1, dtype=np.int64)
        self._q_prev_epoch = np.full(nj, -1, dtype=np.int64)
        self._dq = np.zeros(nj) if p.velocity == "differentiate" else np.full(nj, np.nan)
        self._p_stamp = np.full(len(p.pressures), -math.inf)
        self._q_stamp = np.full(nj, -math.inf)
        self._stamp = np.full(len(self.slots), -math.inf)
        self._status_ok = np.ones(len(self.slots), bool)
        self.nodes: dict[str, list[int]] = {}
        for s, sl in enumerate(self.slots):
            self.nodes.setdefault(sl.spec.node, []).append(s)

    @classmethod
    def make_emulator(cls, params: DbcParams, bus: Any, plant: Any, sim: Any, cycle_period_s: float,
                      *, joint_offset: int = 0, may_step: bool = True):
        from .emulator import DbcEmulator
        rate = getattr(sim, "rate_hz", None) if sim is not None else None
        step_s = 1.0 / rate if rate else cycle_period_s
        return DbcEmulator(params, bus, plant, step_period_s=step_s, joint_offset=joint_offset)

    # -- set-up ----------------------------------------------------------------------------
    def signals(self) -> list[SignalSpec]:
        out = []
        if self.params.pressures:
            out.append(SignalSpec("pressures", [it.name for it in self.params.pressures], ("p",),
                                  self.max_age_s))
        if self.params.joints:
            out.append(SignalSpec("joints", [it.name for it in self.params.joints], JOINT_FIELDS,
                                  self.max_age_s))
        return out

    def cycle_inputs(self) -> list[str]:
        if not self.params.cycle:
            return []
        return [f"{sl.spec.node}/{sl.spec.name}" for sl in self.slots]

    def bind(self, arrived: Sequence[Arrived]) -> None:
        bus = self.ctx.bus(self.params.bus)
        for k, sl in enumerate(self.slots):
            bus.register(sl.spec.frame_id, self.handler(sl, arrived[k] if self.params.cycle else None))

    # -- receive path (hot) ----------------------------------------------------------------
    def handler(self, sl: MessageState, arrived: Arrived | None) -> Callable[[can.Message], None]:
        """The message's frame handler: its :class:`MessageState`, configured from the params."""
        p = self.params
        sl.configure(check_checksum=p.check_checksum, check_counter=p.check_counter,
                     max_counter_jump=p.max_counter_jump, max_age_s=self.max_age_s, arrived=arrived)
        return sl.receive

    # -- cycle -----------------------------------------------------------------------------
    def update(self, blocks: list[Any], now: float) -> None:
        slots = self.slots
        samples = [sl.sample for sl in slots]          # one consistent snapshot per message
        stamp, status_ok = self._stamp, self._status_ok
        for s, (sl, smp) in enumerate(zip(slots, samples)):
            if smp is not None:
                stamp[s] = smp[1]
                st = sl.spec.status
                status_ok[s] = st is None or smp[0].get(st, 0) == 0
        bi = 0
        if self._p_src:
            blk = blocks[bi]
            bi += 1
            raw = self._p_raw
            for j, (s, name) in enumerate(self._p_src):
                smp = samples[s]
                if smp is not None:
                    raw[j] = smp[0][name]
            p = blk.field("p")
            np.multiply(raw, self._p_k, out=p)
            p += self._p_o
            blk.stamp[:] = stamp[self._p_slot]
            blk.ok[:] = status_ok[self._p_slot]
        if self._q_src:
            blk = blocks[bi]
            self._update_joints(blk, samples)

    def _update_joints(self, blk: Any, samples: list) -> None:
        raw, q = self._q_raw, self._q
        qst = self._q_stamp
        diff = self.params.velocity == "differentiate"
        seqs = []
        for j, (s, name) in enumerate(self._q_src):
            smp = samples[s]
            if smp is not None:
                raw[j] = smp[0][name]
                qst[j] = smp[1]
            seqs.append(smp)
        np.multiply(raw, self._q_k, out=q)
        q += self._q_o
        if diff:
            dq = self._dq
            for j, smp in enumerate(seqs):
                if smp is None or smp[2] == self._q_prev_seq[j]:
                    continue
                _, t, seq, epoch = smp
                if epoch == self._q_prev_epoch[j] and math.isfinite(self._q_prev_t[j]):
                    period = self.slots[self._q_src[j][0]].spec.period_s
                    if period and self.slots[self._q_src[j][0]].spec.counter is not None:
                        dt = (seq - self._q_prev_seq[j]) * period
                    else:
                        dt = t - self._q_prev_t[j]
                    dq[j] = (q[j] - self._q_prev[j]) / dt if dt > 0 else dq[j]
                else:
                    dq[j] = 0.0
                self._q_prev[j] = q[j]
                self._q_prev_t[j] = t
                self._q_prev_seq[j] = seq
                self._q_prev_epoch[j] = epoch
        blk.field("q")[:] = q
        blk.field("dq")[:] = self._dq
        blk.field("tau")[:] = np.nan
        blk.field("current")[:] = np.nan
        blk.stamp[:] = qst
        slot_of = [s for s, _ in self._q_src]
        blk.ok[:] = self._status_ok[slot_of]

    # -- supervision -----------------------------------------------------------------------
    def has_data(self) -> bool:
        return all(sl.sample is not None for sl in self.slots)

    def health(self, now: float) -> SourceHealth:
        hb = HealthBuilder()
        for node, idx in self.nodes.items():
            problems: list[str] = []
            msgs = {}
            ages = []
            status = None
            for s in idx:
                sl = self.slots[s]
                smp = sl.sample
                age = sample_age(smp[1], now) if smp is not None else None
                msgs[sl.spec.name] = {"frames": sl.frames, "age_s": age}
                if age is not None:
                    ages.append(age)
                    if not is_fresh(age, self.max_age_s):
                        problems.append(f"stale: {sl.spec.name}")
                    st = sl.spec.status
                    if st is not None:
                        v = int(smp[0].get(st, 0))
                        if status is None or v:
                            status = v
                        if v:
                            name = sl.spec.status_choices.get(v, str(v))
                            if f"status {name}" not in problems:
                                problems.append(f"status {name}")
            if not ages:
                problems.insert(0, "no data")
            elif len(ages) < len(idx):
                problems.extend(f"no data: {self.slots[s].spec.name}" for s in idx if self.slots[s].sample is None)
            hb.node(node, problems, age_s=max(ages) if ages else None, status=status,
                    frames=sum(self.slots[s].frames for s in idx),
                    malformed=sum(self.slots[s].malformed for s in idx),
                    checksum_errors=sum(self.slots[s].checksum_errors for s in idx),
                    counter_errors=sum(self.slots[s].counter_errors for s in idx),
                    gaps=sum(self.slots[s].gaps for s in idx), messages=msgs)
        c = {k: sum(getattr(sl, k) for sl in self.slots)
             for k in ("frames", "malformed", "checksum_errors", "counter_errors", "dropped", "gaps")}
        return hb.build(c, problems=False)

    def frame_count(self) -> int:
        return sum(sl.frames for sl in self.slots)
