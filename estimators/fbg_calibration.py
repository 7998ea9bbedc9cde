r"""Calibration of the FBG shape/force estimators (the paper's Sec. V-B).

**Fibre radii** (Table I). The rod is placed in circular slots of known curvature κ_j (laser-cut
acrylic plate), each time with one fibre f aligned with the bending plane. With the bending
direction φ pointing away from fibre f (fibre on the outer, stretched side: ``side="outer"``),
eq. (1) gives ε_f(s_k) = κ_j r_f(s_k) + ε0, so per slot

    r_f,k = s · (ε_f,k − ε_f,k^ref) / κ_j,     s = +1 outer, −1 inner,

with ε^ref the straight rod (same temperature; default: the nominal wavelengths, i.e. ε^ref = 0).
The calibrated distance is the mean over the slots and Table I's bracket its standard
deviation (``method="ratio"``, the paper). ``method="slope"`` instead fits ε = s κ r + c over the
slots of each fibre (needs ≥ 2 curvatures): it does not need the reference, so a common offset
(temperature drift since the reference) does not bias r; its std is the slope's standard error.

**Stiffness.** From load experiments with known tip force F (force sensor) and tendon tensions T,
both models are linear in their stiffness parameters (eqs. 12–13 and 17–20):

    rigid link:  K_θ,j q_θ,j − m_ac = (J_cpᵀ F)_j         (2 rows per joint and sample)
    Cosserat:    EI_k u(s_k) − m_ac = E R_kᵀ (Δr_k × F)    (2 rows per site and sample)

where the geometry (q, J_cp, R, Δr) comes from the FBG shape alone. The parameters are found by
bounded linear least squares (``scipy.optimize.lsq_linear``, the paper's MATLAB ``lsqlin``):
per joint / per site (default) or one shared value. Standard errors from the residual variance.

**Self-calibration from free tendon motion** (``calibrate_free``; not in the paper). With the
tip free and the tendon tensions measured, the rod's curvature is known: the follower moment
m_ac = M_T T (eqs. 5–7) bends a free rod uniformly, u = K⁻¹ m_ac (eq. 17 with m = 0). Per site k
and sample n the bending strain per unit radius b_f(n) = κx sin α_f − κy cos α_f is then known, and
eq. (1') ε_f,k(n) = r_f,k b_f(n) + ε0_k(n) is linear in the three radii once the unknown common mode
ε0_k(n) (temperature, axial strain) is removed by centring over the three fibres
(C = I − 11ᵀ/3, C ε(n) = C diag(b(n)) r_k), solved by least squares over samples that bend the rod
in at least two directions (with 120° fibres, one direction leaves r_k determined too, but
poorly). What is calibrated is r/(EI/ρ) — the radii in units of the tendon moment: with EI off by
a factor the radii absorb it and the moments EI κ, hence the forces, stay right (the shape's scale
does not). Standard errors from the residual variance; they become ``radii_std_um`` (Σ's σ_r).
Model limits: tendon friction and the O(ρκ) path terms (neglected by the plant and the models)
would bias it on hardware; record with the tip free and the tendons moving slowly.

**Model error** (``model_error_std``; the rigid link's ``model_rel_std``). What the noise model
of Σ leaves out (the eight-joint discretisation, no twist, what the calibrations leave) is
modelled as isotropic, proportional to the force: Σ += σ_m² ‖F̂‖² I. Given held-out load
errors e = F̂ − F on known loads with the published per-axis σ without that term, σ_m is the
value at which the mean per-axis normalised error squared, e_i² / (σ_i² + σ_m² ‖F̂‖²), is 1
(0 when the noise model alone already covers the errors). ``bench/fbg.py
--calibrate-model-error`` runs it on a seed family the bench does not evaluate.

``calibrate_radii(...)`` → :class:`RadiiCalibration` (slots or, ``calibrate_free``, free motion),
``calibrate_stiffness(...)`` → :class:`StiffnessCalibration`; both have ``to_config()`` (the
estimator params to merge into the config) and ``report()`` (a text table).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Mapping, Sequence

import numpy as np

from .fbg_shape import P_E, ShapeParams, default_nominal_nm, strain_from_wavelength

__all__ = ["RadiiCalibration", "calibrate_radii", "calibrate_free", "StiffnessCalibration",
           "calibrate_stiffness", "model_error_std"]


# ------------------------------------------------------------------------------------------------
# Radii
# ------------------------------------------------------------------------------------------------
@dataclass
class RadiiCalibration:
    radii_um: np.ndarray          # (3, n_sites) calibrated r_* (Table I)
    std_um: np.ndarray            # (3, n_sites) std over slots (ratio) or standard error (slope)
    n_slots: np.ndarray           # (3,) placements used per fibre
    per_slot_um: list             # per fibre: (n_slots_f, n_sites) single-slot estimates
    method: str

    def to_config(self) -> dict[str, Any]:
        return {"radii_um": np.round(self.radii_um, 2).tolist(),
                "radii_std_um": np.round(self.std_um, 2).tolist()}

    def report(self) -> str:
        n = self.radii_um.shape[1]
        lines = [f"Calibrated fibre distances (µm), mean (std) over slots [{self.method}]",
                 "sensor #  " + "".join(f"{k + 1:>15d}" for k in range(n))]
        for f, name in enumerate("abc"[: self.radii_um.shape[0]]):
            lines.append(f"r_{name} ({self.n_slots[f]:d})  " + "".join(
                f"{self.radii_um[f, k]:.1f} ({self.std_um[f, k]:.1f})".rjust(15) for k in range(n)))
        return "\n".join(lines)


def calibrate_radii(curvature_1pm: Sequence[float], aligned_fibre: Sequence[int], *,
                    wavelengths_nm: np.ndarray | None = None, strains: np.ndarray | None = None,
                    nominal_nm: Sequence[float] | None = None, reference_nm: np.ndarray | None = None,
                    p_e: float = P_E, side: Literal["outer", "inner"] = "outer",
                    method: Literal["ratio", "slope"] = "ratio", n_fibres: int = 3) -> RadiiCalibration:
    """Fibre radii from placements in slots of known curvature.

    ``curvature_1pm`` (N,): slot curvature κ_j (1/m, > 0); ``aligned_fibre`` (N,): index 0–2 of the
    fibre aligned with the bending plane in placement j; measurements as ``wavelengths_nm``
    (N × 24, grating order f1_s1 … f3_s8) with ``nominal_nm`` (λ0) and optionally
    ``reference_nm`` (straight rod: 24 or M × 24, averaged), or directly as ``strains`` (N × 24).
    """
    kap = np.asarray(curvature_1pm, float).ravel()
    fib = np.asarray(aligned_fibre, int).ravel()
    if kap.shape != fib.shape:
        raise ValueError("curvature_1pm and aligned_fibre: one value per placement")
    if np.any(kap <= 0):
        raise ValueError("curvature_1pm: slot curvatures must be > 0")
    if strains is None:
        if wavelengths_nm is None:
            raise ValueError("give wavelengths_nm or strains")
        lam = np.atleast_2d(np.asarray(wavelengths_nm, float))
        lam0 = np.asarray(nominal_nm if nominal_nm is not None else default_nominal_nm(), float)
        eps = strain_from_wavelength(lam, lam0, p_e)
        if reference_nm is not None:
            ref = np.atleast_2d(np.asarray(reference_nm, float)).mean(0)
            eps = eps - strain_from_wavelength(ref, lam0, p_e)
    else:
        eps = np.atleast_2d(np.asarray(strains, float))
    if eps.shape[0] != kap.size or eps.shape[1] % n_fibres:
        raise ValueError(f"measurements: {kap.size} rows of {n_fibres} × n_sites values")
    n_sites = eps.shape[1] // n_fibres
    sgn = 1.0 if side == "outer" else -1.0
    radii = np.full((n_fibres, n_sites), np.nan)
    std = np.full((n_fibres, n_sites), np.nan)
    counts = np.zeros(n_fibres, int)
    per_slot: list = []
    for f in range(n_fibres):
        sel = fib == f
        counts[f] = int(sel.sum())
        e_f = eps[sel][:, f * n_sites:(f + 1) * n_sites]                 # (n_f, n_sites)
        k_f = kap[sel]
        single = sgn * e_f / k_f[:, None]
        per_slot.append(single * 1e6)
        if counts[f] == 0:
            continue
        if method == "ratio":
            radii[f] = single.mean(0)
            std[f] = single.std(0, ddof=1) if counts[f] > 1 else 0.0
        else:
            if np.unique(k_f).size < 2:
                raise ValueError(f"method='slope': fibre {f + 1} needs at least 2 distinct curvatures")
            X = np.column_stack([sgn * k_f, np.ones_like(k_f)])
            coef, *_ = np.linalg.lstsq(X, e_f, rcond=None)
            radii[f] = coef[0]
            res = e_f - X @ coef
            dof = max(counts[f] - 2, 1)
            s2 = (res ** 2).sum(0) / dof
            std[f] = np.sqrt(s2 * np.linalg.inv(X.T @ X)[0, 0])
    return RadiiCalibration(radii * 1e6, std * 1e6, counts, per_slot, method)


def calibrate_free(wavelengths_nm: np.ndarray, tensions_N: np.ndarray, *,
                   params: Mapping[str, Any] | None = None, min_bend_1pm: float = 0.05) -> RadiiCalibration:
    """Fibre radii from free tendon motion (module docstring): ``wavelengths_nm`` (N × 24, grating
    order), ``tensions_N`` (N × n_tendons, measured), tip free. ``params``: estimator params (shape
    geometry, ``EI``, ``tendons``; the radii in it are ignored). Samples bending the rod by less
    than ``min_bend_1pm`` are dropped (they carry no radius information)."""
    from .fbg_force import FbgForceParams, TendonParams, tendon_moment_matrix
    from .fbg_shape import FbgShape, per_site

    keys = set(FbgForceParams.model_fields)
    p = FbgForceParams.model_validate({k: v for k, v in dict(params or {}).items() if k in keys})
    lam = np.atleast_2d(np.asarray(wavelengths_nm, float))
    Tm = np.atleast_2d(np.asarray(tensions_N, float))
    if Tm.shape[0] != lam.shape[0]:
        raise ValueError("tensions_N: one row per sample")
    sh = FbgShape(p)
    if lam.shape[1] != sh.n_gratings:
        raise ValueError(f"wavelengths_nm: rows of {sh.n_gratings} values (grating order)")
    tp = p.tendons if p.tendons is not None else TendonParams()
    M_T = tendon_moment_matrix(tp)
    if Tm.shape[1] != M_T.shape[1]:
        raise ValueError(f"tensions_N: {M_T.shape[1]} tensions per sample")
    ok = np.isfinite(lam).all(1) & np.isfinite(Tm).all(1)
    m_ac = Tm[ok] @ M_T.T                                                  # (N, 2), (5)–(7)
    eps = strain_from_wavelength(lam[ok], sh.lam0, sh.p_e).reshape(-1, 3, sh.n_sites)
    EI = per_site(p.EI, sh.n_sites, "EI")
    n_s = sh.n_sites
    radii = np.full((3, n_s), np.nan)
    std = np.full((3, n_s), np.nan)
    C = np.eye(3) - 1.0 / 3.0                                              # removes ε0 (common mode)
    used = 0
    for k in range(n_s):
        kap = m_ac / EI[k]                                                 # u = K⁻¹ m_ac (free rod)
        sel = np.hypot(kap[:, 0], kap[:, 1]) >= min_bend_1pm
        if sel.sum() < 3:
            raise ValueError(f"free motion: {int(sel.sum())} samples bend the rod by ≥ {min_bend_1pm} 1/m")
        b = np.outer(kap[sel, 0], np.sin(sh.alpha)) - np.outer(kap[sel, 1], np.cos(sh.alpha))   # (n, 3)
        X = (C[None, :, :] * b[:, None, :]).reshape(-1, 3)                 # C diag(b(n)), stacked
        y = (eps[sel, :, k] @ C.T).reshape(-1)                             # C ε(n)
        coef, *_ = np.linalg.lstsq(X, y, rcond=None)
        res = y - X @ coef
        dof = max(2 * int(sel.sum()) - 3, 1)                               # rank 2 per sample
        s2 = float(res @ res) / dof
        radii[:, k] = coef
        std[:, k] = np.sqrt(s2 * np.diag(np.linalg.inv(X.T @ X)))
        used = max(used, int(sel.sum()))
    return RadiiCalibration(radii * 1e6, std * 1e6, np.full(3, used), [], "free")


# ------------------------------------------------------------------------------------------------
# Stiffness
# ------------------------------------------------------------------------------------------------
@dataclass
class _Fit:
    value: np.ndarray
    std: np.ndarray
    rms: float
    n_rows: int
    status: str


@dataclass
class StiffnessCalibration:
    K_theta: np.ndarray | None          # N·m/rad per joint (rigid link)
    K_theta_std: np.ndarray | None
    EI: np.ndarray | None               # N·m² per site (Cosserat)
    EI_std: np.ndarray | None
    n_samples: int
    rms: dict = field(default_factory=dict)        # residual RMS (N·m) per model
    status: dict = field(default_factory=dict)

    def to_config(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.K_theta is not None:
            out["rigid"] = {"K_theta": np.round(self.K_theta, 8).tolist()}
        if self.EI is not None:
            out["cosserat"] = {"EI": np.round(self.EI, 8).tolist()}
        return out

    def report(self) -> str:
        lines = [f"Stiffness calibration from {self.n_samples} samples (bounded least squares)"]
        if self.K_theta is not None:
            lines.append("rigid link K_θ (N·m/rad): " + ", ".join(
                f"{v:.4g} ± {s:.2g}" for v, s in zip(self.K_theta, self.K_theta_std))
                + f"; residual RMS {self.rms.get('rigid', float('nan')):.3g} N·m")
        if self.EI is not None:
            lines.append("Cosserat EI (N·m²): " + ", ".join(
                f"{v:.4g} ± {s:.2g}" for v, s in zip(self.EI, self.EI_std))
                + f"; residual RMS {self.rms.get('cosserat', float('nan')):.3g} N·m")
        return "\n".join(lines)


def _fit(q: np.ndarray, cols: np.ndarray, rhs: np.ndarray, n_par: int, shared: bool,
         bounds: tuple[float, float]) -> _Fit:
    """Solve Σ rows q·K_col = rhs for K ≥ 0 with bounds (lsq_linear)."""
    from scipy.optimize import lsq_linear
    from scipy.sparse import csr_matrix
    m = q.size
    rows = np.arange(m)
    c = np.zeros_like(cols) if shared else cols
    npar = 1 if shared else n_par
    D = csr_matrix((q.ravel(), (rows, c.ravel())), shape=(m, npar))
    lo, hi = bounds
    res = lsq_linear(D, rhs.ravel(), bounds=(np.full(npar, lo), np.full(npar, hi)),
                     method="trf", tol=1e-14, lsmr_tol="auto", max_iter=2000)
    x = res.x
    r = D @ x - rhs.ravel()
    dof = max(m - npar, 1)
    s2 = float(r @ r) / dof
    DtD = (D.T @ D).toarray()
    try:
        std = np.sqrt(np.maximum(np.diag(np.linalg.inv(DtD)) * s2, 0.0))
    except np.linalg.LinAlgError:
        std = np.full(npar, np.nan)
    if shared:
        x = np.full(n_par, x[0])
        std = np.full(n_par, std[0])
    return _Fit(x, std, float(np.sqrt(np.mean(r * r))), m, str(res.message))


def calibrate_stiffness(wavelengths_nm: np.ndarray, tensions_N: np.ndarray | None, forces_N: np.ndarray,
                        *, params: Mapping[str, Any] | None = None,
                        models: Sequence[str] = ("rigid", "cosserat"), shared: bool = False,
                        EI_bounds: tuple[float, float] = (1e-4, 10.0)) -> StiffnessCalibration:
    """Stiffness parameters from recorded load experiments.

    ``wavelengths_nm`` (N × 24, grating order), ``tensions_N`` (N × n_tendons, or None without
    actuation), ``forces_N`` (N × 3, the known tip force ON the robot, base axes). ``params``:
    estimator params (shape geometry, radii, tendons, ``n_links``; stiffness values are ignored).
    Returns K_θ per joint (rigid) and EI per site (Cosserat), bounded by ``EI_bounds`` (K_θ by
    EI_bounds / ℓ); ``shared`` fits a single value per model.
    """
    from .fbg_force import CosseratForceEstimator, CosseratParams, RigidLinkForceEstimator, RigidLinkParams

    lam = np.atleast_2d(np.asarray(wavelengths_nm, float))
    Fm = np.atleast_2d(np.asarray(forces_N, float))
    N = lam.shape[0]
    if Fm.shape != (N, 3):
        raise ValueError("forces_N: N × 3")
    p = dict(params or {})
    for k in ("EI", "K_theta", "shape_stream", "covariance"):
        p.pop(k, None)
    shape_keys = set(ShapeParams.model_fields) | {"tendons"}
    out = StiffnessCalibration(None, None, None, None, N)
    if tensions_N is None:
        p["tendons"] = None
        Tm = np.zeros((N, 0))
    else:
        Tm = np.atleast_2d(np.asarray(tensions_N, float))
        if Tm.shape[0] != N:
            raise ValueError("tensions_N: one row per sample")
    for model in models:
        if model == "rigid":
            keys = shape_keys | {"n_links"}
            est = RigidLinkForceEstimator("cal", RigidLinkParams.model_validate(
                {k: v for k, v in p.items() if k in keys} | {"covariance": "direct"}))
        elif model == "cosserat":
            est = CosseratForceEstimator("cal", CosseratParams.model_validate(
                {k: v for k, v in p.items() if k in shape_keys} | {"covariance": "direct", "shape_stream": None}))
        else:
            raise ValueError(f"unknown model {model!r} (rigid, cosserat)")
        rp = est.params.tendons.pulley_radius_m if est.params.tendons is not None else 1.0
        qs, cs, rh = [], [], []
        g = {"wavelength": lam[0]}
        j = {"tau": np.zeros(max(Tm.shape[1], 1))}
        inputs = {"gratings": g, "joints": j}
        for i in range(N):
            g["wavelength"] = lam[i]
            if Tm.shape[1]:
                j["tau"] = Tm[i] * rp
            est.step(float(i), inputs, True)
            if not est.shape.current.ok:
                continue
            A, q, cols = est.moment_rows()
            rhs = A @ Fm[i] + est.m_ac                                     # K q = A F + m_ac
            qs.append(q)
            cs.append(np.repeat(cols[:, None], 2, 1))
            rh.append(rhs)
        if not qs:
            raise ValueError("no sample with a valid shape")
        q = np.concatenate(qs)
        cols = np.concatenate(cs)
        rhs = np.concatenate(rh)
        if model == "rigid":
            ell = np.diff(est.bounds)
            lo, hi = EI_bounds[0] / ell.max(), EI_bounds[1] / ell.min()
            fit = _fit(q, cols, rhs, est.n, shared, (lo, hi))
            out.K_theta, out.K_theta_std = fit.value, fit.std
        else:
            fit = _fit(q, cols, rhs, est.shape.n_sites, shared, EI_bounds)
            out.EI, out.EI_std = fit.value, fit.std
        out.rms[model] = fit.rms
        out.status[model] = fit.status
    return out


# ------------------------------------------------------------------------------------------------
# Model error
# ------------------------------------------------------------------------------------------------
def model_error_std(errors: np.ndarray, sigmas: np.ndarray, forces: np.ndarray) -> float:
    """σ_m of Σ += σ_m² ‖F̂‖² I from held-out errors (see the module docstring).

    ``errors`` (N, k): F̂ − F on the axes to calibrate on (e.g. x, y of lateral loads);
    ``sigmas`` (N, k): the published σ on those axes without the model term; ``forces`` (N, 3)
    or (N,): F̂ (or ‖F̂‖). Returns the σ_m ≥ 0 at which mean(e² / (σ² + σ_m² ‖F̂‖²)) = 1.
    """
    from scipy.optimize import brentq
    e = np.asarray(errors, float)
    s2 = np.asarray(sigmas, float) ** 2
    f = np.asarray(forces, float)
    f2 = (f * f).sum(1) if f.ndim == 2 else f * f
    if e.ndim != 2 or e.shape != s2.shape or f2.shape != (e.shape[0],) or e.shape[0] == 0:
        raise ValueError("errors and sigmas: (N, k) each; forces: (N, 3) or (N,)")
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(s2)) and np.all(s2 > 0) and np.all(np.isfinite(f2))):
        raise ValueError("errors, sigmas and forces must be finite, sigmas > 0")
    f2 = f2[:, None]

    def excess(sm: float) -> float:
        return float((e * e / (s2 + sm * sm * f2)).mean()) - 1.0

    if excess(0.0) <= 0.0:
        return 0.0
    hi = 1e-4
    while excess(hi) > 0.0:
        hi *= 2.0
        if hi > 1e3:
            raise ValueError("the errors are not proportional to the force: no σ_m covers them")
    return float(brentq(excess, 0.0, hi, xtol=1e-9))
