"""Raw-input recording (gatewayd.mcaplog): the CAN frame CDR against rosbags, an MCAP written by
RawRecorder read back by RawReader, the serial driver's recorded exchanges replayed into a second
driver (the same values and counters as the live one, against the emulator on a real
pseudo-terminal), and `run --record` refusing what it cannot write."""
from __future__ import annotations

import subprocess
import sys
import time
import types

import numpy as np

from gatewayd import mcaplog
from gatewayd.canio import Frame
from gatewayd.drivers.base import DriverContext
from gatewayd.drivers.modbus.driver import SerialPressureDriver
from gatewayd.drivers.modbus.emulator import SerialPressureEmulator
from gatewayd.drivers.modbus.params import SerialPressureParams
from gatewayd.state import StateStore

from conftest import ROOT, derived_config, free_port, wait_until


def test_can_frame_cdr_is_can_msgs_frame():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(mcaplog.CAN_FRAME_MSG.split("=" * 80)[0], mcaplog.CAN_FRAME_TYPE))
    for bus, aid, data, kw in (("can0", 0x181, b"\x01\x02\x03", {}), ("c", 0x7FF, b"", {"is_remote_frame": True}),
                               ("can12", 0x1ABCDEF0, b"12345678", {"is_extended_id": True})):
        b = mcaplog.can_frame_cdr(1797150744.4623222, bus, aid, data, **kw)
        m = ts.deserialize_cdr(b, mcaplog.CAN_FRAME_TYPE)
        assert (m.header.frame_id, m.id, m.dlc, bytes(m.data[:m.dlc])) == (bus, aid, len(data), data)
        assert (m.is_rtr, m.is_extended) == (kw.get("is_remote_frame", False), kw.get("is_extended_id", False))
        assert ts.serialize_cdr(m, mcaplog.CAN_FRAME_TYPE) == b
        d = mcaplog.decode_can_frame_cdr(b)
        assert d["t"] == 1797150744.4623222 and d["data"] == data and d["bus"] == bus


def test_raw_recorder_file_reads_back_in_time_order(tmp_path):
    path = tmp_path / "raw.mcap"
    rec = mcaplog.RawRecorder(path, meta={"robot": "r"})
    can = rec.can_tap("can0")
    src = rec.source_tap("fbg", "hyperion", "hyperion")
    src(mcaplog.OPEN, 10.0005, b'{"channels": 1}')
    can(Frame(0x181, b"\x01\x02", 10.001, channel="can0"))
    src(mcaplog.RX, 10.0002, b"\x00\xff")               # queued later, received earlier
    can(Frame(0x181, bytes(range(12)), 10.003, is_fd=True))    # FD: not representable, counted
    rec.close()
    assert rec.fd_skipped == 1 and rec.messages == 3
    reader = mcaplog.RawReader(path)
    got = list(reader)
    assert reader.metadata["robot"] == "r" and reader.bad == 0
    assert [r.timestamp for r in got] == [10.0002, 10.0005, 10.001]
    assert (got[0].kind, got[0].source, got[0].event, got[0].payload) == ("raw", "fbg", mcaplog.RX, b"\x00\xff")
    f = got[2].frame
    assert (got[2].bus, f.arbitration_id, bytes(f.data), f.timestamp) == ("can0", 0x181, b"\x01\x02", 10.001)


CHANNELS = [
    {"name": "supply", "address": 1, "register": 2},
    {"name": "chamber", "address": 7, "register": 0x12, "format": "int32", "unit": "Pa"},
]


def _driver(params, offline=False):
    d = SerialPressureDriver("p", params, DriverContext(bus=None, cycle_period_s=0.02, clock=time.time))
    store = StateStore()
    blocks = [store.block(s.group, s.fields, s.names, s.max_age_s) for s in d.signals()]
    store.freeze()
    marks: list[float] = []
    d.bind([marks.append])
    d.offline = offline
    return d, blocks, marks


def test_serial_exchanges_replay_to_the_same_values_and_counters(tmp_path):
    link = str(tmp_path / "ttyP")
    params = SerialPressureParams.model_validate({"port": link, "baudrate": 115200, "rate_hz": 50,
                                                  "timeout_ms": 40, "cycle": True, "channels": CHANNELS})
    plant = types.SimpleNamespace(pressures=np.array([6.0e5, 101325.0]))
    emu = SerialPressureEmulator(params, plant, link=link)
    emu.start()
    live, lblocks, lmarks = _driver(params)
    events: list[tuple[int, float, bytes]] = []
    live.raw_tap = lambda ev, t, payload: events.append((ev, t, bytes(payload)))
    live.start()
    try:
        wait_until(lambda: live.rounds >= 5, "5 poll rounds", 10)
        plant.pressures[:] = [2.0e5, 99000.0]
        wait_until(lambda: live.rounds >= 10, "10 poll rounds", 10)
    finally:
        live.stop()
        emu.stop()
    assert events[0][0] == mcaplog.OPEN and {e[0] for e in events[1:]} == {mcaplog.REPLY}
    replay, rblocks, rmarks = _driver(params, offline=True)
    replay.start()                                        # offline: no port, no thread
    assert replay._thread is None
    for ev, t, payload in events:
        replay.replay_raw(ev, t, payload)
    now = events[-1][1]
    hl, hr = live.health(now), replay.health(now)
    for k in ("frames", "requests", "timeouts", "crc_errors", "exceptions", "garbage_bytes", "rounds"):
        assert hr["counters"][k] == hl["counters"][k], k
    assert replay.port_state == "up"
    live.update(lblocks, now)
    replay.update(rblocks, now)
    assert np.array_equal(lblocks[0].field("p"), rblocks[0].field("p"))
    assert np.array_equal(lblocks[0].stamp, rblocks[0].stamp)
    assert rmarks == lmarks[:len(rmarks)] and len(rmarks) >= 9


def test_run_record_refuses_what_it_cannot_write(tmp_path):
    cfg = derived_config(tmp_path, "arm7.yaml", zenoh_port=free_port())
    for target in ("x.foo", "x.txt", "x"):
        r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "run", "-c", str(cfg), "--record",
                            str(tmp_path / target)], cwd=ROOT, capture_output=True, text=True, timeout=30)
        lines = (r.stdout + r.stderr).strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "unsupported format" in lines[0], lines
        assert not (tmp_path / target).exists()
    fbg = derived_config(tmp_path, "fbg_tendon.yaml", zenoh_port=free_port(), name="fbg.yaml")
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "run", "-c", str(fbg), "--record",
                        str(tmp_path / "x.log")], cwd=ROOT, capture_output=True, text=True, timeout=30)
    lines = (r.stdout + r.stderr).strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "record to a .mcap file" in lines[0], lines
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "record", str(tmp_path / "x.bag")],
                       cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
