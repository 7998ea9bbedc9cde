r"""FBG shape sensing of a continuum manipulator (Khan, Denasi, Roesthuis, Misra et al., Sec. II).

Pipeline (all maps that do not depend on the measurement are precomputed; the workspace is
preallocated, see :class:`FbgShape`):

1. **Wavelength → strain.** A Bragg grating shifts by Δλ/λ0 = (1 − p_e)·ε + K_T·ΔT, so

       ε_* = (λ_* − λ0_*) / (λ0_* (1 − p_e))                                         (strain)

   with λ0 the grating's wavelength on the straight, unloaded rod at the reference temperature
   and p_e ≈ 0.22 the photo-elastic coefficient. A temperature change adds K_T·ΔT/(1 − p_e) to
   all three gratings of a site alike (it is relative to each λ0), and so does an axial strain:
   both land in the common-mode term ε0 of eq. (1), which is solved for and removed.

2. **Curvature per site (eqs. 1–2).** Three co-located gratings a, b, c at distance r_* from
   the centre and angle α_* from the local x axis:

       ε_*(s_k) = −‖κ(s_k)‖ δ_*(s_k) + ε0 = −‖κ(s_k)‖ r_* cos(φ(s_k) − α_*) + ε0        (1)
       κ(s_k) = [κx, κy]ᵀ = ‖κ‖ [−sin φ, cos φ]ᵀ                                      (2)

   Conventions (the paper leaves them implicit, and its Frenet axes do not match its eq. 16):
   φ is the **bending direction**: the direction, in the cross-section, of the centre of
   curvature, i.e. where the tip moves; a fibre on that side (δ > 0) is compressed. The paper's
   φ is measured to the stretched side, i.e. φ_paper = φ + π, which turns the minus sign of (1)
   into the paper's plus. κ = [κx, κy] are the components, in the local frame, of the rotation
   rate u of the cross-section (R' = R û, eq. 16, u = [κx, κy, 0]); so u = e3 × [cos φ, sin φ, 0]:
   bending towards +x is a rotation about +y, κ = [0, ‖κ‖]. In these terms (1) is linear:

       ε_* = r_* (κx sin α_* − κy cos α_*) + ε0,   i.e.   ε_k = A_k [κx, κy, ε0]ᵀ,
       A_k rows [r_* sin α_*, −r_* cos α_*, 1]                                        (1')

   and with A_k⁻¹ precomputed (calibrated radii r_*, Table I) one 24 × 24 matrix maps the 24
   wavelengths to (κx, κy, ε0) of the 8 sites (``FbgShape.sites``).

3. **Interpolation** of κx, κy along s: a cubic spline (not-a-knot, extrapolated to s = 0
   and s = L) through the sites, as a fixed linear map (basis matrices W = ∂κ(s)/∂κ(s_k)).

4. **Shape (eqs. 15–16).** r' = R e3, R' = R û, integrated over a grid 0 = s_0 < … < s_M = L
   (uniform plus the sites) with κ constant on each step at its midpoint value: the SO(3)
   exponential map R_{j+1} = R_j exp(h_j û_j) (Rodrigues) and r_{j+1} = r_j + R_j V(h_j u_j) e3 h_j,
   V the left Jacobian of SO(3) (exact for piecewise-constant curvature). The products R_j are
   formed by a parallel prefix scan (⌈log₂ M⌉ batched 3×3 products). Base frame = rod frame at
   s = 0: z along the rod, x towards fibre angle 0.

Missing gratings (NaN, a peak the interrogator did not see): a site with any missing grating is
dropped and interpolation uses the remaining sites; the linear maps of every site mask are built
once and cached (``FbgShape.layout``). Fewer than ``min_sites`` sites: no valid shape.

Noise: wavelength noise σ_λ (1 pm) → ε noise σ_λ/(λ0(1 − p_e)) → κ covariance per site
A_k⁻¹ diag(σ_ε²) A_k⁻ᵀ (constant). Calibration: a radius error δr_* changes the site's solution
by −A_k⁻¹ e_* (κx sin α_* − κy cos α_*) δr_*, so Σ_cal,k = A_k⁻¹ diag(b_*² σ_r*²) A_k⁻ᵀ with
b_* the bending strain per unit radius (state-dependent, cheap). σ_r from Table I.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from gatewayd.compiled import PURE_PYTHON

try:                                   # the compiled kernels (estimators/_momentum.c)
    from ._momentum import prefix_product3 as _prefix3
    from ._momentum import shape_integrate as _integrate3
except ImportError:                    # not built: the numpy code
    _prefix3 = _integrate3 = None
if PURE_PYTHON:
    _prefix3 = _integrate3 = None
_F64 = np.dtype(np.float64)

__all__ = [
    "TABLE_I_RADII_UM", "TABLE_I_STD_UM", "LENGTH_M", "N_FIBRES", "N_SITES", "P_E", "K_T",
    "default_sites", "default_grating_names", "default_nominal_nm", "ShapeParams", "FbgShape",
    "Layout", "ExpWorkspace", "exp_so3_xy", "integrate_curvature", "strain_from_wavelength",
    "wavelength_from_strain", "curvature_polar",
]

#: Table I of the paper: calibrated fibre distances r_a, r_b, r_c (µm) at sensor sites 1..8
TABLE_I_RADII_UM = np.array([[672, 743, 767, 802, 774, 748, 696, 412],
                             [611, 695, 697, 704, 701, 681, 603, 289],
                             [611, 672, 695, 722, 729, 683, 663, 413]], dtype=float)
#: Table I: standard deviations (µm) of the calibrated distances
TABLE_I_STD_UM = np.array([[20, 9, 13, 19, 11, 9, 14, 62],
                           [14, 8, 10, 14, 17, 4, 13, 16],
                           [31, 21, 29, 18, 35, 13, 23, 53]], dtype=float)
LENGTH_M = 0.210                  # manipulator length (paper, Fig. 5)
N_FIBRES, N_SITES = 3, 8
P_E = 0.22                        # photo-elastic coefficient (≈ 1.2 pm/µε at 1550 nm)
K_T = 6.2e-6                      # 1/K: (α + ξ), ≈ 9.6 pm/K at 1550 nm (plant only)
DEFAULT_FIBRE_ANGLES_DEG = (0.0, 120.0, 240.0)


def default_sites(length_m: float = LENGTH_M, n: int = N_SITES) -> list[float]:
    """Sensor sites at the centres of n equal cells: s_k = (k − ½)·L/n (m)."""
    return [(k + 0.5) * length_m / n for k in range(n)]


def default_grating_names(n_fibres: int = N_FIBRES, n_sites: int = N_SITES) -> list[str]:
    """f1_s1 … f1_s8, f2_s1 … f3_s8: fibre-major, the order of every 24-vector here."""
    return [f"f{f + 1}_s{k + 1}" for f in range(n_fibres) for k in range(n_sites)]


def default_nominal_nm(n_fibres: int = N_FIBRES, n_sites: int = N_SITES) -> list[float]:
    """1520, 1525, … 1555 nm along each fibre (one fibre per interrogator channel)."""
    return [1520.0 + 5.0 * k for _ in range(n_fibres) for k in range(n_sites)]


def strain_from_wavelength(lam_nm, lam0_nm, p_e: float = P_E):
    """ε = Δλ / (λ0 (1 − p_e))."""
    lam0 = np.asarray(lam0_nm, float)
    return (np.asarray(lam_nm, float) - lam0) / (lam0 * (1.0 - p_e))


def wavelength_from_strain(eps, lam0_nm, p_e: float = P_E, dT_K=0.0, k_T: float = K_T):
    """λ = λ0 (1 + (1 − p_e) ε + K_T ΔT)."""
    lam0 = np.asarray(lam0_nm, float)
    return lam0 * (1.0 + (1.0 - p_e) * np.asarray(eps, float) + k_T * np.asarray(dT_K, float))


def curvature_polar(kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(‖κ‖, φ) of curvature vectors [κx, κy] (…×2), eq. (2): κ = ‖κ‖[−sin φ, cos φ]."""
    k = np.asarray(kappa, float)
    return np.hypot(k[..., 0], k[..., 1]), np.arctan2(-k[..., 0], k[..., 1])


