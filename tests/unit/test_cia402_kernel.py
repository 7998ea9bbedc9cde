"""The compiled CiA 402 cycle update (drivers/cia402/_update.c) against its Python reference
(Cia402Driver.update_reference): two drivers fed the same frames, one per path, must hold the
same joint values bit for bit, and the same validity, statuswords and counters."""
from __future__ import annotations

import math
import os
import struct

import numpy as np
import pytest

from gatewayd.drivers.base import DriverContext
from gatewayd.drivers.cia402 import Cia402Driver, Cia402Params
from gatewayd.drivers.cia402 import driver as cia402_driver

from conftest import FakePort, bound

needs_kernel = pytest.mark.skipif(cia402_driver._update is None,
                                  reason="the compiled update is not built (GATEWAYD_PURE_PYTHON or no gcc)")


def test_the_compiled_update_is_built_when_required():
    """Set GATEWAYD_REQUIRE_KERNELS=1 (CI) to make a missing extension a failure, not a skip."""
    if os.environ.get("GATEWAYD_REQUIRE_KERNELS", "").strip() not in ("", "0"):
        assert cia402_driver._update is not None, "GATEWAYD_REQUIRE_KERNELS=1 but _update is missing"
    elif cia402_driver._update is None:
        pytest.skip("the compiled update is not built")

EPOS = {"profile": "epos4", "counts_per_turn": 4096, "gear_ratio": 160, "torque_constant": 0.0705,
        "max_velocity": 3.0}
ELMO = {"profile": "elmo", "counts_per_turn": 16384, "gear_ratio": 100, "torque_constant": 0.036,
        "rated_current_ma": 2000, "max_velocity": 3.0}
# velocity and torque mapped, two cycle TPDOs on one node (its stamp is the older of the two)
VEL_TQ = {"profile": "elmo", "counts_per_turn": 16384, "gear_ratio": 100, "torque_constant": 0.036,
          "rated_current_ma": 2000, "max_velocity": 2.0, "rated_torque": 0.3, "direction": -1, "offset": 0.25,
          "tpdos": [{"number": 1, "objects": ["position_actual", "velocity_actual"]},
                    {"number": 2, "objects": ["torque_actual", "statusword"]}]}


def pair(nodes, **kw):
    """(compiled driver, reference driver), each with its port and blocks."""
    out = []
    for compiled in (True, False):
        p = Cia402Params.model_validate({"bus": "can0", "heartbeat_timeout_ms": 350, "max_age_ms": 5,
                                         "nodes": nodes, **kw})
        port = FakePort()
        drv = Cia402Driver("drives", p, DriverContext(bus=lambda n, port=port: port, cycle_period_s=1e-3,
                                                      clock=lambda: 0.0))
        blocks, _, _ = bound(drv)
        drv.compiled = compiled
        out.append((drv, port, blocks))
    return out


def state_of(drv, blocks):
    blk = blocks[0]
    arrays = [blk.field(f).copy() for f in ("q", "dq", "tau", "current")] + [blk.stamp.copy(), drv._stamp.copy()]
    flags = (blk.ok.tolist(), list(drv._bad), drv.implausible,
             [(nd.statusword, nd.hb_lost, nd.implausible, nd._hb_was_ok) for nd in drv.nodes],
             list(drv._regs), list(drv._dq_l), list(drv._t_prev_l), list(drv._q_prev_l), list(drv._sync_prev_l))
    return arrays, flags


def assert_same(a, b):
    for x, y in zip(a[0], b[0]):
        np.testing.assert_array_equal(x, y)            # bit for bit (inf, signs included)
        assert x.tobytes() == y.tobytes()
    assert a[1] == b[1]


def frames_of(node, k, q_counts, v, cur, tq, sw):
    """The TPDO payloads of one node at sample k, by its layout."""
    if "tpdos" in node:
        return [(0x180, struct.pack("<ii", q_counts, v)), (0x280, struct.pack("<hH", tq, sw))]
    if node["profile"] == "epos4":
        return [(0x180, struct.pack("<ii", q_counts, cur)), (0x280, struct.pack("<Hb", sw, 10))]
    return [(0x180, struct.pack("<ihH", q_counts, cur, sw))]


