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

Torsion (not in the paper): K = diag(EI, EI, GJ), u_z = tᵀ m_F / GJ with m_F(s) = Δr(s) × F, so a
force with a moment about the tangent twists the rod by ψ(s) = ∫₀ˢ u_z. The fibres measure κ in the
material frame R = Q R_z(ψ), Q the twist-free frame of the integrated shape, and (20) becomes
E Qᵀ(Δr × F) = R_z(ψ)(E K u − m_ac). ψ(F) by ``twist_iterations`` fixed-point passes (same rows,
so one product F = P b each); ``twist_shape`` also re-integrates the shape with κ̃ = R_z(ψ) κ
(changes F by < 0.01 %). The rigid-link model has no twist.

Least squares (both models). Rows A F = b (2 per joint / site) are weighted with W = diag of the
rows' inverse wavelength-noise variance (precomputed), with a prior precision

      Λ = σ_F⁻² I + (σ_ax⁻² − σ_F⁻²) a aᵀ,   F = P b,   P = (Aᵀ W A + Λ)⁻¹ Aᵀ W           (14), (20)

σ_F (``force_prior_std_N``, 1 N) only regularises; σ_ax (``axial_force_std_N``, 2 mN) is the
paper's "no axial force" assumption along a = ``axial_prior``: ``base`` (default) the base z axis
(the load is lateral, ⊥ the manipulator's axis at the clamp) or ``tangent`` the tip tangent t —
which on a tendon-bent rod is tilted by the actuation and so rotates a lateral load (docs). A force
along the rod bends it only through the rod's own curvature and is nearly unobservable (tens of
mN of noise per sample), so its component along a is shrunk towards 0; ``axial_observed`` =
1 − aᵀN⁻¹a σ_ax⁻² tells how much of it the data saw. Implemented as four extra rows of A (√Λ) so
that one product gives N = AᵀWA + Λ.

Covariance by linearisation, Σ_F = H diag(d) Hᵀ with H = P [∂b/∂ε | ∂b/∂T | I_prior]: d holds
the fibre-strain variances (wavelength noise σ_λ, plus the radius calibration σ_r of Table I at
the current bending: δε_* = b_* δr_*, b_* = κx sin α_* − κy cos α_*), the tension variances
(``tendons.tension_std_N``) and 1 for the prior rows (that block is N⁻¹ΛN⁻¹, the prior's bias
for F ~ N(0, Λ⁻¹), ≈ σ_ax² a aᵀ where the data do not observe F); ``stiffness_rel_std`` adds
σ_K² (P K q)(P K q)ᵀ. With ``covariance: full`` (Cosserat default) ∂b/∂ε is replaced by the full
first-order derivative of b − A F through the shape: a curvature change at s rotates everything
distal of s, which moves the lever arms and rotates the frames the rows are resolved in; with
``covariance: direct`` (rigid-link default, to stay within 100 µs) only ∂b/∂ε is kept — the
geometric part is O(F L²/EI) of it (< 0.5 % of σ in the fbg_tendon regime). ``model_rel_std``
σ_m adds the model error σ_m² ‖F̂‖² I (rigid link: 0.0013, calibrated by
``fbg_calibration.model_error_std`` on held-out robots after the self-calibration — what eight
joints without twist and the calibrations leave, ``bench/fbg.py --calibrate-model-error``;
Cosserat: 0).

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

from gatewayd.compiled import PURE_PYTHON
from gatewayd.streams import StreamSpec

from .base import ON_ROBOT, Estimator, EstimatorOutput, GaussianWrench, SetupContext
from .contact import ContactDetector, ContactParams
from .fbg_shape import ExpWorkspace, FbgShape, Layout, ShapeParams, exp_so3_xy, per_site, _prefix_product

try:                                   # the compiled chain geometry (estimators/_momentum.c)
    from ._momentum import rigid_chain as _rigid_chain
except ImportError:                    # not built: the numpy code
    _rigid_chain = None
