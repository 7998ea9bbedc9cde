"""The `dbc` driver: decoding against cantools, unit conversion, counter/checksum/DLC faults,
config errors with FILE:LINE, and the emulator → driver round trip over python-can's virtual bus."""
from __future__ import annotations

import itertools
import math
import textwrap
import threading
import time
import types
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
import yaml
from hypothesis import given, settings as hsettings, strategies as st

from gatewayd import codec
from gatewayd.drivers.base import DriverContext
from gatewayd.drivers.dbc.driver import DbcDriver
from gatewayd.drivers.dbc.params import DbcParams
from gatewayd.drivers.dbc.frames import checksum, crc8_sae_j1850, load_dbc, message_spec
from gatewayd.drivers.sensor_units import PRESSURE_UNITS, pressure_factor
from gatewayd.runtime import Runtime
from gatewayd.settings import load_settings
from gatewayd.yamlconf import ConfigError
from conftest import FakePort, bound, published_after, wait_health

DBC = "package:soft_arm.dbc"
_chan = itertools.count()



def soft_arm_items():
    """All 18 chambers and 7 joint angles of the shipped DBC, in DBC order."""
    db = load_dbc(DBC)
    pressures, joints = [], []
    for m in db.messages:
        for s in m.signals:
            if "_Pressure" in s.name:
                pressures.append({"name": s.name.lower(), "message": m.name, "signal": s.name})
            elif s.name.endswith("_Angle") or s.name.endswith("_BendAngle"):
                joints.append({"name": s.name.lower(), "message": m.name, "signal": s.name})
    return pressures, joints


def make(params: dict, config_dir: str = "."):
    p = DbcParams.model_validate({"bus": "can1", "dbc": DBC, **params})
    port = FakePort("can1")
    drv = DbcDriver("nodes", p, DriverContext(bus=lambda n: port, cycle_period_s=5e-3,
                                              clock=time.time, config_dir=config_dir))
    blocks, store, marks = bound(drv)
    return drv, port, blocks, store, marks


def test_shipped_dbc_layout_is_the_documented_one():
    db = load_dbc(DBC)
    assert [hex(m.frame_id) for m in db.messages] == [
        "0x110", "0x120", "0x130", "0x140", "0x141", "0x150", "0x151", "0x160", "0x161", "0x170", "0x171"]
    pressures, joints = soft_arm_items()
    assert len(pressures) == 3 * 2 + 4 * 3 and len(joints) == 7
    for m in db.messages:
        spec = message_spec(m, db)
        assert not m.is_extended_frame and spec.period_s == pytest.approx(5e-3)
        assert spec.counter and spec.counter_mod == 16 and spec.status
        assert spec.checksum and spec.checksum_algorithm == "CRC8_SAE_J1850"
        assert spec.checksum_pos == m.length - 1
        assert spec.node == m.name.split("_")[0]
    # every pressure signal is 10 Pa per bit, whatever its DBC unit
    for it in pressures:
        s = db.get_message_by_name(it["message"]).get_signal_by_name(it["signal"])
        assert s.scale * pressure_factor(s.unit) == pytest.approx(10.0)
    assert crc8_sae_j1850(b"123456789") == 0x4B


def test_decode_matches_cantools_reference_and_converts_to_pa():
    pressures, joints = soft_arm_items()
    drv, port, (bp, bj), store, marks = make({"pressures": pressures, "joints": joints})
    db = drv.db
    rng = np.random.default_rng(1)
    for k in range(50):
        ref_p, ref_q = {}, {}
        for sl in drv.slots:
            m = sl.spec.message
            phys = {s.name: rng.uniform(0, 600) if "Pressure" in s.name else rng.uniform(-3, 3)
                    for s in m.signals if "Pressure" in s.name or "Angle" in s.name or "Plane" in s.name}
            data = sl.spec.encode(phys, counter=k)
            port.feed(m.frame_id, data, 100.0 + k * 5e-3)
            ref = db.decode_message(m.frame_id, data, decode_choices=False)   # the reference decoder
            for s in m.signals:
                ref_p[s.name] = ref[s.name] * pressure_factor(s.unit) if "Pressure" in s.name else None
                ref_q[s.name] = ref[s.name]
        drv.update([bp, bj], 100.0 + k * 5e-3)
        np.testing.assert_allclose(bp.field("p"), [ref_p[it["signal"]] for it in pressures], rtol=1e-12)
        np.testing.assert_allclose(bj.field("q"), [ref_q[it["signal"]] for it in joints], rtol=1e-12)
    assert np.isnan(bj.field("tau")).all() and np.isnan(bj.field("current")).all()
    assert all(sl.frames == 50 and sl.malformed == 0 and sl.counter_errors == 0 for sl in drv.slots)
    assert sorted({b for b, _ in marks}) == list(range(11))          # one cycle input per message
    assert len(drv.cycle_inputs()) == 11 and drv.cycle_inputs()[0] == "ROT1/ROT1_STATE"


