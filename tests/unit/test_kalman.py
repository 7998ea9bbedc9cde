"""Kalman wrench estimator (Wahrburg et al.), momentum-observer baselines, friction, calibration.

The robot model is built in code (``build_serial_arm``) so that these tests do not depend on
config/robots/arm7.urdf; tests that use that URDF skip when it is absent.
"""
from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pinocchio as pin
import pytest
from pydantic import ValidationError

from gatewayd.estimators.base import ON_ROBOT, SetupContext
from gatewayd.estimators.calibration import calibrate, correlation_time, two_level_variance
from gatewayd.estimators.contact import p_contact_estimated
from gatewayd.estimators.dynamics import MomentumTerms, input_index_for
from gatewayd.estimators.friction import (FrictionModel, FrictionParams, friction_torque,
                                          speed_dependent_variance)
from gatewayd.estimators.kalman import (ClosedFormDiscretization, KalmanParams, KalmanWrenchEstimator,
                                        gauss_markov_coefficients,
                                        MomentumObserverEstimator, MomentumObserverParams,
                                        WeightedMomentumObserverEstimator, continuous_model,
                                        discretize_closed_form, discretize_expm)
from gatewayd.estimators.model import build_serial_arm, load_model, resolve_model_path

ARM7_URDF = Path(__file__).resolve().parents[2] / "config" / "robots" / "arm7.urdf"
T_S = 1e-3
FRICTION = dict(c_C=[0.8, 0.8, 0.5, 0.5, 0.3, 0.3, 0.2], c_S=0.3, v_S=0.05,
                c_V=[0.5, 0.5, 0.3, 0.3, 0.2, 0.2, 0.1])
NOISE = dict(Q_qdot=1e-6, Q_p_standstill=0.04, Q_p_moving=0.01, beta=0.02)
F_TRUE = np.array([10.0, -15.0, 8.0, 1.0, -2.0, 1.5])       # N, N·m, ON the robot
Q0 = np.array([0.1, 0.6, -0.2, -1.2, 0.3, 0.8, 0.0])


@pytest.fixture(scope="module")
def arm() -> pin.Model:
    return build_serial_arm(7)


def simulate(model, f0, *, Q_f=None, duration=3.0, static=False, seed=0, sigma_qd=1e-3,
             var_st=0.04, var_mv=0.01, beta=0.02, friction=FRICTION, frame="tcp"):
    """Free motion with a wrench ON the robot at the TCP, from the rigid-body model itself.

    τ_joint = M q̈ + C q̇ + g + τ_fric(q̇) − Jᵀ f  (inverse dynamics, pin.rnea), measured with
    white torque noise (variance var_st below β, var_mv above: the friction-model error the
    filter assumes) and white q̇ noise. With ``Q_f`` the wrench is a random walk.
    """
    rng = np.random.default_rng(seed)
    N, n = model.nv, len(f0)
    data = model.createData()
    fid = model.getFrameId(frame)
    fr = FrictionModel.from_params(FrictionParams(**friction), N)
    K = int(round(duration / T_S))
    t = 100.0 + np.arange(K) * T_S
    tt = t[:, None] - t[0]
    if static:
        q, dq, ddq = np.tile(Q0, (K, 1)), np.zeros((K, N)), np.zeros((K, N))
    else:   # speeds stay away from zero, the path away from singularities (σ_min(J) > 0.1)
        v = np.array([0.3, -0.3, 0.35, 0.3, -0.35, 0.3, 0.4])
        A, w, ph = 0.08, 2 * np.pi * np.linspace(0.3, 0.4, N), np.arange(N)
        q = Q0 + v * tt + A * np.sin(w * tt + ph)
        dq = v + A * w * np.cos(w * tt + ph)
        ddq = -A * w ** 2 * np.sin(w * tt + ph)
    f = np.tile(np.asarray(f0, float), (K, 1))
    if Q_f is not None:
        f += np.cumsum(rng.normal(size=(K, n)) * np.sqrt(np.asarray(Q_f) * T_S), axis=0)
    tau = np.empty((K, N))
    for k in range(K):
        J = pin.computeFrameJacobian(model, data, q[k], fid, pin.LOCAL_WORLD_ALIGNED)
        tau[k] = pin.rnea(model, data, q[k], dq[k], ddq[k]) + fr(dq[k]) - J[:n].T @ f[k]
    var = speed_dependent_variance(dq, np.full(N, beta), np.full(N, var_st), np.full(N, var_mv))
    tau_m = tau + rng.normal(size=(K, N)) * np.sqrt(var)
    dq_m = dq + rng.normal(size=(K, N)) * sigma_qd if sigma_qd else dq.copy()
    return SimpleNamespace(t=t, q=q, dq=dq_m, tau=tau_m, f=f)


def run(est, sim, valid=None):
    outs = []
    for k in range(len(sim.t)):
        joints = {"q": sim.q[k], "dq": sim.dq[k], "tau": sim.tau[k]}
        outs.append(est.step(sim.t[k], {"joints": joints}, True if valid is None else valid[k]))
    return outs


def means(outs):
    return np.array([o.wrench.mean for o in outs])


def make(cls, model, **kw):
    params = cls.params_model(friction=FRICTION, **{**NOISE, **kw})
    return cls("test", model, params, T_S)


