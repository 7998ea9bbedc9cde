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
import os
import sys
from typing import Any, Callable, Literal

import can
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationInfo, model_validator

from gatewayd.yamlconf import LocatedError

from ..base import Driver, DriverContext, SignalSpec
from .frames import MessageSpec, load_dbc, message_spec, resolve_dbc
from ..sensor_units import angle_factor, pressure_factor

log = logging.getLogger("gatewayd.dbc")

JOINT_FIELDS = ("q", "dq", "tau", "current")


class PressureItem(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, description="chamber name (pressures stream)")
    message: str = Field(description="DBC message name")
    signal: str = Field(description="DBC signal name in that message")
    unit: str | None = Field(None, description="override of the DBC signal's unit")


class JointItem(PressureItem):
    name: str = Field(min_length=1, description="joint name (joints stream)")
    offset: float = Field(0.0, description="rad added after scaling and sign")
    sign: Literal[1, -1] = Field(1, description="-1 flips the angle")


def _validation_config_dir(info: ValidationInfo | None) -> str:
    """Directory of the config file being validated.

    Taken from the validation context (``{"config_dir": …}``) when the caller gives one; else
    from the ``path`` of gatewayd.settings' loader on the call stack (load_settings validates
    driver parameters without a context); else the working directory.
    """
    ctx = getattr(info, "context", None)
    if isinstance(ctx, dict) and ctx.get("config_dir"):
        return str(ctx["config_dir"])
    f = sys._getframe(1)
    while f is not None:
        if f.f_globals.get("__name__") == "gatewayd.settings":
            p = f.f_locals.get("path")
            if isinstance(p, (str, os.PathLike)) and str(p):
                return os.path.dirname(os.path.abspath(str(p)))
        f = f.f_back
    return os.getcwd()


class DbcParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    bus: str = Field(description="name of a configured CAN bus")
    dbc: str = Field(description="DBC file, relative to the config's directory, or package:NAME")
    max_age_ms: float | None = Field(None, gt=0, description="default 3 × the longest GenMsgCycleTime")
    messages: list[str] | None = Field(None, description="messages to use (default: all with mapped signals)")
    pressures: list[PressureItem] = Field(default_factory=list)
    joints: list[JointItem] = Field(default_factory=list)
    cycle: bool = Field(True, description="each used message is a cycle input")
    velocity: Literal["differentiate", "none"] = "differentiate"
    check_counter: bool = True
    check_checksum: bool = True
    max_counter_jump: int = Field(3, ge=1, description="largest counter step still accepted (frames lost)")

    _dbc_path: str | None = PrivateAttr(None)

    def dbc_path(self, config_dir: str) -> str:
        """The DBC's resolved location (fixed when the config was validated)."""
        return self._dbc_path or resolve_dbc(self.dbc, config_dir)

    def used_messages(self) -> list[str]:
        if self.messages is not None:
            return list(self.messages)
        out: list[str] = []
        for it in [*self.pressures, *self.joints]:
            if it.message not in out:
                out.append(it.message)
        return out

    @model_validator(mode="after")
    def _check_against_dbc(self, info: ValidationInfo) -> "DbcParams":
        config_dir = _validation_config_dir(info)
        path = resolve_dbc(self.dbc, config_dir)
        try:
            db = load_dbc(path, config_dir)
        except FileNotFoundError:
            raise LocatedError(("dbc",), f"DBC file not found: {path}") from None
        except OSError as e:
            raise LocatedError(("dbc",), f"cannot read DBC {path}: {e.strerror or e}") from None
        except ValueError as e:
            raise LocatedError(("dbc",), f"invalid DBC {path}: {e}") from None
        self._dbc_path = path
        names = {m.name for m in db.messages}
        have = ", ".join(sorted(names)) or "none"
        if not self.pressures and not self.joints and not self.messages:
            raise LocatedError((), "a dbc source needs `pressures`, `joints` or `messages`")
        seen: set[str] = set()
        for i, m in enumerate(self.messages or []):
            if m not in names:
                raise LocatedError(("messages", i), f"no message {m!r} in {self.dbc} (have: {have})")
            if m in seen:
                raise LocatedError(("messages", i), f"message {m!r} listed twice")
            seen.add(m)
        for key, items, factor, kind in (("pressures", self.pressures, pressure_factor, "pressure"),
                                         ("joints", self.joints, angle_factor, "angle")):
            seen = set()
            for i, it in enumerate(items):
                if it.name in seen:
                    raise LocatedError((key, i, "name"), f"{key[:-1]} name {it.name!r} used twice")
                seen.add(it.name)
                if it.message not in names:
                    raise LocatedError((key, i, "message"), f"no message {it.message!r} in {self.dbc} "
                                                            f"(have: {have})")
                if self.messages is not None and it.message not in self.messages:
                    raise LocatedError((key, i, "message"), f"message {it.message!r} is not in `messages`")
                msg = db.get_message_by_name(it.message)
                sig = next((s for s in msg.signals if s.name == it.signal), None)
                if sig is None:
                    raise LocatedError((key, i, "signal"), f"no signal {it.signal!r} in message {it.message} "
                                                           f"(have: {', '.join(s.name for s in msg.signals)})")
                unit = it.unit if it.unit is not None else sig.unit
                try:
                    factor(unit)
                except ValueError as e:
                    where = "unit" if it.unit is not None else "signal"
                    raise LocatedError((key, i, where), f"{it.message}.{it.signal}: {e}") from None
        for i, m in enumerate(self.used_messages()):
            msg = db.get_message_by_name(m)
            loc = ("messages", i) if self.messages is not None else ()
            if msg.is_extended_frame:
                raise LocatedError(loc, f"message {m} has a 29-bit id; the CAN transport handles 11-bit ids only")
            if msg.is_container:
                raise LocatedError(loc, f"message {m} is an AUTOSAR container, which is not supported")
            try:
                message_spec(msg, db)
            except ValueError as e:
                raise LocatedError(loc, str(e)) from None
        if self.max_age_ms is None:
            periods = [db.get_message_by_name(m).cycle_time for m in self.used_messages()]
            if not periods or not all(periods):
                raise LocatedError((), "max_age_ms is required: not every used message has a "
                                       "GenMsgCycleTime in the DBC")
        if len(self.used_messages()) > 63 and self.cycle:
            raise LocatedError(("cycle",), "more than 63 cycle inputs; set cycle: false")
        return self


