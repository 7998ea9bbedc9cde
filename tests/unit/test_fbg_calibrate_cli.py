"""`gatewayd fbg-calibrate radii|stiffness|free`: recorded data in, config fragment and report out."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import yaml

from conftest import CONFIG, ROOT
from gatewayd.estimators.fbg_shape import TABLE_I_RADII_UM, FbgShape, wavelength_from_strain
from gatewayd.sim.fbg_tendon import FbgTendonPlant, FbgTendonSimParams


def run(*args):
    return subprocess.run([sys.executable, "-m", "gatewayd.cli", "fbg-calibrate", *map(str, args),
                           "-c", str(CONFIG / "fbg_tendon.yaml")], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def test_radii_from_slots_of_known_curvature(tmp_path):
    from test_fbg_estimators import _slot_strains
    rng = np.random.default_rng(1)
    true = TABLE_I_RADII_UM + rng.normal(0, 15, (3, 8))
    sh, ks, fibs, eps = _slot_strains(true, [2.0, 3.0, 4.0, 5.0], rng)
    data = {"curvature_1pm": ks.tolist(), "aligned_fibre": fibs.tolist(),
            "wavelengths_nm": wavelength_from_strain(eps, sh.lam0).tolist(),
            "reference_nm": [wavelength_from_strain(np.full(24, 2e-5), sh.lam0).tolist()]}
    f = tmp_path / "slots.json"
    f.write_text(json.dumps(data))
    r = run("radii", f, "-o", tmp_path / "radii.yaml")
    assert r.returncode == 0, r.stderr
    assert "Calibrated fibre distances" in r.stderr
    entries = yaml.safe_load((tmp_path / "radii.yaml").read_text())["estimators"]
    assert {e["name"] for e in entries} == {"fbg_rigid", "fbg_cosserat"}
    np.testing.assert_allclose(entries[0]["radii_um"], true, atol=0.3)


def test_stiffness_from_load_experiments(tmp_path):
    plant = FbgTendonPlant(FbgTendonSimParams(seed=5, repetitions=1, cache=False))
    lam, T, F = [], [], []
    for k in range(int(plant.cycle_s / plant.dt)):
        plant.step()
        if k % 25 == 0 and np.linalg.norm(plant.f_true) > 0.02:
            lam.append(plant.wavelengths_nm.tolist())
            T.append((plant.tau_joint_meas / plant.params.pulley_radius_m).tolist())
            F.append(plant.f_true.tolist())
    f = tmp_path / "loads.json"
    f.write_text(json.dumps({"wavelengths_nm": lam, "tensions_N": T, "forces_N": F}))
    r = run("stiffness", f)
    assert r.returncode == 0, r.stderr
    assert "Stiffness calibration" in r.stderr
    entries = {e["type"]: e for e in yaml.safe_load(r.stdout)["estimators"]}
    EI = np.array(entries["fbg_cosserat"]["EI"])
    assert EI.shape == (len(FbgShape().s_sites),) and np.all(EI > 0)
    assert len(entries["fbg_rigid"]["K_theta"]) >= 2
    bad = tmp_path / "bad.json"
    bad.write_text('{"wavelengths_nm": [[1]]}')
    r = run("stiffness", bad)
    assert r.returncode == 2 and "bad.json" in r.stderr and "Traceback" not in r.stderr


def test_free_motion_self_calibration(tmp_path):
    """``fbg-calibrate free``: radii from free tendon motion (tip free, tensions measured) on a
    plant whose true radii are off Table I; the fragment carries the radii and their σ."""
    err = np.random.default_rng(4).normal(0, 15, (3, 8))
    plant = FbgTendonPlant(FbgTendonSimParams(seed=6, scenario="free", dt=0.004, cache=False,
                                              radii_error_um=tuple(map(tuple, err.tolist()))))
    lam, T = [], []
    for k in range(int(plant.cycle_s / plant.dt)):
        plant.step()
        if k % 5 == 0:
            lam.append(plant.wavelengths_nm.tolist())
            T.append((plant.tau_joint_meas / plant.params.pulley_radius_m).tolist())
    f = tmp_path / "free.json"
    f.write_text(json.dumps({"wavelengths_nm": lam, "tensions_N": T}))
    r = run("free", f, "-o", tmp_path / "free.yaml")
    assert r.returncode == 0, r.stderr
    assert "[free]" in r.stderr
    entries = yaml.safe_load((tmp_path / "free.yaml").read_text())["estimators"]
    assert {e["name"] for e in entries} == {"fbg_rigid", "fbg_cosserat"}
    np.testing.assert_allclose(entries[0]["radii_um"], TABLE_I_RADII_UM + err, atol=0.5)
    assert np.max(entries[0]["radii_std_um"]) < 0.5
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"wavelengths_nm": lam[:2], "tensions_N": T[:1]}))
    r = run("free", bad)
    assert r.returncode == 2 and "bad.json" in r.stderr and "Traceback" not in r.stderr
