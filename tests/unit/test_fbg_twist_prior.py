"""Torsion in the Cosserat model, the base-axis "no axial force" prior, the tension range, the
simulator's "random" scenario and the radii self-calibration from free tendon motion (issue 13)."""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from gatewayd.estimators.fbg_calibration import calibrate_free, model_error_std
from gatewayd.estimators.fbg_force import (EI_DEFAULT, CosseratForceEstimator, RigidLinkForceEstimator,
                                           TendonParams, tendon_moment_matrix)
from gatewayd.estimators.fbg_shape import TABLE_I_RADII_UM, FbgShape, wavelength_from_strain
from gatewayd.sim.fbg_tendon import (FbgTendonPlant, FbgTendonSimParams, RodParams, draw_radii_error_um,
                                     draw_tensions, solve_rod)

T_BENT = np.array([9.0, 1.0, 1.0, 1.0])       # tendon 1 at ≈ the drives' rated current: bends to +x
TORSION_RIGID = RodParams(nu=-0.999)          # GJ = 1000 EI


def _step(est, sol, T):
    sh = FbgShape()
    idx = np.searchsorted(sol.s, sh.s_sites)
    lam = wavelength_from_strain(sh.strains_from_curvature(sol.u[idx, :2]), sh.lam0)
    return est.step(0.0, {"gratings": {"wavelength": lam}, "joints": {"tau": T * 0.005}}, True)


def _solve(F, T, rod=None):
    sh = FbgShape()
    return solve_rod(F, tendon_moment_matrix(TendonParams()) @ T, rod or RodParams(),
                     np.union1d(sh.s_sites, sh.s_nodes))


def test_rod_truth_twists_with_gj_three_quarters_ei():
    assert RodParams().GJ == pytest.approx(0.75 * EI_DEFAULT)
    sol = _solve([0.0, 0.2, 0.0], T_BENT)                 # out of the bending plane: torsion
    assert np.abs(sol.u[:, 2]).max() > 0.05               # rad/m
    assert np.abs(_solve([-0.2, 0.0, 0.0], T_BENT).u[:, 2]).max() < 1e-9   # in the plane: none


@pytest.mark.parametrize("cls", [RigidLinkForceEstimator, CosseratForceEstimator])
def test_axial_prior_does_not_rotate_a_lateral_force_on_a_bent_rod(cls):
    """F = (−0.2, 0, 0) N, T = (9, 1, 1, 1) N: the tip-tangent prior gave F̂ ≈ (−199.8, 0, +10.4) mN
    (issue 13); the base-axis prior recovers F in all three components."""
    F = np.array([-0.2, 0.0, 0.0])
    sol = _solve(F, T_BENT)
    new = _step(cls.default(shape_stream=None), sol, T_BENT).wrench.force
    np.testing.assert_allclose(new, F, atol=5e-5)
    old = _step(cls.default(shape_stream=None, axial_prior="tangent", axial_force_std_N=0.005), sol,
                T_BENT).wrench.force
    assert old[2] > 0.008 and np.linalg.norm(old - F) > 0.04 * np.linalg.norm(F)


def test_out_of_plane_load_recovered_with_twist_in_the_truth():
    F = np.array([0.0, 0.2, 0.0])                         # ⊥ the bending plane of tendon 1
    sol = _solve(F, T_BENT)                               # truth: GJ = 0.75 EI
    tw = _step(CosseratForceEstimator.default(shape_stream=None), sol, T_BENT)
    assert np.linalg.norm(tw.wrench.force - F) < 2e-4 * np.linalg.norm(F)
    no = _step(CosseratForceEstimator.default(shape_stream=None, twist_iterations=0), sol, T_BENT)
    assert np.linalg.norm(no.wrench.force - F) > 5e-3 * np.linalg.norm(F)   # the untwisted model
    est = CosseratForceEstimator.default(shape_stream=None)
    _step(est, sol, T_BENT)
    twist_true = np.interp(est.shape.s_nodes, sol.s, np.concatenate(([0.0], np.cumsum(
        0.5 * (sol.u[1:, 2] + sol.u[:-1, 2]) * np.diff(sol.s)))))
    np.testing.assert_allclose(est.psi, twist_true, atol=2e-3 * np.abs(twist_true).max())


