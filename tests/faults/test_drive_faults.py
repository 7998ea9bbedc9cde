"""Fault handling of the CiA 402 path, in one process over python-can's virtual bus.

Heartbeat loss, NMT stop of a drive, malformed frames, EMCY, drive fault and an adapter that
disappears: each shows in health within two periods, invalidates what it must, and recovers
without a restart.
"""
from __future__ import annotations

import itertools
import time

import can
import pytest

from conftest import CONFIG, published_after, wait_health, wait_until
from gatewayd import codec
from gatewayd.runtime import Runtime
from gatewayd.settings import load_settings
from gatewayd.sim import Simulator

_chan = itertools.count()


@pytest.fixture
def rig():
    s = load_settings(CONFIG / "arm7.yaml")
    s.estimators = []            # drive faults only (estimators are covered elsewhere)
    # The in-process simulator shares two cores with the daemon and the test: on a loaded CI machine
    # it misses 5 ms of 1 kHz cycles now and then, which is a real "stale" but not what these tests
    # are about (NMT, heartbeat, EMCY, malformed frames). Staleness itself: tests/unit/test_cia402_decode.py.
    drives = s.sources[0]
    drives.params = drives.params.model_copy(update={"max_age_ms": 100.0})
    channel = f"faults-{time.time_ns()}-{next(_chan)}"
    virtual = lambda name, cfg: can.Bus(interface="virtual", channel=channel)  # noqa: E731
    samples: list[dict] = []

    def sink(key, enc, payload):
        if key.endswith("/joints"):
            samples.append(codec.decode(enc, payload))

    rt = Runtime(s, session=None, bus_factory=virtual, sink=sink)
    sim = Simulator(s, virtual)
    tool = can.Bus(interface="virtual", channel=channel)   # a third node on the bus
    rt.start()
    sim.start()

    class Rig:
        pass
    r = Rig()
    r.rt, r.sim, r.emu, r.tool, r.samples = rt, sim, sim.emulators[0], tool, samples

    r.wait = lambda pred, timeout, what: wait_health(rt.health, pred, timeout, what,
                                                     show=lambda h: h["sources"]["drives"])
    r.wait(lambda h: h["state"] == "ok", 10, "ok")
    yield r
    sim.stop()
    rt.stop()
    tool.shutdown()


def _node(h, name):
    return h["sources"]["drives"]["nodes"][name]


def test_heartbeat_loss_is_reported_and_invalidates(rig):
    rig.emu.heartbeat_enabled = False
    t0 = time.time()
    h = rig.wait(lambda h: "heartbeat missing" in _node(h, "joint1")["problems"], 2 * 0.35 + 0.5,
                 "heartbeat error")
    assert _node(h, "joint1")["state"] == "error"
    assert time.time() - t0 < 2.0
    n = len(rig.samples)
    assert not any(s["valid"] for s in published_after(rig.samples, n))
    # the health thread sees the missing heartbeat; the cycle thread counts the loss on its next
    # cycle (drivers.cia402 _hb_ok), so the count may trail the first "heartbeat missing" record
    rig.wait(lambda h: h["sources"]["drives"]["counters"]["heartbeat_lost"] >= 1, 1.0, "the loss counted")
    rig.emu.heartbeat_enabled = True
    h = rig.wait(lambda h: h["state"] == "ok", 2, "recovery")
    assert h["sources"]["drives"]["counters"]["heartbeat_lost"] >= 1


def test_nmt_stop_of_one_drive_and_restart(rig):
    rig.tool.send(can.Message(arbitration_id=0x000, data=[0x02, 3], is_extended_id=False))
    h = rig.wait(lambda h: _node(h, "joint3")["state"] == "error", 1.0, "joint3 error")
    assert _node(h, "joint3")["nmt"] == "stopped" or "stale" in _node(h, "joint3")["problems"]
    assert _node(h, "joint2")["state"] == "ok", _node(h, "joint2")
    n = len(rig.samples)
    late = published_after(rig.samples, n)
    assert not any(s["valid"] for s in late)
    assert all(not (s["valid_mask"] >> 2) & 1 for s in late)       # joint3's bit is cleared
    assert any(s["valid_mask"] & 1 for s in late)                  # the others stay fresh
    rig.tool.send(can.Message(arbitration_id=0x000, data=[0x01, 3], is_extended_id=False))
    rig.wait(lambda h: h["state"] == "ok", 2, "recovery")


