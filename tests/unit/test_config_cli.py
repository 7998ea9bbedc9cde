"""`gatewayd check-config`: every problem as FILE:LINE: message, exit status 2."""
from __future__ import annotations

import re
import subprocess
import sys
import textwrap

import pytest

from conftest import CONFIG, ROOT

SHIPPED = sorted(p for p in CONFIG.glob("*.yaml") if not p.name.endswith(".generated.yaml"))


def check(*paths):
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "check-config", *map(str, paths)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    return r.returncode, r.stdout + r.stderr


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_configs_are_valid(path):
    rc, out = check(path)
    assert rc == 0, out
    assert "ok" in out


GOOD_HEAD = """\
robot: r1
buses:
  can0: {interface: virtual, channel: x}
sources:
  - name: drives
    driver: cia402
    bus: can0
    nodes:
"""


def write(tmp_path, body, name="bad.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(body))
    return p


def problems(out):
    return [l for l in out.splitlines() if re.match(r"^.+:\d+: .+", l)]


def test_every_problem_reported_with_its_line(tmp_path):
    p = write(tmp_path, GOOD_HEAD + """\
      - {name: j1, node_id: 1, profile: epos4, counts_per_turn: 4096, torque_constant: 0.07}
      - {name: j2, node_id: 1, profile: epos4, counts_per_turn: 4096, torque_constant: 0.07}
      - {name: j3, node_id: 300, profile: epos4, counts_per_turn: 4096, torque_constant: 0.07}
      - {name: j4, node_id: 4, profile: elmo, counts_per_turn: 4096, torque_constant: 0.07}
cycle:
  rate_hz: 1000
  bogus: 1
""")
    rc, out = check(p)
    assert rc == 2
    lines = problems(out)
    assert any(l.startswith(f"{p}:15: ") and "unknown key 'bogus'" in l for l in lines), out
    assert any(l.startswith(f"{p}:11: ") and "less than or equal to 127" in l for l in lines), out
    assert any(l.startswith(f"{p}:12: ") and "rated_current_ma" in l for l in lines), out
    assert len(lines) >= 3


def test_duplicate_node_id_and_missing_bus(tmp_path):
    p = write(tmp_path, GOOD_HEAD.replace("bus: can0", "bus: can1") + """\
      - {name: j1, node_id: 1, profile: epos4, counts_per_turn: 4096, torque_constant: 0.07}
      - {name: j2, node_id: 1, profile: epos4, counts_per_turn: 4096, torque_constant: 0.07}
    """)
    rc, out = check(p)
    assert rc == 2
    assert f"{p}:10: sources[0].nodes[1].node_id: node id 1 already used by nodes[0]" in out, out
    p2 = write(tmp_path, GOOD_HEAD.replace("bus: can0", "bus: can1") + """\
      - {name: j1, node_id: 1, profile: epos4, counts_per_turn: 4096, torque_constant: 0.07}
    """, "nobus.yaml")
    rc, out = check(p2)
    assert rc == 2 and f"{p2}:7: sources[0].bus: no bus named 'can1'" in out, out


def test_duplicate_yaml_keys_refused(tmp_path):
    p = write(tmp_path, """\
    robot: r1
    robot: r2
    sources: []
    """)
    rc, out = check(p)
    assert rc == 2
    assert f"{p}:2: duplicate key 'robot' (first defined at line 1)" in out, out


def test_unknown_driver_and_oversized_pdo(tmp_path):
    p = write(tmp_path, GOOD_HEAD + """\
      - name: j1
        node_id: 1
        profile: epos4
        counts_per_turn: 4096
        torque_constant: 0.07
        tpdos:
          - {number: 1, objects: [position_actual, current_actual, statusword]}
      - {name: j2, node_id: 2, profile: epos4, counts_per_turn: 4096, torque_constant: 0.07, tpdos: [{number: 1, objects: [nonsense]}]}
  - name: other
    driver: warpdrive
    """)
    rc, out = check(p)
    assert rc == 2
    assert re.search(rf"{re.escape(str(p))}:15: .*10 bytes; a classic CAN frame holds 8", out), out
    assert re.search(rf"{re.escape(str(p))}:16: .*unknown object 'nonsense'", out), out
    assert re.search(rf"{re.escape(str(p))}:18: unknown driver 'warpdrive'", out), out


def test_missing_file_and_yaml_syntax(tmp_path):
    rc, out = check(tmp_path / "nope.yaml")
    assert rc == 2 and ":1: file not found" in out
    p = write(tmp_path, "robot: [unclosed\n")
    rc, out = check(p)
    assert rc == 2 and re.search(rf"{re.escape(str(p))}:\d+: invalid YAML", out), out


def test_run_refuses_bad_config_with_exit_2(tmp_path):
    p = write(tmp_path, "robot: r1\nsources: []\nfoo: 1\n")
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "run", "-c", str(p)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert f"{p}:3: unknown key 'foo'" in r.stdout


@pytest.mark.parametrize("value, says", [
    ("!!int x", "!!int cannot hold 'x'"), ("!!float x", "!!float cannot hold 'x'"),
    ("!!timestamp 2020-13-45", "!!timestamp cannot hold '2020-13-45'"),
    ("!!bool maybe", "!!bool cannot hold 'maybe'")])
def test_a_standard_tag_with_a_bad_value_is_a_located_problem(tmp_path, value, says):
    """A tag's constructor failing (ValueError, KeyError) is FILE:LINE and exit 2, not a traceback."""
    p = tmp_path / "t.yaml"
    p.write_text(f"robot: r1\ndescription: {value}\n")
    rc, out = check(p)
    assert rc == 2, out
    assert f"{p}:2: refused YAML: {says}" in out and "Traceback" not in out


def _set(path, value):
    def patch(data):
        node = data
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
    return patch


@pytest.mark.parametrize("loc, value, says", [
    (("estimators", 1, "urdf"), "/nonexistent/arm7.urdf",
     "estimator 'gmo' cannot be built: robot model '/nonexistent/arm7.urdf': no such file"),
    (("estimators", 0, "armature"), [0.3, 0.3, 0.2],
     "estimator 'kf' cannot be built: armature: expected one value or 7 values"),
    (("estimators", 0, "inertial"), {"joint9": [1.0, 0, 0, 0.1, 0.02, 0, 0.02, 0, 0, 0.01]},
     "estimator 'kf' cannot be built: inertial: no joint 'joint9' in the robot model (joints: joint1, joint2"),
], ids=["missing-urdf", "armature-shape", "inertial-joint"])
def test_check_config_builds_what_run_builds(tmp_path, zport, loc, value, says):
    """A config that `run` cannot build fails check-config too, with FILE:LINE and exit 2 — and
    `run` itself refuses it the same way instead of exiting 1 without a location."""
    from conftest import derived_config
    cfg = derived_config(tmp_path, zenoh_port=zport, patch=_set(loc, value))
    text = cfg.read_text().splitlines()
    start = text.index("estimators:")
    entries = [i for i, ln in enumerate(text[start:], start + 1) if ln.startswith("- ")]
    line = entries[loc[1]]                     # the estimator's entry (its first line)
    rc, out = check(cfg)
    assert rc == 2 and f"{cfg}:{line}: {says}" in out, out
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "run", "-c", str(cfg)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"{cfg}:{line}: {says}" in r.stdout + r.stderr, r.stdout + r.stderr


def test_publish_encodings_name_streams_of_this_config(tmp_path):
    """Keys of publish.encodings are checked against the streams the built config publishes
    (the drivers' and estimators' own streams included), at their line."""
    import yaml
    data = yaml.safe_load((CONFIG / "fbg_tendon.yaml").read_text())
    data.setdefault("publish", {})["encodings"] = {"fbg/peaks": "json", "wrench": "json"}
    ok = tmp_path / "ok.yaml"
    ok.write_text(yaml.safe_dump(data, sort_keys=False))
    rc, out = check(ok)
    assert rc == 0, out
    data["publish"]["encodings"] = {"fbg/peaks": "json", "jionts": "json"}
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data, sort_keys=False))
    rc, out = check(bad)
    assert rc == 2, out
    line = next(i for i, l in enumerate(bad.read_text().splitlines(), 1) if "jionts" in l)
    assert f"{bad}:{line}: " in out and "no stream 'jionts'" in out, out