# ------------------------------------------------------------------------------------------------
# SO(3) exponential map of in-plane rotation vectors ω = (ωx, ωy, 0)
# ------------------------------------------------------------------------------------------------
# exp(ω̂) = I + a ω̂ + b ω̂²,   a = sin θ/θ,  b = (1 − cos θ)/θ²,   θ = ‖ω‖
# ∫₀¹ exp(τ ω̂) dτ e3 = e3 + b ω̂ e3 + c ω̂² e3 = (b ωy, −b ωx, 1 − c θ²),   c = (θ − sin θ)/θ³
# With ω̂² = ω ωᵀ − θ² I the 9 entries of exp(ω̂) are linear in [1, a ωx, a ωy, b ωx², b ωx ωy, b ωy²]:
_EXP_BASIS = np.zeros((6, 9))
_EXP_BASIS[0, [0, 4, 8]] = 1.0                       # I
_EXP_BASIS[1, 7], _EXP_BASIS[1, 5] = 1.0, -1.0       # a ωx: ω̂[2,1] = ωx, ω̂[1,2] = −ωx
_EXP_BASIS[2, 2], _EXP_BASIS[2, 6] = 1.0, -1.0       # a ωy: ω̂[0,2] = ωy, ω̂[2,0] = −ωy
_EXP_BASIS[3, 4], _EXP_BASIS[3, 8] = -1.0, -1.0      # b ωx²: (ωωᵀ − θ²I) → [0,0]: ωx² − θ² …
_EXP_BASIS[5, 0], _EXP_BASIS[5, 8] = -1.0, -1.0      # b ωy²
_EXP_BASIS[4, 1], _EXP_BASIS[4, 3] = 1.0, 1.0        # b ωx ωy


