"""Tests of the arm7 URDF and the ground-truth plant gatewayd.sim.arm7."""

from __future__ import annotations

import importlib.resources
import math

import numpy as np
import pinocchio as pin
import pytest

from gatewayd.sim.arm7 import (
    ARM7_ARMATURE,
    DEFAULT_Q0,
    PAPER_EPISODE_S,
    TCP_FRAME,
    Arm7Plant,
    Arm7SimParams,
    FrictionError,
    FrictionParams,
    Trajectory,
    TrajectorySpec,
    WrenchScript,
    WrenchSegment,
    default_scenario,
    free_motion_scenario,
    friction_torque,
    load_arm7_model,
    paper_force_scenario,
    paper_torque_scenario,
    run,
    true_friction_torque,
)

NO_FRICTION = FrictionParams(np.zeros(7), np.zeros(7), np.ones(7), np.zeros(7))


# ----------------------------------------------------------------------------- URDF
def test_urdf_loads_with_tcp_frame_and_seven_joints():
    path = importlib.resources.files("gatewayd.setups") / "robots/arm7.urdf"
    with importlib.resources.as_file(path) as p:
        raw = pin.buildModelFromUrdf(str(p))
    assert raw.nq == raw.nv == 7
    assert [raw.names[i] for i in range(1, raw.njoints)] == [f"joint{i}" for i in range(1, 8)]
    assert raw.existFrame(TCP_FRAME)
    assert raw.existFrame("base_link")

    model = load_arm7_model()
    assert np.allclose(model.armature, ARM7_ARMATURE)
    assert np.allclose(load_arm7_model(with_armature=False).armature, 0.0)

    masses = np.array([model.inertias[i].mass for i in range(1, 8)])
    assert np.all((masses >= 1.0) & (masses <= 4.0))
    assert 18.0 <= masses.sum() <= 22.0
    for i in range(1, 8):
        ev = np.linalg.eigvalsh(model.inertias[i].inertia)
        assert ev.min() > 0 and ev[0] + ev[1] >= ev[2] * (1 - 1e-9)   # physically valid
    assert np.all(model.upperPositionLimit > model.lowerPositionLimit)
    assert np.all(np.isfinite(model.velocityLimit)) and np.all(model.velocityLimit > 0)
    assert np.all(np.isfinite(model.effortLimit)) and np.all(model.effortLimit > 0)

    # TCP 0.1 m past the flange, non-singular nominal pose
    data = model.createData()
    pin.framesForwardKinematics(model, data, DEFAULT_Q0)
    d = data.oMf[model.getFrameId(TCP_FRAME)].translation - data.oMf[model.getFrameId("flange")].translation
    assert np.linalg.norm(d) == pytest.approx(0.1, abs=1e-12)
    J = pin.computeFrameJacobian(model, data, DEFAULT_Q0, model.getFrameId(TCP_FRAME), pin.LOCAL_WORLD_ALIGNED)
    assert np.linalg.svd(J, compute_uv=False)[-1] > 0.1


# ----------------------------------------------------------------------------- friction
def test_friction_eq15_against_hand_values():
    fp = FrictionParams(c_C=[2.0], c_S=[0.8], v_S=[0.02], c_V=[3.0])
    dq = np.array([[0.0], [0.01], [-0.02], [0.05], [1.0], [-2.0]])
    # (c_C + c_S exp(-(dq/v_S)^2)) sgn(dq) + c_V dq, by hand:
    expected = np.array([
        [0.0],
        [2.0 + 0.8 * 0.7788007830714049 + 0.03],           # exp(-0.25)
        [-(2.0 + 0.8 * 0.36787944117144233) - 0.06],       # exp(-1)
        [2.0 + 0.8 * 0.0019304541362277093 + 0.15],        # exp(-6.25)
        [5.0],                                             # exp(-2500) = 0
        [-8.0],
    ])
    assert np.allclose(friction_torque(fp, dq), expected, rtol=0, atol=1e-12)
    out = np.empty_like(dq)
    assert friction_torque(fp, dq, out=out) is out
    assert np.allclose(out, expected, atol=1e-12)
    # smooth sign: tanh(dq/eps)
    v = 0.001
    smooth = friction_torque(fp, [v], eps=1e-3)[0]
    assert smooth == pytest.approx((2.0 + 0.8 * math.exp(-(v / 0.02) ** 2)) * math.tanh(1.0) + 3.0 * v, abs=1e-12)
    # truth = (1 + gain) nominal + quad dq |dq|
    err = FrictionError(gain=[0.04], quad=[-0.3])
    assert true_friction_torque(fp, err, [-2.0], eps=1e-3)[0] == pytest.approx(1.04 * -8.0 + 0.3 * 4.0, abs=1e-9)