def test_an_unphysical_identified_link_is_refused_at_its_line(tmp_path):
    """`inertial` (written by `gatewayd calibrate`) must be a physical rigid body: here
    I_xx > I_yy + I_zz (the triangle inequality) — FILE:LINE of the link, exit 2."""
    text = (CONFIG / "arm7.yaml").read_text().splitlines()
    i = next(k for k, ln in enumerate(text) if ln.strip().startswith("- name: kf"))
    indent = " " * (len(text[i + 1]) - len(text[i + 1].lstrip()))
    text[i + 1:i + 1] = [f"{indent}inertial:", f"{indent}  joint2: [4.0, 0, 0, 0.4, 0.5, 0, 0.05, 0, 0, 0.05]"]
    p = tmp_path / "arm7.yaml"
    p.write_text("\n".join(text) + "\n")
    rc, out = check(p)
    assert rc == 2, out
    assert re.search(rf"{re.escape(str(p))}:{i + 3}: .*inertial.joint2: .*not a physical rigid body", out), out


@pytest.mark.parametrize("setup", ["arm7", "soft_arm"])
def test_what_run_builds_loads_no_calibration_only_scipy(setup):
    """check-config builds what `run` builds; the daemon never calibrates, so scipy.signal,
    scipy.optimize and scipy.stats (≈ 1–2 s of every start on a 2-core machine) stay unloaded.
    (fbg_tendon's shape interpolation needs scipy.interpolate, which loads scipy.optimize.)"""
    code = ("import sys; from gatewayd.cli import main; rc = main(['check-config', sys.argv[1]]); "
            "print(sorted(m for m in ('scipy.signal', 'scipy.optimize', 'scipy.stats') if m in sys.modules)); "
            "sys.exit(rc)")
    r = subprocess.run([sys.executable, "-c", code, str(CONFIG / f"{setup}.yaml")], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]", r.stdout
