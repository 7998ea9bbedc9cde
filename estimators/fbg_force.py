r"""FBG tip-force estimators of a tendon-driven continuum manipulator: rigid-link model (eqs. 3–14)
and Cosserat model (eqs. 15–21) of Khan, Denasi, Roesthuis, Misra et al.

Both start from the FBG shape pipeline of :mod:`.fbg_shape` (wavelength → strain → site
curvature κ(s_k) with the common mode ε0 removed, eqs. 1–2) and solve a stack of moment
balances for the tip force F_ext (3-D, acting ON the robot at the tip, base axes). Conventions:

* local curvature κ = [κx, κy] = rotation rate u of the cross-section (u = [κx, κy, 0], no
  torsion), bending direction φ (towards the centre of curvature): see :mod:`.fbg_shape`;
* m(s) is the moment the distal part exerts on the proximal part across the section at s;
  for a straight rod with F = +x at the tip, m(s) = (L − s) F e_y and κy > 0;
* **actuation** (eqs. 5–7): tendon i at offset p_i = ρ_i [cos β_i, sin β_i, 0] (local), tension
  T_i = τ_i / r_p (τ_i: the motor torque after the gear from the CiA 402 drive, N·m; r_p: pulley
  radius; τ_i > 0 pulls tendon i). For tendons routed through guides at constant offset and
  terminated at the tip (the setup: 20 guides, 10 mm apart) the tendon loads reduce, for the
  backbone, to a moment that is constant in the **local** frame (a follower moment)

      m_ac = Σ_i T_i (e3 × p_i) = Σ_i T_i ρ_i [−sin β_i, cos β_i, 0]ᵀ                     (5)–(7)

  plus an axial compression, which produces no bending moment and lands in ε0. (The paper's
  eq. 7 applies m_ac at the tip through J_m; for bending in one plane both are the same moment.)
  Pulling tendon 1 (β = 0) bends the rod towards +x. Tendon path curvature terms O(ρκ) and
  tendon friction are neglected (by the plant too).

Rigid-link model (Sec. III). n joints at the centres c_i of n equal cells [b_{i−1}, b_i]
(default n = 8: the sensor sites). Each joint bends by the rotation vector

      θ_i = ∫_{b_{i−1}}^{b_i} κ(s) ds,   q_θ,i = ‖θ_i‖,   q_φ,i = atan2(−θ_x,i, θ_y,i)       (9)–(11)

(the vector form of eqs. 9–11: Δθ over the half-intervals either side of the joint; equal to
the paper's ∫‖κ‖ when the bending direction is constant over the cell), so that

      R_i^{i−1} = R_z(q_φ,i) R_y(q_θ,i) R_z(−q_φ,i) = exp(θ̂_i)                          (3)

Link i runs from joint i to joint i+1 (base link 0 from s = 0 to c_1, last link to the tip).
Elastic joints, eq. (4) per bending axis: τ_i = K_θ,i θ_i (2 components in the joint's mid
frame R_{i−1} exp(θ̂_i/2), the bisecting cross-section; the component along the bending axis is
the paper's τ_i = K_θ,i q_θ,i, the perpendicular one is 0 and still constrains F). With the
follower actuation moment, eq. (7) gives τ_ac,i = m_ac (the same in every joint frame) and

      τ_ext = K_θ θ − τ_ac = J_cpᵀ F_ext,   (J_cpᵀ F)_i = E R_mid,iᵀ ((p_tip − p_i) × F)     (12)–(13)

with E = [I₂ 0] (bending rows; the torsion row is not measured). Eq. (14): F_ext = (J_cpᵀ)⁺ τ_ext
as a weighted, slightly regularised least squares (below). K_θ,i = EI/ℓ_i by default (ℓ_i the
cell length), or calibrated (:mod:`.fbg_calibration`).

Cosserat model (Sec. IV). Shape R(s), r(s) from eqs. (15)–(16) (:class:`FbgShape.integrate`),
constitutive law (17) with K = diag(EI, EI, ·) and the actuated free curvature u* = K⁻¹ m_ac
(the curvature "when no external force is applied"), equilibrium (18)–(19) with the tip load
f(σ) = F δ(σ − L), so m(s) − R m_ac = (r(L) − r(s)) × F and

      E Rᵀ(s) (Δr(s) × F) = E K (u(s) − u*(s)),   Δr(s) = r(L) − r(s)                       (20)–(21)

(the paper writes Δu = u* − u with the opposite orientation of u). Eq. (20) holds at every s;
one s alone leaves F's component along Δr(s) unobserved (the skew matrix has rank 2), so the
rows are **stacked at the sensor sites s_k**, where u(s_k) is measured directly (no
interpolation), and solved together (the paper's pseudo-inverse of the stack).

Least squares (both models). Rows A F = b (2 per joint / site) are weighted with W = diag of the
rows' wavelength-noise variance (precomputed), and a weak prior N(0, σ_F²) (``force_prior_std_N``,
default 1 N) regularises the direction the shape does not observe (F along a straight rod):

      F = P b,   P = (Aᵀ W A + σ_F⁻² I)⁻¹ Aᵀ W                                             (14), (20)

Covariance by linearisation, Σ_F = G Σ_κ Gᵀ + G_T Σ_T G_Tᵀ + σ_K² (P K q)(P K q)ᵀ, where
Σ_κ (per site, 2×2) is wavelength noise (constant) + radius calibration (Table I σ_r, at the
current bending), Σ_T the tension noise (``tendons.tension_std_N``), σ_K the relative stiffness
uncertainty. G = ∂F/∂κ(s_k) = P (∂b/∂κ − ∂(A F)/∂κ) is the full first-order derivative through
the shape: a curvature change at s rotates everything distal of s, which moves the lever arms
and rotates the frames the rows are resolved in (``covariance: full``, the default); with
``covariance: direct`` only ∂b/∂κ is kept (cheaper; the geometric part is O(F L²/EI) of it).

Output: a force-only :class:`GaussianWrench` in frame ``tip`` (origin at the tip, base axes,
``on_robot``), a :class:`ContactEstimate` from :mod:`.contact` (P_C along the estimated
direction, or along ``contact.direction``), and ``extra``: the site curvatures, ε0, the tip
position and (when ``shape_stream`` is set) the ``fbg/shape`` stream's codec arguments. Arrays
in ``extra`` are workspace views, valid until the next ``step``.

``python -m gatewayd.estimators.fbg_force`` prints step times.
"""
from __future__ import annotations

