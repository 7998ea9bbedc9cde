#!/usr/bin/env python3
"""Quasi-static soft-arm TCP force estimator (Pilch et al.) on the soft_arm simulator (SPEC §6).

Held-out runs of ``gatewayd.sim.soft_arm`` (scenario ``default``: slow moves between random
poses, holds, thread pulls along random fixed directions during holds and moves, pushes along
the tool axis during holds, free stretches; seeds ``SEED0 + i``, never used by tests) through
``gatewayd.estimators.quasi_static.QuasiStaticEstimator`` with its default parameters (nothing
is tuned on these runs). The simulated friction and model deviations follow the estimator's
noise model (sim docstring), so the coverage of the σ intervals is a consistency check.

Three estimator instances see the same samples: ``est`` (defaults: publishes P_C,stat at rest,
P_C,dyn while moving), ``ctrl`` (``ctrl_direction: [0, 0, -1]`` in TCP axes, ``publish:
ctrl``: eqs. 16–18, the hybrid force control's push along z^T) and ``cal`` (defaults with the
δ_model,dyn calibrated on free-motion runs, below).

Metrics (a "contact sample" has ‖F_true‖ ≥ 2 N, the paper's blue sections of Fig. 4):

* mean force error ‖F̂ − F‖ in contact and over all samples (paper, hardware: 1.68 N and
  2.06 N; the paper's figure compares μ_C = ‖F̂‖ with ‖F‖, so |‖F̂‖ − ‖F‖| is shown too);
* direction error e∠ = angle(F̂, F), eq. (15), mean over contact samples (paper: about 20°);
* P_C,dyn against the model's own bound (SPEC §6): σ_C,dyn(u) = √(uᵀ Σ_F,dyn u) along the TRUE
  force direction u = F/‖F‖, Σ_F,dyn the estimator's eq. (9) covariance of that step (computed
  every step, published while moving). A contact event is "above the bound" when some of its
  samples have ‖F‖ > 3σ_C,dyn(u); for each such contact the share of those samples with P_C,dyn
  ≥ 99 %; target: 100 % in every contact above the bound. Also: contacts above / below the bound
  (by kind: pulls at rest, pulls while moving, pushes), the smallest share and the smallest
  P_C,dyn, and σ_C,dyn(u) over contact samples;
* the former "every contact ≥ 2 N" figures, informational: per contact event the minimum of
  P_C,dyn over its samples with ‖F‖ ≥ 2 N, the share of contacts meeting 99 %, the share of contact
  samples with P_C,dyn ≥ 99 % and F*, the force above which every contact sample has it;
* P_C,ctrl for the scenario's pushes (known direction −z^T): share of push samples ≥ 2 N detected
  (P_C,ctrl ≥ 99.73 %; paper: contacts detected for forces > 2 N);
* the paper's hybrid force-position push (Sec. IV-B, Figs. 5–6; ``gatewayd.sim.soft_arm.HybridPush``
  with the ``ctrl`` estimator in the loop; seeds PUSH_SEED0 + i): detection delay from contact
  onset to P_C,ctrl ≥ 99.73 % (paper: about 2.3 s), the true force at detection (paper: "> 2 N"),
  early (before contact) and missed detections; then, under force control fed with μ_C,ctrl: mean
  and max |μ_C,ctrl − F| (paper 0.49 N, below 2 N), share of samples with F within μ_C,ctrl ±
  σ_C,ctrl (paper: "almost always"), min P_C,ctrl (paper: above 98.5 %);
* false contacts in free static poses (F = 0, not moving): share of samples with the published
  decision on, and episodes (runs of such samples) per minute; for ``est``, for P_C,dyn ≥
  99.73 %, and for ``ctrl``;
* coverage: share of samples with |F̂_i − F_i| ≤ kσ_i, k = 1, 2, 3, per base axis i, σ_i² the
  published covariance's diagonal (stat or dyn by the motion state), pooled over axes and
  samples; targets 68.27 / 95.45 / 99.73 % ± 3 points (SPEC §6);
* calibration of δ_model,dyn from free motion (``quasi_static.calibrate_delta_model``, maximum
  likelihood under eq. 8 on the moving samples of ``--cal-runs`` runs of scenario ``free``, seeds
  CAL_SEED0 + i): the calibrated δ's, and a third estimator ``cal`` with them on the held-out runs:
  its coverage, its σ_C,dyn(u) relative to the paper's, its detection against its own bound and
  its P_C,dyn ≥ 99 % rate in free motion. ``--sim-delta-dyn-scale`` scales the SIMULATED dynamic
  deviations (the truth; the estimators keep the paper's δ): a what-if for an arm whose deviations
  are smaller than the paper's bound, not evidence about the real arm;
* estimator step time: per-step means over batches of 100 steps (best batch and median; the
  best batch is the figure least disturbed by other load on a shared machine); target ≤ 25 µs.

Seeds: ``--seed-offset N`` moves every seed family (scenario runs SEED0 + N + i, calibration runs
CAL_SEED0 + N + i, pushes PUSH_SEED0 + N + i); tests use seeds below 1000.

Benchmarks print; they never assert. Full run about 11–17 min on the 2-core machine shared with
two other jobs (load average 3.4–9; CPU time about 7 min), --quick about 1.5 min (load 6).

    .venv/bin/python bench/soft_arm.py [--quick] [--seed-offset N] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.report import TargetTable  # noqa: E402
from gatewayd.estimators.quasi_static import (DELTA_MODEL_DYN, QuasiStaticEstimator,  # noqa: E402
                                              calibrate_delta_model, measure_step_time)
from gatewayd.sim.soft_arm import HybridPush, HybridPushParams, SoftArmPlant, SoftArmSimParams  # noqa: E402

SEED0 = 1000             # held-out scenario runs
CAL_SEED0 = 3000         # free-motion runs for the δ_model,dyn calibration
PUSH_SEED0 = 5000        # hybrid force-control pushes
F_CONTACT = 2.0          # N: contact samples (paper Fig. 4)
P_DYN_TARGET = 0.99
P_DETECT = 0.9973
BOUND_SIGMAS = 3.0       # SPEC §6: contacts whose force exceeds 3σ_C,dyn along their direction
COVER = {1: 0.6827, 2: 0.9545, 3: 0.9973}
PAPER_DELAY_S = 2.3


def _sim_params(seed: int, dt: float, scenario: str, dyn_scale: float) -> SoftArmSimParams:
    return SoftArmSimParams(seed=seed, dt=dt, scenario=scenario,
                            delta_model_dyn=[dyn_scale * x for x in DELTA_MODEL_DYN])


def _sigma_along(S: np.ndarray, f: np.ndarray) -> float:
    """√(uᵀ S u), u = f/‖f‖ (NaN for f = 0)."""
    n2 = float(f @ f)
    return math.sqrt(float(f @ S @ f) / n2) if n2 > 0.0 else math.nan


def simulate(seed: int, duration: float, dt: float, scenario: str = "default",
             cal_delta: np.ndarray | None = None, dyn_scale: float = 1.0) -> dict[str, np.ndarray]:
    plant = SoftArmPlant(_sim_params(seed, dt, scenario, dyn_scale))
    est = QuasiStaticEstimator.default("est")
    ctrl = QuasiStaticEstimator.default("ctrl", ctrl_direction=[0.0, 0.0, -1.0], publish="ctrl")
    cal = None if cal_delta is None else QuasiStaticEstimator.default("cal", delta_model_dyn=list(cal_delta))
    n = int(round(duration / dt))
    r = {k: np.empty((n, 3)) for k in ("f", "fh")}
    r["cov"] = np.empty((n, 3, 3))
    for k in ("p_stat", "p_dyn", "p_ctrl", "t", "sdyn_u", "sdyn_d"):
        r[k] = np.empty(n)
    if cal is not None:
        r["cal_fh"] = np.empty((n, 3))
        r["cal_sd"] = np.empty((n, 3))
        r["cal_p_dyn"] = np.empty(n)
        r["cal_sdyn_u"] = np.empty(n)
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
        f = plant.f_true
        r["t"][k] = plant.t
        r["f"][k] = f
        r["fh"][k] = out.wrench.force
        r["cov"][k] = out.wrench.cov
        r["sdyn_u"][k] = _sigma_along(est.Sigma_F[1], f)      # σ_C,dyn along the true direction
        pc = out.extra["p_c"]
        r["sdyn_d"][k] = out.extra["sigma_c"]["dyn"]          # … along the estimated direction (11)
        r["p_stat"][k] = pc["stat"]
        r["p_dyn"][k] = pc["dyn"]
        r["p_ctrl"][k] = oc.contact.p_contact
        r["contact"][k] = out.contact.contact
        r["ctrl_contact"][k] = oc.contact.contact
        r["moving"][k] = plant.moving
        r["est_moving"][k] = out.extra["moving"]
        r["cid"][k] = plant.contact_id + 100000 * seed if plant.contact_id >= 0 else -1
        r["push"][k] = plant.contact is not None and plant.contact.kind == "push"
        if cal is not None:
            oa = cal.step(plant.t, inputs, True)
            r["cal_fh"][k] = oa.wrench.force
            r["cal_sd"][k] = np.sqrt(np.diag(oa.wrench.cov))
            r["cal_p_dyn"][k] = oa.extra["p_c"]["dyn"]
            r["cal_sdyn_u"][k] = _sigma_along(cal.Sigma_F[1], f)
    r["saturated"] = np.array([plant.n_saturated])
    return r


def calibrate(seeds: list[int], duration: float, dt: float, dyn_scale: float = 1.0) -> tuple[np.ndarray, int]:
    """δ_model,dyn (paper order) from the moving samples of free-motion runs, by the estimator's
    own motion flag; returns (δ, number of samples)."""
    tau, dfric = [], []
    for seed in seeds:
        plant = SoftArmPlant(_sim_params(seed, dt, "free", dyn_scale))
        est = QuasiStaticEstimator.default("calib")
        inputs = {"joints": {"q": plant.q_meas, "dq": plant.dq_meas}, "pressures": {"p": plant.pressures}}
        back = np.argsort(est.paper_of_model)      # paper index i ← model index back[i]
        for _ in range(int(round(duration / dt))):
            plant.step()
            out = est.step(plant.t, inputs, True)
            if out.wrench.valid and out.extra["moving"]:
                tau.append(est.tau_ext[back])
                dfric.append(est.delta_fric[back])
    return calibrate_delta_model(np.array(tau), np.array(dfric)), len(tau)


def push_experiment(seed: int, dt: float, params: HybridPushParams, dyn_scale: float = 1.0) -> dict[str, Any]:
    """One run of the paper's hybrid force-control push with the ctrl estimator in the loop."""
    ex = HybridPush(seed, dt=dt, params=params,
                    delta_model_dyn=[dyn_scale * x for x in DELTA_MODEL_DYN])
    est = QuasiStaticEstimator.default("ctrl", ctrl_direction=[0.0, 0.0, -1.0], publish="ctrl")
    pl = ex.plant
    inputs = {"joints": {"q": pl.q_meas, "dq": pl.dq_meas}, "pressures": {"p": pl.pressures}}
    detected, mu = False, 0.0
    t_det = f_det = s_det = None
    rows = []
    for _ in range(int(math.ceil(ex.duration / ex.dt)) + 1):
        ex.step(detected, mu)
        out = est.step(pl.t, inputs, True)
        detected, mu = out.contact.contact, out.extra["mu_c"]["ctrl"]
        if detected and t_det is None:
            t_det, f_det, s_det = pl.t, ex.f_normal, out.extra["sigma_c"]["ctrl"]
        if ex.phase == "force":
            rows.append((pl.t - ex.t_switch, ex.f_normal, mu, out.extra["sigma_c"]["ctrl"],
                         out.contact.p_contact, ex.f_ref))
        if ex.phase == "done":
            break
    res: dict[str, Any] = {"seed": seed, "t_contact": ex.t_contact, "t_detect": t_det, "f_detect": f_det,
                           "sigma_detect": s_det, "ik_residual": ex.ik_residual}
    res["early"] = t_det is not None and (ex.t_contact is None or t_det < ex.t_contact)
    res["delay"] = (t_det - ex.t_contact) if (t_det is not None and not res["early"]) else math.nan
    if rows:
        a = np.array(rows)
        tt, f, mu_, sg, pc, fr = a.T
        res["ctrl_err_mean"] = float(np.mean(np.abs(mu_ - f)))
        res["ctrl_err_max"] = float(np.max(np.abs(mu_ - f)))
        res["ctrl_in_1sigma"] = float(np.mean(np.abs(mu_ - f) <= sg))
        res["ctrl_p_min"] = float(pc.min())
        step_t = tt % params.force_ref_s
        settled = step_t >= 2.0
        res["track_err"] = float(np.mean(np.abs(f[settled] - fr[settled]))) if settled.any() else math.nan
    return res


