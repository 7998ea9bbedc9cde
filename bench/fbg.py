#!/usr/bin/env python3
"""FBG tip force (rigid-link and Cosserat models) and shape on the fbg_tendon simulator (SPEC §6).

The paper's procedure on simulated hardware (``gatewayd.sim.fbg_tendon``: Kirchhoff/Cosserat rod
solved by shooting, Table I fibre radii, 1 pm wavelength noise, temperature drift, tendon
tension noise):

1. **Calibration** (paper Sec. V-B): the fibre radii are Table I's (SPEC: "with the calibration
   radii of Table I"; the plant's true radii are those values); the stiffness parameters of both
   models (K_θ per joint, EI per site) are fitted by bounded linear least squares
   (``fbg_calibration.calibrate_stiffness``) on the first 14 load experiments of a calibration
   run (seed ``SEED_CAL``; the paper used 14 experiments and ``lsqlin``).
2. **Held-out experiments** (paper Sec. V-C): scenario ``default``, seeds ``SEED0 + i``: tip
   forces along α_ft = 0°, 90°, 180° (base x-y plane), 10 per direction per run (quick: 4),
   ramps and steps up to 0.14 N with the rod straight or bent by tendon 1, free stretches
   between. Estimators at 250 Hz (every 4th plant step) with the calibrated parameters.

Metrics, per direction and overall, for both models:
* e(t) = |‖F_sen‖ − ‖F_mdl‖|, eq. (22): mean (std) over loaded samples (‖F‖ > 0), mN;
* re(t) = e(t)/‖F_sen‖, eq. (23): mean over samples with ‖F‖ ≥ 10 mN (eq. 23 asks ‖F‖ > 0;
  near zero the ratio only measures noise, so a floor like a force sensor's resolution is
  used); targets ≤ 3 % rigid link, ≤ 2 % Cosserat. Paper (hardware): 6.9 % / 8.3 %,
  11.2 mN / 15.9 mN;
* vector error ‖F̂ − F‖ (informational), mean ‖F̂‖ in free stretches, false-contact share;
* tip position error ‖r̂(L) − r(L)‖ / L of the reconstructed shape: mean and max, target ≤ 0.5 %;
* step time per estimator call (defaults: rigid link ``covariance: direct``, Cosserat
  ``covariance: full`` with the shape published): mean per batch of 250 calls over plant
  samples, best and median batch; targets ≤ 100 µs / ≤ 500 µs;
* robustness (informational, no target): the same with the plant's fibre radii perturbed by
  N(0, Table I σ) while the estimators keep Table I's means (calibration error as the paper's).

Benchmarks print; they never assert. Full run ≈ 1–2 min on the 2-core machine, --quick ≈ 30 s.

    .venv/bin/python bench/fbg.py [--quick] [--json FILE]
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
from gatewayd.estimators.fbg_calibration import calibrate_stiffness  # noqa: E402
from gatewayd.estimators.fbg_force import (CosseratForceEstimator, RigidLinkForceEstimator,  # noqa: E402
                                           measure_step_time)
from gatewayd.estimators.fbg_shape import TABLE_I_STD_UM  # noqa: E402
from gatewayd.sim.fbg_tendon import FbgTendonPlant, FbgTendonSimParams  # noqa: E402

SEED_CAL = 500
SEED0 = 1000
N_CAL_TRIALS = 14
EVERY = 4                   # estimator every 4th plant step (250 Hz)
F_MIN = 0.010               # N: floor of the relative error (23)
DIRS = (0.0, 90.0, 180.0)
TARGET_RE = {"rigid": 0.03, "cosserat": 0.02}
TARGET_STEP = {"rigid": 100.0, "cosserat": 500.0}
TARGET_TIP = 0.005
PAPER = {"rigid": (11.2, 6.9), "cosserat": (15.9, 8.3)}


def plant(seed: int, reps: int, **kw) -> FbgTendonPlant:
    return FbgTendonPlant(FbgTendonSimParams(seed=seed, repetitions=reps, **kw))


def calibration_data(reps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = plant(SEED_CAL, reps)
    lam, T, F = [], [], []
    n = int(p.cycle_s / p.dt)
    for k in range(n):
        p.step()
        if p.trial >= N_CAL_TRIALS:
            break
        if k % 20 == 0 and p.loaded:
            lam.append(p.wavelengths_nm)
            T.append(p.tau_joint_meas / p.params.pulley_radius_m)
            F.append(p.f_true.copy())
    return np.array(lam), np.array(T), np.array(F)


def simulate(p: FbgTendonPlant, ests: dict, every: int = EVERY) -> dict[str, np.ndarray]:
    n = int(round(p.cycle_s / p.dt))
    m = n // every
    r: dict[str, np.ndarray] = {"f": np.zeros((m, 3)), "dir": np.zeros(m), "tip_err": np.zeros(m),
                                "tip_err_chain": np.zeros(m)}
    for k in ests:
        r[f"{k}_f"] = np.zeros((m, 3))
        r[f"{k}_sig"] = np.zeros((m, 3))
        r[f"{k}_contact"] = np.zeros(m, bool)
    g = {"wavelength": p.wavelengths_nm}
    j = {"tau": p.tau_joint_meas}
    inputs = {"gratings": g, "joints": j}
    i = 0
    for k in range(n):
        p.step()
        if k % every or i >= m:
            continue
        g["wavelength"] = p.wavelengths_nm
        j["tau"] = p.tau_joint_meas
        r["f"][i] = p.f_true
        r["dir"][i] = p.direction_deg
        for name, e in ests.items():
            o = e.step(p.t, inputs, True)
            r[f"{name}_f"][i] = o.wrench.force
            r[f"{name}_sig"][i] = np.sqrt(np.diag(o.wrench.cov))
            r[f"{name}_contact"][i] = o.contact.contact
        tip = p.true_shape()[1][-1]
        r["tip_err"][i] = np.linalg.norm(ests["cosserat"].tip_position - tip) / p.L
        r["tip_err_chain"][i] = np.linalg.norm(ests["rigid"].tip_chain - tip) / p.L
        i += 1
    return r


def concat(rs: list[dict]) -> dict:
    return {k: np.concatenate([r[k] for r in rs]) for k in rs[0]}


def metrics(r: dict, models=("rigid", "cosserat")) -> dict:
    f = r["f"]
    fn = np.linalg.norm(f, axis=1)
    loaded = fn > 0
    rel_sel = fn >= F_MIN
    out: dict = {"n_samples": int(len(fn)), "n_loaded": int(loaded.sum()), "n_rel": int(rel_sel.sum()),
                 "tip_mean": float(r["tip_err"].mean()), "tip_max": float(r["tip_err"].max()),
                 "tip_chain_mean": float(r["tip_err_chain"].mean())}
    for m in models:
        fh = r[f"{m}_f"]
        e = np.abs(fn - np.linalg.norm(fh, axis=1))                                   # (22)
        v = np.linalg.norm(fh - f, axis=1)
        for d in list(DIRS) + ["all"]:
            sel = loaded if d == "all" else loaded & (r["dir"] == d)
            rs = rel_sel if d == "all" else rel_sel & (r["dir"] == d)
            key = f"{m}_{d if d == 'all' else int(d)}"
            out[key + "_e"] = float(e[sel].mean()) if sel.any() else math.nan
            out[key + "_e_std"] = float(e[sel].std()) if sel.any() else math.nan
            out[key + "_re"] = float((e[rs] / fn[rs]).mean()) if rs.any() else math.nan      # (23)
            out[key + "_vec"] = float(v[sel].mean()) if sel.any() else math.nan
        free = ~loaded
        out[f"{m}_free_norm"] = float(np.linalg.norm(fh[free], axis=1).mean()) if free.any() else math.nan
        out[f"{m}_false_contact"] = float(r[f"{m}_contact"][free].mean()) if free.any() else math.nan
        out[f"{m}_detect"] = float(r[f"{m}_contact"][fn >= 0.02].mean()) if (fn >= 0.02).any() else math.nan
        sig = r[f"{m}_sig"][loaded][:, :2]
        err = np.abs(fh - f)[loaded][:, :2]
        out[f"{m}_cover2_xy"] = float((err <= 2 * sig).mean()) if loaded.any() else math.nan
    return out


def step_samples(n: int = 256) -> list[tuple[np.ndarray, np.ndarray]]:
    p = plant(SEED0, 1)
    out = []
    k = 0
    while len(out) < n and k < 200000:
        p.step()
        k += 1
        if k % 7 == 0 and (p.loaded or len(out) % 4 == 0):
            out.append((p.wavelengths_nm, p.tau_joint_meas.copy()))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one short held-out run (≈ 30 s)")
    ap.add_argument("--runs", type=int, help="held-out runs (default 2, quick 1)")
    ap.add_argument("--json", help="write the summary rows here (bench/run_all.py)")
    args = ap.parse_args(argv)
    runs = args.runs or (1 if args.quick else 2)
    reps = 4 if args.quick else 10

    t0 = time.monotonic()
    lam, T, F = calibration_data(5)
    cal = calibrate_stiffness(lam, T, F)
    cfg = cal.to_config()
    t_cal = time.monotonic() - t0

    def make_ests():
        return {"rigid": RigidLinkForceEstimator.default(**cfg["rigid"]),
                "cosserat": CosseratForceEstimator.default(**cfg["cosserat"])}

    t0 = time.monotonic()
    res = concat([simulate(plant(SEED0 + i, reps), make_ests()) for i in range(runs)])
    m = metrics(res)
    # robustness: true radii off by N(0, Table I σ), estimators keep Table I means
    rng = np.random.default_rng(77)
    rob = metrics(simulate(plant(SEED0 + 50, 2 if args.quick else 4,
                                 radii_error_um=tuple(map(tuple, rng.normal(0, 1, (3, 8)) * TABLE_I_STD_UM))),
                           make_ests()))
    t_sim = time.monotonic() - t0
    samples = step_samples()
    nst = 6000 if args.quick else 20000
    steps = {"rigid": measure_step_time(RigidLinkForceEstimator, samples, n_steps=nst, **cfg["rigid"]),
             "cosserat": measure_step_time(CosseratForceEstimator, samples, n_steps=nst, **cfg["cosserat"])}
    step_full_rigid = measure_step_time(RigidLinkForceEstimator, samples, n_steps=nst // 2,
                                        covariance="full", **cfg["rigid"])
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = math.nan

    print(f"fbg_tendon: {runs} held-out run(s) × {3 * reps} trials (seeds {SEED0}..{SEED0 + runs - 1}), "
          f"{m['n_samples']} estimator samples at {1000 // EVERY} Hz, {m['n_loaded']} loaded "
          f"({m['n_rel']} with ‖F‖ ≥ {1e3 * F_MIN:.0f} mN); simulated in {t_sim:.0f} s")
    print(f"stiffness calibration on {len(lam)} samples of the first {N_CAL_TRIALS} experiments "
          f"(seed {SEED_CAL}, {t_cal:.1f} s):")
    print("  " + cal.report().replace("\n", "\n  "))
    table = TargetTable()
    row = table.row

    print(f"\n{'model':10s} {'α_ft':>6s} {'ē (mN)':>16s} {'re (%)':>8s} {'‖F̂−F‖ (mN)':>12s}")
    for mod in ("rigid", "cosserat"):
        for d in list(DIRS) + ["all"]:
            key = f"{mod}_{d if d == 'all' else int(d)}"
            lab = "All" if d == "all" else f"{int(d)}°"
            print(f"{mod:10s} {lab:>6s} {1e3 * m[key + '_e']:8.2f} ({1e3 * m[key + '_e_std']:5.2f}) "
                  f"{100 * m[key + '_re']:8.2f} {1e3 * m[key + '_vec']:12.2f}")
    print("(paper, hardware: rigid link 11.2 mN / 6.9 %, Cosserat 15.9 mN / 8.3 %)")

    names = {"rigid": "rigid link", "cosserat": "Cosserat"}
    for mod in ("rigid", "cosserat"):
        n = names[mod]
        pe, pr = PAPER[mod]
        for d in DIRS:
            row(f"{n}: mean relative tip-force error (23), {int(d)}°", 100 * m[f"{mod}_{int(d)}_re"], "%",
                f"≤ {100 * TARGET_RE[mod]:.0f}", m[f"{mod}_{int(d)}_re"] <= TARGET_RE[mod])
        row(f"{n}: mean relative tip-force error (23), all", 100 * m[f"{mod}_all_re"], "%",
            f"≤ {100 * TARGET_RE[mod]:.0f} (paper hw {pr})", m[f"{mod}_all_re"] <= TARGET_RE[mod])
        for d in DIRS:
            row(f"{n}: mean abs tip-force error (22), {int(d)}°", 1e3 * m[f"{mod}_{int(d)}_e"], "mN", "", None)
        row(f"{n}: mean abs tip-force error (22), all", 1e3 * m[f"{mod}_all_e"], "mN", f"(paper hw {pe})", None)
        row(f"{n}: mean vector error ‖F̂−F‖, all", 1e3 * m[f"{mod}_all_vec"], "mN", "", None)
        row(f"{n}: mean ‖F̂‖ in free stretches", 1e3 * m[f"{mod}_free_norm"], "mN", "", None)
        row(f"{n}: contact decided, free / ‖F‖ ≥ 20 mN",
            f"{100 * m[f'{mod}_false_contact']:.2f} / {100 * m[f'{mod}_detect']:.1f}", "%", "", None, "{}")
        row(f"{n}: |F̂−F| ≤ 2σ (x, y, published Σ)", 100 * m[f"{mod}_cover2_xy"], "%", "(≥ 95: conservative)", None)
        row(f"{n}: re with radii off by Table I σ (robustness)", 100 * rob[f"{mod}_all_re"], "%", "", None)
    row("tip position error, mean (shape, eqs. 15–16)", 100 * m["tip_mean"], "% of L", f"≤ {100 * TARGET_TIP:.1f}",
        m["tip_mean"] <= TARGET_TIP, "{:.3f}")
    row("tip position error, max", 100 * m["tip_max"], "% of L", f"≤ {100 * TARGET_TIP:.1f}",
        m["tip_max"] <= TARGET_TIP, "{:.3f}")
    row("tip position error of the rigid-link chain, mean", 100 * m["tip_chain_mean"], "% of L", "", None, "{:.3f}")
    row("tip position error, radii off by Table I σ, mean", 100 * rob["tip_mean"], "% of L", "", None, "{:.3f}")
    for mod, lab in (("rigid", "rigid link (covariance: direct)"), ("cosserat", "Cosserat (full Σ, shape)")):
        st = steps[mod]
        row(f"step time {lab}, best batch", float(st.min()), "µs", f"≤ {TARGET_STEP[mod]:.0f}",
            float(st.min()) <= TARGET_STEP[mod], "{:.1f}")
        row(f"step time {lab}, median batch", float(np.median(st)), "µs", f"(load avg {load:.1f})", None, "{:.1f}")
    row("step time rigid link with covariance: full (best / median)",
        f"{step_full_rigid.min():.1f} / {np.median(step_full_rigid):.1f}", "µs", "", None, "{}")

    table.print(7)
    if args.json:
        summary = table.summary()
        Path(args.json).write_text(json.dumps({"summary": summary, "metrics": m, "robustness": rob,
                                               "calibration": cfg}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
