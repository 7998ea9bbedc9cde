"""Calibration of δ_model,⋆ from free-motion data (quasi_static.calibrate_delta_model, eq. 8).

Seeds are fixed and below 1000; bench/soft_arm.py calibrates on seeds ≥ 3000.
"""
from __future__ import annotations

import numpy as np
import pytest

from gatewayd.estimators.quasi_static import (DELTA_MODEL_DYN, QuasiStaticEstimator,
                                              calibrate_delta_model)
from gatewayd.sim.soft_arm import SoftArmPlant, SoftArmSimParams


def test_constant_friction_gives_the_closed_form():
    """δ_fric constant: ∂ℓ/∂s = 0 ⇒ s = 3·rms(τ̂_ext), δ = 3·rms − δ_fric (clamped at 0)."""
    rng = np.random.default_rng(1)
    r = rng.normal(size=(5000, 3)) * [0.2, 0.5, 0.01]
    a = np.tile([0.1, 0.3, 0.2], (5000, 1))
    d = calibrate_delta_model(r, a)
    expect = np.maximum(3.0 * np.sqrt(np.mean(r * r, axis=0)) - a[0], 0.0)
    np.testing.assert_allclose(d, expect, atol=2e-5)
    assert d[2] == 0.0                    # spread below the friction bound alone: δ_model = 0
    d5 = calibrate_delta_model(r, a, bound_sigmas=5.0)      # another reading of the bound
    np.testing.assert_allclose(d5[:2], 5.0 * np.sqrt(np.mean(r[:, :2] ** 2, axis=0)) - a[0, :2], atol=2e-5)


def test_varying_friction_recovers_the_model_deviation():
    """τ̂_ext,i ~ N(0, ((δ_fric,i(p) + δ_i)/3)²) with δ_fric varying per sample: ML recovers δ."""
    rng = np.random.default_rng(2)
    n = 40000
    delta = np.array([2.0, 1.5, 0.3, 0.0])
    a = rng.uniform(0.05, 0.6, size=(n, 4))
    r = (a + delta) / 3.0 * rng.normal(size=(n, 4))
    d = calibrate_delta_model(r, a)
    np.testing.assert_allclose(d[:3], delta[:3], rtol=0.03)
    assert d[3] < 0.03
    # the naive closed form with the mean friction is biased here; ML is not
    naive = 3.0 * np.sqrt(np.mean(r * r, axis=0)) - a.mean(axis=0)
    assert abs(naive[2] - 0.3) > abs(d[2] - 0.3)


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError):
        calibrate_delta_model(np.zeros((10, 7)), np.zeros((10, 6)))
    with pytest.raises(ValueError):
        calibrate_delta_model(np.zeros((1, 7)), np.zeros((1, 7)))
    with pytest.raises(ValueError):
        calibrate_delta_model(np.full((10, 7), np.nan), np.zeros((10, 7)))
    with pytest.raises(ValueError):
        calibrate_delta_model(np.zeros((10, 7)), -np.ones((10, 7)))


def _moving_free_samples(est: QuasiStaticEstimator, seed: int, n: int, scale: float,
                         force: bool = False):
    """Independent free (or loaded) poses in the dynamic deviation state; returns τ̂_ext, δ_fric
    (paper order), and the z-scores of F̂ − F per axis."""
    plant = SoftArmPlant(SoftArmSimParams(seed=seed, delta_model_dyn=[scale * x for x in DELTA_MODEL_DYN]))
    rng = np.random.default_rng(seed + 1)
    back = np.argsort(est.paper_of_model)
    tau, dfric, z = [], [], []
    for _ in range(n):
        f = rng.normal(size=3) * rng.uniform(0, 4) if force else np.zeros(3)
        plant.pose(plant.random_pose(), force=f, moving=True)
        out = est.step(1.0, {"joints": {"q": plant.q_meas, "dq": plant.dq_meas},
                             "pressures": {"p": plant.pressures}}, True)
        tau.append(est.tau_ext[back])
        dfric.append(est.delta_fric[back])
        z.append(np.abs(out.wrench.force - f) / np.sqrt(np.diag(out.wrench.cov)))
    return np.array(tau), np.array(dfric), np.array(z)


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_calibration_on_the_plant_and_held_out_coverage(scale):
    """Calibrated on free moving poses of one seed, checked on loaded poses of another: the
    calibrated δ_model,dyn is the simulated one (× scale) and its 1σ/2σ/3σ coverage holds; with
    scale 0.5 the paper's δ over-covers (its 1σ interval covers far more than 68 %)."""
    est = QuasiStaticEstimator.default("cal", covariance="dyn")
    tau, dfric, _ = _moving_free_samples(est, 31, 2500, scale)
    d = calibrate_delta_model(tau, dfric)
    truth = scale * np.asarray(DELTA_MODEL_DYN)
    # clip(z, ±3) has std 0.987: the ML estimate sits ≈ 1.3 % below the simulated δ's
    np.testing.assert_allclose(d, truth, rtol=0.1, atol=0.05)
    cal = QuasiStaticEstimator.default("cal", covariance="dyn", delta_model_dyn=list(d))
    _, _, z = _moving_free_samples(cal, 41, 2500, scale, force=True)
    for k, target in ((1, 0.6827), (2, 0.9545), (3, 0.9973)):
        assert abs(np.mean(z <= k) - target) <= 0.03, (k, np.mean(z <= k))
    paper = QuasiStaticEstimator.default("paper", covariance="dyn")
    _, _, zp = _moving_free_samples(paper, 41, 800, scale, force=True)
    if scale < 1.0:
        assert np.mean(zp <= 1) > 0.6827 + 0.1
    else:
        assert abs(np.mean(zp <= 1) - 0.6827) <= 0.04