def test_plant_friction_slope_matches_finite_difference():
    plant = Arm7Plant(Arm7SimParams(robot_seed=4))
    fe = plant._fric
    tau, slope = np.empty(7), np.empty(7)
    for v0 in (0.0, 3e-4, -2e-3, 0.015, -0.4, 1.3):
        v = np.full(7, v0)
        fe.eval(v, tau, slope)
        ref = true_friction_torque(plant.nominal_friction, plant.true_friction_error, v, eps=1e-3)
        assert np.allclose(plant.true_friction(v), ref)
        assert np.allclose(tau, ref, atol=1e-12)
        h = 1e-7
        fd = (true_friction_torque(plant.nominal_friction, plant.true_friction_error, v + h, eps=1e-3)
              - true_friction_torque(plant.nominal_friction, plant.true_friction_error, v - h, eps=1e-3)) / (2 * h)
        assert np.allclose(slope, np.maximum(fd, 0.0), rtol=1e-5, atol=1e-4)


# ----------------------------------------------------------------------------- trajectory
def _check_derivatives(tr, t_end, t0=0.01):
    h = 1e-5
    for t in np.linspace(t0, t_end, 97):    # (grid off the warp's breakpoints: ddq has kinks there)
        qm, dqm, _ = (x.copy() for x in tr.evaluate(t - h))
        qp, dqp, _ = (x.copy() for x in tr.evaluate(t + h))
        q, dq, ddq = (x.copy() for x in tr.evaluate(t))
        assert np.allclose(dq, (qp - qm) / (2 * h), atol=1e-6)
        assert np.allclose(ddq, (dqp - dqm) / (2 * h), atol=1e-4)


def test_trajectory_derivatives_and_start_at_rest():
    # synchronous warp (the pre-stagger behaviour): all joints stop together, standstill first
    spec = TrajectorySpec(move_s=1.0, transition_s=0.3, standstill_s=0.4, stagger=False)
    tr = Trajectory(spec, np.random.default_rng(1))
    q0, dq0, _ = (x.copy() for x in tr.evaluate(0.0))
    assert np.allclose(dq0, 0.0)
    _check_derivatives(tr, 6.0)
    # standstill stretch: constant pose
    qa = tr.evaluate(2.0 + 0.05)[0].copy()    # cycle length 2.0 s, standstill first
    qb = tr.evaluate(2.0 + 0.35)[0].copy()
    assert np.allclose(qa, qb) and np.allclose(tr.evaluate(2.2)[1], 0.0)
    assert TrajectorySpec.synchronous().stagger is False