UNITS_DBC = textwrap.dedent('''\
    VERSION ""
    NS_ :
    BS_:
    BU_: N1 GW
    BO_ 512 UNITS: 8 N1
     SG_ P_Pa : 0|16@1+ (1,0) [0|65535] "Pa" GW
     SG_ P_kPa : 16|16@1+ (0.01,0) [0|655.35] "kPa" GW
     SG_ P_bar : 32|16@1+ (0.0001,-1) [-1|5.5535] "bar" GW
     SG_ P_psi : 55|16@0+ (0.01,0) [0|655.35] "psi" GW
    BO_ 513 ANGLES: 4 N1
     SG_ A_deg : 0|16@1- (0.01,0) [-327.68|327.67] "deg" GW
     SG_ A_mbar : 23|16@0+ (0.1,0) [0|6553.5] "mbar" GW
    BO_ 514 WEIRD: 2 N1
     SG_ W : 0|16@1+ (1,0) [0|65535] "furlong" GW
    ''')


def test_units_and_byte_orders_convert_to_si(tmp_path):
    (tmp_path / "u.dbc").write_text(UNITS_DBC)
    p = DbcParams.model_validate({
        "bus": "can1", "dbc": str(tmp_path / "u.dbc"), "max_age_ms": 50,
        "pressures": [{"name": n, "message": "UNITS", "signal": n} for n in ("P_Pa", "P_kPa", "P_bar", "P_psi")]
        + [{"name": "mb", "message": "ANGLES", "signal": "A_mbar"},
           {"name": "override", "message": "WEIRD", "signal": "W", "unit": "hPa"}],
        "joints": [{"name": "j", "message": "ANGLES", "signal": "A_deg", "sign": -1, "offset": 0.5}]})
    port = FakePort("can1")
    drv = DbcDriver("u", p, DriverContext(bus=lambda n: port, cycle_period_s=1e-3, clock=time.time))
    (bp, bj), _, _ = bound(drv)
    db = cantools.database.load_string(UNITS_DBC, database_format="dbc")
    m = db.get_message_by_name("UNITS")
    port.feed(512, m.encode({"P_Pa": 1234, "P_kPa": 101.32, "P_bar": 2.5, "P_psi": 14.5}), 1.0)
    port.feed(513, db.get_message_by_name("ANGLES").encode({"A_deg": 90.0, "A_mbar": 1013.2}), 1.0)
    port.feed(514, db.get_message_by_name("WEIRD").encode({"W": 7}), 1.0)
    drv.update([bp, bj], 1.0)
    np.testing.assert_allclose(bp.field("p"), [1234, 101320, 2.5e5, 14.5 * PRESSURE_UNITS["psi"],
                                               101320, 700], rtol=1e-9)
    assert bj.field("q")[0] == pytest.approx(-math.pi / 2 + 0.5)
    assert drv.signals()[0].max_age_s == pytest.approx(0.05)


def _cfg(tmp_path: Path, source: str, name="cfg.yaml") -> Path:
    text = textwrap.dedent('''\
        robot: soft
        buses:
          can1: {interface: virtual, channel: x}
        sources:
        ''') + textwrap.indent(textwrap.dedent(source), "  ")
    path = tmp_path / name
    path.write_text(text)
    return path


def _problems(path: Path) -> list[str]:
    with pytest.raises(ConfigError) as e:
        load_settings(path)
    return e.value.problems


