"""Dynamic model identification from free-motion data: the rigid-body parameters with pinocchio's
joint-torque regressor, kept physically consistent, and the friction model (Wahrburg et al. eq. 15).

The momentum estimators are only as good as M, C, g and τ̂_fric: a link inertia that is 15 % off
shows up as a pose-dependent gravity bias of several N·m, which the noise model (eq. 16) would
treat as zero-mean noise. This module fits the model to the same free-motion log the noise
calibration uses (f = 0), so that the error left for eq. (16) is what it is meant to be.

Model, per sample (free motion, eq. 1 with f = 0 and eq. 15):

    τ = Y(q, q̇, q̈) π + diag(q̈) a + Φ(q̇) φ                                        (1), (15)

* π ∈ R^{10n}: per link the dynamic parameters [m, m c_x, m c_y, m c_z, I_xx, I_xy, I_yy, I_xz,
  I_yz, I_zz] in its joint frame (inertia about the frame origin; pinocchio's
  ``Inertia.toDynamicParameters`` order); Y = ``pin.computeJointTorqueRegressor``.
* a ∈ R^n: the armature (reflected rotor inertia, added to M's diagonal).
* φ = (c_C, c_S, c_V) per joint: eq. (15) is linear in them at fixed Stribeck velocities v_S,
  Φ_i = [sgn q̇_i, exp(−(q̇_i/v_S,i)²) sgn q̇_i, q̇_i]; v_S keeps its configured value.

Only **base parameters** — linear combinations of π — are identifiable from joint torques (a
7-DOF serial arm has far fewer than its 70 inertial parameters); ``rank`` reports how many
directions the data determine (numerical rank of the weighted regressor). The estimate is the
maximum a posteriori one with the configured (URDF) model as a Gaussian prior of relative
standard deviation ``prior_rel``: the data fix the identifiable combinations, the prior the
rest, so the unidentifiable parameters stay at their URDF values instead of wandering.

**Physical consistency**: each link is parametrized by its log-Cholesky parameters θ (Rucker &
Wensing, "Smooth parameterization of rigid-body inertia", 2022; ``pin.LogCholeskyParameters``),
π(θ) from the pseudo-inertia J = U Uᵀ with U upper triangular and a positive diagonal. Every θ
gives a positive definite J — positive mass, positive principal moments that satisfy the
triangle inequalities — so no estimate can be non-physical. a ≥ 0 and φ ≥ 0 are bounds.

Data: q̇ and q̈ from the zero-phase Savitzky–Golay filter of ``calibration.smooth_derivatives``.
A row (one joint, one sample) is used where that joint moves, |q̇_i| ≥ ``min_speed``: at
standstill the friction is stiction and takes any value up to break-away, which eq. (15) does not
model. Samples are decimated (``decimate``) so that neighbouring rows are not the same
information. Rows are weighted by 1/σ_i, σ_i the per-joint RMS residual of a first pass
(two passes), which makes the prior weight a statement about the data's real noise level.

Numerics: the weighted rows are reduced by a running QR to the p×p triangle R and z = Qᵀb
(p = 10n + n + 3n), so the nonlinear least squares (``scipy.optimize.least_squares``, analytic
Jacobian through ``LogCholeskyParameters.calculateJacobian``) works on p + p residuals, not on
the hundred thousand rows.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import pinocchio as pin

from .calibration import sample_period, smooth_derivatives
from .friction import FrictionModel, FrictionParams

N_PI = 10          # dynamic parameters per link


def log_cholesky(inertia: pin.Inertia) -> np.ndarray:
    """θ (10,) with ``pin.LogCholeskyParameters(θ)`` = ``inertia`` (J = U Uᵀ, U upper triangular)."""
    J = inertia.toPseudoInertia().toMatrix()
    P = np.eye(4)[::-1]
    try:
        U = P @ np.linalg.cholesky(P @ J @ P) @ P   # upper triangular, U Uᵀ = J
    except np.linalg.LinAlgError:
        raise ValueError(consistency_problem(inertia.toDynamicParameters()) or "not a physical rigid body") from None
    ea = U[3, 3]
    return np.array([np.log(ea), *np.log(np.diag(U)[:3] / ea), U[0, 1] / ea, U[1, 2] / ea, U[0, 2] / ea,
                     U[0, 3] / ea, U[1, 3] / ea, U[2, 3] / ea])


def consistency_problem(pi: Sequence[float]) -> str | None:
    """Why 10 dynamic parameters are not a physical rigid body (None if they are): the
    pseudo-inertia must be positive definite (Wensing et al. 2017)."""
    pi = np.asarray(pi, dtype=np.float64)
    if pi.shape != (N_PI,) or not np.all(np.isfinite(pi)):
        return f"expected {N_PI} finite numbers [m, mc_x, mc_y, mc_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz]"
    if not pi[0] > 0.0:
        return f"mass {pi[0]:g} kg is not positive"
    J = pin.PseudoInertia.FromDynamicParameters(pi).toMatrix()
    lam = np.linalg.eigvalsh(J)
    if lam[0] <= 1e-12 * max(lam[-1], 1e-300):
        return ("not a physical rigid body: the pseudo-inertia is not positive definite "
                "(principal moments violate the triangle inequality, or the centre of mass is outside the inertia)")
    return None


def with_inertial(model: pin.Model, inertial: Mapping[str, Sequence[float]] | None,
                  armature: np.ndarray | None = None) -> pin.Model:
    """A copy of ``model`` with the links of the named joints replaced by the dynamic parameters
    (``MomentumParams.inertial``) and, if given, the armature."""
    out = copy.deepcopy(model)
    for name, pi in (inertial or {}).items():
        if not out.existJointName(name):
            joints = ", ".join(out.names[i] for i in range(1, out.njoints))
            raise ValueError(f"inertial: no joint {name!r} in the robot model (joints: {joints})")
        why = consistency_problem(pi)
        if why:
            raise ValueError(f"inertial.{name}: {why}")
        out.inertias[out.getJointId(name)] = pin.Inertia.FromDynamicParameters(np.asarray(pi, np.float64))
    if armature is not None:
        out.armature = np.asarray(armature, np.float64).copy()
    return out


def _friction_features(v: np.ndarray, v_S: np.ndarray) -> np.ndarray:
    """Φ (..., n, 3): eq. (15)'s regressors [sgn q̇, exp(−(q̇/v_S)²) sgn q̇, q̇] per joint."""
    s = np.sign(v)
    return np.stack([s, np.exp(-np.square(v / v_S)) * s, v], axis=-1)