def _coeffs(th2: np.ndarray, out_a: np.ndarray, out_b: np.ndarray, out_c: np.ndarray | None) -> None:
    """a, b, c of the exponential map for θ² (series below θ = 0.3: error < 1e-13)."""
    if th2.size == 0:
        return
    if float(th2.max()) < 0.09:
        t2 = th2
        np.multiply(t2, -1.0 / 5040.0, out=out_a)
        out_a += 1.0 / 120.0
        out_a *= t2
        out_a -= 1.0 / 6.0
        out_a *= t2
        out_a += 1.0
        np.multiply(t2, -1.0 / 40320.0, out=out_b)
        out_b += 1.0 / 720.0
        out_b *= t2
        out_b -= 1.0 / 24.0
        out_b *= t2
        out_b += 0.5
        if out_c is not None:
            np.multiply(t2, -1.0 / 362880.0, out=out_c)
            out_c += 1.0 / 5040.0
            out_c *= t2
            out_c -= 1.0 / 120.0
            out_c *= t2
            out_c += 1.0 / 6.0
        return
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    s, c = np.sin(ths), np.cos(ths)
    out_a[:] = np.where(small, 1.0 - th2 / 6.0, s / ths)
    out_b[:] = np.where(small, 0.5 - th2 / 24.0, (1.0 - c) / ths ** 2)
    if out_c is not None:
        out_c[:] = np.where(small, 1.0 / 6.0 - th2 / 120.0, (ths - s) / ths ** 3)


def exp_so3_xy(omega: np.ndarray) -> np.ndarray:
    """exp(ω̂) for rotation vectors ω = (ωx, ωy[, 0]) (…×2 or …×3 with ωz = 0): (…, 3, 3)."""
    w = np.asarray(omega, float)
    shp = w.shape[:-1]
    w = w.reshape(-1, w.shape[-1])[:, :2]
    th2 = (w * w).sum(1)
    a, b = np.empty_like(th2), np.empty_like(th2)
    _coeffs(th2, a, b, None)
    co = np.empty((len(w), 6))
    co[:, 0] = 1.0
    co[:, 1:3] = a[:, None] * w
    co[:, 3] = b * w[:, 0] * w[:, 0]
    co[:, 4] = b * w[:, 0] * w[:, 1]
    co[:, 5] = b * w[:, 1] * w[:, 1]
    return (co @ _EXP_BASIS).reshape(shp + (3, 3))