def concat(runs: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([r[k] for r in runs]) for k in runs[0]}


def episodes(x: np.ndarray, sel: np.ndarray) -> int:
    """Number of maximal runs of consecutive samples with x and sel both true."""
    y = x & sel
    return int(y[0]) + int(np.sum(y[1:] & ~y[:-1]))


def _kind(r: dict[str, np.ndarray], sel: np.ndarray) -> str:
    return "push" if r["push"][sel].any() else ("pull_moving" if r["moving"][sel].any() else "pull_rest")


def bound_metrics(r: dict[str, np.ndarray], p_key: str = "p_dyn", s_key: str = "sdyn_u",
                  d_key: str | None = "sdyn_d", k_sigma: float = BOUND_SIGMAS) -> dict[str, float]:
    """P_C,dyn ≥ 99 % in every contact above the model's own bound ‖F‖ > kσ_C,dyn(u) (SPEC §6)."""
    mag = np.linalg.norm(r["f"], axis=1)
    sig = r[s_key]
    above = (mag > 0.0) & (mag > k_sigma * np.where(np.isnan(sig), np.inf, sig))
    ok = r[p_key] >= P_DYN_TARGET
    cids = np.unique(r["cid"][r["cid"] >= 0])
    m: dict[str, float] = {"n_events": len(cids)}
    shares, mins, kinds_above, kinds_below = [], [], [], []
    for c in cids:
        sel = r["cid"] == c
        a = sel & above
        if a.any():
            shares.append(float(ok[a].mean()))
            mins.append(float(r[p_key][a].min()))
            kinds_above.append(_kind(r, a))
        else:
            kinds_below.append(_kind(r, sel))
    shares_a = np.array(shares)
    ka, kb = np.array(kinds_above), np.array(kinds_below)
    m["n_above"], m["n_below"] = len(shares), len(kinds_below)
    m["all_ok"] = float(np.mean(shares_a >= 1.0)) if len(shares) else math.nan
    m["share_min"] = float(shares_a.min()) if len(shares) else math.nan
    m["share_median"] = float(np.median(shares_a)) if len(shares) else math.nan
    m["p_min"] = float(min(mins)) if mins else math.nan
    m["samples_ok"] = float(ok[above].mean()) if above.any() else math.nan
    for kind in ("pull_rest", "pull_moving", "push"):
        sel = ka == kind
        m[f"above_{kind}"] = int(sel.sum())
        m[f"ok_{kind}"] = int(np.sum(shares_a[sel] >= 1.0)) if len(shares) else 0
        m[f"below_{kind}"] = int(np.sum(kb == kind))
    # k*: every contact sample with ‖F‖ > k*·σ_C,dyn(u) has P_C,dyn ≥ 99 % (by motion state)
    fail = (mag > 0.0) & ~ok
    ratio = mag / np.where(np.isnan(sig), np.inf, sig)
    for name, sel in (("", fail), ("_rest", fail & ~r["moving"]), ("_moving", fail & r["moving"])):
        m[f"k_star{name}"] = float(ratio[sel].max()) if sel.any() else 0.0
    # why above-bound samples miss: σ_C,dyn along the estimated direction d (eq. 11) vs along u
    if d_key is not None and d_key in r:
        q = r[d_key] / np.where(np.isnan(sig), np.inf, sig)
        m["sd_ratio_miss"] = float(np.median(q[above & ~ok])) if (above & ~ok).any() else math.nan
        m["sd_ratio_ok"] = float(np.median(q[above & ok])) if (above & ok).any() else math.nan
    inc = mag >= F_CONTACT
    s_c = sig[inc]
    m["sigma_u_min"] = float(np.nanmin(s_c)) if inc.any() else math.nan
    m["sigma_u_median"] = float(np.nanmedian(s_c)) if inc.any() else math.nan
    m["sigma_u_p95"] = float(np.nanpercentile(s_c, 95)) if inc.any() else math.nan
    m["sigma_u_median_moving"] = float(np.nanmedian(sig[inc & r["moving"]])) if (inc & r["moving"]).any() else math.nan
    free_moving = (mag == 0.0) & r["moving"]
    m["free_moving_p99"] = float(ok[free_moving].mean()) if free_moving.any() else math.nan
    return m


