"""CiA 402 motor drives (Maxon EPOS4, Elmo, generic) over any python-can bus.

Start-up (``configure: true``): a thread started by :meth:`Cia402Driver.start` configures each
node over SDO/NMT with the ``canopen`` library (drivers.cia402_setup, docs/canopen.md): motor data
read and cross-checked, TPDOs remapped from the config, heartbeat producer set, NMT start. The
receive path below never uses ``canopen``.

Receive path: one handler per TPDO COB-ID stores the frame's ``unpack_from`` tuple and its receive
timestamp in a raw register and marks the cycle input; heartbeat and EMCY frames update the
node's supervision state. On each cycle :meth:`Cia402Driver.update` converts the whole set of raw
registers to SI (gatewayd.units) in a few vectorised operations. Velocity comes from a mapped
velocity object or, when the TPDO carries none (the 1 kHz bus budget usually leaves no room),
from differentiating the position over SYNC periods.
"""
from __future__ import annotations

import logging
import math
import threading
from typing import Any, Sequence

import can
import numpy as np

from gatewayd.compiled import PURE_PYTHON
from gatewayd.errors import LocatedError
from gatewayd.resources import urdf_velocity_limits
from gatewayd.state import is_fresh, sample_age
from gatewayd.units import drive_scales

from ..base import Arrived, Driver, DriverContext, HealthBuilder, SignalSpec, SourceHealth
from .params import Cia402Params, NodeParams
from .frames import (
    CURRENT_UNIT, EMCY_BASE, HB_OPERATIONAL, HB_STATE_NAMES, HEARTBEAT_BASE, SDO_RESPONSE_BASE,
    VELOCITY_UNIT, PdoLayout, compile_layout, emcy_description,
    error_register_names, lookup_object, statusword_state, tpdo_cob_id,
)

try:                                     # the compiled cycle update (drivers/cia402/_update.c)
    from . import _update
except ImportError:                      # not built: the reference below
    _update = None
if PURE_PYTHON:
    _update = None

log = logging.getLogger("gatewayd.cia402")

JOINT_FIELDS = ("q", "dq", "tau", "current")
#: a position step is implausible beyond this many times what the velocity limit allows
PLAUSIBLE_MARGIN = 1.5


class _Node:
    """Supervision state of one drive."""

    __slots__ = ("name", "node_id", "hb_state", "hb_t", "statusword", "emcy_code", "emcy_register",
                 "emcy_data", "emcy_t", "emcy_count", "hb_lost", "implausible", "_hb_was_ok")

    def __init__(self, name: str, node_id: int):
        self.name, self.node_id = name, node_id
        self.hb_state: int | None = None
        self.hb_t = -math.inf
        self.statusword: int | None = None
        self.emcy_code = 0
        self.emcy_register = 0
        self.emcy_data = b""
        self.emcy_t = -math.inf
        self.emcy_count = 0
        self.hb_lost = 0
        self.implausible = 0
        self._hb_was_ok = False