class ExpWorkspace:
    """exp(ω̂) (and the coefficients a, b, c) of n in-plane rotation vectors, in place.

    ``__call__(w)`` fills and returns ``E`` (n × 3 × 3); ``a``, ``b`` (and ``c`` with ``with_c``)
    and ``th2`` hold the coefficients. Below θ = 0.1 the series to θ⁴ are used (relative error
    < 3e-10), otherwise the closed forms. exp(ω̂) = I + a ω̂ + b ω̂² is one product of the
    monomials [ωx, ωy, ωx², ωx ωy, ωy²] × [a, a, b, b, b] with a constant 5 × 9 basis."""

    _C = np.array([[1.0, 1.0, 0.5, 0.5, 0.5, 1.0 / 6.0],                 # θ⁰ coefficients of a, a, b, b, b, c
                   [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 24.0, -1.0 / 24.0, -1.0 / 24.0, -1.0 / 120.0],
                   [1.0 / 120.0, 1.0 / 120.0, 1.0 / 720.0, 1.0 / 720.0, 1.0 / 720.0, 1.0 / 5040.0]])

    def __init__(self, n: int, with_c: bool = False, E: np.ndarray | None = None):
        self.n = n
        self.E = np.zeros((n, 3, 3)) if E is None else E
        self._E9 = self.E.reshape(n, 9)
        self._I9 = np.eye(3).reshape(9)
        nc = 6 if with_c else 5
        self._mono = np.zeros((n, 5))
        self._m = np.zeros((n, 2, 2))
        self._m4 = self._m.reshape(n, 4)
        self.th2 = np.zeros(n)
        self._th2c = np.zeros((n, 1))
        self._ab = np.zeros((n, nc))
        self._c0, self._c1, self._c2 = (self._C[i, :nc].copy() for i in range(3))
        self.a, self.b = self._ab[:, 0], self._ab[:, 2]
        self.c = self._ab[:, 5] if with_c else None
        self._with_c = with_c

    def __call__(self, w: np.ndarray) -> np.ndarray:
        m, mono, ab, t2 = self._m, self._mono, self._ab, self._th2c
        np.multiply(w[:, :, None], w[:, None, :], out=m)               # ω ωᵀ
        np.add(m[:, 0, 0], m[:, 1, 1], out=t2[:, 0])
        if float(t2.max(initial=0.0)) < 0.01:
            np.multiply(t2, self._c2, out=ab)                            # Horner in θ²
            ab += self._c1
            ab *= t2
            ab += self._c0
        else:
            a, b, c = np.empty(self.n), np.empty(self.n), np.empty(self.n)
            _coeffs(t2[:, 0].copy(), a, b, c)
            ab[:, 0:2] = a[:, None]
            ab[:, 2:5] = b[:, None]
            if self._with_c:
                ab[:, 5] = c
        self.th2[:] = t2[:, 0]
        mono[:, 0:2] = w
        np.take(self._m4, _Q_IDX, axis=1, out=mono[:, 2:5])              # ωx², ωx ωy, ωy²
        mono *= ab[:, :5]
        np.dot(mono, _EXP_BASIS5, out=self._E9)
        self._E9 += self._I9
        return self.E


_Q_IDX = np.array([0, 1, 3])
_EXP_BASIS5 = _EXP_BASIS[1:].copy()


