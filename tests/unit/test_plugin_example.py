"""The third-party plugin walkthrough of docs/plugins.md works as written: examples/loadcell is a
package with a `loadcell` driver and a `loadcell_wrench` estimator, found through its entry
points; `gatewayd check-config` accepts its config and `gatewayd replay` of a CAN log turns the
cell's frames into the published wrench and contact streams."""
from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import ROOT

EXAMPLE = ROOT / "examples" / "loadcell"


def _env(tmp_path):
    """The example importable and its entry points registered, as `pip install` would."""
    dist = tmp_path / "site" / "gatewayd_loadcell-0.1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: gatewayd-loadcell\nVersion: 0.1.0\n")
    import tomllib
    eps = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]["entry-points"]
    (dist / "entry_points.txt").write_text("".join(
        f"[{group}]\n" + "".join(f"{k} = {v}\n" for k, v in items.items()) + "\n"
        for group, items in eps.items()))
    path = os.pathsep.join([str(tmp_path / "site"), str(EXAMPLE), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path}


def _gatewayd(env, *args):
    return subprocess.run([sys.executable, "-m", "gatewayd.cli", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)


def test_the_example_plugins_run_through_the_cli(tmp_path):
    sys.path.insert(0, str(EXAMPLE))
    try:
        from gatewayd_loadcell import frames
    finally:
        sys.path.remove(str(EXAMPLE))
    env = _env(tmp_path)
    cfg = EXAMPLE / "loadcell.yaml"
    r = _gatewayd(env, "check-config", str(cfg))
    assert r.returncode == 0, r.stdout + r.stderr

    # 300 samples at 1 kHz: free (0 N), then a 5 N push along z; one short frame, one skipped counter
    t0, lines, pushes = 1.8e9, [], {}
    for k in range(300):
        f_n = 0.0 if k < 150 else 5.0
        counter = k + (1 if k >= 200 else 0)                    # sample 200: a counter jump
        data = frames.encode(round(f_n * 1000), counter)
        lines.append(f"({t0 + k * 1e-3:.6f}) can0 {frames.cob_id(5):03X}#{data.hex().upper()}")
        pushes[round(t0 + k * 1e-3, 6)] = f_n
    lines.insert(100, f"({t0 + 0.0995:.6f}) can0 {frames.cob_id(5):03X}#0102")
    log = tmp_path / "cell.log"
    log.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out.jsonl"
    r = _gatewayd(env, "replay", str(log), "-c", str(cfg), "--no-zenoh", "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["sources"]["cell"]["malformed"] == 1 and summary["sources"]["cell"]["gaps"] == 1
    samples = [json.loads(line) for line in out.read_text().splitlines()]
    wrench = [s for s in samples if s["key"] == "gatewayd/gripper/wrench/grip"]
    contact = [s for s in samples if s["key"] == "gatewayd/gripper/contact/grip"]
    assert len(contact) == len(wrench)
    invalid = [w for w in wrench if not w["valid"]]
    assert len(invalid) <= 1 and all(w["t"] <= t0 for w in invalid), \
        "only replay's first idle cycle, at the first record, before any frame was decoded"
    valid = [(w, c) for w, c in zip(wrench, contact) if w["valid"]]
    assert len(valid) >= 295
    for w, c in valid:
        assert w["torque"] is None
        truth = pushes[round(w["t"], 6)]
        assert abs(w["force"][2] - truth) < 1e-9 and w["force"][:2] == [0.0, 0.0]
        assert c["contact"] == (truth > 1.0)