# --------------------------------------------------------------------------------------------
# discretization
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(8))
def test_closed_form_matches_van_loan(seed):
    rng = np.random.default_rng(seed)
    N = 7
    n = 6 if seed % 2 == 0 else 3
    JT = rng.normal(size=(N, n))
    Qc_p = rng.uniform(1e-5, 1e-1, N)
    Qc_f = rng.uniform(1e-2, 1e2, n)
    T = [1e-3, 2e-4, 5e-3, 2e-2][seed % 4]
    s = 1.0 if seed < 6 else -1.0
    A1, B1, Q1 = discretize_closed_form(JT, Qc_p, Qc_f, T, s)
    A2, B2, Q2 = discretize_expm(*continuous_model(JT, Qc_p, Qc_f, s), T)
    assert np.abs(A1 - A2).max() < 1e-10
    assert np.abs(B1 - B2).max() < 1e-10 * T
    assert np.abs(Q1 - Q2).max() < 1e-10 * np.abs(Q2).max()
    np.testing.assert_allclose(Q1, Q1.T, atol=0)


def test_closed_form_full_matrices():
    rng = np.random.default_rng(42)
    JT = rng.normal(size=(7, 6))
    L = rng.normal(size=(6, 6))
    Qf = L @ L.T
    Lp = rng.normal(size=(7, 7))
    Qp = Lp @ Lp.T * 1e-2
    A1, B1, Q1 = discretize_closed_form(JT, Qp, Qf, 4e-3)
    A2, B2, Q2 = discretize_expm(*continuous_model(JT, Qp, Qf), 4e-3)
    assert np.abs(Q1 - Q2).max() < 1e-10 * np.abs(Q2).max()
    assert np.abs(A1 - A2).max() < 1e-10


# --------------------------------------------------------------------------------------------
# friction (15) and process noise switching (16)
# --------------------------------------------------------------------------------------------
def test_friction_values():
    c_C, c_S, v_S, c_V = 0.5, 0.3, 0.05, 0.2
    dq = np.array([0.0, 0.01, -0.01, 0.05, 0.5, -2.0])
    expect = [(c_C + c_S * math.exp(-(v / v_S) ** 2)) * np.sign(v) + c_V * v for v in dq]
    model = FrictionModel(c_C, c_S, v_S, c_V, n=dq.size)
    out = np.empty(dq.size)
    res = model(dq, out=out)
    assert res is out
    np.testing.assert_allclose(out, expect, rtol=1e-14)
    assert out[0] == 0.0                                  # sgn(0) = 0
    assert out[1] == pytest.approx(0.5 + 0.3 * math.exp(-0.04) + 0.002)
    # vectorised over samples, per-joint coefficients broadcast on the last axis
    fm = FrictionModel.from_params(FrictionParams(**FRICTION), 7)
    batch = np.random.default_rng(0).normal(size=(50, 7))
    np.testing.assert_allclose(fm(batch), np.array([fm(row) for row in batch]))
    np.testing.assert_allclose(
        friction_torque(batch, fm.c_C, fm.c_S, fm.v_S, fm.c_V), fm(batch))
    # odd in q̇
    np.testing.assert_allclose(fm(-batch), -fm(batch))


def test_friction_params_validation():
    with pytest.raises(ValidationError):
        FrictionParams(v_S=0.0)
    with pytest.raises(ValidationError):
        FrictionParams(c_C=[-1.0])
    with pytest.raises(ValidationError):
        FrictionParams(bogus=1.0)
    with pytest.raises(ValueError, match="one per joint"):
        FrictionModel.from_params(FrictionParams(c_C=[1.0, 2.0]), 7)


def test_process_noise_switches_at_beta(arm):
    beta = np.array([0.02, 0.02, 0.05, 0.05, 0.01, 0.01, 0.1])
    st, mv = np.arange(1, 8) * 1.0, np.arange(1, 8) * 0.1
    dq = np.array([0.0199, 0.02, -0.0499, -0.05, 0.0, 1.0, -0.0999])
    out = speed_dependent_variance(dq, beta, st, mv)
    np.testing.assert_array_equal(out, np.where(np.abs(dq) < beta, st, mv))
    np.testing.assert_allclose(out, [1.0, 0.2, 3.0, 0.4, 5.0, 0.6, 7.0])
    # inside the estimator: σ² from eq. (16) becomes Q_c,p = T₀·σ² of the next prediction
    est = make(KalmanWrenchEstimator, arm, Q_p_standstill=st.tolist(), Q_p_moving=mv.tolist(),
               beta=beta.tolist())
    j = {"q": Q0, "dq": dq, "tau": np.zeros(7)}
    est.step(0.0, {"joints": j}, True)
    np.testing.assert_array_equal(est.sigma2_p, out)
    est.step(T_S, {"joints": j}, True)
    np.testing.assert_allclose(est.qc_p, T_S * out)
    Q = est.discretize.Q
    T3 = T_S ** 3 / 3.0
    np.testing.assert_allclose(np.diag(Q)[:7] - T3 * np.diag(est.discretize._JQJ), T_S * T_S * out,
                               rtol=1e-9)


