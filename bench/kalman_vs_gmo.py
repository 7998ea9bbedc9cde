#!/usr/bin/env python3
"""Kalman wrench estimator vs generalized momentum observers on simulated arm7 data (SPEC §6).

Mirrors the experimental comparison of Wahrburg et al. (Sec. III-D) on the arm7 simulator
(gatewayd.sim.arm7: ±5 % inertia mismatch, joint- and speed-dependent friction-model error,
current noise), seen through the daemon's data path (gatewayd.sim.measure.drive_measurements:
encoder increments, velocity differentiated over SYNC periods, current in drive units).
All runs use one physical robot (``ROBOT_SEED``); runs differ by their ``seed``.  The joint
reference is the simulator's default TrajectorySpec with staggered standstill windows (at most
two joints stopped at a time, as in a manipulation task that keeps moving during contact);
``--synchronous-standstill`` restores the old warp that stops all seven joints together for
1.5 s of every 6.5 s (there every joint sits in its stiction band and the friction is
unobservable from the currents).

1. Calibration (paper III-B): free-motion runs (``free_motion_scenario``) →
   ``estimators.free_motion.calibrate_free_motion``, the function ``gatewayd calibrate`` runs on
   logs: the dynamic model identified (link parameters with pinocchio's regressor, physically
   consistent, armature, eq. 15 friction; prior: the URDF + ARM7_ARMATURE and
   FrictionParams.arm7_nominal), then the noise per run with that model, β per joint = median of
   the runs' change points, the variances re-estimated with that β and pooled over the runs.
   ``--no-identify`` keeps the URDF model (the calibration before model identification).
   Its warnings, and tuned knobs at the edge of their search range, are printed as flags.
2. Tuning (paper III-B3): wrench runs (``default_scenario``, their own seeds): Q_f of the
   Kalman filter (force and torque level) and its wrench model (random walk, eq. 6, or
   Gauss–Markov with a tuned τ_f) and K_O of each momentum observer by a small
   coordinate grid search minimising J = RMS_F / RMS(F_true) + RMS_T / RMS(T_true) on the
   tuning runs only (``--tuning-set mixed+protocol``: and paper-protocol runs of their own seeds,
   pooled into the same J); a Kalman candidate whose held forces (the median over the tuning
   runs' steps and trapezoid plateaus, the protocol's contacts among them) fall below HELD_MIN
   is penalised. Then, per estimator and on runs of their own (``kappa`` seeds), the output covariance scale
   κ (``covariance_scale``: mean NEES of the estimator's own covariance over 6, so that the
   reported κ·Σ has mean NEES 6 there), and the contact gate (min_force) on κ·Σ.
3. Evaluation on held-out wrench runs (other seeds): for kf (Kalman), gmo (Jᵀ⁺) and
   gmo_weighted (eq. 17) — RMS force / torque error, 90 % rise time on steps, false contacts per
   minute on zero-wrench stretches, NEES of the 6-D wrench estimate (and the Kalman NIS), the
   improvement of kf over gmo, the Kalman step time, and closed-form vs scipy expm (Van Loan)
   discretization in the same run. The mixed scenarios (``default_scenario``: random 3-D forces
   and torques, steps, ramps and sines, 59 % of the time in contact) are harder than the paper's
   experiments; these are evaluated too, on their own held-out seeds with the same tuned
   estimators:
4. The paper's protocol (Sec. III-C): ``paper_force_scenario`` (first experiment: the arm keeps
   moving, after ~3 s a force in −y base for 2–3 s) and ``paper_torque_scenario`` (second
   experiment: a torque about base z), 8 × 8 s each; the RMS error of that one component (the
   figure the paper reports: 39.5 % and 64 % lower than the momentum observer) and, beside it,
   of all three force and torque components.

Metric definitions (the first ``WARMUP_S`` of every run are left out):

* RMS force error = sqrt(mean_k ‖F̂_k − F_k‖²) over all samples (N), likewise torque (N·m);
  row k of a run compares the estimate from the sample at t_{k+1} with the wrench that acted
  over [t_k, t_{k+1}) (the plant's alignment, gatewayd.sim.arm7 docstring).
* held steps: the mean of the estimate over the last 30 % of each such step, projected on its
  direction, over the step height (1 = no steady-state bias; the Gauss–Markov wrench model
  shrinks weakly observed directions towards 0).
* rise time: per ``step`` segment with ‖F‖ ≥ 5 N (force) or ‖T‖ ≥ 0.5 N·m (torque): time from
  the onset until the estimate, projected on the step direction and taken relative to its
  mean over the 100 ms before the onset, first reaches 90 % of the step height; steps whose
  estimate never gets there within the segment are counted as "not reached".
* false contacts / min: rising edges of the contact decision (EstimatorOutput.contact.contact)
  at samples where the true wrench is exactly zero, per minute of such samples; also the share
  of the settled zero-wrench time (≥ 0.25 s after the last non-zero wrench) with the decision
  on, the wrench events with ‖F‖ ≥ 5 N during which it was ever on, and both figures for the
  bare 3σ rule without min_force (replayed offline with the same ContactDetector).
* breakdown: the same squared errors per class of samples (free / contact away from wrench
  jumps, the 0.25 s after a jump or the end of a wrench, joint 2, 4 or 6 below its β, all three moving), with each
  class's share of the run time and of the summed squared torque error (classes overlap).
* NEES = mean_k e_kᵀ Σ_k⁻¹ e_k, e = ŵ − w (6-D), Σ the estimator's reported wrench covariance
  (κ·its own); consistent ≈ 6; the NEES of the own covariance is κ times it.  NIS = mean νᵀS⁻¹ν
  of the Kalman innovation; consistent ≈ N = 7.

Benchmarks print; they never assert.  Runs in about 3 min on the 2-core dev machine;
``--quick`` in about 1 min.

    .venv/bin/python bench/kalman_vs_gmo.py [--quick] [--out config/arm7_estimators.generated.yaml]
    .venv/bin/python bench/kalman_vs_gmo.py --seed-offset 10000 --robot-seed 11 \
        --inertia-mismatch 0.15 --friction-error 0.30 0.30       # off-model, held-out seeds
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

# single-threaded BLAS (before numpy loads it): the matrices are 7×7…26×26, and on a shared
# 2-core machine a second BLAS thread waiting for a busy core stalls a call by milliseconds
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import yaml  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:      # pragma: no cover - run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from gatewayd.estimators.base import SetupContext                      # noqa: E402
from gatewayd.estimators.free_motion import FreeMotionCalibration, calibrate_free_motion  # noqa: E402
from gatewayd.estimators.contact import ContactDetector, ContactParams  # noqa: E402
from gatewayd.estimators.friction import FrictionParams as EstFrictionParams  # noqa: E402
from gatewayd.estimators.kalman import (KalmanWrenchEstimator,  # noqa: E402
                                        MomentumObserverEstimator,
                                        WeightedMomentumObserverEstimator, time_discretization)
from gatewayd.settings import load_settings                             # noqa: E402
from gatewayd.sim.arm7 import (ARM7_ARMATURE, Arm7Plant, Arm7SimParams, FrictionParams,  # noqa: E402
                               TrajectorySpec, default_scenario, free_motion_scenario,
                               load_arm7_model, paper_force_scenario, paper_torque_scenario, run)
from gatewayd.sim.measure import DriveArrays, drive_measurements       # noqa: E402

CONFIG = ROOT / "config" / "arm7.yaml"
DEFAULT_OUT = ROOT / "config" / "arm7_estimators.generated.yaml"
URDF_SPEC = "package:robots/arm7.urdf"
DT = 1e-3
ROBOT_SEED = 7
WARMUP_S = 0.5

# (seeds, seconds per run) of each phase; the seed sets are disjoint
FULL = {"calibration": (list(range(1001, 1005)), 30.0),
        "tuning": (list(range(2001, 2003)), 25.0),
        "kappa": (list(range(6001, 6007)), 25.0),
        "evaluation": (list(range(3001, 3007)), 40.0),
        "paper_force": (list(range(4001, 4009)), 8.0),
        "paper_torque": (list(range(5001, 5009)), 8.0),
        "protocol_tuning": (list(range(7001, 7005)), 8.0)}
QUICK = {"calibration": (list(range(1001, 1003)), 15.0),
         "tuning": ([2001], 15.0),
         "kappa": ([6001, 6002], 15.0),
         "evaluation": (list(range(3001, 3003)), 15.0),
         "paper_force": ([4001, 4002], 8.0),
         "paper_torque": ([5001, 5002], 8.0),
         "protocol_tuning": ([7001], 8.0)}
#: the paper's two experiments (Sec. III-C): scenario and the wrench component (index into
#: [fx, fy, fz, mx, my, mz]) whose RMS error the experiment reports
PROTOCOL = {"paper_force": (paper_force_scenario, 1, "f_y"),
            "paper_torque": (paper_torque_scenario, 5, "τ_z")}

# targets (SPEC §6)
TARGET_FORCE_IMPROVEMENT = 0.40
TARGET_TORQUE_IMPROVEMENT = 0.64
TARGET_NEES_REL = 0.20
TARGET_STEP_US = 40.0
TARGET_DISC_RATIO = 10.0

CONTACT = {"threshold": 0.9973}        # the estimators' contact decision (Pilch's 3σ default)
MIN_FORCE_GRID = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0]   # N, contact min_force candidates
FALSE_PER_MIN_GOAL = 1.0               # tuning: smallest min_force with ≤ this many false contacts/min …
FALSE_ON_GOAL = 0.02                   # … and the decision on for ≤ this fraction of the settled free time
SETTLE_S = 0.25                        # free samples this long after the last non-zero wrench are "settled"
EVENT_MIN_FORCE = 5.0                  # N: wrench events with a force at least this large should be detected

ESTIMATORS = {"kf": ("kalman", KalmanWrenchEstimator),
              "gmo": ("gmo", MomentumObserverEstimator),
              "gmo_weighted": ("gmo_weighted", WeightedMomentumObserverEstimator)}

clock = time.perf_counter


# --------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------
SIM_KW: dict[str, Any] = {"robot_seed": ROBOT_SEED}   # Arm7SimParams of every run (options can change it)
TRAJ_KW: dict[str, Any] = {"stagger": True}          # TrajectorySpec of every run (staggered standstills)


def simulate(seed: int, duration_s: float, scenario, drives: DriveArrays,
             traj_kw: dict[str, Any] | None = None) -> dict[str, Any]:
    """One arm7 run through the daemon's data path (drive_measurements); ``traj_kw`` replaces
    TRAJ_KW (the TrajectorySpec of the run)."""
    wrench = scenario(duration_s, seed)
    plant = Arm7Plant(Arm7SimParams(seed=seed, dt=DT, wrench=wrench,
                                    trajectory=TrajectorySpec(**(TRAJ_KW if traj_kw is None else traj_kw)),
                                    **SIM_KW))
    r = run(plant, int(round(duration_s / DT)))
    q, dq, tau = drive_measurements(r["t"], r["q"], r["tau"], drives, DT)
    return {"seed": seed, "t": r["t"], "q": q, "dq": dq, "tau": tau, "f_true": r["f_true"],
            "segments": wrench, "truth": r, "plant": plant}


def nominal_friction() -> EstFrictionParams:
    f = FrictionParams.arm7_nominal()
    return EstFrictionParams(c_C=f.c_C.tolist(), c_S=f.c_S.tolist(), v_S=f.v_S.tolist(),
                             c_V=f.c_V.tolist())


# --------------------------------------------------------------------------------------------
# estimators
# --------------------------------------------------------------------------------------------
def rounded(x: Any, sig: int = 6) -> Any:
    """Floats rounded to ``sig`` significant digits (recursively): the config is written with
    these values and the tuning and evaluation run with exactly them."""
    if isinstance(x, dict):
        return {k: rounded(v, sig) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [rounded(v, sig) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(f"{float(x):.{sig}g}")
    return x


def base_params(cal: FreeMotionCalibration) -> dict[str, Any]:
    """The estimators' shared params: the URDF (+ the identified links, armature and friction
    unless --no-identify) and the calibrated noise model."""
    p = {"urdf": URDF_SPEC, "tcp_frame": "tcp", "armature": [float(a) for a in ARM7_ARMATURE]}
    p.update(cal.to_config())
    p["contact"] = dict(CONTACT)
    return rounded(p)


def estimator_params(kind: str, base: dict[str, Any], knob: Any) -> dict[str, Any]:
    p = copy.deepcopy(base)
    if kind == "kalman":
        q_f, tau_f = knob
        p["Q_f"] = rounded([float(v) for v in q_f], 4)
        if tau_f is not None:
            p["wrench_time_constant_s"] = rounded(float(tau_f), 4)
    else:
        p["K_O"] = rounded(float(knob), 4)
    return p


def make_estimator(name: str, kind: str, params: dict[str, Any], setup: SetupContext):
    cls = {"kalman": KalmanWrenchEstimator, "gmo": MomentumObserverEstimator,
           "gmo_weighted": WeightedMomentumObserverEstimator}[kind]
    return cls.from_config(name, cls.params_model.model_validate(params), setup)


def run_estimator(est, data: dict, timing: bool = False) -> dict[str, np.ndarray]:
    """Step ``est`` through one run; returns the wrench mean/cov, contact decisions, NIS, times."""
    t, q, dq, tau = data["t"], data["q"], data["dq"], data["tau"]
    K = t.size
    W = np.empty((K, 6))
    C = np.empty((K, 6, 6))
    contact = np.zeros(K, bool)
    nis = np.full(K, np.nan)
    times = np.empty(K) if timing else None
    joints = {"q": q[0], "dq": dq[0], "tau": tau[0]}
    inputs = {"joints": joints}
    step = est.step
    tl = t.tolist()
    for k in range(K):
        joints["q"] = q[k]
        joints["dq"] = dq[k]
        joints["tau"] = tau[k]
        if timing:
            t0 = clock()
            out = step(tl[k], inputs, True)
            times[k] = clock() - t0
        else:
            out = step(tl[k], inputs, True)
        w = out.wrench
        W[k, :3] = w.force
        W[k, 3:] = w.torque
        C[k] = w.cov
        contact[k] = out.contact.contact
        v = out.extra.get("nis")
        if v is not None:
            nis[k] = v
    return {"W": W, "C": C, "contact": contact, "nis": nis, "times": times}


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------
def _keep(data: dict) -> np.ndarray:
    return data["t"] > WARMUP_S


def error_sums(data: dict, res: dict) -> dict[str, float]:
    keep = _keep(data)
    e = (res["W"] - data["f_true"])[keep]
    f = data["f_true"][keep]
    return {"n": int(keep.sum()), "sF": float(np.sum(e[:, :3] ** 2)), "sT": float(np.sum(e[:, 3:] ** 2)),
            "tF": float(np.sum(f[:, :3] ** 2)), "tT": float(np.sum(f[:, 3:] ** 2))}


def rms_from_sums(sums: list[dict]) -> dict[str, float]:
    n = sum(s["n"] for s in sums)
    out = {k: math.sqrt(sum(s[k] for s in sums) / n) for k in ("sF", "sT", "tF", "tT")}
    return {"rms_F": out["sF"], "rms_T": out["sT"], "ref_F": out["tF"], "ref_T": out["tT"],
            "J": out["sF"] / out["tF"] + out["sT"] / out["tT"]}


def held_ratio(W: np.ndarray, sl: slice, w: np.ndarray, r0: int, r1: int) -> float:
    """The estimate W[:, sl] over the last 30 % of rows [r0, r1), projected on the held wrench
    part w, over its size (1: held without steady-state bias)."""
    h = float(np.linalg.norm(w))
    tail = W[r1 - max((r1 - r0) * 3 // 10, 1):r1, sl] @ (w / h)
    return float(tail.mean()) / h


def rise_times(data: dict, res: dict) -> dict[str, list[float]]:
    """90 % rise times (s) of the force and torque parts of every step segment (nan: not reached)."""
    W = res["W"]
    out: dict[str, list[float]] = {"force": [], "torque": [], "ss_force": [], "ss_torque": []}
    n_pre = int(round(0.1 / DT))
    for sg in data["segments"]:
        if sg.kind != "step":
            continue
        r0 = int(math.ceil(sg.t0 / DT - 1e-9))
        r1 = min(int(math.ceil(sg.t1 / DT - 1e-9)), W.shape[0])
        if r0 - n_pre < 0 or r1 <= r0 or sg.t0 < WARMUP_S:
            continue
        for part, sl, h_min in (("force", slice(0, 3), 5.0), ("torque", slice(3, 6), 0.5)):
            w = sg.wrench6[sl]
            h = float(np.linalg.norm(w))
            if h < h_min:
                continue
            d = w / h
            y = W[:, sl] @ d
            base = float(y[r0 - n_pre:r0].mean())
            hit = np.flatnonzero(y[r0:r1] - base >= 0.9 * h)
            out[part].append(float((hit[0] + 1) * DT) if hit.size else math.nan)
            out["ss_" + part].append(held_ratio(W, sl, w, r0, r1))
    return out


HOLD_MIN_S = 0.5       # a trapezoid's plateau at least this long counts as a held wrench (tuning)


def held_forces(data: dict, res: dict) -> list[float]:
    """Estimate / true of every held force of at least 5 N: the last 30 % of each step and of
    each trapezoid's plateau (a "ramp" segment's hold between its rise and fall, when it lasts
    HOLD_MIN_S or longer: the paper protocol's contacts, the mixed scenarios' slow ramps), the
    estimate projected on the true force's direction. The tuning's held penalty reads these, so
    that a candidate is judged on every sustained force of its runs, not only on the steps."""
    W = res["W"]
    out: list[float] = []
    for sg in data["segments"]:
        if sg.kind == "step":
            h0, h1 = sg.t0, sg.t1
        elif sg.kind == "ramp":
            r = sg.ramp_s if sg.ramp_s is not None else 0.5 * (sg.t1 - sg.t0)
            h0, h1 = sg.t0 + r, sg.t1 - r
            if h1 - h0 < HOLD_MIN_S:
                continue
        else:
            continue
        r0 = int(math.ceil(h0 / DT - 1e-9))
        r1 = min(int(math.ceil(h1 / DT - 1e-9)), W.shape[0])
        h = float(np.linalg.norm(sg.wrench6[:3]))
        if r1 <= r0 or sg.t0 < WARMUP_S or h < 5.0:
            continue
        out.append(held_ratio(W, slice(0, 3), sg.wrench6[:3], r0, r1))
    return out


def free_mask(data: dict) -> np.ndarray:
    return _keep(data) & np.all(data["f_true"] == 0.0, axis=1)


def false_contacts(data: dict, contact: np.ndarray) -> tuple[int, float]:
    """(rising edges of the contact decision on zero-wrench samples, seconds of such samples)."""
    c = contact
    free = free_mask(data)
    rise = np.zeros_like(c)
    rise[1:] = c[1:] & ~c[:-1]
    return int(np.sum(rise & free)), float(free.sum() * DT)


def settled_free_mask(data: dict) -> np.ndarray:
    """Zero-wrench samples at least SETTLE_S after the last non-zero wrench."""
    free = free_mask(data)
    n = free.size
    busy = ~np.all(data["f_true"] == 0.0, axis=1)
    last = np.maximum.accumulate(np.where(busy, np.arange(n), -(10 ** 9)))
    return free & (np.arange(n) - last >= int(round(SETTLE_S / DT)))


def detected_events(data: dict, contact: np.ndarray) -> tuple[int, int]:
    """(wrench events with ‖F‖ ≥ EVENT_MIN_FORCE, those during which the decision was ever true)."""
    n = hit = 0
    for sg in data["segments"]:
        if sg.kind == "free" or np.linalg.norm(sg.wrench6[:3]) < EVENT_MIN_FORCE or sg.t0 < WARMUP_S:
            continue
        r0 = int(math.ceil(sg.t0 / DT - 1e-9))
        r1 = min(int(math.ceil(sg.t1 / DT - 1e-9)), contact.size)
        n += 1
        hit += bool(contact[r0:r1].any())
    return n, hit


def replay_contact(res: dict, contact_params: dict) -> np.ndarray:
    """The contact decision an estimator with ``contact_params`` would have output (it depends
    only on the force mean and covariance sequence)."""
    det = ContactDetector.from_params(ContactParams.model_validate(contact_params))
    W, C = res["W"], res["C"]
    out = np.empty(W.shape[0], bool)
    update = det.update
    for k in range(W.shape[0]):
        out[k] = update(W[k, :3], C[k, :3, :3], True).contact
    return out


def contact_summary(runs: list[dict], contacts: list[np.ndarray]) -> dict[str, float]:
    n_fc = t_free = n_ev = n_hit = n_on = n_settled = 0
    for d, c in zip(runs, contacts):
        a, b = false_contacts(d, c)
        n_fc, t_free = n_fc + a, t_free + b
        a, b = detected_events(d, c)
        n_ev, n_hit = n_ev + a, n_hit + b
        m = settled_free_mask(d)
        n_on, n_settled = n_on + int(np.sum(c & m)), n_settled + int(m.sum())
    return {"false_per_min": n_fc / (t_free / 60.0) if t_free > 0 else math.nan, "n_false": n_fc,
            "free_s": t_free, "events": n_ev, "detected": n_hit,
            "false_on": n_on / n_settled if n_settled else math.nan}


def tune_contact(results: list[dict], runs: list[dict], log) -> dict[str, Any]:
    """Smallest min_force (release at half of it) with ≤ FALSE_PER_MIN_GOAL false contacts/min and
    the decision on for ≤ FALSE_ON_GOAL of the settled zero-wrench time, on the tuning runs; if
    none gets there, the one with the smallest false_per_min + 100·false_on."""
    table = []
    for mf in MIN_FORCE_GRID:
        cp = dict(CONTACT, min_force=mf, release_force=0.5 * mf)
        s = contact_summary(runs, [replay_contact(r, cp) for r in results])
        table.append((mf, cp, s))
        log(f"    min_force {mf:4.1f} N: {s['false_per_min']:8.2f} false contacts/min, on for "
            f"{s['false_on'] * 100:5.1f} % of settled free time, {s['detected']}/{s['events']} events detected")
        if s["false_per_min"] <= FALSE_PER_MIN_GOAL and s["false_on"] <= FALSE_ON_GOAL:
            return cp
    return min(table, key=lambda x: x[2]["false_per_min"] + 100.0 * x[2]["false_on"])[1]


def nees(data: dict, res: dict) -> np.ndarray:
    keep = _keep(data)
    e = (res["W"] - data["f_true"])[keep]
    C = res["C"][keep]
    x = np.linalg.solve(C, e[:, :, None])[:, :, 0]
    return np.einsum("ki,ki->k", e, x)


def covariance_scale(runs: list[dict], results: list[dict], n_ext: int = 6) -> float:
    """κ (``covariance_scale``) such that the mean NEES of κ·Σ over ``runs`` is n_ext: the mean
    NEES of the estimator's own Σ over n_ext (NEES of κ·Σ = NEES of Σ / κ)."""
    v = np.concatenate([nees(d, r) for d, r in zip(runs, results)])
    return float(v.mean()) / n_ext