@dataclass
class ModelIdentification:
    """Identified link parameters (joint frames), armature and eq. (15) friction, with diagnostics."""

    joint_names: tuple[str, ...]            # model joint names, model order
    inertial: np.ndarray                    # (n, 10) dynamic parameters per link
    armature: np.ndarray                    # (n,) kg·m²
    friction: FrictionModel
    nominal_inertial: np.ndarray            # (n, 10) the prior (the configured model)
    rank: int                               # directions the data determine better than the prior (of 11n)
    n_params: int                           # 11n
    condition: float                        # condition number of the identifiable part
    rows: np.ndarray                        # (n,) rows used per joint (moving samples)
    rms_nominal: np.ndarray                 # (n,) N·m, residual RMS of the configured model
    rms_identified: np.ndarray              # (n,) N·m, residual RMS after identification
    mean_nominal: np.ndarray                # (n,) N·m, residual mean (bias) before …
    mean_identified: np.ndarray             # (n,) … and after
    warnings: list[str] = field(default_factory=list)
    fit_inertia: bool = True                # False: friction alone (links and armature as configured)

    def apply(self, model: pin.Model) -> pin.Model:
        """A copy of ``model`` with the identified links and armature."""
        return with_inertial(model, self.inertial_config(), self.armature)

    def inertial_config(self) -> dict[str, list[float]]:
        return {n: [float(v) for v in pi] for n, pi in zip(self.joint_names, self.inertial)}

    def to_config(self) -> dict[str, Any]:
        """Params fragment: ``inertial`` (per joint), ``armature`` and ``friction``."""
        return {"inertial": self.inertial_config(), "armature": [float(v) for v in self.armature],
                "friction": self.friction.to_params().model_dump()}

    def report(self) -> str:
        what = (f"{self.rank} of {self.n_params} inertial/armature directions identifiable (condition "
                f"{self.condition:.3g})" if self.fit_inertia else "links and armature as configured (friction only)")
        lines = [f"model identification: {what}; friction eq. 15 c_C, c_S, c_V at fixed v_S",
                 f"{'joint':>10} {'rows':>7} {'mass kg':>15} {'armature':>17} "
                 f"{'RMS N·m':>15} {'mean N·m':>17}"]
        for i, n in enumerate(self.joint_names):
            m0, m1 = self.nominal_inertial[i, 0], self.inertial[i, 0]
            lines.append(f"{n:>10} {int(self.rows[i]):7d} {m0:6.3f} → {m1:6.3f} {'':>3}{self.armature[i]:8.4f}"
                         f"{'':>6} {self.rms_nominal[i]:6.3f} → {self.rms_identified[i]:6.3f} "
                         f"{self.mean_nominal[i]:+7.3f} → {self.mean_identified[i]:+7.3f}")
        f = self.friction
        lines.append("friction (eq. 15): " + ", ".join(
            f"{k} = [{', '.join(f'{v:.4g}' for v in getattr(f, k))}]" for k in ("c_C", "c_S", "v_S", "c_V")))
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)