# --------------------------------------------------------------------------------------------
# dynamics terms
# --------------------------------------------------------------------------------------------
def test_momentum_terms(arm):
    rng = np.random.default_rng(3)
    terms = MomentumTerms(arm, "tcp", 6, FrictionModel.from_params(FrictionParams(**FRICTION), 7))
    q, dq, tau = rng.normal(size=7), rng.normal(size=7), rng.normal(size=7)
    terms.load_joints(SimpleNamespace(q=q, dq=dq, tau=tau))
    terms.compute()
    data = arm.createData()
    M = pin.crba(arm, data, q)
    np.testing.assert_allclose(terms.M, terms.M.T, atol=0)
    np.testing.assert_allclose(terms.p, M @ dq, rtol=1e-12)
    # Cᵀq̇ = Ṁq̇ − Cq̇ with Ṁ by finite differences along q̇
    h = 1e-6
    Mdot = (pin.crba(arm, data, q + h * dq) - pin.crba(arm, data, q - h * dq)) / (2 * h)
    Cdq = pin.nonLinearEffects(arm, data, q, dq) - pin.computeGeneralizedGravity(arm, data, q)
    np.testing.assert_allclose(terms.CTdq, Mdot @ dq - Cdq, rtol=1e-6, atol=1e-8)
    # LWA Jacobian: linear rows = d/dt of the TCP origin in base axes
    fid = arm.getFrameId("tcp")

    def pos(qq):
        pin.framesForwardKinematics(arm, data, qq)
        return data.oMf[fid].translation.copy()

    v_fd = (pos(q + h * dq) - pos(q - h * dq)) / (2 * h)
    np.testing.assert_allclose(terms.J[:3] @ dq, v_fd, rtol=1e-6, atol=1e-8)
    fr = FrictionModel.from_params(FrictionParams(**FRICTION), 7)(dq)
    np.testing.assert_allclose(terms.u, tau - fr - terms.g + terms.CTdq)
    with pytest.raises(ValueError, match="expected 7"):
        terms.load_joints({"q": q[:6], "dq": dq, "tau": tau})


def test_joint_order_permutation(arm):
    names = [f"joint{i}" for i in (3, 1, 2, 7, 5, 6, 4)]
    index = input_index_for(arm, names)
    model_order = np.arange(7) * 0.1
    as_input = np.empty(7)
    for i, name in enumerate(names):
        as_input[i] = model_order[int(name[-1]) - 1]
    np.testing.assert_array_equal(as_input[index], model_order)
    assert input_index_for(arm, [f"joint{i}" for i in range(1, 8)]) is None
    assert input_index_for(arm, [f"drive{i}" for i in range(7)]) is None   # no names: model order
    with pytest.raises(ValueError):
        input_index_for(arm, ["joint1", "elbow"] + [f"joint{i}" for i in range(3, 8)])


# --------------------------------------------------------------------------------------------
# synthetic consistency
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def moving_sim(arm):
    return simulate(arm, F_TRUE, seed=1)


@pytest.mark.parametrize("cls, kw, tol", [
    (KalmanWrenchEstimator, {"Q_f": 1.0}, 0.01),
    (MomentumObserverEstimator, {"K_O": 20.0}, 0.05),
    (WeightedMomentumObserverEstimator, {"K_O": 20.0}, 0.05),
])
def test_converges_to_constant_wrench(arm, moving_sim, cls, kw, tol):
    outs = run(make(cls, arm, **kw), moving_sim)
    f_hat = means(outs)[-500:].mean(axis=0)
    err = np.linalg.norm(f_hat - F_TRUE) / np.linalg.norm(F_TRUE)
    assert err < tol, f"{cls.__name__}: relative error {err:.3%}, estimate {f_hat}"
    last = outs[-1]
    assert last.wrench.valid and last.wrench.convention == ON_ROBOT and last.wrench.frame == "tcp"
    assert last.wrench.cov.shape == (6, 6)
    np.testing.assert_allclose(last.wrench.cov, last.wrench.cov.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(last.wrench.cov) > 0)
    assert last.contact.contact and last.contact.p_contact > 0.9973


def test_kalman_beats_gmo_on_same_data(arm, moving_sim):
    err = {}
    for cls, kw in ((KalmanWrenchEstimator, {"Q_f": 1.0}), (MomentumObserverEstimator, {"K_O": 20.0})):
        e = means(run(make(cls, arm, **kw), moving_sim))[500:] - F_TRUE
        err[cls] = np.sqrt(np.mean(e ** 2))
    assert err[KalmanWrenchEstimator] < err[MomentumObserverEstimator]


@pytest.mark.parametrize("model_kind", ["programmatic", "urdf"])
def test_sign_with_known_load(model_kind):
    """A 2 kg point mass hung at the TCP (not in the estimator's model) is a wrench ON the robot
    of [0, 0, −m g] at the TCP origin; the estimators must report it with that sign."""
    if model_kind == "urdf":
        if not ARM7_URDF.is_file():
            pytest.skip("config/robots/arm7.urdf not present")
        model = load_model(str(ARM7_URDF))
    else:
        model = build_serial_arm(7)
    N = model.nv
    fid = model.getFrameId("tcp")
    frame = model.frames[fid]
    loaded = model.copy()
    m = 2.0
    loaded.appendBodyToJoint(frame.parentJoint,
                             pin.Inertia(m, frame.placement.translation, np.zeros((3, 3))),
                             pin.SE3.Identity())
    q = np.array([0.1, 0.6, -0.2, -1.2, 0.3, 0.8, 0.0])[:N]
    tau = pin.computeGeneralizedGravity(loaded, loaded.createData(), q)   # static holding torque
    expect = np.array([0.0, 0.0, -m * 9.81, 0.0, 0.0, 0.0])
    assert np.allclose(model.gravity.linear, [0, 0, -9.81])
    for cls in (KalmanWrenchEstimator, MomentumObserverEstimator, WeightedMomentumObserverEstimator):
        est = make(cls, model)
        joints = {"q": q, "dq": np.zeros(N), "tau": tau}
        for k in range(2000):
            out = est.step(k * T_S, {"joints": joints}, True)
        np.testing.assert_allclose(out.wrench.mean, expect, atol=0.05 * m * 9.81,
                                   err_msg=cls.__name__)
        assert out.wrench.force[2] < -0.9 * m * 9.81


