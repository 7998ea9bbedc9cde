"""FBG shape sensing, rigid-link and Cosserat tip-force estimators, calibration, fbg_tendon plant.

Closed forms (cantilever κ(s) = F(L − s)/EI from the shooting solver and from the curvature
reconstruction, small-deflection tip deflection F L³/3EI, rigid-link midpoint ratio
(4N² − 1)/(4N²)), strain/curvature round trip with the common mode removed, constant curvature
→ circular arc, tip force on plant samples, covariance by Monte-Carlo, calibration on synthetic
data. No wall-time asserts.
"""
from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from gatewayd import codec
from gatewayd.estimators.base import SetupContext
from gatewayd.estimators.fbg_calibration import calibrate_radii, calibrate_stiffness
from gatewayd.estimators.fbg_force import (EI_DEFAULT, CosseratForceEstimator, RigidLinkForceEstimator,
                                           rigid_chain, tendon_moment_matrix, TendonParams)
from gatewayd.estimators.fbg_shape import (K_T, P_E, TABLE_I_RADII_UM, TABLE_I_STD_UM, ExpWorkspace,
                                           FbgShape, curvature_polar, exp_so3_xy, integrate_curvature,
                                           wavelength_from_strain)
from gatewayd.sim import fbg_tendon
from gatewayd.sim.fbg_tendon import FbgTendonPlant, FbgTendonSimParams, RodParams, solve_rod

L = 0.21
EI = EI_DEFAULT
MODELS = (RigidLinkForceEstimator, CosseratForceEstimator)


def _inputs(lam, tau=None):
    return {"gratings": {"wavelength": np.asarray(lam, float)},
            "joints": {"tau": np.zeros(4) if tau is None else np.asarray(tau, float)}}


def _site_wavelengths(sol, sh: FbgShape, eps0=0.0, dT=0.0, radii=None):
    """Wavelengths of the gratings for a rod solution evaluated at the sensor sites."""
    idx = np.searchsorted(sol.s, sh.s_sites)
    assert np.allclose(sol.s[idx], sh.s_sites)
    eps = sh.strains_from_curvature(sol.u[idx, :2], eps0, radii)
    return wavelength_from_strain(eps, sh.lam0, sh.p_e, dT)


@pytest.fixture(scope="module")
def small_plant():
    """One repetition (3 trials, 3 families), no noise, no cache: ~0.5 s to build."""
    return FbgTendonPlant(FbgTendonSimParams(seed=3, repetitions=1, cache=False, wavelength_noise_pm=0.0,
                                             tau_noise_Nm=0.0))


# ------------------------------------------------------------------------------------------------
# closed forms
# ------------------------------------------------------------------------------------------------
def test_cantilever_curvature_and_deflection_from_shooting():
    F = 2e-4                                   # small: linear theory holds to ~1e-6
    s = np.linspace(0, L, 43)
    sol = solve_rod([F, 0, 0], [0, 0], RodParams(), s)
    kappa = F * (L - s) / EI
    np.testing.assert_allclose(sol.u[:, 1], kappa, rtol=0, atol=1e-6 * kappa.max())
    assert np.abs(sol.u[:, 0]).max() < 1e-12 and np.abs(sol.u[:, 2]).max() < 1e-12
    assert sol.tip[0] == pytest.approx(F * L ** 3 / (3 * EI), rel=1e-5)
    # along y too (bending about −x): κx = −F(L − s)/EI
    sol = solve_rod([0, F, 0], [0, 0], RodParams(), s)
    np.testing.assert_allclose(sol.u[:, 0], -kappa, atol=1e-6 * kappa.max())