class Cia402Driver(Driver):
    params_model = Cia402Params

    def __init__(self, name: str, params: Cia402Params, ctx: DriverContext):
        super().__init__(name, params, ctx)
        p = params
        self.nodes = [_Node(n.name, n.node_id) for n in p.nodes]
        n = len(p.nodes)
        self.max_age_s = p.max_age_ms * 1e-3
        self.hb_timeout_s = None if p.heartbeat_timeout_ms is None else p.heartbeat_timeout_ms * 1e-3
        # scale factors, one entry per joint (gatewayd.units is the one place of conversion)
        sc = [_scales(nd) for nd in p.nodes]
        self.k_pos = np.array([s.position for s in sc])
        self.k_vel = np.array([s.velocity for s in sc])
        self.k_cur = np.array([s.current for s in sc])
        self.k_tq = np.array([s.torque for s in sc])
        self.k_i2t = np.array([s.current_to_torque for s in sc])
        self.offset = np.array([s.offset for s in sc])
        # which quantities each joint's TPDOs carry
        self.has_vel = np.zeros(n, bool)
        self.has_cur = np.zeros(n, bool)
        self.has_tq = np.zeros(n, bool)
        # PDO slots: one per configured TPDO
        self.layouts: list[PdoLayout] = []
        self.slot_node: list[int] = []
        self.slot_cycle: list[bool] = []
        for j, nd in enumerate(p.nodes):
            for t in nd.effective_tpdos():
                objs = [lookup_object(nd.profile, o) for o in t.objects]
                lay = compile_layout(t.cob_id or tpdo_cob_id(t.number, nd.node_id), objs)
                for o in objs:
                    if o.quantity == "velocity":
                        self.has_vel[j] = True
                    elif o.quantity == "current":
                        self.has_cur[j] = True
                    elif o.quantity == "torque":
                        self.has_tq[j] = True
                self.layouts.append(lay)
                self.slot_node.append(j)
                self.slot_cycle.append(t.cycle if t.cycle is not None else t.synchronous)
        self._sw_field = [next((k for k, o in enumerate(lay.objects) if o.quantity == "statusword"), -1)
                          for lay in self.layouts]
        ns = len(self.layouts)
        self.raw: list[tuple | None] = [None] * ns
        self.slot_t: list[float] = [-math.inf] * ns      # lists: element writes are cheap
        self.slot_sync: list[int] = [0] * ns
        self.slot_frames = [0] * ns
        self.malformed = 0
        self.frames = 0
        self.emcy_frames = 0
        self.sync_count = 0
        self.sync_period_s = ctx.cycle_period_s
        # node → its slots (cycle slots determine the joint's freshness)
        self._node_slots = [[s for s in range(ns) if self.slot_node[s] == j and self.slot_cycle[s]]
                            or [s for s in range(ns) if self.slot_node[s] == j] for j in range(n)]
        # update() plan: one flat register list [pos…, vel…, cur…, tq…] filled from frame tuples
        reg_base = {"position": 0, "velocity": n, "current": 2 * n, "torque": 3 * n}
        self._plan = [tuple((k, reg_base[o.quantity] + self.slot_node[sl])
                            for k, o in enumerate(self.layouts[sl].objects) if o.quantity in reg_base)
                      for sl in range(ns)]
        self._regs = [0.0] * (4 * n)
        self._reg_arr = np.zeros((4, n))
        self._one_slot = all(len(sl) == 1 for sl in self._node_slots)
        self._first_slot = [sl[0] for sl in self._node_slots]
        self._all_cur = bool(self.has_cur.all())
        self._no_vel = not self.has_vel.any()
        self._views = None
        self._vel = np.zeros(n)
        self._dq_l = [0.0] * n
        self._t_prev_l = [-math.inf] * n
        self._q_prev_l = [0.0] * n
        self._sync_prev_l = [0] * n
        self._stamp = np.full(n, -np.inf)
        self._ok = np.zeros(n, bool)
        # plausibility (CAN has no freshness or origin field): a position step larger than the
        # joint's velocity limit allows over the time since its previous sample, with margin
        # PLAUSIBLE_MARGIN and two counts of quantization, marks the joint invalid for that cycle
        self.v_max = _velocity_limits(p, ctx.config_dir)
        self._step_tol = [2.0 * abs(k) for k in self.k_pos.tolist()]
        self._bad = [False] * n
        self.implausible = 0
        # the compiled update works on these same lists and arrays (update_reference's state)
        self._c_static = (tuple(tuple(x for pair in p_ for x in pair) for p_ in self._plan),
                          tuple(self._sw_field), tuple(self.slot_node), self.nodes,
                          tuple(tuple(sl) for sl in self._node_slots), tuple(self._first_slot),
                          self._one_slot, self._regs, self._reg_arr.reshape(-1), self.k_pos,
                          self.k_vel, self.k_cur, self.k_tq, self.k_i2t, self.offset, self.has_vel,
                          self.has_cur, self._no_vel, self._all_cur, self.v_max, self._step_tol,
                          self._dq_l, self._t_prev_l, self._q_prev_l, self._sync_prev_l, self._bad,
                          float(self.sync_period_s), self.hb_timeout_s, PLAUSIBLE_MARGIN,
                          HB_OPERATIONAL)
        self.compiled = _update is not None and n <= 63
        # start-up over SDO/NMT (configure: true), created in bind() on the source's bus
        self.setup = None
        self._setup_thread: threading.Thread | None = None

    @classmethod
    def make_emulator(cls, params: Cia402Params, bus: Any, plant: Any, sim: Any, cycle_period_s: float,
                      *, joint_offset: int = 0, may_step: bool = True):
        from .emulator import Cia402Emulator
        return Cia402Emulator(bus, params.nodes, plant, period_s=cycle_period_s, sync=sim.sync,
                              heartbeat_s=sim.heartbeat_ms * 1e-3, joint_offset=joint_offset,
                              steps_plant=may_step,
                              # drives that the daemon configures (configure: true) start at
                              # factory state; otherwise commissioned as the config says
                              preconfigured=not params.configure)

    # -- set-up ----------------------------------------------------------------------------
    def signals(self) -> list[SignalSpec]:
        return [SignalSpec("joints", [n.name for n in self.params.nodes], JOINT_FIELDS, self.max_age_s)]

    def cycle_inputs(self) -> list[str]:
        return [f"{self.nodes[self.slot_node[s]].name}/0x{self.layouts[s].cob_id:03X}"
                for s in range(len(self.layouts)) if self.slot_cycle[s]]

    def filters(self) -> list[int]:
        ids = [lay.cob_id for lay in self.layouts]
        for nd in self.nodes:
            ids += [HEARTBEAT_BASE + nd.node_id, EMCY_BASE + nd.node_id]
            if self.params.configure:
                ids.append(SDO_RESPONSE_BASE + nd.node_id)
        return ids

    def bind(self, arrived: Sequence[Arrived]) -> None:
        bus = self.ctx.bus(self.params.bus)
        k = 0
        for s, lay in enumerate(self.layouts):
            bus.register(lay.cob_id, self._tpdo_handler(s, arrived[k] if self.slot_cycle[s] else None))
            k += self.slot_cycle[s]
        for j, nd in enumerate(self.nodes):
            bus.register(HEARTBEAT_BASE + nd.node_id, self._hb_handler(nd))
            bus.register(EMCY_BASE + nd.node_id, self._emcy_handler(nd))
        if self.params.configure:
            from .setup import Cia402Setup
            p = self.params
            self.setup = Cia402Setup(bus, p.nodes, sdo_timeout_s=p.sdo_timeout_ms * 1e-3,
                                     sdo_retries=p.sdo_retries,
                                     heartbeat_producer_ms=p.heartbeat_producer_ms,
                                     time_budget_s=p.setup_timeout_s,
                                     on_motor_data=self._apply_motor_data)
            for cob in self.setup.response_ids():     # SDO responses: queued for the setup thread
                bus.register(cob, self.setup.on_frame)

    def start(self) -> None:
        """Start-up over SDO/NMT in its own thread (configure: true); returns at once."""
        if self.setup is not None and self._setup_thread is None:
            self._setup_thread = threading.Thread(target=self.setup.run, daemon=True,
                                                  name=f"gatewayd-setup-{self.name}")
            self._setup_thread.start()

    def stop(self) -> None:
        if self.setup is not None:
            self.setup.stop()
        if self._setup_thread is not None:
            self._setup_thread.join(timeout=2.0)

    def wait_setup(self, timeout: float | None = None) -> bool:
        """Block until the start-up finished (True) or ``timeout`` passed; True without configure."""
        return self.setup is None or self.setup.done.wait(timeout)

    def _apply_motor_data(self, node_id: int, md: Any) -> None:
        """Set-up thread: the motor data to convert with (before the node's NMT start)."""
        j = next(k for k, nd in enumerate(self.params.nodes) if nd.node_id == node_id)
        nd = self.params.nodes[j]
        try:
            s = _scales(nd, counts_per_turn=md.counts_per_turn, gear_ratio=md.gear_ratio,
                        torque_constant=md.torque_constant, rated_current_ma=md.rated_current_ma,
                        rated_torque=md.rated_torque)
        except ValueError as e:       # e.g. no rated current for a per-thousand current
            log.error("node %d: motor data %s not applied: %s", node_id, md, e)
            return
        self.k_pos[j], self.k_vel[j], self.k_cur[j] = s.position, s.velocity, s.current
        self.k_tq[j], self.k_i2t[j] = s.torque, s.current_to_torque

    def on_sync(self, t: float, counter: int) -> None:
        self.sync_count = counter

    # -- receive path (hot) ----------------------------------------------------------------
    def _tpdo_handler(self, slot: int, arrived: Arrived | None):
        unpack = self.layouts[slot].struct.unpack_from
        size = self.layouts[slot].size
        raw, slot_t, slot_sync, frames = self.raw, self.slot_t, self.slot_sync, self.slot_frames

        def on_tpdo(msg: can.Message) -> None:
            data = msg.data
            if len(data) != size or msg.is_remote_frame:
                self.malformed += 1
                return
            raw[slot] = unpack(data)
            t = msg.timestamp
            slot_t[slot] = t
            slot_sync[slot] = self.sync_count
            frames[slot] += 1
            if arrived is not None:
                arrived(t)
        return on_tpdo

    def _hb_handler(self, nd: _Node):
        def on_hb(msg: can.Message) -> None:
            if len(msg.data) != 1:
                self.malformed += 1
                return
            nd.hb_state = msg.data[0] & 0x7F
            nd.hb_t = msg.timestamp
        return on_hb

    def _emcy_handler(self, nd: _Node):
        def on_emcy(msg: can.Message) -> None:
            data = msg.data
            if len(data) != 8:
                self.malformed += 1
                return
            nd.emcy_code = data[0] | data[1] << 8
            nd.emcy_register = data[2]
            nd.emcy_data = bytes(data[3:8])
            nd.emcy_t = msg.timestamp
            if nd.emcy_code:
                nd.emcy_count += 1
            self.emcy_frames += 1
        return on_emcy

    # -- cycle -----------------------------------------------------------------------------
    def _block_views(self, blocks: list[Any]) -> tuple:
        views = self._views
        if views is None or views[0] is not blocks[0]:
            blk = blocks[0]
            views = self._views = (blk, blk.field("q"), blk.field("dq"), blk.field("tau"),
                                   blk.field("current"), blk.stamp, blk.ok)
        return views

    def update(self, blocks: list[Any], now: float) -> None:
        """The raw registers of this cycle to SI joint values: the compiled kernel
        (``_update.c``) where it is built (``compiled``), else :meth:`update_reference`."""
        if self.compiled:
            _, q, dq, tau, cur, blk_stamp, blk_ok = self._block_views(blocks)
            bits = _update.update(self._c_static, self.raw, self.slot_t, self.slot_sync, now, q, dq,
                                  tau, cur, blk_stamp, self._stamp, blk_ok)
            if bits is not None:
                if bits:
                    self._count_implausible(bits)
                return
        self.update_reference(blocks, now)

    def _count_implausible(self, bits: int) -> None:
        for j, nd in enumerate(self.nodes):
            if bits >> j & 1:
                self.implausible += 1
                nd.implausible += 1

    def update_reference(self, blocks: list[Any], now: float) -> None:
        """:meth:`update` in Python: the reference of the compiled kernel."""
        _, q, dq, tau, cur, blk_stamp, blk_ok = self._block_views(blocks)
        raw, regs = self.raw, self._regs
        for s, plan in enumerate(self._plan):
            vals = raw[s]
            if vals is None:
                continue
            for k, r in plan:
                regs[r] = vals[k]
            sw = self._sw_field[s]
            if sw >= 0:
                self.nodes[self.slot_node[s]].statusword = vals[sw]
        R = self._reg_arr
        R.flat[:] = regs
        pos_raw, vel_raw, cur_raw, tq_raw = R
        slot_t, slot_sync = self.slot_t, self.slot_sync
        if self._one_slot:
            stamp = [slot_t[s] for s in self._first_slot]
        else:
            stamp = [min(slot_t[s] for s in slots) for slots in self._node_slots]
        np.multiply(pos_raw, self.k_pos, out=q)
        q += self.offset
        # velocity: mapped object, else the position difference over SYNC periods (frame times
        # when there is no SYNC); scalar loop: cheaper than a dozen numpy calls on 7 elements
        if not self._no_vel:
            np.multiply(vel_raw, self.k_vel, out=self._vel)
        qs = q.tolist()
        d, t_prev, q_prev, s_prev = self._dq_l, self._t_prev_l, self._q_prev_l, self._sync_prev_l
        v_max, tol, bad = self.v_max, self._step_tol, self._bad
        T = self.sync_period_s
        for j, sl in enumerate(self._first_slot):
            t = stamp[j]
            if t > t_prev[j]:
                bad[j] = False
                if t_prev[j] > -math.inf:
                    n_sync = slot_sync[sl] - s_prev[j]
                    dt = n_sync * T if n_sync > 0 else t - t_prev[j]
                    if dt > 0:
                        step = qs[j] - q_prev[j]
                        d[j] = step / dt
                        if abs(step) > PLAUSIBLE_MARGIN * v_max[j] * dt + tol[j]:
                            bad[j] = True                # faster than the joint can move
                            self.implausible += 1
                            self.nodes[j].implausible += 1
                else:
                    d[j] = 0.0
                t_prev[j], q_prev[j], s_prev[j] = t, qs[j], slot_sync[sl]
        if self._no_vel:
            dq[:] = d
        else:
            np.copyto(dq, np.where(self.has_vel, self._vel, d))
        if self._all_cur:                  # τ = gear · k_t · I
            np.multiply(cur_raw, self.k_cur, out=cur)
            np.multiply(cur, self.k_i2t, out=tau)
        else:
            np.copyto(cur, np.where(self.has_cur, cur_raw * self.k_cur, tq_raw * self.k_tq / self.k_i2t))
            np.copyto(tau, np.where(self.has_cur, cur * self.k_i2t, tq_raw * self.k_tq))
        blk_stamp[:] = stamp
        self._stamp[:] = stamp
        blk_ok[:] = [self._hb_ok(nd, now) and not b for nd, b in zip(self.nodes, bad)]

    def _hb_alive(self, nd: _Node, now: float) -> bool:
        """The node's heartbeat says operational and is recent (no side effects: health() calls
        it from the health thread)."""
        return self.hb_timeout_s is None or (nd.hb_state == HB_OPERATIONAL
                                             and now - nd.hb_t <= self.hb_timeout_s)

    def _hb_ok(self, nd: _Node, now: float) -> bool:
        """:meth:`_hb_alive`, counting each loss (``heartbeat_lost``); the cycle thread only."""
        alive = self._hb_alive(nd, now)
        if nd._hb_was_ok and not alive:
            nd.hb_lost += 1
        nd._hb_was_ok = alive
        return alive

    def has_data(self) -> bool:
        return all(any(self.raw[s] is not None for s in slots) for slots in self._node_slots)

    def health(self, now: float) -> SourceHealth:
        hb = HealthBuilder()
        for j, nd in enumerate(self.nodes):
            age = sample_age(float(self._stamp[j]), now)
            fresh = is_fresh(age, self.max_age_s)
            hb_ok = self._hb_alive(nd, now)
            sw = nd.statusword
            drive_state = statusword_state(sw) if sw is not None else None
            problems = []
            if not fresh:
                problems.append("no data" if age is None else "stale")
            if not hb_ok:
                problems.append("heartbeat missing" if nd.hb_state is None or
                                now - nd.hb_t > (self.hb_timeout_s or 0) else
                                f"NMT {HB_STATE_NAMES.get(nd.hb_state, hex(nd.hb_state))}")
            if drive_state in ("fault", "fault_reaction_active"):
                problems.append("drive fault")
            if self._bad[j]:
                problems.append("implausible position step")
            rep = self.setup.reports[nd.node_id] if self.setup is not None else None
            entry = hb.node(
                nd.name, problems, degraded=rep is not None and (rep.failed or rep.degraded),
                node_id=nd.node_id, age_s=age,
                nmt=HB_STATE_NAMES.get(nd.hb_state) if nd.hb_state is not None else None,
                heartbeat_age_s=now - nd.hb_t if math.isfinite(nd.hb_t) else None,
                statusword=sw, drive_state=drive_state,
                frames=sum(self.slot_frames[s] for s in range(len(self.layouts)) if self.slot_node[s] == j),
                heartbeat_lost=nd.hb_lost, implausible=nd.implausible)
            if rep is not None:
                entry.update(rep.health())
            if nd.emcy_count or nd.emcy_code:
                entry["emcy"] = {"code": f"0x{nd.emcy_code:04X}", "register": nd.emcy_register,
                                 "description": emcy_description(nd.emcy_code),
                                 "manufacturer": nd.emcy_data.hex(),
                                 "register_bits": error_register_names(nd.emcy_register),
                                 "count": nd.emcy_count,
                                 "age_s": now - nd.emcy_t if math.isfinite(nd.emcy_t) else None}
        return hb.build({"frames": sum(self.slot_frames), "malformed": self.malformed,
                         "emcy": self.emcy_frames, "implausible": self.implausible,
                         "heartbeat_lost": sum(nd.hb_lost for nd in self.nodes)}, problems=False)

    def frame_count(self) -> int:
        return sum(self.slot_frames)