def coverage(fh: np.ndarray, f: np.ndarray, sd: np.ndarray, moving: np.ndarray) -> dict[str, float]:
    z = np.abs(fh - f) / sd
    m = {}
    for k in COVER:
        m[f"cover_{k}"] = float(np.mean(z <= k))
        m[f"cover_{k}_static"] = float(np.mean(z[~moving] <= k))
        m[f"cover_{k}_moving"] = float(np.mean(z[moving] <= k))
    return m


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

    # P_C,dyn against the model's own bound (SPEC §6)
    m.update({f"bound_{k}": v for k, v in bound_metrics(r).items()})

    # P_C,dyn per contact ≥ 2 N (the former target; informational)
    cids = np.unique(r["cid"][inc])
    mins = np.array([r["p_dyn"][inc & (r["cid"] == c)].min() for c in cids])
    m["n_contacts"] = len(cids)
    m["p_dyn_min"] = float(mins.min()) if len(mins) else math.nan
    m["contacts_ok"] = float(np.mean(mins >= P_DYN_TARGET)) if len(mins) else math.nan
    kinds = np.array([_kind(r, inc & (r["cid"] == c)) for c in cids])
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
    m.update(coverage(fh, f, np.sqrt(np.einsum("kii->ki", cov)), r["moving"]))
    m["moving_share"] = float(r["moving"].mean())
    m["mode_agree"] = float(np.mean(r["moving"] == r["est_moving"]))
    m["saturated"] = int(r["saturated"].sum())

    if "cal_fh" in r:       # the estimator with the calibrated δ_model,dyn
        m.update({f"cal_{k}": v for k, v in coverage(r["cal_fh"], f, r["cal_sd"], r["moving"]).items()})
        m.update({f"cal_bound_{k}": v for k, v in bound_metrics(r, "cal_p_dyn", "cal_sdyn_u", None).items()})
        ratio = r["cal_sdyn_u"][inc] / r["sdyn_u"][inc]
        m["cal_sigma_ratio_median"] = float(np.nanmedian(ratio))
        m["cal_sigma_ratio_moving"] = float(np.nanmedian((r["cal_sdyn_u"] / r["sdyn_u"])[inc & r["moving"]]))
    return m


