"""Automatic noise calibration of the momentum estimators from free-motion data (Wahrburg et al. III-B).

Input: a recording without contact (f = 0) at a (nearly) uniform sample period T₀, arrays
``t`` (K,), ``q``, ``dq``, ``tau`` (K, N) in the model's joint order (τ = gear·k_t·I, N·m), the
nominal ``pin.Model`` and the friction model (eq. 15). Everything here is a pure function of
those arrays; ``calibrate`` chains them and returns a ``NoiseCalibration`` whose
``to_config()`` is a params fragment for ``KalmanParams`` / ``MomentumObserverParams``.

What is computed, and how:

* **Q_q̇** (eq. 13 context). The paper moves each joint at constant speed and takes the variance
  of q̇ − mean(q̇). ``qdot_noise_variance(method="constant_speed")`` does that on every stretch
  where the smoothed acceleration stays below ``accel_tol`` for at least ``min_duration_s``
  (each stretch's own mean removed, variances pooled). The default ``method="highpass"``
  works on any smooth motion: the residual q̇ − S(q̇) of a zero-phase Savitzky–Golay smoother S
  (window ``window_s``, polynomial order ``polyorder``) is white noise scaled by (1 − h₀), h₀
  the smoother's centre tap (for a least-squares smoother Σh² = h₀), so var(residual)/(1 − h₀)
  estimates the sample variance of the q̇ noise. An optional boolean ``mask`` restricts either
  method to chosen samples.
* **Friction-model error** (eq. 14): τ̃_fric = τ − (M q̈ + C q̇ + g), with q̇ and q̈ from the same
  zero-phase Savitzky–Golay filter (``pin.rnea`` evaluates M q̈ + C q̇ + g), minus τ̂_fric from
  eq. (15) evaluated at the *measured* q̇, as the estimator does online (so sign flips of the
  Coulomb term at standstill count as the error they are online). The differentiation noise
  that q̈ carries into τ̃_fric (white q̇ noise of variance Q_q̇ through the Savitzky–Golay
  derivative taps h′: Σ_j M_ij² Q_q̇,j Σh′²) is not part of the online error; its mean is
  subtracted from the variances below.
* **σ²_standstill, σ²_moving, β** (eq. 16): per joint, the error's mean square (about zero,
  since the filter assumes a zero-mean error; the means are reported) below and above β. When
  β is not given it is the maximum-likelihood change point of a two-level variance model
  over |q̇| (the step of the paper's Fig. 3): the split of the samples, sorted by speed, that
  maximises the Gaussian likelihood of the two variances; if the split explains too little
  (log-likelihood gain < ``min_gain``) the joint gets β = 0 and one variance.
* **Correlation times** (``correlation_time``): the friction-model error is far from white at
  standstill (a stuck joint's friction holds its value), so per joint and class the integrated
  correlation time τ = T₀·Σ_k ρ_k is estimated by batch means — blocks of ``corr_block_s``
  consecutive samples of one class, τ = L·T₀·mean(block mean²)/σ² (L samples a block), clipped
  to [T₀, L·T₀]; it measures correlations up to the block length, the time scale a wrench
  filter averages over. The estimators then use σ²·τ as the error's PSD. ``to_config`` writes
  the standstill times (``Q_p_correlation_standstill_s``); the moving ones are reported, and
  written only with ``to_config(moving_correlation=True)``.
* **Friction refit** (optional): per joint, ``scipy.optimize.least_squares`` (soft-L1 loss) of
  eq. (15)'s four coefficients to τ̃_fric on samples with |q̇| ≥ ``refit_min_speed``; the error
  statistics are then computed with the refitted model.

The variances are per-sample variances at T₀ = median(diff(t)), which ``to_config`` records as
``noise_sample_period_s``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import pinocchio as pin

from .friction import FrictionModel, FrictionParams, friction_torque

# scipy.signal and scipy.optimize are imported in the functions that use them: the daemon loads
# this module (dynamics → identification → sample_period) but never calibrates, and the two cost
# 2 s of every `gatewayd run` start on a slow 2-core machine (python -X importtime: 1.4 + 0.6 s).


def sample_period(t: np.ndarray, max_jitter: float = 0.25) -> float:
    """Median sample period; raises if the sampling is far from uniform."""
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.size < 3:
        raise ValueError("t must be a 1-D array of at least 3 samples")
    dt = np.diff(t)
    T0 = float(np.median(dt))
    if not T0 > 0 or np.max(np.abs(dt - T0)) > max_jitter * T0:
        raise ValueError("sampling is not uniform enough (resample the recording first)")
    return T0


def _window(window_s: float, T0: float, polyorder: int) -> int:
    w = int(round(window_s / T0)) | 1          # odd
    return max(w, polyorder + 2 + (polyorder % 2 == 0))


def smooth_derivatives(t: np.ndarray, dq: np.ndarray, *, window_s: float = 0.05,
                       polyorder: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Zero-phase Savitzky–Golay smoothed q̇ and q̈ (the symmetric window is lag-free)."""
    from scipy.signal import savgol_filter
    T0 = sample_period(t)
    w = _window(window_s, T0, polyorder)
    dq_f = savgol_filter(dq, w, polyorder, axis=0, mode="interp")
    ddq = savgol_filter(dq, w, polyorder, deriv=1, delta=T0, axis=0, mode="interp")
    return dq_f, ddq