def _prefix_product(E: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> np.ndarray:
    """out[k] = E[0] E[1] … E[k] for stacks of 3×3 matrices. Returns the buffer holding the
    result (out or tmp); E may be ``out`` itself. The compiled ``prefix_product3`` (the products
    in sequence, one call) for C-contiguous float64 stacks, else :func:`_prefix_product_reference`."""
    if (_prefix3 is not None and E.flags.c_contiguous and out.flags.c_contiguous
            and E.dtype == _F64 and out.dtype == _F64 and E.shape == out.shape and E.shape[1:] == (3, 3)):
        n = len(E)
        _prefix3(E.reshape(n, 9), out.reshape(n, 9))
        return out
    return _prefix_product_reference(E, out, tmp)


def _prefix_product_reference(E: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> np.ndarray:
    """:func:`_prefix_product` with numpy: a Hillis–Steele scan, ⌈log₂ n⌉ batched products."""
    n = len(E)
    a, b = out, tmp
    if E is not out:
        a[...] = E
    d = 1
    while d < n:
        np.matmul(a[:n - d], a[d:], out=b[d:])
        b[:d] = a[:d]
        a, b = b, a
        d *= 2
    return a


def integrate_curvature(s_nodes: np.ndarray, kappa_mid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape (R, r) at s_nodes for curvature κ = [κx, κy] constant on each step (value at its
    midpoint), eqs. (15)–(16) by the exponential map; R(0) = I, r(0) = 0. Reference version
    (allocating) of what :class:`FbgShape` does in place."""
    s = np.asarray(s_nodes, float)
    h = np.diff(s)
    w = np.asarray(kappa_mid, float)[:, :2] * h[:, None]
    E = exp_so3_xy(w)
    M = len(h)
    R = np.empty((M + 1, 3, 3))
    R[0] = np.eye(3)
    for j in range(M):
        R[j + 1] = R[j] @ E[j]
    th2 = (w * w).sum(1)
    a, b, c = np.empty(M), np.empty(M), np.empty(M)
    _coeffs(th2, a, b, c)
    dr = np.stack([b * w[:, 1], -b * w[:, 0], 1.0 - c * th2], axis=1) * h[:, None]
    r = np.zeros((M + 1, 3))
    r[1:] = np.cumsum(np.einsum("jab,jb->ja", R[:-1], dr), axis=0)
    return R, r


# ------------------------------------------------------------------------------------------------
# Parameters
# ------------------------------------------------------------------------------------------------
class ShapeParams(BaseModel):
    """Sensor geometry and the shape pipeline. Every 24-vector is in grating order
    f1_s1 … f1_s8, f2_s1 … f3_s8 (fibre-major); the ``gratings`` group's names are matched
    against ``grating_names``."""

    model_config = ConfigDict(extra="forbid")

    length_m: float = Field(LENGTH_M, gt=0.0)               # L
    sites_m: list[float] | None = None                      # s_k; None: (k − ½) L / 8
    fibre_angles_deg: list[float] = Field(default_factory=lambda: list(DEFAULT_FIBRE_ANGLES_DEG))  # α_a, α_b, α_c
    radii_um: list[list[float]] = Field(default_factory=lambda: TABLE_I_RADII_UM.tolist())  # r_* per site (Table I)
    radii_std_um: list[list[float]] = Field(default_factory=lambda: TABLE_I_STD_UM.tolist())  # σ_r (Table I)
    grating_names: list[str] = Field(default_factory=default_grating_names)
    nominal_nm: list[float] = Field(default_factory=default_nominal_nm)   # λ0: straight rod, reference T
    p_e: float = Field(P_E, ge=0.0, lt=1.0)                 # photo-elastic coefficient
    wavelength_noise_pm: float = Field(1.0, ge=0.0)         # σ_λ per grating (1σ)
    n_grid: int = Field(48, ge=4, le=1000)                  # integration steps (plus the sites)
    interpolation: str = Field("cubic", pattern="^(cubic|linear)$")
    min_sites: int = Field(4, ge=2)                         # fewer valid sites: no valid shape

    @model_validator(mode="after")
    def _check(self):
        n_s = len(self.sites_m) if self.sites_m is not None else N_SITES
        n_f = len(self.fibre_angles_deg)
        if n_f != 3:
            raise ValueError("fibre_angles_deg: 3 angles (three co-located gratings per site)")
        for key in ("radii_um", "radii_std_um"):
            v = getattr(self, key)
            if len(v) != n_f or any(len(row) != n_s for row in v):
                raise ValueError(f"{key}: {n_f} rows (fibres) of {n_s} values (sites)")
        if any(x <= 0 for row in self.radii_um for x in row):
            raise ValueError("radii_um: values must be > 0")
        if any(x < 0 for row in self.radii_std_um for x in row):
            raise ValueError("radii_std_um: values must be >= 0")
        n = n_f * n_s
        if len(self.grating_names) != n or len(set(self.grating_names)) != n:
            raise ValueError(f"grating_names: {n} distinct names (fibre-major: f1_s1 … f3_s{n_s})")
        if len(self.nominal_nm) != n or any(x <= 0 for x in self.nominal_nm):
            raise ValueError(f"nominal_nm: {n} positive wavelengths")
        if self.sites_m is not None:
            s = self.sites_m
            if any(b <= a for a, b in zip(s, s[1:])) or s[0] < 0 or s[-1] > self.length_m:
                raise ValueError("sites_m: increasing, within [0, length_m]")
        if self.min_sites > n_s:
            raise ValueError("min_sites: at most the number of sites")
        return self


# ------------------------------------------------------------------------------------------------
# Interpolation layouts (one per mask of valid sites)
# ------------------------------------------------------------------------------------------------
class Layout:
    """Fixed linear maps for one set of valid sites: ``idx`` (valid site indices), ``W_mid``
    (M × n_valid: κ at step midpoints from site κ), ``W_node`` ((M+1) × n_valid). ``cache`` holds
    what estimators precompute for this layout."""

    def __init__(self, shape: "FbgShape", valid: np.ndarray):
        self.valid = valid.copy()
        self.idx = np.flatnonzero(valid)
        self.n = len(self.idx)
        self.cache: dict[Any, Any] = {}
        self.ok = self.n >= shape.params.min_sites
        if self.ok:
            self.W_mid = shape.basis(shape.s_mid, self.idx)
            self.W_node = shape.basis(shape.s_nodes, self.idx)


class FbgShape:
    """Wavelengths → strains → site curvature (1–2) → κ(s) → shape (15–16), preallocated.

    Per measurement: :meth:`sites` (eqs. 1–2), then :meth:`integrate` (interpolation + shape)
    when the shape is needed. Results live in the workspace arrays (overwritten by the next
    call): ``eps`` (24 strains), ``x`` (n_sites × 3: κx, κy, ε0), ``kappa_sites`` (view, n × 2),
    ``eps0`` (view, n), ``kappa_mid`` (M × 2), ``R`` ((M+1) × 3 × 3), ``r`` ((M+1) × 3),
    ``kappa_nodes`` ((M+1) × 2, by :meth:`kappa_at_nodes`).
    """

    def __init__(self, params: ShapeParams | None = None, **overrides: Any):
        p = params if params is not None else ShapeParams.model_validate(overrides)
        self.params = p
        self.L = float(p.length_m)
        self.s_sites = np.array(p.sites_m if p.sites_m is not None else default_sites(self.L), float)
        n = self.n_sites = len(self.s_sites)
        self.n_gratings = 3 * n
        self.alpha = np.deg2rad(np.array(p.fibre_angles_deg, float))          # α_*
        self.radii = np.array(p.radii_um, float) * 1e-6                      # r_* (3 × n), m
        self.radii_std = np.array(p.radii_std_um, float) * 1e-6              # σ_r (3 × n), m
        self.lam0 = np.array(p.nominal_nm, float)                            # λ0 (24,)
        self.p_e = float(p.p_e)
        self.grating_names = list(p.grating_names)
        self.sigma_lambda_nm = float(p.wavelength_noise_pm) * 1e-3
        # eq. (1'): A_k rows [r sin α, −r cos α, 1] per fibre
        sa, ca = np.sin(self.alpha), np.cos(self.alpha)
        A = np.empty((n, 3, 3))
        A[:, :, 0] = self.radii.T * sa
        A[:, :, 1] = -self.radii.T * ca
        A[:, :, 2] = 1.0
        self.A = A
        self.A_inv = np.linalg.inv(A)
        self._sa, self._ca = sa, ca
        # one affine map λ (fibre-major) → x (site-major [κx, κy, ε0]): x = Mλ λ + c
        self._scale = 1.0 / (self.lam0 * (1.0 - self.p_e))                   # dε/dλ
        M = np.zeros((3 * n, 3 * n))
        for k in range(n):
            for i in range(3):
                M[3 * k:3 * k + 3, i * n + k] = self.A_inv[k, :, i]
        self.M_eps = M                                                       # x = M_eps ε
        self.M_lam = M * self._scale[None, :]                                # x = M_lam (λ − λ0)
        self._c_lam = -self.M_lam @ self.lam0
        # constant noise covariance of [κx, κy] per site from σ_λ (wavelength noise)
        sig_eps2 = (self.sigma_lambda_nm * self._scale) ** 2                 # (24,)
        D = sig_eps2.reshape(3, n).T                                         # (n, 3)
        Ai2 = self.A_inv[:, :2, :]                                           # (n, 2, 3)
        self.kappa_cov_noise = np.einsum("kai,ki,kbi->kab", Ai2, D, Ai2)    # (n, 2, 2)
        self._Ai2 = Ai2
        self._sr2 = (self.radii_std.T) ** 2                                  # (n, 3)
        # integration grid: uniform n_grid steps ∪ sites
        grid = np.linspace(0.0, self.L, p.n_grid + 1)
        nodes = np.union1d(grid, self.s_sites)
        keep = np.concatenate(([True], np.diff(nodes) > 1e-9 * self.L))
        nodes = nodes[keep]
        nodes[-1] = self.L
        self.s_nodes = nodes
        self.h = np.diff(nodes)
        self.s_mid = 0.5 * (nodes[:-1] + nodes[1:])
        self.M = len(self.h)
        self.site_nodes = np.array([int(np.argmin(np.abs(nodes - sk))) for sk in self.s_sites])
        # workspace
        self.eps = np.zeros(3 * n)
        self.x = np.zeros(3 * n)
        self._x3 = self.x.reshape(n, 3)
        self.kappa_sites = self._x3[:, :2]
        self.eps0 = self._x3[:, 2]
        self.valid_sites = np.ones(n, bool)
        self._lam_fix = np.zeros(3 * n)
        M_ = self.M
        self.kappa_mid = np.zeros((M_, 2))
        self.kappa_nodes = np.zeros((M_ + 1, 2))
        self._w = np.zeros((M_, 2))
        self._E = np.zeros((M_ + 1, 3, 3))
        self._E[0] = np.eye(3)
        self._ex = ExpWorkspace(M_, with_c=True, E=self._E[1:])
        self._Pa = np.zeros((M_ + 1, 3, 3))
        self._Pb = np.zeros((M_ + 1, 3, 3))
        self.R = self._Pa
        self.r = np.zeros((M_ + 1, 3))
        self._dr_loc = np.zeros((M_, 3))
        self._h_sign = np.array([0.0, 0.0, 1.0])
        self._h_neg = self.h[:, None] * np.array([-1.0, 1.0, 1.0])
        self._dr = np.zeros((M_, 3))
        self.compiled = _integrate3 is not None    # integrate() in one call (False: the numpy path)
        self._kcov = np.zeros((n, 2, 2))
        self._bcal = np.zeros((n, 3))
        self._layouts: dict[int, Layout] = {}
        self._weights = 1 << np.arange(n)
        self.layout_full = self.layout(np.ones(n, bool))
        self.current = self.layout_full

    # -- linear maps ------------------------------------------------------------------------
    def basis(self, s_eval: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """∂κ(s_eval)/∂κ(s_idx): (len(s_eval) × len(idx)) interpolation weights (step 3)."""
        xs = self.s_sites[idx]
        n = len(xs)
        if n == 1:
            return np.ones((len(s_eval), 1))
        if self.params.interpolation == "cubic" and n >= 4:
            from scipy.interpolate import CubicSpline
            return CubicSpline(xs, np.eye(n), bc_type="not-a-knot", axis=0, extrapolate=True)(s_eval)
        from scipy.interpolate import interp1d
        return interp1d(xs, np.eye(n), axis=0, kind="linear", fill_value="extrapolate",
                        assume_sorted=True)(s_eval)

    def cell_integrals(self, bounds: np.ndarray, idx: np.ndarray, n_gauss: int = 6) -> np.ndarray:
        """∫_{bounds[i]}^{bounds[i+1]} κ(s) ds as a map from site κ (n_cells × len(idx)); exact
        for the (piecewise-)cubic interpolant with n_gauss ≥ 2 per spline piece."""
        xg, wg = np.polynomial.legendre.leggauss(n_gauss)
        knots = np.union1d(np.asarray(bounds, float), self.s_sites[idx])
        out = np.zeros((len(bounds) - 1, len(idx)))
        for i in range(len(bounds) - 1):
            a, b = bounds[i], bounds[i + 1]
            pts = knots[(knots > a) & (knots < b)]
            edges = np.concatenate(([a], pts, [b]))
            for lo, hi in zip(edges[:-1], edges[1:]):
                sq = 0.5 * (hi - lo) * xg + 0.5 * (hi + lo)
                out[i] += 0.5 * (hi - lo) * (wg @ self.basis(sq, idx))
        return out

    def layout(self, valid: np.ndarray) -> Layout:
        key = int(self._weights[valid].sum())
        lay = self._layouts.get(key)
        if lay is None:
            lay = self._layouts[key] = Layout(self, valid)
        return lay

    # -- per measurement --------------------------------------------------------------------
    def sites(self, lam_nm: np.ndarray) -> Layout:
        """Eqs. (1)–(2) for the 24 wavelengths (grating order); returns the layout of the valid
        sites (``layout.ok`` False when fewer than ``min_sites``)."""
        x = self.x
        if np.isnan(lam_nm).any() or np.isinf(lam_nm).any():
            bad = ~np.isfinite(lam_nm)
            lam = self._lam_fix
            np.copyto(lam, lam_nm)
            lam[bad] = self.lam0[bad]
            valid = ~bad.reshape(3, self.n_sites).any(0)
            np.dot(self.M_lam, lam, out=x)
            x += self._c_lam
            self._x3[~valid] = 0.0
            np.copyto(self.valid_sites, valid)
            self.current = self.layout(valid)
        else:
            np.dot(self.M_lam, lam_nm, out=x)
            x += self._c_lam
            if self.current is not self.layout_full:
                self.valid_sites[:] = True
                self.current = self.layout_full
        return self.current

    def strains(self, lam_nm: np.ndarray) -> np.ndarray:
        """The 24 strains ε (into ``eps``); not needed by :meth:`sites` (folded into its map)."""
        np.subtract(lam_nm, self.lam0, out=self.eps)
        self.eps *= self._scale
        return self.eps

    def integrate(self, layout: Layout | None = None, psi_mid: np.ndarray | None = None) -> None:
        """Interpolate κ (step 3) and integrate the shape (15)–(16) into ``R``, ``r``.

        ``psi_mid`` (M,): twist angle ψ(s) = ∫₀ˢ u_z at the step midpoints (None: no torsion).
        With torsion the material frame is R = Q R_z(ψ) and Q' = Q (R_z(ψ) u)^ has no twist, so
        the same in-plane integration runs on the rotated curvature κ̃ = R_z(ψ) κ; ``R`` then
        holds Q (same tangent and centre line as the material frame)."""
        lay = layout or self.current
        km, w = self.kappa_mid, self._w
        np.dot(lay.W_mid, self.kappa_sites[lay.idx] if lay.n < self.n_sites else self.kappa_sites, out=km)
        if psi_mid is not None:                                              # κ̃ = R_z(ψ) κ
            c, s = np.cos(psi_mid), np.sin(psi_mid)
            kx = km[:, 0].copy()
            km[:, 0] = c * kx - s * km[:, 1]
            km[:, 1] = s * kx + c * km[:, 1]
        if self.compiled:                                                    # the same, one call
            E, R = self._E, self._Pa
            _integrate3(km, self.h, w, E.reshape(-1, 9), R.reshape(-1, 9), self._dr, self.r)
            self.R = R
            return
        np.multiply(km, self.h[:, None], out=w)                              # ω_j = h_j u_j
        ex = self._ex
        ex(w)                                                                # exp(h û), (16)
        b, c, th2 = ex.b, ex.c, ex.th2
        self.R = _prefix_product(self._E, self._Pa, self._Pb)               # R_j = Π exp
        dl = self._dr_loc                                                    # V(ω) e3 h, (15)
        np.multiply(w[:, ::-1], b[:, None], out=dl[:, :2])                # (b ωy, b ωx, ·)
        np.multiply(c, th2, out=dl[:, 2])
        np.subtract(self._h_sign, dl, out=dl)                                # (−b ωy, −b ωx, 1 − cθ²)
        dl *= self._h_neg                                                    # · h (b ωy, −b ωx, 1 − cθ²)
        np.einsum("jab,jb->ja", self.R[:-1], dl, out=self._dr)
        np.cumsum(self._dr, axis=0, out=self.r[1:])

    def kappa_at_nodes(self, layout: Layout | None = None) -> np.ndarray:
        lay = layout or self.current
        np.dot(lay.W_node, self.kappa_sites[lay.idx] if lay.n < self.n_sites else self.kappa_sites,
               out=self.kappa_nodes)
        return self.kappa_nodes

    def kappa_cov(self, calibration: bool = True, scale_cal: float = 1.0) -> np.ndarray:
        """Covariance (n_sites × 2 × 2) of [κx, κy] per site: wavelength noise, plus (with
        ``calibration``) the radius uncertainty σ_r at the current bending (see module doc)."""
        out = self._kcov
        np.copyto(out, self.kappa_cov_noise)
        if calibration:
            k = self.kappa_sites
            b = self._bcal                                                   # b_* = κx sin α − κy cos α
            np.multiply(k[:, 0:1], self._sa, out=b)
            b -= k[:, 1:2] * self._ca
            b *= b
            b *= self._sr2
            if scale_cal != 1.0:
                b *= scale_cal
            out += np.einsum("kai,ki,kbi->kab", self._Ai2, b, self._Ai2)
        return out

    # -- forward model (tests, plants, calibration) -----------------------------------------
    def strains_from_curvature(self, kappa_sites: np.ndarray, eps0=0.0, radii: np.ndarray | None = None) -> np.ndarray:
        """The 24 strains of eq. (1') for site curvatures (n × 2), common mode ε0 (n or scalar)."""
        k = np.asarray(kappa_sites, float)
        r = self.radii if radii is None else np.asarray(radii, float)
        e = r * (np.outer(self._sa, k[:, 0]) - np.outer(self._ca, k[:, 1]))  # (3, n)
        e = e + np.broadcast_to(np.asarray(eps0, float), (self.n_sites,))[None, :]
        return e.reshape(-1)

    def wavelengths_from_curvature(self, kappa_sites: np.ndarray, eps0=0.0, radii=None) -> np.ndarray:
        return wavelength_from_strain(self.strains_from_curvature(kappa_sites, eps0, radii),
                                      self.lam0, self.p_e)

    def tip(self) -> np.ndarray:
        return self.r[-1]

    def polar(self) -> tuple[np.ndarray, np.ndarray]:
        """(‖κ(s_k)‖, φ(s_k)) of the last measurement, eq. (2)."""
        return curvature_polar(self.kappa_sites)


def _as_list(v: Any, n: int, name: str) -> np.ndarray:
    a = np.atleast_1d(np.asarray(v, float))
    if a.size == 1:
        return np.full(n, float(a[0]))
    if a.size != n:
        raise ValueError(f"{name}: 1 or {n} values")
    return a.copy()


def per_site(v: float | Sequence[float], n: int, name: str = "value") -> np.ndarray:
    """A scalar or an n-list as an n-array."""
    return _as_list(v, n, name)