import math
from typing import Any, ClassVar, Literal, Mapping, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .base import ON_ROBOT, ContactEstimate, Estimator, EstimatorOutput, GaussianWrench, SetupContext
from .contact import ContactDetector, ContactParams
from .fbg_shape import FbgShape, Layout, ShapeParams, exp_so3_xy, per_site, _prefix_product

__all__ = ["EI_DEFAULT", "TendonParams", "FbgForceParams", "RigidLinkParams", "CosseratParams",
           "RigidLinkForceEstimator", "CosseratForceEstimator", "tendon_moment_matrix",
           "rigid_chain", "measure_step_time", "TIP_FRAME"]

EI_DEFAULT = 0.04          # N·m²: PEEK backbone + silicone sheath + tendons (effective)
TIP_FRAME = "tip"          # origin at the tip, base axes


class TendonParams(BaseModel):
    """Tendon geometry and the tension measurement (T_i = τ_i / pulley_radius_m)."""

    model_config = ConfigDict(extra="forbid")

    joint_names: list[str] = Field(default_factory=lambda: [f"tendon{i + 1}" for i in range(4)])
    offset_mm: float | list[float] = 4.0                    # ρ_i: distance from the centre
    angles_deg: list[float] = Field(default_factory=lambda: [0.0, 90.0, 180.0, 270.0])  # β_i
    pulley_radius_m: float = Field(0.005, gt=0.0)           # r_p: T = τ / r_p
    tension_std_N: float | list[float] = 0.02               # 1σ of each T_i (covariance)
    filter_s: float = Field(0.0, ge=0.0)                    # first-order low-pass on T (0: off)

    @model_validator(mode="after")
    def _check(self):
        n = len(self.joint_names)
        if n == 0 or len(set(self.joint_names)) != n:
            raise ValueError("joint_names: distinct names, at least one")
        if len(self.angles_deg) != n:
            raise ValueError("angles_deg: one per tendon")
        for key in ("offset_mm", "tension_std_N"):
            v = getattr(self, key)
            if isinstance(v, list) and len(v) != n:
                raise ValueError(f"{key}: a number or one per tendon")
        return self


def tendon_moment_matrix(tp: TendonParams) -> np.ndarray:
    """M_T (2 × n_tendons): m_ac = M_T T, the local bending moment of tensions T (eq. 5–7)."""
    n = len(tp.joint_names)
    rho = per_site(tp.offset_mm, n, "offset_mm") * 1e-3
    beta = np.deg2rad(np.array(tp.angles_deg, float))
    return np.vstack([-rho * np.sin(beta), rho * np.cos(beta)])


