#!/usr/bin/env python3
"""Quasi-static soft-arm TCP force estimator (Pilch et al.) on the soft_arm simulator (SPEC §6).

Held-out runs of ``gatewayd.sim.soft_arm`` (scenario ``default``: slow moves between random
poses, holds, thread pulls along random fixed directions during holds and moves, pushes along
the tool axis during holds, free stretches; seeds ``SEED0 + i``, never used by tests) through
``gatewayd.estimators.quasi_static.QuasiStaticEstimator`` with its default parameters (nothing
is tuned on these runs). The simulated friction and model deviations follow the estimator's
noise model (sim docstring), so the coverage of the σ intervals is a consistency check.

Two estimator instances see the same samples: ``est`` (defaults: publishes P_C,stat at rest,
P_C,dyn while moving) and ``ctrl`` (``ctrl_direction: [0, 0, -1]`` in TCP axes, ``publish:
ctrl``: eqs. 16–18, the hybrid force control's push along z^T).

Metrics (a "contact sample" has ‖F_true‖ ≥ 2 N, the paper's blue sections of Fig. 4):

* mean force error ‖F̂ − F‖ in contact and over all samples (paper, hardware: 1.68 N and
  2.06 N; the paper's figure compares μ_C = ‖F̂‖ with ‖F‖, so |‖F̂‖ − ‖F‖| is shown too);
* direction error e∠ = angle(F̂, F), eq. (15), mean over contact samples (paper: about 20°);
* P_C,dyn in every contact: per contact event the minimum of P_C,dyn over its samples with
  ‖F‖ ≥ 2 N; target: ≥ 99 % in every contact (SPEC §6). Also: the share of contacts meeting
  it, the share of contact samples with P_C,dyn ≥ 99 %, and F*, the force above which every
  contact sample has P_C,dyn ≥ 99 %;
* P_C,ctrl for the pushes (known direction −z^T): share of push samples ≥ 2 N detected
  (P_C,ctrl ≥ 99.73 %; paper: contacts detected for forces > 2 N);
* false contacts in free static poses (F = 0, not moving): share of samples with the published
  decision on, and episodes (runs of such samples) per minute; for ``est``, for P_C,dyn ≥
  99.73 %, and for ``ctrl``;
* coverage: share of samples with |F̂_i − F_i| ≤ kσ_i, k = 1, 2, 3, per base axis i, σ_i² the
  published covariance's diagonal (stat or dyn by the motion state), pooled over axes and
  samples; targets 68.27 / 95.45 / 99.73 % ± 3 points (SPEC §6);
* estimator step time: per-step means over batches of 100 steps (best batch and median; the
  best batch is the figure least disturbed by other load on a shared machine); target ≤ 25 µs.

Benchmarks print; they never assert. Full run about 3–5 min on the 2-core machine, --quick
about 30 s.

    .venv/bin/python bench/soft_arm.py [--quick] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.report import TargetTable  # noqa: E402
from gatewayd.estimators.quasi_static import QuasiStaticEstimator, measure_step_time  # noqa: E402
from gatewayd.sim.soft_arm import SoftArmPlant, SoftArmSimParams  # noqa: E402

SEED0 = 1000
F_CONTACT = 2.0          # N: contact samples (paper Fig. 4)
P_DYN_TARGET = 0.99
P_DETECT = 0.9973
COVER = {1: 0.6827, 2: 0.9545, 3: 0.9973}


def simulate(seed: int, duration: float, dt: float, scenario: str = "default") -> dict[str, np.ndarray]:
    plant = SoftArmPlant(SoftArmSimParams(seed=seed, dt=dt, scenario=scenario))
    est = QuasiStaticEstimator.default("est")
    ctrl = QuasiStaticEstimator.default("ctrl", ctrl_direction=[0.0, 0.0, -1.0], publish="ctrl")
    n = int(round(duration / dt))
    r = {k: np.empty((n, 3)) for k in ("f", "fh")}
    r["cov"] = np.empty((n, 3, 3))
    for k in ("p_stat", "p_dyn", "p_ctrl", "t"):
        r[k] = np.empty(n)
    for k in ("moving", "contact", "ctrl_contact", "est_moving"):
        r[k] = np.empty(n, bool)
    r["cid"] = np.empty(n, int)
    r["push"] = np.empty(n, bool)
    joints = {"q": plant.q_meas, "dq": plant.dq_meas}       # views: the plant updates them in place
    inputs = {"joints": joints, "pressures": {"p": plant.pressures}}
    for k in range(n):
        plant.step()
        out = est.step(plant.t, inputs, True)
        oc = ctrl.step(plant.t, inputs, True)
        r["t"][k] = plant.t
        r["f"][k] = plant.f_true
        r["fh"][k] = out.wrench.force
        r["cov"][k] = out.wrench.cov
        pc = out.extra["p_c"]
        r["p_stat"][k] = pc["stat"]
        r["p_dyn"][k] = pc["dyn"]
        r["p_ctrl"][k] = oc.contact.p_contact
        r["contact"][k] = out.contact.contact
        r["ctrl_contact"][k] = oc.contact.contact
        r["moving"][k] = plant.moving
        r["est_moving"][k] = out.extra["moving"]
        r["cid"][k] = plant.contact_id + 100000 * seed if plant.contact_id >= 0 else -1
        r["push"][k] = plant.contact is not None and plant.contact.kind == "push"
    r["saturated"] = np.array([plant.n_saturated])
    return r


def concat(runs: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([r[k] for r in runs]) for k in runs[0]}


def episodes(x: np.ndarray, sel: np.ndarray) -> int:
    """Number of maximal runs of consecutive samples with x and sel both true."""
    y = x & sel
    return int(y[0]) + int(np.sum(y[1:] & ~y[:-1]))


def metrics(r: dict[str, np.ndarray], dt: float) -> dict[str, float]:
    f, fh, cov = r["f"], r["fh"], r["cov"]
    mag = np.linalg.norm(f, axis=1)
    err = np.linalg.norm(fh - f, axis=1)
    mag_err = np.abs(np.linalg.norm(fh, axis=1) - mag)
    inc = mag >= F_CONTACT
    m: dict[str, float] = {}
    m["n_samples"] = len(mag)
    m["err_contact"] = float(err[inc].mean())
    m["err_all"] = float(err.mean())
    m["mag_err_contact"] = float(mag_err[inc].mean())
    m["mag_err_all"] = float(mag_err.mean())
    cosang = np.einsum("ij,ij->i", fh[inc], f[inc]) / (np.linalg.norm(fh[inc], axis=1) * mag[inc])
    m["dir_err_deg"] = float(np.degrees(np.arccos(np.clip(cosang, -1, 1))).mean())

    # P_C,dyn per contact
    cids = np.unique(r["cid"][inc])
    mins = np.array([r["p_dyn"][inc & (r["cid"] == c)].min() for c in cids])
    m["n_contacts"] = len(cids)
    m["p_dyn_min"] = float(mins.min()) if len(mins) else math.nan
    m["contacts_ok"] = float(np.mean(mins >= P_DYN_TARGET)) if len(mins) else math.nan
    # by kind: pulls at rest, pulls while moving, pushes
    kinds = []
    for c in cids:
        sel = inc & (r["cid"] == c)
        kinds.append("push" if r["push"][sel].any() else ("pull_moving" if r["moving"][sel].any() else "pull_rest"))
    kinds = np.array(kinds)
    for kind in ("pull_rest", "pull_moving", "push"):
        km = kinds == kind
        m[f"n_{kind}"] = int(km.sum())
        m[f"ok_{kind}"] = int(np.sum(mins[km] >= P_DYN_TARGET))
    m["samples_ok"] = float(np.mean(r["p_dyn"][inc] >= P_DYN_TARGET))
    bad = inc & (r["p_dyn"] < P_DYN_TARGET)
    m["f_star"] = float(mag[bad].max()) if bad.any() else F_CONTACT
    for lo, hi in ((2, 4), (4, 6), (6, 8.01)):
        band = (mag >= lo) & (mag < hi)
        m[f"samples_ok_{lo}_{int(hi)}"] = float(np.mean(r["p_dyn"][band] >= P_DYN_TARGET)) if band.any() else math.nan
    # P_C,ctrl for pushes
    push = inc & r["push"]
    m["push_detect"] = float(np.mean(r["p_ctrl"][push] >= P_DETECT)) if push.any() else math.nan
    pcids = np.unique(r["cid"][push])
    m["push_min"] = float(min(r["p_ctrl"][push & (r["cid"] == c)].min() for c in pcids)) if len(pcids) else math.nan
    m["n_push"] = len(pcids)

    # false contacts: F = 0, at rest
    free = (mag == 0.0) & ~r["moving"]
    minutes = free.sum() * dt / 60.0
    m["free_minutes"] = float(minutes)
    m["false_frac"] = float(r["contact"][free].mean())
    m["false_per_min"] = episodes(r["contact"], free) / minutes
    pd = r["p_dyn"] >= P_DETECT
    m["false_frac_dyn"] = float(pd[free].mean())
    m["false_frac_ctrl"] = float(r["ctrl_contact"][free].mean())
    m["false_per_min_ctrl"] = episodes(r["ctrl_contact"], free) / minutes

    # coverage per axis with the published covariance
    sd = np.sqrt(np.einsum("kii->ki", cov))
    z = np.abs(fh - f) / sd
    for k in COVER:
        m[f"cover_{k}"] = float(np.mean(z <= k))
        m[f"cover_{k}_static"] = float(np.mean(z[~r["moving"]] <= k))
        m[f"cover_{k}_moving"] = float(np.mean(z[r["moving"]] <= k))
    m["moving_share"] = float(r["moving"].mean())
    m["mode_agree"] = float(np.mean(r["moving"] == r["est_moving"]))
    m["saturated"] = int(r["saturated"].sum())
    return m


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer and shorter runs (about 30 s)")
    ap.add_argument("--runs", type=int, help="number of held-out runs (default 8, quick 3)")
    ap.add_argument("--duration", type=float, help="s per run (default 1200, quick 400)")
    ap.add_argument("--dt", type=float, default=0.01, help="plant / estimator period, s (default 0.01)")
    ap.add_argument("--json", help="write the summary rows here (bench/run_all.py)")
    args = ap.parse_args(argv)
    runs = args.runs or (3 if args.quick else 8)
    duration = args.duration or (400.0 if args.quick else 1200.0)

    t0 = time.monotonic()
    res = concat([simulate(SEED0 + i, duration, args.dt) for i in range(runs)])
    m = metrics(res, args.dt)
    sim_s = time.monotonic() - t0
    step = measure_step_time(20000 if args.quick else 60000, batch=100)
    step_best, step_med = float(step.min()), float(np.median(step))
    step_c = measure_step_time(20000, batch=100, ctrl_direction=[0.0, 0.0, -1.0], publish="ctrl")
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = math.nan

    print(f"soft_arm: {runs} held-out runs × {duration:.0f} s at dt = {args.dt * 1e3:.0f} ms "
          f"(seeds {SEED0}..{SEED0 + runs - 1}), {m['n_samples']} samples, {m['n_contacts']} contacts "
          f"≥ {F_CONTACT:.0f} N ({m['n_push']} pushes), moving {100 * m['moving_share']:.0f} % of the time, "
          f"free static {m['free_minutes']:.1f} min; simulated in {sim_s:.0f} s; pressure saturations "
          f"{m['saturated']}; estimator/plant motion state agree on {100 * m['mode_agree']:.2f} % of samples")
    table = TargetTable()
    row = table.row

    row("mean force error ‖F̂−F‖, contact (‖F‖ ≥ 2 N)", m["err_contact"], "N", "paper hw: 1.68", None)
    row("mean force error ‖F̂−F‖, all samples", m["err_all"], "N", "paper hw: 2.06", None)
    row("mean |‖F̂‖−‖F‖|, contact", m["mag_err_contact"], "N", "paper hw: 1.68", None)
    row("mean |‖F̂‖−‖F‖|, all samples", m["mag_err_all"], "N", "paper hw: 2.06", None)
    row("mean direction error e∠ (15), contact", m["dir_err_deg"], "deg", "paper hw: ≈ 20", None, "{:.1f}")
    row("min over contacts of min P_C,dyn (‖F‖ ≥ 2 N)", 100 * m["p_dyn_min"], "%", "≥ 99 (every contact)",
        m["p_dyn_min"] >= P_DYN_TARGET, "{:.1f}")
    row("contacts with P_C,dyn ≥ 99 % throughout", 100 * m["contacts_ok"], "%", "100", m["contacts_ok"] >= 1.0, "{:.1f}")
    row("  … pulls at rest / pulls moving / pushes (ok/all)",
        f"{m['ok_pull_rest']}/{m['n_pull_rest']}  {m['ok_pull_moving']}/{m['n_pull_moving']}  "
        f"{m['ok_push']}/{m['n_push']}", "", "", None, "{}")
    row("contact samples with P_C,dyn ≥ 99 %", 100 * m["samples_ok"], "%", "", None, "{:.1f}")
    for lo, hi in ((2, 4), (4, 6), (6, 8)):
        row(f"  … with {lo} N ≤ ‖F‖ < {hi} N", 100 * m[f"samples_ok_{lo}_{hi}"], "%", "", None, "{:.1f}")
    row("F*: P_C,dyn ≥ 99 % on every sample with ‖F‖ ≥ F*", m["f_star"], "N", "2", m["f_star"] <= F_CONTACT, "{:.1f}")
    row("push samples ≥ 2 N detected, P_C,ctrl ≥ 99.73 %", 100 * m["push_detect"], "%", "", None, "{:.1f}")
    row("false contact share, free static (P_C,stat)", 100 * m["false_frac"], "%", "", None, "{:.2f}")
    row("false contact episodes per minute, free static (P_C,stat)", m["false_per_min"], "1/min", "", None)
    row("false contact episodes per minute, free static (P_C,ctrl)", m["false_per_min_ctrl"], "1/min", "", None)
    row("free static samples with P_C,dyn ≥ 99.73 %", 100 * m["false_frac_dyn"], "%", "", None, "{:.2f}")
    row("false contact share, free static (P_C,ctrl)", 100 * m["false_frac_ctrl"], "%", "", None, "{:.2f}")
    for k, target in COVER.items():
        v = m[f"cover_{k}"]
        row(f"coverage of ±{k}σ (per axis, published Σ)", 100 * v, "%", f"{100 * target:.2f} ± 3",
            abs(v - target) <= 0.03, "{:.2f}")
        row("  … at rest / moving", f"{100 * m[f'cover_{k}_static']:.2f} / {100 * m[f'cover_{k}_moving']:.2f}",
            "%", "", None, "{}")
    row("estimator step time, best batch", step_best, "µs", "≤ 25", step_best <= 25.0, "{:.1f}")
    row("estimator step time, median batch", step_med, "µs", f"(load avg {load:.1f})", None, "{:.1f}")
    row("  … with ctrl_direction, publish: ctrl (best / median)",
        f"{step_c.min():.1f} / {np.median(step_c):.1f}", "µs", "", None, "{}")

    table.print(6)
    if args.json:
        summary = table.summary()
        Path(args.json).write_text(json.dumps({"summary": summary, "metrics": m}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