def test_tendon_only_is_constant_curvature_arc():
    M_T = tendon_moment_matrix(TendonParams())
    m_ac = M_T @ np.array([4.0, 1.0, 1.0, 1.0])
    sol = solve_rod([0, 0, 0], m_ac, RodParams())
    np.testing.assert_allclose(sol.u[:, :2], np.tile(m_ac / EI, (len(sol.s), 1)), rtol=1e-10)
    k = m_ac[1] / EI                            # tendon 1 (β = 0) bends towards +x
    assert k > 0
    np.testing.assert_allclose(sol.tip, [(1 - math.cos(k * L)) / k, 0, math.sin(k * L) / k], atol=1e-12)


def test_cantilever_curvature_from_reconstruction_and_tip():
    F = 2e-4
    sh = FbgShape()
    sol = solve_rod([F, 0, 0], [0, 0], RodParams(), np.union1d(sh.s_sites, sh.s_nodes))
    lam = _site_wavelengths(sol, sh, eps0=3e-5, dT=np.tile(np.linspace(0.5, 2.0, 8), 3))   # drift
    lay = sh.sites(lam)
    assert lay.ok
    np.testing.assert_allclose(sh.kappa_sites[:, 1], F * (L - sh.s_sites) / EI, rtol=1e-6)   # (geometric nonlinearity ~1e-8)
    np.testing.assert_allclose(sh.kappa_sites[:, 0], 0, atol=1e-12)
    sh.integrate()
    # linear κ(s) is reproduced exactly by the spline, incl. extrapolation to 0 and L
    kn = sh.kappa_at_nodes()
    np.testing.assert_allclose(kn[:, 1], F * (L - sh.s_nodes) / EI, atol=1e-6 * F * L / EI)
    assert sh.r[-1][0] == pytest.approx(F * L ** 3 / (3 * EI), rel=2e-4)


@pytest.mark.parametrize("N", [2, 4, 8, 16])
def test_rigid_link_midpoint_ratio(N):
    F = 1e-6                                   # small deflection
    ell = L / N
    c = (np.arange(N) + 0.5) * ell             # springs k = EI/ℓ at segment midpoints
    theta = np.zeros((N, 2))
    theta[:, 1] = F * (L - c) / (EI / ell)     # τ_i = k θ_i = F (L − c_i)
    _, _, _, tip = rigid_chain(theta, c, L)
    ratio = tip[0] / (F * L ** 3 / (3 * EI))
    assert ratio == pytest.approx((4 * N * N - 1) / (4 * N * N), rel=1e-6)


def test_rigid_link_estimator_chain_matches_reference_and_cantilever_force():
    F = np.array([0.05, -0.03, 0.0])
    est = RigidLinkForceEstimator.default(tendons=None)
    sh = est.shape
    sol = solve_rod(F, [0, 0], RodParams(), np.union1d(sh.s_sites, sh.s_nodes))
    out = est.step(0.0, _inputs(_site_wavelengths(sol, sh)), True)
    Rmid, Raft, p, tip = rigid_chain(est.theta, est.c, L)
    np.testing.assert_allclose(est.Rmid, Rmid, atol=1e-14)
    np.testing.assert_allclose(est.p[:-1], p, atol=1e-14)
    np.testing.assert_allclose(est.tip_chain, tip, atol=1e-14)
    assert out.wrench.valid and out.wrench.frame == "tip" and out.wrench.convention == "on_robot"
    # the "no axial force" prior acts along the base z axis (axial_prior: base): the lateral
    # force is recovered in all three components (the tangent prior rotated it: F̂ ⊥ t)
    np.testing.assert_allclose(out.wrench.force, F, atol=1e-3 * np.linalg.norm(F))
    assert np.linalg.norm(out.wrench.force) == pytest.approx(np.linalg.norm(F), rel=1e-3)
    # the paper's joint angles: q_θ = ‖θ‖, q_φ the bending direction, eq. (3)
    R3 = Rotation.from_euler("ZYZ", np.c_[est.q_phi, est.q_theta, -est.q_phi]).as_matrix()
    np.testing.assert_allclose(R3, exp_so3_xy(est.theta), atol=1e-12)


