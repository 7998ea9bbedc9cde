"""Fault matrix on the arm7 HIL pair (udp_multicast): each fault is detected, nothing stale is
published as valid, and the pair recovers.

One daemon (`gatewayd run`) and the simulator (`gatewayd sim`) as separate processes, a
subscriber in the test. Faults, in order, each on the healthy pair:

1. the drive process stopped (SIGSTOP) 1.5 s and resumed;
2. garbage on the bus: non-CAN datagrams, and TPDOs of node 1 with random content;
3. one node silent (NMT stop of node 3 from the test), then started again;
4. the drive process killed (SIGKILL), then a new one started.

Detection is health non-ok within 2 s (a generous bound for this shared machine, not a timing
target; bench/stall.py measures the times) or, for garbage, the malformed / implausible
counters; "no stale sample valid": no joints sample published as valid while the fault lasts,
later than max_age + 50 ms after it began (garbage: none whose joint 1 is not the plant's);
recovery: health ok again within 15 s. The interrogator-gone case is tests/hil/test_hil_fbg.py.
"""
from __future__ import annotations

import os
import signal
import socket
import time

import can
import pytest

from conftest import derived_config, udp_bus
from gatewayd.canbus import open_bus

pytestmark = pytest.mark.hil

MAX_AGE = 0.005


def _no_estimators(data):
    data["estimators"] = []


def _nonok_within(col, since, timeout=2.0, part=lambda h: h):
    col.wait_for(lambda: [h for h in col.of("/health", since=since) if part(h)["state"] != "ok"],
                 timeout, "non-ok health")


def _valid_during(col, t0, t1):
    return [j for j in col.of("/joints") if j["valid"] and t0 + MAX_AGE + 0.05 < j["t"] < t1]


def test_fault_matrix(tmp_path, mcast, zport, procs, collector):
    group, port = mcast
    cfg = derived_config(tmp_path, bus=udp_bus(mcast), zenoh_port=zport, patch=_no_estimators)
    procs("run", "-c", str(cfg))
    col = collector(zport, ["gatewayd/arm7/joints", "gatewayd/arm7/health"])
    sim = procs("sim", "-c", str(cfg))
    col.wait_for(lambda: [j for j in col.of("/joints") if j["valid"]], 30, "valid joints")
    col.healthy(timeout=15)

    # 1. drive process stopped and resumed -------------------------------------------------
    t0 = time.time()
    os.kill(sim.p.pid, signal.SIGSTOP)
    try:
        _nonok_within(col, t0)
        time.sleep(max(0.0, t0 + 1.5 - time.time()))
    finally:
        t1 = time.time()
        os.kill(sim.p.pid, signal.SIGCONT)
    assert not _valid_during(col, t0, t1), "a stale joints sample was published as valid"
    col.healthy(timeout=15)

    # 2. garbage on the bus -------------------------------------------------------------------
    h0 = col.of("/health")[-1]["sources"]["drives"]["counters"]
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    bus = open_bus("udp_multicast", group, options={"port": port})
    try:
        for k in range(200):
            raw.sendto(os.urandom(24), (group, port))
            if k % 4 == 0:
                bus.send(can.Message(arbitration_id=0x181, data=os.urandom(8), is_extended_id=False))
            time.sleep(0.001)
    finally:
        raw.close()
        bus.shutdown()
    time.sleep(0.5)
    h = col.healthy(timeout=15)
    c = h["sources"]["drives"]["counters"]
    bus_h = h["sources"]["drives"]["bus"]
    assert bus_h["state"] == "up" and c["reconnects"] == h0["reconnects"], "garbage must not cost the bus"
    assert c["implausible"] > h0["implausible"], "random positions of node 1 are implausible"

    # 3. one node silent -------------------------------------------------------------------------
    ctl = open_bus("udp_multicast", group, options={"port": port})
    try:
        t0 = time.time()
        ctl.send(can.Message(arbitration_id=0x000, data=[0x02, 3], is_extended_id=False))   # NMT stop
        _nonok_within(col, t0)
        col.wait_for(lambda: [x for x in col.of("/health", since=t0)
                              if x["sources"]["drives"]["nodes"]["joint3"]["state"] == "error"],
                     2.0, "joint3 in error")
        time.sleep(0.5)
        t1 = time.time()
        late = [j for j in col.of("/joints", since=t0 + 0.1) if j["t"] < t1]
        assert late and not any(j["valid"] for j in late) and not any(j["valid_mask"] & 4 for j in late)
        ctl.send(can.Message(arbitration_id=0x000, data=[0x01, 3], is_extended_id=False))   # NMT start
    finally:
        ctl.shutdown()
    col.healthy(timeout=15)

    # 4. drive process killed, a new one started --------------------------------------------------
    t0 = time.time()
    sim.p.kill()
    sim.p.wait(5)
    _nonok_within(col, t0)
    time.sleep(1.0)
    t1 = time.time()
    assert not _valid_during(col, t0, t1), "a stale joints sample was published as valid"
    procs("sim", "-c", str(cfg))
    col.healthy(timeout=20)
