"""Contact probability (Pilch et al. eqs. 10–18) and the hysteresis detector."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gatewayd.estimators.base import ON_ROBOT, GaussianWrench
from gatewayd.estimators.contact import (ContactDetector, ContactParams, normal_cdf,
                                         p_contact_estimated, p_contact_known)

N_SAMPLES = 400_000


def _random_gaussian(rng: np.random.Generator, scale_mu: float):
    mu = rng.normal(size=3) * scale_mu
    L = rng.normal(size=(3, 3))
    Sigma = L @ L.T + 0.1 * np.eye(3)
    return mu, Sigma


def _binomial_tol(p: float, n: int) -> float:
    return 5.0 * math.sqrt(max(p * (1 - p), 1.0 / n) / n) + 1e-12


@pytest.mark.parametrize("seed", range(6))
def test_estimated_direction_matches_monte_carlo(seed):
    """P_C = P(ûᵀF > 0) with û = μ/‖μ‖ fixed, F ~ N(μ, Σ) (eqs. 10–14)."""
    rng = np.random.default_rng(seed)
    mu, Sigma = _random_gaussian(rng, scale_mu=[0.3, 1.0, 2.0, 0.5, 1.5, 3.0][seed])
    proj = p_contact_estimated(mu, Sigma)
    F = rng.multivariate_normal(mu, Sigma, size=N_SAMPLES)
    u = mu / np.linalg.norm(mu)
    p_mc = float(np.mean(F @ u > 0.0))
    assert abs(proj.p - p_mc) < _binomial_tol(proj.p, N_SAMPLES)
    # the projected moments are those of ûᵀF (eqs. 11, 12)
    assert proj.mu_C == pytest.approx(np.linalg.norm(mu))
    assert proj.sigma_C == pytest.approx(np.std(F @ u), rel=0.01)
    np.testing.assert_allclose(proj.direction, u)
    assert proj.p >= 0.5


@pytest.mark.parametrize("seed", range(6))
def test_known_direction_matches_monte_carlo(seed):
    """P_C,ctrl = P(dᵀF > 0) for a fixed d, also when dᵀμ < 0 (eqs. 16–18)."""
    rng = np.random.default_rng(100 + seed)
    mu, Sigma = _random_gaussian(rng, scale_mu=1.0)
    d = rng.normal(size=3) * 2.0          # not normalised on purpose
    proj = p_contact_known(mu, Sigma, d)
    F = rng.multivariate_normal(mu, Sigma, size=N_SAMPLES)
    p_mc = float(np.mean(F @ d > 0.0))
    assert abs(proj.p - p_mc) < _binomial_tol(proj.p, N_SAMPLES)
    np.testing.assert_allclose(np.linalg.norm(proj.direction), 1.0)


def test_pilch_eq18_push_along_minus_z():
    """Eq. (18) integrates below 0 for a push along −z: that is d = −z here."""
    mu = np.array([0.0, 0.0, -6.0])
    Sigma = np.diag([1.0, 1.0, 4.0])
    proj = p_contact_known(mu, Sigma, [0.0, 0.0, -1.0])
    assert proj.p == pytest.approx(normal_cdf(3.0))          # μ_C = 6 = 3σ_C
    assert proj.mu_C == pytest.approx(6.0)
    assert proj.sigma_C == pytest.approx(2.0)


def test_edge_cases():
    S = np.eye(3)
    zero = p_contact_estimated(np.zeros(3), S)
    assert zero.p == 0.5 and zero.direction is None
    exact = p_contact_estimated(np.array([1.0, 0, 0]), np.zeros((3, 3)))
    assert exact.p == 1.0
    assert p_contact_known(np.array([-1.0, 0, 0]), np.zeros((3, 3)), [1, 0, 0]).p == 0.0
    with pytest.raises(ValueError):
        p_contact_known(np.ones(3), S, [0, 0, 0])
    # threshold 0.9973 ↔ μ_C ≈ 2.78 σ_C; the literal "2·P" reading would be 2 P_C − 1
    assert normal_cdf(2.78) == pytest.approx(0.9973, abs=1e-4)


def test_hysteresis_no_chatter():
    det = ContactDetector(threshold=0.9973, release=0.95)
    S = np.eye(3)
    # μ_C/σ_C oscillating between 2.0σ (P≈0.977) and 3.2σ (P≈0.9993): crosses the threshold
    # every cycle but never the release level
    k = np.arange(400)
    levels = 2.6 + 0.6 * np.sin(2 * np.pi * k / 25)
    decisions = []
    for lv in levels:
        decisions.append(det.update(np.array([lv, 0.0, 0.0]), S).contact)
    decisions = np.array(decisions)
    first = int(np.argmax(decisions))
    assert decisions[first:].all(), "once in contact it must stay while P_C ≥ release"
    assert np.count_nonzero(np.diff(decisions.astype(int))) == 1
    # without hysteresis the same signal chatters
    raw = np.array([normal_cdf(lv) >= 0.9973 for lv in levels])
    assert np.count_nonzero(np.diff(raw.astype(int))) > 10
    # leaving below the release level
    out = det.update(np.array([1.0, 0.0, 0.0]), S)          # P = Φ(1) ≈ 0.84 < 0.95
    assert not out.contact
    assert det.update(np.array([2.5, 0.0, 0.0]), S).contact is False   # 0.9938 < threshold


def test_min_force_and_release_force():
    det = ContactDetector(threshold=0.99, release=0.9, min_force=5.0, release_force=3.0)
    tiny_cov = np.eye(3) * 1e-4
    assert not det.update(np.array([0.0, 2.0, 0.0]), tiny_cov).contact    # certain but small
    assert det.update(np.array([0.0, 6.0, 0.0]), tiny_cov).contact
    assert det.update(np.array([0.0, 4.0, 0.0]), tiny_cov).contact        # above release_force
    assert not det.update(np.array([0.0, 2.9, 0.0]), tiny_cov).contact


def test_known_direction_detector_and_invalid_hold():
    det = ContactDetector.from_params(ContactParams(direction=[0, 0, 2.0]))
    S = np.eye(3) * 0.25
    est = det.update(np.array([5.0, 0.0, 2.0]), S)           # dᵀμ = 2 = 4σ
    assert est.contact and est.p_contact == pytest.approx(normal_cdf(4.0))
    np.testing.assert_allclose(est.direction, [0, 0, 1])
    held = det.update(np.zeros(3), S, valid=False)
    assert held.valid is False and held.contact is True       # decision held, flagged invalid
    det.reset()
    assert det.update(np.zeros(3), S).contact is False


def test_update_wrench_uses_force_block():
    cov = np.eye(6) * 100.0
    cov[:3, :3] = np.eye(3) * 0.01
    w = GaussianWrench(0.0, "tcp", ON_ROBOT, np.array([1.0, 0, 0]), np.zeros(3), cov, True)
    est = ContactDetector().update_wrench(w)
    assert est.contact and est.p_contact > 0.9999


def test_params_validation():
    with pytest.raises(ValueError):
        ContactParams(threshold=0.9, release=0.95)
    with pytest.raises(ValueError):
        ContactParams(direction=[0, 0])
    with pytest.raises(ValueError):
        ContactParams(unknown=1)
    p = ContactParams(threshold=0.9)
    assert ContactDetector.from_params(p).release == 0.9      # default min(0.95, threshold)


def test_force_level_is_the_probability_of_exceeding_it():
    """P_C with F0: P(dᵀF > F0), by Monte-Carlo sampling of the Gaussian."""
    from gatewayd.estimators.contact import p_contact_estimated, p_contact_known
    rng = np.random.default_rng(5)
    mu = np.array([3.0, -2.0, 4.0])
    A = rng.normal(size=(3, 3))
    Sigma = A @ A.T + 0.5 * np.eye(3)
    F = rng.multivariate_normal(mu, Sigma, size=400_000)
    for level in (0.0, 2.0, 5.0):
        proj = p_contact_estimated(mu, Sigma, level)
        assert abs(np.mean(F @ proj.direction > level) - proj.p) < 3e-3
        d = np.array([0.0, 0.0, 1.0])
        assert abs(np.mean(F @ d > level) - p_contact_known(mu, Sigma, d, level).p) < 3e-3