def test_config_errors_point_at_file_and_line(tmp_path):
    (tmp_path / "u.dbc").write_text(UNITS_DBC)
    base = '''\
        - name: nodes
          driver: dbc
          bus: can1
          dbc: {dbc}
          max_age_ms: 20
          pressures:
            - {{name: a, message: {msg}, signal: {sig}}}
        '''
    cases = [
        (dict(dbc="package:soft_arm.dbc", msg="ROT9_STATE", sig="x"), 11, "pressures[0].message: no message 'ROT9_STATE'"),
        (dict(dbc="package:soft_arm.dbc", msg="ROT1_STATE", sig="ROT1_PressureC"), 11,
         "pressures[0].signal: no signal 'ROT1_PressureC' in message ROT1_STATE"),
        (dict(dbc="u.dbc", msg="WEIRD", sig="W"), 11, "'furlong' is not a known pressure unit"),
        (dict(dbc="missing.dbc", msg="A", sig="b"), 8, "DBC file not found"),
    ]
    for kw, line, text in cases:
        path = _cfg(tmp_path, base.format(**kw))
        probs = _problems(path)
        assert len(probs) == 1, probs
        assert probs[0].startswith(f"{path}:{line}: sources[0].") and text in probs[0], probs
    # a relative DBC path is relative to the config's directory, not the working directory
    ok = _cfg(tmp_path, base.format(dbc="u.dbc", msg="UNITS", sig="P_kPa"))
    s = load_settings(ok)
    assert s.sources[0].params.dbc_path(".") == str(tmp_path / "u.dbc")


def test_more_config_errors(tmp_path):
    (tmp_path / "bad.dbc").write_text("VERSION \"\"\nBO_ 1 X: 8 N\n SG_ a : 0|16@1+ (1,0) [0|1] \"\" N\n what\n")
    path = _cfg(tmp_path, '''\
        - name: nodes
          driver: dbc
          bus: can1
          dbc: bad.dbc
          max_age_ms: 20
          messages: [X]
        ''')
    (p,) = _problems(path)
    assert p.startswith(f"{path}:8: sources[0].dbc: invalid DBC") and "line 4" in p
    path = _cfg(tmp_path, '''\
        - name: nodes
          driver: dbc
          bus: can1
          dbc: package:soft_arm.dbc
          messages: [ROT1_STATE, SEG1_ANGLE]
          joints:
            - {name: q1, message: ROT1_STATE, signal: ROT1_Angle}
            - {name: q4, message: SEG2_ANGLE, signal: SEG2_BendAngle}
        ''')
    (p,) = _problems(path)
    assert p.startswith(f"{path}:12: sources[0].joints[1].message: message 'SEG2_ANGLE' is not in `messages`")
    path = _cfg(tmp_path, '''\
        - name: nodes
          driver: dbc
          bus: can1
          dbc: package:soft_arm.dbc
          joints:
            - {name: q1, message: ROT1_STATE, signal: ROT1_Angle}
            - {name: q1, message: ROT2_STATE, signal: ROT2_Angle}
        ''')
    (p,) = _problems(path)
    assert p.startswith(f"{path}:11: sources[0].joints[1].name: joint name 'q1' used twice"), p
    path = _cfg(tmp_path, '''\
        - name: nodes
          driver: dbc
          bus: can1
          dbc: package:soft_arm.dbc
          pressures:
            - {name: p, message: ROT1_STATE, signal: ROT1_PressureA, unit: mpa}
        ''')
    (p,) = _problems(path)
    assert p.startswith(f"{path}:10: sources[0].pressures[0].unit: ") and "'mpa' is not a known" in p


def _frame(drv, name, counter, phys=None, **kw):
    sl = next(s for s in drv.slots if s.spec.name == name)
    return sl, sl.spec.encode(phys or {}, counter=counter, **kw)