# ------------------------------------------------------------------------------------------------
# shape pipeline
# ------------------------------------------------------------------------------------------------
def test_strain_curvature_round_trip_with_drift_removed():
    rng = np.random.default_rng(1)
    sh = FbgShape()
    kappa = rng.normal(0, 1.0, (8, 2))
    eps_ax = rng.normal(0, 2e-4, 8)                       # axial strain (tendon compression)
    dT = rng.normal(0, 3.0, 8)                            # K per site, common to its 3 gratings
    eps = sh.strains_from_curvature(kappa, eps_ax)
    lam = wavelength_from_strain(eps, sh.lam0, P_E, np.tile(dT, 3), K_T)
    sh.sites(lam)
    np.testing.assert_allclose(sh.kappa_sites, kappa, atol=1e-9)
    np.testing.assert_allclose(sh.eps0, eps_ax + K_T * dT / (1 - P_E), atol=1e-12)
    mag, phi = sh.polar()                                 # eq. (2)
    np.testing.assert_allclose(mag[:, None] * np.c_[-np.sin(phi), np.cos(phi)], kappa, atol=1e-12)
    # eq. (1) with the bending direction φ: ε = −‖κ‖ r cos(φ − α) + ε0
    r = sh.radii
    e1 = -mag[None, :] * r * np.cos(phi[None, :] - sh.alpha[:, None]) + sh.eps0[None, :]
    np.testing.assert_allclose(e1.ravel(), sh.strains(lam), atol=1e-12)


def test_constant_curvature_integrates_to_circular_arc():
    sh = FbgShape()
    k = np.array([0.8, -1.3])
    sh.x.reshape(8, 3)[:, :2] = k
    sh.integrate()
    kk = float(np.hypot(*k))
    n = np.array([k[0], k[1], 0]) / kk
    side = np.cross(n, [0, 0, 1])
    s = sh.s_nodes
    exact = np.outer(np.sin(kk * s) / kk, [0, 0, 1]) + np.outer((1 - np.cos(kk * s)) / kk, side)
    np.testing.assert_allclose(sh.r, exact, atol=1e-15)
    Rex = Rotation.from_rotvec(np.outer(s, [k[0], k[1], 0])).as_matrix()
    np.testing.assert_allclose(sh.R, Rex, atol=1e-14)
    R, r = integrate_curvature(s, np.tile(k, (sh.M, 1)))
    np.testing.assert_allclose(r, sh.r, atol=1e-15)
    assert np.abs(np.einsum("nij,nkj->nik", sh.R, sh.R) - np.eye(3)).max() < 1e-13


def test_exponential_map_matches_scipy():
    rng = np.random.default_rng(2)
    for scale in (1e-3, 0.05, 0.7):
        w = rng.normal(0, scale, (20, 2))
        ref = Rotation.from_rotvec(np.c_[w, np.zeros(20)]).as_matrix()
        np.testing.assert_allclose(exp_so3_xy(w), ref, atol=1e-13)
        ex = ExpWorkspace(20, with_c=True)
        np.testing.assert_allclose(ex(w), ref, atol=1e-13)
        th = np.sqrt(ex.th2)
        if scale >= 0.05:                     # (the closed form cancels badly for small θ)
            np.testing.assert_allclose(ex.c, (th - np.sin(th)) / th ** 3, rtol=1e-9)


