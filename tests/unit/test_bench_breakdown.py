"""The error breakdown of bench/kalman_vs_gmo.py: its sample classes and sums (synthetic data)."""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location(
    "kalman_vs_gmo", Path(__file__).resolve().parents[2] / "bench" / "kalman_vs_gmo.py")
B = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(B)


def _data():
    n = 3000                                        # 3 s at 1 kHz
    t = np.arange(n) * B.DT
    F = np.zeros((n, 6))
    F[1000:2000, 0] = 10.0                          # a 10 N step on at 1 s, off at 2 s
    F[2500:, 5] = np.linspace(0.0, 0.1, n - 2500)   # a slow torque ramp: no jump
    dq = np.full((n, 7), 0.5)
    dq[:1500, 3] = 0.0                              # joint 4 still for the first 1.5 s
    return {"t": t, "f_true": F, "dq": dq}


def test_classes_follow_the_definitions():
    d = _data()
    m = B.breakdown_masks(d, np.full(7, 0.01))
    keep = d["t"] > B.WARMUP_S
    after = m[B.BREAKDOWN[2]]
    n = int(round(B.SETTLE_S / B.DT))                                     # 250 samples
    assert after[1000:1000 + n].all() and not after[1000 + n:2000].any()  # SETTLE_S after the onset
    assert after[2000:2000 + n - 1].all() and not after[2000 + n:].any()  # … and after the release
    assert not m["contact, settled"][1000:1000 + n].any() and m["contact, settled"][1000 + n:2000].all()
    assert m["contact, settled"][2501:].all()                             # the ramp is contact, not a jump
    assert m["free, settled"][2000 + n:2501].all() and not m["free, settled"][~keep].any()
    assert (m["free, settled"] == B.settled_free_mask(d)).all()          # one notion of "settled"
    assert m["joint4 still"].sum() == np.sum(keep[:1500])
    assert not m["joint2 still"].any() and not m["joint6 still"].any()
    assert (m["joints 2, 4, 6 moving"] == (keep & (np.arange(3000) >= 1500))).all()


def test_sums_are_per_class_squared_errors():
    d = _data()
    W = d["f_true"].copy()
    W[:, 1] += 2.0                                   # 2 N force error everywhere
    W[:, 3] += 0.1                                   # 0.1 N m torque error everywhere
    C = np.broadcast_to(np.eye(6), (W.shape[0], 6, 6)).copy()
    C[d["dq"][:, 3] == 0.0] *= 4.0                   # σ twice as large while joint 4 is still
    s = B.breakdown_sums(d, {"W": W, "C": C}, np.full(7, 0.01))
    for k, (n, sF, sT, sN) in s.items():
        assert sF == pytest.approx(4.0 * n) and sT == pytest.approx(0.01 * n)
    # class NEES: e = (0, 2, 0, 0.1, 0, 0) gives 4.01 with Σ = I, a quarter of it with Σ = 4 I
    assert s["joint4 still"][3] / s["joint4 still"][0] == pytest.approx(4.01 / 4.0)
    assert s["joints 2, 4, 6 moving"][3] / s["joints 2, 4, 6 moving"][0] == pytest.approx(4.01)
    assert s["free, settled"][0] + s["contact, settled"][0] + s[B.BREAKDOWN[2]][0] == np.sum(d["t"] > B.WARMUP_S)


def test_covariance_scale_makes_the_mean_nees_the_dimension():
    d = _data()
    rng = np.random.default_rng(3)
    n = d["t"].size
    sigma = np.array([1.0, 2.0, 0.5, 0.1, 0.2, 0.05])
    e = rng.standard_normal((n, 6)) * sigma * 2.0                  # errors twice the reported σ
    res = {"W": d["f_true"] + e, "C": np.broadcast_to(np.diag(sigma ** 2), (n, 6, 6)).copy()}
    kappa = B.covariance_scale([d], [res])
    assert kappa == pytest.approx(4.0, rel=0.05)
    res["C"] *= kappa
    assert B.nees(d, res).mean() == pytest.approx(6.0, rel=1e-9)


def test_protocol_errors_sum_one_axis_and_all_axes():
    d = _data()
    W = d["f_true"].copy()
    W[:, 1] += 2.0
    W[:, 0] += 1.0
    W[:, 5] += 0.3
    n, s_axis, sF, sT = B.protocol_errors(d, {"W": W}, 1)
    assert n == np.sum(d["t"] > B.WARMUP_S)
    assert s_axis == pytest.approx(4.0 * n) and sF == pytest.approx(5.0 * n) and sT == pytest.approx(0.09 * n)
    assert B.protocol_errors(d, {"W": W}, 5)[1] == pytest.approx(0.09 * n)


def test_bootstrap_interval_of_the_pooled_improvement():
    """Runs resampled: identical runs give a point, spread runs an interval around the pooled
    figure; the pooled improvement of the full set lies inside it."""
    same_k, same_g = [np.array([100, 4.0, 0, 0])] * 8, [np.array([100, 16.0, 0, 0])] * 8
    lo, hi = B.bootstrap_improvement(same_k, same_g)
    assert lo == pytest.approx(0.5) and hi == pytest.approx(0.5)
    rng = np.random.default_rng(1)
    k = [np.array([100, v, 0, 0]) for v in rng.uniform(1.0, 9.0, 8)]
    g = [np.array([100, 16.0, 0, 0]) for _ in range(8)]
    lo, hi = B.bootstrap_improvement(k, g)
    pooled = 1.0 - math.sqrt(sum(r[1] for r in k) / sum(r[1] for r in g))
    assert lo < pooled < hi and hi - lo > 0.05