def protocol_errors(data: dict, res: dict, axis: int) -> np.ndarray:
    """[samples, Σ e_axis², Σ‖e_F‖², Σ‖e_T‖²] of one paper-protocol run (kept samples)."""
    keep = _keep(data)
    e = (res["W"] - data["f_true"])[keep]
    return np.array([keep.sum(), np.sum(e[:, axis] ** 2), np.sum(e[:, :3] ** 2), np.sum(e[:, 3:] ** 2)])


def bootstrap_improvement(kf_runs: list[np.ndarray], gmo_runs: list[np.ndarray], col: int = 1,
                          n: int = 2000, level: float = 0.90, seed: int = 0) -> tuple[float, float]:
    """The ``level`` interval of the pooled improvement 1 − RMS_kf/RMS_gmo over the runs,
    resampled with replacement (runs, not samples: the errors within a run are correlated).
    ``*_runs`` are ``protocol_errors`` rows; ``col`` the summed square to compare."""
    k = np.array([r[col] for r in kf_runs])
    g = np.array([r[col] for r in gmo_runs])
    idx = np.random.default_rng(seed).integers(0, k.size, size=(n, k.size))
    imp = 1.0 - np.sqrt(k[idx].sum(axis=1) / g[idx].sum(axis=1))
    lo, hi = np.quantile(imp, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(lo), float(hi)


def bootstrap_mean(runs: list[np.ndarray], n: int = 2000, level: float = 0.90, seed: int = 0
                   ) -> tuple[float, float]:
    """The ``level`` interval of the pooled mean of ``runs`` (one array of per-sample values per
    run, e.g. NEES), runs resampled with replacement as in :func:`bootstrap_improvement`."""
    s = np.array([float(np.sum(r)) for r in runs])
    c = np.array([r.size for r in runs], dtype=float)
    idx = np.random.default_rng(seed).integers(0, s.size, size=(n, s.size))
    means = s[idx].sum(axis=1) / c[idx].sum(axis=1)
    lo, hi = np.quantile(means, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(lo), float(hi)


def evaluate(data_runs: list[dict], results: list[dict]) -> dict[str, Any]:
    sums = [error_sums(d, r) for d, r in zip(data_runs, results)]
    m = rms_from_sums(sums)
    rt = {"force": [], "torque": [], "ss_force": [], "ss_torque": []}
    ne, ne_free, nis, nis_free = [], [], [], []
    online = contact_summary(data_runs, [r["contact"] for r in results])
    plain = contact_summary(data_runs, [replay_contact(r, CONTACT) for r in results])
    for d, r in zip(data_runs, results):
        x = rise_times(d, r)
        for k in rt:
            rt[k] += x[k]
        v = nees(d, r)
        ne.append(v)
        ne_free.append(v[free_mask(d)[_keep(d)]])
        keep = _keep(d)
        nis.append(r["nis"][keep])
        nis_free.append(r["nis"][free_mask(d)])
    nees_ci = bootstrap_mean(ne)
    nees_runs = [float(v.mean()) for v in ne]
    ne = np.concatenate(ne)
    ne_free = np.concatenate(ne_free)
    nis = np.concatenate(nis)
    nis_free = np.concatenate(nis_free)
    m.update({
        "rise_F": rt["force"], "rise_T": rt["torque"], "ss_F": rt["ss_force"], "ss_T": rt["ss_torque"],
        "contact": online, "contact_3sigma": plain, "free_s": online["free_s"],
        "nees": float(ne.mean()), "nees_median": float(np.median(ne)),
        "nees_ci": nees_ci, "nees_runs": nees_runs,
        "nees_free": float(ne_free.mean()) if ne_free.size else math.nan,
        "nis": float(np.nanmean(nis)) if np.isfinite(nis).any() else math.nan,
        "nis_free": float(np.nanmean(nis_free)) if np.isfinite(nis_free).any() else math.nan,
    })
    return m


BREAKDOWN = ("free, settled", "contact, settled", f"< {SETTLE_S:g} s after a jump or end",
             "joint2 still", "joint4 still", "joint6 still", "joints 2, 4, 6 moving")


def breakdown_masks(data: dict, beta: np.ndarray) -> dict[str, np.ndarray]:
    """Sample classes of the error breakdown (all inside the kept samples).

    "free, settled" is settled_free_mask (zero wrench, ≥ SETTLE_S after the last non-zero one);
    "contact, settled": a wrench acts and it did not jump (> 2 N or > 0.2 N·m in one sample, i.e.
    a step's onset) within the last SETTLE_S; the rest is transient (after a jump or the end of a
    wrench), so the three partition the kept samples.
    Still: |q̇| below the joint's β (the estimator's own standstill switch, eq. 16). arm7 is an
    S-R-S arm: with joint 2, 4 or 6 still, the other six joints' Jᵀ is (nearly) singular.
    """
    keep = _keep(data)
    F = data["f_true"]
    dj = np.abs(np.diff(F, axis=0))
    jump = np.zeros(F.shape[0], bool)
    jump[1:] = (dj[:, :3].max(axis=1) > 2.0) | (dj[:, 3:].max(axis=1) > 0.2)
    n = int(round(SETTLE_S / DT))
    recent = np.convolve(jump, np.ones(n), mode="full")[:F.shape[0]] > 0    # jump within the last n samples
    contact = ~np.all(F == 0.0, axis=1)
    free_settled = settled_free_mask(data)
    contact_settled = contact & ~recent
    still = np.abs(data["dq"]) < beta
    m = [free_settled, contact_settled, ~free_settled & ~contact_settled, still[:, 1], still[:, 3], still[:, 5],
         ~(still[:, 1] | still[:, 3] | still[:, 5])]
    return {k: v & keep for k, v in zip(BREAKDOWN, m)}


def breakdown_sums(data: dict, res: dict, beta: np.ndarray) -> dict[str, np.ndarray]:
    """Per class: [samples, Σ‖e_F‖², Σ‖e_T‖², Σ NEES] of one run (summed over runs by the caller).

    The class NEES (of the reported κ·Σ) says whether the covariance follows what the moving
    joints can observe: with joint 2, 4 or 6 still a wrench direction is seen by no moving joint,
    and a covariance that knows it stays ≈ 6 there as well as where all three move."""
    e = res["W"] - data["f_true"]
    keep = _keep(data)
    ne = np.zeros(e.shape[0])
    ne[keep] = nees(data, res)
    return {k: np.array([m.sum(), np.sum(e[m, :3] ** 2), np.sum(e[m, 3:] ** 2), np.sum(ne[m])])
            for k, m in breakdown_masks(data, beta).items()}


def make_plan(base: dict, seed_offset: int = 0, kappa_runs: int | None = None) -> dict:
    """The phases' (seeds, seconds per run), every seed moved by ``seed_offset``; ``kappa_runs``
    replaces the κ runs by that many (seeds 6001 … 6000 + N: disjoint from every other phase)."""
    plan = dict(base)
    if kappa_runs is not None:
        plan["kappa"] = (list(range(6001, 6001 + kappa_runs)), base["kappa"][1])
    return {k: ([s + seed_offset for s in seeds], dur) for k, (seeds, dur) in plan.items()}


def tuning_runs(plan: dict, tuning_set: str, sim: Callable[[int, float, Any], dict]) -> list[dict]:
    """The runs Q_f / τ_f and K_O are tuned on (``sim(seed, seconds, scenario)``): the mixed
    scenarios' ``tuning`` seeds; ``mixed+protocol`` adds a force and a torque run of the paper's
    protocol per ``protocol_tuning`` seed, pooled into the same J — both uses the bench evaluates."""
    seeds, dur = plan["tuning"]
    runs = [sim(s, dur, default_scenario) for s in seeds]
    if tuning_set == "mixed+protocol":
        seeds, dur = plan["protocol_tuning"]
        runs += [sim(s, dur, scenario) for s in seeds for scenario, _, _ in PROTOCOL.values()]
    elif tuning_set != "mixed":
        raise ValueError(f"tuning set {tuning_set!r}: mixed or mixed+protocol")
    return runs


def score(kind: str, params: dict, runs: list[dict], setup: SetupContext) -> dict[str, float]:
    """RMS errors and J on ``runs``, and the median ratio of their held forces (ss_F: steps and
    trapezoid plateaus, :func:`held_forces`)."""
    sums, held = [], []
    for d in runs:
        est = make_estimator("tune", kind, params, setup)
        res = run_estimator(est, d)
        sums.append(error_sums(d, res))
        held += held_forces(d, res)
    out = rms_from_sums(sums)
    out["ss_F"] = float(np.median(held)) if held else 1.0
    return out


HELD_MIN = 0.95        # tuning: a wrench model that holds force steps below this share is penalised
HELD_PENALTY = 5.0     # J + HELD_PENALTY · (HELD_MIN − held ratio) below it


# --------------------------------------------------------------------------------------------
# tuning: coordinate grid search on the tuning runs
# --------------------------------------------------------------------------------------------
def pattern_search(J, start: list[float], bounds: list[tuple[float, float]], step: float = 0.5,
                   max_evals: int = 40) -> list[float]:
    """Coordinate pattern search on log10 of the knobs: move one knob by ``step`` decades while J
    improves (in the direction that improves first), cycle through the knobs until none moves."""
    x = list(start)
    best = J(x)
    evals = [0]

    def f(y):
        evals[0] += 1
        return J(y)

    moved_any = True
    while moved_any and evals[0] < max_evals:
        moved_any = False
        for i in range(len(x)):
            for direction in (+1.0, -1.0):
                moved = False
                while evals[0] < max_evals:
                    y = list(x)
                    y[i] = min(max(x[i] + direction * step, bounds[i][0]), bounds[i][1])
                    if y[i] == x[i]:
                        break
                    v = f(y)
                    if v >= best:
                        break
                    x, best, moved = y, v, True
                if moved:
                    moved_any = True
                    break
    return x


def tune_kalman(base: dict, runs: list[dict], setup: SetupContext, quick: bool, log
                ) -> tuple[tuple[list[float], float | None], dict]:
    """Q_f = [a, a, a, b, b, b] and the wrench model. Random walk (eq. 6): a decade grid over a
    (b = 1), then a half-decade pattern search over (log a, log b). Gauss–Markov wrench: a
    pattern search over (log a, log b, log τ_f) from the random walk's (a, b)·√10 and τ_f = 0.32 s.
    The one with the lower J is kept; J gets a penalty where the median held force (steps and
    plateaus, :func:`held_forces`) is below HELD_MIN (the Gauss–Markov model's shrinkage)."""
    cache: dict[tuple, dict] = {}

    def J(x: list[float]) -> float:
        key = tuple(round(v, 3) for v in x)
        if key not in cache:
            a, b = 10.0 ** key[0], 10.0 ** key[1]
            tau = 10.0 ** key[2] if len(key) > 2 else None
            s = score("kalman", estimator_params("kalman", base, ([a] * 3 + [b] * 3, tau)), runs, setup)
            # the Gauss–Markov model shrinks sustained wrenches (K/(K + 1/τ_f)): a candidate that
            # holds the tuning runs' sustained forces below HELD_MIN is penalised, so that a short
            # tuning set cannot trade the steady state for RMS (SPEC: held steps ≥ 0.9)
            s["J_tuned"] = s["J"] + HELD_PENALTY * max(0.0, HELD_MIN - s["ss_F"])
            cache[key] = s
            log(f"    Q_f force {a:9.4g} N²/s, torque {b:9.4g} (N·m)²/s, "
                + (f"τ_f {tau:7.4g} s" if tau else "random walk") +
                f": RMS F {s['rms_F']:6.3f} N, T {s['rms_T']:6.3f} N·m, held {s['ss_F']:.3f}, "
                f"J {s['J']:.4f} → {s['J_tuned']:.4f}")
        return cache[key]["J_tuned"]

    grid = [1.0, 2.0, 3.0, 4.0] if quick else [1.0, 2.0, 3.0, 4.0, 5.0]
    la = min(grid, key=lambda e: J([e, 0.0]))
    x = pattern_search(J, [la, 0.0], [(-1.0, 7.0), (-5.0, 4.0)], step=0.5, max_evals=10 if quick else 24)
    y = pattern_search(J, [x[0] + 0.5, x[1] + 0.5, -0.5], [(-1.0, 7.0), (-5.0, 4.0), (-2.0, 0.5)],
                       step=0.5, max_evals=12 if quick else 30)
    if J(y) < J(x):
        edge(y, [(-1.0, 7.0), (-5.0, 4.0), (-2.0, 0.5)], ("Q_f force", "Q_f torque", "τ_f"), "kf")
        return ([10.0 ** y[0]] * 3 + [10.0 ** y[1]] * 3, 10.0 ** y[2]), cache
    edge(x, [(-1.0, 7.0), (-5.0, 4.0)], ("Q_f force", "Q_f torque"), "kf")
    return ([10.0 ** x[0]] * 3 + [10.0 ** x[1]] * 3, None), cache


def tune_gmo(kind: str, base: dict, runs: list[dict], setup: SetupContext, quick: bool, log) -> tuple[float, dict]:
    """K_O (one value for all joints): a half-decade grid, then quarter-decade steps."""
    cache: dict[float, dict] = {}

    def J(x: list[float]) -> float:
        key = round(x[0], 3)
        if key not in cache:
            k = 10.0 ** key
            s = score(kind, estimator_params(kind, base, k), runs, setup)
            cache[key] = s
            log(f"    K_O {k:8.4g} 1/s: RMS F {s['rms_F']:6.3f} N, T {s['rms_T']:6.3f} N·m, J {s['J']:.4f}")
        return cache[key]["J"]

    grid = [0.5, 1.0, 1.5, 2.0] if quick else [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]
    lk = min(grid, key=lambda e: J([e]))
    x = pattern_search(J, [lk], [(-1.0, 2.95)], step=0.25, max_evals=4 if quick else 8)
    edge(x, [(-1.0, 2.95)], ("K_O",), kind)
    return 10.0 ** x[0], cache


FLAGS: list[str] = []      # calibration and tuning outcomes that make no sense (printed, JSON)


def edge(x: list[float], bounds: list[tuple[float, float]], what: tuple[str, ...], who: str) -> None:
    """Flag a tuned knob (log10) that ended on the edge of its search range."""
    for v, (lo, hi), w in zip(x, bounds, what):
        if v <= lo + 1e-9 or v >= hi - 1e-9:
            FLAGS.append(f"{who}: tuned {w} = {10.0 ** v:.3g} is at the edge of its search range "
                         f"[{10.0 ** lo:.3g}, {10.0 ** hi:.3g}]")


# --------------------------------------------------------------------------------------------
# discretization timing (same run)
# --------------------------------------------------------------------------------------------
def discretization_timing(model, reps: int = 20) -> dict[str, float]:
    import pinocchio as pin
    rng = np.random.default_rng(0)
    N = model.nv
    data = model.createData()
    q = np.array([0.1, 0.6, -0.1, -1.4, 0.1, 0.9, 0.0])
    JT = pin.computeFrameJacobian(model, data, q, model.getFrameId("tcp"), pin.LOCAL_WORLD_ALIGNED).T.copy()
    qcp = rng.uniform(1e-4, 1e-2, N)
    return time_discretization(JT, qcp, np.array([100.0, 100, 100, 1, 1, 1]), DT, reps=reps)


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------
def write_config(path: Path, entries: list[dict], header: str) -> None:
    class NoAliases(yaml.SafeDumper):
        def ignore_aliases(self, data):
            return True

    text = yaml.dump(entries, Dumper=NoAliases, sort_keys=False, default_flow_style=None, width=100,
                     allow_unicode=True)
    path.write_text(header + text)


def validate_config(path: Path, setup: SetupContext, expected: dict[str, dict]) -> list[str]:
    """Load the written YAML back: build each estimator through its params_model, check that the
    values are the evaluated ones, and load config/arm7.yaml with this list as its `estimators`
    through the daemon's config loader (which validates every plugin's params)."""
    entries = yaml.safe_load(path.read_text())
    names = []
    for e in entries:
        kind = e["type"]
        raw = {k: v for k, v in e.items() if k not in ("name", "type")}
        make_estimator(e["name"], kind, raw, setup)      # params_model.model_validate + from_config
        if raw != expected[e["name"]]:
            raise RuntimeError(f"{path}: {e['name']} differs from the evaluated parameters")
        names.append(f"{e['name']} ({kind})")
    full = yaml.safe_load(CONFIG.read_text())
    full["estimators"] = entries
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "arm7_with_estimators.yaml"
        p.write_text(yaml.safe_dump(full, sort_keys=False))
        s = load_settings(p)
        if [e.name for e in s.estimators] != [e["name"] for e in entries]:
            raise RuntimeError("estimators lost in the config loader")
    return names


def fmt_ratio(v: list[float]) -> str:
    """Median of the last-30 % mean of held force steps, projected on the step, over its height."""
    a = np.array(v, float)
    return f"{np.median(a):.3f} (n={a.size})" if a.size else "n/a"


def fmt_rise(v: list[float]) -> str:
    a = np.array(v, float)
    ok = a[np.isfinite(a)]
    if a.size == 0:
        return "n/a"
    med = f"{np.median(ok) * 1e3:.0f} ms" if ok.size else "—"
    miss = a.size - ok.size
    return med + (f" ({miss}/{a.size} n.r.)" if miss else f" (n={a.size})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer and shorter runs (~1 min)")
    ap.add_argument("--out", type=Path, default=None,
                    help=f"tuned estimator config (YAML); default {DEFAULT_OUT.relative_to(ROOT)} "
                         "(not written by default with the diagnostic options below)")
    ap.add_argument("--no-write", action="store_true", help="do not write the config")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON (bench/run_all.py)")
    ap.add_argument("--seed-offset", type=int, default=0, metavar="N",
                    help="add N to every phase's seeds (calibration, tuning, evaluation, protocol): a seed "
                         "family the defaults never used, e.g. 10000")
    ap.add_argument("--no-identify", action="store_true",
                    help="keep the URDF model (no model identification; noise calibration only), as before")
    diag = ap.add_argument_group("diagnostics (change the simulated robot; every phase alike)")
    diag.add_argument("--robot-seed", type=int, default=ROBOT_SEED, help="physical robot (default %(default)s)")
    diag.add_argument("--inertia-mismatch", type=float, default=None,
                      help="half-range of the true links' mass/inertia factors (simulator default 0.05)")
    diag.add_argument("--friction-error", type=float, nargs=2, default=None, metavar=("GAIN", "QUAD"),
                      help="friction_gain_error, friction_quad_error of the truth (simulator default 0.05 0.2)")
    diag.add_argument("--synchronous-standstill", action="store_true",
                      help="old trajectory: all joints stop together (TrajectorySpec stagger=False)")
    ap.add_argument("--tuning-set", choices=("mixed", "mixed+protocol"), default="mixed",
                    help="runs Q_f / τ_f and K_O are tuned on: the mixed-scenario tuning runs (default), or "
                         "those and paper-protocol runs of their own (protocol_tuning seeds, a force and a "
                         "torque run each), pooled into one J for every estimator")
    ap.add_argument("--continuous-protocol", action="store_true",
                    help="paper-protocol runs on a trajectory without standstill stretches (pure multi-sine) "
                         "instead of the bench's trajectory; calibration, tuning and the config are unchanged")
    ap.add_argument("--kappa-runs", type=int, default=None, metavar="N",
                    help="κ and the contact gates on N runs (seeds 6001 … 6000 + N, 1–999) instead of "
                         f"{len(FULL['kappa'][0])}; a diagnostic of how well one scalar κ transfers")
    args = ap.parse_args(argv)
    if args.kappa_runs is not None and not 1 <= args.kappa_runs <= 999:
        ap.error("--kappa-runs: 1 … 999 (the κ seeds stay in 6001 … 6999)")
    plan = make_plan(QUICK if args.quick else FULL, args.seed_offset, args.kappa_runs)
    SIM_KW["robot_seed"] = args.robot_seed
    diagnostic = (args.robot_seed != ROBOT_SEED or args.inertia_mismatch is not None or args.friction_error
                  or args.tuning_set != "mixed" or args.kappa_runs is not None
                  or args.synchronous_standstill or args.seed_offset or args.no_identify)
    TRAJ_KW["stagger"] = not args.synchronous_standstill
    if args.inertia_mismatch is not None:
        SIM_KW["inertia_mismatch"] = args.inertia_mismatch
    if args.friction_error:
        SIM_KW["friction_gain_error"], SIM_KW["friction_quad_error"] = args.friction_error
    if args.out is None and not diagnostic:
        args.out = DEFAULT_OUT
    if args.out is None:
        args.no_write = True
    t_start = clock()

    def log(msg: str) -> None:
        print(f"[{clock() - t_start:6.1f} s] {msg}", flush=True)

    settings = load_settings(CONFIG)
    nodes = settings.sources[0].params.nodes
    drives = DriveArrays(nodes)
    names = tuple(n.name for n in nodes)
    setup = SetupContext(robot="arm7", config_dir=str(CONFIG.parent), joint_names=names, cycle_period_s=DT)
    model = load_arm7_model()                          # nominal: URDF + ARM7_ARMATURE
    friction = nominal_friction()

    print(f"arm7 Kalman vs momentum observer ({'quick' if args.quick else 'full'}), "
          f"{', '.join(f'{k} {v}' for k, v in SIM_KW.items())}, "
          f"{'staggered' if TRAJ_KW['stagger'] else 'synchronous'} standstills, "
          f"1 kHz, daemon data path (config/arm7.yaml drives)")
    print("command: " + " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:]))
          + f"   (OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')})")
    for phase, (seeds, dur) in plan.items():
        print(f"  {phase:11s} seeds {seeds} × {dur:g} s")

    # 1. calibration ---------------------------------------------------------------------------
    seeds, dur = plan["calibration"]
    cal_runs = [simulate(s, dur, free_motion_scenario, drives) for s in seeds]
    fm = calibrate_free_motion(cal_runs, model, friction, joint_names=names, identify_model=not args.no_identify)
    log(("model identified, then noise " if fm.identification is not None else "URDF model kept (--no-identify); ")
        + "calibration pooled over the free-motion runs; β = median change point "
        f"{np.array2string(fm.noise.beta, precision=4)} rad/s:")
    print(fm.report())
    FLAGS.extend(f"calibration: {w}" for w in fm.warnings)
    base = base_params(fm)
    del cal_runs

    # 2. tuning ---------------------------------------------------------------------------------
    tune_runs = tuning_runs(plan, args.tuning_set, lambda s, d, sc: simulate(s, d, sc, drives))
    log(f"tuning on {len(tune_runs)} run(s) ({args.tuning_set}), {sum(r['t'].size for r in tune_runs) * DT:g} s")
    log("  kf: Q_f")
    Q_f, _ = tune_kalman(base, tune_runs, setup, args.quick, log)
    K_O = {}
    for name in ("gmo", "gmo_weighted"):
        log(f"  {name}: K_O")
        K_O[name], _ = tune_gmo(name, base, tune_runs, setup, args.quick, log)
    tuned = {"kf": estimator_params("kalman", base, Q_f),
             "gmo": estimator_params("gmo", base, K_O["gmo"]),
             "gmo_weighted": estimator_params("gmo_weighted", base, K_O["gmo_weighted"])}
    tau_f = tuned["kf"].get("wrench_time_constant_s")    # the rounded values that are used and written
    Q_f = tuned["kf"]["Q_f"]
    K_O = {n: tuned[n]["K_O"] for n in ("gmo", "gmo_weighted")}
    del tune_runs
    # κ and the contact gates on runs of their own: the mean NEES is heavy-tailed (a wrench jump
    # the filter has not caught up with), so two tuning runs gave κ within a factor of 3 of the
    # held-out value; six more runs pin it down
    seeds, dur = plan["kappa"]
    tune_runs = [simulate(s, dur, default_scenario, drives) for s in seeds]
    log(f"covariance scale and contact gates on {len(tune_runs)} run(s), {sum(r['t'].size for r in tune_runs) * DT:g} s")
    kappa_raw: dict[str, float] = {}
    for name, (kind, _) in ESTIMATORS.items():
        results = [run_estimator(make_estimator(name, kind, tuned[name], setup), d) for d in tune_runs]
        kappa_raw[name] = covariance_scale(tune_runs, results)
        tuned[name]["covariance_scale"] = kappa = rounded(kappa_raw[name], 4)
        per_run = [float(nees(d, r).mean()) for d, r in zip(tune_runs, results)]
        log(f"  {name}: covariance_scale κ = {kappa:g} (mean NEES of its own covariance on the κ runs "
            f"{6 * kappa_raw[name]:.3g}, over 6; per run {min(per_run):.3g}–{max(per_run):.3g})")
        for r in results:
            r["C"] *= kappa                                   # what the estimator with κ reports
        log(f"  {name}: contact min_force (3σ rule and μ_C ≥ min_force; release below half of it)")
        tuned[name]["contact"] = tune_contact(results, tune_runs, log)
        del results
    log(f"tuned: kf Q_f = {[float(f'{v:.4g}') for v in Q_f]}, "
        + (f"Gauss–Markov wrench τ_f = {tau_f:g} s" if tau_f else "random-walk wrench") + f", gmo K_O = {K_O['gmo']:.4g} 1/s, "
        f"gmo_weighted K_O = {K_O['gmo_weighted']:.4g} 1/s, contact min_force "
        + ", ".join(f"{n} {tuned[n]['contact']['min_force']:g} N" for n in ESTIMATORS))
    del tune_runs

    # 3. evaluation -----------------------------------------------------------------------------
    seeds, dur = plan["evaluation"]
    eval_runs = [simulate(s, dur, default_scenario, drives) for s in seeds]
    log(f"evaluation on {len(eval_runs)} held-out run(s), {sum(r['t'].size for r in eval_runs) * DT:g} s")
    metrics, kf_times, parts = {}, [], {}
    beta = np.asarray(base["beta"], float)
    for name, (kind, _) in ESTIMATORS.items():
        results = []
        parts[name] = {k: np.zeros(4) for k in BREAKDOWN}
        for d in eval_runs:
            est = make_estimator(name, kind, tuned[name], setup)
            res = run_estimator(est, d, timing=(name == "kf"))
            if name == "kf":
                kf_times.append(res["times"][10:])          # the first steps: warm-up
            for k, v in breakdown_sums(d, res, beta).items():
                parts[name][k] += v
            results.append(res)
        metrics[name] = evaluate(eval_runs, results)
        del results
        log(f"  {name}: RMS F {metrics[name]['rms_F']:.3f} N, T {metrics[name]['rms_T']:.3f} N·m")
    n_all = sum(d["t"][_keep(d)].size for d in eval_runs)
    del eval_runs

    # 3b. the paper's protocol (Sec. III-C): one contact along one base axis, held-out seeds ----------
    proto: dict[str, dict[str, np.ndarray]] = {}
    proto_runs: dict[str, dict[str, list[np.ndarray]]] = {}     # per run, for the spread
    proto_traj = dict(TRAJ_KW, standstill_s=0.0, transition_s=0.0) if args.continuous_protocol else None
    for exp, (scenario, axis, _) in PROTOCOL.items():
        seeds, dur = plan[exp]
        runs = [simulate(s, dur, scenario, drives, proto_traj) for s in seeds]
        proto_runs[exp] = {n: [] for n in ESTIMATORS}
        for name, (kind, _) in ESTIMATORS.items():
            for d in runs:
                proto_runs[exp][name].append(
                    protocol_errors(d, run_estimator(make_estimator(name, kind, tuned[name], setup), d), axis))
        proto[exp] = {n: np.sum(v, axis=0) for n, v in proto_runs[exp].items()}
        log(f"  {exp}: {len(runs)} held-out run(s) × {dur:g} s done")
        del runs
    kt = np.concatenate(kf_times) * 1e6
    disc = discretization_timing(model)

    # 4. report ---------------------------------------------------------------------------------
    kf, gmo, gw = metrics["kf"], metrics["gmo"], metrics["gmo_weighted"]
    imp_F = 1.0 - kf["rms_F"] / gmo["rms_F"]
    imp_T = 1.0 - kf["rms_T"] / gmo["rms_T"]
    imp_Fw = 1.0 - kf["rms_F"] / gw["rms_F"]
    imp_Tw = 1.0 - kf["rms_T"] / gw["rms_T"]
    nees_lo, nees_hi = 6 * (1 - TARGET_NEES_REL), 6 * (1 + TARGET_NEES_REL)

    def pf(ok: bool) -> str:
        return "PASS" if ok else "MISS"

    print()
    print(f"held-out evaluation: seeds {plan['evaluation'][0]} × {plan['evaluation'][1]:g} s "
          f"(first {WARMUP_S:g} s of each run left out); true wrench RMS: "
          f"force {kf['ref_F']:.2f} N, torque {kf['ref_T']:.3f} N·m; zero-wrench time {kf['free_s']:.0f} s")
    hdr = f"{'metric':34s} {'kf':>16s} {'gmo (Jᵀ⁺)':>16s} {'gmo_weighted':>16s}"
    print(hdr)
    print("-" * len(hdr))
    rows = [
        ("tuning knob", f"Q_f {Q_f[0]:.3g}/{Q_f[3]:.3g}" + (f" τ {tau_f:.2g}" if tau_f else ""),
         f"K_O {K_O['gmo']:.3g}", f"K_O {K_O['gmo_weighted']:.3g}"),
        ("RMS force error (N)", *(f"{m['rms_F']:.3f}" for m in (kf, gmo, gw))),
        ("RMS torque error (N·m)", *(f"{m['rms_T']:.4f}" for m in (kf, gmo, gw))),
        ("90 % rise, force steps (median)", *(fmt_rise(m["rise_F"]) for m in (kf, gmo, gw))),
        ("90 % rise, torque steps (median)", *(fmt_rise(m["rise_T"]) for m in (kf, gmo, gw))),
        ("held steps, estimate/true (median)", *(fmt_ratio(m["ss_F"]) for m in (kf, gmo, gw))),
        ("contact min_force (tuned)", *(f"{tuned[n]['contact']['min_force']:g} N" for n in ESTIMATORS)),
        ("false contacts / min (free)", *(f"{m['contact']['false_per_min']:.2f}" for m in (kf, gmo, gw))),
        (f"  events ≥ {EVENT_MIN_FORCE:g} N detected", *(f"{m['contact']['detected']}/{m['contact']['events']}"
                                                         for m in (kf, gmo, gw))),
        ("  on, % of settled free time", *(f"{m['contact']['false_on'] * 100:.1f} %" for m in (kf, gmo, gw))),
        ("  bare 3σ rule: false/min, on %", *(f"{m['contact_3sigma']['false_per_min']:.1f}, "
                                              f"{m['contact_3sigma']['false_on'] * 100:.0f} %" for m in (kf, gmo, gw))),
        ("covariance_scale κ (κ runs)", *(f"{tuned[n]['covariance_scale']:.4g}" for n in ESTIMATORS)),
        ("NEES mean (6-D; ideal 6)", *(f"{m['nees']:.3g}" for m in (kf, gmo, gw))),
        ("NEES mean of the own Σ (κ = 1)", *(f"{m['nees'] * tuned[n]['covariance_scale']:.3g}"
                                             for n, m in zip(ESTIMATORS, (kf, gmo, gw)))),
        ("  90 % interval over the runs", *(f"{m['nees_ci'][0]:.3g}–{m['nees_ci'][1]:.3g}" for m in (kf, gmo, gw))),
        ("  per run, min–max", *(f"{min(m['nees_runs']):.3g}–{max(m['nees_runs']):.3g}" for m in (kf, gmo, gw))),
        ("NEES median (χ²₆ median 5.35)", *(f"{m['nees_median']:.3g}" for m in (kf, gmo, gw))),
        ("NEES mean, zero-wrench stretches", *(f"{m['nees_free']:.3g}" for m in (kf, gmo, gw))),
        ("NIS mean (ideal 7) all / free", f"{kf['nis']:.3g} / {kf['nis_free']:.3g}", "—", "—"),
    ]
    for r in rows:
        print(f"{r[0]:34s} {r[1]:>16s} {r[2]:>16s} {r[3]:>16s}")
    print()
    print("where the errors are (held-out; classes overlap): share of time, RMS per class, kf's improvement "
          "over gmo,\neach class's share of the summed squared torque error, and the mean NEES of κ·Σ in the class (6: "
          "consistent there)")
    hdr = (f"{'class':26s} {'time':>5s} | {'kf F':>6s} {'gmo F':>6s} {'kf T':>6s} {'gmo T':>6s} | "
           f"{'F imp':>6s} {'T imp':>6s} | {'kf ΣeT²':>7s} {'gmo ΣeT²':>8s} | {'kf NEES':>7s} {'gmo NEES':>8s}")
    print(hdr)
    print("-" * len(hdr))
    for k in BREAKDOWN:
        (n, kF, kT, kN), (_, gF, gT, gN) = parts["kf"][k], parts["gmo"][k]
        if n == 0:
            print(f"{k:26s} {0:5.2f} | (no samples)")
            continue
        print(f"{k:26s} {n / n_all:5.2f} | {math.sqrt(kF / n):6.3f} {math.sqrt(gF / n):6.3f} "
              f"{math.sqrt(kT / n):6.3f} {math.sqrt(gT / n):6.3f} | {1 - math.sqrt(kF / gF):6.0%} "
              f"{1 - math.sqrt(kT / gT):6.0%} | {kT / (kf['rms_T'] ** 2 * n_all):7.0%} "
              f"{gT / (gmo['rms_T'] ** 2 * n_all):8.0%} | {kN / n:7.3g} {gN / n:8.3g}")
    print()
    print("the paper's protocol (Wahrburg et al. Sec. III-C: the arm moving, free ~3 s, then one contact along one "
          "base axis;\nRMS error of that component, and of all three force / torque components), held-out runs, "
          + ("trajectory without standstills (--continuous-protocol)" if args.continuous_protocol
             else "the bench's trajectory"))
    hdr = f"{'experiment':34s} {'kf':>16s} {'gmo (Jᵀ⁺)':>16s} {'gmo_weighted':>16s} {'kf lower':>9s}"
    print(hdr)
    print("-" * len(hdr))
    prot_imp: dict[str, float] = {}
    prot_spread: dict[str, list[float]] = {}
    prot_ci: dict[str, tuple[float, float]] = {}
    for exp, (_, axis, label) in PROTOCOL.items():
        seeds, dur = plan[exp]
        r = {n: proto[exp][n] for n in ESTIMATORS}
        unit = "N" if axis < 3 else "N·m"
        for i, what in ((1, f"{label} ({unit})"), (2, "‖F‖ all axes (N)"), (3, "‖T‖ all axes (N·m)")):
            vals = {n: math.sqrt(v[i] / v[0]) for n, v in r.items()}
            imp = 1.0 - vals["kf"] / vals["gmo"]
            if i == 1:
                prot_imp[exp] = imp
                prot_spread[exp] = [1.0 - math.sqrt(k[1] / g[1]) for k, g in zip(proto_runs[exp]["kf"],
                                                                                proto_runs[exp]["gmo"])]
            print(f"{(exp + ' ' + str(len(seeds)) + '×' + f'{dur:g} s: ' if i == 1 else '  ') + what:34s} "
                  + " ".join(f"{vals[n]:16.4f}" for n in ESTIMATORS) + f" {imp:9.0%}")
        sp = prot_spread[exp]
        goal = TARGET_FORCE_IMPROVEMENT if axis < 3 else TARGET_TORQUE_IMPROVEMENT
        prot_ci[exp] = bootstrap_improvement(proto_runs[exp]["kf"], proto_runs[exp]["gmo"])
        print(f"  {label}, kf lower per run: min {min(sp):.0%}, median {float(np.median(sp)):.0%}, max {max(sp):.0%}; "
              f"{sum(v >= goal for v in sp)} of {len(sp)} runs ≥ {goal:.0%}; pooled, 90 % bootstrap interval "
              f"over the runs {prot_ci[exp][0]:.1%}–{prot_ci[exp][1]:.1%}")
    print()
    print("flags (calibration and tuning outcomes that make no sense): "
          + ("none" if not FLAGS else "\n" + "\n".join(f"  FLAG  {f}" for f in FLAGS)))
    print()
    print("targets (SPEC §6)")
    checks = [
        (f"paper protocol, force experiment: RMS f_y error kf vs gmo {prot_imp['paper_force'] * 100:+.1f} % lower",
         f"≥ {TARGET_FORCE_IMPROVEMENT * 100:.0f} %", prot_imp["paper_force"] >= TARGET_FORCE_IMPROVEMENT),
        (f"paper protocol, torque experiment: RMS τ_z error kf vs gmo {prot_imp['paper_torque'] * 100:+.1f} % lower",
         f"≥ {TARGET_TORQUE_IMPROVEMENT * 100:.0f} %", prot_imp["paper_torque"] >= TARGET_TORQUE_IMPROVEMENT),
        (f"mixed scenarios, RMS force error kf vs gmo: {imp_F * 100:+.1f} % lower (kf vs gmo_weighted {imp_Fw * 100:+.1f} %)",
         f"≥ {TARGET_FORCE_IMPROVEMENT * 100:.0f} %", imp_F >= TARGET_FORCE_IMPROVEMENT),
        (f"mixed scenarios, RMS torque error kf vs gmo: {imp_T * 100:+.1f} % lower (kf vs gmo_weighted {imp_Tw * 100:+.1f} %)",
         f"≥ {TARGET_TORQUE_IMPROVEMENT * 100:.0f} %", imp_T >= TARGET_TORQUE_IMPROVEMENT),
        (f"mixed scenarios, kf NEES mean {kf['nees']:.3g} (κ = {tuned['kf']['covariance_scale']:.4g} from the κ "
         f"runs; its own Σ: {kf['nees'] * tuned['kf']['covariance_scale']:.3g}; 90 % interval over the runs "
         f"{kf['nees_ci'][0]:.3g}–{kf['nees_ci'][1]:.3g})",
         f"{nees_lo:.1f}–{nees_hi:.1f}", nees_lo <= kf["nees"] <= nees_hi),
        (f"kf step: mean {kt.mean():.1f} µs, median {np.median(kt):.1f} µs, 10th pct {np.percentile(kt, 10):.1f} µs "
         f"(over {kt.size} evaluation steps)",
         f"≤ {TARGET_STEP_US:.0f} µs (median)", float(np.median(kt)) <= TARGET_STEP_US),
        (f"discretization: closed form {disc['closed_med']:.1f} µs vs expm/Van Loan {disc['expm_med']:.1f} µs "
         f"(medians; bests {disc['closed_best']:.1f} / {disc['expm_best']:.1f}): {disc['ratio_med']:.1f}× "
         f"(bests {disc['ratio_best']:.1f}×), max diff {disc['max_diff']:.1e}",
         f"≥ {TARGET_DISC_RATIO:.0f}× (medians)", disc["ratio_med"] >= TARGET_DISC_RATIO),
    ]
    for text, target, ok in checks:
        print(f"  {pf(ok)}  {text}  [target {target}]")

    if args.json:
        def row(metric, value, unit, target=None, met=None):
            return {"metric": metric, "value": value, "unit": unit, "target": target, "met": met}

        def med(v):
            a = np.array(v, float)
            a = a[np.isfinite(a)]
            return float(np.median(a)) * 1e3 if a.size else None

        summary = [
            row("mixed scenarios: RMS force error kf / gmo", f"{kf['rms_F']:.3f} / {gmo['rms_F']:.3f}", "N"),
            row("mixed scenarios: RMS force error, kf lower than gmo by", imp_F * 100, "%", f"≥ {TARGET_FORCE_IMPROVEMENT * 100:.0f} %",
                bool(imp_F >= TARGET_FORCE_IMPROVEMENT)),
            row("mixed scenarios: RMS torque error kf / gmo", f"{kf['rms_T']:.4f} / {gmo['rms_T']:.4f}", "N·m"),
            row("mixed scenarios: RMS torque error, kf lower than gmo by", imp_T * 100, "%", f"≥ {TARGET_TORQUE_IMPROVEMENT * 100:.0f} %",
                bool(imp_T >= TARGET_TORQUE_IMPROVEMENT)),
            row("RMS force / torque error, kf lower than gmo_weighted by",
                f"{imp_Fw * 100:.1f} / {imp_Tw * 100:.1f}", "%"),
            row("paper protocol: RMS f_y error, kf lower than gmo by", prot_imp["paper_force"] * 100, "%",
                f"≥ {TARGET_FORCE_IMPROVEMENT * 100:.0f} %", bool(prot_imp["paper_force"] >= TARGET_FORCE_IMPROVEMENT)),
            row("paper protocol: RMS τ_z error, kf lower than gmo by", prot_imp["paper_torque"] * 100, "%",
                f"≥ {TARGET_TORQUE_IMPROVEMENT * 100:.0f} %",
                bool(prot_imp["paper_torque"] >= TARGET_TORQUE_IMPROVEMENT)),
            row("mixed scenarios: kf NEES mean (6-D)", kf["nees"], "", f"{nees_lo:.1f}–{nees_hi:.1f}",
                bool(nees_lo <= kf["nees"] <= nees_hi)),
            row("kf NEES mean of its own covariance (κ = 1)", kf["nees"] * tuned["kf"]["covariance_scale"], ""),
            row("kf NIS mean (7-D)", kf["nis"], ""),
            row("90 % rise force steps, kf / gmo (median)", f"{med(kf['rise_F'])} / {med(gmo['rise_F'])}", "ms"),
            row("false contacts kf / gmo / gmo_weighted",
                " / ".join(f"{m['contact']['false_per_min']:.2f}" for m in (kf, gmo, gw)), "1/min"),
            row("kf step, median over the evaluation", float(np.median(kt)), "µs", f"≤ {TARGET_STEP_US:.0f}",
                bool(np.median(kt) <= TARGET_STEP_US)),
            row("discretization expm/closed form, medians", disc["ratio_med"], "×", f"≥ {TARGET_DISC_RATIO:.0f}",
                bool(disc["ratio_med"] >= TARGET_DISC_RATIO)),
        ]
        details = {n: {k: v for k, v in m.items()} for n, m in metrics.items()}
        for n in ("kf", "gmo", "gmo_weighted"):
            details[n]["breakdown"] = {k: {"samples": int(v[0]), "rms_F": math.sqrt(v[1] / v[0]) if v[0] else None,
                                           "rms_T": math.sqrt(v[2] / v[0]) if v[0] else None,
                                           "nees": v[3] / v[0] if v[0] else None}
                                       for k, v in parts[n].items()}
        Path(args.json).write_text(json.dumps({
            "summary": summary, "flags": FLAGS, "metrics": details, "plan": plan, "sim": SIM_KW, "trajectory": TRAJ_KW,
            "tuned": {"Q_f": Q_f, "wrench_time_constant_s": tau_f, "K_O": K_O, "contact": {n: tuned[n]["contact"] for n in ESTIMATORS},
                      "covariance_scale": {n: tuned[n]["covariance_scale"] for n in ESTIMATORS}},
            "paper_protocol": {exp: {**{n: {"samples": int(v[0]), "rms_axis": math.sqrt(v[1] / v[0]),
                                            "rms_F": math.sqrt(v[2] / v[0]), "rms_T": math.sqrt(v[3] / v[0])}
                                        for n, v in proto[exp].items()},
                                     "kf_lower_per_run": prot_spread[exp],
                                     "kf_lower_bootstrap_90": prot_ci[exp]} for exp in PROTOCOL},
            "kf_step_us": {"mean": float(kt.mean()), "median": float(np.median(kt)),
                           "p10": float(np.percentile(kt, 10))},
            "discretization": disc}, indent=2, default=float))

    if not args.no_write:
        entries = [{"name": n, "type": ESTIMATORS[n][0], **tuned[n]} for n in ESTIMATORS]
        header = (f"# Generated by bench/kalman_vs_gmo.py{' --quick' if args.quick else ''}: arm7 estimators, "
                  f"noise calibrated on free-motion runs\n# (robot_seed {SIM_KW['robot_seed']}, seeds "
                  f"{plan['calibration'][0]}), Q_f / K_O tuned, covariance_scale and contact gates calibrated on wrench runs\n"
                  f"# (seeds {plan['tuning'][0]}; κ and gates: {plan['kappa'][0]}); trajectory: {'staggered' if TRAJ_KW['stagger'] else 'synchronous'} standstills.\n"
                  "# The `estimators:` list of a config (paste under `estimators:`). Do not edit by hand.\n")
        write_config(args.out, entries, header)
        ok = validate_config(args.out, setup, tuned)
        log(f"wrote {args.out} ({', '.join(ok)} validated through their params_model and as the "
            "`estimators:` of config/arm7.yaml)")
    log("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
