#!/usr/bin/env python3
"""What per-joint bias states buy the arm7 Kalman wrench filter (issue 13: the mixed scenarios).

The filter of ``estimators.kalman`` (Wahrburg et al., eqs. 5–13) carries the friction- and
model-error of each joint as zero-mean noise (Q_c,p, eq. 16). An off-model robot leaves a
pose-dependent torque bias in the momentum residual (an inertia error shows up as a gravity
error that changes slowly with the pose), which that noise model cannot carry. This study adds
the bias to the state, a first-order Gauss–Markov process per joint:

    x = [p; f; b],   ṗ = u + Jᵀ f + b + w_p,   ḟ = −a_f f + w_f,   ḃ = −a_b b + w_b
    w_b ~ N(0, Q_c,b),  Q_c,b = 2 a_b σ_b²   (stationary std σ_b, correlation time τ_b = 1/a_b)

and discretizes it in closed form like (11): A_k's p-row gains g₁(a_b)·I, its b-block e(a_b)·I,
and Q_k the blocks c₃(a_b)·Q_c,b (pp), c₂(a_b)·Q_c,b (pb), c₁(a_b)·Q_c,b (bb) beside the
wrench's (``kalman.gauss_markov_coefficients``; f and b are independent). The measurement stays
y = p (C = [I, 0, 0]) and the output f̂ = [0, I, 0] x̂ with its covariance block.

Protocol (``bench/kalman_vs_gmo.py``'s functions and seeds, an off-model robot):

1. the model identified and the noise calibrated on the free-motion runs, kf's Q_f and wrench
   model tuned on the tuning runs, exactly as the main bench does;
2. (σ_b, τ_b) of the bias states by a grid on the same tuning runs, with kf's tuned Q_f and τ_f
   (the same objective J = RMS_F/RMS(F_true) + RMS_T/RMS(T_true));
3. κ of each filter on the κ runs (mean NEES of its own Σ over 6);
4. both filters on the held-out mixed-scenario runs — RMS errors and the mean NEES of κ·Σ in the
   main bench's error-breakdown classes (with joint 2, 4 or 6 still a wrench direction is seen
   by no moving joint) — and on the paper-protocol runs.

``--standstill`` gives the stiction variant: b_j exists only while joint j stands still (below
its β) — a new unknown N(0, σ_b²) at each stop, constant while the joint stays, dropped when it
moves again (the moving friction is eq. 15's). The information a stuck joint gives about the
wrench is then discounted by its unknown stiction: the covariance follows what the moving
joints observe.

Prints; never asserts. About 10 min on the shared 2-core machine (``--quick``: 3 min).

    .venv/bin/python bench/kalman_bias_states.py [--seed-offset 10000] [--robot-seed 11] [--quick]
"""
from __future__ import annotations

import argparse
import itertools
import math
import os
import sys
import time
from pathlib import Path

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "bench"):
    if str(_p) not in sys.path:      # pragma: no cover - run as a script from anywhere
        sys.path.insert(0, str(_p))

import kalman_vs_gmo as B  # noqa: E402

from gatewayd.estimators.base import SetupContext  # noqa: E402
from gatewayd.estimators.free_motion import calibrate_free_motion  # noqa: E402
from gatewayd.estimators.kalman import KalmanParams, KalmanWrenchEstimator, gauss_markov_coefficients  # noqa: E402
from gatewayd.settings import load_settings  # noqa: E402
from gatewayd.sim.arm7 import default_scenario, free_motion_scenario, load_arm7_model  # noqa: E402
from gatewayd.sim.measure import DriveArrays  # noqa: E402

SIGMA_B_GRID = [0.03, 0.1, 0.3, 1.0]        # N·m, stationary std of each joint's bias
TAU_B_GRID = [0.3, 1.0, 3.0, 10.0]          # s, its correlation time
STICTION_GRID = [0.1, 0.3, 1.0, 3.0]        # N·m, --standstill: std of a stopped joint's stiction