Run = Mapping[str, np.ndarray]      # {"t": (K,), "q", "dq", "tau": (K, n)}


def _rows(model: pin.Model, runs: Sequence[Run], window_s: float, polyorder: int, decimate: int,
          min_speed: np.ndarray):
    """Yield per run (A (K', n, p), b (K', n), used (K', n)) on the decimated samples."""
    n = model.nv
    data = model.createData()
    for r in runs:
        t = np.asarray(r["t"], np.float64)
        q, dq, tau = (np.asarray(r[k], np.float64) for k in ("q", "dq", "tau"))
        T0 = sample_period(t)
        dq_f, ddq = smooth_derivatives(t, dq, window_s=window_s, polyorder=polyorder)
        half = max(int(round(window_s / T0)), polyorder + 2)
        idx = np.arange(half, t.size - half, decimate)
        Y = np.empty((idx.size, n, N_PI * n))
        for j, k in enumerate(idx):
            Y[j] = pin.computeJointTorqueRegressor(model, data, q[k], dq_f[k], ddq[k])
        arm = np.zeros((idx.size, n, n))
        arm[:, np.arange(n), np.arange(n)] = ddq[idx]
        yield Y, arm, dq_f[idx], tau[idx], np.abs(dq_f[idx]) >= min_speed


class _Problem:
    """The weighted, QR-reduced least-squares problem and its MAP objective."""

    def __init__(self, model: pin.Model, friction: FrictionModel, blocks: list, sigma: np.ndarray,
                 prior_rel: float):
        n = model.nv
        self.n = n
        self.v_S = np.asarray(friction.v_S, np.float64)
        p = N_PI * n + n + 3 * n
        self.p = p
        R = np.zeros((0, p + 1))
        for Y, arm, v, tau, used in blocks:
            F = np.zeros(Y.shape[:2] + (3 * n,))
            phi = _friction_features(v, self.v_S)                       # (K, n, 3)
            for i in range(n):
                F[:, i, 3 * i:3 * i + 3] = phi[:, i]
            A = np.concatenate([Y, arm, F, tau[..., None]], axis=2) / sigma[None, :, None]
            A = A[used]                                                 # (rows, p + 1)
            R = np.linalg.qr(np.vstack([R, A]), mode="r")
        if R.shape[0] < p + 1:
            R = np.vstack([R, np.zeros((p + 1 - R.shape[0], p + 1))])
        self.R, self.z = R[:p, :p], R[:p, p]
        # the nominal parameters (the prior) and their scales
        self.pi0 = np.concatenate([model.inertias[i].toDynamicParameters() for i in range(1, n + 1)])
        self.theta0 = np.concatenate([log_cholesky(model.inertias[i]) for i in range(1, n + 1)])
        self.a0 = np.asarray(model.armature, np.float64).copy()
        self.phi0 = np.column_stack([friction.c_C, friction.c_S, friction.c_V]).ravel()
        # prior scales in log-Cholesky coordinates θ = (α, d₁, d₂, d₃, s₁₂, s₂₃, s₁₃, t₁, t₂, t₃):
        # m = e^{2α} and e^{dᵢ} are factors (log scale, relative), s the Cholesky factor's
        # off-diagonal (scale: its neighbours' diagonal), t the centre of mass (scale: the link's
        # size) — a body cannot drift to a degenerate (flat) inertia, which is −∞ in dᵢ
        s = []
        for i in range(n):
            th = self.theta0[N_PI * i:N_PI * (i + 1)]
            e = np.exp(th[1:4])
            ell = float(np.sqrt(np.sum(e * e)) + np.linalg.norm(th[7:10]))
            s += [0.5, 1.0, 1.0, 1.0, np.sqrt(e[0] * e[1]), np.sqrt(e[1] * e[2]), np.sqrt(e[0] * e[2]),
                  ell, ell, ell]
        self.s_theta = prior_rel * np.array(s)
        self.s_pi = np.concatenate([np.full(N_PI, 1.0) for _ in range(n)])   # (rank scaling below)
        for i in range(1, n + 1):
            I = model.inertias[i]
            m = float(I.mass)
            ell = float(np.sqrt(np.trace(I.inertia) / max(m, 1e-9)) + np.linalg.norm(I.lever))
            self.s_pi[N_PI * (i - 1):N_PI * i] = prior_rel * np.array([m] + [m * ell] * 3 + [m * ell * ell] * 6)
        self.s_a = prior_rel * np.maximum(self.a0, 1e-3 + 0.1 * self.a0.max(initial=0.0))
        self.s_phi = prior_rel * np.maximum(self.phi0, 0.05 * np.abs(self.phi0).max(initial=1.0))

    def split(self, x: np.ndarray):
        k = N_PI * self.n
        return x[:k], x[k:k + self.n], x[k + self.n:]

    def pi(self, theta: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        pis, jacs = [], []
        for i in range(self.n):
            lc = pin.LogCholeskyParameters(theta[N_PI * i:N_PI * (i + 1)])
            pis.append(lc.toDynamicParameters())
            jacs.append(lc.calculateJacobian())
        return np.concatenate(pis), jacs

    def residual(self, x: np.ndarray) -> np.ndarray:
        theta, a, phi = self.split(x)
        pi, _ = self.pi(theta)
        lin = np.concatenate([pi, a, phi])
        return np.concatenate([self.R @ lin - self.z, (theta - self.theta0) / self.s_theta,
                               (a - self.a0) / self.s_a, (phi - self.phi0) / self.s_phi])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        theta, _, _ = self.split(x)
        _, jacs = self.pi(theta)
        n, p, k = self.n, self.p, N_PI * self.n
        D = np.zeros((k, k))                                            # dπ/dθ, block diagonal
        for i, Ji in enumerate(jacs):
            D[N_PI * i:N_PI * (i + 1), N_PI * i:N_PI * (i + 1)] = Ji
        Jac = np.zeros((2 * p, p))
        Jac[:p, :k] = self.R[:, :k] @ D
        Jac[:p, k:] = self.R[:, k:]
        Jac[p:p + k, :k] = np.diag(1.0 / self.s_theta)
        Jac[p + k:p + k + n, k:k + n] = np.diag(1.0 / self.s_a)
        Jac[p + k + n:, k + n:] = np.diag(1.0 / self.s_phi)
        return Jac

    def solve(self, fit_inertia: bool = True) -> np.ndarray:
        from scipy.optimize import least_squares, lsq_linear   # here: the daemon never solves (calibration.py)
        x0 = np.concatenate([self.theta0, self.a0, self.phi0])
        k = N_PI * self.n
        if not fit_inertia:            # friction only: linear, bounded (θ and a stay at the prior)
            c = k + self.n
            A = np.vstack([self.R[:, c:], np.diag(1.0 / self.s_phi)])
            b = np.concatenate([self.z - self.R[:, :c] @ np.concatenate([self.pi0, self.a0]),
                                self.phi0 / self.s_phi])
            x0[c:] = lsq_linear(A, b, bounds=(0.0, np.inf)).x
            return x0
        lo = np.concatenate([np.full(k, -np.inf), np.zeros(self.n + 3 * self.n)])
        x0 = np.maximum(x0, lo + 1e-9 * np.isfinite(lo))
        sol = least_squares(self.residual, x0, jac=self.jacobian, bounds=(lo, np.inf), method="trf",
                            x_scale="jac", xtol=1e-12, ftol=1e-12, max_nfev=200)
        return sol.x


def _residual_stats(blocks: list, model: pin.Model, friction: FrictionModel, n: int):
    """Per joint (rms, mean, rows) of τ − Y π − diag(q̈) a − Φ φ on the used rows."""
    pi = np.concatenate([model.inertias[i].toDynamicParameters() for i in range(1, n + 1)])
    a = np.asarray(model.armature, np.float64)
    ss, sm, cnt = np.zeros(n), np.zeros(n), np.zeros(n, int)
    for Y, arm, v, tau, used in blocks:
        e = tau - Y @ pi - arm @ a - friction(v)
        e = np.where(used, e, 0.0)
        ss += np.sum(e * e, axis=0)
        sm += np.sum(e, axis=0)
        cnt += used.sum(axis=0)
    c = np.maximum(cnt, 1)
    return np.sqrt(ss / c), sm / c, cnt


def identify(runs: Sequence[Run], model: pin.Model, friction: FrictionModel | FrictionParams | None = None, *,
             prior_rel: float = 0.5, min_speed: float | Sequence[float] = 0.02,
             decimate: int = 10, window_s: float = 0.1, polyorder: int = 3,
             min_rows: int = 500, fit_inertia: bool = True) -> ModelIdentification:
    """Identify the link parameters, armature and eq. (15) friction from free-motion runs (see the
    module docstring). ``runs``: mappings with ``t`` (K,), ``q``, ``dq``, ``tau`` (K, n) in the
    model's joint order (τ = gear·k_t·I, N·m); ``model``/``friction`` are the prior. Results are
    keyed by the model's joint names. ``fit_inertia=False`` fits the friction alone (the links
    and armature stay as configured)."""
    n = model.nv
    if isinstance(friction, FrictionParams) or friction is None:
        friction = FrictionModel.from_params(friction, n)
    if not runs:
        raise ValueError("no free-motion runs to identify from")
    v_min = np.broadcast_to(np.asarray(min_speed, np.float64), (n,))
    blocks = list(_rows(model, runs, window_s, polyorder, max(int(decimate), 1), v_min))
    rms0, mean0, rows = _residual_stats(blocks, model, friction, n)
    names = tuple(model.names[i] for i in range(1, n + 1))
    short = [names[i] for i in range(n) if rows[i] < min_rows]
    if short:
        raise ValueError(f"too few moving samples to identify the model for {', '.join(short)} "
                         f"(< {min_rows} decimated rows with |q̇| ≥ min_speed; record more free motion)")
    sigma = np.maximum(rms0, 1e-6)
    ident_model, ident_fric = model, friction
    for _ in range(2):                                  # pass 2: rows weighted by pass 1's residual
        prob = _Problem(model, friction, blocks, sigma, prior_rel)
        theta, a, phi = prob.split(prob.solve(fit_inertia))
        pi, _ = prob.pi(theta)
        ident_model = copy.deepcopy(model)
        for i in range(n):
            ident_model.inertias[i + 1] = pin.Inertia.FromDynamicParameters(pi[N_PI * i:N_PI * (i + 1)])
        ident_model.armature = a.copy()
        phi = phi.reshape(n, 3)
        ident_fric = FrictionModel(phi[:, 0], phi[:, 1], friction.v_S, phi[:, 2], n=n)
        rms1, mean1, _ = _residual_stats(blocks, ident_model, ident_fric, n)
        sigma = np.maximum(rms1, 1e-6)
    # identifiable directions: those the data inform more than the prior does — singular values
    # of the inertial + armature columns of R, each scaled by its prior standard deviation, above 1
    k = N_PI * n + n
    sv = np.linalg.svd(prob.R[:, :k] * np.concatenate([prob.s_pi, prob.s_a])[None, :], compute_uv=False)
    rank = int(np.sum(sv > 1.0))
    cond = float(sv[0] / sv[rank - 1]) if rank else float("inf")
    warnings = []
    for i in range(n):
        if rms1[i] > 1.02 * rms0[i]:
            warnings.append(f"{names[i]}: the identified model fits worse than the configured one "
                            f"(RMS {rms0[i]:.3g} → {rms1[i]:.3g} N·m): the prior pulls against the data?")
        if abs(mean1[i]) > 0.3 * rms1[i]:
            warnings.append(f"{names[i]}: a mean model error of {mean1[i]:+.3g} N·m is left "
                            f"({abs(mean1[i]) / rms1[i]:.0%} of its RMS) — friction or payload not in the model?")
        for j, what in enumerate(("c_C", "c_S", "c_V")):
            if phi[i, j] <= 1e-9 and prob.phi0[3 * i + j] > 0:
                warnings.append(f"{names[i]}: friction {what} hit its bound 0 (was {prob.phi0[3 * i + j]:.3g})")
        if a[i] <= 1e-9 and prob.a0[i] > 0:
            warnings.append(f"{names[i]}: armature hit its bound 0 (was {prob.a0[i]:.3g} kg·m²)")
    pi0 = prob.pi0.reshape(n, N_PI)
    return ModelIdentification(names, pi.reshape(n, N_PI), a.copy(), ident_fric, pi0, rank, k, cond, rows,
                               rms0, rms1, mean0, mean1, warnings, fit_inertia)