def test_malformed_frames_are_counted_and_skipped(rig):
    before = rig.rt.health()["sources"]["drives"]["counters"]["malformed"]
    bad = [can.Message(arbitration_id=0x181, data=b"\x01\x02\x03", is_extended_id=False),   # short TPDO
           can.Message(arbitration_id=0x185, data=b"\x00" * 7, is_extended_id=False),          # Elmo TPDO is 8
           can.Message(arbitration_id=0x701, data=b"\x05\x05", is_extended_id=False),   # 2-byte heartbeat
           can.Message(arbitration_id=0x082, data=b"\x00", is_extended_id=False),       # 1-byte EMCY
           can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=8, is_extended_id=False)]
    for m in bad:
        rig.tool.send(m)
    h = rig.wait(lambda h: h["sources"]["drives"]["counters"]["malformed"] >= before + len(bad), 2,
                 "malformed counted")
    assert h["state"] == "ok", h["sources"]["drives"]
    time.sleep(0.05)
    assert rig.samples[-1]["valid"]
    assert all(abs(q) < 4 for q in rig.samples[-1]["q"])   # no garbage reached the state


def test_emcy_and_drive_fault_in_health(rig):
    from gatewayd.drivers.cia402.frames import encode_emcy
    rig.tool.send(can.Message(arbitration_id=0x085, data=encode_emcy(0x2310, 0x03), is_extended_id=False))
    h = rig.wait(lambda h: "emcy" in _node(h, "joint5"), 1, "emcy")
    e = _node(h, "joint5")["emcy"]
    assert e["code"] == "0x2310" and e["register"] == 3 and e["register_bits"] == ["generic", "current"]
    rig.emu.drives[4].statusword = 0x0218   # fault
    h = rig.wait(lambda h: _node(h, "joint5")["drive_state"] == "fault", 1, "fault")
    assert "drive fault" in _node(h, "joint5")["problems"] and h["state"] == "error"
    rig.emu.drives[4].statusword = 0x0237
    rig.wait(lambda h: h["state"] == "ok", 1, "fault cleared")


def test_adapter_gone_is_recreated(rig):
    runner = rig.rt.buses["can0"]
    runner.bus.shutdown()          # like an unplugged USB adapter: the bus object is dead
    rig.wait(lambda h: h["sources"]["drives"]["counters"]["reconnects"] >= 1, 3, "reconnect")
    rig.wait(lambda h: h["state"] == "ok", 3, "data after reconnect")


def test_daemon_as_sync_producer_with_following_drives():
    """cycle.sync_producer: gatewayd sends SYNC (python-can periodic send); drives follow it."""
    s = load_settings(CONFIG / "arm7.yaml")
    s.estimators = []
    s.cycle.sync_producer = True
    s.sim.sync = "follow"
    channel = f"syncprod-{time.time_ns()}"
    virtual = lambda name, cfg: can.Bus(interface="virtual", channel=channel, **cfg.options)  # noqa: E731
    rt = Runtime(s, session=None, bus_factory=virtual)
    sim = Simulator(s, lambda n, c: can.Bus(interface="virtual", channel=channel))
    sim.start()
    rt.start()
    try:
        h = wait_health(rt.health, lambda h: h["state"] == "ok", 10, "ok", show=lambda h: h["sources"]["drives"])
        assert h["state"] == "ok", h["sources"]["drives"]
        # our own SYNCs open the cycles, and the emulated drives answer them (polled: on a
        # slow machine the follower's plant steps lag the SYNCs by a few periods)
        wait_until(lambda: rt.trigger.sync_count > 200, "200 SYNCs of the daemon", 10,
                   info=lambda: rt.trigger.sync_count)
        wait_until(lambda: sim.emulators[0].cycles > 200, "200 cycles of the following drives", 10,
                   info=lambda: (sim.emulators[0].cycles, rt.trigger.sync_count))
    finally:
        sim.stop()
        rt.stop()


def test_a_slow_shutdown_step_is_named_in_the_log(caplog):
    """Runtime.stop logs each shutdown step that takes over 0.5 s (a driver whose stop hangs in
    a join here), so a supervisor's SIGKILL after its stop timeout comes with the reason."""
    s = load_settings(CONFIG / "arm7.yaml")
    s.estimators = []
    channel = f"slowstop-{time.time_ns()}"
    rt = Runtime(s, session=None, bus_factory=lambda name, cfg: can.Bus(interface="virtual", channel=channel))
    rt.start()
    d = rt.drivers[0]
    real_stop = d.stop

    def slow_stop():
        time.sleep(0.7)
        real_stop()

    d.stop = slow_stop
    with caplog.at_level("WARNING", logger="gatewayd"):
        rt.stop()
    slow = [r.getMessage() for r in caplog.records if r.getMessage().startswith("stop: ")]
    named = [m for m in slow if m.startswith(f"stop: driver {d.name} took ")]
    assert len(named) == 1, slow
    assert float(named[0].split(" took ")[1].split()[0]) >= 0.7, named