def test_missing_grating_drops_site_and_too_few_sites_is_invalid():
    F = np.array([0.06, 0.02, 0.0])
    est = CosseratForceEstimator.default(tendons=None)
    sh = est.shape
    sol = solve_rod(F, [0, 0], RodParams(), np.union1d(sh.s_sites, sh.s_nodes))
    lam = _site_wavelengths(sol, sh)
    lam[8 + 3] = np.nan                                   # fibre 2, site 4
    out = est.step(0.0, _inputs(lam), True)
    assert out.wrench.valid and not out.extra["sites_valid"][3] and out.extra["sites_valid"].sum() == 7
    np.testing.assert_allclose(out.wrench.force[:2], F[:2], atol=3e-3 * np.linalg.norm(F))
    assert np.linalg.norm(out.wrench.force) == pytest.approx(np.linalg.norm(F), rel=3e-3)
    lam2 = lam.copy()
    lam2[[0, 1, 2, 4, 5]] = np.nan                        # 4 more sites gone: 3 left < min_sites
    out2 = est.step(0.001, _inputs(lam2), True)
    assert not out2.wrench.valid
    out3 = est.step(0.002, _inputs(_site_wavelengths(sol, sh)), True)   # back to all sites
    assert out3.wrench.valid and out3.extra["sites_valid"].all()


def test_grating_names_are_matched_by_name():
    F = np.array([0.04, 0.0, 0.0])
    est = RigidLinkForceEstimator.default(tendons=None)
    sh = est.shape
    sol = solve_rod(F, [0, 0], RodParams(), np.union1d(sh.s_sites, sh.s_nodes))
    lam = _site_wavelengths(sol, sh)
    order = np.random.default_rng(0).permutation(24)

    class G(dict):
        names = [sh.grating_names[i] for i in order]

    f1 = est.step(0.0, _inputs(lam), True).wrench.force
    est2 = RigidLinkForceEstimator.default(tendons=None)
    f2 = est2.step(0.0, {"gratings": G(wavelength=lam[order])}, True).wrench.force
    np.testing.assert_allclose(f1, f2, atol=1e-15)


# ------------------------------------------------------------------------------------------------
# plant
# ------------------------------------------------------------------------------------------------
def test_plant_contract_and_no_solve_in_step(small_plant, monkeypatch):
    p = small_plant
    assert p.wavelengths_nm.shape == (24,) and len(p.grating_names) == 24
    assert p.grating_names[0] == "f1_s1" and p.grating_names[8] == "f2_s1"
    assert p.nominal_nm.shape == (24,)
    assert tuple(p.joint_names) == ("tendon1", "tendon2", "tendon3", "tendon4")
    for a in ("q_meas", "dq_meas", "tau_joint_meas"):
        assert getattr(p, a).shape == (4,)
    monkeypatch.setattr(fbg_tendon, "solve_rod", lambda *a, **k: (_ for _ in ()).throw(AssertionError("solve in step")))
    seen = set()
    lam_prev = p.wavelengths_nm
    for _ in range(int(p.cycle_s / p.dt) + 10):
        p.step()
        assert p.wavelengths_nm is not lam_prev                     # swapped, not written in place
        lam_prev = p.wavelengths_nm
        if p.loaded:
            seen.add(p.direction_deg)
    assert seen == {0.0, 90.0, 180.0}
    f, tq = p.truth_wrench()
    assert f.shape == (3,) and tq is None
    s, pts = p.true_shape()
    assert s[0] == 0 and s[-1] == pytest.approx(L) and pts.shape == (len(s), 3)
    assert np.abs(p.wavelengths_nm - p.nominal_nm).max() < 1.5          # inside the drivers' window


def test_make_plant_registry_and_free_scenario():
    from gatewayd.sim import PLANTS, SCENARIOS, make_plant
    assert "fbg_tendon" in PLANTS and SCENARIOS["fbg_tendon"] == ("default", "free", "random")
    plant = make_plant(SimpleNamespace(plant="fbg_tendon", seed=1, scenario="free", rate_hz=1000.0,
                                       params={"wavelength_noise_pm": 0.5}))
    assert plant.dt == pytest.approx(1e-3) and plant.params.wavelength_noise_pm == 0.5
    lo, hi = np.inf, 0.0
    for _ in range(12000):
        plant.step()
        assert not plant.loaded and not plant.f_true.any()
        lo, hi = min(lo, float(plant.tension.min())), max(hi, float(plant.tension.max()))
    # the tendons move over the drives' range (tension_range_N, default 0.5–9.5 N)
    assert 0.5 <= lo < 1.0 and 3.0 < hi <= 9.5
    with pytest.raises(ValueError):
        make_plant(SimpleNamespace(plant="fbg_tendon", seed=0, scenario="default", params={"bogus": 1}))