def test_torsion_rigid_rod_reproduces_the_untwisted_model():
    F = np.array([0.05, 0.15, 0.0])
    sol = _solve(F, T_BENT, TORSION_RIGID)
    old = _step(CosseratForceEstimator.default(shape_stream=None, twist_iterations=0), sol, T_BENT)
    stiff = _step(CosseratForceEstimator.default(shape_stream=None, GJ=1e6), sol, T_BENT)
    np.testing.assert_allclose(stiff.wrench.force, old.wrench.force, atol=1e-9)
    np.testing.assert_allclose(stiff.wrench.cov, old.wrench.cov, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(old.wrench.force, F, atol=2e-4 * np.linalg.norm(F))
    # re-integrating the shape with ψ (twist_shape) changes F̂ by far less than the twist itself
    sol_t = _solve(F, T_BENT)
    a = _step(CosseratForceEstimator.default(shape_stream=None), sol_t, T_BENT).wrench.force
    b = _step(CosseratForceEstimator.default(shape_stream=None, twist_shape=True), sol_t, T_BENT).wrench.force
    np.testing.assert_allclose(a, b, atol=1e-4 * np.linalg.norm(F))        # twist itself: ≈ 1 %


def test_axial_load_is_reported_unobserved():
    """A load along the base axis is not observed on a straight rod: F̂_z stays at the prior's 0,
    extra["axial_observed"] ≈ 0 and Σ_zz ≈ σ_ax² (Σ says so); the lateral part is mostly kept."""
    F = np.array([0.05, 0.0, 0.1])
    T = np.ones(4)
    out = _step(CosseratForceEstimator.default(shape_stream=None), _solve(F, T), T)
    assert out.extra["axial_observed"] < 0.05
    assert np.sqrt(out.wrench.cov[2, 2]) == pytest.approx(0.002, rel=0.1)     # σ_ax: the prior
    # the unexplained moment F_z × deflection costs the lateral part a few %
    assert abs(out.wrench.force[0] - F[0]) < 0.06 * F[0] and abs(out.wrench.force[2]) < 0.01
    assert out.extra["tension_in_range"]
    hi = _step(CosseratForceEstimator.default(shape_stream=None), _solve(F, T), T * 12.0)
    assert not hi.extra["tension_in_range"]                            # 12 N > tension_range_N


def test_tension_range_validated():
    assert TendonParams().tension_range_N == [0.5, 9.5]
    for bad in ([2.0, 1.0], [1.0], [-1.0, 2.0]):
        with pytest.raises(ValidationError, match="tension_range_N"):
            TendonParams(tension_range_N=bad)


def test_config_tension_range_error_has_file_and_line(tmp_path):
    from conftest import CONFIG
    from gatewayd.settings import load_settings
    text = (CONFIG / "fbg_tendon.yaml").read_text()
    assert "tension_range_N: [0.5, 9.5]" in text
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("tension_range_N: [0.5, 9.5]", "tension_range_N: [3.0, 1.0]", 1))
    line = next(i + 1 for i, s in enumerate(bad.read_text().splitlines()) if "[3.0, 1.0]" in s)
    with pytest.raises(Exception) as e:
        load_settings(bad)
    assert f"bad.yaml:{line}:" in str(e.value) and "tension_range_N" in str(e.value)


def test_random_scenario_spans_the_tension_range_and_loads():
    rng = np.random.default_rng(0)
    Ts = np.array([draw_tensions(rng) for _ in range(600)])
    assert Ts.min() >= 0.5 and Ts.max() <= 9.5 and Ts.max() > 9.0
    n_hi = (Ts > 1.5).sum(1)
    assert set(np.unique(n_hi)) == {0, 1, 2}
    two = Ts[n_hi == 2] > 1.5                                          # two: neighbouring tendons
    assert all(any(r[i] and r[(i + 1) % 4] for i in range(4)) for r in two)
    p = FbgTendonPlant(FbgTendonSimParams(seed=2, scenario="random", n_random=6, dt=0.004, cache=False,
                                          axial_share=0.5))
    seen = []
    for _ in range(int(p.cycle_s / p.dt)):
        p.step()
        if p.loaded:
            seen.append((np.linalg.norm(p.f_true), p.f_true[2], p.tension.copy()))
    mags = np.array([s[0] for s in seen])
    assert 0.02 <= mags.min() and mags.max() <= 0.4
    assert len({round(m, 9) for m in mags}) == 6                       # one step load per trial
    for fam in range(len(p.families)):                                  # amplitude 1 is a direct solve
        np.testing.assert_allclose(p._interp(fam, 1.0), p._case_vector(p.family_solution(fam, 1.0),
                                                                       p.families[fam][0]), atol=1e-12)
    with pytest.raises(ValueError):
        FbgTendonSimParams(tension_range_N=(1.0, 9.5), pretension_range_N=(0.5, 1.5))