def test_staggered_trajectory_default():
    # default: staggered standstill windows, same checks (rest at t = 0, derivatives, C2)
    spec = TrajectorySpec(move_s=1.0, transition_s=0.3, standstill_s=0.4)
    assert spec.stagger
    tr = Trajectory(spec, np.random.default_rng(1))
    q0, dq0, ddq0 = (x.copy() for x in tr.evaluate(0.0))
    assert np.allclose(dq0, 0.0) and np.allclose(ddq0, 0.0)
    _check_derivatives(tr, 7.9, t0=0.0137)
    # cycle 2.0 s, offsets j * 2/7 s: joint j at standstill on [1.6 + d_j, 2.0 + d_j) + k * 2.0
    d = np.arange(7) * 2.0 / 7
    for j in range(7):
        ta, tb = 1.6 + d[j] + 2.0 + 0.02, 1.6 + d[j] + 2.0 + 0.38
        qa, qb = tr.evaluate(ta)[0][j], tr.evaluate(tb)[0][j]
        assert qa == pytest.approx(qb, abs=1e-12) and tr.evaluate(ta)[1][j] == 0.0
        assert tr.standstill_mask(0.5 * (ta + tb))[j]
    # defaults (cycle 6.5 s, 1.5 s standstill): never more than two joints at standstill after t = 0
    tr = Trajectory(TrajectorySpec(), np.random.default_rng(2))
    ts = np.arange(1e-3, 20.0, 1e-3)
    counts = np.array([tr.standstill_mask(t).sum() for t in ts])
    assert counts.max() == 2 and (counts > 0).mean() > 0.5
    # the warp changes neither the amplitude bound nor the velocity bound
    sync = Trajectory(TrajectorySpec(stagger=False), np.random.default_rng(2))
    amp = np.array(TrajectorySpec().amplitude)
    for t in ts[::50]:
        q, dq, _ = tr.evaluate(t)
        assert np.all(np.abs(q - tr.q0) <= amp + 1e-12)
    dq_max = np.abs(tr._B[7:14]).sum(axis=1)               # |q'(s)| <= sum_k a w
    assert all(np.all(np.abs(tr.evaluate(t)[1]) <= dq_max + 1e-12) for t in ts[::50])
    assert np.allclose(sync.evaluate(0.0)[0], tr.evaluate(0.0)[0])
    with pytest.raises(ValueError):
        Trajectory(TrajectorySpec(stagger_offsets_s=[-1.0] * 7), np.random.default_rng(0))


# ----------------------------------------------------------------------------- wrench script
def test_wrench_segments_profiles():
    w = np.array([10.0, 0, 0, 0, 0, 1.0])
    sc = WrenchScript([
        WrenchSegment(1.0, 2.0, "step", w),
        WrenchSegment(3.0, 5.0, "ramp", w, ramp_s=0.5),
        WrenchSegment(6.0, 7.0, "sine", w, freq_hz=2.0),
        WrenchSegment(7.0, 8.0, "free", w),
    ])
    out = np.empty(6)
    cases = [(0.5, 0.0), (1.0, 1.0), (1.999, 1.0), (2.0, 0.0), (3.25, 0.5), (4.0, 1.0), (4.75, 0.5),
             (6.125, 1.0), (6.375, -1.0), (7.5, 0.0)]
    for t, s in cases:
        sc.evaluate(t, out)
        assert np.allclose(out, s * w, atol=1e-12), t
    assert np.allclose(sc.sample(np.array([c[0] for c in cases])), np.array([c[1] for c in cases])[:, None] * w)
    with pytest.raises(ValueError):
        WrenchSegment(0, 1, "bump", w)


def test_default_and_free_scenarios():
    segs = default_scenario(120.0, seed=5)
    assert segs[0].t0 == 0.0 and segs[0].kind == "free"
    assert segs[-1].t1 == pytest.approx(120.0)
    for a, b in zip(segs[:-1], segs[1:]):
        assert b.t0 == pytest.approx(a.t1)
    kinds = {s.kind for s in segs}
    assert kinds == {"step", "ramp", "sine", "free"}
    for s in segs:
        fn, mn = np.linalg.norm(s.wrench6[:3]), np.linalg.norm(s.wrench6[3:])
        if s.kind == "free":
            assert fn == mn == 0.0
        else:
            assert fn == 0.0 or 5.0 <= fn <= 30.0
            assert mn == 0.0 or 0.5 <= mn <= 3.0
            assert fn + mn > 0
    assert [s.t1 for s in default_scenario(30.0, 5)] == [s.t1 for s in default_scenario(30.0, 5)]
    free = free_motion_scenario(10.0, seed=1)
    assert np.allclose(WrenchScript(free).sample(np.linspace(0, 10, 50)), 0.0)


