"""The per-joint bias-state study filter of bench/kalman_bias_states.py: its discretization
against the Van Loan matrix exponentials, its limit without bias, and a bias it must find."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from test_kalman import FRICTION, NOISE, T_S, means, run, simulate

from gatewayd.estimators.kalman import (ClosedFormDiscretization, KalmanWrenchEstimator,
                                        continuous_model, discretize_expm)
from gatewayd.estimators.model import build_serial_arm

_BENCH = Path(__file__).resolve().parents[2] / "bench"
sys.path.insert(0, str(_BENCH))
_spec = importlib.util.spec_from_file_location("kalman_bias_states", _BENCH / "kalman_bias_states.py")
S = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(S)


@pytest.fixture(scope="module")
def arm():
    return build_serial_arm(7)


@pytest.mark.parametrize("a_f, a_b, T", [(0.0, 1.0, 1e-3), (3.1, 0.1, 1e-3), (0.0, 3.3, 5e-3)])
def test_bias_discretization_matches_van_loan(a_f, a_b, T):
    rng = np.random.default_rng(5)
    N, n = 7, 6
    JT = rng.normal(size=(N, n))
    Qc_p, Qc_f, Qc_b = rng.uniform(1e-4, 1e-1, N), rng.uniform(1e-2, 1e2, n), rng.uniform(1e-3, 1.0, N)
    disc = ClosedFormDiscretization(N, n, a_f)
    A, Q = disc(JT, Qc_p, Qc_f, T)
    D2 = 2 * N + n
    A2, Q2 = np.eye(D2), np.zeros((D2, D2))
    S.with_bias(A, Q, a_b, Qc_b, T, A2, Q2)
    # the continuous model of [p; f; b]: b enters ṗ as a wrench with Jᵀ = I and rate a_b
    A_c, B_c, Q_c = continuous_model(np.hstack([JT, np.eye(N)]), Qc_p, np.concatenate([Qc_f, Qc_b]))
    A_c[N:N + n, N:N + n] = -a_f * np.eye(n)
    A_c[N + n:, N + n:] = -a_b * np.eye(N)
    Ae, _, Qe = discretize_expm(A_c, B_c, Q_c, T)
    assert np.abs(A2 - Ae).max() < 1e-10
    assert np.abs(Q2 - Qe).max() < 1e-9 * np.abs(Qe).max()


def _bias_filter(model, sigma_b, tau_b, standstill=False, **kw):
    params = KalmanWrenchEstimator.params_model(friction=FRICTION, **{**NOISE, **kw})
    return S.JointBiasKalman("kf_bias", model, params, T_S, sigma_b=sigma_b, tau_b=tau_b,
                             standstill=standstill)


def test_without_bias_it_is_the_kalman_filter(arm):
    sim = simulate(arm, [10.0, -15.0, 8.0, 1.0, -2.0, 1.5], seed=3, duration=1.0)
    plain = means(run(KalmanWrenchEstimator("kf", arm, KalmanWrenchEstimator.params_model(
        friction=FRICTION, Q_f=1.0, **NOISE), T_S), sim))
    biased = means(run(_bias_filter(arm, 1e-6, 1.0, Q_f=1.0), sim))
    assert np.abs(biased - plain).max() < 1e-4 * np.abs(plain).max()


def test_a_constant_joint_bias_goes_to_the_bias_state(arm):
    """A torque offset on one joint and no wrench: the plain filter shows it as a wrench, the
    bias filter (σ_b wide enough) puts it into b (−δ: the model's input is δ too large)."""
    sim = simulate(arm, np.zeros(6), seed=4, duration=4.0)
    delta = 0.8
    sim.tau[:, 2] += delta
    plain = means(run(KalmanWrenchEstimator("kf", arm, KalmanWrenchEstimator.params_model(
        friction=FRICTION, Q_f=1.0, **NOISE), T_S), sim))
    est = _bias_filter(arm, 1.0, 100.0, Q_f=1.0)
    biased = means(run(est, sim))
    N = arm.nv
    b = est.x2[N + 6:]
    assert b[2] == pytest.approx(-delta, abs=0.1)
    assert np.abs(np.delete(b, 2)).max() < 0.1
    tail = slice(-1000, None)
    assert np.linalg.norm(biased[tail], axis=1).mean() < 0.3 * np.linalg.norm(plain[tail], axis=1).mean()


def test_stiction_states_exist_only_while_a_joint_stands_still(arm):
    """``standstill``: each joint that stops gets a fresh stiction state N(0, σ_b²); the first
    sample that sees it move again removes it (state 0, no covariance left)."""
    still = simulate(arm, np.zeros(6), static=True, seed=5, duration=0.3)
    moving = simulate(arm, np.zeros(6), seed=6, duration=0.05)
    moving.t = still.t[-1] + T_S * (1 + np.arange(moving.t.size))
    est = _bias_filter(arm, 0.5, 1.0, Q_f=1.0, standstill=True)
    N = arm.nv
    b = slice(N + 6, None)
    run(est, still)
    assert est.still.all()
    var = np.diag(est.P2)[b]
    assert np.all(var > 0.0) and np.all(var <= 0.25 + 1e-12)   # σ_b², lowered by what was seen
    run(est, moving)
    assert not est.still.any()
    assert np.all(est.x2[b] == 0.0) and np.all(est.P2[b, :] == 0.0) and np.all(est.P2[:, b] == 0.0)
