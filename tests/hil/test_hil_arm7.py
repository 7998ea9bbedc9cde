"""Hardware in the loop: `gatewayd sim` and `gatewayd run` as two processes over virtual CAN.

A Zenoh subscriber in the test checks the published joints against the emulator's plant (its
`sim/truth/joints` stream), the cycle rate, and that stopping the emulator turns health non-ok
and samples invalid within 2 s. Runs on udp_multicast always and on SocketCAN vcan0 when the
interface exists.
"""
from __future__ import annotations

import bisect
import math
import time

import numpy as np
import pytest

from conftest import derived_config, udp_bus, vcan_available

pytestmark = pytest.mark.hil

TRANSPORTS = ["udp_multicast",
              pytest.param("vcan0", marks=pytest.mark.skipif(not vcan_available("vcan0"),
                                                             reason="SocketCAN vcan0 not present"))]


def _bus(transport, mcast):
    if transport == "vcan0":
        return {"interface": "socketcan", "channel": "vcan0"}
    return udp_bus(mcast)


def _quanta():
    """Position and torque quantization per joint of config/arm7.yaml (1 count, 1 current unit)."""
    from gatewayd.settings import load_settings
    from conftest import CONFIG
    nodes = load_settings(CONFIG / "arm7.yaml").sources[0].params.nodes
    dq_pos = np.array([2 * math.pi / (n.counts_per_turn * n.gear_ratio) for n in nodes])
    i_q = np.array([1e-3 if n.profile == "epos4" else n.rated_current_ma * 1e-6 for n in nodes])
    dq_tau = np.array([i * n.gear_ratio * n.torque_constant for i, n in zip(i_q, nodes)])
    return dq_pos, dq_tau


def _no_estimators(data):
    data["estimators"] = []      # this test is about the drive path; test_hil_kalman runs kf


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_sim_and_run_over_virtual_can(tmp_path, mcast, zport, procs, collector, transport):
    cfg = derived_config(tmp_path, bus=_bus(transport, mcast), zenoh_port=zport, patch=_no_estimators)
    run = procs("run", "-c", str(cfg))
    col = collector(zport, ["gatewayd/arm7/joints", "gatewayd/arm7/health", "gatewayd/arm7/sim/truth/joints"])
    sim = procs("sim", "-c", str(cfg))

    # the daemon publishes valid joints once the emulator runs
    col.wait_for(lambda: [j for j in col.of("/joints") if j["valid"]], 20, "valid joints")
    time.sleep(1.5)
    t0 = time.time()
    time.sleep(2.0)
    t1 = time.time()
    joints = [j for j in col.of("/joints", since=t0) if j["t"] < t1 - 0.05]
    truth = sorted(col.of("/sim/truth/joints"), key=lambda s: s["t"])
    assert joints and truth

    # rate: 1 kHz nominal; generous bounds for a shared 2-core machine
    rate = len(joints) / (t1 - t0)
    assert rate > 700, f"joint rate {rate:.0f} Hz"
    assert sum(j["valid"] for j in joints) / len(joints) > 0.95

    # values: each daemon sample against the plant state whose TPDOs it decoded (the newest truth
    # sample sent before the sample's source time), within one count / one current unit
    dq_pos, dq_tau = _quanta()
    t_truth = [s["t"] for s in truth]
    pos_ok = tau_ok = n = 0
    for j in joints:
        if not j["valid"]:
            continue
        k = bisect.bisect_right(t_truth, j["t"]) - 1
        if k < 0:
            continue
        tr = truth[k]
        n += 1
        pos_ok += bool(np.all(np.abs(np.array(j["q"]) - tr["q"]) <= 1.01 * dq_pos))
        tau_ok += bool(np.all(np.abs(np.array(j["tau"]) - tr["tau"]) <= 0.51 * dq_tau + 1e-9))
    assert n > 0.5 * len(joints)
    assert pos_ok / n > 0.9, f"positions within quantization in {pos_ok}/{n} samples"
    assert tau_ok / n > 0.9, f"torques within quantization in {tau_ok}/{n} samples"

    health = col.healthy()
    assert health["sources"]["drives"]["counters"]["malformed"] == 0

    meta = col.query("gatewayd/arm7/meta")
    assert meta["signals"]["joints"]["names"] == [f"joint{i}" for i in range(1, 8)]
    assert meta["streams"]["gatewayd/arm7/joints"] == "application/octet-stream;gatewayd.joints.v1"

    # stop the emulator: within 2 s health is non-ok and every sample is invalid
    sim.stop()
    t_stop = time.time()
    col.wait_for(lambda: [h for h in col.of("/health", since=t_stop) if h["state"] != "ok"], 2.0,
                 "non-ok health")
    col.wait_for(lambda: [j for j in col.of("/joints", since=t_stop + 0.05) if not j["valid"]], 2.0,
                 "invalid joint samples")
    time.sleep(0.5)
    late = col.of("/joints", since=t_stop + 0.1)
    assert late and not any(j["valid"] for j in late)
    h = col.of("/health")[-1]
    assert h["sources"]["drives"]["state"] == "error"
    assert all("stale" in n["problems"] or "heartbeat missing" in n["problems"]
               for n in h["sources"]["drives"]["nodes"].values())
    assert run.stop() == 0, run.output
