"""gatewayd.sim.measure.drive_measurements against the real emulator + driver data path."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gatewayd.drivers.base import DriverContext
from gatewayd.drivers.cia402 import Cia402Driver, Cia402Params
from gatewayd.drivers.cia402.emulator import EmulatedDrive
from gatewayd.settings import load_settings
from gatewayd.sim.measure import drive_measurements
from gatewayd.units import drive_scales
from conftest import FakePort, bound

CONFIG = Path(__file__).resolve().parents[2] / "config" / "arm7.yaml"
PERIOD = 1e-3



@pytest.fixture(scope="module")
def nodes():
    return load_settings(CONFIG).sources[0].params.nodes


def daemon_path(nodes, t, q, tau, sync_counter):
    """Emulated drives (one per node) → frames → Cia402Driver.update, one cycle per row."""
    params = Cia402Params(bus="can0", heartbeat_timeout_ms=None, nodes=list(nodes))
    port = FakePort()
    drv = Cia402Driver("drives", params, DriverContext(bus=lambda n: port, cycle_period_s=PERIOD,
                                                        clock=lambda: 0.0))
    (blk,), _, _ = bound(drv)
    emus = [EmulatedDrive(n) for n in drv.params.nodes]
    K, N = q.shape
    out = {k: np.empty((K, N)) for k in ("q", "dq", "tau")}
    for k in range(K):
        drv.on_sync(t[k], int(sync_counter[k]))
        for j, emu in enumerate(emus):
            for m in emu.frames(float(q[k, j]), 0.0, float(tau[k, j]), t[k], sync=True):
                port.feed_msg(m, t[k] + 1e-4 + 1e-5 * j)
        drv.update([blk], t[k] + 5e-4)
        for f in out:
            out[f][k] = blk.field(f)
    return out


def random_run(nodes, K, seed, gaps=False):
    rng = np.random.default_rng(seed)
    N = len(nodes)
    sync = np.arange(1, K + 1)
    if gaps:   # some SYNC periods without a sample (a lost frame set): n_sync = 2 or 3
        sync = np.cumsum(rng.choice([1, 1, 1, 1, 2, 3], K))
    t = 50.0 + sync * PERIOD
    # smooth-ish motion plus jumps of a few increments, across ±3 rad; occasional exact
    # half-increment positions (rounding ties) and torques beyond the current range (clipping)
    q = rng.uniform(-3, 3, N) + np.cumsum(rng.normal(0, 2e-4, (K, N)), axis=0)
    tau = rng.uniform(-60, 60, (K, N))
    k_pos = np.array([drive_scales(counts_per_turn=n.counts_per_turn, gear_ratio=n.gear_ratio,
                                   velocity_unit="rpm", current_unit="mA", torque_constant=1.0,
                                   rated_current_ma=None, rated_torque_nm=None).position for n in nodes])
    ties = rng.random((K, N)) < 0.02
    q[ties] = ((np.round(q / k_pos) + 0.5) * k_pos)[ties]
    tau[rng.random((K, N)) < 0.01] = 1e5
    tau[rng.random((K, N)) < 0.01] = -1e5
    return t, q, tau, sync


@pytest.mark.parametrize("gaps", [False, True])
def test_drive_measurements_match_emulator_and_driver(nodes, gaps):
    t, q, tau, sync = random_run(nodes, 400, seed=3 + gaps, gaps=gaps)
    ref = daemon_path(nodes, t, q, tau, sync)
    q_m, dq_m, tau_m = drive_measurements(t, q, tau, nodes, PERIOD)
    assert dq_m[0].tolist() == [0.0] * len(nodes)
    np.testing.assert_array_equal(q_m, ref["q"])         # bit for bit
    np.testing.assert_array_equal(dq_m, ref["dq"])
    np.testing.assert_array_equal(tau_m, ref["tau"])
    # and it is a real quantization: at most half an increment / current unit away
    assert np.max(np.abs(q_m - q)) > 0
    big = np.abs(tau) < 1e3
    assert np.max(np.abs(tau_m - tau)[big]) <= 0.5 * 2e-3 * 160 * 0.0705 + 1e-12


def test_drive_measurements_on_plant_run(nodes):
    """The arm7 plant (unquantized) through both paths: identical, and close to the truth."""
    from gatewayd.sim.arm7 import Arm7Plant, Arm7SimParams, default_scenario, run

    plant = Arm7Plant(Arm7SimParams(seed=5, robot_seed=2, wrench=default_scenario(0.3, 5)))
    r = run(plant, 300)
    ref = daemon_path(nodes, r["t"], r["q"], r["tau"], np.arange(1, 301))
    q_m, dq_m, tau_m = drive_measurements(r["t"], r["q"], r["tau"], nodes, PERIOD)
    np.testing.assert_array_equal(q_m, ref["q"])
    np.testing.assert_array_equal(dq_m, ref["dq"])
    np.testing.assert_array_equal(tau_m, ref["tau"])
    assert np.max(np.abs(dq_m[1:] - r["dq_true"][1:])) < 0.05     # ≈ 1 increment / ms


def test_drive_measurements_rejects_bad_shapes(nodes):
    with pytest.raises(ValueError):
        drive_measurements(np.arange(3) * PERIOD, np.zeros((3, 6)), np.zeros((3, 6)), nodes, PERIOD)
    with pytest.raises(ValueError):
        drive_measurements(np.zeros(3), np.zeros((3, 7)), np.zeros((3, 7)), nodes, PERIOD)