class FbgForceParams(ShapeParams):
    """Shared parameters of both force estimators (plus all of :class:`ShapeParams`)."""

    EI: float | list[float] = EI_DEFAULT                    # N·m²: scalar or one per site
    stiffness_rel_std: float = Field(0.0, ge=0.0)           # σ_K: relative stiffness uncertainty
    tendons: TendonParams | None = Field(default_factory=TendonParams)   # None: no actuation input
    frame: str = TIP_FRAME
    calibration_cov: bool = True                            # include σ_r (Table I) in Σ_F
    force_prior_std_N: float = Field(1.0, gt=0.0)           # σ_F of the weak prior, eq. (14)
    covariance: Literal["full", "direct"] = "full"
    shape_stream: str | None = None                         # e.g. "fbg/shape": publish the shape
    shape_every: int = Field(1, ge=1)                       # publish every n-th step
    contact: ContactParams = Field(default_factory=ContactParams)

    @model_validator(mode="after")
    def _check_ei(self):
        n = len(self.sites_m) if self.sites_m is not None else 8
        v = self.EI
        if isinstance(v, list) and len(v) != n:
            raise ValueError(f"EI: a number or {n} values (one per site)")
        if any(x <= 0 for x in (v if isinstance(v, list) else [v])):
            raise ValueError("EI: values must be > 0")
        return self


class RigidLinkParams(FbgForceParams):
    n_links: int = Field(8, ge=2, le=64)                    # joints at the centres of n cells
    K_theta: list[float] | None = None                      # N·m/rad per joint; None: EI/ℓ_i

    @model_validator(mode="after")
    def _check_k(self):
        if self.K_theta is not None and (len(self.K_theta) != self.n_links or min(self.K_theta) <= 0):
            raise ValueError("K_theta: n_links positive values")
        return self


class CosseratParams(FbgForceParams):
    shape_stream: str | None = "fbg/shape"


# ------------------------------------------------------------------------------------------------
# Small fast helpers
# ------------------------------------------------------------------------------------------------
def _skew_into(v: np.ndarray, out: np.ndarray) -> np.ndarray:
    """out[j] = v̂_j (v: n×3) — out must be zero off the six skew entries."""
    out[:, 0, 1] = -v[:, 2]
    out[:, 0, 2] = v[:, 1]
    out[:, 1, 0] = v[:, 2]
    out[:, 1, 2] = -v[:, 0]
    out[:, 2, 0] = -v[:, 1]
    out[:, 2, 1] = v[:, 0]
    return out


def _skew3(v) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def _inv3_sym(N: np.ndarray) -> np.ndarray:
    (a, b, c), (_, d, e), (_, _, f) = N.tolist()
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    det = a * A + b * B + c * C
    D = a * f - c * c
    E = b * c - a * e
    F_ = a * d - b * b
    inv = 1.0 / det
    return np.array([[A * inv, B * inv, C * inv], [B * inv, D * inv, E * inv], [C * inv, E * inv, F_ * inv]])


def rigid_chain(theta: np.ndarray, c: np.ndarray, L: float):
    """Forward kinematics of the rigid-link chain (eq. 3): joints at arc lengths c (n,), joint
    rotation vectors θ (n × 2, local). Returns (R_mid (n,3,3), R_after (n,3,3), p_joints (n,3),
    p_tip (3,)). Reference (allocating) version of the estimator's workspace code."""
    n = len(c)
    H = exp_so3_xy(0.5 * np.asarray(theta, float))
    S = np.repeat(H, 2, axis=0)
    P = np.empty((2 * n, 3, 3))
    R = P.copy()
    for k in range(2 * n):
        P[k] = S[k] if k == 0 else P[k - 1] @ S[k]
    Rmid, Raft = P[0::2], P[1::2]
    ell = np.diff(np.concatenate((c, [L])))
    p = np.zeros((n + 1, 3))
    p[0] = [0.0, 0.0, c[0]]
    p[1:] = p[0] + np.cumsum(ell[:, None] * Raft[:, :, 2], axis=0)
    del R
    return Rmid, Raft, p[:n], p[n]