def test_innovation_and_estimation_error_consistent(arm):
    """With data from the filter's own model (f a random walk with the filter's Q_f), the mean
    normalized innovation squared is ≈ N and the NEES of f̂ ≈ n_ext."""
    Q_f = np.array([4.0, 4.0, 4.0, 0.04, 0.04, 0.04])
    nis, nees = [], []
    for seed in range(3):
        sim = simulate(arm, F_TRUE, Q_f=Q_f, seed=10 + seed)
        outs = run(make(KalmanWrenchEstimator, arm, Q_f=Q_f.tolist()), sim)
        nis.append(np.mean([o.extra["nis"] for o in outs[500:]]))
        e = means(outs)[500:] - sim.f[500:]
        P = np.array([o.wrench.cov for o in outs[500:]])
        nees.append(np.mean(np.einsum("ki,kij,kj->k", e, np.linalg.inv(P), e)))
    assert abs(np.mean(nis) / 7 - 1) < 0.1, nis
    assert abs(np.mean(nees) / 6 - 1) < 0.25, nees


def test_gmo_covariance_consistent_at_standstill(arm):
    """At standstill (no observer lag from a changing Jᵀf) the residual covariance model of the
    observers is consistent: NEES ≈ n_ext."""
    fr = dict(c_C=0.0, c_S=0.0, v_S=0.05, c_V=0.3)       # no Coulomb sign flips at q̇ ≈ 0
    sim = simulate(arm, F_TRUE, static=True, seed=5, friction=fr)
    for cls in (MomentumObserverEstimator, WeightedMomentumObserverEstimator):
        est = cls("gmo", arm, MomentumObserverParams(friction=fr, K_O=50.0, **NOISE), T_S)
        outs = run(est, sim)
        e = means(outs)[500:] - F_TRUE
        P = np.array([o.wrench.cov for o in outs[500:]])
        nees = np.mean(np.einsum("ki,kij,kj->k", e, np.linalg.inv(P), e))
        assert 0.6 < nees / 6 < 1.4, (cls.__name__, nees)


def test_point_contact(arm):
    f = np.array([6.0, -4.0, 9.0])
    sim = simulate(arm, f, seed=2)
    for cls, kw in ((KalmanWrenchEstimator, {"Q_f": [1.0] * 6}), (MomentumObserverEstimator, {"K_O": 20.0})):
        est = make(cls, arm, point_contact=True, **kw)
        assert est.n_ext == 3
        outs = run(est, sim)
        w = outs[-1].wrench
        assert w.torque is None and w.cov.shape == (3, 3) and w.mean.shape == (3,)
        f_hat = means(outs)[-500:].mean(axis=0)
        assert np.linalg.norm(f_hat - f) < 0.03 * np.linalg.norm(f), (cls.__name__, f_hat)
    est = make(KalmanWrenchEstimator, arm, point_contact=True)
    assert est.D == 10 and est.P.shape == (10, 10)


# --------------------------------------------------------------------------------------------
# validity, timing and resets
# --------------------------------------------------------------------------------------------
def test_invalid_inputs_hold_state_then_reset(arm, moving_sim):
    sim = moving_sim
    est = make(KalmanWrenchEstimator, arm, Q_f=1.0, reset_after_s=0.05)
    outs = run(est, SimpleNamespace(**{k: v[:1500] for k, v in vars(sim).items()}))
    held = outs[-1].wrench.mean.copy()
    x_before, P_before = est.x.copy(), est.P.copy()
    # short outage (20 ms < reset_after_s): output invalid, state untouched, inputs ignored
    for k in range(1500, 1520):
        o = est.step(sim.t[k], {"joints": None}, False)
        assert not o.wrench.valid and not o.contact.valid
        np.testing.assert_array_equal(o.wrench.mean, held)
    np.testing.assert_array_equal(est.x, x_before)
    np.testing.assert_array_equal(est.P, P_before)
    assert est.n_resets == 0
    # back: the 21 ms gap exceeds 5·T, so the momentum is re-anchored instead of predicted
    o = est.step(sim.t[1520], {"joints": {"q": sim.q[1520], "dq": sim.dq[1520], "tau": sim.tau[1520]}}, True)
    assert o.wrench.valid and o.extra.get("reanchored") and est.n_reanchors == 1
    assert np.linalg.norm(o.wrench.mean - F_TRUE) < 0.05 * np.linalg.norm(F_TRUE)
    # long outage: reset after reset_after_s, re-initialised on the next valid sample
    for k in range(1521, 1600):
        est.step(sim.t[k], {"joints": None}, False)
    assert est.n_resets == 1 and not est.initialised
    o = est.step(sim.t[1600], {"joints": {"q": sim.q[1600], "dq": sim.dq[1600], "tau": sim.tau[1600]}}, True)
    assert o.extra.get("initialised") and np.all(o.wrench.mean == 0.0)
    np.testing.assert_allclose(np.diag(o.wrench.cov), est.P0_f)