def test_counter_errors_are_counted_and_dropped():
    drv, port, (bj,), _, marks = make({"joints": [{"name": "q1", "message": "ROT1_STATE", "signal": "ROT1_Angle"}]})
    t = 10.0
    for c, q in [(5, 0.1), (6, 0.2), (6, 9.9), (8, 0.4), (14, 9.9), (15, 0.6), (0, 0.7)]:
        sl, data = _frame(drv, "ROT1_STATE", c, {"ROT1_Angle": q})
        port.feed(0x110, data, t)
        t += 5e-3
    # 6 repeated: dropped; 6→8: one frame lost (gap); 8→14: jump of 6 > 3: dropped; 14→15, 15→0 fine
    assert (sl.frames, sl.counter_errors, sl.dropped, sl.gaps) == (5, 2, 2, 1)
    drv.update([bj], t)
    assert bj.field("q")[0] == pytest.approx(0.7)
    h = drv.health(t)
    assert h["counters"]["counter_errors"] == 2 and h["counters"]["dropped"] == 2 and h["counters"]["gaps"] == 1
    assert len(marks) == 5
    # after a silence longer than max_age the first frame resynchronises (not an error)
    sl, data = _frame(drv, "ROT1_STATE", 9, {"ROT1_Angle": 0.8})
    port.feed(0x110, data, t + 1.0)
    assert sl.counter_errors == 2 and sl.frames == 6


def test_checksum_and_dlc_errors_are_malformed_and_skipped():
    drv, port, (bp,), _, marks = make({"pressures": [{"name": "a", "message": "SEG1_PRESSURES", "signal": "SEG1_Pressure1"}],
                                       "messages": ["SEG1_PRESSURES", "SEG2_PRESSURES"]})
    sl, good = _frame(drv, "SEG1_PRESSURES", 0, {"SEG1_Pressure1": 1013.2})
    port.feed(0x140, good, 1.0)
    bad = bytearray(_frame(drv, "SEG1_PRESSURES", 1, {"SEG1_Pressure1": 5000.0})[1])
    bad[0] ^= 0x01                                            # one bit flipped on the wire
    port.feed(0x140, bytes(bad), 1.005)
    port.feed(0x140, good[:7], 1.01)                          # short
    port.feed(0x140, good + b"\x00", 1.015)                   # long (CAN FD padding, wrong DLC)
    port.feed(0x140, b"", 1.02, is_remote_frame=True, dlc=8)  # remote frame
    wrong_id = bytearray(good)                                # a frame of another id's layout: the
    port.handlers[0x150](can.Message(arbitration_id=0x150, data=wrong_id, timestamp=1.025,
                                     is_extended_id=False))   # CRC covers the id
    assert sl.checksum_errors == 1 and sl.malformed == 4 and sl.frames == 1
    drv.update([bp], 1.03)
    assert bp.field("p")[0] == pytest.approx(101320.0) and bp.stamp[0] == 1.0
    h = drv.health(1.03)
    assert h["counters"]["malformed"] == 5 and h["counters"]["checksum_errors"] == 2
    assert len(marks) == 1 and drv.slots[1].malformed == 1
    assert checksum("XOR8", 0x140, bytes([1, 2, 3, 0]), 3) == 0x40 ^ 0x01 ^ 1 ^ 2 ^ 3


@hsettings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=12), frame_id=st.sampled_from([0x110, 0x141, 0x171]), remote=st.booleans())
def test_fuzzed_frames_never_raise_and_are_counted(data, frame_id, remote):
    drv, port, blocks, _, _ = _FUZZ
    before = sum(sl.frames + sl.malformed + sl.counter_errors for sl in drv.slots)
    port.feed(frame_id, data, time.time(), is_remote_frame=remote, dlc=len(data))
    after = sum(sl.frames + sl.malformed + sl.counter_errors for sl in drv.slots)
    assert after == before + 1                               # accepted, or counted as a fault
    drv.update(blocks, time.time())
    assert np.isfinite(blocks[0].field("p")).all()


_FUZZ = make({"pressures": soft_arm_items()[0], "joints": soft_arm_items()[1]})


def test_status_invalidates_the_message_signals():
    drv, port, (bp, bj), store, _ = make({
        "pressures": [{"name": "a", "message": "SEG1_PRESSURES", "signal": "SEG1_Pressure1"}],
        "joints": [{"name": "q4", "message": "SEG1_ANGLE", "signal": "SEG1_BendAngle"}]})
    port.feed(0x140, _frame(drv, "SEG1_PRESSURES", 0, {"SEG1_Pressure1": 100.0}, status=1)[1], 1.0)
    port.feed(0x141, _frame(drv, "SEG1_ANGLE", 0, {"SEG1_BendAngle": 0.1})[1], 1.0)
    drv.update([bp, bj], 1.001)
    assert list(store.groups["pressures"].fresh(1.001)) == [False]
    assert list(store.groups["joints"].fresh(1.001)) == [True]
    node = drv.health(1.001)["nodes"]["SEG1"]
    assert node["state"] == "error" and node["problems"] == ["status PRESSURE_SENSOR_FAULT"]
    port.feed(0x140, _frame(drv, "SEG1_PRESSURES", 1, {"SEG1_Pressure1": 100.0})[1], 1.005)
    drv.update([bp, bj], 1.006)
    assert list(store.groups["pressures"].fresh(1.006)) == [True]
    assert drv.health(1.006)["state"] == "ok"