# ------------------------------------------------------------------------------------------------
# Base estimator
# ------------------------------------------------------------------------------------------------
class _FbgForceEstimator(Estimator):
    inputs: ClassVar[tuple[str, ...]] = ("gratings", "joints")
    params_model: ClassVar[type[Any] | None] = FbgForceParams
    convention: ClassVar[str] = ON_ROBOT
    model_name: ClassVar[str] = ""

    def __init__(self, name: str, params: FbgForceParams | None = None,
                 joint_names: Sequence[str] | None = None):
        super().__init__(name)
        p = params if params is not None else self.params_model()
        self.params = p
        self.frame = p.frame
        self.shape = FbgShape(ShapeParams.model_validate(
            {k: getattr(p, k) for k in ShapeParams.model_fields}))
        sh = self.shape
        self.L = sh.L
        self.EI_sites = per_site(p.EI, sh.n_sites, "EI")
        # tendons / actuation
        tp = p.tendons
        if tp is not None:
            self.M_T = tendon_moment_matrix(tp)
            self.n_tendons = len(tp.joint_names)
            self.tension_std = per_site(tp.tension_std_N, self.n_tendons, "tension_std_N")
            self._inv_rp = 1.0 / tp.pulley_radius_m
            self.inputs = ("gratings", "joints")
            if joint_names:
                missing = [n for n in tp.joint_names if n not in joint_names]
                if missing:
                    raise ValueError(f"tendons.joint_names: {missing} not among the setup's joints "
                                     f"{list(joint_names)}")
        else:
            self.M_T = np.zeros((2, 0))
            self.n_tendons = 0
            self.tension_std = np.zeros(0)
            self._inv_rp = 0.0
            self.inputs = ("gratings",)
        self.tension = np.zeros(self.n_tendons)
        self.m_ac = np.zeros(2)
        self._tidx: np.ndarray | None | bool = False      # False: not resolved yet
        self._gidx: np.ndarray | None | bool = False
        self._lam = np.zeros(sh.n_gratings)
        self._t_last = math.nan
        # outputs
        self.F = np.zeros(3)
        self.cov = np.eye(3) * p.force_prior_std_N ** 2
        self.detector = ContactDetector.from_params(p.contact)
        self._prior = 1.0 / p.force_prior_std_N ** 2
        self._full = p.covariance == "full"
        self._shape_every = p.shape_every
        self._n_steps = 0
        self.shape_stream = p.shape_stream
        self._last_ok = False

    # -- plugin interface -------------------------------------------------------------------
    @classmethod
    def from_config(cls, name: str, params: Any, setup: SetupContext) -> "_FbgForceEstimator":
        if isinstance(params, Mapping) or params is None:
            params = cls.params_model.model_validate(params or {})
        return cls(name, params, joint_names=setup.joint_names or None)

    @classmethod
    def default(cls, name: str | None = None, **overrides: Any) -> "_FbgForceEstimator":
        return cls(name or cls.model_name, cls.params_model.model_validate(overrides))

    def extra_streams(self) -> dict[str, Any]:
        if not self.shape_stream:
            return {}
        from gatewayd.codec import ShapeCodec
        return {self.shape_stream: ShapeCodec(self.shape.M + 1)}

    def reset(self) -> None:
        self.detector.reset()
        self._t_last = math.nan

    # -- inputs -----------------------------------------------------------------------------
    def _resolve_gratings(self, names: Sequence[str] | None) -> None:
        want = self.shape.grating_names
        if not names or list(names) == want:
            self._gidx = None
            return
        pos = {n: i for i, n in enumerate(names)}
        self._gidx = np.array([pos.get(n, -1) for n in want])
        self._gmissing = self._gidx < 0
        self._gidx[self._gmissing] = 0

    def _resolve_tendons(self, names: Sequence[str] | None) -> None:
        want = self.params.tendons.joint_names
        if not names:
            self._tidx = np.arange(self.n_tendons)
            return
        names = list(names)
        missing = [n for n in want if n not in names]
        if missing:
            raise ValueError(f"{self.name}: tendon joints {missing} not in the joints group {names}")
        self._tidx = np.array([names.index(n) for n in want])

    def _read(self, t: float, inputs: Mapping[str, Any]) -> np.ndarray:
        g = inputs["gratings"]
        lam = g["wavelength"]
        if self._gidx is False:
            self._resolve_gratings(getattr(g, "names", None))
        if self._gidx is not None:
            np.take(np.asarray(lam, float), self._gidx, out=self._lam)
            if self._gmissing.any():
                self._lam[self._gmissing] = math.nan
            lam = self._lam
        elif type(lam) is not np.ndarray or lam.dtype != np.float64:
            lam = np.asarray(lam, float)
        if self.n_tendons:
            j = inputs.get("joints")
            if j is not None:
                if self._tidx is False:
                    self._resolve_tendons(getattr(j, "names", None))
                T = np.take(j["tau"], self._tidx) * self._inv_rp          # T_i = τ_i / r_p
                tau_f = self.params.tendons.filter_s
                if tau_f > 0.0 and t - self._t_last < 10 * tau_f:
                    a = min(1.0, (t - self._t_last) / tau_f) if t > self._t_last else 0.0
                    self.tension += a * (T - self.tension)
                else:
                    self.tension[:] = T
                np.dot(self.M_T, self.tension, out=self.m_ac)              # m_ac, (5)–(7)
        self._t_last = t
        return lam

    # -- least squares and covariance ---------------------------------------------------------
    def _lsq(self, A: np.ndarray, b: np.ndarray, w: np.ndarray) -> None:
        """F = P b with P = (AᵀWA + σ_F⁻²I)⁻¹AᵀW (rows flattened), eq. (14)/(20)."""
        AW = self._AW
        np.multiply(A, w[:, None], out=AW)
        N = AW.T @ A
        N[0, 0] += self._prior
        N[1, 1] += self._prior
        N[2, 2] += self._prior
        np.dot(_inv3_sym(N), AW.T, out=self._P)
        np.dot(self._P, b, out=self.F)

    def _covariance(self, G: np.ndarray, nv: int, Kq: np.ndarray) -> np.ndarray:
        """Σ_F from G = ∂F/∂κ_sites (3 × 2nv, site-major), tensions and stiffness."""
        p = self.params
        kc = self.shape.kappa_cov(calibration=p.calibration_cov)
        lay = self.shape.current
        Gk = G.reshape(3, nv, 2)
        Sk = kc[lay.idx] if nv < self.shape.n_sites else kc
        cov = np.einsum("akb,kbc,dkc->ad", Gk, Sk, Gk)
        if self.n_tendons:
            # ∂b/∂T = −M_T in every row block → ∂F/∂T = −(Σ_blocks P_block) M_T
            Ps = self._P.reshape(3, -1, 2).sum(1)
            GT = Ps @ self.M_T
            cov += (GT * self.tension_std ** 2) @ GT.T
        if p.stiffness_rel_std > 0.0:
            fK = self._P @ Kq
            cov += (p.stiffness_rel_std ** 2) * np.outer(fK, fK)
        return cov

    def _solve(self, lay: Layout) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- step -------------------------------------------------------------------------------
    def step(self, t: float, inputs: Mapping[str, Any], valid: bool) -> EstimatorOutput:
        lam = self._read(t, inputs)
        lay = self.shape.sites(lam)                                        # (1)–(2)
        ok = lay.ok
        publish = bool(self.shape_stream) and (self._n_steps % self._shape_every == 0)
        self._n_steps += 1
        if ok:
            self._solve(lay)
            self._last_ok = True
            if publish and not self._shape_done:
                self.shape.integrate(lay)
                self._shape_done = True
        ok_all = ok and valid
        F = self.F.copy()
        cov = self.cov.copy()
        w = GaussianWrench(t, self.frame, ON_ROBOT, F, None, cov, ok_all)
        c = self.detector.update(F, cov, ok_all)
        extra: dict[str, Any] = {"kappa": self.shape.kappa_sites, "eps0": self.shape.eps0,
                                 "tip": self.shape.r[-1] if self._shape_done else None,
                                 "sites_valid": self.shape.valid_sites}
        if publish:
            extra["streams"] = {self.shape_stream: {
                "t": t, "s": self.shape.s_nodes, "points": self.shape.r,
                "kappa": self.shape.kappa_at_nodes(lay), "valid": ok_all}}
        return EstimatorOutput(wrench=w, contact=c, extra=extra)