@needs_kernel
@pytest.mark.parametrize("mix", [[EPOS] * 4 + [ELMO] * 3, [VEL_TQ, EPOS, VEL_TQ], [ELMO]])
@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_update_equals_the_reference(mix, seed):
    nodes = [{**n, "name": f"j{i + 1}", "node_id": i + 1} for i, n in enumerate(mix)]
    (dc, pc, bc), (dr, pr, br) = pair(nodes)
    assert dc.compiled and not dr.compiled
    rng = np.random.default_rng(seed)
    qc = rng.integers(-2 ** 20, 2 ** 20, len(nodes))
    # the plausible step over one SYNC period, in counts: margin · v_max · T (+ 2 counts)
    limit = np.array([cia402_driver.PLAUSIBLE_MARGIN * n.get("max_velocity", 3.0) * 1e-3
                      * n["counts_per_turn"] * n["gear_ratio"] / (2 * math.pi) + 2 for n in nodes])
    t = 100.0
    seen_invalid = False
    for k in range(400):
        t += 1e-3
        sync = k + 1
        for drv in (dc, dr):
            drv.on_sync(t, sync)
        qc = qc + rng.integers(-40, 40, len(nodes))
        near = rng.random(len(nodes)) < 0.1           # steps around the plausibility limit
        qc = qc + np.where(near, np.rint(limit * rng.uniform(0.8, 1.2, len(nodes))
                                         * rng.choice([-1, 1], len(nodes))), 0).astype(qc.dtype)
        if k % 97 == 50:                                  # a position step no joint can make
            qc[k % len(nodes)] += 2 ** 19
        for j, node in enumerate(nodes):
            if rng.random() < 0.05:
                continue                                  # this drive's frames lost this cycle
            sw = 0x0237 if rng.random() > 0.02 else 0x0218
            for cob, data in frames_of(node, k, int(qc[j]), int(rng.integers(-3000, 3000)),
                                       int(rng.integers(-900, 900)), int(rng.integers(-500, 500)), sw):
                rx = t + 1e-4 + 1e-5 * j + (2e-5 if cob >= 0x280 else 0.0)
                if k % 3 == 0 or cob < 0x280 or "tpdos" in node:
                    for port in (pc, pr):
                        port.feed(cob + j + 1, data, rx)
            if k % 100 < 60 or j % 2:                    # some heartbeats stop for a while
                if k % 50 == 0:
                    for port in (pc, pr):
                        port.feed(0x700 + j + 1, bytes([0x05 if k % 200 else 0x7F]), t)
        now = t + 3e-4
        dc.update(bc, now)
        dr.update(br, now)
        assert_same(state_of(dc, bc), state_of(dr, br))
        seen_invalid |= not bc[0].ok.all()
    # the branches were exercised: implausible steps, heartbeat losses, invalid joints, statuswords
    assert dc.implausible > 0 and any(nd.hb_lost for nd in dc.nodes) and seen_invalid
    assert dc.malformed == 0 and all(nd.statusword is not None for nd in dc.nodes)


@needs_kernel
def test_the_paths_take_turns_on_one_driver():
    """The kernel keeps no state of its own: switching paths mid-run changes nothing."""
    nodes = [{**EPOS, "name": "j1", "node_id": 1}, {**ELMO, "name": "j2", "node_id": 2}]
    (da, pa, ba), (db, pb, bb) = pair(nodes)
    t = 5.0
    for k in range(60):
        t += 1e-3
        for drv in (da, db):
            drv.on_sync(t, k + 1)
        for port in (pa, pb):
            port.feed(0x181, struct.pack("<ii", 10 * k, 100), t + 1e-4)
            port.feed(0x182, struct.pack("<ihH", -7 * k * k, 20, 0x0237), t + 2e-4)
            port.feed(0x701, b"\x05", t)
            port.feed(0x702, b"\x05", t)
        da.compiled = k % 2 == 0                         # alternate
        da.update(ba, t + 3e-4)
        db.update(bb, t + 3e-4)
        assert_same(state_of(da, ba), state_of(db, bb))
    assert ba[0].ok.all() and math.isfinite(ba[0].field("dq")[1])


@needs_kernel
def test_unexpected_arrays_fall_back_to_the_reference():
    nodes = [{**EPOS, "name": "j1", "node_id": 1}]
    (dc, pc, bc), _ = pair(nodes)
    pc.feed(0x181, struct.pack("<ii", 4096 * 160, -1500), 1.0)
    pc.feed(0x701, b"\x05", 1.0)
    blk = bc[0]
    q_f32 = np.zeros(1, dtype=np.float32)                # not float64: the kernel declines
    assert cia402_driver._update.update(dc._c_static, dc.raw, dc.slot_t, dc.slot_sync, 1.0, q_f32,
                                        blk.field("dq"), blk.field("tau"), blk.field("current"),
                                        blk.stamp, dc._stamp, blk.ok) is None
    dc.update(bc, 1.0)                                   # the normal call: compiled
    assert blk.field("q")[0] == pytest.approx(2 * math.pi) and blk.ok[0]