def test_velocity_differentiates_over_counter_periods():
    drv, port, (bj,), _, _ = make({"joints": [{"name": "q1", "message": "ROT1_STATE", "signal": "ROT1_Angle"}]})
    t = 5.0
    for c, q in [(0, 0.0), (1, 0.01), (3, 0.03)]:      # 1 → 3: a frame lost, dt = 2 periods
        port.feed(0x110, _frame(drv, "ROT1_STATE", c, {"ROT1_Angle": q})[1], t + 0.0007 * c)  # jittery rx times
        drv.update([bj], t)
        t += 5e-3 * (1 if c == 0 else 2)
        if c == 0:
            assert bj.field("dq")[0] == 0.0
        else:
            assert bj.field("dq")[0] == pytest.approx(0.01 / 5e-3, rel=1e-3)
    drv2, port2, (bj2,), _, _ = make({"joints": [{"name": "q1", "message": "ROT1_STATE", "signal": "ROT1_Angle"}],
                                      "velocity": "none"})
    port2.feed(0x110, _frame(drv2, "ROT1_STATE", 0, {"ROT1_Angle": 0.2})[1], 1.0)
    drv2.update([bj2], 1.0)
    assert math.isnan(bj2.field("dq")[0]) and bj2.field("q")[0] == pytest.approx(0.2)


def test_emulator_reads_plant_by_names_and_undoes_sign_and_offset():
    pressures, _ = soft_arm_items()
    p = DbcParams.model_validate({"bus": "can1", "dbc": DBC, "pressures": pressures[:2],
                                  "joints": [{"name": "q1", "message": "ROT1_STATE", "signal": "ROT1_Angle",
                                              "sign": -1, "offset": 0.25}]})
    plant = types.SimpleNamespace(pressures=np.array([7.0, 2.0e5, 3.0e5]),
                                  pressure_names=["other", pressures[1]["name"], pressures[0]["name"]],
                                  q_meas=np.array([1.0]), joint_names=["q1"])
    emu = DbcDriver.make_emulator(p, None, plant, types.SimpleNamespace(rate_hz=None), 5e-3)
    assert emu.steps_plant is False
    (msg,) = emu.frames(plant)
    d = load_dbc(DBC).decode_message(msg.arbitration_id, msg.data)
    assert d["ROT1_PressureA"] == pytest.approx(300.0) and d["ROT1_PressureB"] == pytest.approx(200.0)
    assert d["ROT1_Angle"] == pytest.approx(-(1.0 - 0.25)) and d["ROT1_Counter"] == 0
    assert emu.frames(plant)[0].data[6] >> 4 == 1            # counter increments
    # none of the config's names in the plant's: by position; only some of them: refused
    plant.pressure_names = ["x", "y", "z"]
    plant.joint_names = ["rot1"]
    emu = DbcDriver.make_emulator(p, None, plant, types.SimpleNamespace(rate_hz=None), 5e-3)
    d = load_dbc(DBC).decode_message(0x110, emu.frames(plant)[0].data)
    assert d["ROT1_PressureA"] == pytest.approx(0.01) and d["ROT1_PressureB"] == pytest.approx(200.0)
    plant.pressure_names = ["x", pressures[0]["name"], "z"]
    with pytest.raises(ValueError, match="lacks rot1_pressureb"):
        DbcDriver.make_emulator(p, None, plant, types.SimpleNamespace(rate_hz=None), 5e-3)