# ------------------------------------------------------------------------------------------------
# Rigid-link model, eqs. (3)–(14)
# ------------------------------------------------------------------------------------------------
class RigidLinkForceEstimator(_FbgForceEstimator):
    """Tip force from the rigid-link model (eqs. 3–14); see the module docstring."""

    params_model: ClassVar[type[Any] | None] = RigidLinkParams
    model_name: ClassVar[str] = "fbg_rigid"

    def __init__(self, name: str, params: RigidLinkParams | None = None,
                 joint_names: Sequence[str] | None = None):
        super().__init__(name, params, joint_names)
        p: RigidLinkParams = self.params
        n = self.n = p.n_links
        L = self.L
        self.bounds = np.linspace(0.0, L, n + 1)                          # cell bounds b_i
        self.c = 0.5 * (self.bounds[:-1] + self.bounds[1:])               # joints at cell centres
        ell_cell = np.diff(self.bounds)
        if p.K_theta is not None:
            self.K_theta = np.array(p.K_theta, float)
        else:
            EI_j = np.interp(self.c, self.shape.s_sites, self.EI_sites)
            self.K_theta = EI_j / ell_cell                                # K_θ,i = EI/ℓ_i, (4)
        self.ell = np.diff(np.concatenate((self.c, [L])))                 # link i: joint i → i+1 / tip
        self.ell0 = float(self.c[0])                                      # base link
        # workspace
        self.theta = np.zeros((n, 2))
        self._half = np.zeros((n, 2))
        self._S = np.zeros((2 * n, 3, 3))
        self._Pa = np.zeros((2 * n, 3, 3))
        self._Pb = np.zeros((2 * n, 3, 3))
        self.p = np.zeros((n + 1, 3))                                     # joints 1..n, tip
        self.p[0, 2] = self.ell0
        self._d = np.zeros((n, 3))
        self._dp = np.zeros((n, 3))
        self._A = np.zeros((n, 2, 3))
        self._A2 = self._A.reshape(2 * n, 3)
        self._b = np.zeros((n, 2))
        self._b1 = self._b.reshape(2 * n)
        self._AW = np.zeros((2 * n, 3))
        self._P = np.zeros((3, 2 * n))
        self._sk_c = np.zeros((n, 3, 3))
        self._sk_d = np.zeros((n, 3, 3))
        self._shape_done = False
        self.q_theta = np.zeros(n)
        self.q_phi = np.zeros(n)

    def _layout_data(self, lay: Layout) -> dict:
        d = lay.cache.get(self)
        if d is None:
            sh = self.shape
            n, nv = self.n, lay.n
            C = sh.cell_integrals(self.bounds, lay.idx)                     # θ_i = C κ, (9)–(11)
            Cx = np.zeros((n, 2, nv, 2))
            Cx[:, 0, :, 0] = C
            Cx[:, 1, :, 1] = C
            Cx = Cx.reshape(n, 2, 2 * nv)
            KCx = self.K_theta[:, None, None] * Cx                         # ∂τ/∂κ, (4)
            # row weights: inverse wavelength-noise variance of τ_i (diagonal of K C Σ Cᵀ K)
            Sk = sh.kappa_cov_noise[lay.idx]
            S = np.zeros((2 * nv, 2 * nv))
            for j in range(nv):
                S[2 * j:2 * j + 2, 2 * j:2 * j + 2] = Sk[j]
            KC2 = KCx.reshape(2 * n, 2 * nv)
            var = np.einsum("ij,jk,ik->i", KC2, S, KC2)
            w = 1.0 / np.maximum(var, 1e-30 + 1e-12 * var.max())
            d = lay.cache[self] = {"C": C, "Cx": Cx, "KCx": KCx, "w": w}
        return d

    def _solve(self, lay: Layout) -> None:
        sh = self.shape
        d = self._layout_data(lay)
        n = self.n
        kv = sh.kappa_sites[lay.idx] if lay.n < sh.n_sites else sh.kappa_sites
        theta = self.theta
        np.dot(d["C"], kv, out=theta)                                      # (9)–(11)
        # (3): R_i^{i−1} = exp(θ̂_i) = exp(θ̂_i/2)²; the scan gives mid frames and link frames
        np.multiply(theta, 0.5, out=self._half)
        H = exp_so3_xy(self._half)
        S = self._S
        S[0::2] = H
        S[1::2] = H
        P = _prefix_product(S, self._Pa, self._Pb)
        Rmid, Raft = P[0::2], P[1::2]
        dvec = self._d
        np.multiply(Raft[:, :, 2], self.ell[:, None], out=dvec)            # link vectors
        np.cumsum(dvec, axis=0, out=self.p[1:])
        self.p[1:] += self.p[0]
        tip = self.p[n]
        dp = self._dp
        np.subtract(tip, self.p[:n], out=dp)                               # r_F(s_i) = p_tip − p_i
        # (13): (J_cpᵀ F)_i,c = (R_mid,i e_c × Δp_i) · F
        RmT2 = Rmid.transpose(0, 2, 1)[:, :2, :]                           # (n, 2, 3): axes x, y
        A = self._A
        a0, a1, a2 = RmT2[:, :, 0], RmT2[:, :, 1], RmT2[:, :, 2]
        d0, d1, d2 = dp[:, 0:1], dp[:, 1:2], dp[:, 2:3]
        np.subtract(a1 * d2, a2 * d1, out=A[:, :, 0])
        np.subtract(a2 * d0, a0 * d2, out=A[:, :, 1])
        np.subtract(a0 * d1, a1 * d0, out=A[:, :, 2])
        # (12): τ_ext = K_θ θ − τ_ac
        b = self._b
        np.multiply(theta, self.K_theta[:, None], out=b)
        b -= self.m_ac
        self._lsq(self._A2, self._b1, d["w"])                              # (14)
        F = self.F
        if self._full:
            # ∂(A F)/∂κ through the chain: world rotation w_j = R_mid,j δθ_j of joint j moves
            # everything distal (module docstring)
            Cx = d["Cx"]
            wj = np.matmul(Rmid[:, :, :2], Cx)                             # (n, 3, X)
            Om = np.cumsum(wj, axis=0)                                     # frames after joint j
            Omid = Om - 0.5 * wj
            inc = np.matmul(_skew_into(dvec, self._sk_d), Om)              # −δ(link j) = d̂ Ω
            dps = np.cumsum(inc, axis=0)                                   # −δp of joints 2.., tip
            ddp = np.empty_like(dps)                                       # −δΔp_j
            ddp[0] = dps[-1]
            np.subtract(dps[-1], dps[:-1], out=ddp[1:])
            cvec = np.cross(dp, F)                                         # Δp × F
            T = np.matmul(_skew_into(cvec, self._sk_c), Omid)              # c × Ω_mid
            T += np.matmul(_skew3(F), ddp)                                 # δΔp × F = F̂ (−δΔp)
            D = np.matmul(RmT2, T)                                         # (n, 2, X)
            Gm = (d["KCx"] - D).reshape(2 * n, -1)
        else:
            Gm = d["KCx"].reshape(2 * n, -1)
        G = self._P @ Gm
        self.cov = self._covariance(G, lay.n, self._b1 + np.tile(self.m_ac, n))
        # paper's joint angles (diagnostics): q_θ = ‖θ_i‖, q_φ = atan2(−θx, θy)
        np.hypot(theta[:, 0], theta[:, 1], out=self.q_theta)
        np.arctan2(-theta[:, 0], theta[:, 1], out=self.q_phi)
        self.tip_chain = tip
        self._shape_done = False


