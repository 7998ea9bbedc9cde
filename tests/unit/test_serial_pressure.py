"""The `serial_pressure` driver (Modbus RTU master): pure framing round trips and fuzzing, then the
driver against its emulator over a real pseudo-terminal pair: values, line faults, timeouts, the
emulator going away and a port that vanishes and comes back."""
from __future__ import annotations

import math
import os
import textwrap
import time
import types

import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from gatewayd import codec
from gatewayd.drivers.modbus import frames as mb
from gatewayd.drivers.base import DriverContext
from gatewayd.drivers.modbus.driver import SerialPressureDriver
from gatewayd.drivers.modbus.params import SerialPressureParams, plan_reads
from gatewayd.drivers.modbus.emulator import SerialPressureEmulator, open_pty
from gatewayd.runtime import Runtime
from gatewayd.settings import load_settings
from gatewayd.state import StateStore
from gatewayd.yamlconf import ConfigError

from conftest import wait_health


# -- pure framing -----------------------------------------------------------------------------
def test_crc_and_known_frames():
    assert mb.crc16(b"123456789") == 0x4B37
    assert mb.encode_read_request(1, 3, 0, 10) == bytes.fromhex("01030000000AC5CD")   # the classic example
    req = mb.encode_read_request(1, 0x03, 0x0002, 2)          # KELLER: P1 float, bar
    assert req[:6] == bytes.fromhex("010300020002") and mb.crc_ok(req)
    assert req == bytes.fromhex("0103000200 0265CB".replace(" ", ""))
    resp = mb.encode_read_response(1, 3, mb.encode_value(1.01325, "float32"))
    assert resp == bytes.fromhex("010304 3F81B22D 12B2".replace(" ", ""))     # as in docs/drivers.md
    assert mb.decode_value(mb.scan_response(resp, 1, 3, 2).value, "float32") == pytest.approx(1.01325, rel=1e-7)
    assert mb.encode_exception(1, 3, 2) == mb.with_crc(bytes((1, 0x83, 2)))


@pytest.mark.parametrize("fmt,word_order,value", [
    ("float32", "big", -1.25e5), ("float32", "little", 3.0), ("int32", "big", -123456),
    ("int32", "little", 2**31 - 1), ("uint32", "big", 4e9), ("int16", "big", -32768), ("uint16", "big", 65535)])
def test_register_values_round_trip(fmt, word_order, value):
    regs = mb.encode_value(value, fmt, word_order)
    assert len(regs) == mb.FORMATS[fmt]
    assert mb.decode_value(regs, fmt, word_order) == pytest.approx(value, rel=1e-7)


def test_words_order_and_saturation():
    assert mb.encode_value(1.0, "float32", "big") == [0x3F80, 0x0000]
    assert mb.encode_value(1.0, "float32", "little") == [0x0000, 0x3F80]
    assert mb.encode_value(1e9, "int16") == [0x7FFF] and mb.encode_value(-5, "uint16") == [0]
    assert math.isnan(mb.decode_value(mb.encode_value(math.nan, "float32"), "float32"))


@hsettings(max_examples=200, deadline=None)
@given(addr=st.integers(1, 247), fc=st.sampled_from([3, 4]), regs=st.lists(st.integers(0, 0xFFFF), min_size=1, max_size=125),
       junk=st.binary(max_size=20))