@pytest.mark.parametrize("scenario, axis, lo, hi", [(paper_force_scenario, 1, 10.0, 25.0),
                                                    (paper_torque_scenario, 5, 0.5, 1.5)])
def test_paper_protocol_scenarios(scenario, axis, lo, hi):
    """Sec. III-C of Wahrburg et al.: per 8 s episode, free for 2.5-3.5 s, then one contact along one
    base axis for 2-3 s with 0.1 s ramps, then free; the segments tile the duration."""
    segs = scenario(40.0, seed=3)
    assert segs[0].t0 == 0.0 and segs[-1].t1 == pytest.approx(40.0)
    for a, b in zip(segs[:-1], segs[1:]):
        assert b.t0 == pytest.approx(a.t1)
    contacts = [s for s in segs if s.kind != "free"]
    assert len(contacts) == 5 and {s.kind for s in contacts} == {"ramp"}
    signs = set()
    for k, c in enumerate(contacts):
        assert 2.5 <= c.t0 - k * PAPER_EPISODE_S <= 3.5 and 2.0 <= c.t1 - c.t0 <= 3.0 and c.ramp_s == 0.1
        w = c.wrench6
        assert np.count_nonzero(w) == 1 and lo <= abs(w[axis]) <= hi
        signs.add(np.sign(w[axis]))
    if axis == 1:
        assert signs == {-1.0}                          # the paper's force is in negative y
    assert scenario(40.0, seed=3)[3].t0 == segs[3].t0 and scenario(40.0, seed=4)[1].t0 != segs[1].t0
    one = scenario(8.0, seed=1)                         # an 8 s run holds exactly one episode
    assert [s.kind for s in one] == ["free", "ramp", "free"] and one[-1].t1 == pytest.approx(8.0)
    short = scenario(4.0, seed=1)                       # cut inside the contact: still tiles
    assert short[-1].t1 == pytest.approx(4.0)


# ----------------------------------------------------------------------------- plant
def test_nominal_and_true_models():
    plant = Arm7Plant(Arm7SimParams(robot_seed=2))
    assert plant.nq == 7 and plant.joint_names == [f"joint{i}" for i in range(1, 8)]
    nom = np.array([plant.nominal_model.inertias[i].mass for i in range(1, 8)])
    tru = np.array([plant.true_model.inertias[i].mass for i in range(1, 8)])
    ref = np.array([load_arm7_model().inertias[i].mass for i in range(1, 8)])
    assert np.allclose(nom, ref)                       # nominal untouched
    assert np.all(np.abs(tru / nom - 1) <= 0.05) and not np.allclose(tru, nom)
    assert np.all(np.abs(plant.true_friction_error.gain) <= 0.05)
    for _ in range(20):
        plant.step()
    assert np.allclose(plant.true_model.armature, ARM7_ARMATURE)   # integration copy is private
    ideal = Arm7Plant(Arm7SimParams.ideal())
    tru = np.array([ideal.true_model.inertias[i].mass for i in range(1, 8)])
    assert np.allclose(tru, nom)


def test_ideal_plant_tracks_and_torque_matches_inverse_dynamics():
    plant = Arm7Plant(Arm7SimParams.ideal(seed=3))
    n = 7000                                           # standstill, transition and motion
    err = np.empty((n, 7))
    e_exact = np.empty((n, 7))
    e_model = np.empty((n, 7))
    moving = np.empty((n, 7), bool)
    q_prev = plant.q.copy()
    for k in range(n):
        q0, dq0 = plant.q.copy(), plant.dq.copy()
        plant.step()
        rn = pin.rnea(plant.true_model, plant.true_data, q0, dq0, plant.ddq)
        # equation of motion holds exactly for the reported truth
        e_exact[k] = plant.tau_joint_meas - (rn + plant.tau_fric_true - plant.tau_ext)
        # ... and with the eq.-15 friction model (smooth sign) within a tolerance
        e_model[k] = plant.tau_joint_meas - (rn + friction_torque(plant.nominal_friction, dq0, eps=1e-3))
        moving[k] = np.abs(dq0) > 0.01
        if k:
            err[k - 1] = q_prev - plant.q_ref
        q_prev = plant.q.copy()
    err = err[: n - 1]
    assert np.sqrt(np.mean(err**2, axis=0)).max() < 5e-4          # rad
    assert np.abs(err).max() < 2e-3
    assert np.abs(e_exact).max() < 1e-8
    assert np.sqrt(np.mean(e_model**2, axis=0)).max() < 0.05       # N m
    assert np.abs(e_model[moving]).max() < 0.01
    assert moving.mean() > 0.3 and (~moving).mean() > 0.1           # both regimes occur
    assert np.allclose(plant.f_ext, 0.0) and np.allclose(plant.tau_ext, 0.0)


