"""Model identification from free motion (estimators/identification.py, free_motion.py).

The plant is the arm7 simulator with a known, deliberately wrong robot (links heavier and
lighter than the URDF, friction off by tens of percent); the identified model must predict the
joint torques of *held-out* motion of that robot far better than the URDF does, stay a physical
rigid body per link, and leave no bias for the noise model.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from gatewayd.estimators.free_motion import calibrate_free_motion, noise_warnings
from gatewayd.estimators.friction import FrictionParams
from gatewayd.estimators.identification import consistency_problem, identify, log_cholesky, with_inertial
from gatewayd.sim.arm7 import Arm7Plant, Arm7SimParams, FrictionError, free_motion_scenario, load_arm7_model, run

MASS = np.array([1.10, 0.88, 1.12, 0.90, 1.14, 0.87, 1.10])      # the true robot's link factors
INERTIA = np.array([0.9, 1.12, 0.88, 1.1, 0.86, 1.13, 0.9])


def nominal_friction():
    from gatewayd.sim.arm7 import FrictionParams as SimFriction
    f = SimFriction.arm7_nominal()
    return f, FrictionParams(c_C=f.c_C.tolist(), c_S=f.c_S.tolist(), v_S=f.v_S.tolist(), c_V=f.c_V.tolist())


def free_run(seed: int, seconds: float = 12.0, mass=MASS, inertia=INERTIA):
    sim_f, _ = nominal_friction()
    ferr = FrictionError(gain=np.array([0.25, -0.2, 0.3, -0.25, 0.2, 0.15, -0.2]), quad=np.zeros(7))
    plant = Arm7Plant(Arm7SimParams(seed=seed, robot_seed=3, mass_scale=mass, inertia_scale=inertia,
                                    friction_error=ferr, wrench=free_motion_scenario(seconds)))
    r = run(plant, int(seconds * 1000))
    return {"t": r["t"], "q": r["q"], "dq": r["dq"], "tau": r["tau"]}, plant, sim_f


@pytest.fixture(scope="module")
def identified():
    runs, plants = [], []
    for seed in (101, 102):
        d, plant, _ = free_run(seed)
        runs.append(d)
        plants.append(plant)
    _, fric = nominal_friction()
    return identify(runs, load_arm7_model(), fric), plants[0]


def test_log_cholesky_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        box = pin.Inertia.FromBox(rng.uniform(0.2, 5), *rng.uniform(0.01, 0.4, 3))
        I = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(scale=0.2, size=3)).act(box)
        th = log_cholesky(I)
        back = pin.LogCholeskyParameters(th).toDynamicParameters()
        assert np.allclose(back, I.toDynamicParameters(), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="not a physical rigid body"):
        log_cholesky(pin.Inertia.FromDynamicParameters(np.array([1.0, 0, 0, 0, 0.5, 0, 0.1, 0, 0, 0.1])))


@pytest.mark.parametrize("pi, says", [
    ([-1.0, 0, 0, 0, 0.1, 0, 0.1, 0, 0, 0.1], "mass"),
    ([1.0, 0, 0, 0, 0.5, 0, 0.1, 0, 0, 0.1], "not a physical rigid body"),     # I_xx > I_yy + I_zz
    ([1.0, 0.5, 0, 0, 0.01, 0, 0.01, 0, 0, 0.01], "not a physical rigid body"),  # com too far for I
    ([1.0, 0, 0], "expected 10"),
])
def test_consistency_refuses_what_no_body_can_be(pi, says):
    assert says in consistency_problem(pi)


def test_consistency_accepts_every_urdf_link():
    m = load_arm7_model()
    for i in range(1, m.njoints):
        assert consistency_problem(m.inertias[i].toDynamicParameters()) is None


def test_with_inertial_names_the_joints_it_knows():
    with pytest.raises(ValueError, match="no joint 'elbow'.*joint1, joint2"):
        with_inertial(load_arm7_model(), {"elbow": [1.0, 0, 0, 0, 0.1, 0, 0.1, 0, 0, 0.1]})


def _torque_error(model, plant, d, friction):
    """RMS over held-out samples of (model's inverse dynamics + friction) − true joint torque
    (true state, true friction, no noise): the model error the estimators would see."""
    data = model.createData()
    tm = plant.true_model
    td = tm.createData()
    err = []
    for k in range(200, d["t"].size - 200, 20):
        q, dq, ddq = d["q_true"][k], d["dq_true"][k], d["ddq_true"][k]
        tau_true = pin.rnea(tm, td, q, dq, ddq)
        err.append(pin.rnea(model, data, q, dq, ddq) - tau_true)
    return np.sqrt(np.mean(np.square(err), axis=0))


def test_identified_model_predicts_held_out_torques_of_the_true_robot(identified):
    ident, plant = identified
    # held-out motion of the same robot (another seed), true states
    sim_f, _ = nominal_friction()
    p2 = Arm7Plant(Arm7SimParams(seed=909, robot_seed=3, mass_scale=MASS, inertia_scale=INERTIA,
                                 wrench=free_motion_scenario(6.0)))
    r = run(p2, 6000)
    d = {k: r[k] for k in ("t", "q_true", "dq_true", "ddq_true")}
    nominal = load_arm7_model()
    e0 = _torque_error(nominal, plant, d, sim_f)
    e1 = _torque_error(ident.apply(nominal), plant, d, sim_f)
    # the URDF is off by 10-14 % per link: ≥ 0.1 N·m on joints 2 and 4; identification takes
    # out most of it on the joints that carry gravity
    assert e0[1] > 0.2 and e0[3] > 0.1, e0
    assert np.all(e1[1:4] < 0.2 * e0[1:4]), (e0, e1)
    # what is left is far below the current noise (0.4 … 0.08 N·m) on every joint
    assert np.all(e1 < 0.04), (e0, e1)
    # every link stays a physical body, and the prior keeps what the data cannot see
    for pi in ident.inertial:
        assert consistency_problem(pi) is None
    assert 20 < ident.rank < ident.n_params


def test_identified_friction_and_residuals(identified):
    ident, plant = identified
    sim_f, _ = nominal_friction()
    gain = plant.true_friction_error.gain
    # Coulomb levels: the truth is (1 + gain)·nominal (the smooth sign is sharp at these speeds)
    rel = np.asarray(ident.friction.c_C) / (sim_f.c_C * (1 + gain))
    assert np.all(np.abs(rel - 1) < 0.25), rel
    # the residual after identification is the current noise (0.4 … 0.08 N·m) and unbiased
    noise = np.array([0.4, 0.4, 0.25, 0.25, 0.12, 0.1, 0.08])
    assert np.all(ident.rms_identified < 1.3 * noise), ident.rms_identified
    assert np.all(np.abs(ident.mean_identified) < 0.05), ident.mean_identified
    assert np.all(ident.rms_identified < ident.rms_nominal)
    assert "model identification" in ident.report()


def test_free_motion_calibration_warns_about_a_bias_it_was_told_to_keep():
    """--no-identify on a robot 15 % heavier than the URDF: the noise model is left with a
    gravity bias on joint 2, and says so; identified, it is not."""
    heavy = np.full(7, 1.15)
    runs = [free_run(s, 10.0, heavy, heavy)[0] for s in (201, 202)]
    _, fric = nominal_friction()
    names = tuple(f"joint{i + 1}" for i in range(7))
    kept = calibrate_free_motion(runs, load_arm7_model(), fric, joint_names=names, identify_model=False)
    assert any("joint2" in w and "mean" in w for w in kept.warnings), kept.warnings
    ident = calibrate_free_motion(runs, load_arm7_model(), fric, joint_names=names)
    assert not [w for w in noise_warnings(ident.noise) if "mean" in w], ident.warnings
    cfg = ident.to_config()
    assert set(cfg["inertial"]) == set(names) and len(cfg["armature"]) == 7 and "Q_p_moving" in cfg
    from gatewayd.estimators.kalman import KalmanParams
    KalmanParams.model_validate({"urdf": "package:robots/arm7.urdf", **cfg})       # a valid fragment
