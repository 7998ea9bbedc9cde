#!/usr/bin/env python3
"""Estimator step time and closed-form vs expm discretization (SPEC §6), in one run.

Targets (SPEC §6): the 7-DOF Kalman wrench estimator's step ≤ 40 µs, and its closed-form
discretization ≥ 10× faster than a ``scipy.linalg.expm`` Van Loan discretization of the same
(A_c, B_c, Q_c, T), measured in the same run.

Inputs: the arm7 plant (``gatewayd.sim.arm7``: nominal URDF + rotor armature as the estimators'
model, a ±5 % heavier/lighter TRUE robot, friction-model error, current noise) runs its default
trajectory with the default random wrench scenario; its measured q, q̇, τ are fed to each
estimator as the runtime does (``EstimatorOutput = est.step(t, {"joints": GroupView}, True)``,
t in epoch seconds, 1 kHz). Estimator parameters: the nominal friction of arm7 and the
defaults of the params models (``kalman``: Q_f, P0_f defaults; ``gmo``/``gmo_weighted``: K_O
default), so every step does its full work (predict, correct, contact probability).

Rows:

* ``kalman`` (n_ext = 6), ``kalman`` (n_ext = 3, point contact), ``gmo``, ``gmo_weighted``:
  wall time of each ``step`` call (``time.perf_counter_ns`` around the call), after a warm-up;
  median / mean / p99 over ``--steps`` steps (default 20 000), plus the best mean over
  batches of 500 steps (the figure ``python -m gatewayd.estimators.kalman`` prints). The four
  estimators take turns batch by batch, so machine noise hits them alike.
* discretization: ``ClosedFormDiscretization`` called exactly as the Kalman step calls it (the
  previous Jᵀ already in its workspace, where the step stores it; the estimator's read-only
  Q_c,f), also with Jᵀ copied in on every call (what any other caller pays), and
  ``discretize_expm`` (expm of the (D+N)² and (2D)² Van Loan matrices, eqs. 11a, 11c–e) of
  the same (A_c, B_c, Q_c, T) built by ``continuous_model``; per-call times, the three
  interleaved call by call (closed form in groups of 10 calls), median and 10th percentile,
  the ratios, and the largest difference between the two results.

The target verdicts: the Kalman step median; for the discretization, both the ratio of the
medians and that of the 10th percentiles (expm / closed form as used in the step) must reach
10× (under load the longer expm calls are interrupted more often, which inflates the ratio of
medians). On this shared 2-core machine the figures move with the load of other processes
(printed): compare runs made under similar load.

BLAS runs single-threaded (``OPENBLAS_NUM_THREADS=1`` etc., set before numpy is imported,
unless already set or ``--blas-threads`` says otherwise): that is how the estimator runs in
the daemon's cycle thread, and a multi-threaded expm on a busy 2-core machine only gets
noisier. The process is pinned to one CPU (``--cpu``; default the least busy one over 0.3 s), ``gc.freeze()``d
like the daemon; the garbage collector stays enabled. Benchmarks print; they never assert.

    .venv/bin/python bench/estimator_step.py [--steps 20000] [--disc-samples 3000] [--cpu N]
                                             [--blas-threads N] [--json FILE]
"""
from __future__ import annotations

import argparse
import os
import sys


def _early_blas_threads(argv: list[str]) -> str:
    """Apply --blas-threads (default 1) through the environment before numpy is imported."""
    n = "1"
    for i, a in enumerate(argv):
        if a == "--blas-threads" and i + 1 < len(argv):
            n = argv[i + 1]
        elif a.startswith("--blas-threads="):
            n = a.split("=", 1)[1]
    if n == "0":                                     # 0: leave the library default
        return "library default"
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, n)
    return f"{os.environ['OPENBLAS_NUM_THREADS']} (OPENBLAS_NUM_THREADS)"


_BLAS = _early_blas_threads(sys.argv[1:])

import gc  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:                       # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

from gatewayd.estimators.kalman import (ClosedFormDiscretization, KalmanWrenchEstimator,  # noqa: E402
                                        MomentumObserverEstimator,
                                        WeightedMomentumObserverEstimator, continuous_model,
                                        discretize_closed_form, discretize_expm)
from gatewayd.sim import arm7  # noqa: E402

try:                                                 # the runtime's input view (a dict subclass)
    from gatewayd.runtime import GroupView          # noqa: E402
except Exception:                                    # pragma: no cover - runtime not importable
    GroupView = None

