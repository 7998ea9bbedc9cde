"""Decoding and unit conversion of CiA 402 TPDOs (precompiled struct layouts)."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from gatewayd import units
from gatewayd.drivers.base import DriverContext
from gatewayd.drivers.cia402 import Cia402Driver, Cia402Params
from gatewayd.drivers.cia402.emulator import EmulatedDrive
from gatewayd.drivers.cia402.frames import (compile_layout, lookup_object, parse_emcy,
                                            statusword_state, tpdo_cob_id)

from conftest import FakePort, bound



def make(nodes, **kw):
    p = Cia402Params.model_validate({"bus": "can0", "heartbeat_timeout_ms": None, "nodes": nodes, **kw})
    port = FakePort()
    drv = Cia402Driver("drives", p, DriverContext(bus=lambda n: port, cycle_period_s=1e-3, clock=lambda: 0.0))
    blocks, store, marks = bound(drv)
    return drv, port, blocks, store, marks


EPOS = {"name": "j1", "node_id": 1, "profile": "epos4", "counts_per_turn": 4096, "gear_ratio": 160,
        "torque_constant": 0.0705}
ELMO = {"name": "j2", "node_id": 2, "profile": "elmo", "counts_per_turn": 16384, "gear_ratio": 100,
        "torque_constant": 0.036, "rated_current_ma": 2000}


def test_unit_conversions_are_the_documented_formulas():
    assert units.position_scale(4096, 160) == pytest.approx(2 * math.pi / (4096 * 160))
    assert units.velocity_scale("rpm", 4096, 10) == pytest.approx(2 * math.pi / 60 / 10)
    assert units.velocity_scale("counts_per_s", 4096, 10) == pytest.approx(2 * math.pi / 40960)
    assert units.current_scale("mA") == 1e-3
    assert units.current_scale("per_thousand", 2000) == pytest.approx(2e-3)   # 1 ‰ of 2 A
    assert units.torque_scale(0.5, 100) == pytest.approx(0.05)
    assert units.rated_torque_from_object(512871, "uNm") == pytest.approx(0.512871)
    assert units.rated_torque_from_object(300, "mNm") == pytest.approx(0.3)
    with pytest.raises(ValueError):
        units.current_scale("per_thousand", None)


def test_epos4_and_elmo_tpdos_decode_to_si():
    drv, port, (blk,), store, marks = make([EPOS, ELMO])
    # EPOS4 TPDO1: position i32, current 0x30D1:02 i32 mA
    port.feed(0x181, struct.pack("<ii", 4096 * 160, -1500), 10.0)
    # Elmo TPDO1: position i32, current 0x6078 i16 per-thousand of 2000 mA, statusword
    port.feed(0x182, struct.pack("<ihH", -16384 * 25, 250, 0x0237), 10.0002)
    drv.update([blk], 10.001)
    q, tau, cur = blk.field("q"), blk.field("tau"), blk.field("current")
    assert q[0] == pytest.approx(2 * math.pi)          # one joint turn
    assert q[1] == pytest.approx(-2 * math.pi / 4)      # a quarter turn back
    assert cur[0] == pytest.approx(-1.5)
    assert tau[0] == pytest.approx(-1.5 * 160 * 0.0705)  # τ = gear · k_t · I
    assert cur[1] == pytest.approx(0.25 * 2.0)
    assert tau[1] == pytest.approx(0.5 * 100 * 0.036)
    assert list(blk.stamp) == [10.0, 10.0002]
    assert [b for b, _ in marks] == [0, 1]               # one cycle input per drive
    assert drv.nodes[1].statusword == 0x0237


def test_velocity_from_position_difference_over_sync_periods():
    drv, port, (blk,), _, _ = make([ELMO])
    for k in range(3):
        drv.on_sync(k * 1e-3, k + 1)
        port.feed(0x182, struct.pack("<ihH", 100 * k, 0, 0x0237), k * 1e-3 + 2e-4)
        drv.update([blk], k * 1e-3 + 3e-4)
    expected = 100 * units.position_scale(16384, 100) / 1e-3
    assert blk.field("dq")[0] == pytest.approx(expected)


def test_direction_and_offset():
    drv, port, (blk,), _, _ = make([{**ELMO, "direction": -1, "offset": 0.5}])
    port.feed(0x182, struct.pack("<ihH", 16384 * 100, 100, 0x0237), 1.0)
    drv.update([blk], 1.0)
    assert blk.field("q")[0] == pytest.approx(-2 * math.pi + 0.5)
    assert blk.field("current")[0] == pytest.approx(-0.2)


@pytest.mark.parametrize("node", [EPOS, ELMO])
def test_emulator_encoding_round_trips_within_quantization(node):
    drv, port, (blk,), _, _ = make([node])
    emu = EmulatedDrive(drv.params.nodes[0])
    rng = np.random.default_rng(0)
    sc = emu.scales
    for _ in range(200):
        q, dq, tau = rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(-40, 40)
        for m in emu.frames(q, dq, tau, 0.0, sync=True):
            port.feed(m.arbitration_id, bytes(m.data), 1.0)
        drv.update([blk], 1.0)
        assert abs(blk.field("q")[0] - q) <= abs(sc.position) / 2 + 1e-12
        assert abs(blk.field("tau")[0] - tau) <= abs(sc.current * sc.current_to_torque) / 2 + 1e-9


def test_layouts_and_objects():
    lay = compile_layout(0x181, [lookup_object("epos4", n) for n in ("position_actual", "current_actual")])
    assert lay.size == 8 and lay.struct.format == "<ii"
    assert lookup_object("epos4", "0x30D1:02").name == "current_actual"
    assert lookup_object("elmo", "0x6078").fmt == "h"
    assert lookup_object("epos4", "position_actual").mapping_entry == 0x60640020
    with pytest.raises(KeyError):
        lookup_object("epos4", "0x6078")       # EPOS4 has no 0x6078
    with pytest.raises(ValueError):
        compile_layout(0x181, [lookup_object("epos4", "position_actual")] * 3)   # 12 bytes
    assert tpdo_cob_id(2, 5) == 0x285
    assert statusword_state(0x0237) == "operation_enabled"
    assert statusword_state(0x0218) == "fault"
    assert statusword_state(0x0250) == "switch_on_disabled"
    assert parse_emcy(bytes([0x10, 0x23, 0x03, 1, 2, 3, 4, 5])) == (0x2310, 3, bytes([1, 2, 3, 4, 5]))
    with pytest.raises(ValueError):
        parse_emcy(b"\x00")


def test_wrong_length_frames_are_counted_not_decoded():
    drv, port, (blk,), _, marks = make([EPOS])
    port.feed(0x181, b"\x01\x02", 1.0)
    port.feed(0x181, b"\x00" * 9, 1.0)
    assert drv.malformed == 2 and not marks and drv.raw[0] is None


def test_sample_older_than_max_age_is_stale_in_health_and_block():
    drv, port, (blk,), store, _ = make([EPOS, ELMO], max_age_ms=5)
    port.feed(0x181, struct.pack("<ii", 0, 0), 10.0)
    port.feed(0x182, struct.pack("<ihH", 0, 0, 0x0237), 10.0)
    drv.update([blk], 10.001)
    h = drv.health(10.004)
    assert h["state"] == "ok" and all(n["problems"] == [] for n in h["nodes"].values())
    port.feed(0x181, struct.pack("<ii", 0, 0), 10.005)        # j2 (Elmo) falls silent
    drv.update([blk], 10.0055)
    h = drv.health(10.0062)                                   # j2 is 6.2 ms old > 5 ms
    assert h["nodes"]["j1"]["problems"] == [] and h["nodes"]["j2"]["problems"] == ["stale"]
    assert h["state"] == "error" and h["nodes"]["j2"]["age_s"] == pytest.approx(6.2e-3)
    assert store.groups["joints"].fresh(10.0062).tolist() == [True, False]   # the sample's valid_mask
