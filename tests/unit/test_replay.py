"""`gatewayd replay`: a recorded candump log through the configured drivers, against golden values.

tests/data/arm7_short.log was recorded from the arm7 emulator (tests/data/make_arm7_log.py); the
golden file holds what the emulated drives were told to report in each cycle, before encoder and
current quantization. Four malformed frames in the log must be counted and skipped.
"""
from __future__ import annotations

import bisect
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import CONFIG, ROOT, derived_config

DATA = ROOT / "tests" / "data"


def test_replay_matches_golden_joint_values(tmp_path):
    out = tmp_path / "out.jsonl"
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "replay", str(DATA / "arm7_short.log"),
                        "-c", str(CONFIG / "arm7.yaml"), "--no-zenoh", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["sources"]["drives"]["malformed"] == 4   # 2 short TPDOs, 2 long heartbeats
    assert summary["unmapped"] == 0
    golden = json.loads((DATA / "arm7_short.golden.json").read_text())
    samples = [json.loads(l) for l in out.read_text().splitlines()]
    joints = [s for s in samples if s["key"] == "gatewayd/arm7/joints"]
    health = [s for s in samples if s["key"] == "gatewayd/arm7/health"]
    assert abs(len(joints) - len(golden)) <= 3
    assert health, "health is emitted in log time during replay"

    from gatewayd.settings import load_settings
    nodes = load_settings(CONFIG / "arm7.yaml").sources[0].params.nodes
    dpos = np.array([2 * math.pi / (n.counts_per_turn * n.gear_ratio) for n in nodes])
    dtau = np.array([(1e-3 if n.profile == "epos4" else n.rated_current_ma * 1e-6)
                     * n.gear_ratio * n.torque_constant for n in nodes])
    t_gold = [g["t"] for g in golden]
    valid = [j for j in joints if j["valid"]]
    assert len(valid) > 0.95 * len(joints)
    for j in valid:
        g = golden[bisect.bisect_right(t_gold, j["t"]) - 1]
        assert np.all(np.abs(np.array(j["q"]) - g["q"]) <= dpos * 0.5 + 1e-12), (j, g)
        assert np.all(np.abs(np.array(j["tau"]) - g["tau"]) <= dtau * 0.5 + 1e-9), (j, g)
    # time of a sample = receive time of its newest frame, in log time
    assert valid[0]["t"] > golden[0]["t"]


def test_replay_of_garbage_log_fails_cleanly(tmp_path):
    bad = tmp_path / "bad.log"
    bad.write_text("(1.0) can0 181#0102\nthis is not a candump line\n(2.0) can0 181#zz\n")
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "replay", str(bad), "-c",
                        str(CONFIG / "arm7.yaml"), "--no-zenoh"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["bad_records"] == 2 and summary["records"] == 1
    assert summary["sources"]["drives"]["malformed"] == 1     # the 2-byte TPDO


def test_covariance_scale_is_what_the_daemon_publishes(tmp_path):
    """`covariance_scale` as a user sets it in the config: replaying the same log, the published
    `wrench/kf` has the same mean and κ times the covariance, and its P_C comes from that wider
    Gaussian: less sure either way, i.e. nearer ½ (arm7.yaml's kf has P_C = P(F_C > 5 N), so
    below 5 N a wider Gaussian raises it, above lowers it)."""
    def published(kappa: float) -> list[dict]:
        def patch(d):
            d["estimators"] = [e for e in d["estimators"] if e["name"] == "kf"]
            d["estimators"][0]["covariance_scale"] = kappa
        cfg = derived_config(tmp_path, patch=patch, name=f"k{kappa:g}.yaml")
        out = tmp_path / f"k{kappa:g}.jsonl"
        r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "replay", str(DATA / "arm7_short.log"),
                            "-c", str(cfg), "--no-zenoh", "--out", str(out)],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        return [s for s in map(json.loads, out.read_text().splitlines()) if s["key"] == "gatewayd/arm7/wrench/kf"]

    one, four = published(1.0), published(4.0)
    assert len(one) == len(four) > 100
    for a, b in zip(one, four):
        assert a["force"] == b["force"] and a["torque"] == b["torque"] and a["valid"] == b["valid"]
        np.testing.assert_allclose(np.array(b["cov"]), 4.0 * np.array(a["cov"]), rtol=1e-12)
        assert abs(b["p_contact"] - 0.5) <= abs(a["p_contact"] - 0.5) + 1e-12
    assert any(abs(b["p_contact"] - a["p_contact"]) > 1e-3 for a, b in zip(one, four) if a["valid"])


@pytest.mark.parametrize("stamp", ["1e30", "nan", "-5.0", "1797323689.433350"])
def test_a_record_with_an_absurd_timestamp_is_a_bad_record(tmp_path, stamp):
    """A TPDO stamped NaN, 1e30, negative or two days off, inserted into the short arm7 log: counted
    in bad_records and skipped — no `cycle failed`, no false heartbeat loss."""
    lines = (DATA / "arm7_short.log").read_text().splitlines()
    lines.insert(len(lines) // 2, f"({stamp}) can0 181#C43E000014000000 R")
    log = tmp_path / "stamped.log"
    log.write_text("\n".join(lines) + "\n")
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "replay", str(log), "-c",
                        str(CONFIG / "arm7.yaml"), "--no-zenoh"], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "cycle failed" not in r.stderr and "Traceback" not in r.stderr, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["bad_records"] == 1
    assert summary["sources"]["drives"]["heartbeat_lost"] == 0
    assert summary["records"] == len(lines) - 1


def test_an_injected_position_jump_is_implausible_and_invalid(tmp_path):
    """A TPDO whose position is further from the previous one than joint 1's URDF velocity
    limit allows in one SYNC period (1 ms; 1e6 counts ≈ 9.6 rad at the joint) is counted as
    implausible and that cycle's joints sample is invalid (joint 1's valid_mask bit clear); the
    wrench estimators see it as invalid input. The next genuine frame (the step back) is
    implausible too; then the joint is valid again."""
    lines = (DATA / "arm7_short.log").read_text().splitlines()
    i = [k for k, l in enumerate(lines) if " 181#" in l][150]
    ts, bus, frame = lines[i].split(" ", 2)
    data = frame.split("#", 1)[1].split()[0]
    lines[i] = f"{ts} {bus} 181#40420F00{data[8:]} R"
    log = tmp_path / "inject.log"
    log.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out.jsonl"
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "replay", str(log), "-c",
                        str(CONFIG / "arm7.yaml"), "--no-zenoh", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["sources"]["drives"]["implausible"] == 2
    t_inj = float(ts.strip("()"))
    samples = [json.loads(l) for l in out.read_text().splitlines()]
    joints = [s for s in samples if s["key"] == "gatewayd/arm7/joints"]
    at = [j for j in joints if abs(j["t"] - t_inj) < 2e-3]
    bad = [j for j in at if not j["valid"] and not j["valid_mask"] & 1]
    assert bad and all(abs(j["q"][0]) < 9 or not j["valid"] for j in joints), "the jump is never valid"
    assert any(j["valid"] for j in joints if j["t"] > t_inj + 5e-3), "valid again afterwards"
    kf = [s for s in samples if s["key"] == "gatewayd/arm7/wrench/kf" and abs(s["t"] - bad[0]["t"]) < 1e-9]
    assert kf and not any(s["valid"] for s in kf)