STEP_TARGET_US = 40.0
RATIO_TARGET = 10.0
EPOCH = 1.7e9                                        # source times are epoch seconds
BATCH = 500                                          # steps per batch (turn-taking, best batch)
CLOSED_GROUP = 10                                    # closed-form calls per timed sample


# --------------------------------------------------------------------------------------------
# set-up
# --------------------------------------------------------------------------------------------
def _cpu_busy(cpus: list[int], interval: float = 0.3) -> dict[int, float]:
    """Busy fraction of each CPU over ``interval`` s, from /proc/stat (empty if unavailable)."""
    def sample() -> dict[int, tuple[int, int]]:
        out = {}
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith("cpu") and line[3:4].isdigit():
                    name, *vals = line.split()
                    v = [int(x) for x in vals]
                    idle = v[3] + (v[4] if len(v) > 4 else 0)
                    out[int(name[3:])] = (sum(v), idle)
        return out
    try:
        a = sample()
        time.sleep(interval)
        b = sample()
    except OSError:
        return {}
    busy = {}
    for c in cpus:
        if c in a and c in b and b[c][0] > a[c][0]:
            busy[c] = 1.0 - (b[c][1] - a[c][1]) / (b[c][0] - a[c][0])
    return busy


def pin_to_one_core(cpu: int | None) -> str:
    """Pin to ``cpu``, or (None) to the allowed CPU that was least busy over the last 0.3 s.

    (On the shared 2-core machine other benchmarks pin themselves to the last CPU; sharing a
    core with them doubles every figure here.)
    """
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity)"
    try:
        allowed = sorted(os.sched_getaffinity(0))
        how = "chosen"
        if cpu is None:
            busy = _cpu_busy(allowed)
            cpu = min(busy, key=busy.get) if busy else allowed[-1]
            how = ("least busy: " + ", ".join(f"CPU {c} {100 * b:.0f} %" for c, b in sorted(busy.items()))
                   if busy else "last allowed")
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu} of {allowed} ({how})"
    except OSError as e:
        return f"not pinned ({e})"


def simulate(n: int, seed: int) -> dict[str, np.ndarray]:
    """n samples of the arm7 plant: default trajectory, default random wrench scenario."""
    dt = 1e-3
    params = arm7.Arm7SimParams(seed=seed, robot_seed=0, dt=dt,
                                wrench=arm7.default_scenario(n * dt + 1.0, seed=seed))
    return arm7.run(arm7.Arm7Plant(params), n)


def estimator_params(n_ext: int) -> dict:
    nf = arm7.FrictionParams.arm7_nominal()
    return {"tcp_frame": arm7.TCP_FRAME, "point_contact": n_ext == 3,
            "friction": {"c_C": nf.c_C.tolist(), "c_S": nf.c_S.tolist(), "v_S": nf.v_S.tolist(),
                         "c_V": nf.c_V.tolist()}}


def make_estimators(model) -> dict:
    cases = [("kalman (n_ext 6)", KalmanWrenchEstimator, 6),
             ("kalman (n_ext 3)", KalmanWrenchEstimator, 3),
             ("gmo", MomentumObserverEstimator, 6),
             ("gmo_weighted", WeightedMomentumObserverEstimator, 6)]
    out = {}
    for label, cls, n_ext in cases:
        out[label] = cls(label, model, cls.params_model(**estimator_params(n_ext)), 1e-3)
    return out


# --------------------------------------------------------------------------------------------
# step timing
# --------------------------------------------------------------------------------------------
def time_steps(ests: dict, ts: list[float], inputs: list[dict], warmup: int) -> dict:
    """Per-step ns of every estimator; the estimators take turns batch by batch."""
    n = len(ts)
    samples = {k: np.empty(n, dtype=np.int64) for k in ests}
    clock = time.perf_counter_ns
    for b0 in range(0, n, BATCH):
        b1 = min(n, b0 + BATCH)
        for label, est in ests.items():
            step, out = est.step, samples[label]
            for k in range(b0, b1):
                inp, t = inputs[k], ts[k]
                t0 = clock()
                step(t, inp, True)
                out[k] = clock() - t0
    res = {}
    for label, s in samples.items():
        us = s[warmup:] / 1e3
        nb = len(us) // BATCH
        batch_means = us[:nb * BATCH].reshape(nb, BATCH).mean(axis=1)
        res[label] = {"n": int(us.size), "median": float(np.median(us)), "mean": float(us.mean()),
                      "p99": float(np.percentile(us, 99)), "max": float(us.max()),
                      "best_batch": float(batch_means.min())}
    return res


