"""Quasi-static soft-arm TCP force estimator (Pilch et al., eqs. 2–18), its actuation map and plant.

Seeds are fixed; the benchmark (bench/soft_arm.py) uses other seeds (≥ 1000). No wall times.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pinocchio as pin
import pytest
from pydantic import ValidationError

from gatewayd import plugins
from gatewayd.estimators.base import ON_ROBOT, SetupContext
from gatewayd.estimators.contact import normal_cdf
from gatewayd.estimators.model import load_model
from gatewayd.estimators.quasi_static import (QuasiStaticEstimator, QuasiStaticParams,
                                              force_distribution, regularized_pinv,
                                              torque_covariance)
from gatewayd.estimators.soft_arm_actuation import PAPER_JOINTS, Actuation, ActuationParams
from gatewayd.sim import make_plant
from gatewayd.sim.soft_arm import SoftArmPlant, SoftArmSimParams

Q_HOOK = np.array([0.3, 0.2, -0.1, 0.4, 0.8, 0.8, 0.7])     # paper order: rot1..3, seg1..4
EPS = 1e-8


@pytest.fixture(scope="module")
def model() -> pin.Model:
    return load_model("package:robots/soft_arm.urdf")


def _inputs(plant: SoftArmPlant, dq=None) -> dict:
    return {"joints": {"q": plant.q_meas.copy(), "dq": plant.dq_meas.copy() if dq is None else dq},
            "pressures": {"p": plant.pressures.copy()}}


def _plant(**kw) -> SoftArmPlant:
    return SoftArmPlant(SoftArmSimParams(**kw))


def _J(model, q_paper):
    """J_LWA translational rows at a paper-order q, columns in model order."""
    est = QuasiStaticEstimator("x", model)
    q = np.asarray(q_paper)[est.paper_of_model]
    d = model.createData()
    return pin.computeFrameJacobian(model, d, q, model.getFrameId("tcp"), pin.LOCAL_WORLD_ALIGNED)[:3]


# ------------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------------
def test_model_matches_the_paper_arm(model):
    names = [model.names[i] for i in range(1, model.njoints)]
    assert sorted(names) == sorted(PAPER_JOINTS) and model.nq == model.nv == 7
    d = model.createData()
    pin.framesForwardKinematics(model, d, np.zeros(7))
    tcp = d.oMf[model.getFrameId("tcp")]
    np.testing.assert_allclose(tcp.translation, [0, 0, 1.05], atol=1e-12)    # 1.05 m, straight up
    np.testing.assert_allclose(tcp.rotation[:, 2], [0, 0, 1], atol=1e-12)    # z^T: tool axis
    masses = [model.inertias[i].mass for i in range(1, model.njoints)]
    assert 1.5 < sum(masses) < 4.0 and max(masses) < 1.0                   # lightweight


# ------------------------------------------------------------------------------------------------
# eq. (4): regularized pseudo-inverse
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_pinv_matches_numpy_when_well_conditioned(seed):
    rng = np.random.default_rng(seed)
    Gamma = rng.normal(size=(7, 3))
    np.testing.assert_allclose(regularized_pinv(Gamma, EPS), np.linalg.pinv(Gamma), rtol=1e-6, atol=1e-9)


def test_pinv_near_singularity_is_damped_svd():
    """(ΓᵀΓ + εI)⁻¹Γᵀ = V diag(σ/(σ² + ε)) Uᵀ: gain ≤ 1/(2√ε), finite for a rank-deficient Γ."""
    rng = np.random.default_rng(7)
    U, _ = np.linalg.qr(rng.normal(size=(7, 3)))
    V, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    for s_min in (1e-2, 1e-4, 1e-6, 0.0):
        s = np.array([1.0, 0.5, s_min])
        Gamma = U @ np.diag(s) @ V.T
        P = regularized_pinv(Gamma, EPS)
        expected = V @ np.diag(s / (s * s + EPS)) @ U.T
        np.testing.assert_allclose(P, expected, rtol=1e-6, atol=1e-9)
        assert np.all(np.isfinite(P)) and np.linalg.norm(P, 2) <= 1.0 / (2 * math.sqrt(EPS)) * (1 + 1e-9)
    # numpy's pinv would give 1/σ_min = 1e6 for σ_min = 1e-6; the regularized gain is σ/(σ²+ε) ≈ 1e4
    Gamma = U @ np.diag([1.0, 0.5, 1e-6]) @ V.T
    assert np.linalg.norm(np.linalg.pinv(Gamma), 2) == pytest.approx(1e6, rel=1e-6)
    assert np.linalg.norm(regularized_pinv(Gamma, EPS), 2) == pytest.approx(1e-6 / (1e-12 + EPS), rel=1e-6)


def test_estimator_pinv_and_force_match_reference(model):
    plant = _plant(seed=1)
    plant.pose(Q_HOOK, force=[2.0, -1.0, 3.0])
    est = QuasiStaticEstimator("qs", model)
    out = est.step(1.0, _inputs(plant), True)
    Gamma = _J(model, plant.q_meas).T                           # Γ = Jᵀ at the measured q
    np.testing.assert_allclose(est.Gamma_pinv, regularized_pinv(Gamma, est.eps), rtol=1e-9, atol=1e-12)
    F_ref, _ = force_distribution(Gamma, est.tau_ext, np.eye(7), est.eps)
    np.testing.assert_allclose(out.wrench.force, F_ref, rtol=1e-9, atol=1e-12)


def test_straight_arm_singularity_stays_finite(model):
    """Straight up, a vertical TCP force has no lever arm (Γ rank 2): F̂ and Σ stay finite."""
    plant = _plant(seed=2, deviation="zero")
    plant.pose(np.zeros(7))
    est = QuasiStaticEstimator("qs", model)
    out = est.step(1.0, _inputs(plant), True)
    assert out.wrench.valid and np.all(np.isfinite(out.wrench.force)) and np.all(np.isfinite(out.wrench.cov))
    assert np.linalg.norm(est.Gamma_pinv, 2) <= 1.0 / (2 * math.sqrt(est.eps)) * 1.001


# ------------------------------------------------------------------------------------------------
# eqs. (5)–(9): Σ_stat, Σ_dyn and the force distribution
# ------------------------------------------------------------------------------------------------
def test_sigma_hand_computed(model):
    """Σ_⋆ = diag(((δ_fric + δ_model,⋆)/3)²) (8) at p_a = p_b = 250 kPa, default parameters.

    rot1 (two chambers): δ_fric = 0.05 + 2e-7·(2·250e3) = 0.15 N·m → stat (0.15/3)² = 0.0025,
    dyn (2.15/3)²; seg1 (three chambers): δ_fric = 0.02 + 5e-8·(3·250e3) = 0.0575 N·m → stat
    (0.9575/3)², dyn (2.0575/3)².
    """
    est = QuasiStaticEstimator("qs", model)
    p = np.full(est.n_chambers, 250e3)
    est.step(1.0, {"joints": {"q": Q_HOOK, "dq": np.zeros(7)}, "pressures": {"p": p}}, True)
    var_paper = est.S[:, np.argsort(est.paper_of_model)]        # rows stat, dyn; columns q1..q7
    assert var_paper[0, 0] == pytest.approx(0.0025)
    assert var_paper[1, 0] == pytest.approx((2.15 / 3) ** 2)
    assert var_paper[0, 3] == pytest.approx((0.9575 / 3) ** 2)
    assert var_paper[1, 3] == pytest.approx((2.0575 / 3) ** 2)
    assert var_paper[1, 2] == pytest.approx(((0.04 + 1.5e-7 * 500e3 + 0.3) / 3) ** 2)   # rot3: δ_dyn = 0.3
    # the same through the reference functions, and the force covariance (9)
    act = Actuation()
    Sigma_stat = torque_covariance(act.delta_fric(p), [0, 0, 0, 0.9, 0.9, 0.9, 0.9])
    np.testing.assert_allclose(np.diag(Sigma_stat), var_paper[0])
    P = est.Gamma_pinv
    np.testing.assert_allclose(est.Sigma_F[0], P @ np.diag(est.S[0]) @ P.T, rtol=1e-12)
    np.testing.assert_allclose(est.Sigma_F[1], P @ np.diag(est.S[1]) @ P.T, rtol=1e-12)


def test_force_distribution_by_sampling_the_torques(model):
    """Eq. (9): τ ~ N(τ̂, Σ) pushed through Γ_r⁺ has mean F̂ and covariance Γ_r⁺ Σ Γ_r⁺ᵀ."""
    plant = _plant(seed=3)
    plant.pose(Q_HOOK, force=[1.0, 2.0, -1.0])
    est = QuasiStaticEstimator("qs", model)
    out = est.step(1.0, _inputs(plant), True)
    rng = np.random.default_rng(0)
    tau = est.tau_ext + rng.normal(size=(200_000, 7)) * np.sqrt(est.S[0])
    F = tau @ est.Gamma_pinv.T
    np.testing.assert_allclose(F.mean(axis=0), out.wrench.force, atol=5 * np.sqrt(np.diag(out.wrench.cov).max() / 2e5))
    np.testing.assert_allclose(np.cov(F.T), out.wrench.cov, rtol=0.02, atol=1e-3)


# ------------------------------------------------------------------------------------------------
# eqs. (10)–(18): contact probabilities, by Monte-Carlo sampling of the force distribution
# ------------------------------------------------------------------------------------------------
def _binomial_tol(p, n):
    return 5.0 * math.sqrt(max(p * (1 - p), 1.0 / n) / n)


@pytest.mark.parametrize("force", [[0.6, 0.0, 0.0], [0.0, -0.8, 0.5], [0.3, 0.3, -1.2]])
def test_contact_probabilities_match_monte_carlo(model, force):
    plant = _plant(seed=4, deviation="zero")
    plant.pose(Q_HOOK, force=force)
    est = QuasiStaticEstimator("qs", model, QuasiStaticParams(ctrl_direction=[0, 0, -1]))
    out = est.step(1.0, _inputs(plant), True)
    F = out.wrench.force
    rng = np.random.default_rng(1)
    n = 400_000
    d = F / np.linalg.norm(F)                                   # (10)
    for mode, key in ((0, "stat"), (1, "dyn")):
        X = rng.multivariate_normal(F, est.Sigma_F[mode], size=n)     # F_ext,⋆ (9)
        p_mc = float(np.mean(X @ d > 0.0))                      # ¬P_C = P(F_C ≤ 0) (13), (14)
        p = out.extra["p_c"][key]
        assert abs(p - p_mc) < _binomial_tol(p, n), key
        assert out.extra["sigma_c"][key] == pytest.approx(np.std(X @ d), rel=0.01)
    # P_C,ctrl (16)–(18): F_z^T < 0, i.e. P(dᵀF > 0) for d = −z^T in base axes; at rest Σ_stat (17)
    zT = est.tcp_rotation()[:, 2]
    X = rng.multivariate_normal(F, est.Sigma_F[0], size=n)
    p_mc = float(np.mean(X @ zT < 0.0))
    assert abs(out.extra["p_c"]["ctrl"] - p_mc) < _binomial_tol(p_mc, n)
    mu_ctrl = float(zT @ F)                                     # μ_C,ctrl = [0 0 1] F̂^T (17)
    assert out.extra["mu_c"]["ctrl"] == pytest.approx(-mu_ctrl)
    assert out.extra["p_c"]["ctrl"] == pytest.approx(normal_cdf(-mu_ctrl / math.sqrt(zT @ est.Sigma_F[0] @ zT)))


def test_published_probability_follows_the_motion_state(model):
    plant = _plant(seed=5, deviation="zero")
    plant.pose(Q_HOOK, force=[0.0, 1.0, 0.0])
    est = QuasiStaticEstimator("qs", model)
    inp = _inputs(plant)
    out = est.step(1.0, inp, True)                              # at rest: Σ_stat, P_C,stat
    assert not out.extra["moving"]
    assert out.contact.p_contact == out.extra["p_c"]["stat"]
    np.testing.assert_allclose(out.wrench.cov, est.Sigma_F[0])
    inp["joints"]["dq"] = np.array([0, 0, 0, 0.05, 0, 0, 0])     # seg1 moves at 0.05 rad/s > 0.02
    out = est.step(1.01, inp, True)
    assert out.extra["moving"] and out.contact.p_contact == out.extra["p_c"]["dyn"]
    np.testing.assert_allclose(out.wrench.cov, est.Sigma_F[1])
    inp["joints"]["dq"] = np.zeros(7)
    assert est.step(1.05, inp, True).extra["moving"]             # held for motion_hold_s = 0.1 s
    assert not est.step(1.2, inp, True).extra["moving"]
    assert out.extra["p_c"]["stat"] > out.extra["p_c"]["dyn"]    # Σ_dyn ⪰ Σ_stat


def test_finite_differences_when_dq_is_missing(model):
    est = QuasiStaticEstimator("qs", model)
    p = np.full(est.n_chambers, 250e3)
    q = Q_HOOK.copy()
    nan = np.full(7, np.nan)
    moving = []
    for k in range(40):                                          # 10 ms samples, seg2 at 0.1 rad/s
        q[4] = Q_HOOK[4] + 0.1 * k * 0.01
        out = est.step(k * 0.01, {"joints": {"q": q.copy(), "dq": nan}, "pressures": {"p": p}}, True)
        moving.append(out.extra["moving"])
    assert not moving[0] and all(moving[10:])
    assert est.dq[est.paper_of_model.tolist().index(4)] == pytest.approx(0.1, rel=1e-6)
    # velocity: differentiate ignores the input dq (e.g. a driver's noisy per-sample difference)
    est = QuasiStaticEstimator("qs", model, QuasiStaticParams(velocity="differentiate"))
    noisy = np.full(7, 0.5)
    for k in range(40):
        out = est.step(k * 0.01, {"joints": {"q": Q_HOOK, "dq": noisy}, "pressures": {"p": p}}, True)
        assert not out.extra["moving"]


# ------------------------------------------------------------------------------------------------
# against the plant
# ------------------------------------------------------------------------------------------------
def test_known_force_is_recovered(model):
    """Without deviations F̂ = F_true up to the sensor noise; with them, within the covariance."""
    rng = np.random.default_rng(11)
    est = QuasiStaticEstimator("qs", model)
    exact = _plant(seed=6, deviation="zero")
    noisy = _plant(seed=6)
    for _ in range(20):
        f = rng.normal(size=3)
        f *= rng.uniform(2, 8) / np.linalg.norm(f)
        exact.pose(Q_HOOK, force=f)
        out = est.step(1.0, _inputs(exact), True)
        np.testing.assert_allclose(out.wrench.force, f, atol=0.05)
        assert out.wrench.convention == ON_ROBOT and out.wrench.torque is None
        assert out.wrench.cov.shape == (3, 3)
    z2 = []
    for _ in range(200):
        f = rng.normal(size=3) * 3
        noisy.pose(Q_HOOK, force=f)
        out = est.step(1.0, _inputs(noisy), True)
        e = out.wrench.force - f
        z2.append(float(e @ np.linalg.solve(out.wrench.cov, e)))
    assert np.mean(np.array(z2) <= 14.16) >= 0.98                # χ²₃ 99.73 % quantile


def test_push_sign_convention(model):
    """Pressing the tool onto a surface along z^T: the surface pushes the arm along −z^T, so
    F̂_z^T < 0 (eq. 18 'negative for push') and P_C,ctrl → 1."""
    plant = _plant(seed=7, deviation="zero")
    plant.pose(Q_HOOK)
    zT = plant.tcp_pose().rotation[:, 2]
    plant.pose(Q_HOOK, force=-5.0 * zT)
    est = QuasiStaticEstimator("qs", model, QuasiStaticParams(ctrl_direction=[0, 0, -1], publish="ctrl"))
    out = est.step(1.0, _inputs(plant), True)
    assert float(zT @ out.wrench.force) == pytest.approx(-5.0, abs=0.05)
    assert out.contact.p_contact > 0.9999 and out.contact.contact
    np.testing.assert_allclose(out.contact.direction, -zT, atol=1e-3)     # q_meas has 1e-4 rad noise


def _free_static_samples(model, n, seed, **est_kw):
    plant = _plant(seed=seed, scenario="free")
    est = QuasiStaticEstimator("qs", model, QuasiStaticParams(**est_kw))
    outs = []
    for k in range(n):
        plant.pose(plant.random_pose(), level=250e3)
        est.reset()
        outs.append(est.step(1.0, _inputs(plant), True))
    return outs


def test_zero_force_at_standstill_gives_low_contact_probability(model):
    # no deviations: F̂ ≈ 0, P_C ≈ ½ (the minimum along the estimated direction), no contact
    plant = _plant(seed=8, deviation="zero")
    plant.pose(Q_HOOK)
    est = QuasiStaticEstimator("qs", model, QuasiStaticParams(ctrl_direction=[0, 0, -1]))
    out = est.step(1.0, _inputs(plant), True)
    assert np.linalg.norm(out.wrench.force) < 0.05
    assert out.extra["p_c"]["stat"] < 0.75 and out.extra["p_c"]["dyn"] < 0.6 and not out.contact.contact
    # deviations from the model, many independent rest poses
    outs = _free_static_samples(model, 1500, seed=9, ctrl_direction=[0, 0, -1])
    p_stat = np.array([o.extra["p_c"]["stat"] for o in outs])
    p_dyn = np.array([o.extra["p_c"]["dyn"] for o in outs])
    p_ctrl = np.array([o.extra["p_c"]["ctrl"] for o in outs])
    decided = np.array([o.contact.contact for o in outs])
    assert np.median(p_stat) < 0.95
    # along the estimated direction μ_C = ‖F̂‖ > 0: about 1–5 % of the rest poses exceed 99.73 %
    # (module docstring); with Σ_dyn (larger than the deviations at rest) almost none do
    assert decided.mean() < 0.06
    assert np.mean(p_dyn >= 0.99) < 0.01
    # a known direction: μ_C/σ_C ~ N(0, 1) ⇒ P_C,ctrl uniform on [0, 1], 0.27 % above 99.73 %
    assert abs(p_ctrl.mean() - 0.5) < 0.04 and np.mean(p_ctrl >= 0.9973) < 0.01


@pytest.mark.parametrize("moving", [False, True])
def test_sigma_interval_coverage(model, moving):
    """1σ/2σ/3σ intervals of each force component cover F_true 68.27/95.45/99.73 % (± 3 points)
    when the deviations follow the model (independent poses, forces, deviation draws)."""
    plant = _plant(seed=10 + moving)
    est = QuasiStaticEstimator("qs", model, QuasiStaticParams(covariance="dyn" if moving else "stat"))
    rng = np.random.default_rng(20 + moving)
    z = []
    for k in range(3000):
        f = rng.normal(size=3) * rng.uniform(0, 4)
        plant.pose(plant.random_pose(), force=f, moving=moving)
        out = est.step(1.0, _inputs(plant), True)
        z.append(np.abs(out.wrench.force - f) / np.sqrt(np.diag(out.wrench.cov)))
    z = np.array(z)
    for k, target in ((1, 0.6827), (2, 0.9545), (3, 0.9973)):
        assert abs(np.mean(z <= k) - target) <= 0.03, (k, np.mean(z <= k))


def test_coverage_over_a_simulated_run(model):
    """The time-stepped plant (moves, holds, contacts): per-axis 2σ coverage in 95.45 ± 3 %."""
    plant = make_plant(SimpleNamespace(plant="soft_arm", seed=12, scenario="default", params={"dt": 0.05},
                                       rate_hz=None))
    est = QuasiStaticEstimator("qs", model)
    z = []
    for _ in range(12000):
        plant.step()
        out = est.step(plant.t, {"joints": {"q": plant.q_meas, "dq": plant.dq_meas},
                                 "pressures": {"p": plant.pressures}}, True)
        f, _ = plant.truth_wrench()
        z.append(np.abs(out.wrench.force - f) / np.sqrt(np.diag(out.wrench.cov)))
    assert plant.n_contacts > 5 and plant.n_saturated == 0
    assert abs(np.mean(np.array(z) <= 2) - 0.9545) <= 0.03


def test_hysteresis_does_not_chatter(model):
    """A push ramped slowly up and down through the detection level: P_C,ctrl crosses 99.73 %
    several times (pressure noise), the decision changes exactly twice."""
    plant = _plant(seed=13, p_noise_std=600.0)
    plant.pose(Q_HOOK)
    zT = plant.tcp_pose().rotation[:, 2]
    est = QuasiStaticEstimator("qs", model, QuasiStaticParams(ctrl_direction=[0, 0, -1], publish="ctrl"))
    forces = np.concatenate([np.linspace(0, 6, 1500), np.linspace(6, 0, 1500)])
    p, decision = [], []
    for k, f in enumerate(forces):
        plant.pose(Q_HOOK, force=-f * zT, redraw=False)
        out = est.step(k * 0.01, _inputs(plant), True)
        p.append(out.contact.p_contact)
        decision.append(out.contact.contact)
    p, decision = np.array(p), np.array(decision)
    raw = p >= 0.9973
    assert np.sum(raw[1:] != raw[:-1]) >= 4                     # P_C alone would chatter
    assert np.sum(decision[1:] != decision[:-1]) == 2            # on once, off once
    assert decision[len(forces) // 2] and not decision[0] and not decision[-1]


# ------------------------------------------------------------------------------------------------
# inputs, validity, configuration
# ------------------------------------------------------------------------------------------------
def test_inputs_matched_by_name(model):
    plant = _plant(seed=14)
    plant.pose(Q_HOOK, force=[1.0, 2.0, 3.0])
    est = QuasiStaticEstimator("qs", model)
    ref = est.step(1.0, _inputs(plant), True).wrench.force
    rng = np.random.default_rng(0)
    jp = rng.permutation(7)
    cp = rng.permutation(len(plant.chamber_names))
    joints = SimpleNamespace(q=plant.q_meas[jp], dq=plant.dq_meas[jp], names=[plant.joint_names[i] for i in jp])
    pres = SimpleNamespace(p=plant.pressures[cp], names=[plant.chamber_names[i] for i in cp])
    est2 = QuasiStaticEstimator("qs", model)
    out = est2.step(1.0, {"joints": joints, "pressures": pres}, True)
    np.testing.assert_allclose(out.wrench.force, ref, rtol=1e-12)
    # joints named q1..q7 (the paper's symbols) are matched by number
    qn = SimpleNamespace(q=plant.q_meas[jp], dq=plant.dq_meas[jp], names=[f"q{i + 1}" for i in jp])
    out = QuasiStaticEstimator("qs", model).step(1.0, {"joints": qn, "pressures": pres}, True)
    np.testing.assert_allclose(out.wrench.force, ref, rtol=1e-12)
    # inputs that do not fit the configuration: invalid output, the reason kept (logged once)
    bad = SimpleNamespace(p=plant.pressures[:-1], names=plant.chamber_names[:-1])
    est3 = QuasiStaticEstimator("qs", model)
    for k in range(3):
        out = est3.step(1.0 + k, {"joints": joints, "pressures": bad}, True)
        assert not out.wrench.valid and "missing" in est3.input_error
    out = est3.step(5.0, {"joints": joints, "pressures": pres}, True)
    assert out.wrench.valid and est3.input_error is None


def test_runtime_group_views(model):
    """The runtime hands GroupView mappings (dict subclasses with .names)."""
    from gatewayd.runtime import GroupView
    plant = _plant(seed=16)
    plant.pose(Q_HOOK, force=[1.0, -1.0, 2.0])
    est = QuasiStaticEstimator.from_config("qs", QuasiStaticParams(), SetupContext(
        robot="soft_arm", config_dir=".", joint_names=tuple(plant.joint_names)))
    inputs = {"joints": GroupView({"q": plant.q_meas, "dq": np.full(7, np.nan), "tau": np.full(7, np.nan),
                                   "current": np.full(7, np.nan)}, names=list(plant.joint_names)),
              "pressures": GroupView({"p": plant.pressures}, names=list(plant.pressure_names))}
    out = est.step(1.0, inputs, True)
    ref = QuasiStaticEstimator("qs", model).step(1.0, _inputs(plant), True)
    assert out.wrench.valid
    np.testing.assert_allclose(out.wrench.force, ref.wrench.force, rtol=1e-12)


def test_invalid_and_nan_inputs_are_not_fresh(model):
    plant = _plant(seed=15)
    plant.pose(Q_HOOK, force=[0.0, 0.0, 2.0])
    est = QuasiStaticEstimator("qs", model)
    good = est.step(1.0, _inputs(plant), True)
    stale = est.step(1.1, _inputs(plant), False)
    assert good.wrench.valid and not stale.wrench.valid and not stale.contact.valid
    np.testing.assert_allclose(stale.wrench.force, good.wrench.force)
    inp = _inputs(plant)
    inp["pressures"]["p"][3] = np.nan
    out = est.step(1.2, inp, True)
    assert not out.wrench.valid and np.all(np.isfinite(out.wrench.force))


def test_plugin_and_config(model):
    cls = plugins.estimator("quasi_static")
    assert cls is QuasiStaticEstimator and cls.inputs == ("pressures", "joints")
    setup = SetupContext(robot="soft_arm", config_dir=".", joint_names=tuple(PAPER_JOINTS))
    est = cls.from_config("qs", {"ctrl_direction": [0, 0, -1], "contact": {"threshold": 0.999}}, setup)
    assert est.params.ctrl_direction == [0, 0, -1] and est.detector.threshold == 0.999
    for bad in ({"epsilon": 1e-6}, {"delta_model_stat": [0.9] * 6}, {"contact": {"direction": [0, 0, 1]}},
                {"publish": "ctrl"}, {"actuation": {"A": [[1.0] * 14] * 6}}, {"typo": 1}):
        with pytest.raises(ValidationError):
            QuasiStaticParams.model_validate(bad)


def test_actuation_inverse(model):
    act = Actuation(ActuationParams())
    rng = np.random.default_rng(3)
    for _ in range(50):
        tau = rng.uniform(-5, 5, 7)
        p, ok = act.pressures_for(tau, rng.uniform(200e3, 300e3))
        p3 = p[6:].reshape(4, 3)
        np.testing.assert_allclose(p3[:, 1], p3[:, 2])          # bellows b = c: no out-of-plane moment
        assert ok and p.min() >= 100e3 - 1.0 and p.max() <= 400e3 + 1.0
        np.testing.assert_allclose(act.tau_act(p), tau, atol=1e-9)
    p, ok = act.pressures_for(np.full(7, 1e3), 250e3)          # beyond every drive's capacity
    assert not ok


def test_plant_contract():
    plant = make_plant(SimpleNamespace(plant="soft_arm", seed=0, scenario="free", params={}, rate_hz=100.0))
    assert plant.dt == pytest.approx(0.01)
    assert len(plant.pressures) == len(plant.chamber_names) == 18 and plant.joint_names == list(PAPER_JOINTS)
    assert plant.pressure_names == plant.chamber_names           # the DBC / serial emulators' contract
    lo = np.array(plant.model.lowerPositionLimit)[plant.model_of_paper]
    hi = np.array(plant.model.upperPositionLimit)[plant.model_of_paper]
    for _ in range(3000):
        plant.step()
        f, torque = plant.truth_wrench()
        assert torque is None and not f.any()
        assert np.all(plant.q_meas > lo - 0.01) and np.all(plant.q_meas < hi + 0.01)
        assert plant.pressures.min() > 95e3 and plant.pressures.max() < 405e3
    assert plant.t == pytest.approx(30.0)
    with pytest.raises(ValueError):
        make_plant(SimpleNamespace(plant="soft_arm", seed=0, scenario="nope", params={}, rate_hz=None))