def test_self_calibration_from_free_motion_recovers_radii_and_moment_scale():
    err = draw_radii_error_um(7)
    p = FbgTendonPlant(FbgTendonSimParams(seed=8, scenario="free", dt=0.004, cache=False, radii_error_um=err))
    lam, T = [], []
    for k in range(int(p.cycle_s / p.dt)):
        p.step()
        if k % 5 == 0:
            lam.append(p.wavelengths_nm)
            T.append(p.tau_joint_meas / p.params.pulley_radius_m)
    cal = calibrate_free(np.array(lam), np.array(T), min_bend_1pm=0.0)
    assert cal.method == "free"
    np.testing.assert_allclose(cal.radii_um, TABLE_I_RADII_UM + np.array(err), atol=0.5)
    assert np.all(cal.std_um < 0.5)
    # the scale: with EI 10 % stiffer than assumed, the radii come out r · EI_nominal / EI_true
    cal2 = calibrate_free(np.array(lam), np.array(T), params={"EI": EI_DEFAULT * 1.1}, min_bend_1pm=0.0)
    np.testing.assert_allclose(cal2.radii_um, 1.1 * cal.radii_um, rtol=1e-9)
    with pytest.raises(ValueError, match="bend"):
        calibrate_free(np.array(lam[:2]), np.ones((2, 4)))           # no bending: no information


def test_model_error_term_of_the_rigid_link_covariance():
    F = np.array([0.1, -0.05, 0.0])
    sol = _solve(F, T_BENT)
    est = RigidLinkForceEstimator.default()
    sm = est.params.model_rel_std
    assert sm == 0.0013                                   # the calibrated default (docs/estimators.md)
    a = _step(est, sol, T_BENT).wrench
    b = _step(RigidLinkForceEstimator.default(model_rel_std=0.0), sol, T_BENT).wrench
    np.testing.assert_allclose(a.force, b.force)
    np.testing.assert_allclose(a.cov - b.cov, sm ** 2 * float(a.force @ a.force) * np.eye(3), atol=1e-15)
    assert CosseratForceEstimator.default().params.model_rel_std == 0.0


def test_model_error_std_recovers_the_proportional_error_it_is_given():
    """model_error_std on errors drawn with a known σ_m (noise σ 0.2 mN, forces 20–400 mN): the
    σ_m back within sampling error; 0 when the noise alone covers the errors; bad input refused."""
    rng = np.random.default_rng(4)
    n = 20000
    F = rng.normal(size=(n, 3)) * np.exp(rng.uniform(np.log(0.02), np.log(0.4), n))[:, None] / np.sqrt(3)
    sig = np.full((n, 2), 2e-4)
    for sm in (0.002, 0.01):
        e = rng.normal(size=(n, 2)) * np.sqrt(sig ** 2 + sm ** 2 * (F * F).sum(1)[:, None])
        assert model_error_std(e, sig, F) == pytest.approx(sm, rel=0.05)
        assert model_error_std(e, sig, np.linalg.norm(F, axis=1)) == pytest.approx(model_error_std(e, sig, F))
    assert model_error_std(0.5 * rng.normal(size=(n, 2)) * 2e-4, sig, F) == 0.0
    with pytest.raises(ValueError, match="finite"):
        model_error_std(np.full((3, 2), np.nan), np.ones((3, 2)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="N, k"):
        model_error_std(np.ones((3, 2)), np.ones((3, 1)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="proportional"):
        model_error_std(np.ones((3, 2)), np.full((3, 2), 1e-3), np.zeros((3, 3)))


def test_the_sim_registry_names_every_fbg_tendon_scenario():
    """`sim.scenario: random` in a config is accepted: the registry lists the plant's scenarios."""
    from gatewayd.sim import SCENARIOS
    from gatewayd.sim.fbg_tendon import SCENARIOS as PLANT_SCENARIOS
    assert SCENARIOS["fbg_tendon"] == tuple(PLANT_SCENARIOS)
