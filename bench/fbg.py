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

**Off the bench: held-out load cases over the drives' range** (scenario ``random`` of the
simulator, twist in the truth: GJ = 0.75 EI): per robot (``--plant-seed``: the plant's rod — a
linear EI profile N(0, 3 %) at both ends — and, for B, its true fibre radii drawn from N(Table I,
Table I σ)), 40 lateral step loads, 20–400 mN log-uniform, random azimuth, tensions 0.5–1.5 N
on every tendon plus up to T_max − 1.5 N on none / one / two neighbouring tendons, T_max from
``config/fbg_tendon.yaml`` (``tendons.tension_range_N``), 1 pm noise, estimators at 62.5 Hz:

* A (exact radii): vector error mean ‖F̂ − F‖/‖F‖ beside eq. (23)'s magnitude error, per model,
  split by tension spread (max − min ≤ 4 N: the paper bench's range, and above); targets vector
  ≤ 3 % rigid link / ≤ 2 % Cosserat; per-axis 2σ coverage of the published Σ. Stiffness from the
  paper's calibration (14 known loads of a calibration run on the same robot). Loads with an
  axial component (elevation U(±60°) out of the base x-y plane) separately: lateral error
  (⊥ base z), axial error, the share of axial information from the data (``axial_observed``)
  and the coverage of the axial component.
* B (true radii off by Table I σ, estimator starts from Table I): "before" = Table I radii and
  nominal stiffness (Σ: Table I σ_r, ``stiffness_rel_std`` 3 %, the robots' EI spread); "paper
  stiffness cal. only" (informational) = Table I radii + the stiffness calibration; "after" =
  self-calibration from free tendon motion
  (``fbg_calibration.calibrate_free``, scenario ``free`` on the same robot) then the stiffness
  calibration; targets magnitude ≤ 3 % / ≤ 2 %, vector ≤ 5 %, coverage 95 ± 3 % per axis.
  Coverage: the estimators' tension σ is the simulated drives' (0.01 N; the config's 0.02 N is
  the robot's, conservative). The 95 ± 3 % verdict is on x and y; z is printed beside: for
  lateral loads (F_z = 0) Σ_zz is the axial prior's σ_ax² (Σ says "not measured"), so ≈ 100 %.
  Before calibration a robot's error is mostly one draw (its EI profile, its radii), so its own
  coverage scatters around what Σ claims for the population of robots: ``--before-pool N`` runs
  "before" on robots 1..N and gives the pooled coverage the verdict (95 ± 3).

The rigid link's ``model_rel_std`` default (σ_m, Σ += σ_m² ‖F̂‖² I) is calibrated, not tuned
here: ``--calibrate-model-error`` runs case B's self-calibration on robots 1–4 of seed family
900, which the bench does not evaluate, and prints the σ_m at which the x/y errors of their
lateral loads have a mean normalised square of 1 (``fbg_calibration.model_error_std``).

Seeds: ``--seed-offset N`` moves every seed (calibration, held-out, free motion, radii draws),
``--plant-seed S …`` picks the robots (default 1 2 3). Benchmarks print; they never assert.
Full run ≈ 5–8 min on the 2-core machine, --quick ≈ 1–2 min.

    .venv/bin/python bench/fbg.py [--quick] [--seed-offset N] [--plant-seed S ...] [--json FILE]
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
from gatewayd.estimators.fbg_calibration import calibrate_free, calibrate_stiffness, model_error_std  # noqa: E402
from gatewayd.estimators.fbg_force import (EI_DEFAULT, CosseratForceEstimator,  # noqa: E402
                                           RigidLinkForceEstimator, measure_step_time)
from gatewayd.estimators.fbg_shape import TABLE_I_STD_UM  # noqa: E402
from gatewayd.sim.fbg_tendon import FbgTendonPlant, FbgTendonSimParams, RodParams, draw_radii_error_um  # noqa: E402

SEED_CAL = 500
SEED0 = 1000
N_CAL_TRIALS = 14
EVERY = 4                   # estimator every 4th plant step (250 Hz)
F_MIN = 0.010               # N: floor of the relative error (23)
DIRS = (0.0, 90.0, 180.0)
TARGET_RE = {"rigid": 0.03, "cosserat": 0.02}
TARGET_STEP = {"rigid": 100.0, "cosserat": 500.0}
TARGET_TIP = 0.005
TARGET_VEC = {"rigid": 0.03, "cosserat": 0.02}          # A: vector error, exact radii
TARGET_B_RE = {"rigid": 0.03, "cosserat": 0.02}         # B: magnitude error after calibration
TARGET_B_VEC = 0.05
SEED_R_CAL, SEED_R, SEED_R_AX, SEED_FREE = 2000, 3000, 4000, 5000
DT_R, EVERY_R = 0.004, 4    # random scenario: 4 ms plant steps, estimators every 16 ms
SPREAD_N = 4.0              # the paper bench's tension spread
MODEL_ERR_OFFSET = 900      # --calibrate-model-error: a seed family the bench does not evaluate
ROD_EI_SPREAD = 0.03        # robots' EI: linear profile, N(0, 3 %) at both ends
CONFIG = ROOT / "config" / "fbg_tendon.yaml"
_SIM = FbgTendonSimParams()
TENSION_STD = _SIM.tau_noise_Nm / _SIM.pulley_radius_m   # the simulated drives' tension noise (0.01 N)
PAPER = {"rigid": (11.2, 6.9), "cosserat": (15.9, 8.3)}
#: case B "before": what a robot ships with — Table I radii (their σ in Σ), nominal stiffness
#: known to the robots' EI spread
NOMINAL = {"tendons": {"tension_std_N": TENSION_STD}, "stiffness_rel_std": ROD_EI_SPREAD}


def plant(seed: int, reps: int, **kw) -> FbgTendonPlant:
    return FbgTendonPlant(FbgTendonSimParams(seed=seed, repetitions=reps, **kw))


def calibration_data(reps: int, p: FbgTendonPlant | None = None,
                     every: int = 20) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    p = p or plant(SEED_CAL, reps)
    lam, T, F = [], [], []
    n = int(p.cycle_s / p.dt)
    for k in range(n):
        p.step()
        if p.trial >= N_CAL_TRIALS:
            break
        if k % every == 0 and p.loaded:
            lam.append(p.wavelengths_nm)
            T.append(p.tau_joint_meas / p.params.pulley_radius_m)
            F.append(p.f_true.copy())
    return np.array(lam), np.array(T), np.array(F)


def simulate(p: FbgTendonPlant, ests: dict, every: int = EVERY) -> dict[str, np.ndarray]:
    n = int(round(p.cycle_s / p.dt))
    m = n // every
    r: dict[str, np.ndarray] = {"f": np.zeros((m, 3)), "dir": np.zeros(m), "tip_err": np.zeros(m),
                                "tip_err_chain": np.zeros(m), "T": np.zeros((m, 4))}
    for k in ests:
        r[f"{k}_f"] = np.zeros((m, 3))
        r[f"{k}_sig"] = np.zeros((m, 3))
        r[f"{k}_contact"] = np.zeros(m, bool)
        r[f"{k}_axobs"] = np.zeros(m)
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
        r["T"][i] = p.tension
        for name, e in ests.items():
            o = e.step(p.t, inputs, True)
            r[f"{name}_f"][i] = o.wrench.force
            r[f"{name}_sig"][i] = np.sqrt(np.diag(o.wrench.cov))
            r[f"{name}_contact"][i] = o.contact.contact
            r[f"{name}_axobs"][i] = o.extra["axial_observed"]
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
        out[f"{m}_all_vrel"] = float((v[rel_sel] / fn[rel_sel]).mean()) if rel_sel.any() else math.nan
    return out


# ------------------------------------------------------------------------------------------------
# Off the bench: scenario "random" on drawn robots
# ------------------------------------------------------------------------------------------------
def config_tension_range() -> tuple[float, float]:
    """tendons.tension_range_N of the Cosserat estimator in config/fbg_tendon.yaml."""
    from gatewayd.settings import load_settings
    for e in load_settings(CONFIG).estimators:
        if e.type == "fbg_cosserat" and e.params.tendons is not None:
            lo, hi = e.params.tendons.tension_range_N
            return float(lo), float(hi)
    raise SystemExit(f"{CONFIG}: no fbg_cosserat estimator with tendons")


def robot_rod(ps: int, off: int) -> RodParams:
    """The plant seed's rod: EI profile linear between 1 + N(0, 3 %) at the first and last site."""
    a, b = np.random.default_rng(9000 + ps + off).normal(0.0, ROD_EI_SPREAD, 2)
    return RodParams(EI_profile=tuple(np.linspace(1.0 + a, 1.0 + b, 8).tolist()))


def random_plant(seed: int, ps: int, off: int, t_range, radii_err=None, scenario: str = "random",
                 **kw) -> FbgTendonPlant:
    return FbgTendonPlant(FbgTendonSimParams(seed=seed + off + 97 * ps, scenario=scenario, dt=DT_R,
                                             rod=robot_rod(ps, off), radii_error_um=radii_err,
                                             tension_range_N=tuple(t_range), **kw))


def free_data(p: FbgTendonPlant, every: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Wavelengths and measured tensions of the free-motion run (tip free), every 5th step."""
    lam, T = [], []
    for k in range(int(round(p.cycle_s / p.dt))):
        p.step()
        if k % every == 0:
            lam.append(p.wavelengths_nm)
            T.append(p.tau_joint_meas / p.params.pulley_radius_m)
    return np.array(lam), np.array(T)


def calibrated_config(p_cal: FbgTendonPlant, radii: dict | None = None) -> dict:
    """Paper's stiffness calibration (14 known loads of p_cal) on top of ``radii`` (config)."""
    lam, T, F = calibration_data(0, p_cal, every=5)
    base = {**dict(radii or {}), "tendons": {"tension_std_N": TENSION_STD}}
    cfg = calibrate_stiffness(lam, T, F, params=base).to_config()
    return {m: {**base, **cfg[m]} for m in ("rigid", "cosserat")}


def self_calibrated(ps: int, off: int, t_range, err, n_cal: int = N_CAL_TRIALS + 1):
    """The user's procedure on robot ``ps`` (true radii off by ``err``): self-calibration from
    free tendon motion (scenario ``free``), then the paper's stiffness calibration on known loads.
    Returns (config, the free-motion plant, the radii calibration)."""
    p_free = random_plant(SEED_FREE, ps, off, t_range, err, scenario="free")
    lam_f, T_f = free_data(p_free)
    rcal = calibrate_free(lam_f, T_f)
    cfg = calibrated_config(random_plant(SEED_R_CAL, ps, off, t_range, err, n_random=n_cal), rcal.to_config())
    return cfg, p_free, rcal


def calibrate_model_error(off: int, pseeds, t_range, n_random: int) -> float:
    """``--calibrate-model-error``: the rigid link's σ_m (``model_rel_std``) from the lateral
    (x, y) errors of lateral loads after the self-calibration, on robots of seed family ``off``
    (one the bench does not evaluate), by ``fbg_calibration.model_error_std``."""
    errs, sigs, fhs = [], [], []
    for ps in pseeds:
        err = draw_radii_error_um(100 + ps + off)
        cfg, _, _ = self_calibrated(ps, off, t_range, err)
        ests = {"rigid": RigidLinkForceEstimator.default(**{**cfg["rigid"], "model_rel_std": 0.0}),
                "cosserat": CosseratForceEstimator.default(**cfg["cosserat"])}
        r = simulate(random_plant(SEED_R, ps, off, t_range, err, n_random=n_random), ests, EVERY_R)
        sel = np.linalg.norm(r["f"], axis=1) > 0
        e, sg, fh = (r["rigid_f"] - r["f"])[sel, :2], r["rigid_sig"][sel, :2], r["rigid_f"][sel]
        nees = float((e * e / (sg * sg)).mean())
        print(f"  robot {ps}: {int(sel.sum())} loaded samples, x/y NEES per axis without σ_m {nees:.2f}")
        errs.append(e), sigs.append(sg), fhs.append(fh)
    e, sg, fh = np.concatenate(errs), np.concatenate(sigs), np.concatenate(fhs)
    sm = model_error_std(e, sg, fh)
    s = np.sqrt(sg * sg + sm * sm * (fh * fh).sum(1)[:, None])
    print(f"model_rel_std (σ_m) = {sm:.5f} (seed family {off}, robots {list(pseeds)}): x/y 2σ coverage "
          f"{100 * float((np.abs(e) <= 2 * s).mean()):.1f} % with it, {100 * float((np.abs(e) <= 2 * sg).mean()):.1f} % without")
    return sm


def metrics_random(r: dict, models=("rigid", "cosserat")) -> dict:
    f = r["f"]
    fn = np.linalg.norm(f, axis=1)
    sel = fn > 0
    spread = r["T"].max(1) - r["T"].min(1)
    lat = np.hypot(f[:, 0], f[:, 1])
    out: dict = {"n": int(sel.sum()), "n_low": int((sel & (spread <= SPREAD_N)).sum())}
    for m in models:
        fh = r[f"{m}_f"]
        vrel = np.linalg.norm(fh - f, axis=1) / np.maximum(fn, 1e-12)
        mrel = np.abs(np.linalg.norm(fh, axis=1) - fn) / np.maximum(fn, 1e-12)          # (23)
        for tag, s_ in (("", sel), ("_low", sel & (spread <= SPREAD_N)), ("_high", sel & (spread > SPREAD_N))):
            out[f"{m}_vec{tag}"] = float(vrel[s_].mean()) if s_.any() else math.nan
            out[f"{m}_re{tag}"] = float(mrel[s_].mean()) if s_.any() else math.nan
        err = np.abs(fh - f)[sel]
        sig = r[f"{m}_sig"][sel]
        cov = (err <= 2 * sig).mean(0)
        for i, ax in enumerate("xyz"):
            out[f"{m}_cov_{ax}"] = float(cov[i])
        # lateral (⊥ base z) and axial parts, for loads with an axial component
        elat = np.hypot(*(fh - f)[:, :2].T)
        out[f"{m}_lat"] = float((elat[sel] / np.maximum(fn[sel], 1e-12)).mean())
        out[f"{m}_lat_of_lat"] = float((elat[sel] / np.maximum(lat[sel], 1e-12)).mean())
        out[f"{m}_ax_err"] = float(np.abs(fh[sel, 2] - f[sel, 2]).mean())
        out[f"{m}_ax_true"] = float(np.abs(f[sel, 2]).mean())
        out[f"{m}_axobs"] = float(r[f"{m}_axobs"][sel].mean())
    return out


def run_random(p: FbgTendonPlant, cfg: dict) -> dict:
    ests = {"rigid": RigidLinkForceEstimator.default(**cfg["rigid"]),
            "cosserat": CosseratForceEstimator.default(**cfg["cosserat"])}
    return metrics_random(simulate(p, ests, EVERY_R))


def random_samples(t_range, n: int = 256) -> list[tuple[np.ndarray, np.ndarray]]:
    """Step-time samples over the drives' range (loaded and free)."""
    p = random_plant(SEED_R, 1, 0, t_range)
    out = []
    k = 0
    while len(out) < n and k < 200000:
        p.step()
        k += 1
        if k % 3 == 0:
            out.append((p.wavelengths_nm, p.tau_joint_meas.copy()))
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
    ap.add_argument("--seed-offset", type=int, default=0, help="moves every seed (held-out families)")
    ap.add_argument("--plant-seed", "--robot-seed", type=int, nargs="+", dest="plant_seeds",
                    help="robots: rod EI profile and true-radii draw (default 1 2 3, quick 1)")
    ap.add_argument("--skip-paper", action="store_true", help="only the off-bench (random) part")
    ap.add_argument("--before-pool", type=int, default=0, metavar="N",
                    help="also case B 'before' on robots 1..N, coverage pooled over them (20: ≈ 6 min)")
    ap.add_argument("--calibrate-model-error", action="store_true",
                    help=f"only print the rigid link's calibrated model_rel_std (seed family "
                         f"{MODEL_ERR_OFFSET} unless --seed-offset, robots 1-4 unless --plant-seed)")
    args = ap.parse_args(argv)
    if args.calibrate_model_error:
        off = args.seed_offset or MODEL_ERR_OFFSET
        calibrate_model_error(off, args.plant_seeds or [1, 2, 3, 4], config_tension_range(), 40)
        return 0
    runs = args.runs or (1 if args.quick else 2)
    reps = 4 if args.quick else 10
    off = args.seed_offset
    pseeds = args.plant_seeds or ([1] if args.quick else [1, 2, 3])
    n_random = 20 if args.quick else 40
    t_range = config_tension_range()
    load0 = os.getloadavg()[0]
    table = TargetTable()
    row = table.row
    names = {"rigid": "rigid link", "cosserat": "Cosserat"}
    m = rob = {}
    cfg = {}
    if not args.skip_paper:
        m, rob, cfg = paper_part(args, runs, reps, off, table)
    rnd = random_part(args, pseeds, off, n_random, t_range, table, names)
    pool = before_pool(off, args.before_pool, t_range, table, names) if args.before_pool else {}
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = math.nan
    samples = random_samples(t_range)
    nst = 6000 if args.quick else 20000
    scfg = rnd["step_cfg"]
    steps = {"rigid": measure_step_time(RigidLinkForceEstimator, samples, n_steps=nst, **scfg["rigid"]),
             "cosserat": measure_step_time(CosseratForceEstimator, samples, n_steps=nst, **scfg["cosserat"])}
    step_full_rigid = measure_step_time(RigidLinkForceEstimator, samples, n_steps=nst // 2,
                                        covariance="full", **scfg["rigid"])
    load1 = os.getloadavg()[0]
    for mod, lab in (("rigid", "rigid link (covariance: direct)"), ("cosserat", "Cosserat (full Σ, twist, shape)")):
        st = steps[mod]
        row(f"step time {lab}, best batch", float(st.min()), "µs", f"≤ {TARGET_STEP[mod]:.0f}",
            float(st.min()) <= TARGET_STEP[mod], "{:.1f}")
        row(f"step time {lab}, median batch", float(np.median(st)), "µs",
            f"(load avg {load:.1f} → {load1:.1f})", None, "{:.1f}")
    row("step time rigid link with covariance: full (best / median)",
        f"{step_full_rigid.min():.1f} / {np.median(step_full_rigid):.1f}", "µs", "", None, "{}")
    print(f"\nload average (1 min): start {load0:.2f}, before step timing {load:.2f}, after {load1:.2f}; "
          f"seed offset {off}, plant seeds {pseeds}, tension range {t_range} N (config)")
    table.print(7)
    if args.json:
        summary = table.summary()
        Path(args.json).write_text(json.dumps({"summary": summary, "metrics": m, "robustness": rob,
                                               "calibration": cfg, "random": rnd["per_seed"],
                                               "before_pool": pool},
                                              indent=1, default=float))
    return 0


def before_pool(off: int, n_robots: int, t_range, table: TargetTable, names: dict) -> dict:
    """``--before-pool N``: case B "before" (Table I radii, nominal stiffness; Σ with Table I σ_r
    and the robots' 3 % EI spread) on robots 1..N, 20 lateral loads each. Before calibration the
    error is mostly one draw per robot (its EI profile and radii), so a robot's own coverage
    scatters whatever Σ is; Σ's claim is about the population of robots: the pooled coverage."""
    per: dict[str, list] = {"rigid": [], "cosserat": []}
    hits: dict[str, list] = {"rigid": [], "cosserat": []}
    t0 = time.monotonic()
    for ps in range(1, n_robots + 1):
        err = draw_radii_error_um(100 + ps + off)
        ests = {"rigid": RigidLinkForceEstimator.default(**NOMINAL),
                "cosserat": CosseratForceEstimator.default(**NOMINAL)}
        r = simulate(random_plant(SEED_R, ps, off, t_range, err, n_random=20), ests, EVERY_R)
        sel = np.linalg.norm(r["f"], axis=1) > 0
        for m in per:
            h = (np.abs(r[f"{m}_f"] - r["f"]) <= 2 * r[f"{m}_sig"])[sel, :2]
            per[m].append(float(h.mean()))
            hits[m].append(h)
    print(f"(B before over {n_robots} robots: {time.monotonic() - t0:.0f} s)")
    out = {}
    for m, n in names.items():
        pooled = float(np.concatenate(hits[m]).mean())
        out[m] = {"per_robot": per[m], "pooled": pooled}
        table.row(f"{n}: B before, pooled over robots 1–{n_robots}: 2σ coverage x, y (per robot min / median / max)",
                  f"{100 * pooled:.1f} ({100 * min(per[m]):.1f} / {100 * float(np.median(per[m])):.1f} / "
                  f"{100 * max(per[m]):.1f})", "%", "95 ± 3 (pooled)", 0.92 <= pooled <= 0.98, "{}")
    return out


def random_part(args, pseeds, off: int, n_random: int, t_range, table: TargetTable, names: dict) -> dict:
    """A (exact radii, axial loads) and B (radii off by Table I σ, before / after calibration)."""
    row = table.row
    per_seed: dict = {}
    t0 = time.monotonic()
    n_cal = N_CAL_TRIALS + 1
    for ps in pseeds:
        ts = time.monotonic()
        def cal_plant(err=None, ps=ps):
            return random_plant(SEED_R_CAL, ps, off, t_range, err, n_random=n_cal)

        def test_plant(err=None, ps=ps):
            return random_plant(SEED_R, ps, off, t_range, err, n_random=n_random)

        cfgA = calibrated_config(cal_plant())
        A = run_random(test_plant(), cfgA)
        AX = run_random(random_plant(SEED_R_AX, ps, off, t_range, n_random=max(n_random // 2, 10),
                                     axial_share=1.0), cfgA)
        err = draw_radii_error_um(100 + ps + off)
        # before: what the robot ships with — Table I radii (σ in Σ), nominal stiffness known to
        # the robots' spread (stiffness_rel_std 3 %); then the paper's stiffness calibration alone
        B0 = run_random(test_plant(err), {"rigid": NOMINAL, "cosserat": NOMINAL})
        Bs = run_random(test_plant(err), calibrated_config(cal_plant(err)))
        cfgB1, p_free, rcal = self_calibrated(ps, off, t_range, err, n_cal)
        # what the self-calibration can know: r / (EI/ρ), i.e. the true radii × EI_nominal / EI_true
        r_true = p_free.radii * 1e6 * (EI_DEFAULT / p_free.EI_sites)[None, :]
        B1 = run_random(test_plant(err), cfgB1)
        per_seed[ps] = {"A": A, "AX": AX, "B0": B0, "Bs": Bs, "B1": B1,
                        "radii_err_um": float(np.abs(np.array(err)).mean()),
                        "radii_cal_err_um": float(np.abs(rcal.radii_um - r_true).mean()),
                        "radii_cal_std_um": float(rcal.std_um.mean())}
        print(f"\nplant seed {ps} (seed offset {off}): {A['n']} loaded samples ({A['n_low']} with tension "
              f"spread ≤ {SPREAD_N:.0f} N); |true − Table I radii| mean {per_seed[ps]['radii_err_um']:.1f} µm, "
              f"after self-calibration {per_seed[ps]['radii_cal_err_um']:.2f} µm (vs r·EI_nom/EI_true) "
              f"(σ̂ {per_seed[ps]['radii_cal_std_um']:.2f} µm); {time.monotonic() - ts:.0f} s")
        print(f"  {'model':9s} {'case':26s} {'vector %':>9s} {'(23) %':>8s} {'vec ≤4N':>8s} {'vec >4N':>8s} "
              f"{'2σ cov x/y/z %':>18s}")
        for mod in ("rigid", "cosserat"):
            for lab, M in (("A exact radii", A), ("B before (Table I, nominal)", B0),
                           ("B stiffness cal. only", Bs), ("B self-cal. + stiffness", B1)):
                print(f"  {mod:9s} {lab:26s} {100 * M[mod + '_vec']:9.2f} {100 * M[mod + '_re']:8.2f} "
                      f"{100 * M[mod + '_vec_low']:8.2f} {100 * M[mod + '_vec_high']:8.2f} "
                      f"{100 * M[mod + '_cov_x']:6.1f}/{100 * M[mod + '_cov_y']:.1f}/{100 * M[mod + '_cov_z']:.1f}")
            print(f"  {mod:9s} {'A axial loads':26s} lateral error {100 * AX[mod + '_lat']:.2f} % of ‖F‖, axial "
                  f"error {1e3 * AX[mod + '_ax_err']:.1f} mN of |F_z| {1e3 * AX[mod + '_ax_true']:.1f} mN, "
                  f"axial_observed {AX[mod + '_axobs']:.2f}, cov z {100 * AX[mod + '_cov_z']:.1f} %")
    print(f"(off-bench part: {time.monotonic() - t0:.0f} s)")

    def agg(case: str, key: str, fn=np.mean) -> float:
        return float(fn([per_seed[ps][case][key] for ps in pseeds]))

    tag = f"plant seeds {','.join(map(str, pseeds))}"
    for mod in ("rigid", "cosserat"):
        n = names[mod]
        row(f"{n}: A vector error ‖F̂−F‖/‖F‖, exact radii (mean / worst seed)",
            f"{100 * agg('A', mod + '_vec'):.2f} / {100 * agg('A', mod + '_vec', np.max):.2f}", "%",
            f"≤ {100 * TARGET_VEC[mod]:.0f}", agg("A", mod + "_vec", np.max) <= TARGET_VEC[mod], "{}")
        row(f"{n}: A magnitude error (23), exact radii", 100 * agg("A", mod + "_re"), "%", "", None)
        row(f"{n}: A vector error, tension spread ≤ 4 N / > 4 N",
            f"{100 * agg('A', mod + '_vec_low'):.2f} / {100 * agg('A', mod + '_vec_high'):.2f}", "%", "", None, "{}")
        covA = [agg("A", f"{mod}_cov_{ax}") for ax in "xyz"]
        row(f"{n}: A 2σ coverage x / y / z", " / ".join(f"{100 * c:.1f}" for c in covA), "%", "", None, "{}")
        row(f"{n}: A axial loads: lateral error / axial error / axial_observed",
            f"{100 * agg('AX', mod + '_lat'):.2f} % / {1e3 * agg('AX', mod + '_ax_err'):.1f} mN "
            f"(|F_z| {1e3 * agg('AX', mod + '_ax_true'):.0f}) / {agg('AX', mod + '_axobs'):.2f}", "", "", None, "{}")
        for case, lab in (("B0", "before (Table I radii, nominal EI)"), ("Bs", "paper stiffness cal. only"),
                          ("B1", "after (self-cal + stiffness)")):
            re_, vec = agg(case, mod + "_re"), agg(case, mod + "_vec")
            re_w, vec_w = agg(case, mod + "_re", np.max), agg(case, mod + "_vec", np.max)
            row(f"{n}: B {lab}: magnitude (23) mean / worst seed", f"{100 * re_:.2f} / {100 * re_w:.2f}", "%",
                f"≤ {100 * TARGET_B_RE[mod]:.0f}" if case == "B1" else "",
                (re_w <= TARGET_B_RE[mod]) if case == "B1" else None, "{}")
            row(f"{n}: B {lab}: vector mean / worst seed", f"{100 * vec:.2f} / {100 * vec_w:.2f}", "%",
                f"≤ {100 * TARGET_B_VEC:.0f}" if case == "B1" else "",
                (vec_w <= TARGET_B_VEC) if case == "B1" else None, "{}")
            cov = [per_seed[ps][case][f"{mod}_cov_{ax}"] for ps in pseeds for ax in "xy"]
            covz = [per_seed[ps][case][f"{mod}_cov_z"] for ps in pseeds]
            # "before": a robot's coverage is one draw (see --before-pool, whose pooled figure
            # carries the verdict when it is run)
            judged = case == "B1" or (case == "B0" and not args.before_pool)
            row(f"{n}: B {lab}: 2σ coverage x, y (min / max over seeds) | z (min)",
                f"{100 * min(cov):.1f} / {100 * max(cov):.1f} | {100 * min(covz):.1f}", "%",
                "95 ± 3 (x, y)" if judged else "per robot" if case == "B0" else "",
                (0.92 <= min(cov) and max(cov) <= 0.98) if judged else None, "{}")
    print(f"(figures over {tag}, seed offset {off})")
    cfg_step = calibrated_config(random_plant(SEED_R_CAL, pseeds[0], off, t_range, n_random=n_cal))
    return {"per_seed": per_seed, "step_cfg": cfg_step}


def paper_part(args, runs: int, reps: int, off: int, table: TargetTable):
    """The paper's Sec. V-B/C procedure on scenario "default" (Table I radii = the truth)."""
    row = table.row

    t0 = time.monotonic()
    lam, T, F = calibration_data(5, plant(SEED_CAL + off, 5))
    cal = calibrate_stiffness(lam, T, F)
    cfg = cal.to_config()
    t_cal = time.monotonic() - t0

    def make_ests():
        return {"rigid": RigidLinkForceEstimator.default(**cfg["rigid"]),
                "cosserat": CosseratForceEstimator.default(**cfg["cosserat"])}

    t0 = time.monotonic()
    res = concat([simulate(plant(SEED0 + off + i, reps), make_ests()) for i in range(runs)])
    m = metrics(res)
    # robustness: true radii off by N(0, Table I σ), estimators keep Table I means
    rng = np.random.default_rng(77 + off)
    rob = metrics(simulate(plant(SEED0 + off + 50, 2 if args.quick else 4,
                                 radii_error_um=tuple(map(tuple, rng.normal(0, 1, (3, 8)) * TABLE_I_STD_UM))),
                           make_ests()))
    t_sim = time.monotonic() - t0
    print(f"fbg_tendon: {runs} held-out run(s) × {3 * reps} trials (seeds {SEED0 + off}..{SEED0 + off + runs - 1}), "
          f"{m['n_samples']} estimator samples at {1000 // EVERY} Hz, {m['n_loaded']} loaded "
          f"({m['n_rel']} with ‖F‖ ≥ {1e3 * F_MIN:.0f} mN); simulated in {t_sim:.0f} s")
    print(f"stiffness calibration on {len(lam)} samples of the first {N_CAL_TRIALS} experiments "
          f"(seed {SEED_CAL + off}, {t_cal:.1f} s):")
    print("  " + cal.report().replace("\n", "\n  "))

    print(f"\n{'model':10s} {'α_ft':>6s} {'ē (mN)':>16s} {'re (%)':>8s} {'‖F̂−F‖ (mN)':>12s}")
    for mod in ("rigid", "cosserat"):
        for d in list(DIRS) + ["all"]:
            key = f"{mod}_{d if d == 'all' else int(d)}"
            lab = "All" if d == "all" else f"{int(d)}°"
            print(f"{mod:10s} {lab:>6s} {1e3 * m[key + '_e']:8.2f} ({1e3 * m[key + '_e_std']:5.2f}) "
                  f"{100 * m[key + '_re']:8.2f} {1e3 * m[key + '_vec']:12.2f}")
        print(f"{mod:10s} {'All':>6s} vector error ‖F̂−F‖/‖F‖ (‖F‖ ≥ 10 mN): {100 * m[mod + '_all_vrel']:.2f} %")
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
        row(f"{n}: mean vector error ‖F̂−F‖/‖F‖ (bench, ‖F‖ ≥ 10 mN)", 100 * m[f"{mod}_all_vrel"], "%", "", None)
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
    return m, rob, cfg


if __name__ == "__main__":
    sys.exit(main())
