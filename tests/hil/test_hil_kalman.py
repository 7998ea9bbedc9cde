"""HIL: the emulator's plant applies a known wrench at the TCP; the daemon's Kalman estimate
(published over Zenoh in another process) converges to it and P_C rises; with no wrench P_C
stays low. Truth comes from `<prefix>/sim/truth/wrench` in the same frame and convention."""
from __future__ import annotations


import numpy as np
import pytest

from conftest import wait_until, derived_config, udp_bus

pytestmark = pytest.mark.hil


def _step(data):
    data["sim"]["scenario"] = "step"
    # the Kalman filter only: the baselines are compared in bench/ and run in the demo; three
    # estimators plus emulator plus subscriber oversubscribe a 2-core test machine
    data["estimators"] = [e for e in data["estimators"] if e["name"] == "kf"]


def test_kalman_converges_to_applied_wrench(tmp_path, mcast, zport, procs, collector):
    cfg = derived_config(tmp_path, bus=udp_bus(mcast), zenoh_port=zport, patch=_step)
    run = procs("run", "-c", str(cfg))
    col = collector(zport, ["gatewayd/arm7/wrench/kf", "gatewayd/arm7/sim/truth/wrench",
                            "gatewayd/arm7/health"])
    sim = procs("sim", "-c", str(cfg))
    # wait for the step in the truth stream (4 s of free motion first); the truth reaches this
    # peer over its own connection to the simulator, learnt by gossip through the daemon
    wait_until(lambda: [w for w in col.of("/sim/truth/wrench") if w["contact"]], "applied wrench", 30,
               poll=0.05, info=lambda: (f"{len(col.of('/sim/truth/wrench'))} truth samples, "
                                        f"{len(col.of('/wrench/kf'))} kf samples; sim: {sim.output[-2000:]}"
                                        f"; daemon: {run.output[-2000:]}"))
    truth = col.of("/sim/truth/wrench")
    t_step = next(w["t"] for w in truth if w["contact"])
    f_true = np.array(next(w for w in truth if w["contact"])["force"])
    m_true = np.array(next(w for w in truth if w["contact"])["torque"])
    def held_samples():
        return [w for w in col.of("/wrench/kf") if w["valid"] and w["t"] > t_step + 1.5]
    col.wait_for(lambda: len(held_samples()) > 500, 30, "500 valid estimates under the wrench")
    held = held_samples()
    free = [w for w in col.of("/wrench/kf") if w["valid"] and t_step - 2.5 < w["t"] < t_step - 0.05]
    assert len(free) > 200, len(free)

    # no wrench: P_C stays low, no contact decision
    assert np.mean([w["contact"] for w in free]) < 0.02
    assert np.median([w["p_contact"] for w in free]) < 0.9

    # known wrench: the estimate converges (mean over the held part) and P_C rises
    F = np.array([w["force"] for w in held])
    M = np.array([w["torque"] for w in held])
    f_err = np.linalg.norm(F.mean(axis=0) - f_true)
    m_err = np.linalg.norm(M.mean(axis=0) - m_true)
    print(f"true f {f_true}, est {F.mean(axis=0)}, |err| {f_err:.2f} N; torque |err| {m_err:.3f} N·m")
    assert f_err < 0.15 * np.linalg.norm(f_true) + 1.0
    assert m_err < 0.5 * np.linalg.norm(m_true) + 0.2      # 1.0 N·m applied; a sign slip gives ~2
    assert np.mean([w["contact"] for w in held]) > 0.95
    assert np.median([w["p_contact"] for w in held]) > 0.99