def test_amplitude_interpolation_matches_direct_solve(small_plant):
    p = small_plant
    for fam in range(len(p.families)):
        a = 0.37
        y = p._interp(fam, a)
        direct = p._case_vector(p.family_solution(fam, a), p.families[fam][0])
        ne = 24
        # strain error ≪ 1 pm of wavelength (1 pm ≈ 8e-7 strain)
        assert np.abs(y[:ne] - direct[:ne]).max() < 1e-9
        assert np.abs(y[ne + 2:] - direct[ne + 2:]).max() < 1e-8       # shape points, m


def test_cached_plant_loads_the_same_cases(tmp_path, monkeypatch):
    monkeypatch.setenv("GATEWAYD_CACHE_DIR", str(tmp_path))
    kw = dict(seed=4, repetitions=1, wavelength_noise_pm=0.0)
    a = FbgTendonPlant(FbgTendonSimParams(**kw))
    b = FbgTendonPlant(FbgTendonSimParams(**kw))
    assert not a.cache_hit and b.cache_hit
    for ya, yb in zip(a._Y, b._Y):
        np.testing.assert_array_equal(ya, yb)


# ------------------------------------------------------------------------------------------------
# tip force on plant samples
# ------------------------------------------------------------------------------------------------
def _run(plant, ests, every=10, n=None):
    rows = []
    n = n or int(plant.cycle_s / plant.dt)
    for k in range(n):
        plant.step()
        if k % every:
            continue
        inp = _inputs(plant.wavelengths_nm, plant.tau_joint_meas)
        outs = [e.step(plant.t, inp, True) for e in ests]
        rows.append((plant.f_true.copy(), plant.direction_deg, [o.wrench.force.copy() for o in outs],
                     np.linalg.norm(ests[-1].tip_position - plant.true_shape()[1][-1])))
    return rows


@pytest.mark.parametrize("noise", [False, True])
def test_tip_force_recovered_on_plant_samples(noise):
    plant = FbgTendonPlant(FbgTendonSimParams(seed=11, repetitions=1, cache=False,
                                              **({} if noise else {"wavelength_noise_pm": 0.0, "tau_noise_Nm": 0.0})))
    ests = [RigidLinkForceEstimator.default(), CosseratForceEstimator.default()]
    rows = _run(plant, ests)
    f = np.array([r[0] for r in rows])
    fn = np.linalg.norm(f, axis=1)
    sel = fn > 0.02
    assert sel.sum() > 50
    for m in range(2):
        fh = np.array([r[2][m] for r in rows])
        rel = np.abs(np.linalg.norm(fh, axis=1) - fn)[sel] / fn[sel]
        lat = np.linalg.norm((fh - f)[:, :2], axis=1)[sel] / fn[sel]         # the x-y components
        assert rel.mean() < (0.01 if noise else 0.006), (m, rel.mean())
        assert lat.mean() < (0.02 if noise else 0.01), (m, lat.mean())
        free = np.linalg.norm(fh[fn == 0], axis=1)
        assert free.mean() < 0.005
    tip = np.array([r[3] for r in rows]) / L
    assert tip.max() < 0.002