def _velocity_limits(p: Cia402Params, config_dir: str) -> list[float]:
    """Per node: max_velocity, else the limits_urdf's limit of the joint of that name, else ∞."""
    urdf: dict[str, float] = {}
    if p.limits_urdf is not None:
        try:
            urdf = urdf_velocity_limits(p.limits_urdf, config_dir)
        except (OSError, ValueError) as e:
            raise LocatedError(("limits_urdf",), str(e)) from None
    return [nd.max_velocity if nd.max_velocity is not None else urdf.get(nd.name, math.inf)
            for nd in p.nodes]


def _scales(nd: NodeParams, **motor: Any):
    """Scale factors of one node from its config, with motor-data overrides (start-up)."""
    g = lambda k: motor[k] if motor.get(k) is not None else getattr(nd, k)  # noqa: E731
    return drive_scales(counts_per_turn=g("counts_per_turn"), gear_ratio=g("gear_ratio"),
                        velocity_unit=nd.velocity_unit or VELOCITY_UNIT[nd.profile],
                        current_unit=CURRENT_UNIT[nd.profile], torque_constant=g("torque_constant"),
                        rated_current_ma=g("rated_current_ma"), rated_torque_nm=g("rated_torque"),
                        direction=nd.direction, offset_rad=nd.offset)
