"""bench/soft_arm.py's detection against the model's own bound (SPEC §6) and its push figures,
on synthetic records (no simulation)."""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np

_spec = importlib.util.spec_from_file_location(
    "soft_arm_bench", Path(__file__).resolve().parents[2] / "bench" / "soft_arm.py")
B = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(B)


def _record():
    """Three contact events along x: A (0–9) rises to 6 N with σ = 1 N (above 3σ from 3 N on),
    B (10–19) stays at 2 N with σ = 1 N (below), C (20–29) a push at 5 N with σ = 1 N; free 30–39."""
    n = 40
    f = np.zeros((n, 3))
    f[0:10, 0] = np.linspace(0.6, 6.0, 10)
    f[10:20, 0] = 2.0
    f[20:30, 0] = 5.0
    cid = np.full(n, -1)
    cid[0:10], cid[10:20], cid[20:30] = 0, 1, 2
    sig = np.where(np.linalg.norm(f, axis=1) > 0, 1.0, np.nan)
    p = np.full(n, 0.5)
    p[0:10] = np.where(f[0:10, 0] > 3.0, 0.999, 0.9)
    p[10:20] = 0.95
    p[20:30] = 0.999
    push = np.zeros(n, bool)
    push[20:30] = True
    moving = np.zeros(n, bool)
    moving[30:] = True
    return {"f": f, "cid": cid, "sdyn_u": sig, "p_dyn": p, "push": push, "moving": moving}


def test_bound_counts_and_shares():
    m = B.bound_metrics(_record())
    assert m["n_events"] == 3 and m["n_above"] == 2 and m["n_below"] == 1
    assert m["all_ok"] == 1.0 and m["share_min"] == 1.0 and m["p_min"] == 0.999
    assert m["above_pull_rest"] == 1 and m["above_push"] == 1 and m["below_pull_rest"] == 1
    assert m["ok_push"] == 1 and m["sigma_u_min"] == 1.0
    assert m["free_moving_p99"] == 0.0
    # k*: the largest ‖F‖/σ_C,dyn(u) of a contact sample below 99 % (A at 2.4 N, B at 2 N)
    assert math.isclose(m["k_star"], 2.4) and m["k_star_rest"] == m["k_star"] and m["k_star_moving"] == 0.0


def test_bound_detects_a_miss_above_the_bound():
    r = _record()
    r["p_dyn"][25] = 0.98                    # one push sample above 3σ below 99 %
    m = B.bound_metrics(r)
    assert m["all_ok"] == 0.5 and m["ok_push"] == 0
    assert math.isclose(m["share_min"], 0.9) and m["p_min"] == 0.98 and m["k_star"] == 5.0
    # a larger σ moves the push below the bound: then it is not counted against the target
    r["sdyn_u"][20:30] = 2.0
    m = B.bound_metrics(r)
    assert m["n_above"] == 1 and m["below_push"] == 1 and m["all_ok"] == 1.0


def test_push_metrics_delay_early_and_missed():
    runs = [
        {"delay": 2.0, "f_detect": 1.8, "sigma_detect": 0.65, "early": False, "t_detect": 10.0,
         "ik_residual": 1e-5, "ctrl_err_mean": 0.2, "ctrl_err_max": 0.5, "ctrl_in_1sigma": 0.9,
         "ctrl_p_min": 0.999, "track_err": 0.1},
        {"delay": 3.0, "f_detect": 2.6, "sigma_detect": 0.9, "early": False, "t_detect": 11.0,
         "ik_residual": 2e-5, "ctrl_err_mean": 0.4, "ctrl_err_max": 1.5, "ctrl_in_1sigma": 0.7,
         "ctrl_p_min": 0.99, "track_err": 0.3},
        {"delay": math.nan, "f_detect": None, "sigma_detect": None, "early": True, "t_detect": 5.0,
         "ik_residual": 1e-5},
        {"delay": math.nan, "f_detect": None, "sigma_detect": None, "early": False, "t_detect": None,
         "ik_residual": 1e-5},
    ]
    m = B.push_metrics(runs)
    assert (m["n"], m["n_detected"], m["n_early"], m["n_missed"]) == (4, 2, 1, 1)
    assert m["delay_median"] == 2.5 and m["delay_min"] == 2.0 and m["delay_max"] == 3.0
    assert m["f_detect_median"] == 2.2 and m["ctrl_err_max"] == 1.5 and m["ctrl_p_min"] == 0.99
    assert math.isclose(m["ctrl_err_mean"], 0.3)


def test_coverage_counts_per_axis():
    f = np.zeros((4, 3))
    fh = np.array([[0.5, 0, 0], [1.5, 0, 0], [2.5, 0, 0], [3.5, 0, 0]])
    m = B.coverage(fh, f, np.ones((4, 3)), np.array([False, False, True, True]))
    assert m["cover_1"] == 9 / 12 and m["cover_3"] == 11 / 12
    assert m["cover_1_moving"] == 4 / 6 and m["cover_2_static"] == 1.0