class _Slot:
    """One used message: its layout, newest raw sample and counters."""

    __slots__ = ("spec", "sample", "frames", "malformed", "checksum_errors", "counter_errors",
                 "dropped", "gaps", "last_counter", "last_counter_t", "seq", "epoch")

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


class DbcDriver(Driver):
    params_model = DbcParams

    def __init__(self, name: str, params: DbcParams, ctx: DriverContext):
        super().__init__(name, params, ctx)
        p = params
        self.db = load_dbc(p.dbc_path(ctx.config_dir), ctx.config_dir)
        self.slots = [_Slot(message_spec(self.db.get_message_by_name(m), self.db)) for m in p.used_messages()]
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
                      *, joint_offset: int = 0, may_step: bool = True, **_: Any):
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

    def bind(self, mark: Callable[[int, float], None], first_bit: int) -> None:
        bus = self.ctx.bus(self.params.bus)
        for k, sl in enumerate(self.slots):
            bus.register(sl.spec.frame_id, self.handler(sl, first_bit + k if self.params.cycle else -1, mark))

    # -- receive path (hot) ----------------------------------------------------------------
    def handler(self, sl: _Slot, bit: int, mark: Callable[[int, float], None]) -> Callable[[can.Message], None]:
        spec = sl.spec
        length = spec.length
        decode = spec.message.decode_simple
        check_crc = self.params.check_checksum and spec.checksum is not None
        checksum_ok = spec.checksum_ok
        counter = spec.counter if self.params.check_counter else None
        seq_by_counter = spec.counter is not None
        mod = spec.counter_mod
        max_jump = min(self.params.max_counter_jump, mod - 1)
        max_age = self.max_age_s

        def on_frame(msg: can.Message) -> None:
            data = msg.data
            if len(data) != length or msg.is_remote_frame:
                sl.malformed += 1
                return
            if check_crc and not checksum_ok(data):
                sl.checksum_errors += 1
                sl.malformed += 1
                return
            try:
                raw = decode(bytes(data), False, False)
            except Exception:
                sl.malformed += 1
                return
            t = msg.timestamp
            step = 1
            if seq_by_counter:
                c = raw[spec.counter]
                if sl.last_counter >= 0 and t - sl.last_counter_t <= max_age:
                    step = (c - sl.last_counter) % mod
                    sl.last_counter, sl.last_counter_t = c, t
                    if counter is not None and (step == 0 or step > max_jump):
                        sl.counter_errors += 1
                        sl.dropped += 1
                        sl.epoch += 1          # the time base is lost: restart derivatives
                        return
                    if step == 0:
                        step = 1
                    elif step > 1:
                        sl.gaps += step - 1
                else:                          # first frame, or after a silence: resynchronise
                    sl.last_counter, sl.last_counter_t = c, t
                    sl.epoch += 1
            sl.seq += step
            sl.frames += 1
            sl.sample = (raw, t, sl.seq, sl.epoch)
            if bit >= 0:
                mark(bit, t)
        return on_frame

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

    def health(self, now: float) -> dict[str, Any]:
        nodes: dict[str, Any] = {}
        worst = "ok"
        for node, idx in self.nodes.items():
            problems: list[str] = []
            msgs = {}
            ages = []
            status = None
            for s in idx:
                sl = self.slots[s]
                smp = sl.sample
                age = now - smp[1] if smp is not None else None
                msgs[sl.spec.name] = {"frames": sl.frames, "age_s": age}
                if age is not None:
                    ages.append(age)
                    if age > self.max_age_s:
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
            state = "error" if problems else "ok"
            if state == "error":
                worst = "error"
            nodes[node] = {
                "state": state, "problems": problems, "age_s": max(ages) if ages else None,
                "status": status,
                "frames": sum(self.slots[s].frames for s in idx),
                "malformed": sum(self.slots[s].malformed for s in idx),
                "checksum_errors": sum(self.slots[s].checksum_errors for s in idx),
                "counter_errors": sum(self.slots[s].counter_errors for s in idx),
                "gaps": sum(self.slots[s].gaps for s in idx),
                "messages": msgs,
            }
        c = {k: sum(getattr(sl, k) for sl in self.slots)
             for k in ("frames", "malformed", "checksum_errors", "counter_errors", "dropped", "gaps")}
        return {"state": worst, "nodes": nodes, "counters": c}

    def frame_count(self) -> int:
        return sum(sl.frames for sl in self.slots)