def with_bias(A: np.ndarray, Q: np.ndarray, a_b: float, Qc_b: np.ndarray, T: float,
              A2: np.ndarray, Q2: np.ndarray) -> None:
    """A_k, Q_k of [p; f; b] (into A2, Q2) from those of [p; f] (eq. 11) and the bias blocks:
    b enters ṗ with I, so its blocks are the wrench's with Jᵀ = I and rate a_b."""
    D, N = A.shape[0], Qc_b.size
    A2[:D, :D] = A
    Q2[:D, :D] = Q
    g1, e, c1, c2, c3 = gauss_markov_coefficients(a_b, T)
    i = np.arange(N)
    A2[i, D + i] = g1                                           # ṗ ∋ b
    A2[D + i, D + i] = e
    Q2[i, i] += c3 * Qc_b
    Q2[i, D + i] = Q2[D + i, i] = c2 * Qc_b
    Q2[D + i, D + i] = c1 * Qc_b


class JointBiasKalman(KalmanWrenchEstimator):
    """The Kalman wrench filter with per-joint Gauss–Markov bias states (module docstring).

    A study estimator (numpy only, not a daemon plugin): it reuses the parent's terms, noise
    model (16), measurement covariance (13) and the closed-form [p; f] discretization (11), and
    embeds them in the 2N + n state."""

    def __init__(self, *args, sigma_b: float | np.ndarray, tau_b: float, standstill: bool = False, **kw):
        super().__init__(*args, **kw)
        N, n = self.N, self.n_ext
        D2 = 2 * N + n
        self.standstill = standstill
        self.sb2 = np.broadcast_to(np.asarray(sigma_b, float), (N,)) ** 2
        self.ab = 1.0 / float(tau_b)
        self.Qc_b = 2.0 * self.ab * self.sb2                    # stationary variance Q_c,b/(2 a_b) = σ_b²
        self.x2, self.P2 = np.zeros(D2), np.zeros((D2, D2))
        self.A2, self.Q2 = np.eye(D2), np.zeros((D2, D2))
        self.still = np.zeros(N, bool)                          # joints below β at the previous sample
        self.kernel = "numpy"
        self._reset_state()

    def _stiction_switch(self) -> None:
        """``standstill``: b_j is the stiction of a joint that stands still — a new unknown
        N(0, σ_b²) when the joint stops (its covariance row reset), gone when it moves again
        (b_j = 0, its row and column of P zeroed; moving friction is eq. 15's)."""
        N, n = self.N, self.n_ext
        still = np.abs(self.terms.dq) < self.beta
        for j in np.flatnonzero(still != self.still):
            k = N + n + j
            self.x2[k] = 0.0
            self.P2[k, :] = 0.0
            self.P2[:, k] = 0.0
            if still[j]:
                self.P2[k, k] = self.sb2[j]
        self.still[:] = still

    def _reset_state(self) -> None:
        super()._reset_state()
        if hasattr(self, "x2"):
            N, n = self.N, self.n_ext
            self.x2[:] = 0.0
            self.P2[:] = 0.0
            self.P2[N:N + n, N:N + n] = np.diag(self.P0_f)
            self.P2[N + n:, N + n:] = np.diag(self.sb2)

    def _initialise(self) -> None:
        N = self.N
        self._reset_state()
        self.x2[:N] = self.terms.p
        self.P2[:N, :N] = self._measurement_cov(self.T0, self.R)
        if self.standstill:
            self.P2[N + self.n_ext:, N + self.n_ext:] = 0.0
            self.still[:] = False
            self._stiction_switch()

    def _reanchor(self, T: float) -> None:
        N = self.N
        self.x2[:N] = self.terms.p
        self.P2[:N, :] = 0.0
        self.P2[:, :N] = 0.0
        self.P2[:N, :N] = self._measurement_cov(self.T0, self.R)

    def _advance(self, T: float) -> dict:
        N = self.N
        x, P, A2, Q2 = self.x2, self.P2, self.A2, self.Q2
        A, Q = self.discretize(self.JT_prev, self.sigma2_p_prev * self.T0, self.Qc_f, T)   # (16), (11)
        if self.standstill:                 # b constant while the joint stays still, none while it moves
            with_bias(A, Q, 0.0, np.zeros(N), T, A2, Q2)
        else:
            with_bias(A, Q, self.ab, self.Qc_b, T, A2, Q2)
        xm = A2 @ x                                             # (10a)
        xm[:N] += T * self.u_prev
        Pm = A2 @ P @ A2.T + Q2
        S = Pm[:N, :N] + self._measurement_cov(T, self.R)       # (11b), (13)
        nu = self.terms.p - xm[:N]
        cho = scipy.linalg.cho_factor(S)
        KT = scipy.linalg.cho_solve(cho, Pm[:N, :])             # Kᵀ = S⁻¹ C P⁻
        x[:] = xm + KT.T @ nu
        P[:] = Pm - KT.T @ Pm[:N, :]
        P[:] = 0.5 * (P + P.T)
        self.nis = float(nu @ scipy.linalg.cho_solve(cho, nu))
        if self.standstill:
            self._stiction_switch()         # (for the next prediction, like σ² of eq. 16)
        return {"dt": T, "nis": self.nis}

    def _estimate(self):
        N, n = self.N, self.n_ext
        return self.x2[N:N + n], self.P2[N:N + n, N:N + n]      # (12)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed-offset", type=int, default=10000, metavar="N")
    ap.add_argument("--robot-seed", type=int, default=11)
    ap.add_argument("--inertia-mismatch", type=float, default=0.15)
    ap.add_argument("--friction-error", type=float, nargs=2, default=(0.30, 0.30), metavar=("GAIN", "QUAD"))
    ap.add_argument("--quick", action="store_true", help="the main bench's --quick plan, a smaller grid")
    ap.add_argument("--standstill", action="store_true",
                    help="bias states for the stiction of joints that stand still only (JointBiasKalman)")
    args = ap.parse_args(argv)
    plan = {k: ([s + args.seed_offset for s in seeds], dur)
            for k, (seeds, dur) in (B.QUICK if args.quick else B.FULL).items()}
    B.SIM_KW.update(robot_seed=args.robot_seed, inertia_mismatch=args.inertia_mismatch,
                    friction_gain_error=args.friction_error[0], friction_quad_error=args.friction_error[1])
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    nodes = load_settings(B.CONFIG).sources[0].params.nodes
    drives = DriveArrays(nodes)
    names = tuple(n.name for n in nodes)
    setup = SetupContext(robot="arm7", config_dir=str(B.CONFIG.parent), joint_names=names, cycle_period_s=B.DT)
    print(f"arm7 Kalman filter with per-joint bias states vs without: {B.SIM_KW}, seed offset {args.seed_offset}")

    seeds, dur = plan["calibration"]
    cal = [B.simulate(s, dur, free_motion_scenario, drives) for s in seeds]
    fm = calibrate_free_motion(cal, load_arm7_model(), B.nominal_friction(), joint_names=names)
    base = B.base_params(fm)
    del cal
    seeds, dur = plan["tuning"]
    tune = [B.simulate(s, dur, default_scenario, drives) for s in seeds]
    Q_f, _ = B.tune_kalman(base, tune, setup, args.quick, lambda m: None)
    kfp = B.estimator_params("kalman", base, Q_f)
    log(f"calibrated; kf tuned: Q_f {kfp['Q_f']}, τ_f {kfp.get('wrench_time_constant_s')}")

    def kf(d):
        return B.run_estimator(B.make_estimator("kf", "kalman", kfp, setup), d)

    def biased(sigma_b, tau_b: float):
        params = KalmanParams.model_validate(kfp)
        return lambda d: B.run_estimator(_bias_estimator(params, setup, sigma_b, tau_b, args.standstill), d)

    def J(fn) -> dict:
        return B.rms_from_sums([B.error_sums(d, fn(d)) for d in tune])

    s = J(kf)
    log(f"tuning runs, kf: J {s['J']:.4f} (RMS F {s['rms_F']:.3f} N, T {s['rms_T']:.3f} N·m)")
    if args.standstill:
        grid = [(sb, 1.0) for sb in ([0.3, 1.0] if args.quick else STICTION_GRID)]
    else:
        grid = (itertools.product([0.1, 1.0], [0.3, 3.0]) if args.quick
                else itertools.product(SIGMA_B_GRID, TAU_B_GRID))
    best = None
    for sb, tb in grid:
        s = J(biased(sb, tb))
        log(f"  bias σ_b {sb:5.3g} N·m" + ("" if args.standstill else f", τ_b {tb:5.3g} s")
            + f": J {s['J']:.4f} (RMS F {s['rms_F']:.3f}, T {s['rms_T']:.3f})")
        if best is None or s["J"] < best[0]:
            best = (s["J"], sb, tb)
    _, sb, tb = best
    log(f"bias states tuned: σ_b {sb:g} N·m, τ_b {tb:g} s")

    filters = [("kf", kf), ("tuned", biased(sb, tb))]
    if args.standstill:             # σ_b of joint j = its calibrated standstill σ (the stiction's spread)
        sigma_still = np.sqrt(np.asarray(base["Q_p_standstill"], float))
        filters.append(("σ_still", biased(sigma_still, 1.0)))
        log("σ_still (calibration): " + np.array2string(sigma_still, precision=3) + " N·m")
    # κ of each filter on the main bench's κ runs (mean NEES of its own Σ over 6), so that the
    # class NEES below compare covariances scaled alike
    seeds, dur = plan["kappa"]
    kruns = [B.simulate(s, dur, default_scenario, drives) for s in seeds]
    kappa = {label: B.covariance_scale(kruns, [fn(d) for d in kruns]) for label, fn in filters}
    del kruns
    log("κ: " + ", ".join(f"{k} {v:.4g}" for k, v in kappa.items()))
    seeds, dur = plan["evaluation"]
    ev = [B.simulate(s, dur, default_scenario, drives) for s in seeds]
    beta = np.asarray(base["beta"], float)
    out = {}
    for label, fn in filters:
        parts = {k: np.zeros(4) for k in B.BREAKDOWN}
        sums, ne = [], []
        for d in ev:
            res = fn(d)
            res["C"] *= kappa[label]
            sums.append(B.error_sums(d, res))
            ne.append(B.nees(d, res))
            for k, v in B.breakdown_sums(d, res, beta).items():
                parts[k] += v
        m = B.rms_from_sums(sums)
        n_all = sum(s["n"] for s in sums)
        out[label] = [(1.0, m["rms_F"], m["rms_T"], float(np.concatenate(ne).mean()))] + [
            (v[0] / n_all, math.sqrt(v[1] / v[0]), math.sqrt(v[2] / v[0]), v[3] / v[0]) if v[0] else None
            for v in parts.values()]
    print()
    print(f"held-out mixed scenarios ({len(ev)} × {dur:g} s): RMS force / torque error (N, N·m) and the mean NEES "
          "of κ·Σ, per class;\nfilters: " + ", ".join(
              f"{label} (κ {kappa[label]:.3g})" for label, _ in filters))
    labels = [label for label, _ in filters]
    print(f"{'class':26s} {'time':>5s} | " + " ".join(f"{'F ' + lb:>10s}" for lb in labels) + " | "
          + " ".join(f"{'T ' + lb:>10s}" for lb in labels) + " | " + " ".join(f"{'NEES ' + lb:>12s}" for lb in labels))
    for i, k in enumerate(("all",) + B.BREAKDOWN):
        rows = [out[lb][i] for lb in labels]
        if rows[0] is None:
            continue
        print(f"{k:26s} {rows[0][0]:5.2f} | " + " ".join(f"{r[1]:10.3f}" for r in rows) + " | "
              + " ".join(f"{r[2]:10.3f}" for r in rows) + " | " + " ".join(f"{r[3]:12.3g}" for r in rows))
    del ev
    print()
    print("held-out paper protocol: RMS error of the experiment's component (all forces / torques)")
    for exp, (scenario, axis, comp) in B.PROTOCOL.items():
        seeds, dur = plan[exp]
        runs = [B.simulate(s, dur, scenario, drives) for s in seeds]
        for label, fn in filters:
            e = np.sum([B.protocol_errors(d, fn(d), axis) for d in runs], axis=0)
            print(f"  {exp:12s} {label:8s} {comp} {math.sqrt(e[1] / e[0]):.4f}  "
                  f"(‖F‖ {math.sqrt(e[2] / e[0]):.3f} N, ‖T‖ {math.sqrt(e[3] / e[0]):.4f} N·m)")
    return 0


def _bias_estimator(params: KalmanParams, setup: SetupContext, sigma_b, tau_b: float,
                    standstill: bool) -> JointBiasKalman:
    from gatewayd.estimators.dynamics import input_index_for, robot_model
    model = robot_model(params, setup.config_dir)
    return JointBiasKalman("kf_bias", model, params, cycle_period_s=setup.cycle_period_s,
                           input_index=input_index_for(model, setup.joint_names), sigma_b=sigma_b, tau_b=tau_b,
                           standstill=standstill)


if __name__ == "__main__":
    sys.exit(main())