# --------------------------------------------------------------------------------------------
# discretization timing
# --------------------------------------------------------------------------------------------
def time_discretization(kf: KalmanWrenchEstimator, samples: int) -> dict:
    """Closed form as the Kalman step calls it (and with Jᵀ copied in) vs expm Van Loan."""
    N, n = kf.N, kf.n_ext
    JT = kf.JT_prev.copy()                         # a real Jᵀ, Q_c,p and T from the run
    qcp = kf.qc_p.copy()
    qcf = kf.Qc_f                                  # read-only, as in the filter
    T = 1e-3
    disc = ClosedFormDiscretization(N, n)
    JT_ws = getattr(disc, "JT", None)              # where the step stores the previous Jᵀ
    if JT_ws is None:                              # (a discretization without that workspace
        JT_ws = kf.JT_prev                         #  reads the estimator's JT_prev as it is)
    else:
        np.copyto(JT_ws, JT)
    A_c, B_c, Q_c = continuous_model(JT, qcp, qcf)
    clock = time.perf_counter_ns
    ws, cp, vl = (np.empty(samples) for _ in range(3))
    G = CLOSED_GROUP
    for _ in range(50):                            # warm-up
        disc(JT_ws, qcp, qcf, T)
        discretize_expm(A_c, B_c, Q_c, T)
    for i in range(samples):
        t0 = clock()
        for _ in range(G):
            disc(JT_ws, qcp, qcf, T)
        t1 = clock()
        for _ in range(G):
            disc(JT, qcp, qcf, T)                  # copies Jᵀ into the workspace each call
        t2 = clock()
        discretize_expm(A_c, B_c, Q_c, T)
        t3 = clock()
        ws[i], cp[i], vl[i] = (t1 - t0) / G, (t2 - t1) / G, (t3 - t2)
    A1, Q1 = disc(JT_ws, qcp, qcf, T)
    _, B1, _ = discretize_closed_form(JT, qcp, qcf, T)
    A2, B2, Q2 = discretize_expm(A_c, B_c, Q_c, T)
    err = {"A": float(np.abs(A1 - A2).max()), "B": float(np.abs(B1 - B2).max()),
           "Q_rel": float(np.abs(Q1 - Q2).max() / np.abs(Q2).max())}

    def stats(x: np.ndarray) -> dict:
        us = x / 1e3
        return {"median": float(np.median(us)), "p10": float(np.percentile(us, 10)),
                "mean": float(us.mean())}

    r = {"closed_step": stats(ws), "closed_copy": stats(cp), "expm": stats(vl), "max_diff": err,
         "D": N + n, "samples": samples, "T": T}
    r["ratio"] = r["expm"]["median"] / r["closed_step"]["median"]
    r["ratio_p10"] = r["expm"]["p10"] / r["closed_step"]["p10"]
    r["ratio_copy"] = r["expm"]["median"] / r["closed_copy"]["median"]
    return r


