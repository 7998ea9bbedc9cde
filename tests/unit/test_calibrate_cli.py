"""`gatewayd calibrate`: a free-motion CAN log → the Kalman noise model (Wahrburg eqs. 13, 14, 16).

The log is synthesised offline (no real time needed): the arm7 plant in free motion, its drive
frames encoded by the emulated drives exactly as on the bus, SYNC and heartbeats, candump format.
"""
from __future__ import annotations

import subprocess
import sys

import can
import numpy as np
import yaml

from conftest import CONFIG, ROOT
from gatewayd.drivers.cia402.emulator import EmulatedDrive
from gatewayd.estimators.kalman import KalmanParams
from gatewayd.settings import load_settings
from gatewayd.sim.arm7 import Arm7Plant, Arm7SimParams, free_motion_scenario


def write_free_motion_log(path, seconds: float, seed: int = 11, **robot) -> None:
    s = load_settings(CONFIG / "arm7.yaml")
    drives = [EmulatedDrive(n) for n in s.sources[0].params.nodes]
    plant = Arm7Plant(Arm7SimParams(seed=seed, robot_seed=7, wrench=free_motion_scenario(seconds), **robot))
    writer = can.Logger(str(path))
    t0 = 1.8e9
    for k in range(int(seconds * 1000)):
        t = t0 + k * 1e-3
        writer.on_message_received(can.Message(timestamp=t, arbitration_id=0x80, data=b"",
                                               is_extended_id=False, channel="can0"))
        plant.step()
        for j, d in enumerate(drives):
            for m in d.frames(float(plant.q_meas[j]), float(plant.dq_meas[j]),
                              float(plant.tau_joint_meas[j]), t, sync=True):
                m.timestamp, m.channel = t + 2e-5 * (j + 1), "can0"
                writer.on_message_received(m.to_message())
            if k % 100 == 0:
                writer.on_message_received(can.Message(timestamp=t + 3e-4, arbitration_id=0x700 + d.node_id,
                                                       data=[5], is_extended_id=False, channel="can0"))
    writer.stop()


def test_calibrate_writes_a_valid_fragment(tmp_path):
    log = tmp_path / "free.log"
    write_free_motion_log(log, 14.0)
    out = tmp_path / "kf.yaml"
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "calibrate", str(log), "-c",
                        str(CONFIG / "arm7.yaml"), "--estimator", "kf", "-o", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "noise calibration" in r.stderr and "joint1" in r.stderr     # the printed report
    frag = yaml.safe_load(out.read_text())
    (entry,) = frag["estimators"]
    assert entry["name"] == "kf" and entry["type"] == "kalman"
    params = KalmanParams.model_validate({k: v for k, v in entry.items() if k not in ("name", "type")})
    # the drives quantize q̇ to one count per ms: σ_q̇ is of that order (EPOS4 9.6e-3 rad/s/count)
    sq = np.sqrt(params.Q_qdot)
    assert np.all(sq > 5e-4) and np.all(sq < 2e-2), sq
    assert np.all(np.asarray(params.Q_p_standstill) > 0) and np.all(np.asarray(params.Q_p_moving) > 0)
    # the standstill correlation times: between T₀ (white) and the 100 ms batch-means block
    tau = np.asarray(params.Q_p_correlation_standstill_s)
    assert tau.shape == (7,) and np.all((tau >= 1e-3) & (tau <= 0.1)), tau
    # the committed arm7 values were calibrated the same way on the same simulated robot
    ref = load_settings(CONFIG / "arm7.yaml").estimators[0].params
    ratio = np.asarray(params.Q_qdot) / np.asarray(ref.Q_qdot)
    assert np.all((ratio > 0.3) & (ratio < 3.0)), ratio
    # κ is not identifiable from free motion (docs/estimators.md): kept, and said so
    assert params.covariance_scale == ref.covariance_scale != 1.0
    assert f"covariance_scale {ref.covariance_scale:g} is kept from the config" in r.stderr
    # the model was identified too: a physical link per joint, the armature and the friction
    assert "model identification" in r.stderr
    assert sorted(params.inertial) == [f"joint{i}" for i in range(1, 8)] and len(params.armature) == 7


def calibrate(logs, out, *extra):
    return subprocess.run([sys.executable, "-m", "gatewayd.cli", "calibrate", *map(str, logs), "-c",
                           str(CONFIG / "arm7.yaml"), "--estimator", "kf", "-o", str(out), *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_calibrate_identifies_a_robot_heavier_than_its_urdf(tmp_path):
    """Two logs of a robot whose links are 15 % heavier than the configured model says: without
    identification (the configured links kept) the noise model is left with a gravity bias and
    `calibrate` warns; with it (the default) the bias is gone and the fragment runs —
    check-config accepts it."""
    logs = [tmp_path / f"free{i}.log" for i in (1, 2)]
    heavy = np.full(7, 1.15)
    for i, log in enumerate(logs):
        write_free_motion_log(log, 9.0, seed=21 + i, mass_scale=heavy, inertia_scale=heavy)
    r = calibrate(logs, tmp_path / "kept.yaml", "--no-identify")
    assert r.returncode == 0, r.stderr
    assert "warning: joint2: the moving friction-model error has a mean" in r.stderr, r.stderr
    (kept,) = yaml.safe_load((tmp_path / "kept.yaml").read_text())["estimators"]
    configured = load_settings(CONFIG / "arm7.yaml").estimators[0].params
    assert kept.get("inertial") == configured.inertial          # the configured model, as it was
    out = tmp_path / "kf.yaml"
    r = calibrate(logs, out)
    assert r.returncode == 0, r.stderr
    assert "in 2 log(s)" in r.stderr and "mean" not in "".join(
        ln for ln in r.stderr.splitlines() if ln.startswith("warning: joint2")), r.stderr
    (entry,) = yaml.safe_load(out.read_text())["estimators"]
    masses = [entry["inertial"][f"joint{i}"][0] for i in (2, 3, 4)]
    nominal = [4.0, 3.2, 3.3]                                     # the URDF's links 2–4
    assert all(m > n for m, n in zip(masses, nominal)), masses      # heavier, as the robot is
    # the fragment is a config: pasted under `estimators:` it passes check-config
    cfg = yaml.safe_load((CONFIG / "arm7.yaml").read_text())
    cfg["estimators"] = [entry]
    (tmp_path / "arm7.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "check-config", str(tmp_path / "arm7.yaml")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
