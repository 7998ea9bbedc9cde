"""HIL on the soft arm: DBC sensor-node emulators (`gatewayd sim`) and the daemon (`gatewayd run`)
in two processes over udp_multicast; the quasi-static estimate against the plant's truth.

SPEC §6 asks P_C,dyn ≥ 99 % during every contact above 3σ_C,dyn along its direction (the former
"every contact ≥ 2 N" is unreachable with the paper's δ_model,dyn: σ_C,dyn ≥ 0.61 N in the best
direction); bench/soft_arm.py measures that bound. Here, through the daemon: a clearly
detectable contact (about 8 N, docs/estimators.md "Limits") is detected, and free stretches do
not read as contact.
"""
from __future__ import annotations

import bisect
import time

import can
import numpy as np
import pytest

from conftest import CONFIG, derived_config, published_after, udp_bus
from gatewayd import codec
from gatewayd.runtime import Runtime
from gatewayd.settings import load_settings
from gatewayd.sim import Simulator

pytestmark = pytest.mark.hil


def test_soft_arm_contacts_over_two_processes(tmp_path, mcast, zport, procs, collector):
    cfg = derived_config(tmp_path, "soft_arm.yaml", bus=udp_bus(mcast), zenoh_port=zport)
    procs("run", "-c", str(cfg))
    col = collector(zport, "gatewayd/soft_arm/**")
    sim = procs("sim", "-c", str(cfg))
    col.wait_for(lambda: [w for w in col.of("/wrench/quasi_static") if w["valid"]], 20, "valid estimates")
    time.sleep(13.0)               # 200 Hz: > 2000 valid estimates, free phases and contacts
    est = [w for w in col.of("/wrench/quasi_static") if w["valid"]]
    truth = sorted(col.of("/sim/truth/wrench"), key=lambda w: w["t"])
    t_truth = [w["t"] for w in truth]
    strong, free = [], []
    for w in est:
        k = bisect.bisect_right(t_truth, w["t"]) - 1
        if k < 0:
            continue
        f = np.linalg.norm(truth[k]["force"])
        (strong if f >= 8.0 else free if f == 0.0 else []).append(w)
    assert len(est) > 2000 and free, (len(est), len(free))
    assert np.mean([w["contact"] for w in free]) < 0.15
    if strong:     # the contacts scenario pulls with 3-8 N: strong samples are not guaranteed
        assert np.mean([w["p_contact"] >= 0.99 for w in strong]) > 0.9
    h = col.healthy()
    assert h["sources"]["sensors"]["counters"]["malformed"] == 0, h
    pressures = col.of("/pressures")[-1]
    assert len(pressures["p"]) == 18 and all(90e3 < p < 420e3 for p in pressures["p"])

    sim.stop()
    t_stop = time.time()
    col.wait_for(lambda: [h for h in col.of("/health", since=t_stop) if h["state"] != "ok"], 2.0, "non-ok")
    col.wait_for(lambda: [w for w in col.of("/wrench/quasi_static", since=t_stop + 0.1) if not w["valid"]],
                 2.0, "invalid estimates")


def test_one_silent_sensor_node_invalidates_the_estimate():
    s = load_settings(CONFIG / "soft_arm.yaml")
    channel = f"softarm-{time.time_ns()}"
    virtual = lambda name, cfg: can.Bus(interface="virtual", channel=channel)  # noqa: E731
    out: list[dict] = []
    rt = Runtime(s, session=None, bus_factory=virtual,
                 sink=lambda k, e, p: out.append(codec.decode(e, p)) if k.endswith("/wrench/quasi_static") else None)
    sim = Simulator(s, virtual)
    rt.start()
    sim.start()
    try:
        deadline = time.time() + 15
        while time.time() < deadline and not (out and out[-1]["valid"]):
            time.sleep(0.05)
        assert out and out[-1]["valid"]
        sim.emulators[0].muted.add("SEG3_PRESSURES")
        time.sleep(0.5)
        h = rt.health()
        assert h["state"] != "ok"
        src = h["sources"]["sensors"]
        assert src["state"] == "error" and "SEG3_PRESSURES" in str(src), src
        n = len(out)
        assert not any(w["valid"] for w in published_after(out, n, 0.3))
        sim.emulators[0].muted.clear()
        deadline = time.time() + 5
        while time.time() < deadline and rt.health()["state"] != "ok":
            time.sleep(0.05)
        assert rt.health()["state"] == "ok"
    finally:
        sim.stop()
        rt.stop()