def test_tuning_set_adds_protocol_runs_of_their_own_seeds():
    plan = {k: ([s + 10000 for s in seeds], dur) for k, (seeds, dur) in B.FULL.items()}
    sim = lambda seed, dur, scenario: (seed, dur, scenario)           # noqa: E731
    mixed = B.tuning_runs(plan, "mixed", sim)
    assert mixed == [(s, 25.0, B.default_scenario) for s in (12001, 12002)]
    both = B.tuning_runs(plan, "mixed+protocol", sim)
    assert both[:2] == mixed
    extra = both[2:]
    assert sorted({s for s, _, _ in extra}) == [17001, 17002, 17003, 17004]
    assert [sc for _, _, sc in extra] == [B.paper_force_scenario, B.paper_torque_scenario] * 4
    used = {s for k, (seeds, _) in plan.items() if k != "protocol_tuning" for s in seeds}
    assert not used & {s for s, _, _ in extra}                        # seeds of their own
    with pytest.raises(ValueError):
        B.tuning_runs(plan, "protocol", sim)


def test_held_forces_read_steps_and_trapezoid_plateaus():
    """The tuning's held penalty sees every sustained force ≥ 5 N: a step's last 30 %, a
    trapezoid's plateau (the paper protocol's contacts), not a triangle, a sine or a small force."""
    from gatewayd.sim.arm7 import WrenchSegment, paper_force_scenario

    n = 8000
    t = np.arange(n) * B.DT
    segs = [WrenchSegment(1.0, 2.0, "step", [0.0, 10.0, 0.0, 0, 0, 0]),
            WrenchSegment(2.5, 4.5, "ramp", [0.0, 0.0, -20.0, 0, 0, 0], ramp_s=0.1),
            WrenchSegment(5.0, 6.0, "ramp", [8.0, 0.0, 0.0, 0, 0, 0]),             # triangle: no hold
            WrenchSegment(6.0, 7.0, "sine", [9.0, 0.0, 0.0, 0, 0, 0]),
            WrenchSegment(7.0, 7.9, "step", [3.0, 0.0, 0.0, 0, 0, 0])]             # below 5 N
    W = np.zeros((n, 6))
    W[1000:1700, 1] = 10.0
    W[1700:2000, 1] = 9.0                     # the step's last 30 % held at 0.9
    W[2600:4400, 2] = -20.0
    W[3860:4400, 2] = -15.0                   # the plateau [2.6, 4.4) s: its last 30 % at 0.75
    W[:, 3] = 5.0                             # torque and off-axis force do not count
    W[:, 0] = 4.0
    got = B.held_forces({"segments": segs, "t": t}, {"W": W})
    assert got == pytest.approx([0.9, 0.75])
    # the paper protocol's contact is a held force: one per episode
    proto = paper_force_scenario(8.0, seed=3)
    on = [sg for sg in proto if sg.kind == "ramp"][0]
    W = np.zeros((n, 6))
    W[:, :3] = on.wrench6[:3]
    assert B.held_forces({"segments": proto, "t": t}, {"W": W}) == pytest.approx([1.0])


def test_bootstrap_mean_resamples_runs():
    """Identical runs give a point at their mean; runs of different means an interval around the
    pooled mean, with runs weighted by their sample counts."""
    lo, hi = B.bootstrap_mean([np.full(100, 6.0)] * 6)
    assert lo == pytest.approx(6.0) and hi == pytest.approx(6.0)
    runs = [np.full(100, v) for v in (3.0, 5.0, 6.0, 7.0, 9.0, 20.0)]
    lo, hi = B.bootstrap_mean(runs)
    pooled = np.concatenate(runs).mean()
    assert lo < pooled < hi and hi - lo > 2.0
    # two runs: half the resamples hold both, and their mean weighs each run by its samples
    lo, hi = B.bootstrap_mean([np.full(10, 100.0), np.full(1000, 1.0)], level=0.2)
    assert lo == pytest.approx(hi) == pytest.approx((10 * 100.0 + 1000 * 1.0) / 1010)


def test_kappa_runs_stay_disjoint_from_every_other_phase():
    plan = B.make_plan(B.FULL, 30000)
    assert plan == {k: ([s + 30000 for s in seeds], dur) for k, (seeds, dur) in B.FULL.items()}
    for n in (12, 999):
        more = B.make_plan(B.FULL, 30000, kappa_runs=n)
        kappa = more["kappa"][0]
        assert len(kappa) == len(set(kappa)) == n and kappa[:6] == plan["kappa"][0]
        assert more["kappa"][1] == B.FULL["kappa"][1]
        others = {s for k, (seeds, _) in more.items() if k != "kappa" for s in seeds}
        assert not others & set(kappa)
        assert {k: v for k, v in more.items() if k != "kappa"} == {k: v for k, v in plan.items() if k != "kappa"}
    with pytest.raises(SystemExit):
        B.main(["--kappa-runs", "0"])