# --------------------------------------------------------------------------------------------
def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=20000, help="timed steps per estimator (≥ 20000)")
    ap.add_argument("--warmup", type=int, default=1000, help="untimed steps first")
    ap.add_argument("--disc-samples", type=int, default=3000, help="timed discretization samples")
    ap.add_argument("--seed", type=int, default=1, help="simulation run seed")
    ap.add_argument("--cpu", type=int, default=None,
                    help="CPU to pin to (default: the least busy allowed CPU, sampled for 0.3 s)")
    ap.add_argument("--blas-threads", type=int, default=1,
                    help="BLAS threads (applied before numpy is imported; 0: library default)")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = ap.parse_args(argv)

    pin = pin_to_one_core(args.cpu)
    n = args.warmup + args.steps
    t_sim = time.perf_counter()
    sim = simulate(n, args.seed)
    t_sim = time.perf_counter() - t_sim
    model = arm7.load_arm7_model()                  # URDF + ARM7_ARMATURE (model.armature)
    ests = make_estimators(model)
    ts = (EPOCH + sim["t"]).tolist()
    view = GroupView if GroupView is not None else dict
    inputs = [{"joints": view({"q": sim["q"][k], "dq": sim["dq"][k], "tau": sim["tau"][k]})}
              for k in range(n)]

    print(f"estimator step and discretization timing (SPEC §6); {pin}; BLAS threads {_BLAS}; "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"inputs: arm7 plant, default trajectory + random wrench scenario (seed {args.seed}), "
          f"{n} samples at 1 kHz ({t_sim:.1f} s to simulate); model: arm7 URDF + armature, "
          f"nominal friction; {args.warmup} warm-up steps, then {args.steps} timed")
    gc.collect()
    gc.freeze()
    steps = time_steps(ests, ts, inputs, args.warmup)
    disc = time_discretization(ests["kalman (n_ext 6)"], args.disc_samples)
    load = os.getloadavg()

    print()
    print(f"{'estimator step':20s} {'median':>8s} {'mean':>8s} {'p99':>8s} {'best batch':>11s}"
          f"   target (median)")
    for label, r in steps.items():
        target = ""
        if label.startswith("kalman"):
            target = f"≤ {STEP_TARGET_US:.0f} µs  {verdict(r['median'] <= STEP_TARGET_US)}"
        print(f"{label:20s} {r['median']:6.1f}µs {r['mean']:6.1f}µs {r['p99']:6.1f}µs "
              f"{r['best_batch']:9.1f}µs   {target}")
    c, cc, v = disc["closed_step"], disc["closed_copy"], disc["expm"]
    print()
    print(f"discretization, D = {disc['D']} (per call; {disc['samples']} interleaved samples)"
          f"{'':4s}{'median':>8s} {'p10':>8s}")
    print(f"{'  closed form, as in the Kalman step':46s}{c['median']:6.2f}µs {c['p10']:6.2f}µs")
    print(f"{'  closed form, Jᵀ copied in every call':46s}{cc['median']:6.2f}µs {cc['p10']:6.2f}µs")
    print(f"{'  scipy expm, Van Loan (11a, 11c–e)':46s}{v['median']:6.1f}µs {v['p10']:6.1f}µs")
    ok_ratio = min(disc["ratio"], disc["ratio_p10"]) >= RATIO_TARGET
    print(f"  ratio expm / closed form: {disc['ratio']:.1f}× (medians; p10: {disc['ratio_p10']:.1f}×; "
          f"Jᵀ copied in: {disc['ratio_copy']:.1f}×)   target ≥ {RATIO_TARGET:.0f}×  "
          f"{verdict(ok_ratio)}")
    e = disc["max_diff"]
    print(f"  closed form vs expm: max |ΔA| {e['A']:.1e}, |ΔB| {e['B']:.1e}, "
          f"max |ΔQ| / max |Q| {e['Q_rel']:.1e}")
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in load)}")

    if args.json:
        kf6, kf3 = steps["kalman (n_ext 6)"], steps["kalman (n_ext 3)"]
        summary = [
            _row("kalman step (n_ext 6), median", kf6["median"], "µs", f"≤ {STEP_TARGET_US:g}",
                 kf6["median"] <= STEP_TARGET_US),
            _row("kalman step (n_ext 3), median", kf3["median"], "µs", f"≤ {STEP_TARGET_US:g}",
                 kf3["median"] <= STEP_TARGET_US),
            _row("kalman step (n_ext 6), p99", kf6["p99"], "µs"),
            _row("gmo step, median", steps["gmo"]["median"], "µs"),
            _row("gmo_weighted step, median", steps["gmo_weighted"]["median"], "µs"),
            _row("closed-form discretization, median", c["median"], "µs"),
            _row("expm Van Loan discretization, median", v["median"], "µs"),
            _row("ratio expm / closed form, medians", disc["ratio"], "×", f"≥ {RATIO_TARGET:g}",
                 disc["ratio"] >= RATIO_TARGET),
            _row("ratio expm / closed form, 10th percentiles", disc["ratio_p10"], "×",
                 f"≥ {RATIO_TARGET:g}", disc["ratio_p10"] >= RATIO_TARGET),
        ]
        Path(args.json).write_text(json.dumps({"summary": summary, "steps": steps,
                                               "discretization": disc, "pin": pin,
                                               "blas_threads": _BLAS, "loadavg_end": load},
                                              indent=2))
    return 0


def _row(metric: str, value: float, unit: str, target: str | None = None,
         met: bool | None = None) -> dict:
    """A summary row for bench/run_all.py."""
    return {"metric": metric, "value": value, "unit": unit, "target": target, "met": met}


if __name__ == "__main__":
    sys.exit(main())