def push_metrics(runs: list[dict[str, Any]]) -> dict[str, float]:
    d = np.array([x["delay"] for x in runs])
    ok = ~np.isnan(d)
    fd = np.array([x["f_detect"] for x in runs if not math.isnan(x["delay"])])
    m: dict[str, float] = {"n": len(runs), "n_detected": int(ok.sum()),
                           "n_early": int(sum(x["early"] for x in runs)),
                           "n_missed": int(sum(x["t_detect"] is None for x in runs))}
    for name, v in (("delay", d[ok]), ("f_detect", fd)):
        if len(v):
            m[f"{name}_median"], m[f"{name}_mean"] = float(np.median(v)), float(np.mean(v))
            m[f"{name}_min"], m[f"{name}_max"] = float(v.min()), float(v.max())
        else:
            m[f"{name}_median"] = m[f"{name}_mean"] = m[f"{name}_min"] = m[f"{name}_max"] = math.nan
    sd = np.array([x["sigma_detect"] for x in runs if not math.isnan(x["delay"])])
    m["sigma_detect_median"] = float(np.median(sd)) if len(sd) else math.nan
    fc = [x for x in runs if "ctrl_err_mean" in x]
    for k in ("ctrl_err_mean", "ctrl_in_1sigma", "track_err"):
        m[k] = float(np.mean([x[k] for x in fc])) if fc else math.nan
    m["ctrl_err_max"] = float(max(x["ctrl_err_max"] for x in fc)) if fc else math.nan
    m["ctrl_p_min"] = float(min(x["ctrl_p_min"] for x in fc)) if fc else math.nan
    m["ik_residual_max"] = float(max(x["ik_residual"] for x in runs))
    return m


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer and shorter runs (about 1.5 min)")
    ap.add_argument("--runs", type=int, help="number of held-out runs (default 8, quick 3)")
    ap.add_argument("--duration", type=float, help="s per run (default 1200, quick 400)")
    ap.add_argument("--dt", type=float, default=0.01, help="plant / estimator period, s (default 0.01)")
    ap.add_argument("--seed-offset", type=int, default=0, help="added to every seed (another held-out family)")
    ap.add_argument("--pushes", type=int, help="hybrid force-control pushes (default 20, quick 8)")
    ap.add_argument("--push-speed", type=float, default=HybridPushParams.approach_speed,
                    help="approach speed of the push reference, m/s (default: Fig. 6's 2 cm / 2.3 s)")
    ap.add_argument("--push-stiffness", type=float, default=HybridPushParams.stiffness,
                    help="closed-loop contact stiffness of the push, N/m (default 100)")
    ap.add_argument("--cal-runs", type=int, help="free-motion calibration runs (default 4, quick 2; 0: none)")
    ap.add_argument("--sim-delta-dyn-scale", type=float, default=1.0,
                    help="scale of the SIMULATED δ_model,dyn (what-if; the estimators keep the paper's)")
    ap.add_argument("--no-timing", action="store_true", help="skip the step-time micro-benchmark")
    ap.add_argument("--json", help="write the summary rows here (bench/run_all.py)")
    args = ap.parse_args(argv)
    runs = args.runs or (3 if args.quick else 8)
    duration = args.duration or (400.0 if args.quick else 1200.0)
    n_push = args.pushes if args.pushes is not None else (8 if args.quick else 20)
    n_cal = args.cal_runs if args.cal_runs is not None else (2 if args.quick else 4)
    off, scale = args.seed_offset, args.sim_delta_dyn_scale

    t0 = time.monotonic()
    cal_delta, n_cal_samples = None, 0
    if n_cal > 0:
        cal_delta, n_cal_samples = calibrate([CAL_SEED0 + off + i for i in range(n_cal)], duration, args.dt, scale)
    res = concat([simulate(SEED0 + off + i, duration, args.dt,
                           cal_delta=cal_delta, dyn_scale=scale) for i in range(runs)])
    m = metrics(res, args.dt)
    hp = HybridPushParams(approach_speed=args.push_speed, stiffness=args.push_stiffness)
    push_runs = [push_experiment(PUSH_SEED0 + off + i, args.dt, hp, scale) for i in range(n_push)]
    pm = push_metrics(push_runs) if push_runs else {}
    sim_s = time.monotonic() - t0
    if not args.no_timing:
        step = measure_step_time(20000 if args.quick else 60000, batch=100)
        step_best, step_med = float(step.min()), float(np.median(step))
        step_c = measure_step_time(20000, batch=100, ctrl_direction=[0.0, 0.0, -1.0], publish="ctrl")
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = math.nan

    print(f"soft_arm: {runs} held-out runs × {duration:.0f} s at dt = {args.dt * 1e3:.0f} ms "
          f"(seeds {SEED0 + off}..{SEED0 + off + runs - 1}), {m['n_samples']} samples, {m['n_contacts']} contacts "
          f"≥ {F_CONTACT:.0f} N ({m['n_push']} pushes), moving {100 * m['moving_share']:.0f} % of the time, "
          f"free static {m['free_minutes']:.1f} min; pressure saturations {m['saturated']}; estimator/plant "
          f"motion state agree on {100 * m['mode_agree']:.2f} % of samples; simulated deviations × {scale:g}")
    if push_runs:
        print(f"hybrid pushes: seeds {PUSH_SEED0 + off}..{PUSH_SEED0 + off + n_push - 1}, approach "
              f"{1e3 * hp.approach_speed:.1f} mm/s, stiffness {hp.stiffness:.0f} N/m (force rate "
              f"{hp.approach_speed * hp.stiffness:.2f} N/s), max IK residual {1e3 * pm['ik_residual_max']:.2f} mm")
    if cal_delta is not None:
        print(f"calibration: {n_cal} free runs (seeds {CAL_SEED0 + off}..{CAL_SEED0 + off + n_cal - 1}), "
              f"{n_cal_samples} moving samples: δ_model,dyn = [{', '.join(f'{x:.2f}' for x in cal_delta)}] N·m "
              f"(paper [{', '.join(f'{x:g}' for x in DELTA_MODEL_DYN)}])")
    print(f"simulated in {sim_s:.0f} s, load average {load:.2f}")
    table = TargetTable()
    row = table.row

    row("mean force error ‖F̂−F‖, contact (‖F‖ ≥ 2 N)", m["err_contact"], "N", "paper hw: 1.68", None)
    row("mean force error ‖F̂−F‖, all samples", m["err_all"], "N", "paper hw: 2.06", None)
    row("mean |‖F̂‖−‖F‖|, contact", m["mag_err_contact"], "N", "paper hw: 1.68", None)
    row("mean |‖F̂‖−‖F‖|, all samples", m["mag_err_all"], "N", "paper hw: 2.06", None)
    row("mean direction error e∠ (15), contact", m["dir_err_deg"], "deg", "paper hw: ≈ 20", None, "{:.1f}")
    b = {k[6:]: v for k, v in m.items() if k.startswith("bound_")}
    row("contact events above / below 3σ_C,dyn(u)", f"{b['n_above']} / {b['n_below']}", "", "", None, "{}")
    row("  … pulls at rest / pulls moving / pushes above (below)",
        f"{b['above_pull_rest']}({b['below_pull_rest']}) {b['above_pull_moving']}({b['below_pull_moving']}) "
        f"{b['above_push']}({b['below_push']})", "", "", None, "{}")
    row("contacts above the bound with P_C,dyn ≥ 99 % on all samples > 3σ", 100 * b["all_ok"], "%",
        "100 (SPEC §6)", b["all_ok"] >= 1.0, "{:.1f}")
    row("  … ok / above: pulls at rest, pulls moving, pushes",
        f"{b['ok_pull_rest']}/{b['above_pull_rest']} {b['ok_pull_moving']}/{b['above_pull_moving']} "
        f"{b['ok_push']}/{b['above_push']}", "", "", None, "{}")
    row("  … per contact share of samples > 3σ with P_C,dyn ≥ 99 %: min / median",
        f"{100 * b['share_min']:.1f} / {100 * b['share_median']:.1f}", "%", "", None, "{}")
    row("  … all samples > 3σ pooled with P_C,dyn ≥ 99 %", 100 * b["samples_ok"], "%", "", None, "{:.2f}")
    row("  … min P_C,dyn over samples > 3σ", 100 * b["p_min"], "%", "", None, "{:.1f}")
    row("  … k*: P_C,dyn ≥ 99 % on every contact sample with ‖F‖ > k*σ_C,dyn(u): all / rest / moving",
        f"{b['k_star']:.1f} / {b['k_star_rest']:.1f} / {b['k_star_moving']:.1f}", "σ", "3", b["k_star"] <= 3.0, "{}")
    row("  … σ_C,dyn(d̂)/σ_C,dyn(u) on samples > 3σ, median: missed / met",
        f"{b['sd_ratio_miss']:.2f} / {b['sd_ratio_ok']:.2f}", "", "", None, "{}")
    row("σ_C,dyn along the true direction, ‖F‖ ≥ 2 N: min / median / p95",
        f"{b['sigma_u_min']:.2f} / {b['sigma_u_median']:.2f} / {b['sigma_u_p95']:.2f}", "N", "", None, "{}")
    row("[former] min over contacts of min P_C,dyn (‖F‖ ≥ 2 N)", 100 * m["p_dyn_min"], "%", "informational",
        None, "{:.1f}")
    row("[former] contacts ≥ 2 N with P_C,dyn ≥ 99 % throughout", 100 * m["contacts_ok"], "%", "informational",
        None, "{:.1f}")
    row("  … pulls at rest / pulls moving / pushes (ok/all)",
        f"{m['ok_pull_rest']}/{m['n_pull_rest']}  {m['ok_pull_moving']}/{m['n_pull_moving']}  "
        f"{m['ok_push']}/{m['n_push']}", "", "", None, "{}")
    row("contact samples with P_C,dyn ≥ 99 %", 100 * m["samples_ok"], "%", "", None, "{:.1f}")
    for lo, hi in ((2, 4), (4, 6), (6, 8)):
        row(f"  … with {lo} N ≤ ‖F‖ < {hi} N", 100 * m[f"samples_ok_{lo}_{hi}"], "%", "", None, "{:.1f}")
    row("F*: P_C,dyn ≥ 99 % on every sample with ‖F‖ ≥ F*", m["f_star"], "N", "informational", None, "{:.1f}")
    row("push samples ≥ 2 N detected, P_C,ctrl ≥ 99.73 %", 100 * m["push_detect"], "%", "", None, "{:.1f}")
    if push_runs:
        row("hybrid push: detection delay, median (min–max)",
            f"{pm['delay_median']:.2f} ({pm['delay_min']:.2f}–{pm['delay_max']:.2f})", "s",
            f"paper hw: ≈ {PAPER_DELAY_S}", None, "{}")
        row("  … detected / early (before contact) / missed",
            f"{pm['n_detected']}/{pm['n']}  {pm['n_early']}  {pm['n_missed']}", "", "", None, "{}")
        row("  … true force at detection, median (min–max)",
            f"{pm['f_detect_median']:.2f} ({pm['f_detect_min']:.2f}–{pm['f_detect_max']:.2f})", "N",
            "paper hw: > 2", None, "{}")
        row("  … σ_C,ctrl at detection, median", pm["sigma_detect_median"], "N", "", None)
        row("hybrid force control: mean / max |μ_C,ctrl − F|",
            f"{pm['ctrl_err_mean']:.2f} / {pm['ctrl_err_max']:.2f}", "N", "paper hw: 0.49 / < 2", None, "{}")
        row("  … F within μ_C,ctrl ± σ_C,ctrl", 100 * pm["ctrl_in_1sigma"], "%", "paper: almost always",
            None, "{:.1f}")
        row("  … min P_C,ctrl under force control", 100 * pm["ctrl_p_min"], "%", "paper hw: > 98.5", None, "{:.2f}")
        row("  … mean |F − F_ref| (≥ 2 s after each step)", pm["track_err"], "N", "", None)
    row("false contact share, free static (P_C,stat)", 100 * m["false_frac"], "%", "", None, "{:.2f}")
    row("false contact episodes per minute, free static (P_C,stat)", m["false_per_min"], "1/min", "", None)
    row("false contact episodes per minute, free static (P_C,ctrl)", m["false_per_min_ctrl"], "1/min", "", None)
    row("free static samples with P_C,dyn ≥ 99.73 %", 100 * m["false_frac_dyn"], "%", "", None, "{:.2f}")
    row("false contact share, free static (P_C,ctrl)", 100 * m["false_frac_ctrl"], "%", "", None, "{:.2f}")
    row("free moving samples with P_C,dyn ≥ 99 %", 100 * b["free_moving_p99"], "%", "", None, "{:.2f}")
    for k, target in COVER.items():
        v = m[f"cover_{k}"]
        row(f"coverage of ±{k}σ (per axis, published Σ)", 100 * v, "%", f"{100 * target:.2f} ± 3",
            abs(v - target) <= 0.03, "{:.2f}")
        row("  … at rest / moving", f"{100 * m[f'cover_{k}_static']:.2f} / {100 * m[f'cover_{k}_moving']:.2f}",
            "%", "", None, "{}")
    if cal_delta is not None:
        c = {k[10:]: v for k, v in m.items() if k.startswith("cal_bound_")}
        row("[calibrated δ_model,dyn] σ_C,dyn(u) / paper's, median: contact / moving contact",
            f"{m['cal_sigma_ratio_median']:.3f} / {m['cal_sigma_ratio_moving']:.3f}", "", "< 1 to shrink", None, "{}")
        for k, target in COVER.items():
            v = m[f"cal_cover_{k}"]
            row(f"  … coverage of ±{k}σ (held-out), all / moving",
                f"{100 * v:.2f} / {100 * m[f'cal_cover_{k}_moving']:.2f}", "%", f"{100 * target:.2f} ± 3",
                abs(v - target) <= 0.03 and abs(m[f"cal_cover_{k}_moving"] - target) <= 0.03, "{}")
        row("  … contacts above / below its 3σ_C,dyn(u)", f"{c['n_above']} / {c['n_below']}", "", "", None, "{}")
        row("  … of those above, P_C,dyn ≥ 99 % on all samples > 3σ", 100 * c["all_ok"], "%", "100",
            c["all_ok"] >= 1.0, "{:.1f}")
        row("  … free moving samples with P_C,dyn ≥ 99 %", 100 * c["free_moving_p99"], "%", "", None, "{:.2f}")
    if not args.no_timing:
        row("estimator step time, best batch", step_best, "µs", "≤ 25", step_best <= 25.0, "{:.1f}")
        row("estimator step time, median batch", step_med, "µs", f"(load avg {load:.1f})", None, "{:.1f}")
        row("  … with ctrl_direction, publish: ctrl (best / median)",
            f"{step_c.min():.1f} / {np.median(step_c):.1f}", "µs", "", None, "{}")

    table.print(6)
    if args.json:
        summary = table.summary()
        Path(args.json).write_text(json.dumps({"summary": summary, "metrics": m, "push": pm,
                                               "push_runs": push_runs,
                                               "cal_delta": None if cal_delta is None else list(cal_delta)},
                                              indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