if PURE_PYTHON:
    _rigid_chain = None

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
    # [T_min, T_max] per tendon the models are validated over (the simulator spans it; outside:
    # extra["tension_in_range"] False). Default: 0.5 N pretension … 8 N above the top pretension
    # (≈ the Elmo drives' rated current through the 5 mm pulley)
    tension_range_N: list[float] = Field(default_factory=lambda: [0.5, 9.5])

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
        r = self.tension_range_N
        if len(r) != 2 or not (0.0 <= r[0] < r[1]):
            raise ValueError("tension_range_N: [T_min, T_max] with 0 <= T_min < T_max (N)")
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
    model_rel_std: float = Field(0.0, ge=0.0)               # σ_m: model error, Σ += σ_m² ‖F̂‖² I
    tendons: TendonParams | None = Field(default_factory=TendonParams)   # None: no actuation input
    frame: str = TIP_FRAME
    calibration_cov: bool = True                            # include σ_r (Table I) in Σ_F
    force_prior_std_N: float = Field(1.0, gt=0.0)           # σ_F of the weak prior, eq. (14)
    axial_force_std_N: float = Field(0.002, gt=0.0)         # σ_ax: "no axial force" prior
    axial_prior: Literal["base", "tangent"] = "base"       # its direction: base z axis / tip tangent
    covariance: Literal["full", "direct"] = "full"         # rigid-link default: direct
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
    model_rel_std: float = Field(0.0013, ge=0.0)            # model + calibration residual (calibrated)
    K_theta: list[float] | None = None                      # N·m/rad per joint; None: EI/ℓ_i
    covariance: Literal["full", "direct"] = "direct"

    @model_validator(mode="after")
    def _check_k(self):
        if self.K_theta is not None and (len(self.K_theta) != self.n_links or min(self.K_theta) <= 0):
            raise ValueError("K_theta: n_links positive values")
        return self


class CosseratParams(FbgForceParams):
    shape_stream: str | None = "fbg/shape"
    GJ: float | None = Field(None, gt=0.0)                  # N·m², torsion; None: 0.75 × mean EI
    twist_iterations: int = Field(1, ge=0, le=4)            # fixed-point passes for ψ(F); 0: no twist
    twist_shape: bool = False                               # also re-integrate the shape with ψ