def test_period_is_clamped_and_repeated_samples_ignored(arm, moving_sim):
    sim = moving_sim
    est = make(KalmanWrenchEstimator, arm)
    j = lambda k: {"joints": {"q": sim.q[k], "dq": sim.dq[k], "tau": sim.tau[k]}}  # noqa: E731
    est.step(sim.t[0], j(0), True)
    assert est.step(sim.t[0] + 1e-5, j(1), True).extra["dt"] == pytest.approx(0.2 * T_S)
    assert est.step(sim.t[0] + 1e-5 + 4.9e-3, j(2), True).extra["dt"] == pytest.approx(4.9e-3)
    before = est.x.copy()
    o = est.step(sim.t[0] + 1e-5 + 4.9e-3, j(3), True)    # same time again
    assert o.extra.get("repeated") and est.n_repeated == 1
    np.testing.assert_array_equal(est.x, before)


def test_invalid_before_first_sample(arm):
    est = make(KalmanWrenchEstimator, arm)
    o = est.step(0.0, {}, False)
    assert not o.wrench.valid and np.all(o.wrench.mean == 0.0)
    gmo = make(MomentumObserverEstimator, arm)
    assert not gmo.step(0.0, {}, False).wrench.valid


# --------------------------------------------------------------------------------------------
# configuration and model loading
# --------------------------------------------------------------------------------------------
URDF_3DOF = """<?xml version="1.0"?>
<robot name="arm3">
  <link name="base"/>
  {joints}
</robot>
"""


def _urdf_3dof() -> str:
    parts, parent = [], "base"
    for i, axis in enumerate(("0 0 1", "0 1 0", "0 1 0")):
        parts.append(f"""
  <joint name="j{i + 1}" type="revolute">
    <parent link="{parent}"/><child link="l{i + 1}"/>
    <origin xyz="0 0 {0.2 if i else 0.1}"/><axis xyz="{axis}"/>
    <limit lower="-3" upper="3" velocity="2" effort="100"/>
  </joint>
  <link name="l{i + 1}">
    <inertial><origin xyz="0 0 0.1"/><mass value="{2.0 - 0.5 * i}"/>
      <inertia ixx="0.01" iyy="0.01" izz="0.005" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>""")
        parent = f"l{i + 1}"
    parts.append("""
  <joint name="tcp_joint" type="fixed"><parent link="l3"/><child link="tcp"/>
    <origin xyz="0 0 0.15"/></joint>
  <link name="tcp"/>""")
    return URDF_3DOF.format(joints="".join(parts))


def test_from_config_relative_urdf(tmp_path):
    (tmp_path / "robots").mkdir()
    (tmp_path / "robots" / "arm3.urdf").write_text(_urdf_3dof())
    setup = SetupContext(robot="arm3", config_dir=str(tmp_path), joint_names=("j1", "j2", "j3"),
                         cycle_period_s=2e-3)
    params = KalmanParams.model_validate({
        "urdf": "robots/arm3.urdf", "point_contact": True,
        "friction": {"c_C": [0.1, 0.1, 0.05], "v_S": 0.02},
        "Q_qdot": [1e-6, 1e-6, 1e-6], "Q_f": 2.0, "contact": {"threshold": 0.999, "release": 0.99},
    })
    est = KalmanWrenchEstimator.from_config("kf", params, setup)
    assert est.N == 3 and est.n_ext == 3 and est.T_nom == 2e-3 and est.T0 == 2e-3
    assert est.detector.threshold == 0.999
    out = est.step(0.0, {"joints": SimpleNamespace(q=np.zeros(3), dq=np.zeros(3), tau=np.zeros(3))}, True)
    assert out.wrench.valid and out.wrench.torque is None
    gmo = MomentumObserverEstimator.from_config("gmo", {"urdf": "robots/arm3.urdf", "K_O": 30.0}, setup)
    assert gmo.N == 3
    # errors: per-joint lists of the wrong length, unknown frame, unknown keys, missing file
    with pytest.raises(ValueError, match="Q_qdot"):
        KalmanWrenchEstimator.from_config("kf", {"urdf": "robots/arm3.urdf", "Q_qdot": [1e-6] * 7}, setup)
    with pytest.raises(ValueError, match="frame 'flange'"):
        KalmanWrenchEstimator.from_config("kf", {"urdf": "robots/arm3.urdf", "tcp_frame": "flange"}, setup)
    with pytest.raises(ValidationError):
        KalmanParams.model_validate({"urdf": "x.urdf", "Qf": 1.0})
    with pytest.raises(FileNotFoundError):
        KalmanWrenchEstimator.from_config("kf", {"urdf": "robots/none.urdf"}, setup)


def test_package_model_spec():
    path = resolve_model_path("package:robots/arm7.urdf", "/nowhere")
    assert path.parts[-2:] == ("robots", "arm7.urdf")
    assert resolve_model_path("package://robots/arm7.urdf") == path
    assert resolve_model_path("a/b.urdf", "/cfg") == Path("/cfg/a/b.urdf")
    assert resolve_model_path("/abs/b.urdf", "/cfg") == Path("/abs/b.urdf")
    if not ARM7_URDF.is_file():
        pytest.skip("config/robots/arm7.urdf not present")
    model = load_model("package:robots/arm7.urdf", None)
    assert model.nv == 7 and model.existFrame("tcp")