@pytest.mark.parametrize("wrench", [[0.0, 0.0, 25.0, 0.0, 0.0, 0.0], [10.0, -15.0, 5.0, 0.0, 0.0, 0.0],
                                    [0.0, 0.0, 0.0, 0.0, 2.0, 0.0], [0.0, 0.0, 0.0, 1.0, -1.0, 2.0]])
def test_wrench_sign_pushes_tcp_along_force(wrench):
    """A wrench ON the robot, with the motors holding only gravity, accelerates the TCP along
    it: the TCP displacement (linear, and rotation vector in base axes) after a few ms is
    (1/2) t^2 J M^-1 J^T f, which has a positive inner product with f."""
    f = np.array(wrench)
    plant = Arm7Plant(Arm7SimParams.ideal(trajectory=TrajectorySpec.hold(), nominal_friction=NO_FRICTION,
                                          wrench=[WrenchSegment(0.0, 1.0, "step", f)]))
    m, d, fid = plant.true_model, plant.true_data, plant.tcp_frame_id
    g = pin.computeGeneralizedGravity(m, d, DEFAULT_Q0).copy()
    pin.framesForwardKinematics(m, d, plant.q)
    X0 = d.oMf[fid].copy()
    J = plant.tcp_jacobian(model="true")
    Minv = np.linalg.inv(pin.crba(m, d, DEFAULT_Q0))
    n = 10
    for _ in range(n):
        q_start = plant.q.copy()
        plant.step(tau_cmd=g)
    pin.framesForwardKinematics(m, d, plant.q)
    X = d.oMf[fid]
    disp = np.concatenate([X.translation - X0.translation, pin.log3(X.rotation @ X0.rotation.T)])
    pred = 0.5 * (n * 1e-3) ** 2 * J @ Minv @ J.T @ f
    assert disp @ f > 0
    assert disp @ pred / (np.linalg.norm(disp) * np.linalg.norm(pred)) > 0.999
    assert np.linalg.norm(disp) == pytest.approx(np.linalg.norm(pred), rel=0.15)
    fo, mo = plant.truth_wrench()
    assert np.allclose(np.concatenate([fo, mo]), f)
    # tau_ext of the last step used J at the step's start pose
    assert np.allclose(plant.tau_ext, plant.tcp_jacobian(q_start, model="true").T @ f, atol=1e-9)


@pytest.mark.parametrize("friction", ["none", "default"])
def test_constant_wrench_at_standstill_is_balanced(friction):
    """Holding a pose, the steady-state change in commanded torque is -J_LWA^T f."""
    f = np.array([12.0, -8.0, 20.0, 1.0, -0.6, 1.5])
    kw = dict(nominal_friction=NO_FRICTION) if friction == "none" else {}
    params = Arm7SimParams.ideal(seed=0, trajectory=TrajectorySpec.hold(),
                                 wrench=[WrenchSegment(0.5, 10.0, "step", f)], **kw)
    plant = Arm7Plant(params)
    res = run(plant, 2500)
    k0, k1 = 489, 2499
    dtau = res["tau"][k1] - res["tau"][k0]
    J = plant.tcp_jacobian(DEFAULT_Q0)
    expected = -J.T @ f                      # motors counteract the environment's push
    assert np.linalg.norm(expected) > 10.0
    if friction == "none":
        assert np.allclose(dtau, expected, atol=1e-6)
        assert np.allclose(res["q_true"][k1], DEFAULT_Q0, atol=1e-8)   # integral action
    else:
        # near standstill the (regularized) stiction still carries part of the load, creeping
        # away slowly; the balance is then exact with the true friction torque included
        band = plant.nominal_friction.c_C + plant.nominal_friction.c_S
        assert np.all(np.abs(dtau - expected) <= band)
        g_diff = (pin.computeGeneralizedGravity(plant.true_model, plant.true_data, res["q_true"][k1 - 1])
                  - pin.computeGeneralizedGravity(plant.true_model, plant.true_data, DEFAULT_Q0))
        assert np.allclose(dtau, expected + res["tau_fric_true"][k1] + g_diff, atol=2e-3)
    # before the load: static gravity hold
    assert np.allclose(res["f_true"][k0], 0.0) and np.allclose(res["f_true"][k1], f)