# ------------------------------------------------------------------------------------------------
# Cosserat model, eqs. (15)–(21)
# ------------------------------------------------------------------------------------------------
class CosseratForceEstimator(_FbgForceEstimator):
    """Tip force from the Cosserat model (eqs. 15–21); see the module docstring."""

    params_model: ClassVar[type[Any] | None] = CosseratParams
    model_name: ClassVar[str] = "fbg_cosserat"

    def __init__(self, name: str, params: CosseratParams | None = None,
                 joint_names: Sequence[str] | None = None):
        super().__init__(name, params, joint_names)
        sh = self.shape
        n = sh.n_sites
        M = sh.M
        self._A = np.zeros((n, 2, 3))
        self._b = np.zeros((n, 2))
        self._AW = np.zeros((2 * n, 3))
        self._P = np.zeros((3, 2 * n))
        self._dr_site = np.zeros((n, 3))
        self._sk_r = np.zeros((M, 3, 3))
        self._sk_c = np.zeros((n, 3, 3))
        self._shape_done = True
        self.u_star = self.m_ac / self.EI_sites.mean()

    def _layout_data(self, lay: Layout) -> dict:
        d = lay.cache.get(self)
        if d is None:
            sh = self.shape
            nv, M = lay.n, sh.M
            EI = self.EI_sites[lay.idx]
            X = 2 * nv
            Wx = np.zeros((M, 2, nv, 2))                                  # ∂ω_j/∂κ = h_j W_mid
            Wx[:, 0, :, 0] = lay.W_mid * sh.h[:, None]
            Wx[:, 1, :, 1] = lay.W_mid * sh.h[:, None]
            Wx = Wx.reshape(M, 2, X)
            dB = np.zeros((nv, 2, nv, 2))                                  # ∂b/∂κ = EI_k I
            for j in range(nv):
                dB[j, :, j, :] = EI[j] * np.eye(2)
            Sk = sh.kappa_cov_noise[lay.idx]
            var = (EI[:, None] ** 2) * np.stack([Sk[:, 0, 0], Sk[:, 1, 1]], 1)
            w = 1.0 / np.maximum(var.reshape(-1), 1e-30)
            d = lay.cache[self] = {"Wx": Wx, "dB": dB.reshape(nv, 2, X), "EI": EI,
                                   "nodes": sh.site_nodes[lay.idx], "w": w,
                                   "A": np.zeros((nv, 2, 3)), "b": np.zeros((nv, 2)),
                                   "AW": np.zeros((2 * nv, 3)), "P": np.zeros((3, 2 * nv)),
                                   "dr": np.zeros((nv, 3))}
        return d

    def _solve(self, lay: Layout) -> None:
        sh = self.shape
        d = self._layout_data(lay)
        sh.integrate(lay)                                                  # (15)–(16)
        R, r = sh.R, sh.r
        nodes = d["nodes"]
        kv = sh.kappa_sites[lay.idx] if lay.n < sh.n_sites else sh.kappa_sites
        Rk = R[nodes]
        dr = d["dr"]
        np.subtract(r[-1], r[nodes], out=dr)                               # Δr(s_k), (21)
        RkT2 = Rk.transpose(0, 2, 1)[:, :2, :]
        A = d["A"]
        a0, a1, a2 = RkT2[:, :, 0], RkT2[:, :, 1], RkT2[:, :, 2]
        d0, d1, d2 = dr[:, 0:1], dr[:, 1:2], dr[:, 2:3]
        np.subtract(a1 * d2, a2 * d1, out=A[:, :, 0])                      # E Rᵀ Δr̂ … as rows
        np.subtract(a2 * d0, a0 * d2, out=A[:, :, 1])
        np.subtract(a0 * d1, a1 * d0, out=A[:, :, 2])
        b = d["b"]
        np.multiply(kv, d["EI"][:, None], out=b)                           # E K u(s_k), (17)
        b -= self.m_ac                                                     # − E K u* = − m_ac
        self._AW, self._P = d["AW"], d["P"]
        nrow = 2 * lay.n
        self._lsq(A.reshape(nrow, 3), b.reshape(nrow), d["w"])             # (20), stacked
        F = self.F
        if self._full:
            Wx = d["Wx"]
            Rbar = R[:-1, :, :2] + R[1:, :, :2]
            wj = np.matmul(Rbar, Wx)
            wj *= 0.5                                                      # world δ-rotation, step j
            Om = np.zeros((sh.M + 1,) + wj.shape[1:])
            np.cumsum(wj, axis=0, out=Om[1:])                              # Ω at the nodes
            Ostep = Om[:-1] + 0.5 * wj
            dsteps = np.matmul(_skew_into(sh._dr, self._sk_r), Ostep)      # −δ(Δr_j)
            dr_n = np.zeros_like(Om)
            np.cumsum(dsteps, axis=0, out=dr_n[1:])                        # −δr at the nodes
            ddr = dr_n[-1] - dr_n[nodes]                                   # −δΔr_k
            cvec = np.cross(dr, F)
            T = np.matmul(_skew_into(cvec, self._sk_c[:lay.n]), Om[nodes])  # c × Ω_k
            T += np.matmul(_skew3(F), ddr)                                 # δΔr × F
            D = np.matmul(RkT2, T)
            Gm = (d["dB"] - D).reshape(nrow, -1)
        else:
            Gm = d["dB"].reshape(nrow, -1)
        G = self._P @ Gm
        self.cov = self._covariance(G, lay.n, b.reshape(nrow) + np.tile(self.m_ac, lay.n))
        self.u_star = self.m_ac / d["EI"].mean()
        self._shape_done = True