# --------------------------------------------------------------------------------------------
# calibration
# --------------------------------------------------------------------------------------------
def test_calibration_recovers_noise_levels(arm):
    N, K = 7, 20000
    rng = np.random.default_rng(1)
    t = np.arange(K) * T_S
    ph, w = rng.uniform(0, 2 * np.pi, N), 2 * np.pi * np.linspace(0.1, 0.2, N)
    s = np.sin(w * t[:, None] + ph)
    dq = 0.3 * s ** 3                                    # lingers at low speed: both regimes
    ddq = 0.9 * s ** 2 * np.cos(w * t[:, None] + ph) * w
    q = 0.3 - 0.3 * (np.cos(w * t[:, None] + ph) - np.cos(w * t[:, None] + ph) ** 3 / 3) / w
    data = arm.createData()
    fr_true = FrictionModel(0.4, 0.2, 0.03, 0.5, n=N)
    beta, v_st, v_mv, s_qd = 0.02, 0.09, 0.01, 1e-3
    tau = np.array([pin.rnea(arm, data, q[k], dq[k], ddq[k]) for k in range(K)]) + fr_true(dq)
    var = speed_dependent_variance(dq, np.full(N, beta), np.full(N, v_st), np.full(N, v_mv))
    tau_m = tau + rng.normal(size=(K, N)) * np.sqrt(var)
    dq_m = dq + rng.normal(size=(K, N)) * s_qd

    cal = calibrate(t, q, dq_m, tau_m, arm, fr_true)
    np.testing.assert_allclose(cal.Q_qdot, s_qd ** 2, rtol=0.05)
    np.testing.assert_allclose(cal.Q_p_moving, v_mv, rtol=0.15)
    np.testing.assert_allclose(cal.beta, beta, rtol=0.15)
    # standstill: the injected variance plus the Coulomb sign flips of τ̂(q̇_meas) near q̇ = 0
    assert np.all(cal.Q_p_standstill > v_st) and np.all(cal.Q_p_standstill < 0.6)
    assert np.all(np.abs(cal.mean_moving) < 0.01)

    # refit from a wrong friction model recovers the coefficients
    wrong = FrictionModel(0.2, 0.0, 0.1, 0.3, n=N)
    cal2 = calibrate(t, q, dq_m, tau_m, arm, wrong, refit=True)
    np.testing.assert_allclose(cal2.friction.c_C, 0.4, rtol=0.1)
    np.testing.assert_allclose(cal2.friction.c_V, 0.5, rtol=0.15)
    np.testing.assert_allclose(cal2.Q_p_moving, v_mv, rtol=0.15)

    # white injected noise: correlation times of a few T₀ against the 100 ms blocks (the smoothed
    # q̈ of eq. 14 leaves small smooth residuals; the Coulomb flips at standstill add more)
    assert np.all(cal.corr_moving < 6 * T_S) and np.all(cal.corr_standstill < 0.1)
    cfg = cal2.to_config()
    assert len(cfg["Q_p_correlation_standstill_s"]) == N and "Q_p_correlation_moving_s" not in cfg
    assert len(cal2.to_config(moving_correlation=True)["Q_p_correlation_moving_s"]) == N
    params = KalmanParams(**cfg)                         # the fragment fits the params model
    assert params.noise_sample_period_s == pytest.approx(T_S)
    assert "β rad/s" in cal2.report() and "refitted" in cal2.report()


def test_two_level_variance_change_point():
    rng = np.random.default_rng(0)
    speed = rng.uniform(0, 0.2, 20000)
    err = rng.normal(size=speed.size) * np.where(speed < 0.05, 1.0, 0.2)
    beta, v_st, v_mv = two_level_variance(speed, err)
    assert beta == pytest.approx(0.05, abs=0.003)
    assert v_st == pytest.approx(1.0, rel=0.05) and v_mv == pytest.approx(0.04, rel=0.05)
    beta0, a, b = two_level_variance(speed, rng.normal(size=speed.size))
    assert beta0 == 0.0 and a == b                        # no speed dependence found


# --------------------------------------------------------------------------------------------
# Gauss–Markov wrench model (ḟ = −f/τ_f + w_f) and coloured friction-model error
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("a, T", [(0.3, 1e-3), (0.9, 1e-3), (5.0, 1e-3), (20.0, 2e-3), (300.0, 1e-3),
                                  (20.0, 2e-4)])
def test_gauss_markov_closed_form_matches_van_loan(a, T):
    rng = np.random.default_rng(int(a * 10))
    JT = rng.normal(size=(7, 6))
    Qc_p = rng.uniform(1e-5, 1e-1, 7)
    Qc_f = rng.uniform(1e-2, 1e2, 6)
    for s in (1.0, -1.0):
        A1, B1, Q1 = discretize_closed_form(JT, Qc_p, Qc_f, T, s, a)
        A2, B2, Q2 = discretize_expm(*continuous_model(JT, Qc_p, Qc_f, s, a), T)
        assert np.abs(A1 - A2).max() < 1e-12
        assert np.abs(B1 - B2).max() < 1e-12 * T
        assert np.abs(Q1 - Q2).max() < 1e-9 * np.abs(Q2).max()
        # the full-matrix branch of discretize_closed_form agrees too
        A3, _, Q3 = discretize_closed_form(JT, np.diag(Qc_p), np.diag(Qc_f), T, s, a)
        assert np.abs(A3 - A2).max() < 1e-12 and np.abs(Q3 - Q2).max() < 1e-9 * np.abs(Q2).max()