# ------------------------------------------------------------------------------------------------
# Small fast helpers
# ------------------------------------------------------------------------------------------------
EPS3 = np.zeros((3, 3, 3))                     # Levi-Civita: (a × b)_i = ε_ikl a_k b_l
EPS3[0, 1, 2] = EPS3[1, 2, 0] = EPS3[2, 0, 1] = 1.0
EPS3[0, 2, 1] = EPS3[2, 1, 0] = EPS3[1, 0, 2] = -1.0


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
    x, y, z = v.tolist()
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
    p_tip (3,)). Reference (allocating, sequential) version of the estimator's workspace code."""
    n = len(c)
    H = exp_so3_xy(0.5 * np.asarray(theta, float))
    Rmid = np.empty((n, 3, 3))
    Raft = np.empty((n, 3, 3))
    R = np.eye(3)
    for i in range(n):
        Rmid[i] = R @ H[i]
        R = Raft[i] = Rmid[i] @ H[i]
    ell = np.diff(np.concatenate((c, [L])))
    p = np.zeros((n + 1, 3))
    p[0] = [0.0, 0.0, c[0]]
    p[1:] = p[0] + np.cumsum(ell[:, None] * Raft[:, :, 2], axis=0)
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
        self._T = np.zeros(self.n_tendons)
        self.m_ac = np.zeros(2)
        self._tidx: Any = False           # False: not resolved yet
        self._gidx: Any = False
        self._lam = np.zeros(sh.n_gratings)
        self._t_last = math.nan
        # noise model in the fibre basis (site-major: site k, fibre i)
        self._sig_eps2 = ((sh.sigma_lambda_nm * sh._scale) ** 2).reshape(3, sh.n_sites).T.copy()
        self._sig_r2 = sh.radii_std.T ** 2 if p.calibration_cov else np.zeros((sh.n_sites, 3))
        self._SC = np.vstack([np.sin(sh.alpha), -np.cos(sh.alpha)])        # b = κ SC
        # outputs
        self.F = np.zeros(3)
        self.cov = np.eye(3) * p.force_prior_std_N ** 2
        self.detector = ContactDetector.from_params(p.contact)
        self._prior = 1.0 / p.force_prior_std_N ** 2
        self._prior_ax = 1.0 / p.axial_force_std_N ** 2
        self._sq_ax = math.sqrt(self._prior_ax - self._prior) if self._prior_ax > self._prior else 0.0
        self._ax_tangent = p.axial_prior == "tangent"
        self.e_ax = np.array([0.0, 0.0, 1.0])                 # prior direction (base z or tip tangent)
        self.axial_observed = 0.0
        self._T_range = (tp.tension_range_N if tp is not None else [0.0, math.inf])
        self._Ninv = np.eye(3)
        self._full = p.covariance == "full"
        self._shape_every = p.shape_every
        self._n_steps = 0
        self.shape_stream = p.shape_stream
        self._shape_done = False
        self.t_tip = np.array([0.0, 0.0, 1.0])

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
        return {self.shape_stream: StreamSpec("shape", n=self.shape.M + 1)}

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
                T = self._T
                np.take(j["tau"], self._tidx, out=T)
                T *= self._inv_rp                                             # T_i = τ_i / r_p
                tau_f = self.params.tendons.filter_s
                if tau_f > 0.0 and 0.0 <= t - self._t_last < 10 * tau_f:
                    self.tension += min(1.0, (t - self._t_last) / tau_f) * (T - self.tension)
                    np.dot(self.M_T, self.tension, out=self.m_ac)             # m_ac, (5)–(7)
                else:
                    np.dot(self.M_T, T, out=self.m_ac)                        # m_ac, (5)–(7)
                    self.tension, self._T = T, self.tension
        self._t_last = t
        return lam

    # -- per-layout data shared by both models ------------------------------------------------
    def _ls_buffers(self, lay: Layout, dbdk: np.ndarray, nrow: int, w_rows: np.ndarray) -> dict:
        """Workspace of the stacked least squares of one layout: rows A (nrow + 4 × 3) with four
        prior rows appended (√σ_F⁻² I and √(σ_ax⁻² − σ_F⁻²) tᵀ, so Λ = A_prᵀ A_pr), b (zeros in
        the prior rows), weights, P; and for the covariance Bbig = [∂b/∂ε | ∂b/∂T | I_pr]
        (∂κ/∂ε = A_k⁻¹ per site) with the variances ``dvar`` = [fibre strains | σ_T² | 1]."""
        sh = self.shape
        nv = lay.n
        na = nrow + 4
        A = np.zeros((na, 3))
        A[nrow:nrow + 3] = math.sqrt(self._prior) * np.eye(3)
        A[nrow + 3] = self._sq_ax * self.e_ax                               # base z (fixed) or t
        w = np.ones((na, 1))
        w[:nrow, 0] = w_rows
        Ablk = np.zeros((2 * nv, 3 * nv))
        for j, k in enumerate(lay.idx):
            Ablk[2 * j:2 * j + 2, 3 * j:3 * j + 3] = sh.A_inv[k, :2, :]
        nT = self.n_tendons
        ne = 3 * nv
        Bbig = np.zeros((na, ne + nT + 4))
        Bbig[:nrow, :ne] = dbdk @ Ablk
        if nT:
            Bbig[:nrow, ne:ne + nT] = -np.tile(self.M_T, (nrow // 2, 1))   # ∂b/∂T = −M_T
        Bbig[nrow:, ne + nT:] = np.eye(4)
        dvar = np.ones(ne + nT + 4)
        dvar[ne:ne + nT] = self.tension_std ** 2
        return {"A_aug": A, "A_rows": A[:nrow], "t_row": A[nrow + 3], "w": w,
                "b_aug": np.zeros(na), "AW": np.zeros((na, 3)),
                "P": np.zeros((3, na)), "nrow": nrow, "Ablk": Ablk, "Bbig": Bbig, "dvar": dvar,
                "dvar_s": dvar[:ne].reshape(nv, 3), "sig_eps2": self._sig_eps2[lay.idx].copy(),
                "sig_r2": self._sig_r2[lay.idx].copy(), "H": np.zeros((3, ne + nT + 4)),
                "bb": np.zeros((nv, 3)), "ne": ne}

    # -- least squares and covariance ---------------------------------------------------------
    def _lsq(self, nd: dict, t_tip: np.ndarray) -> None:
        """F = P b with P = (AᵀWA + Λ)⁻¹AᵀW (rows stacked, prior rows appended), eqs. (14)/(20);
        Λ = σ_F⁻² I + (σ_ax⁻² − σ_F⁻²) a aᵀ, the paper's "no axial force" along a = e3 of the
        base (``axial_prior: base``: the load is lateral, ⊥ the manipulator's axis) or a = t,
        the tip tangent (``tangent``: rotates lateral loads on a tendon-bent rod, see the docs)."""
        if self._ax_tangent:
            np.multiply(t_tip, self._sq_ax, out=nd["t_row"])
            self.e_ax = t_tip
        A, AW = nd["A_aug"], nd["AW"]
        np.multiply(A, nd["w"], out=AW)
        self._Ninv = Ninv = _inv3_sym(AW.T @ A)
        P = self._P = nd["P"]
        np.dot(Ninv, AW.T, out=P)
        np.dot(P, nd["b_aug"], out=self.F)
        # share of the axial information that comes from the data: 1 − aᵀN⁻¹a σ_ax⁻²
        va = float(self.e_ax @ Ninv @ self.e_ax) if self._ax_tangent else Ninv[2, 2]
        self.axial_observed = max(0.0, 1.0 - va * self._prior_ax)

    def _covariance(self, nd: dict, kv: np.ndarray, Bbig: np.ndarray | None = None,
                    Kq: np.ndarray | None = None) -> None:
        """Σ_F = H diag(d) Hᵀ, H = P [∂b/∂ε | ∂b/∂T | I_pr]; d = fibre strain variances
        (wavelength noise + radius calibration at the current bending), σ_T², and 1 for the
        prior rows: that block is N⁻¹ΛN⁻¹, the prior's bias −N⁻¹ΛF for F ~ N(0, Λ⁻¹)
        (≈ σ_ax² t tᵀ where the shape does not observe F)."""
        H = nd["H"]
        np.dot(self._P, nd["Bbig"] if Bbig is None else Bbig, out=H)
        bb = nd["bb"]
        np.dot(kv, self._SC, out=bb)                                       # b_* = κx sin α − κy cos α
        np.multiply(bb, bb, out=bb)
        bb *= nd["sig_r2"]
        np.add(bb, nd["sig_eps2"], out=nd["dvar_s"])
        cov = (H * nd["dvar"]) @ H.T
        sk = self.params.stiffness_rel_std
        if sk > 0.0 and Kq is not None:
            fK = self._P[:, :nd["nrow"]] @ Kq
            cov += (sk * sk) * np.outer(fK, fK)
        sm = self.params.model_rel_std                                     # model error, isotropic
        if sm > 0.0:
            cov.flat[::4] += (sm * sm) * float(self.F @ self.F)
        self.cov = cov

    def _solve(self, lay: Layout) -> None:  # pragma: no cover - abstract
        raise TypeError(f"{type(self).__name__} must implement _solve (one per model)")

    # -- step -------------------------------------------------------------------------------
    def step(self, t: float, inputs: Mapping[str, Any], valid: bool) -> EstimatorOutput:
        lam = self._read(t, inputs)
        lay = self.shape.sites(lam)                                        # (1)–(2)
        ok = lay.ok
        publish = self.shape_stream is not None and (self._n_steps % self._shape_every == 0)
        self._n_steps += 1
        if ok:
            self._solve(lay)
            if publish and not self._shape_done:
                self.shape.integrate(lay)
                self._shape_done = True
        ok_all = ok and valid
        F = self.F.copy()
        cov = self.cov.copy()
        c = self.detector.update(F, cov, ok_all)
        extra: dict[str, Any] = {"kappa": self.shape.kappa_sites, "eps0": self.shape.eps0,
                                 "sites_valid": self.shape.valid_sites,
                                 "axial_observed": self.axial_observed}
        if self.n_tendons:
            lo, hi = self._T_range
            T = self.tension.tolist()
            extra["tension_in_range"] = lo <= min(T) and max(T) <= hi
        if self._shape_done:
            extra["tip"] = self.shape.r[-1]
        if publish:
            extra["streams"] = {self.shape_stream: {
                "t": t, "s": self.shape.s_nodes, "points": self.shape.r,
                "kappa": self.shape.kappa_at_nodes(lay) if ok else self.shape.kappa_nodes,
                "valid": ok_all}}                                          # (not ok: the last shape)
        return EstimatorOutput(GaussianWrench(t, self.frame, ON_ROBOT, F, None, cov, ok_all), c, extra)

    @property
    def tip_position(self) -> np.ndarray:
        """Tip position of the last reconstructed shape (integrates it if not done)."""
        if not self._shape_done:
            self.shape.integrate()
            self._shape_done = True
        return self.shape.r[-1]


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
        self._ell_col = self.ell[:, None].copy()
        self.ell0 = float(self.c[0])                                      # base link
        self._K_col = self.K_theta[:, None].copy()
        # workspace
        self.theta = np.zeros((n, 2))
        self._half = np.zeros((n, 2))
        self._ex = ExpWorkspace(n)
        self._Pa = np.zeros((n, 3, 3))
        self._Pb = np.zeros((n, 3, 3))
        self._t3 = np.zeros((n, 3, 1))
        self.p = np.zeros((n + 1, 3))                                     # joints 1..n, tip
        self.p[0, 2] = self.ell0
        self._d = np.zeros((n, 3))
        self._dp = np.zeros((n, 3))
        self._sk_c = np.zeros((n, 3, 3))
        self._sk_d = np.zeros((n, 3, 3))
        self.Rmid = self._Pa
        self.compiled = _rigid_chain is not None   # _chain in one call (False: the numpy path)

    @property
    def q_theta(self) -> np.ndarray:
        """Paper's joint angles: q_θ,i = ‖θ_i‖ (bending)."""
        return np.hypot(self.theta[:, 0], self.theta[:, 1])

    @property
    def q_phi(self) -> np.ndarray:
        """q_φ,i = φ(s_i) = atan2(−θx, θy) (bending direction)."""
        return np.arctan2(-self.theta[:, 0], self.theta[:, 1])

    @property
    def tip_chain(self) -> np.ndarray:
        return self.p[self.n]

    def moment_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A (n × 2 × 3), q (n × 2), columns (n,)) of the last step: K_j q_j − m_ac = A_j F per
        joint j (eqs. 12–13, q = θ), for the stiffness calibration."""
        d = self._layout_data(self.shape.current)
        return d["A3"].copy(), self.theta.copy(), np.arange(self.n)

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
            KC2 = KCx.reshape(2 * n, 2 * nv)
            # row weights: inverse wavelength-noise variance of τ_i (diagonal of K C Σ Cᵀ K)
            Sk = sh.kappa_cov_noise[lay.idx]
            S = np.zeros((2 * nv, 2 * nv))
            for j in range(nv):
                S[2 * j:2 * j + 2, 2 * j:2 * j + 2] = Sk[j]
            var = np.einsum("ij,jk,ik->i", KC2, S, KC2)
            w = 1.0 / np.maximum(var, 1e-30 + 1e-12 * var.max())
            d = lay.cache[self] = {"C": C, "Cx": Cx, "KCx": KCx, "KC2": KC2,
                                   **self._ls_buffers(lay, KC2, 2 * n, w)}
            d["A3"] = d["A_rows"].reshape(n, 2, 3)
            d["b2"] = d["b_aug"][:2 * n].reshape(n, 2)
        return d

    def _solve(self, lay: Layout) -> None:
        sh = self.shape
        d = self._layout_data(lay)
        n = self.n
        kv = sh.kappa_sites if lay.n == sh.n_sites else sh.kappa_sites[lay.idx]
        theta = self.theta
        np.dot(d["C"], kv, out=theta)                                      # (9)–(11)
        if self.compiled:                                                  # (3), (13) in one call
            self._chain_compiled(d)
        else:
            self._chain(d)
        # (12): τ_ext = K_θ θ − τ_ac
        b = d["b2"]
        np.multiply(theta, self._K_col, out=b)
        b -= self.m_ac
        self.t_tip = self._t3[n - 1, :, 0]
        self._lsq(d, self.t_tip)                                           # (14)
        Bbig = None
        if self._full:
            Bbig = self._full_jacobian(d, self.Rmid, self._d, self._dp)
        self._covariance(d, kv, Bbig, None if self.params.stiffness_rel_std == 0 else
                         (d["b_aug"][:2 * n] + np.tile(self.m_ac, n)))
        self._shape_done = False

    def _chain_compiled(self, d: dict) -> None:
        """:meth:`_chain` in one call (``_momentum.rigid_chain``)."""
        n = self.n
        G = self._Pa
        _rigid_chain(self.theta, self.ell, self.ell0, self._half, self._ex.E.reshape(n, 9),
                     G.reshape(n, 9), self._t3.reshape(n, 3), self._d, self.p, self._dp,
                     d["A_rows"].reshape(n, 6))
        self.Rmid = G

    def _chain(self, d: dict) -> None:
        """The chain's geometry from θ: mid frames, link vectors, joints, and the rows A of (13)."""
        n = self.n
        theta = self.theta
        # (3): R_i^{i−1} = exp(θ̂_i) = H_i², H_i = exp(θ̂_i/2). Mid frames R_mid,i = R_{i−1} H_i
        # = R_mid,i−1 H_{i−1} H_i: one prefix product over G_1 = H_1, G_i = H_{i−1} H_i
        np.multiply(theta, 0.5, out=self._half)
        H = self._ex(self._half)
        G = self._Pa
        G[0] = H[0]
        np.matmul(H[:-1], H[1:], out=G[1:])
        Rmid = self.Rmid = _prefix_product(G, G, self._Pb)
        t3 = self._t3
        np.matmul(Rmid, H[:, :, 2:3], out=t3)                              # R_i e3 = R_mid,i H_i e3
        dvec = self._d
        np.multiply(t3[:, :, 0], self._ell_col, out=dvec)                  # link vectors
        p = self.p
        np.cumsum(dvec, axis=0, out=p[1:])
        p[1:, 2] += self.ell0                                              # p_1 = ℓ0 e3 (fixed)
        dp = self._dp
        np.subtract(p[n], p[:n], out=dp)                                   # r_F(s_i) = p_tip − p_i
        # (13): (J_cpᵀ F)_i,c = (R_mid,i e_c × Δp_i) · F, c = x, y (bending axes)
        np.einsum("ikl,jkc,jl->jci", EPS3, Rmid[:, :, :2], dp, out=d["A3"])

    def _full_jacobian(self, d: dict, Rmid, dvec, dp) -> np.ndarray:
        """[∂(b − A F)/∂ε | ∂b/∂T] with the geometric terms: the world rotation w_j = R_mid,j δθ_j
        of joint j moves and turns everything distal (module docstring)."""
        n = self.n
        F = self.F
        Cx = d["Cx"]
        wj = np.matmul(Rmid[:, :, :2], Cx)                                 # (n, 3, X)
        Om = np.cumsum(wj, axis=0)                                         # frames after joint j
        Omid = Om - 0.5 * wj
        inc = np.matmul(_skew_into(dvec, self._sk_d), Om)                  # −δ(link j) = d̂ Ω
        dps = np.cumsum(inc, axis=0)                                       # −δp of joints 2.., tip
        ddp = np.empty_like(dps)                                           # −δΔp_j
        ddp[0] = dps[-1]
        np.subtract(dps[-1], dps[:-1], out=ddp[1:])
        cvec = np.einsum("ikl,jk,l->ji", EPS3, dp, F)                      # Δp × F
        T = np.matmul(_skew_into(cvec, self._sk_c), Omid)                  # c × Ω_mid
        T += np.matmul(_skew3(F), ddp)                                     # δΔp × F = F̂ (−δΔp)
        D = np.einsum("jkc,jkx->jcx", Rmid[:, :, :2], T)                   # (n, 2, X)
        Gm = (d["KCx"] - D).reshape(2 * n, -1)
        out = d["Bbig"].copy()
        out[:2 * n, :d["ne"]] = Gm @ d["Ablk"]
        return out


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
        self._sk_r = np.zeros((sh.M, 3, 3))
        self._sk_c = np.zeros((sh.n_sites, 3, 3))
        self.u_star = self.m_ac / self.EI_sites.mean()
        p: CosseratParams = self.params
        self.GJ = float(p.GJ) if p.GJ is not None else 0.75 * float(self.EI_sites.mean())
        self._n_twist = p.twist_iterations
        self._ds_half = 0.5 * sh.h / self.GJ                               # trapezoid weights / GJ
        self.psi = np.zeros(sh.M + 1)                                      # ψ(s) at the nodes
        self._psi_mid = np.zeros(sh.M)
        self._mF = np.zeros((sh.M + 1, 3))
        self._dR = np.zeros((sh.M + 1, 3))
        self._tau = np.zeros(sh.M + 1)
        self._tw = False                                                   # ψ ≠ 0 in the last step
        self._reint = p.twist_shape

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
            dB = dB.reshape(nv, 2, X)
            Sk = sh.kappa_cov_noise[lay.idx]
            var = (EI[:, None] ** 2) * np.stack([Sk[:, 0, 0], Sk[:, 1, 1]], 1)
            w = 1.0 / np.maximum(var.reshape(-1), 1e-30)
            d = lay.cache[self] = {"Wx": Wx, "dB": dB, "EI": EI, "EI_col": EI[:, None].copy(),
                                   "nodes": sh.site_nodes[lay.idx], "dr": np.zeros((nv, 3)),
                                   **self._ls_buffers(lay, dB.reshape(2 * nv, X), 2 * nv, w)}
            d["A3"] = d["A_rows"].reshape(nv, 2, 3)
            d["b2"] = d["b_aug"][:2 * nv].reshape(nv, 2)
        return d

    def _twist(self, R: np.ndarray, r: np.ndarray) -> np.ndarray:
        """ψ(s) = ∫₀ˢ u_z, u_z = tᵀ m_F / GJ with m_F(s) = (r(L) − r(s)) × F (the tip force's
        moment about the tangent: torsion, K = diag(EI, EI, GJ) in eq. 17)."""
        mF, dR = self._mF, self._dR
        np.subtract(r[-1], r, out=dR)                                      # Δr(s)
        np.dot(dR, _skew3(self.F), out=mF)                                 # Δr × F (rows: Δr F̂)
        tau = self._tau
        np.einsum("ji,ji->j", R[:, :, 2], mF, out=tau)                     # GJ u_z
        psi = self.psi
        psi[0] = 0.0
        np.cumsum(self._ds_half * (tau[1:] + tau[:-1]), out=psi[1:])      # trapezoid, / GJ
        np.add(psi[1:], psi[:-1], out=self._psi_mid)
        self._psi_mid *= 0.5
        return self._psi_mid

    def _rows(self, d: dict, lay: Layout, kv: np.ndarray) -> None:
        """Rows A F = b of eq. (20) at the sites (frames and lever arms of the current shape)."""
        R, r = self.shape.R, self.shape.r
        nodes = d["nodes"]
        Rk = R[nodes]
        dr = d["dr"]
        np.subtract(r[-1], r[nodes], out=dr)                               # Δr(s_k), (21)
        np.einsum("ikl,jkc,jl->jci", EPS3, Rk[:, :, :2], dr, out=d["A3"])  # rows of E Rᵀ Δr̂, (20)
        b = d["b2"]
        np.multiply(kv, d["EI_col"], out=b)                                # E K u(s_k), (17)
        b -= self.m_ac                                                     # − E K u* = − m_ac

    def _rotate_b(self, d: dict, b0: np.ndarray) -> None:
        """b = R_z(ψ_k) (E K u − m_ac): with twist ψ the shape's frames are Q = R R_z(−ψ) and the
        material-frame balance E R_z(ψ)ᵀ Qᵀ (Δr × F) = E K u − m_ac (17)–(20) is rotated by R_z(ψ)."""
        ps = self.psi[d["nodes"]]
        c, s = np.cos(ps), np.sin(ps)
        b = d["b2"]
        b[:, 0] = c * b0[:, 0] - s * b0[:, 1]
        b[:, 1] = s * b0[:, 0] + c * b0[:, 1]

    def _solve(self, lay: Layout) -> None:
        sh = self.shape
        d = self._layout_data(lay)
        sh.integrate(lay)                                                  # (15)–(16)
        nodes = d["nodes"]
        kv = sh.kappa_sites if lay.n == sh.n_sites else sh.kappa_sites[lay.idx]
        nt = self._n_twist
        self._rows(d, lay, kv)
        self._lsq(d, sh.R[-1, :, 2])                                       # (20), stacked
        if nt:
            b0 = d["b2"].copy()
            for _ in range(nt):                                            # torsion: ψ(F) fixed point
                self._twist(sh.R, sh.r)
                if self._reint:                                            # shape with κ̃ = R_z(ψ) κ
                    sh.integrate(lay, self._psi_mid)
                    self._rows(d, lay, kv)
                    self._rotate_b(d, d["b2"].copy())
                    self._lsq(d, sh.R[-1, :, 2])
                else:                                                      # same A (and P): F = P b
                    self._rotate_b(d, b0)
                    np.dot(self._P, d["b_aug"], out=self.F)
        self._tw = nt > 0
        R = sh.R
        Rk = R[nodes]
        dr = d["dr"]
        nrow = 2 * lay.n
        self.t_tip = R[-1, :, 2]
        Bbig = self._full_jacobian(d, R, Rk, dr, nodes) if self._full else None
        self._covariance(d, kv, Bbig, None if self.params.stiffness_rel_std == 0 else
                         (d["b_aug"][:nrow] + np.tile(self.m_ac, lay.n)))
        self.u_star = self.m_ac / d["EI"].mean()
        self._shape_done = True

    def moment_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A (nv × 2 × 3), q (nv × 2), site indices (nv,)) of the last step: EI_k q_k − m_ac =
        A_k F per valid site k (eqs. 17–20, q = u(s_k)), for the stiffness calibration."""
        lay = self.shape.current
        d = self._layout_data(lay)
        A = d["A3"].copy()
        if self._tw:                                                       # back to the material frame
            ps = self.psi[d["nodes"]]
            c, s = np.cos(ps), np.sin(ps)
            A0 = A[:, 0].copy()
            A[:, 0] = c[:, None] * A0 + s[:, None] * A[:, 1]
            A[:, 1] = -s[:, None] * A0 + c[:, None] * A[:, 1]
        return A, self.shape.kappa_sites[lay.idx].copy(), lay.idx.copy()

    def _full_jacobian(self, d: dict, R, Rk, dr, nodes) -> np.ndarray:
        sh = self.shape
        F = self.F
        nv = len(nodes)
        wj = np.matmul(R[:-1, :, :2] + R[1:, :, :2], d["Wx"])
        wj *= 0.5                                                          # world δ-rotation, step j
        Om = np.zeros((sh.M + 1,) + wj.shape[1:])
        np.cumsum(wj, axis=0, out=Om[1:])                                  # Ω at the nodes
        Ostep = Om[:-1] + 0.5 * wj
        dsteps = np.matmul(_skew_into(sh._dr, self._sk_r), Ostep)          # −δ(Δr_j)
        dr_n = np.zeros_like(Om)
        np.cumsum(dsteps, axis=0, out=dr_n[1:])                            # −δr at the nodes
        ddr = dr_n[-1] - dr_n[nodes]                                       # −δΔr_k
        cvec = np.einsum("ikl,jk,l->ji", EPS3, dr, F)                      # Δr × F
        T = np.matmul(_skew_into(cvec, self._sk_c[:nv]), Om[nodes])        # c × Ω_k
        T += np.matmul(_skew3(F), ddr)                                     # δΔr × F
        D = np.einsum("jkc,jkx->jcx", Rk[:, :, :2], T)
        Gm = (d["dB"] - D).reshape(2 * nv, -1)
        out = d["Bbig"].copy()
        out[:2 * nv, :3 * nv] = Gm @ d["Ablk"]
        return out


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