def test_response_scanned_behind_garbage(addr, fc, regs, junk):
    frame = mb.encode_read_response(addr, fc, regs)
    buf = junk + frame
    sc = mb.scan_response(buf, addr, fc, len(regs))
    assert sc.kind == "data" and sc.value == tuple(regs) and sc.end <= len(buf)
    # every proper prefix of the frame is incomplete (or, if the junk holds a frame, found there)
    part = mb.scan_response(junk + frame[:len(frame) // 2], addr, fc, len(regs))
    assert part.kind in (("incomplete", "data", "bad_crc") if junk else ("incomplete",))
    bad = bytearray(frame)
    bad[-1] ^= 0x55
    assert mb.scan_response(bytes(bad), addr, fc, len(regs)).kind == "bad_crc"


@hsettings(max_examples=200, deadline=None)
@given(addr=st.integers(1, 247), fc=st.sampled_from([3, 4]), start=st.integers(0, 0xFF00), count=st.integers(1, 125),
       junk=st.binary(max_size=20))
def test_request_round_trip(addr, fc, start, count, junk):
    req = mb.encode_read_request(addr, fc, start, count)
    r, garbage, consumed = mb.scan_request(junk + req + b"\x01\x03")
    assert r is not None and consumed <= len(junk) + 8
    if garbage == len(junk):
        assert r == mb.Request(addr, fc, start, count)


@hsettings(max_examples=500, deadline=None)
@given(buf=st.binary(max_size=300), addr=st.integers(1, 247), fc=st.sampled_from([3, 4]), count=st.integers(1, 125))
def test_fuzzed_bytes_never_raise(buf, addr, fc, count):
    sc = mb.scan_response(buf, addr, fc, count)
    assert sc.kind in ("data", "exception", "bad_crc", "incomplete", "none")
    assert 0 <= sc.start <= sc.end <= len(buf)
    r, garbage, consumed = mb.scan_request(buf)
    assert 0 <= garbage <= consumed <= len(buf)
    if r is None:
        assert len(buf) - consumed <= 7


def test_plan_groups_adjacent_registers_per_slave():
    chans = SerialPressureParams.model_validate({"port": "/dev/null", "rate_hz": 5, "channels": [
        {"name": "a", "address": 2, "register": 2}, {"name": "b", "address": 1, "register": 4},
        {"name": "c", "address": 1, "register": 2}, {"name": "d", "address": 1, "register": 0x12, "format": "int32"},
        {"name": "e", "address": 1, "register": 7, "format": "int16", "function": 4}]}).channels
    blocks = plan_reads(chans)
    assert [(b.address, b.function, b.start, b.count) for b in blocks] == [
        (1, 3, 2, 4), (1, 3, 0x12, 2), (1, 4, 7, 1), (2, 3, 2, 2)]
    assert blocks[0].channels == [(2, 0), (1, 2)]
    assert [(b.start, b.count) for b in plan_reads(chans, max_gap=16)][:1] == [(2, 18)]


# -- config errors ----------------------------------------------------------------------------
def _cfg(tmp_path, source: str):
    path = tmp_path / "cfg.yaml"
    path.write_text("robot: soft\nsources:\n" + textwrap.indent(textwrap.dedent(source), "  "))
    return path


def test_config_errors_point_at_file_and_line(tmp_path):
    cases = [
        ('''\
         - name: supply
           driver: serial_pressure
           port: /dev/ttyUSB0
           channels:
             - {name: p1, register: 2, unit: furlong}
         ''', 7, "sources[0].channels[0].unit: 'furlong' is not a known pressure unit"),
        ('''\
         - name: supply
           driver: serial_pressure
           port: /dev/ttyUSB0
           channels:
             - {name: p1, register: 2}
             - {name: p2, register: 3}
         ''', 8, "sources[0].channels[1].register: register 3 of slave 1 is already read by channel 'p1'"),
        ('''\
         - name: supply
           driver: serial_pressure
           port: /dev/ttyUSB0
           baudrate: 9600
           rate_hz: 100
           channels:
             - {name: p1, register: 2}
         ''', 7, "sources[0].rate_hz: a poll round takes"),
        ('''\
         - name: supply
           driver: serial_pressure
           port: /dev/ttyUSB0
           channels:
             - {name: p1, register: 2, adress: 3}
         ''', 7, "sources[0].channels[0]: unknown key 'adress'"),
    ]
    for src, line, text in cases:
        path = _cfg(tmp_path, src)
        with pytest.raises(ConfigError) as e:
            load_settings(path)
        (p,) = e.value.problems
        assert p.startswith(f"{path}:{line}: {text}"), p


# -- over a real pty --------------------------------------------------------------------------
CHANNELS = [
    {"name": "supply", "address": 1, "register": 2},                                      # KELLER P1, float bar
    {"name": "tank", "address": 1, "register": 4},                                        # P2
    {"name": "chamber", "address": 7, "register": 0x12, "format": "int32", "unit": "Pa"},  # int32 Pa
    {"name": "aux", "address": 7, "register": 0x20, "format": "uint16", "function": 4, "unit": "mbar",
     "scale": 0.1, "word_order": "little"},
]


class Rig:
    def __init__(self, tmp_path, **kw):
        self.link = str(tmp_path / "ttyPRESSURE")
        self.params = SerialPressureParams.model_validate({
            "port": self.link, "baudrate": 115200, "rate_hz": 50, "timeout_ms": 40, "max_age_ms": 150,
            "channels": CHANNELS, **kw})
        self.plant = types.SimpleNamespace(pressures=np.array([6.0e5, 2.5e5, 101325.0, 98765.4]))
        self.emu = SerialPressureEmulator(self.params, self.plant, link=self.link)
        self.emu.start()
        self.marks = []
        self.drv = SerialPressureDriver("supply", self.params,
                                        DriverContext(bus=None, cycle_period_s=0.02, clock=time.time))
        store = StateStore()
        self.blocks = [store.block(s.group, s.fields, s.names, s.max_age_s) for s in self.drv.signals()]
        store.freeze()
        self.store = store
        self.drv.bind([lambda t: self.marks.append((0, t))])
        self.drv.start()

    def wait(self, pred, timeout, what):
        return wait_health(lambda: self.drv.health(time.time()), pred, timeout, what, poll=0.01)

    def values(self):
        now = time.time()
        self.drv.update(self.blocks, now)
        return self.blocks[0].field("p").copy(), self.store.groups["pressures"].fresh(now).copy()

    def close(self):
        self.drv.stop()
        self.emu.stop()


@pytest.fixture
def rig(tmp_path):
    r = Rig(tmp_path)
    yield r
    r.close()


def counters(h):
    return h["counters"]


def test_values_arrive_in_pa(rig):
    rig.wait(lambda h: h["state"] == "ok", 5, "ok")
    assert rig.drv.has_data()
    p, fresh = rig.values()
    np.testing.assert_allclose(p, rig.plant.pressures, rtol=1e-6, atol=5.0)   # float32 bar; 0.1 mbar = 10 Pa/bit
    assert fresh.all()
    rig.plant.pressures = np.array([1.0e5, 2.0e5, 3.0e5, 40000.0])
    rig.emu.on_step(0.0, rig.plant)
    rig.wait(lambda h: abs(rig.values()[0][2] - 3.0e5) < 1, 2, "new values")
    h = rig.drv.health(time.time())
    assert counters(h)["timeouts"] == 0 and counters(h)["garbage_bytes"] == 0
    assert not rig.marks                                   # cycle: false → no cycle input
    assert os.path.realpath(rig.link) == rig.emu.device_path


@pytest.mark.parametrize("fault,counter", [("garbage", "garbage_bytes"), ("crc", "crc_errors"),
                                           ("partial", "partial"), ("silence", "timeouts"),
                                           ("exception", "exceptions")])
def test_line_faults_are_counted_and_skipped(rig, fault, counter):
    rig.wait(lambda h: h["state"] == "ok", 5, "ok")
    before = counters(rig.drv.health(time.time()))
    rig.emu.inject(fault, 3)
    h = rig.wait(lambda h: counters(h)[counter] >= before[counter] + (7 * 3 if fault == "garbage" else 3), 3, fault)
    p, fresh = rig.values()
    np.testing.assert_allclose(p, rig.plant.pressures, rtol=1e-6, atol=5.0)  # nothing corrupt got in
    assert counters(h)["malformed"] == counters(h)["crc_errors"] + counters(h)["partial"]
    if fault in ("partial", "silence"):
        assert counters(h)["timeouts"] >= before["timeouts"] + 3
    rig.wait(lambda h: h["state"] == "ok", 2, "ok again")
    assert counters(rig.drv.health(time.time()))["reconnects"] == 0


def test_split_responses_and_unsolicited_bytes(rig):
    rig.wait(lambda h: h["state"] == "ok", 5, "ok")
    before = counters(rig.drv.health(time.time()))
    rig.emu.inject("split", 4)                             # valid frames arriving in two pieces
    os.write(rig.emu.pty.master_fd, b"\xde\xad\xbe\xef")  # noise on the line between requests
    h = rig.wait(lambda h: counters(h)["garbage_bytes"] >= before["garbage_bytes"] + 4
                 and counters(h)["frames"] >= before["frames"] + 8, 3, "split frames")
    assert counters(h)["timeouts"] == before["timeouts"] and counters(h)["crc_errors"] == before["crc_errors"]


def test_silent_device_times_out_then_goes_stale(rig):
    rig.wait(lambda h: h["state"] == "ok", 5, "ok")
    rig.emu.silent = True
    h = rig.wait(lambda h: h["devices"]["slave1"]["state"] == "error", 2, "error")
    assert "no response" in h["devices"]["slave1"]["problems"]
    rig.wait(lambda h: not rig.values()[1].any(), 2, "every channel stale")
    assert "stale" in rig.drv.health(time.time())["devices"]["slave7"]["problems"]
    rig.emu.silent = False
    rig.wait(lambda h: h["state"] == "ok", 2, "recovery")


def test_invalid_value_from_the_device(rig):
    rig.wait(lambda h: h["state"] == "ok", 5, "ok")
    rig.plant.pressures = np.array([math.nan, 2.0e5, 3.0e5, 4.0e4])     # KELLER: NaN on channel error
    rig.emu.on_step(0.0, rig.plant)
    h = rig.wait(lambda h: "invalid value: supply" in h["devices"]["slave1"]["problems"], 2, "invalid")
    assert counters(h)["invalid_values"] >= 1
    assert list(rig.values()[1]) == [False, True, True, True]


def test_emulator_stopping_then_port_coming_back(rig, tmp_path):
    rig.wait(lambda h: h["state"] == "ok", 5, "ok")
    rig.emu.stop()                                          # the pty goes away (like an unplugged adapter)
    h = rig.wait(lambda h: h["port"]["state"] == "reconnecting" and h["state"] == "error", 2, "port gone")
    assert counters(h)["port_errors"] >= 1
    rig.wait(lambda h: not rig.values()[1].any(), 2, "every channel stale")
    h = rig.drv.health(time.time())
    assert all("stale" in d["problems"] and d["state"] == "error" for d in h["devices"].values())
    rig.emu = SerialPressureEmulator(rig.params, rig.plant, link=rig.link)   # a new pty at the same path
    rig.emu.start()
    h = rig.wait(lambda h: h["state"] == "ok", 5, "reconnected")
    assert counters(h)["reconnects"] >= 1
    assert rig.values()[1].all()


def test_poll_round_as_cycle_input(tmp_path):
    r = Rig(tmp_path, cycle=True)
    try:
        assert r.drv.cycle_inputs() == ["supply/round"]
        r.wait(lambda h: len(r.marks) >= 3, 5, "marks")
        assert {b for b, _ in r.marks} == {0}
    finally:
        r.close()


def test_open_pty_helper_links_and_cleans_up(tmp_path):
    link = str(tmp_path / "tty")
    pair = open_pty(link)
    try:
        assert os.path.islink(link) and os.readlink(link) == pair.path and pair.path.startswith("/dev/")
        import serial
        with serial.serial_for_url(link, timeout=0.5) as s:
            os.write(pair.master_fd, b"\x01\x02\r\n")
            assert s.read(4) == b"\x01\x02\r\n"              # raw: no echo, no newline translation
            s.write(b"\x0a\x0d")
            assert os.read(pair.master_fd, 2) == b"\x0a\x0d"
    finally:
        pair.close()
    assert not os.path.lexists(link)


def test_runtime_publishes_the_pressures(tmp_path):
    link = str(tmp_path / "ttyP")
    path = tmp_path / "cfg.yaml"
    path.write_text(textwrap.dedent(f'''\
        robot: soft
        cycle: {{rate_hz: 50}}
        sources:
          - name: supply
            driver: serial_pressure
            port: {link}
            baudrate: 115200
            rate_hz: 50
            timeout_ms: 40
            cycle: true
            channels:
              - {{name: supply, address: 1, register: 2}}
              - {{name: chamber, address: 7, register: 0x12, format: int32, unit: Pa}}
        '''))
    s = load_settings(path)
    plant = types.SimpleNamespace(pressures=np.array([3.0e5, 1.2e5]))
    emu = SerialPressureDriver.make_emulator(s.sources[0].params, None, plant, None, 0.02)
    samples = []
    rt = Runtime(s, session=None, sink=lambda k, e, b: samples.append(codec.decode(e, b))
                 if k.endswith("/pressures") else None)
    emu.start()
    rt.start()
    try:
        deadline = time.time() + 5
        while time.time() < deadline and not (samples and samples[-1]["valid"]):
            time.sleep(0.02)
        assert samples and samples[-1]["valid"], rt.health()["sources"]
        assert rt.state.groups["pressures"].names == ["supply", "chamber"]
        np.testing.assert_allclose(samples[-1]["p"], [3.0e5, 1.2e5], rtol=1e-6)
        h = rt.health()["sources"]["supply"]
        assert h["state"] == "ok" and h["port"]["state"] == "up"
    finally:
        rt.stop()
        emu.stop()