def test_gauss_markov_coefficients_limits():
    T = 1e-3
    g1, e, c1, c2, c3 = gauss_markov_coefficients(0.0, T)
    assert (g1, e, c1) == (pytest.approx(T), 1.0, pytest.approx(T))
    assert c2 == pytest.approx(T * T / 2) and c3 == pytest.approx(T ** 3 / 3)
    # both sides of the series / closed-form switch (aT = 0.2) agree
    lo = np.array(gauss_markov_coefficients(0.2 / T * (1 - 1e-12), T))
    hi = np.array(gauss_markov_coefficients(0.2 / T, T))
    np.testing.assert_allclose(lo, hi, rtol=1e-11)


def _exact_gauss_markov(a: float, T: float):
    """(g₁, e, c₁, c₂, c₃) in 60-digit decimal arithmetic (the closed forms cancel nothing there)."""
    from decimal import Decimal, localcontext
    with localcontext() as ctx:
        ctx.prec = 60
        a, T = Decimal(a), Decimal(T)
        g1 = (1 - (-a * T).exp()) / a
        c1 = (1 - (-2 * a * T).exp()) / (2 * a)
        return g1, (-a * T).exp(), c1, (g1 - c1) / a, (T - 2 * g1 + c1) / (a * a)


@pytest.mark.parametrize("impl", ["python", "c"])
def test_gauss_markov_coefficients_are_exact_for_every_aT(impl):
    """Within 2e-14 relative of the exact values from aT = 1e-8 to 10 — the docs' claim. (The
    earlier three-term series below aT = 1e-3 and the closed form above it were off by up to
    7.7e-10 there.)"""
    from decimal import Decimal
    if impl == "c":
        kern = pytest.importorskip("gatewayd.estimators._momentum")
        f = kern.gauss_markov_coefficients
    else:
        f = gauss_markov_coefficients
    T = 1e-3
    worst = 0.0
    for x in np.concatenate([np.logspace(-8, 1, 181), [0.999e-3, 1e-3, 1.001e-3, 0.2, 0.2 + 1e-12]]):
        got = f(x / T, T)
        for g, e in zip(got, _exact_gauss_markov(x / T, T)):
            worst = max(worst, abs(float((Decimal(g) - e) / e)))
    assert worst < 2e-14, worst


def test_gauss_markov_stationary_covariance():
    """Without information on f, P_f of the Gauss–Markov model settles at Q_f·τ_f/2."""
    tau_f, T = 0.05, 1e-3
    Qf = np.array([200.0, 200.0, 200.0, 1.0, 1.0, 1.0])
    disc = ClosedFormDiscretization(7, 6, 1.0 / tau_f)
    A, Q = disc(np.zeros((7, 6)), np.full(7, 1e-3), Qf, T)
    P = np.zeros((13, 13))
    for _ in range(2000):
        P = A @ P @ A.T + Q
    np.testing.assert_allclose(np.diag(P)[7:], Qf * tau_f / 2, rtol=1e-6)


def test_gauss_markov_kalman_tracks_constant_wrench(arm, moving_sim):
    """Stationary std Q_f·τ_f/2 ≫ |f|: f̂ converges close to f (shrunk towards 0 by the
    prior, never past it); a short τ_f shrinks it more."""
    err = {}
    for tau_f in (1.0, 0.01):
        est = make(KalmanWrenchEstimator, arm, Q_f=[100.0] * 3 + [4.0] * 3, wrench_time_constant_s=tau_f)
        assert est.wrench_rate == pytest.approx(1.0 / tau_f)
        f_hat = means(run(est, moving_sim))[-500:].mean(axis=0)
        err[tau_f] = np.linalg.norm(f_hat - F_TRUE) / np.linalg.norm(F_TRUE)
        assert f_hat @ F_TRUE / (F_TRUE @ F_TRUE) < 1.0 + 1e-3
    assert err[1.0] < 0.03
    assert err[0.01] > err[1.0]
    with pytest.raises(ValidationError):
        KalmanParams(wrench_time_constant_s=0.0)


def test_correlation_time_scales_the_process_noise(arm):
    est = make(KalmanWrenchEstimator, arm, Q_p_correlation_standstill_s=0.02,
               Q_p_correlation_moving_s=[0.001, 0.002, 0.001, 0.001, 0.001, 0.001, 0.001])
    np.testing.assert_allclose(est.Q_p_standstill, NOISE["Q_p_standstill"] * 20.0)
    np.testing.assert_allclose(est.Q_p_moving, NOISE["Q_p_moving"] * np.array([1, 2, 1, 1, 1, 1, 1]))
    white = make(KalmanWrenchEstimator, arm)
    np.testing.assert_allclose(white.Q_p_standstill, NOISE["Q_p_standstill"])