def qdot_noise_variance(
    t: np.ndarray,
    dq: np.ndarray,
    *,
    method: str = "highpass",
    window_s: float = 0.05,
    polyorder: int = 3,
    accel_tol: float = 0.05,
    min_duration_s: float = 0.5,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Per-joint sample variance of the q̇ noise, (rad/s)² (see module docstring)."""
    from scipy.signal import savgol_coeffs, savgol_filter
    dq = np.asarray(dq, dtype=np.float64)
    T0 = sample_period(t)
    w = _window(window_s, T0, polyorder)
    N = dq.shape[1]
    m = np.ones(dq.shape, dtype=bool) if mask is None else np.broadcast_to(mask, dq.shape)
    half = w // 2
    m = m.copy()
    m[:half] = m[-half:] = False                # savgol edges are not a symmetric smoother
    if method == "highpass":
        resid = dq - savgol_filter(dq, w, polyorder, axis=0, mode="interp")
        h0 = float(savgol_coeffs(w, polyorder)[half])
        return np.array([np.mean(resid[m[:, i], i] ** 2) for i in range(N)]) / (1.0 - h0)
    if method == "constant_speed":
        ddq = savgol_filter(dq, w, polyorder, deriv=1, delta=T0, axis=0, mode="interp")
        min_len = max(int(min_duration_s / T0), 10)
        out = np.full(N, np.nan)
        for i in range(N):
            ok = m[:, i] & (np.abs(ddq[:, i]) < accel_tol)
            ss, dof = 0.0, 0
            for a, b in _runs(ok):
                if b - a >= min_len:
                    seg = dq[a:b, i]
                    ss += float(np.sum((seg - seg.mean()) ** 2))
                    dof += b - a - 1
            if dof:
                out[i] = ss / dof
        if np.any(np.isnan(out)):
            raise ValueError("no constant-speed stretch long enough for some joints "
                             f"({np.flatnonzero(np.isnan(out)).tolist()}); use method='highpass'")
        return out
    raise ValueError(f"unknown method {method!r} (highpass, constant_speed)")


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of the True runs of a 1-D boolean array."""
    d = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def measured_friction(model: pin.Model, q: np.ndarray, dq_f: np.ndarray, ddq: np.ndarray,
                      tau: np.ndarray, ddq_var: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """τ̃_fric = τ_joint − M q̈ − C q̇ − g, eq. (14), sample by sample (via ``pin.rnea``).

    Also returns the variance that white noise of per-joint variance ``ddq_var`` in q̈ adds to
    each τ̃_fric,i, Σ_j M_ij² var(q̈_j) (zeros when ``ddq_var`` is None).
    """
    data = model.createData()
    tau = np.asarray(tau, dtype=np.float64)
    out = np.empty_like(tau)
    noise = np.zeros_like(tau)
    for k in range(out.shape[0]):
        out[k] = tau[k] - pin.rnea(model, data, q[k], dq_f[k], ddq[k])              # (14)
        if ddq_var is not None:
            M = pin.crba(model, data, q[k])
            noise[k] = (M * M) @ ddq_var
    return out, noise


def two_level_variance(speed: np.ndarray, err: np.ndarray, *, beta: float | None = None,
                       noise: np.ndarray | None = None, min_fraction: float = 0.02,
                       min_samples: int = 20, min_gain: float = 10.0) -> tuple[float, float, float]:
    """(β, σ²_standstill, σ²_moving) for one joint, eq. (16); ML change point when β is None.

    ``noise``: per-sample variance known to be in ``err`` but not in the online error (the
    q̈-differentiation noise); its class means are subtracted from the two mean squares.
    """
    speed = np.abs(np.asarray(speed, dtype=np.float64))
    e2 = np.asarray(err, dtype=np.float64) ** 2
    n = speed.size
    if beta is None:
        beta, _, _ = _change_point(speed, e2, min_fraction, min_samples, min_gain)
    still = speed < beta
    nz = np.zeros(n) if noise is None else np.asarray(noise, dtype=np.float64)
    total = float(e2.mean() - nz.mean())
    v_st = float(e2[still].mean() - nz[still].mean()) if still.any() else total
    v_mv = float(e2[~still].mean() - nz[~still].mean()) if (~still).any() else total
    floor = 1e-6 * max(float(e2.mean()), 1e-12)
    return float(beta), max(v_st, floor), max(v_mv, floor)


def _change_point(speed: np.ndarray, e2: np.ndarray, min_fraction: float, min_samples: int,
                  min_gain: float) -> tuple[float, float, float]:
    """ML split of a two-level variance model over speed: (β, v_below, v_above); β = 0 if none."""
    n = speed.size
    order = np.argsort(speed, kind="stable")
    s, e2s = speed[order], e2[order]
    k_min = max(min_samples, int(min_fraction * n))
    if n < 2 * k_min:
        v = float(e2.mean())
        return 0.0, v, v
    cum = np.cumsum(e2s)
    k = np.arange(k_min, n - k_min + 1)
    v1 = cum[k - 1] / k
    v2 = (cum[-1] - cum[k - 1]) / (n - k)
    tiny = np.finfo(float).tiny
    nll = k * np.log(np.maximum(v1, tiny)) + (n - k) * np.log(np.maximum(v2, tiny))
    # only splits between distinct speeds are meaningful
    nll[s[k - 1] == s[k]] = np.inf
    j = int(np.argmin(nll))
    nll0 = n * np.log(max(float(cum[-1]) / n, tiny))
    if not np.isfinite(nll[j]) or 0.5 * (nll0 - nll[j]) < min_gain:
        v = float(cum[-1] / n)
        return 0.0, v, v
    kk = int(k[j])
    return float(0.5 * (s[kk - 1] + s[kk])), float(v1[j]), float(v2[j])


def correlation_time(err: np.ndarray, mask: np.ndarray, T0: float, variance: float, *,
                     block_s: float = 0.1, min_blocks: int = 4) -> tuple[float, int]:
    """(τ, blocks): integrated correlation time (s) of the zero-mean error ``err`` on the samples
    where ``mask`` holds, by batch means over blocks of ``block_s`` inside each run of ``mask``
    (see the module docstring); τ = T₀ (white) with fewer than ``min_blocks`` blocks."""
    err = np.asarray(err, dtype=np.float64)
    L = max(int(round(block_s / T0)), 1)
    sq, nb = 0.0, 0
    for a, b in _runs(np.asarray(mask, bool)):
        k = (b - a) // L
        if k:
            m = err[a:a + k * L].reshape(k, L).mean(axis=1)
            sq += float(np.sum(m * m))
            nb += k
    if nb < min_blocks or not variance > 0.0 or L == 1:
        return float(T0), nb
    tau = L * T0 * (sq / nb) / variance
    return float(min(max(tau, T0), L * T0)), nb


def refit_friction(dq: np.ndarray, tau_fric: np.ndarray, friction: FrictionModel, *,
                   min_speed: float = 0.005, f_scale: float | None = None) -> FrictionModel:
    """Least-squares refit of eq. (15) per joint to measured friction τ̃_fric (|q̇| ≥ min_speed)."""
    from scipy.optimize import least_squares
    dq = np.asarray(dq, dtype=np.float64)
    N = dq.shape[1]
    coeffs = np.column_stack([friction.c_C, friction.c_S, friction.v_S, friction.c_V])
    lower = np.array([0.0, 0.0, 1e-4, 0.0])
    for i in range(N):
        sel = np.abs(dq[:, i]) >= min_speed
        if sel.sum() < 20:
            continue
        v, y = dq[sel, i], tau_fric[sel, i]

        def resid(x, v=v, y=y):
            return friction_torque(v, x[0], x[1], x[2], x[3]) - y                   # (15)

        x0 = np.maximum(coeffs[i], lower + 1e-6)
        scale = f_scale if f_scale is not None else max(float(np.std(y)) * 0.1, 1e-3)
        sol = least_squares(resid, x0, bounds=(lower, np.inf), loss="soft_l1", f_scale=scale)
        coeffs[i] = sol.x
    return FrictionModel(coeffs[:, 0], coeffs[:, 1], coeffs[:, 2], coeffs[:, 3], n=N)


def _ms(a: np.ndarray, i: int) -> str:
    return f"{a[i] * 1e3:.1f}" if a.size else "—"


@dataclass
class NoiseCalibration:
    """Calibrated noise parameters (per joint) and the friction model they refer to."""

    Q_qdot: np.ndarray                 # (rad/s)², q̇ noise sample variance
    Q_p_standstill: np.ndarray         # (N·m)², friction-model error mean square, |q̇| < β
    Q_p_moving: np.ndarray             # (N·m)², friction-model error mean square, |q̇| ≥ β
    beta: np.ndarray                   # rad/s
    sample_period_s: float             # T₀ of the variances
    friction: FrictionModel            # model used for τ̂_fric (refitted if friction_refit)
    friction_refit: bool = False
    mean_standstill: np.ndarray = field(default_factory=lambda: np.zeros(0))   # N·m
    mean_moving: np.ndarray = field(default_factory=lambda: np.zeros(0))       # N·m
    n_standstill: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    n_moving: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    joint_names: tuple[str, ...] = ()
    corr_standstill: np.ndarray = field(default_factory=lambda: np.zeros(0))   # s, τ below β
    corr_moving: np.ndarray = field(default_factory=lambda: np.zeros(0))       # s, τ above β

    def to_config(self, moving_correlation: bool = False) -> dict[str, Any]:
        """A params fragment for the momentum estimators (plain lists and floats)."""
        out = {
            "friction": self.friction.to_params().model_dump(),
            "Q_qdot": [float(v) for v in self.Q_qdot],
            "Q_p_standstill": [float(v) for v in self.Q_p_standstill],
            "Q_p_moving": [float(v) for v in self.Q_p_moving],
            "beta": [float(v) for v in self.beta],
            "noise_sample_period_s": float(self.sample_period_s),
        }
        if self.corr_standstill.size:
            out["Q_p_correlation_standstill_s"] = [float(v) for v in self.corr_standstill]
        if moving_correlation and self.corr_moving.size:
            out["Q_p_correlation_moving_s"] = [float(v) for v in self.corr_moving]
        return out

    def report(self) -> str:
        N = len(self.Q_qdot)
        names = self.joint_names or tuple(f"j{i + 1}" for i in range(N))
        lines = [
            f"noise calibration, T0 = {self.sample_period_s * 1e3:.3f} ms"
            + (", friction refitted" if self.friction_refit else ""),
            f"{'joint':>10} {'σ_q̇ rad/s':>11} {'σ_still N·m':>12} {'σ_move N·m':>11} "
            f"{'β rad/s':>9} {'n_still':>8} {'n_move':>8} {'mean_still':>11} {'mean_move':>10}"
            f" {'τ_still ms':>10} {'τ_move ms':>9}",
        ]
        for i in range(N):
            ms = self.mean_standstill[i] if self.mean_standstill.size else float("nan")
            mm = self.mean_moving[i] if self.mean_moving.size else float("nan")
            ns = int(self.n_standstill[i]) if self.n_standstill.size else -1
            nm = int(self.n_moving[i]) if self.n_moving.size else -1
            lines.append(
                f"{names[i]:>10} {np.sqrt(self.Q_qdot[i]):11.3e} {np.sqrt(self.Q_p_standstill[i]):12.4f} "
                f"{np.sqrt(self.Q_p_moving[i]):11.4f} {self.beta[i]:9.4f} {ns:8d} {nm:8d} "
                f"{ms:11.4f} {mm:10.4f} {_ms(self.corr_standstill, i):>10} {_ms(self.corr_moving, i):>9}")
        f = self.friction
        lines.append("friction (eq. 15): " + ", ".join(
            f"{k} = [{', '.join(f'{v:.4g}' for v in getattr(f, k))}]" for k in ("c_C", "c_S", "v_S", "c_V")))
        return "\n".join(lines)


def calibrate(
    t: np.ndarray,
    q: np.ndarray,
    dq: np.ndarray,
    tau: np.ndarray,
    model: pin.Model,
    friction: FrictionModel | FrictionParams | None = None,
    *,
    beta: float | Sequence[float] | None = None,
    refit: bool = False,
    refit_min_speed: float | None = None,
    window_s: float = 0.1,
    polyorder: int = 3,
    qdot_method: str = "highpass",
    qdot_mask: np.ndarray | None = None,
    joint_names: Sequence[str] = (),
    corr_block_s: float = 0.1,
) -> NoiseCalibration:
    """Q_q̇, σ²_standstill, σ²_moving, β (and optionally the friction model) from free motion."""
    from scipy.signal import savgol_coeffs
    t = np.asarray(t, dtype=np.float64)
    q, dq, tau = (np.asarray(a, dtype=np.float64) for a in (q, dq, tau))
    K, N = dq.shape
    if q.shape != (K, N) or tau.shape != (K, N) or t.shape != (K,) or N != model.nv:
        raise ValueError("t (K,), q, dq, tau (K, N) with N = model.nv expected")
    if isinstance(friction, FrictionParams) or friction is None:
        friction = FrictionModel.from_params(friction, N)
    T0 = sample_period(t)
    Q_qdot = qdot_noise_variance(t, dq, method=qdot_method, window_s=window_s,
                                 polyorder=polyorder, mask=qdot_mask)
    dq_f, ddq = smooth_derivatives(t, dq, window_s=window_s, polyorder=polyorder)
    w = _window(window_s, T0, polyorder)
    g = float(np.sum(savgol_coeffs(w, polyorder, deriv=1, delta=T0, use="dot") ** 2))
    tau_tilde, ddq_noise = measured_friction(model, q, dq_f, ddq, tau, Q_qdot * g)    # (14)
    half = w // 2
    keep = slice(half, K - half)                 # drop the filter's edge samples
    if refit:
        min_speed = refit_min_speed if refit_min_speed is not None else 5.0 * float(np.sqrt(Q_qdot.max()))
        friction = refit_friction(dq[keep], tau_tilde[keep], friction, min_speed=min_speed)
    err = tau_tilde[keep] - friction(dq[keep])                                        # τ̃ − τ̂
    speed = np.abs(dq[keep])
    betas = [None] * N if beta is None else list(np.broadcast_to(np.asarray(beta, float), (N,)))
    out_beta, v_st, v_mv = np.zeros(N), np.zeros(N), np.zeros(N)
    m_st, m_mv = np.zeros(N), np.zeros(N)
    n_st, n_mv = np.zeros(N, int), np.zeros(N, int)
    tau_st, tau_mv = np.zeros(N), np.zeros(N)
    for i in range(N):
        out_beta[i], v_st[i], v_mv[i] = two_level_variance(speed[:, i], err[:, i], beta=betas[i],
                                                           noise=ddq_noise[keep, i])
        still = speed[:, i] < out_beta[i]
        n_st[i], n_mv[i] = int(still.sum()), int((~still).sum())
        m_st[i] = err[still, i].mean() if n_st[i] else 0.0
        m_mv[i] = err[~still, i].mean() if n_mv[i] else 0.0
        tau_st[i], _ = correlation_time(err[:, i], still, T0, v_st[i], block_s=corr_block_s)
        tau_mv[i], _ = correlation_time(err[:, i], ~still, T0, v_mv[i], block_s=corr_block_s)
    return NoiseCalibration(Q_qdot, v_st, v_mv, out_beta, T0, friction, refit, m_st, m_mv,
                            n_st, n_mv, tuple(joint_names), tau_st, tau_mv)
