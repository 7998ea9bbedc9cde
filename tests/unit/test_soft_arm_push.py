"""The paper's hybrid force-position push (Sec. IV-B, Figs. 5–6) on the soft-arm plant:
``SoftArmPlant.drive`` and ``HybridPush`` with the quasi-static estimator in the loop.

Seeds are fixed and below 1000; bench/soft_arm.py uses seeds ≥ 5000 for its pushes.
"""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from gatewayd.estimators.contact import normal_cdf
from gatewayd.estimators.quasi_static import QuasiStaticEstimator
from gatewayd.sim.soft_arm import HybridPush, HybridPushParams, SoftArmPlant, SoftArmSimParams

DT = 0.01


def _inputs(plant):
    return {"joints": {"q": plant.q_meas, "dq": plant.dq_meas}, "pressures": {"p": plant.pressures}}


def _run(ex: HybridPush, est: QuasiStaticEstimator, until: str = "done"):
    """Close the loop; rows of (t, phase, f_normal, μ_C,ctrl, σ_C,ctrl, decision, moving, f_ref)."""
    detected, mu, rows = False, 0.0, []
    for _ in range(int(math.ceil(ex.duration / ex.dt)) + 1):
        ex.step(detected, mu)
        out = est.step(ex.plant.t, _inputs(ex.plant), True)
        detected, mu = out.contact.contact, out.extra["mu_c"]["ctrl"]
        rows.append((ex.t, ex.phase, ex.f_normal, mu, out.extra["sigma_c"]["ctrl"], detected,
                     out.extra["moving"], ex.f_ref))
        if ex.phase == until:
            break
    return rows


def _ctrl_estimator():
    return QuasiStaticEstimator.default("ctrl", ctrl_direction=[0.0, 0.0, -1.0], publish="ctrl")


def test_drive_follows_the_given_path_and_force():
    """drive(): the true q, q̇ and force of the step are the given ones; with no deviations the
    estimator recovers the force; q̇ above the threshold makes the plant 'moving'."""
    plant = SoftArmPlant(SoftArmSimParams(seed=3, dt=DT, deviation="zero", scenario="free"))
    q = plant.random_pose()[plant.paper_of_model]
    f = np.array([1.0, -2.0, 0.5])
    plant.drive(q, np.zeros(7), f, contact_id=7)
    np.testing.assert_allclose(plant.q, q)
    np.testing.assert_allclose(plant.f_true, f)
    assert plant.contact_id == 7 and not plant.moving and plant.t == pytest.approx(DT)
    est = QuasiStaticEstimator.default("e")
    out = est.step(plant.t, _inputs(plant), True)
    np.testing.assert_allclose(out.wrench.force, f, atol=0.05)
    plant.drive(q, np.full(7, 0.05), None)
    assert plant.moving and plant.contact_id == -1 and not plant.f_true.any()


def test_push_geometry_and_force_ramp():
    """Tool down, TCP on a straight line along z^T with the orientation held; contact when the
    reference reaches the surface (settle + ramp_in/2 + gap/v), then F = k·(s_d − s_c) grows at
    k·v while the blocked arm rests; the force on the robot is along −z^T."""
    hp = HybridPushParams()
    ex = HybridPush(5, dt=DT, params=hp, deviation="zero")
    assert -ex.axis[2] >= math.cos(math.radians(ex.plant.params.push_cone_deg))
    rows = []
    never = False
    while ex.t < hp.settle_s + hp.ramp_in_s / 2 + hp.gap / hp.approach_speed + 3.0:
        ex.step(never, 0.0)
        rows.append((ex.t, ex.f_normal, ex.plant.moving, ex.ik_residual))
    t_c = hp.settle_s + hp.ramp_in_s / 2 + hp.gap / hp.approach_speed
    assert ex.t_contact == pytest.approx(t_c, abs=2 * DT)
    assert max(r[3] for r in rows) < 1e-3
    pin.framesForwardKinematics(ex.plant.model, ex._data, ex.plant.q)
    T = ex._data.oMf[ex.plant.tcp_frame_id]
    np.testing.assert_allclose(T.translation, ex.x0 + hp.gap * ex.axis, atol=1e-3)
    np.testing.assert_allclose(T.rotation, ex.R0, atol=1e-2)
    t = np.array([r[0] for r in rows])
    f = np.array([r[1] for r in rows])
    late = t > t_c + 0.5
    rate = np.polyfit(t[late], f[late], 1)[0]
    assert rate == pytest.approx(hp.stiffness * hp.approach_speed, rel=1e-6)
    np.testing.assert_allclose(ex.plant.f_true, -ex.f_normal * ex.axis)
    assert not ex.plant.moving            # blocked by the object: at rest, Σ_stat (eq. 17)
    assert ex.phase == "approach" and ex.t_switch is None     # no detection fed back: no switch


def test_detection_at_the_model_level_without_deviations():
    """No deviations: P_C,ctrl = Φ(μ/σ) with μ ≈ F, so the decision comes when F ≈ Φ⁻¹(0.9973)·
    σ_C,ctrl = 2.78 σ_C,ctrl, i.e. a delay of that force over k·v; then the integral force loop
    on μ_C,ctrl tracks every reference step."""
    hp = HybridPushParams()
    ex = HybridPush(6, dt=DT, params=hp, deviation="zero")
    rows = _run(ex, _ctrl_estimator())
    assert ex.t_switch is not None and ex.t_switch > ex.t_contact
    k = next(i for i, r in enumerate(rows) if r[5])
    f_det, sigma_det = rows[k][2], rows[k][4]
    z = 2.78
    assert normal_cdf(z) == pytest.approx(0.9973, abs=1e-4)
    assert f_det == pytest.approx(z * sigma_det, abs=3 * hp.stiffness * hp.approach_speed * DT + 0.02)
    assert rows[k][0] - ex.t_contact == pytest.approx(f_det / (hp.stiffness * hp.approach_speed), abs=2 * DT)
    force = [r for r in rows if r[1] == "force"]
    for j, ref in enumerate(hp.force_ref):
        tail = [r for r in force if j * hp.force_ref_s + 5.0 <= r[0] - ex.t_switch < (j + 1) * hp.force_ref_s]
        assert tail and max(abs(r[2] - ref) for r in tail) < 0.05, (ref, tail[-1][2])
    assert ex.phase == "done"


@pytest.mark.parametrize("seed", [7, 8])
def test_push_with_model_deviations(seed):
    """Deviations following the model: the decision comes after contact (no false switch in the
    approach), μ_C,ctrl is positive for the push, and the force loop holds F near the reference
    with the estimate within its 3σ_C,ctrl."""
    ex = HybridPush(seed, dt=DT, deviation="model")
    rows = _run(ex, _ctrl_estimator())
    assert ex.t_contact is not None and ex.t_switch is not None and ex.t_switch > ex.t_contact
    force = [r for r in rows if r[1] == "force"]
    assert all(r[3] > 0 for r in force)
    assert all(abs(r[3] - r[2]) <= 3 * r[4] for r in force)
    assert np.mean([not r[6] for r in force]) > 0.95          # the arm rests in contact