def test_correlation_time_of_ar1_and_white_noise():
    """Batch means give τ = T₀(1 + ρ)/(1 − ρ) for an AR(1) error, T₀ for white noise."""
    rng = np.random.default_rng(3)
    T0, rho, K = 1e-3, 0.9, 400_000
    w = rng.normal(size=K)
    x = np.empty(K)
    x[0] = w[0]
    for k in range(1, K):
        x[k] = rho * x[k - 1] + math.sqrt(1 - rho * rho) * w[k]
    mask = np.ones(K, bool)
    mask[::5000] = False                               # runs of the class, as in real data
    tau, nb = correlation_time(x, mask, T0, float(np.mean(x * x)), block_s=0.2)
    assert nb > 1000
    assert tau == pytest.approx(T0 * (1 + rho) / (1 - rho), rel=0.1)
    tau_w, _ = correlation_time(w, mask, T0, float(np.mean(w * w)), block_s=0.2)
    assert tau_w == pytest.approx(T0, rel=0.1)
    # too few blocks: white
    assert correlation_time(x[:300], np.ones(300, bool), T0, 1.0, block_s=0.2)[0] == T0


def test_gauss_markov_reanchor_propagates_the_wrench_model(arm, moving_sim):
    """Across a gap the wrench estimate and its covariance follow ḟ = −f/τ_f + w_f (e, c₁), not
    the random walk's P + T·Q_f."""
    est = make(KalmanWrenchEstimator, arm, Q_f=[100.0] * 3 + [4.0] * 3, wrench_time_constant_s=0.05)
    run(est, SimpleNamespace(t=moving_sim.t[:1000], q=moving_sim.q, dq=moving_sim.dq, tau=moving_sim.tau))
    f0, P0 = est.x[7:].copy(), est.P[7:, 7:].copy()
    T = 5e-3
    est.terms.load_joints({"q": moving_sim.q[1000], "dq": moving_sim.dq[1000], "tau": moving_sim.tau[1000]})
    est.terms.compute()
    est._reanchor(T)
    _, e, c1, _, _ = gauss_markov_coefficients(20.0, T)
    np.testing.assert_allclose(est.x[7:], e * f0)
    np.testing.assert_allclose(est.P[7:, 7:], e * e * P0 + np.diag(c1 * est.Qc_f), rtol=1e-12)


@pytest.mark.parametrize("cls, kw", [(KalmanWrenchEstimator, {"Q_f": 1.0}), (MomentumObserverEstimator, {"K_O": 20.0})])
def test_covariance_scale_scales_the_reported_covariance_only(arm, moving_sim, cls, kw):
    """κ multiplies the published covariance (and so enters P_C); mean and filter state are the
    same as without it."""
    plain = run(make(cls, arm, **kw), moving_sim)
    scaled = run(make(cls, arm, covariance_scale=2.5, **kw), moving_sim)
    for a, b in zip(plain[::97], scaled[::97]):
        np.testing.assert_array_equal(a.wrench.mean, b.wrench.mean)
        np.testing.assert_allclose(b.wrench.cov, 2.5 * a.wrench.cov, rtol=1e-15, atol=0.0)
    # P_C is computed from the scaled Gaussian: along the same mean, a wider one is less sure
    f = plain[-1].wrench.force
    S = plain[-1].wrench.cov[:3, :3]
    assert scaled[-1].contact.p_contact == pytest.approx(p_contact_estimated(f, 2.5 * S)[0], rel=1e-12)
    assert scaled[-1].contact.p_contact <= plain[-1].contact.p_contact
    with pytest.raises(ValueError):
        KalmanParams.model_validate({"covariance_scale": 0.0})


def test_estimators_of_one_robot_model_share_one_terms_workspace():
    """SetupContext.shared (what the runtime passes): kf, gmo and gmo_weighted of config/arm7.yaml
    share one MomentumTerms, computed once per sample, and publish bit-identical outputs to
    estimators that each compute their own."""
    from gatewayd.settings import load_settings
    s = load_settings(str(ARM7_URDF.parents[1] / "arm7.yaml"))
    names = tuple(n.name for n in s.sources[0].params.nodes)

    def build(shared):
        setup = SetupContext(robot="arm7", config_dir=s.config_dir, joint_names=names,
                             cycle_period_s=1e-3, shared=shared)
        from gatewayd import plugins
        return [plugins.estimator(e.type).from_config(e.name, e.params, setup) for e in s.estimators]

    own, shared = build(None), build({})
    assert len({id(e.terms) for e in own}) == 3 and len({id(e.terms) for e in shared}) == 1
    calls = []
    terms = shared[0].terms
    compute = terms.compute
    terms.compute = lambda: (calls.append(1), compute())[1]
    sim = simulate(terms.model, [5.0, -3.0, 2.0, 0.1, 0.2, -0.1],
                   duration=0.4, friction=FRICTION)
    for k in range(len(sim.t)):
        joints = {"q": sim.q[k], "dq": sim.dq[k], "tau": sim.tau[k]}
        for a, b in zip(own, shared):
            oa, ob = a.step(sim.t[k], {"joints": joints}, True), b.step(sim.t[k], {"joints": joints}, True)
            assert np.array_equal(oa.wrench.mean, ob.wrench.mean)
            assert np.array_equal(oa.wrench.cov, ob.wrench.cov)
            assert oa.contact.p_contact == ob.contact.p_contact
    assert len(calls) == len(sim.t)            # once per sample, not once per estimator