# ------------------------------------------------------------------------------------------------
# Micro-benchmark
# ------------------------------------------------------------------------------------------------
def measure_step_time(cls, samples: Sequence[tuple[np.ndarray, np.ndarray]], n_steps: int = 5000,
                      batch: int = 250, clock: Any = None, **params: Any) -> np.ndarray:
    """Per-step times (µs, one mean per batch) of ``cls.default(**params)`` cycling over
    ``samples`` [(wavelengths (24,), tau (4,)), …]. First batch (warm-up) dropped."""
    import time
    est = cls.default(**params)
    g = {"wavelength": samples[0][0]}
    j = {"tau": samples[0][1]}
    inputs = {"gratings": g, "joints": j}
    clock = clock or time.perf_counter
    step = est.step
    ns = len(samples)
    means = []
    k = 0
    for _ in range(0, n_steps, batch):
        t0 = clock()
        for _ in range(batch):
            lam, tau = samples[k % ns]
            g["wavelength"] = lam
            j["tau"] = tau
            step(k * 1e-3, inputs, True)
            k += 1
        means.append((clock() - t0) / batch)
    return np.array(means[1:]) * 1e6


if __name__ == "__main__":  # pragma: no cover
    rng = np.random.default_rng(0)
    sh = FbgShape()
    samples = []
    for _ in range(64):
        kap = np.outer(np.linspace(1.0, 0.1, 8), rng.normal(0, 0.5, 2))
        samples.append((sh.wavelengths_from_curvature(kap, 1e-5), np.array([0.03, 0.005, 0.005, 0.005])))
    for cls, target in ((RigidLinkForceEstimator, 100), (CosseratForceEstimator, 500)):
        for cov in ("full", "direct"):
            us = measure_step_time(cls, samples, covariance=cov)
            print(f"{cls.__name__:26s} covariance={cov:6s}: median {np.median(us):6.1f} µs, "
                  f"best batch {us.min():6.1f} µs (target ≤ {target} µs)")
