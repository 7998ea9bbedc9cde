"""The synthetic N-joint plant (gatewayd/sim/joints.py) behind bench/scaling.py."""
from __future__ import annotations

import sys
import time

import can
import numpy as np
import pytest
import yaml

from conftest import ROOT
from gatewayd.sim.joints import JointsPlant


def test_joints_follow_their_sines_and_dq_is_the_derivative():
    p = JointsPlant(joints=28, dt=1e-3, seed=3)
    q0 = p.q_meas.copy()
    p.step()
    assert p.q_meas.shape == (28,) and np.all(np.abs(p.q_meas) <= 0.8)
    assert np.allclose((p.q_meas - q0) / 1e-3, p.dq_meas, atol=0.02)
    with pytest.raises(ValueError):
        JointsPlant(joints=0)


def test_a_28_drive_config_on_four_buses_builds_its_simulator(tmp_path):
    sys.path.insert(0, str(ROOT / "bench"))
    import scaling
    from gatewayd.settings import load_settings
    from gatewayd.sim import Simulator
    path = tmp_path / "d28.yaml"
    path.write_text(yaml.safe_dump(scaling.drives_config(28), sort_keys=False))
    s = load_settings(path)
    ch = f"scaling-{time.time_ns()}"
    sim = Simulator(s, lambda name, cfg: can.Bus(interface="virtual", channel=f"{ch}-{name}"))
    try:
        assert len(sim.emulators) == 4 and sum(len(e.drives) for e in sim.emulators) == 28
        assert [e.steps_plant for e in sim.emulators] == [True, False, False, False]
        emu = sim.emulators[3]
        frames = emu.drives[6].frames(*(float(v[27]) for v in (sim.plant.q_meas, sim.plant.dq_meas,
                                                                sim.plant.tau_joint_meas)), 0.0, sync=True)
        assert frames and frames[0].arbitration_id == 0x187
    finally:
        for b in sim.buses:
            b.shutdown()