def test_reproducible_with_seed():
    def make(seed):
        p = Arm7SimParams(seed=seed, robot_seed=1, wrench=default_scenario(3.0, seed),
                          encoder_counts_per_rad=2**20 / (2 * np.pi))
        return run(Arm7Plant(p), 1500)
    a, b, c = make(7), make(7), make(8)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert not np.allclose(a["tau"], c["tau"])
    assert set(a) >= {"t", "q", "dq", "tau", "f_true"}
    assert a["q"].shape == (1500, 7) and a["f_true"].shape == (1500, 6)
    assert np.allclose(a["t"], np.arange(1, 1501) * 1e-3)


def test_noise_and_encoder_quantization():
    cpr = 2**18 / (2 * np.pi)
    std = np.array([0.4, 0.4, 0.25, 0.25, 0.12, 0.1, 0.08])
    p = Arm7SimParams(seed=2, encoder_counts_per_rad=cpr, tau_noise_std=std)
    res = run(Arm7Plant(p), 3000)
    counts = res["q"] * cpr
    assert np.allclose(counts, np.rint(counts), atol=1e-6)
    assert np.abs(res["q"] - res["q_true"]).max() <= 0.5 / cpr + 1e-12
    assert np.allclose(res["dq"][1:], np.diff(res["q"], axis=0) / 1e-3)
    noise = res["tau"] - res["tau_cmd"]
    assert np.allclose(noise.std(axis=0), std, rtol=0.1)
    # without quantization the measurements are the truth
    res = run(Arm7Plant(Arm7SimParams(seed=2)), 200)
    assert np.array_equal(res["q"], res["q_true"]) and np.array_equal(res["dq"], res["dq_true"])


def test_step_with_external_torque_command():
    plant = Arm7Plant(Arm7SimParams.ideal(trajectory=TrajectorySpec.hold()))
    tau = np.linspace(-1.0, 1.0, 7) + pin.computeGeneralizedGravity(plant.true_model, plant.true_data, plant.q)
    plant.step(tau_cmd=tau)
    assert np.allclose(plant.tau_cmd, tau) and np.allclose(plant.tau_joint_meas, tau)
    assert plant.t == pytest.approx(1e-3)


def test_paper_scenarios_selectable_in_config():
    """`sim: {plant: arm7, scenario: paper_torque}` builds the plant with that wrench script; an
    unknown scenario is refused with the names that exist."""
    from pydantic import ValidationError

    from gatewayd.settings import SimSettings
    from gatewayd.sim import SCENARIO_LENGTH_S, make_plant

    sim = SimSettings.model_validate({"plant": "arm7", "scenario": "paper_torque", "seed": 4})
    plant = make_plant(sim)
    expect = paper_torque_scenario(SCENARIO_LENGTH_S, 4)
    got = plant.params.wrench
    assert len(got) == len(expect) and [s.t0 for s in got[:6]] == [s.t0 for s in expect[:6]]
    assert np.array_equal(got[1].wrench6, expect[1].wrench6) and got[1].wrench6[5] != 0.0
    with pytest.raises(ValidationError, match="paper_force"):
        SimSettings.model_validate({"plant": "arm7", "scenario": "paper"})