# ------------------------------------------------------------------------------------------------
# covariance by Monte-Carlo
# ------------------------------------------------------------------------------------------------
def _lateral_basis(t):
    t = t / np.linalg.norm(t)
    a = np.cross(t, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return np.vstack([a, np.cross(t, a)])                     # 2 × 3, ⊥ tip tangent


@pytest.mark.parametrize("cls,cov_model", [(RigidLinkForceEstimator, "direct"), (RigidLinkForceEstimator, "full"),
                                           (CosseratForceEstimator, "full"), (CosseratForceEstimator, "direct")])
@pytest.mark.parametrize("calibration", [False, True])
def test_covariance_monte_carlo(cls, cov_model, calibration):
    """Sample covariance of F̂ over noise draws (and, with ``calibration``, over fibre radii drawn
    from Table I's σ) against the linearised covariance, in the plane ⊥ the tip tangent; along
    the tangent the reported σ (prior on the unobserved axial force) must cover the spread."""
    rng = np.random.default_rng(7 + calibration)
    F = np.array([0.09, 0.05, 0.0])
    T = np.array([4.0, 1.0, 1.0, 1.0])
    tp = TendonParams()
    sh = FbgShape()
    sol = solve_rod(F, tendon_moment_matrix(tp) @ T, RodParams(), np.union1d(sh.s_sites, sh.s_nodes))
    idx = np.searchsorted(sol.s, sh.s_sites)
    sig_lam = 1e-3                                            # 1 pm
    # large relative noise so that the test checks the noise model, not the (tiny) model error
    est = cls.default(covariance=cov_model, calibration_cov=calibration, wavelength_noise_pm=sig_lam * 1e3,
                      shape_stream=None, model_rel_std=0.0)             # the noise model alone
    n = 400
    Fs = np.empty((n, 3))
    for i in range(n):
        radii = sh.radii + (rng.normal(0, 1, sh.radii.shape) * TABLE_I_STD_UM * 1e-6 if calibration else 0.0)
        eps = sh.strains_from_curvature(sol.u[idx, :2], -np.sum(T) / 2e4, radii)
        lam = wavelength_from_strain(eps, sh.lam0) + rng.normal(0, sig_lam, 24)
        tau = (T + rng.normal(0, est.tension_std)) * tp.pulley_radius_m
        Fs[i] = est.step(i * 1e-3, _inputs(lam, tau), True).wrench.force
    C = est.cov
    B = _lateral_basis(est.t_tip)
    e = (Fs - Fs.mean(0)) @ B.T
    S = np.cov(e.T)
    Cl = B @ C @ B.T
    # eigenvalues of Cl⁻¹ S near 1 (sampling: ±~15 % for n = 400)
    Lc = np.linalg.cholesky(Cl)
    ev = np.linalg.eigvalsh(np.linalg.solve(Lc, np.linalg.solve(Lc, S).T))
    assert 0.7 < ev.min() and ev.max() < 1.35, ev
    nees = np.einsum("ni,ij,nj->n", e, np.linalg.inv(Cl), e).mean()
    assert 1.6 < nees < 2.5
    t = est.t_tip / np.linalg.norm(est.t_tip)
    assert np.std(Fs @ t) < 1.2 * math.sqrt(t @ C @ t)
    # the mean is the truth up to the small model error (no torsion, no axial force: < 0.5 %)
    bias = (Fs.mean(0) - F) @ B.T
    assert np.all(np.abs(bias) < 3 * np.sqrt(np.diag(Cl)) / math.sqrt(n) + 5e-3 * np.linalg.norm(F))


# ------------------------------------------------------------------------------------------------
# calibration
# ------------------------------------------------------------------------------------------------
def _slot_strains(true_um, kaps, rng, eps0=2e-5, noise=1e-7):
    sh = FbgShape()
    fibs, ks, eps = [], [], []
    for f in range(3):
        for k in kaps:
            phi = sh.alpha[f] + np.pi                 # bend away from fibre f: f on the outer side
            u = k * np.array([-np.sin(phi), np.cos(phi)])
            e = sh.strains_from_curvature(np.tile(u, (8, 1)), eps0, true_um * 1e-6) + rng.normal(0, noise, 24)
            fibs.append(f)
            ks.append(k)
            eps.append(e)
    return sh, np.array(ks), np.array(fibs), np.array(eps)


def test_calibrate_radii_recovers_table_one():
    rng = np.random.default_rng(0)
    true = TABLE_I_RADII_UM + rng.normal(0, 15, (3, 8))
    sh, ks, fibs, eps = _slot_strains(true, [2.0, 3.0, 4.0, 5.0], rng)
    lam = wavelength_from_strain(eps, sh.lam0)
    ref = wavelength_from_strain(np.full(24, 2e-5), sh.lam0)        # straight rod, same temperature
    cal = calibrate_radii(ks, fibs, wavelengths_nm=lam, nominal_nm=sh.lam0, reference_nm=ref)
    np.testing.assert_allclose(cal.radii_um, true, atol=0.2)
    assert cal.std_um.max() < 0.2 and list(cal.n_slots) == [4, 4, 4]
    cfg = cal.to_config()
    assert np.array(cfg["radii_um"]).shape == (3, 8)
    assert "r_a (4)" in cal.report()
    slope = calibrate_radii(ks, fibs, strains=eps, method="slope")   # no reference: offset fitted
    np.testing.assert_allclose(slope.radii_um, true, atol=0.2)
    biased = calibrate_radii(ks, fibs, strains=eps)                  # ratio without reference
    assert np.abs(biased.radii_um - true).max() > 1.0
    # the calibrated radii feed the estimator
    est = CosseratForceEstimator.default(**cfg, tendons=None)
    np.testing.assert_allclose(est.shape.radii * 1e6, np.round(cal.radii_um, 2))


def test_calibrate_stiffness_recovers_profile_on_plant_data():
    profile = tuple(np.linspace(1.1, 0.8, 8))
    rod = RodParams(EI_profile=profile)
    plant = FbgTendonPlant(FbgTendonSimParams(seed=21, repetitions=2, cache=False, rod=rod))
    lam, T, F = [], [], []
    for k in range(int(plant.cycle_s / plant.dt)):
        plant.step()
        if k % 25 == 0 and np.linalg.norm(plant.f_true) > 0.02:
            lam.append(plant.wavelengths_nm)
            T.append(plant.tau_joint_meas / plant.params.pulley_radius_m)
            F.append(plant.f_true.copy())
    cal = calibrate_stiffness(np.array(lam), np.array(T), np.array(F))
    EI_true = rod.EI_at(FbgShape().s_sites)
    np.testing.assert_allclose(cal.EI, EI_true, rtol=0.01)
    assert np.all(cal.EI_std < 0.01 * EI_true)
    # rigid link: K_θ,i ≈ (∫_cell 1/EI)⁻¹ (springs in series over the cell)
    est = RigidLinkForceEstimator.default()
    s_f = np.linspace(0, L, 8001)
    inv = 1 / rod.EI_at(s_f)
    K_true = np.array([1 / np.trapezoid(inv[(s_f >= a) & (s_f <= b)], s_f[(s_f >= a) & (s_f <= b)])
                       for a, b in zip(est.bounds[:-1], est.bounds[1:])])
    np.testing.assert_allclose(cal.K_theta, K_true, rtol=0.02)
    cfg = cal.to_config()
    assert set(cfg) == {"rigid", "cosserat"}
    assert "Cosserat EI" in cal.report()
    # calibrated estimators are accurate on this plant
    ests = [RigidLinkForceEstimator.default(**cfg["rigid"]), CosseratForceEstimator.default(**cfg["cosserat"])]
    rows = _run(plant, ests, every=20, n=20000)
    f = np.array([r[0] for r in rows])
    fn = np.linalg.norm(f, axis=1)
    sel = fn > 0.02
    for m in range(2):
        fh = np.array([r[2][m] for r in rows])
        rel = np.abs(np.linalg.norm(fh, axis=1) - fn)[sel] / fn[sel]
        assert rel.mean() < 0.015, (m, rel.mean())


def test_calibrate_stiffness_exact_on_model_generated_data():
    """Data that satisfy the Cosserat rows exactly (noise-free rod solutions, uniform EI)."""
    sh = FbgShape()
    rng = np.random.default_rng(3)
    lam, F, T = [], [], []
    for _ in range(12):
        f = np.r_[rng.uniform(-0.1, 0.1, 2), 0.0]
        t = np.r_[1 + rng.uniform(0, 3), 1.0, 1.0, 1.0]
        sol = solve_rod(f, tendon_moment_matrix(TendonParams()) @ t, RodParams(EI=0.05, nu=-0.999),
                        np.union1d(sh.s_sites, sh.s_nodes))
        lam.append(_site_wavelengths(sol, sh))
        F.append(f)
        T.append(t)
    cal = calibrate_stiffness(np.array(lam), np.array(T), np.array(F), models=("cosserat",), shared=True)
    assert cal.K_theta is None
    np.testing.assert_allclose(cal.EI, 0.05, rtol=2e-4)


# ------------------------------------------------------------------------------------------------
# plugin interface
# ------------------------------------------------------------------------------------------------
def test_entry_points_from_config_and_shape_stream():
    from gatewayd import plugins
    assert plugins.estimator("fbg_rigid") is RigidLinkForceEstimator
    assert plugins.estimator("fbg_cosserat") is CosseratForceEstimator
    setup = SetupContext(robot="fbg_tendon", config_dir=".", joint_names=("tendon1", "tendon2", "tendon3", "tendon4"))
    est = CosseratForceEstimator.from_config("fbg_cosserat", {"shape_every": 2}, setup)
    assert est.inputs == ("gratings", "joints")
    streams = est.extra_streams()
    assert list(streams) == ["fbg/shape"]
    lam = est.shape.lam0.copy()
    out = est.step(1.7e9, _inputs(lam, [0.005] * 4), True)
    kw = out.extra["streams"]["fbg/shape"]
    c = codec.codec_for(streams["fbg/shape"])
    d = codec.decode_shape(c.binary(seq=3, **kw))
    assert d["valid"] and len(d["points"]) == est.shape.M + 1 and d["s"][-1] == pytest.approx(L)
    assert len(json.loads(c.json(seq=4, **kw))["kappa"]) == est.shape.M + 1
    assert "streams" not in est.step(1.7e9 + 1e-3, _inputs(lam, [0.005] * 4), True).extra   # every 2nd
    rl = RigidLinkForceEstimator.from_config("fbg_rigid", {}, setup)
    assert rl.extra_streams() == {}
    with pytest.raises(ValueError):
        RigidLinkForceEstimator.from_config("x", {}, SetupContext(robot="r", config_dir=".", joint_names=("j1",)))
    with pytest.raises(ValidationError):
        RigidLinkForceEstimator.params_model.model_validate({"radii_um": [[1.0] * 8] * 2})
    no_t = RigidLinkForceEstimator.from_config("x", {"tendons": None}, setup)
    assert no_t.inputs == ("gratings",)


def test_contact_probability_in_and_out_of_contact():
    F = np.array([0.08, 0.0, 0.0])
    est = CosseratForceEstimator.default(tendons=None, shape_stream=None)
    sh = est.shape
    sol = solve_rod(F, [0, 0], RodParams(), np.union1d(sh.s_sites, sh.s_nodes))
    out = est.step(0.0, _inputs(_site_wavelengths(sol, sh)), True)
    assert out.contact.contact and out.contact.p_contact > 0.9973
    # noise only: P_C along the estimated direction stays above the release level (0.95) for some
    # draws (hysteresis); the contact is released within a few steps
    rng = np.random.default_rng(0)
    free = [est.step(0.001 * (i + 1), _inputs(sh.lam0 + rng.normal(0, 1e-3, 24)), True) for i in range(5)]
    assert not all(f.contact.contact for f in free)
    assert curvature_polar(np.array([[0.0, 1.0]]))[1][0] == pytest.approx(0.0)  # κ = [0, 1]: bend to +x
