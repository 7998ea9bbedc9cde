"""The compiled estimator kernels (estimators/_momentum.c) against the numpy reference code.

Each comparison runs two estimators with the same parameters side by side on the same simulated
arm7 samples (the plant of ``gatewayd.sim.arm7``, as bench/estimator_step.py builds them), one on
the C kernel and one on the numpy path, and compares states, wrench, covariance and NIS at every
step. The samples include period jitter (T varies within the clamp), one gap that re-anchors and
one repeated sample.

Tolerances. The covariances and the momentum-observer quantities agree to ≈ 1e-14 relative. The
Kalman state and NIS agree to ≈ 1e-13 of their scale and ≈ 5e-12 relative per step: the
innovation ν = y − C x⁻ is the difference of two momenta ≈ 600× larger than itself, so each
path's last-bit rounding of x⁻ shows up ≈ 600× magnified in ν, in the NIS νᵀS⁻¹ν and, integrated
by the filter, in f̂. Both paths are equally far from a long-double reference of the same filter
(≈ 1e-13 of max |f̂|, ≈ 3e-12 of the NIS): this is the conditioning of the double-precision filter,
not a difference between the two codes.

Set GATEWAYD_REQUIRE_KERNELS=1 (CI) to make a missing extension a failure; otherwise the C-vs-
numpy comparisons skip when it is not built.
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from gatewayd.estimators import kalman
from gatewayd.estimators.kalman import (KalmanWrenchEstimator, MomentumObserverEstimator,
                                        WeightedMomentumObserverEstimator, gauss_markov_coefficients)
from gatewayd.sim import arm7

_momentum = kalman._momentum
needs_kernels = pytest.mark.skipif(
    _momentum is None or kalman.PURE_PYTHON,
    reason="gatewayd.estimators._momentum is not built (no C compiler at install time) or "
           "GATEWAYD_PURE_PYTHON is set: only the numpy path runs, nothing to compare")

STEPS = 2500
EPOCH = 1.7e9
TIME_TOL = 1e-12      # states and wrench, relative to their largest magnitude over the run
COV_TOL = 1e-12       # covariances, relative to their largest entry at that step
NIS_TOL = 1e-10       # NIS, relative per step (observed ≤ 5e-12; see the module docstring)


def _friction() -> dict:
    nf = arm7.FrictionParams.arm7_nominal()
    return {"c_C": nf.c_C.tolist(), "c_S": nf.c_S.tolist(), "v_S": nf.v_S.tolist(), "c_V": nf.c_V.tolist()}


def _make(cls, model, n_ext: int = 6, kernel: str | None = None, **kw):
    params = cls.params_model(tcp_frame=arm7.TCP_FRAME, point_contact=n_ext == 3, friction=_friction(), **kw)
    est = cls("test", model, params, 1e-3)
    if kernel is not None:
        est.kernel = kernel
    return est


@pytest.fixture(scope="module")
def model():
    return arm7.load_arm7_model()


@pytest.fixture(scope="module")
def run():
    """arm7 plant, default trajectory and random wrench scenario; times with jitter, a gap, a repeat."""
    params = arm7.Arm7SimParams(seed=1, robot_seed=0, dt=1e-3,
                                wrench=arm7.default_scenario(STEPS * 1e-3 + 1.0, seed=1))
    sim = arm7.run(arm7.Arm7Plant(params), STEPS)
    rng = np.random.default_rng(5)
    t = EPOCH + sim["t"] + rng.uniform(-3e-4, 3e-4, STEPS)    # T within [0.4, 1.6] ms: varies
    t[1200:] += 0.01                                          # a 10 ms gap: re-anchored
    t[1800] = t[1799]                                         # a repeated sample
    inputs = [{"joints": {"q": sim["q"][k], "dq": sim["dq"][k], "tau": sim["tau"][k]}} for k in range(STEPS)]
    return t.tolist(), inputs


def _wrench(out) -> np.ndarray:
    w = out.wrench
    return w.force if w.torque is None else np.concatenate([w.force, w.torque])


def _side_by_side(ests: dict, run, state: dict) -> dict:
    """Step both estimators; per step: wrench, covariance, extras and the named state arrays."""
    ts, inputs = run
    rec = {k: {"f": [], "cov": [], "extra": [], **{s: [] for s in state}} for k in ests}
    for t, inp in zip(ts, inputs):
        for k, est in ests.items():
            out = est.step(t, inp, True)
            r = rec[k]
            r["f"].append(_wrench(out))
            r["cov"].append(out.wrench.cov)
            r["extra"].append(out.extra)
            for s, get in state.items():
                r[s].append(np.array(get(est), dtype=float, copy=True))
    for r in rec.values():
        for s in r:
            if s != "extra":
                r[s] = np.array(r[s])
    return rec


def _assert_close_run(c: np.ndarray, ref: np.ndarray, tol: float, what: str) -> float:
    """|c − ref| ≤ tol · (largest |ref| of that component over the run); returns the ratio."""
    scale = np.abs(ref).max(axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    err = float((np.abs(c - ref) / scale).max())
    assert err <= tol, f"{what}: max |C − numpy| / max |numpy| = {err:.2e} > {tol:.0e}"
    return err


def _assert_close_step(c: np.ndarray, ref: np.ndarray, tol: float, what: str) -> float:
    """|c − ref| ≤ tol · (largest |ref| entry at that step)."""
    axes = tuple(range(1, ref.ndim))
    scale = np.abs(ref).max(axis=axes, keepdims=True)
    scale = np.where(scale > 0, scale, 1.0)
    err = float((np.abs(c - ref) / scale).max())
    assert err <= tol, f"{what}: max |C − numpy| / max |numpy| (per step) = {err:.2e} > {tol:.0e}"
    return err


def _assert_same_extras(rc: list, rn: list) -> np.ndarray:
    """Same extra dicts (keys and values; NIS to NIS_TOL); returns the NIS pairs."""
    nis = []
    for ec, en in zip(rc, rn):
        assert ec.keys() == en.keys()
        for key in ec:
            if key == "nis":
                nis.append((ec[key], en[key]))
            else:
                assert ec[key] == en[key], key
    nis = np.array(nis)
    if nis.size:
        rel = np.abs(nis[:, 0] - nis[:, 1]) / np.abs(nis[:, 1])
        assert rel.max() <= NIS_TOL, f"NIS: max relative difference {rel.max():.2e}"
    return nis


# --------------------------------------------------------------------------------------------
# availability, switch, environment
# --------------------------------------------------------------------------------------------
def test_kernels_present_when_required(model):
    """Fails (never skips) when GATEWAYD_REQUIRE_KERNELS=1 and the extension is missing."""
    if os.environ.get("GATEWAYD_REQUIRE_KERNELS", "").strip() not in ("", "0") and _momentum is None:
        try:
            import gatewayd.estimators._momentum  # noqa: F401
        except ImportError as e:
            pytest.fail(f"GATEWAYD_REQUIRE_KERNELS=1 but the compiled kernels are missing: {e}")
        pytest.fail("GATEWAYD_REQUIRE_KERNELS=1 but kalman.py did not load the compiled kernels")
    expected = "c" if _momentum is not None and not kalman.PURE_PYTHON else "numpy"
    assert kalman.DEFAULT_KERNEL == expected
    for cls in (KalmanWrenchEstimator, MomentumObserverEstimator, WeightedMomentumObserverEstimator):
        assert _make(cls, model).kernel == expected


def test_kernel_switch(model, monkeypatch):
    est = _make(KalmanWrenchEstimator, model, kernel="numpy")
    assert est.kernel == "numpy"
    with pytest.raises(ValueError, match="kernel must be"):
        est.kernel = "fortran"
    monkeypatch.setattr(kalman, "_momentum", None)             # as on a machine without the build
    with pytest.raises(RuntimeError, match="not built"):
        est.kernel = "c"
    assert est.kernel == "numpy"


def test_pure_python_environment_variable():
    code = ("from gatewayd.estimators import kalman as k; "
            "print(k.PURE_PYTHON, k.DEFAULT_KERNEL, k.MomentumObserverEstimator.__name__)")
    env = {**os.environ, "GATEWAYD_PURE_PYTHON": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=60).stdout.split()
    assert out[:2] == ["True", "numpy"]


# --------------------------------------------------------------------------------------------
# C vs numpy on simulated arm7 data
# --------------------------------------------------------------------------------------------
KALMAN_STATE = {"x": lambda e: e.x, "P": lambda e: e.P}


@needs_kernels
@pytest.mark.parametrize("n_ext, tau_f", [(6, None), (3, None), (6, 0.5), (3, 0.02)],
                         ids=["n6-random-walk", "n3-random-walk", "n6-gauss-markov", "n3-gauss-markov"])
def test_kalman_c_matches_numpy(model, run, n_ext, tau_f):
    kw = {} if tau_f is None else {"wrench_time_constant_s": tau_f}
    ests = {"c": _make(KalmanWrenchEstimator, model, n_ext, "c", **kw),
            "numpy": _make(KalmanWrenchEstimator, model, n_ext, "numpy", **kw)}
    rec = _side_by_side(ests, run, KALMAN_STATE)
    c, ref = rec["c"], rec["numpy"]
    N = 7
    _assert_close_run(c["f"], ref["f"], TIME_TOL, "wrench f̂")
    _assert_close_run(c["x"][:, :N], ref["x"][:, :N], TIME_TOL, "momentum p̂")
    _assert_close_step(c["P"], ref["P"], COV_TOL, "P")
    _assert_close_step(c["cov"], ref["cov"], COV_TOL, "wrench covariance")
    nis = _assert_same_extras(c["extra"], ref["extra"])
    assert len(nis) > 0.9 * STEPS
    assert sum("reanchored" in e for e in c["extra"]) == 1
    assert sum("repeated" in e for e in c["extra"]) == 1
    assert ests["c"].nis == pytest.approx(ests["numpy"].nis, rel=NIS_TOL)
    # what the step leaves for inspection is the same too
    kc, kn = ests["c"], ests["numpy"]
    np.testing.assert_allclose(kc.qc_p, kn.qc_p, rtol=1e-15)
    for name in ("A", "Q"):
        a, b = getattr(kc.discretize, name), getattr(kn.discretize, name)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * np.abs(b).max(), err_msg=name)
    for name in ("R", "_K"):
        a, b = getattr(kc, name), getattr(kn, name)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-11 * np.abs(b).max(), err_msg=name)
    for name in ("nu", "_Sinv_nu"):        # (the innovation and S⁻¹ν carry ν's magnified rounding)
        a, b = getattr(kc, name), getattr(kn, name)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * np.abs(b).max(), err_msg=name)


GMO_STATE = {"p_hat": lambda e: e.p_hat, "r": lambda e: e.r, "Sigma_r": lambda e: e._residual_cov()}


@needs_kernels
@pytest.mark.parametrize("cls, n_ext, kw", [
    (MomentumObserverEstimator, 6, {}),
    (MomentumObserverEstimator, 3, {}),
    (WeightedMomentumObserverEstimator, 6, {}),
    (WeightedMomentumObserverEstimator, 3, {"residual_var": [0.1, 0.2, 0.1, 0.05, 0.05, 0.02, 0.02]}),
], ids=["gmo-n6", "gmo-n3", "gmo_weighted-n6", "gmo_weighted-n3-residual_var"])
def test_momentum_observer_c_matches_numpy(model, run, cls, n_ext, kw):
    ests = {"c": _make(cls, model, n_ext, "c", **kw), "numpy": _make(cls, model, n_ext, "numpy", **kw)}
    rec = _side_by_side(ests, run, {k: v for k, v in GMO_STATE.items() if k != "Sigma_r"})
    c, ref = rec["c"], rec["numpy"]
    np.testing.assert_array_equal(c["p_hat"], ref["p_hat"])       # same scalar operations, same order
    np.testing.assert_array_equal(c["r"], ref["r"])
    _assert_close_step(c["f"], ref["f"], COV_TOL, "wrench f̂")
    _assert_close_step(c["cov"], ref["cov"], COV_TOL, "wrench covariance")
    _assert_same_extras(c["extra"], ref["extra"])
    if "residual_var" not in kw:                                # Σ_r as the C kernel left it
        np.testing.assert_allclose(ests["c"].Sigma_r, ests["numpy"].Sigma_r, rtol=1e-13, atol=0)


def test_gauss_markov_coefficients_match(model):
    if _momentum is None:
        pytest.skip("gatewayd.estimators._momentum is not built: nothing to compare")
    for a in (0.0, 1e-3, 0.5, 0.9, 1.0, 2.0, 50.0, 1e4):
        for T in (2e-4, 1e-3, 5e-3):
            np.testing.assert_allclose(_momentum.gauss_markov_coefficients(a, T),
                                       gauss_markov_coefficients(a, T), rtol=1e-15, atol=0)


# --------------------------------------------------------------------------------------------
# fallbacks: the C kernel declines, the numpy path (LU / pinv) takes over
# --------------------------------------------------------------------------------------------
def _warm_pair(cls, model, run, n: int = 300, **kw):
    ts, inputs = run
    ests = [_make(cls, model, 6, k, **kw) for k in ("c", "numpy")]
    for t, inp in zip(ts[:n], inputs[:n]):
        for e in ests:
            e.step(t, inp, True)
    return ests


@needs_kernels
def test_kalman_indefinite_S_falls_back_to_lu(model, run):
    kc, kn = _warm_pair(KalmanWrenchEstimator, model, run)
    for e in (kc, kn):          # a huge negative entry: S = P⁻_pp + R_k is indefinite
        np.copyto(e.P, kc.P)
        np.copyto(e.x, kc.x)
        e.P[2, 2] = -1e6
    x0, P0 = kc.x.copy(), kc.P.copy()
    assert np.linalg.eigvalsh(kc.P[:7, :7] + kc.R).min() < 0
    # the kernel itself declines and leaves the state alone
    assert _momentum.kalman_advance(1e-3, *kc._c_args) is None
    np.testing.assert_array_equal(kc.x, x0)
    np.testing.assert_array_equal(kc.P, P0)
    out_c, out_n = kc._advance(1e-3), kn._advance(1e-3)
    assert np.isfinite(out_c["nis"]) and out_c == out_n           # the same LU step, bit for bit
    np.testing.assert_array_equal(kc.x, kn.x)
    np.testing.assert_array_equal(kc.P, kn.P)
    # … which is the LU solution: S (left as P⁻_pp + R_k by the fallback) is indefinite
    S = kn.S.copy()
    assert np.linalg.eigvalsh(S).min() < 0
    np.testing.assert_allclose(kn._Sinv_nu, np.linalg.solve(S, kn.nu), rtol=1e-10)
    assert kc.kernel == "c"                                        # the next step is C again


@needs_kernels
@pytest.mark.parametrize("how", ["zero row (J Jᵀ singular)", "dependent rows (rcond test)"])
@pytest.mark.parametrize("cls", [MomentumObserverEstimator, WeightedMomentumObserverEstimator])
def test_momentum_observer_singular_jacobian_falls_back_to_pinv(model, run, cls, how):
    gc, gn = _warm_pair(cls, model, run)
    for e in (gc, gn):
        np.copyto(e.p_hat, gc.p_hat)
        np.copyto(e.r, gc.r)
        J = e.terms.J
        if how.startswith("zero"):
            J[5] = 0.0
        else:                   # cond(J W Jᵀ) ≈ 1e16: Cholesky succeeds, its diagonal fails rcond
            J[5] = J[4] + 1e-7 * np.abs(J[4]).max() * np.linspace(1.0, -1.0, 7)
    if how.startswith("dependent"):
        w = 1.0 / gc.sigma2_p if gc.weighted else np.ones(7)
        JT = gc.terms.JT
        d = np.abs(np.diag(np.linalg.cholesky((JT.T * w) @ JT)))
        assert d.min() < gc.rcond * d.max()
    assert not _momentum.gmo_advance(1e-3, *[a.copy() if isinstance(a, np.ndarray) else a
                                             for a in (getattr(b, "array", b) for b in gc._c_args)])
    f0 = gc.f.copy()
    gc._advance(1e-3)
    gn._advance(1e-3)
    assert not np.array_equal(gc.f, f0)
    np.testing.assert_array_equal(gc.p_hat, gn.p_hat)
    np.testing.assert_array_equal(gc.f, gn.f)                      # numpy's pinv, on both
    np.testing.assert_array_equal(gc.P_f, gn.P_f)
    assert np.all(np.isfinite(gc.P_f))


# --------------------------------------------------------------------------------------------
# argument checks
# --------------------------------------------------------------------------------------------
@needs_kernels
def test_kalman_advance_checks_arguments(model):
    est = _make(KalmanWrenchEstimator, model, 6, "c")
    args = list(est._c_args)
    names = ["T0", "a", "x", "P", "p", "u_prev", "JT_prev", "sigma2_prev", "M", "Qc_f", "Q_qdot", "qc_p",
             "A", "Q", "R", "nu", "K", "Sinv_nu"]

    def call(**repl):
        a = [repl.get(n, v) for n, v in zip(names, args)]
        return _momentum.kalman_advance(1e-3, *a)

    with pytest.raises(ValueError, match=r"P must have shape \(13, 13\), got \(12, 12\)"):
        call(P=np.zeros((12, 12)))
    with pytest.raises(ValueError, match=r"x must have shape \(13,\), got \(14,\)"):
        call(x=np.zeros(14))
    with pytest.raises(ValueError, match=r"JT_prev must have shape \(7, 6\)"):
        call(JT_prev=np.zeros((6, 7)))
    with pytest.raises(ValueError, match=r"M must have shape \(7, 7\), got 3 dimensions"):
        call(M=np.zeros((7, 7, 1)))
    with pytest.raises(ValueError, match="R must be float64"):
        call(R=np.zeros((7, 7), dtype=np.float32))
    with pytest.raises(ValueError, match="P must be a writable float64 array"):
        ro = np.zeros((13, 13))
        ro.setflags(write=False)
        call(P=ro)
    with pytest.raises(ValueError, match="u_prev must be a float64 array, got list"):
        call(u_prev=[0.0] * 7)
    with pytest.raises(ValueError, match="T, T0 must be > 0"):
        _momentum.kalman_advance(0.0, *args)
    with pytest.raises(TypeError, match="expects 19 arguments"):
        _momentum.kalman_advance(1e-3, *args[:-1])
    # the state was never touched by the refused calls
    np.testing.assert_array_equal(est.P, _make(KalmanWrenchEstimator, model, 6, "numpy").P)


@needs_kernels
def test_gmo_advance_checks_arguments(model):
    est = _make(MomentumObserverEstimator, model, 6, "c")
    args = list(est._c_args)
    names = ["p_hat", "p", "u_prev", "K_O", "r", "f", "P_f", "Sigma_r", "JT", "M", "Q_qdot", "KKF",
             "F_diag", "sigma2", "rcond", "weighted", "Sigma_r_given"]

    def call(**repl):
        return _momentum.gmo_advance(1e-3, *[repl.get(n, v) for n, v in zip(names, args)])

    with pytest.raises(ValueError, match=r"JT must have shape \(7, 6\), got \(6, 7\)"):
        call(JT=est.terms.J)
    with pytest.raises(ValueError, match=r"P_f must have shape \(6, 6\)"):
        call(P_f=np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"K_O must have shape \(7,\), got \(6,\)"):
        call(K_O=np.ones(6))
    with pytest.raises(ValueError, match="Sigma_r must be a writable"):
        ro = np.zeros((7, 7))
        ro.setflags(write=False)
        call(Sigma_r=ro)
    with pytest.raises(TypeError, match="expects 18 arguments"):
        _momentum.gmo_advance(1e-3, *args[:-1])


# --------------------------------------------------------------------------------------------
# rigid-body terms: compiled rigid_terms vs the pinocchio path of MomentumTerms.compute
# --------------------------------------------------------------------------------------------
TERMS = ("M", "p", "CTdq", "J", "g", "tau_fric", "u")
TERMS_TOL = 1e-12          # relative to the term's largest |entry| over the run (observed ≤ 1e-14)


def _branched_model():
    """A tree: a trunk of RZ, RY, unaligned joints and two branches (RX; RZ), random inertias,
    the TCP on the second branch (the first branch's joint does not support it)."""
    import pinocchio as pin
    rng = np.random.default_rng(11)
    m = pin.Model()

    def add(parent, joint, name):
        X = pin.SE3(pin.exp3(rng.normal(size=3) * 0.5), rng.normal(size=3) * 0.2)
        j = m.addJoint(parent, joint, X, name)
        I = pin.Inertia.Random()
        m.appendBodyToJoint(j, I, pin.SE3.Identity())
        return j
    a = add(0, pin.JointModelRZ(), "j1")
    b = add(a, pin.JointModelRY(), "j2")
    c = add(b, pin.JointModelRevoluteUnaligned(np.array([0.6, 0.0, 0.8])), "j3")
    add(c, pin.JointModelRX(), "left")
    d = add(c, pin.JointModelRZ(), "right1")
    e = add(d, pin.JointModelRY(), "right2")
    m.addFrame(pin.Frame("tcp", e, 0, pin.SE3(np.eye(3), np.array([0.05, -0.02, 0.1])),
                         pin.FrameType.OP_FRAME))
    m.armature = rng.uniform(0.0, 0.2, m.nv)
    return m


def _terms_pair(model, frame, friction):
    from gatewayd.estimators.dynamics import FrictionModel, MomentumTerms
    f = FrictionModel(**friction) if friction else None
    return MomentumTerms(model, frame, 6, f)


@needs_kernels
@pytest.mark.parametrize("which", ["arm7", "arm7-config", "tree"])
def test_rigid_terms_match_pinocchio(model, which):
    from gatewayd.estimators import dynamics
    from gatewayd.settings import load_settings
    if which == "arm7":
        m, frame, fr = model, arm7.TCP_FRAME, _friction()
    elif which == "arm7-config":          # identified links and armature (the shipped config)
        from conftest import CONFIG
        s = load_settings(CONFIG / "arm7.yaml")
        p = kalman.KalmanParams.model_validate(s.estimators[0].params)
        m, frame, fr = dynamics.robot_model(p, s.config_dir), p.tcp_frame, p.friction.model_dump()
    else:
        m, frame = _branched_model(), "tcp"
        fr = {"c_C": 0.3, "c_S": 0.1, "v_S": 0.05, "c_V": 0.2, "n": m.nv}
    t = _terms_pair(m, frame, fr)
    assert t.compiled
    rng = np.random.default_rng(3)
    diff, scale = dict.fromkeys(TERMS, 0.0), dict.fromkeys(TERMS, 0.0)
    for k in range(300):
        t.q[:] = rng.uniform(-np.pi, np.pi, m.nv)
        t.dq[:] = rng.uniform(-3, 3, m.nv) * (rng.random(m.nv) > 0.25)    # some joints at rest
        t.tau[:] = rng.normal(size=m.nv) * 5
        t.compute()
        c = {n: getattr(t, n).copy() for n in TERMS}
        t.compute_reference()
        for n in TERMS:
            ref = getattr(t, n)
            diff[n] = max(diff[n], float(np.abs(c[n] - ref).max()))
            scale[n] = max(scale[n], float(np.abs(ref).max()))
    worst = {n: diff[n] / scale[n] for n in TERMS}       # relative to the term's scale over the run
    assert max(worst.values()) <= TERMS_TOL, worst
    if which == "tree":                  # the branch off the TCP's path has a zero J column
        assert not np.any(t.J[:, m.getJointId("left") - 1])


def test_rigid_terms_decline_other_joints_and_the_switch():
    import pinocchio as pin
    from gatewayd.estimators.dynamics import MomentumTerms
    m = pin.Model()
    j = m.addJoint(0, pin.JointModelPZ(), pin.SE3.Identity(), "slide")
    m.appendBodyToJoint(j, pin.Inertia.Random(), pin.SE3.Identity())
    j2 = m.addJoint(j, pin.JointModelRZ(), pin.SE3.Identity(), "turn")
    m.appendBodyToJoint(j2, pin.Inertia.Random(), pin.SE3.Identity())
    m.addFrame(pin.Frame("tcp", j2, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    t = MomentumTerms(m, "tcp", 6)
    assert not t.compiled                  # a prismatic joint: the pinocchio path
    t.dq[:] = (0.1, -0.2)
    t.compute()
    assert np.all(np.isfinite(t.M)) and t.M[0, 0] > 0
    with pytest.raises(RuntimeError, match="not available"):
        t.compiled = True


@needs_kernels
def test_kalman_on_compiled_terms_matches_the_reference_terms(model, run):
    est_c, est_r = _make(KalmanWrenchEstimator, model), _make(KalmanWrenchEstimator, model)
    assert est_c.terms.compiled
    est_r.terms.compiled = False
    rec = _side_by_side({"c": est_c, "r": est_r}, run, KALMAN_STATE)
    _assert_close_run(rec["c"]["f"], rec["r"]["f"], 1e-10, "wrench")
    _assert_close_step(rec["c"]["cov"], rec["r"]["cov"], COV_TOL, "covariance")


@needs_kernels
def test_rigid_terms_checks_arguments(model):
    from gatewayd.estimators.dynamics import MomentumTerms
    t = MomentumTerms(model, arm7.TCP_FRAME, 6)
    args = list(t._c_args)
    with pytest.raises(ValueError, match="packed joint tree"):
        _momentum.rigid_terms(np.zeros(5), *args[1:])
    with pytest.raises(ValueError, match="M must have shape"):
        _momentum.rigid_terms(*args[:5], np.zeros((6, 7)), *args[6:])
    with pytest.raises(ValueError, match="writable"):
        ro = np.zeros(7)
        ro.setflags(write=False)
        _momentum.rigid_terms(*args[:6], ro, *args[7:])
    with pytest.raises(TypeError, match="12 arguments"):
        _momentum.rigid_terms(*args[:11])


# --------------------------------------------------------------------------------------------
# step helpers: speed_variance, copy_pairs, contact_projection (bit-identical to the references)
# --------------------------------------------------------------------------------------------
@needs_kernels
def test_speed_variance_and_copy_pairs_equal_numpy():
    from gatewayd.estimators.friction import speed_dependent_variance
    rng = np.random.default_rng(4)
    for _ in range(200):
        n = int(rng.integers(1, 10))
        dq = rng.normal(size=n) * rng.choice([1e-3, 1.0])
        dq[rng.random(n) < 0.2] = 0.0
        if rng.random() < 0.1:
            dq[0] = np.nan
        beta, qm, qs = rng.uniform(0, 0.01, n), rng.uniform(0, 1, n), rng.uniform(0, 1, n)
        out = np.empty(n)
        _momentum.speed_variance(dq, beta, qm, qs, out)
        ref = speed_dependent_variance(dq, beta, qs, qm)               # (16), the numpy reference
        assert np.array_equal(out, ref)
    J = rng.normal(size=(6, 7))
    JT, JT_prev = J[:3].T, np.zeros((7, 3))
    u, u_prev = rng.normal(size=7), np.zeros(7)
    _momentum.copy_pairs(JT_prev, JT, u_prev, u)
    assert np.array_equal(JT_prev, JT) and np.array_equal(u_prev, u)
    with pytest.raises(ValueError, match="shape"):
        _momentum.copy_pairs(np.zeros(6), u)
    with pytest.raises(TypeError, match="pairs"):
        _momentum.copy_pairs(u_prev)


@needs_kernels
def test_contact_projection_is_bit_identical_to_the_python_code():
    from gatewayd.estimators import contact
    rng = np.random.default_rng(9)
    cases = [(np.zeros(3), np.eye(3)), (np.array([np.nan, 0, 0]), np.eye(3)), (np.array([np.inf, 1, 0]), np.eye(3)),
             (np.array([1.0, 0, 0]), np.zeros((3, 3))), (np.array([1.0, 0, 0]), -np.eye(3)),
             (np.array([0, 2.0, 0]), np.full((3, 3), np.inf)), (np.array([0, 0, 1e-300]), np.eye(3) * 1e-300)]
    for _ in range(3000):
        A = rng.normal(size=(3, 3))
        cases.append((rng.normal(size=3) * rng.choice([1e-3, 1.0, 50.0]), A @ A.T * rng.choice([1e-6, 1.0])))
    big = np.zeros((6, 6))
    for mu, S in cases:
        big[:3, :3] = S
        for level in (0.0, 0.7):
            for Sig in (S, big[:3, :3]):             # (the estimators pass a view of the 6×6)
                a = contact.p_contact_estimated(mu, Sig, level)
                b = contact.p_contact_estimated_reference(mu, Sig, level)
                assert np.array_equal(np.array(a[:3]), np.array(b[:3]), equal_nan=True), (mu, S)
                assert (a.direction is None) == (b.direction is None)
                if a.direction is not None:
                    assert np.array_equal(a.direction, b.direction)
    a = contact.p_contact_estimated([1.0, 2.0, 2.0], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])   # lists: Python
    assert a.mu_C == 3.0 and a.p == contact.p_contact_estimated_reference(np.array([1.0, 2, 2]), np.eye(3)).p


@needs_kernels
@pytest.mark.parametrize("cls, n_ext, kappa", [(KalmanWrenchEstimator, 6, 0.595), (KalmanWrenchEstimator, 3, 1.0),
                                               (MomentumObserverEstimator, 6, 35.54),
                                               (WeightedMomentumObserverEstimator, 3, 2.0)])
def test_compiled_output_equals_the_reference(model, run, cls, n_ext, kappa):
    """MomentumEstimator._output_compiled (wrench_output: copies, κ·Σ, projection in one call)
    against _output_reference, on the same filter state each step: the same wrench, covariance
    and contact decision bit for bit, valid and invalid steps, detector state carried along."""
    from gatewayd.estimators import contact
    est = _make(cls, model, n_ext, covariance_scale=kappa,
                contact={"threshold": 0.9, "force_level": 1.0, "min_force": 2.0, "release_force": 1.0})
    scratch, det_a, det_b = (contact.ContactDetector.from_params(est.params.contact) for _ in range(3))
    ts, inputs = run
    decisions = set()
    for k, (t, inp) in enumerate(zip(ts, inputs)):
        est.detector = scratch                     # (step's own output: not compared)
        est.step(t, inp, True)
        valid = k % 97 != 3
        est.detector = det_a
        a = est._output_compiled(t, valid, {})
        est.detector = det_b
        b = est._output_reference(t, valid, {})
        for x, y in ((a.wrench.force, b.wrench.force), (a.wrench.cov, b.wrench.cov)):
            assert x.tobytes() == y.tobytes() and x.shape == y.shape
        assert (a.wrench.torque is None) == (b.wrench.torque is None) == (n_ext == 3)
        if n_ext == 6:
            assert a.wrench.torque.tobytes() == b.wrench.torque.tobytes()
        assert (a.wrench.t, a.wrench.valid, a.wrench.frame) == (b.wrench.t, b.wrench.valid, b.wrench.frame)
        ca, cb = a.contact, b.contact
        assert (ca.p_contact, ca.contact, ca.threshold, ca.valid) == (cb.p_contact, cb.contact, cb.threshold, cb.valid)
        assert (ca.direction is None) == (cb.direction is None)
        if ca.direction is not None:
            assert ca.direction.tobytes() == cb.direction.tobytes()
        assert not np.shares_memory(a.wrench.force, est._estimate()[0])   # the output keeps its own copy
        decisions.add(ca.contact)
    assert decisions == {True, False}                  # the run enters and leaves contact


@needs_kernels
@pytest.mark.parametrize("n", [1, 2, 3, 8, 41, 129])
def test_prefix_product_equals_the_numpy_scan(n):
    """fbg_shape._prefix_product (prefix_product3: the products in sequence) against the numpy
    Hillis–Steele scan it replaces: equal to round-off, also in place (E is out), and a stack
    that is not C-contiguous takes the numpy path."""
    from gatewayd.estimators import fbg_shape
    rng = np.random.default_rng(n)
    A = rng.normal(size=(n, 3, 3))
    E = np.linalg.qr(A)[0] * rng.uniform(0.8, 1.2, (n, 1, 1))      # rotations, scaled a little
    ref = fbg_shape._prefix_product_reference(E.copy(), np.empty_like(E), np.empty_like(E))
    seq = np.empty_like(E)
    seq[0] = E[0]
    for k in range(1, n):
        seq[k] = seq[k - 1] @ E[k]
    out = np.empty_like(E)
    got = fbg_shape._prefix_product(E, out, np.empty_like(E))
    assert got is out
    scale = max(1.0, float(np.abs(ref).max()))
    assert np.abs(got - ref).max() <= 64 * np.finfo(float).eps * scale * max(n, 1)
    assert np.abs(got - seq).max() <= 8 * np.finfo(float).eps * scale * max(n, 1)
    inplace = E.copy()
    assert np.array_equal(fbg_shape._prefix_product(inplace, inplace, np.empty_like(E)), got)
    strided = np.empty((n, 3, 6))[:, :, ::2]                          # not C-contiguous
    strided[...] = E
    assert np.abs(fbg_shape._prefix_product(strided, np.empty_like(E), np.empty_like(E)) - ref).max() \
        <= 64 * np.finfo(float).eps * scale * max(n, 1)
    with pytest.raises(ValueError, match="shape"):
        _momentum.prefix_product3(E.reshape(n, 9), np.empty((n + 1, 9)))


def _fbg_samples(seed: int, n: int = 24):
    """(wavelengths, tendon torques) of shapes from almost straight (the θ⁴ series) through the
    θ⁶ series to the closed forms (κ up to ≈ 30 1/m), twisted and not, with one dead grating."""
    from gatewayd.estimators.fbg_shape import FbgShape
    rng = np.random.default_rng(seed)
    sh = FbgShape()
    out = []
    for k in range(n):
        scale = (0.01, 0.5, 3.0, 30.0)[k % 4]
        kap = np.outer(np.linspace(1.0, 0.1, sh.n_sites), rng.normal(0, scale, 2))
        lam = sh.wavelengths_from_curvature(kap, 1e-5)
        if k % 7 == 3:
            lam = lam.copy()
            lam[5] = np.nan                                        # a site drops out: a sub-layout
        out.append((lam, rng.uniform(0.0, 0.04, 4)))
    return out


@needs_kernels
def test_shape_integrate_equals_the_numpy_integration():
    """FbgShape.integrate on shape_integrate against its numpy path, with and without twist:
    frames, centre line, steps and exp maps equal to round-off, in every exp-map regime."""
    from gatewayd.estimators.fbg_shape import FbgShape
    rng = np.random.default_rng(11)
    a, b = FbgShape(), FbgShape()
    assert a.compiled
    b.compiled = False
    for scale in (1e-6, 0.3, 3.0, 20.0, 80.0):                      # θ² below 0.01, 0.09, above
        for k in range(6):
            kap = rng.normal(0, scale, (a.n_sites, 2))
            a.kappa_sites[:] = kap
            b.kappa_sites[:] = kap
            psi = rng.normal(0, 0.2, a.M) if k % 2 else None
            a.integrate(None, psi)
            b.integrate(None, psi)
            for x, y in ((a.R, b.R), (a.r, b.r), (a._dr, b._dr), (a._E, b._E), (a._w, b._w)):
                assert np.abs(x - y).max() <= 32 * np.finfo(float).eps * max(1.0, float(np.abs(y).max()))
            assert np.allclose(np.einsum("jab,jcb->jac", a.R, a.R), np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="kappa_mid"):
        _momentum.shape_integrate(np.zeros((a.M, 3)), a.h, a._w, a._E.reshape(-1, 9),
                                  a._Pa.reshape(-1, 9), a._dr, a.r)


@needs_kernels
@pytest.mark.parametrize("model", ["fbg_rigid", "fbg_cosserat"])
def test_fbg_estimators_equal_their_numpy_paths(model):
    """Both FBG force estimators with the compiled geometry (rigid_chain, shape_integrate)
    against the same estimators on numpy, step by step: force, covariance, tip and shape agree
    to round-off (1e-12 of their scale)."""
    from gatewayd.estimators.fbg_force import CosseratForceEstimator, RigidLinkForceEstimator
    cls = RigidLinkForceEstimator if model == "fbg_rigid" else CosseratForceEstimator
    a, b = cls.default(), cls.default()
    assert a.shape.compiled and (model == "fbg_cosserat" or a.compiled)
    b.shape.compiled = False
    if model == "fbg_rigid":
        b.compiled = False
    for k, (lam, tau) in enumerate(_fbg_samples(5)):
        oa = a.step(k * 5e-3, {"gratings": {"wavelength": lam}, "joints": {"tau": tau}}, True)
        ob = b.step(k * 5e-3, {"gratings": {"wavelength": lam}, "joints": {"tau": tau}}, True)
        assert oa.wrench.valid == ob.wrench.valid
        for x, y in ((oa.wrench.force, ob.wrench.force), (oa.wrench.cov, ob.wrench.cov),
                     (a.tip_position, b.tip_position)):
            assert np.abs(x - y).max() <= 1e-12 * max(1e-300, float(np.abs(y).max())), (k, x, y)
    if model == "fbg_rigid":
        assert np.abs(a.p - b.p).max() <= 1e-15 and np.abs(a.Rmid - b.Rmid).max() <= 1e-14
        with pytest.raises(TypeError, match="11 arguments"):
            _momentum.rigid_chain(a.theta)


@needs_kernels
@pytest.mark.parametrize("params", [{}, {"ctrl_direction": [0, 0, -1]},
                                    {"ctrl_direction": [0, 0, -1], "publish": "ctrl"},
                                    {"covariance": "dyn", "ctrl_frame": "base", "ctrl_direction": [1, 0, 0]}],
                         ids=["motion", "ctrl", "publish_ctrl", "dyn_base"])
def test_quasi_static_terms_equal_the_numpy_path(params):
    """QuasiStaticEstimator with quasi_static_terms against the same estimator on numpy
    (dposv, batched products), step by step over poses at rest and moving, pressures that make
    δ_fric negative before the clamp, a pose where Γ is singular (eq. 4's ε keeps it solvable)
    and NaN input: force, both Σ_F, Γ_r⁺, τ̂_ext, the three P_C and the decision agree."""
    from gatewayd.estimators.quasi_static import QuasiStaticEstimator
    a, b = QuasiStaticEstimator.default(**params), QuasiStaticEstimator.default(**params)
    assert a.compiled
    b.compiled = False
    rng = np.random.default_rng(21)
    n = a.n_chambers
    for k in range(300):
        q = rng.uniform(-0.8, 0.8, 7) if k % 50 != 7 else np.zeros(7)
        dq = rng.normal(0.0, 0.05 if (k // 40) % 2 else 1e-4, 7)
        p = rng.uniform(-50e3, 400e3, n)
        if k == 123:
            p[0] = np.nan                                        # NaN pressure: held, invalid
        inputs = {"joints": {"q": q, "dq": dq}, "pressures": {"p": p}}
        oa, ob = a.step(k * 5e-3, inputs, True), b.step(k * 5e-3, inputs, True)
        assert oa.wrench.valid == ob.wrench.valid and a.mode == b.mode
        for x, y in ((oa.wrench.force, ob.wrench.force), (oa.wrench.cov, ob.wrench.cov),
                     (a.Sigma_F, b.Sigma_F), (a.Gamma_pinv, b.Gamma_pinv), (a.tau_ext, b.tau_ext),
                     (a.S, b.S), (a._tc, b._tc)):
            assert np.allclose(x, y, rtol=1e-10, atol=1e-13 * max(1.0, float(np.abs(np.nan_to_num(y)).max())),
                               equal_nan=True), (k, x, y)
        for key in ("stat", "dyn", "ctrl"):
            pa, pb = oa.extra["p_c"][key], ob.extra["p_c"][key]
            assert (pa is None and pb is None) or pa == pytest.approx(pb, rel=1e-9, abs=1e-12), (k, key)
        assert oa.contact.contact == ob.contact.contact and oa.contact.valid == ob.contact.valid
        assert oa.contact.p_contact == pytest.approx(ob.contact.p_contact, abs=1e-12)
    assert a.n_invalid == b.n_invalid >= 1
    with pytest.raises(TypeError, match="13 arguments"):
        _momentum.quasi_static_terms(a.p_ext)
    with pytest.raises(ValueError, match="stacked"):
        _momentum.quasi_static_terms(np.zeros((14, 3)), a.p_ext, np.zeros(7), np.zeros((6, 7)), a._dm_k,
                                     1e-4, 0.0, a._tc, a.tau_ext, a.Gamma_pinv, a.force, a.S, a._Sigma_F_rows)


@needs_kernels
def test_pinned_arguments_are_read_as_the_arrays_themselves():
    """_momentum.pin: a kernel reads a Pinned as its array (same results as the plain array),
    writes through it, refuses a read-only one where it writes, and keeps the array alive."""
    import gc as _gc
    rng = np.random.default_rng(3)
    dq, beta, qm, qs = rng.normal(size=7) * 0.02, np.full(7, 0.01), rng.uniform(size=7), rng.uniform(size=7)
    out_plain, out_pinned = np.zeros(7), np.zeros(7)
    _momentum.speed_variance(dq, beta, qm, qs, out_plain)
    p_out = _momentum.pin(out_pinned)
    _momentum.speed_variance(*(_momentum.pin(a) for a in (dq, beta, qm, qs)), p_out)
    assert np.array_equal(out_plain, out_pinned) and p_out.array is out_pinned
    ro = np.zeros(7)
    ro.setflags(write=False)
    with pytest.raises(ValueError, match="out must be a writable float64 array"):
        _momentum.speed_variance(dq, beta, qm, qs, _momentum.pin(ro))
    with pytest.raises(ValueError, match="beta must have shape"):
        _momentum.speed_variance(dq, _momentum.pin(np.zeros(6)), qm, qs, out_plain)
    JT = rng.normal(size=(6, 7))[:3].T                       # a strided view, pinned
    dst = np.zeros((7, 3))
    _momentum.copy_pairs(_momentum.pin(dst), _momentum.pin(JT))
    assert np.array_equal(dst, JT)
    held = _momentum.pin(np.arange(7.0))                     # the pin holds the only reference
    _gc.collect()
    assert np.array_equal(held.array, np.arange(7.0))
    ws = np.zeros(7)
    pinned_ws = _momentum.pin(ws)
    with pytest.raises(ValueError, match="cannot resize"):
        ws.resize(3)                                         # a pinned workspace cannot move
    assert pinned_ws.array is ws