# -- emulator → driver over the virtual bus, through the runtime -------------------------------
@pytest.fixture
def rig(tmp_path):
    pressures, joints = soft_arm_items()
    path = tmp_path / "soft.yaml"
    path.write_text(yaml.safe_dump({
        "robot": "soft", "buses": {"can1": {"interface": "virtual", "channel": "x"}},
        "sources": [{"name": "nodes", "driver": "dbc", "bus": "can1", "dbc": DBC, "max_age_ms": 100,
                     "pressures": pressures, "joints": joints}]}, sort_keys=False))
    s = load_settings(path)
    s.cycle.rate_hz = 200
    channel = f"dbc-{time.time_ns()}-{next(_chan)}"
    virtual = lambda name, cfg: can.Bus(interface="virtual", channel=channel)  # noqa: E731
    samples: list[dict] = []

    def sink(key, enc, payload):
        if key.endswith("/pressures") or key.endswith("/joints"):
            samples.append((key.rsplit("/", 1)[1], codec.decode(enc, payload)))

    rt = Runtime(s, session=None, bus_factory=virtual, sink=sink)
    rng = np.random.default_rng(3)
    plant = types.SimpleNamespace(pressures=rng.uniform(0, 6e5, len(pressures)),
                                  q_meas=rng.uniform(-1.5, 1.5, len(joints)))
    emu_bus = can.Bus(interface="virtual", channel=channel)
    emu = DbcDriver.make_emulator(s.sources[0].params, emu_bus, plant, types.SimpleNamespace(rate_hz=None), 5e-3)
    stop = threading.Event()

    def clock():
        while not stop.is_set():
            emu.on_step(time.time(), plant)
            time.sleep(5e-3)
    rt.start()
    emu.start()
    th = threading.Thread(target=clock, daemon=True)
    th.start()
    r = types.SimpleNamespace(rt=rt, emu=emu, plant=plant, samples=samples)

    r.wait = lambda pred, timeout, what: wait_health(rt.health, pred, timeout, what,
                                                     show=lambda h: h["sources"]["nodes"])
    yield r
    stop.set()
    th.join(1)
    emu.stop()
    rt.stop()
    emu_bus.shutdown()


def test_round_trip_over_virtual_bus_within_quantization(rig):
    h = rig.wait(lambda h: h["state"] == "ok", 10, "ok")
    assert set(h["sources"]["nodes"]["nodes"]) == {"ROT1", "ROT2", "ROT3", "SEG1", "SEG2", "SEG3", "SEG4"}
    assert rig.rt.trigger.cycles > 0 and rig.rt.drivers[0].has_data()
    time.sleep(0.1)
    p = [b for k, b in rig.samples if k == "pressures"][-1]
    j = [b for k, b in rig.samples if k == "joints"][-1]
    assert p["valid"] and j["valid"]
    np.testing.assert_allclose(p["p"], rig.plant.pressures, atol=5.0 + 1e-6)     # 10 Pa per bit
    np.testing.assert_allclose(j["q"], rig.plant.q_meas, atol=0.5e-4 + 1e-9)     # 1e-4 rad per bit
    c = h["sources"]["nodes"]["counters"]
    assert c["malformed"] == 0 and c["counter_errors"] == 0


def test_node_timeout_makes_its_signals_stale_and_recovers(rig):
    rig.wait(lambda h: h["state"] == "ok", 10, "ok")
    rig.emu.muted.add("SEG2")
    h = rig.wait(lambda h: h["sources"]["nodes"]["nodes"]["SEG2"]["state"] == "error", 2, "SEG2 error")
    seg2 = h["sources"]["nodes"]["nodes"]["SEG2"]
    assert "stale: SEG2_PRESSURES" in seg2["problems"] and "stale: SEG2_ANGLE" in seg2["problems"]
    assert h["sources"]["nodes"]["nodes"]["SEG1"]["state"] == "ok" and h["state"] == "error"
    g = rig.rt.state.groups["pressures"]
    fresh = dict(zip(g.names, g.fresh(time.time())))
    assert not any(v for k, v in fresh.items() if k.startswith("seg2_"))
    assert all(v for k, v in fresh.items() if not k.startswith("seg2_"))
    n = len(rig.samples)
    late = published_after(rig.samples, n, select=lambda kb: kb[1] if kb[0] == "pressures" else None)
    assert not any(b["valid"] for b in late)
    rig.emu.muted.clear()
    rig.wait(lambda h: h["state"] == "ok", 2, "recovery")
