r"""Probabilistic quasi-static TCP force of the bionic soft arm (Pilch et al.); entry point
``quasi_static``.

Equation numbers are the paper's (papers/pilch-bionic-soft-arm-probabilistic-tcp-force.md).

Model. The arm (config/robots/soft_arm.urdf: three rotary drives q1..q3 and four bellows
segments q4..q7, Fig. 2) obeys

    M(q) q̈ + C(q, q̇) q̇ + N(q) = τ_ext + τ_fric + τ_act                                  (1)

Slow motions are assumed, q̇ and q̈ are neglected, and friction is left to the covariance:

    τ̂_ext = N(q) − τ_act(p)                                                               (2)

N(q) is ``pin.computeGeneralizedGravity`` (the joint torque that holds the arm against
gravity: on the left of eq. 1, so at rest without contact τ_act = N(q)). τ_act(p) = A p + b
comes from the chamber pressures (``soft_arm_actuation``).

Sign and frame convention (``convention = "on_robot"``). τ_ext in eq. (1) acts on the robot, on
the same side as τ_act. By virtual work τ_ext = Jᵀ F for a force F applied to the arm at the TCP
(the force the environment exerts on the arm, "on_robot", e.g. a thread pulling the TCP along its
direction). J = J_LWA is the translational part (rows 0–2) of the TCP frame Jacobian in
LOCAL_WORLD_ALIGNED: origin at the TCP, axes of the base (world) frame. So

    τ̂_ext = Γ(q) F̂,   Γ = Jᵀ ∈ R^{7×3}                                                      (3)
    Γ_r⁺ = (ΓᵀΓ + εI)⁻¹ Γᵀ,   F̂ = Γ_r⁺ τ̂_ext,   0 < ε < 10⁻⁷                                (4)

F̂ is "F^T_ext at the TCP" of the paper, expressed in base axes (the paper's T superscript is the
TCP's origin; its axes only matter for eq. 17, where the component along z^T is taken: the known
direction of P_C,ctrl is configured in TCP axes by default and rotated to base axes each step).
The published wrench is force-only: ``torque = None``, 3×3 covariance.

Uncertainty. Unknown static friction (bound δ_fric(p)) and model deviations (bounds δ_model,stat,
eq. 5, and δ_model,dyn, eq. 6) are independent per joint and normal, and the bounds are taken as
three standard deviations (99.73 %), exactly as the paper does — the two bounds add linearly
before the conversion to a standard deviation:

    Σ_⋆(p) = diag(((δ_fric(p) + δ_model,⋆) / 3)^∘2),   ⋆ ∈ {stat, dyn}                       (8)
    F_ext,⋆ ~ N(F̂, Γ_r⁺ Σ_⋆ Γ_r⁺ᵀ)                                                            (9)

(``bound_sigmas`` = 3 is the paper's factor.) The published covariance is Σ_F,stat while the arm
rests and Σ_F,dyn while it moves: "moving" when |q̇_i| > ``motion_threshold`` on any joint, and for
``motion_hold_s`` after that (q̇ from the joints group's dq; when dq is NaN, or always with
``velocity: differentiate``, from finite differences of q over ``fd_window_s`` — preferable to a
driver's sample-to-sample difference of quantized angles: one 1e-4 rad step in 5 ms is already
0.02 rad/s). ``covariance: stat|dyn`` fixes the choice.

Contact probabilities (estimators.contact; its module docstring derives eq. 13 and explains the
"2·P" typesetting slip: ¬P_C = P(F_C ≤ 0), P_C = Φ(μ_C/σ_C)):

* P_C,stat, P_C,dyn: along the estimated direction d = F̂/‖F̂‖ (10), μ_C = ‖F̂‖ (12),
  σ²_C,⋆ = dᵀΓ_r⁺Σ_⋆Γ_r⁺ᵀd (11), eqs. (13)–(14). Both are computed every step.
* P_C,ctrl: along a configured known direction ``ctrl_direction`` (axes ``ctrl_frame``, default
  tcp; none by default), eqs. (16)–(18). The paper's push along z^T is [0, 0, −1]: eq. 18
  integrates F_z^T below 0, "negative for push", and contact.p_contact_known takes P(dᵀF > 0),
  so d = −z^T. Eq. (17) uses Σ_stat because the hybrid controller holds still
  during contact; the paper's remark "if no desired motion is specified during contact, the
  model deviations are reduced to the static case" is followed literally: P_C,ctrl uses the
  covariance selected by the motion state (Σ_stat at rest, which is exactly eq. 17).

``EstimatorOutput.extra["p_c"] = {"stat", "dyn", "ctrl"}`` (ctrl None without a direction), with
``extra["sigma_c"]`` (σ_C of each) and ``extra["mu_c"]`` ({"est": ‖F̂‖, "ctrl": dᵀF̂}) and
``extra["moving"]``. The published ``contact.p_contact`` and decision: ``publish: motion``
(default) — P_C,stat at rest, P_C,dyn while moving (the probability that belongs to the published
covariance); ``publish: ctrl`` — P_C,ctrl. The decision is a ``ContactDetector`` with hysteresis:
enter at P_C ≥ ``contact.threshold`` (default 99.73 %, the paper's detection level), leave below
``contact.release``.

Per-joint parameters (δ's, thresholds, the rows of the actuation map) are in the paper's order of
q, ``joint_order`` = [rot1 rot2 rot3 seg1 seg2 seg3 seg4]; internally everything is permuted once
into the model's velocity order (the kinematic chain rot1 seg1 rot2 seg2 rot3 seg3 seg4).
Joint inputs are matched by name (joints group names = model joint names); unnamed inputs are in
the paper's order. Pressures are matched by chamber name; unnamed ones are in ``chambers`` order.

Hot path: the workspace is preallocated (Model/Data split as in ``base``). After pinocchio's
N(q) and J_LWA, eqs. (2)–(14) are one C call (``_momentum.quasi_static_terms``: [[A, b], [C/3,
δ_fric,0/3]] [p; 1] gives τ_act and δ_fric/3, ΓᵀΓ + εI by Cholesky, F̂, both Σ_F,⋆ and P_C along
the estimated direction under each); :meth:`QuasiStaticEstimator._terms` is its numpy reference
(one ``np.dot`` for τ_act and δ_fric/3, [Γᵀ | √ε I] times itself for ΓᵀΓ + εI, LAPACK ``dposv``,
one batched product for both Σ_F,⋆), used with ``GATEWAYD_PURE_PYTHON=1`` or without the
extension, and tested equal to round-off. What still allocates per step: the arrays pinocchio
returns, the projections and the output objects (copies, so a consumer never sees the workspace
change). Run ``python -m gatewayd.estimators.quasi_static`` for a step-time micro-benchmark of
both paths in one run (target ≤ 25 µs; docs/estimators.md has the figures).
"""
from __future__ import annotations

import logging
import math
from typing import Any, ClassVar, Literal, Mapping, Sequence

import numpy as np
import pinocchio as pin
import scipy.linalg
from pydantic import BaseModel, ConfigDict, Field, model_validator

from gatewayd.compiled import PURE_PYTHON

from .base import ON_ROBOT, Estimator, EstimatorOutput, GaussianWrench, SetupContext
from .contact import (ContactDetector, ContactParams, Projection, _new_projection, p_contact_estimated,
                      p_contact_known)
from .dynamics import pinned
from .model import frame_id, load_model
from .soft_arm_actuation import PAPER_JOINTS, Actuation, ActuationParams

#: δ_model,stat (5) and δ_model,dyn (6), N·m, paper order q1..q7
DELTA_MODEL_STAT = (0.0, 0.0, 0.0, 0.9, 0.9, 0.9, 0.9)
DELTA_MODEL_DYN = (2.0, 1.5, 0.3, 2.0, 2.0, 2.0, 2.0)

_dposv = scipy.linalg.lapack.dposv
log = logging.getLogger("gatewayd.estimators.quasi_static")

try:                                   # the compiled terms (estimators/_momentum.c)
    from ._momentum import quasi_static_terms as _qs_terms
except ImportError:                    # not built: the numpy path (the reference)
    _qs_terms = None
if PURE_PYTHON:
    _qs_terms = None

PerJoint = list[float] | float


def _per_joint(v: PerJoint, n: int, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{name}: expected one value or {n} values")
    return a


# ------------------------------------------------------------------------------------------------
# The equations as plain functions (reference implementations; the estimator does the same in place)
# ------------------------------------------------------------------------------------------------
def regularized_pinv(Gamma: np.ndarray, eps: float) -> np.ndarray:
    """Γ_r⁺ = (ΓᵀΓ + εI)⁻¹Γᵀ (4) for Γ = Jᵀ (N×3)."""
    Gamma = np.asarray(Gamma, dtype=float)
    return np.linalg.solve(Gamma.T @ Gamma + eps * np.eye(Gamma.shape[1]), Gamma.T)


def torque_covariance(delta_fric: np.ndarray, delta_model: np.ndarray, bound_sigmas: float = 3.0) -> np.ndarray:
    """Σ_⋆ = diag(((δ_fric + δ_model,⋆)/3)^∘2) (8): bounds read as 3σ, added before scaling."""
    s = (np.asarray(delta_fric, dtype=float) + np.asarray(delta_model, dtype=float)) / bound_sigmas
    return np.diag(s * s)


def force_distribution(Gamma: np.ndarray, tau_ext: np.ndarray, Sigma: np.ndarray,
                       eps: float) -> tuple[np.ndarray, np.ndarray]:
    """(F̂, Γ_r⁺ Σ Γ_r⁺ᵀ): the mean and covariance of F_ext,⋆ (4), (9)."""
    P = regularized_pinv(Gamma, eps)
    return P @ np.asarray(tau_ext, dtype=float), P @ Sigma @ P.T


def calibrate_delta_model(tau_ext: np.ndarray, delta_fric: np.ndarray, bound_sigmas: float = 3.0,
                          delta_max: float | None = None) -> np.ndarray:
    r"""δ_model,⋆ per joint from free-motion samples (F = 0), by maximum likelihood under (8).

    Without contact τ̂_ext (2) is the deviation alone, which (7)–(8) model per joint i as
    τ̂_ext,i ~ N(0, s_i²), s_i = (δ_fric,i(p) + δ_model,i)/3. Given samples k (rows) of τ̂_ext and
    of δ_fric(p) (the same joint order), δ_model,i minimises the negative log-likelihood

        ℓ_i(δ) = Σ_k ln(δ_fric,ik + δ) + 9 τ̂²_ext,ik / (2 (δ_fric,ik + δ)²),   δ ≥ 0

    (3 = ``bound_sigmas``); with δ_fric constant this is δ = 3·rms(τ̂_ext,i) − δ_fric. Samples are
    taken as independent (correlated samples leave the estimate unbiased but make it noisier than
    their number suggests). Use samples of one state only: at rest for δ_model,stat, moving for
    δ_model,dyn. The bound stays the 3σ reading of eq. (8), so a calibrated δ is a smaller bound
    only where the data's spread is smaller.
    """
    from scipy.optimize import minimize_scalar

    r = np.asarray(tau_ext, dtype=float)
    a = np.asarray(delta_fric, dtype=float)
    if r.ndim != 2 or r.shape != a.shape or r.shape[0] < 2:
        raise ValueError("tau_ext and delta_fric: the same shape (samples, joints), ≥ 2 samples")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(a)) and np.all(a >= 0)):
        raise ValueError("tau_ext, delta_fric: finite; delta_fric ≥ 0")
    k2 = float(bound_sigmas) ** 2
    out = np.zeros(r.shape[1])
    for i in range(r.shape[1]):
        ri2, ai = r[:, i] ** 2, a[:, i]
        hi = delta_max if delta_max is not None else float(bound_sigmas * np.sqrt(ri2.max()) + 1e-9)

        def nll(d: float, ri2=ri2, ai=ai) -> float:
            s = ai + d
            return float(np.sum(np.log(s) + k2 * ri2 / (2.0 * s * s)))

        lo = 1e-12 if np.any(ai <= 0) else 0.0          # ln(0) at δ = 0 with a friction-free joint
        s0 = ai + lo
        if float(np.sum(1.0 / s0 - k2 * ri2 / s0 ** 3)) >= 0.0:   # ∂ℓ/∂δ ≥ 0 at 0: δ = 0
            continue
        res = minimize_scalar(nll, bounds=(lo, max(hi, 2 * lo)), method="bounded",
                              options={"xatol": 1e-7})
        out[i] = float(res.x)
    return out


# ------------------------------------------------------------------------------------------------
# Parameters
# ------------------------------------------------------------------------------------------------
class QuasiStaticParams(BaseModel):
    """Params of ``QuasiStaticEstimator`` (per-joint values in the paper's q order)."""

    model_config = ConfigDict(extra="forbid")

    urdf: str = "package:robots/soft_arm.urdf"   # path (relative to the config dir) or package:…
    tcp_frame: str = "tcp"                       # frame T whose origin F acts at
    joint_order: list[str] = Field(default_factory=lambda: list(PAPER_JOINTS))  # model joints q1..q7
    actuation: ActuationParams = Field(default_factory=ActuationParams)     # τ_act(p), δ_fric(p)
    delta_model_stat: PerJoint = Field(default_factory=lambda: list(DELTA_MODEL_STAT))   # N·m (5)
    delta_model_dyn: PerJoint = Field(default_factory=lambda: list(DELTA_MODEL_DYN))     # N·m (6)
    bound_sigmas: float = Field(3.0, gt=0.0)     # δ = bound_sigmas · σ (paper: 3, i.e. 99.73 %) (8)
    epsilon: float = Field(1e-8, gt=0.0, lt=1e-7)   # ε of the regularized pseudo-inverse (4), m²
    covariance: Literal["auto", "stat", "dyn"] = "auto"   # auto: Σ_stat at rest, Σ_dyn moving
    motion_threshold: PerJoint = 0.02            # rad/s: |q̇_i| above this on any joint → moving
    motion_hold_s: float = Field(0.1, ge=0.0)    # s: stay "moving" this long after the last motion
    velocity: Literal["input", "differentiate"] = "input"   # q̇: the joints' dq (NaN → differentiate)
    fd_window_s: float = Field(0.05, gt=0.0)     # s: finite-difference window of "differentiate"
    ctrl_direction: list[float] | None = None   # known direction of P_C,ctrl (16–18); e.g. [0, 0, -1]
    ctrl_frame: Literal["tcp", "base"] = "tcp"   # axes of ctrl_direction (tcp: z^T of eq. 17)
    publish: Literal["motion", "ctrl"] = "motion"   # which P_C is contact.p_contact (see module doc)
    contact: ContactParams = Field(default_factory=ContactParams)

    @model_validator(mode="after")
    def _check(self):
        if len(self.joint_order) != 7 or len(set(self.joint_order)) != 7:
            raise ValueError("joint_order: 7 distinct joint names (q1..q7)")
        for key in ("delta_model_stat", "delta_model_dyn", "motion_threshold"):
            v = _per_joint(getattr(self, key), 7, key)
            if np.any(v < 0) or (key == "motion_threshold" and np.any(v <= 0)):
                raise ValueError(f"{key}: values must be {'> 0' if key == 'motion_threshold' else '>= 0'}")
        if self.ctrl_direction is not None and (len(self.ctrl_direction) != 3 or not any(self.ctrl_direction)):
            raise ValueError("ctrl_direction: 3 numbers, not all zero (or null)")
        if self.publish == "ctrl" and self.ctrl_direction is None:
            raise ValueError("publish: ctrl needs a ctrl_direction")
        if self.contact.direction is not None:
            raise ValueError("contact.direction: set ctrl_direction (and ctrl_frame, publish: ctrl) instead")
        return self


def _get(group: Any, key: str, default: Any = None) -> Any:
    """A field of a signal group: mapping key (GroupView, dict) or attribute."""
    if isinstance(group, (dict, Mapping)):
        return group.get(key, default)
    return getattr(group, key, default)


# ------------------------------------------------------------------------------------------------
# Estimator
# ------------------------------------------------------------------------------------------------
class QuasiStaticEstimator(Estimator):
    """Eqs. (2)–(14), (16)–(18) of Pilch et al. on (pressures, joints); see the module docstring."""

    inputs: ClassVar[tuple[str, ...]] = ("pressures", "joints")
    params_model: ClassVar[type[Any] | None] = QuasiStaticParams
    convention: ClassVar[str] = ON_ROBOT

    def __init__(self, name: str, model: pin.Model, params: QuasiStaticParams | None = None,
                 joint_names: Sequence[str] | None = None):
        super().__init__(name)
        params = params or QuasiStaticParams()
        self.params = params
        if model.nv != 7 or model.nq != 7:
            raise ValueError(f"the soft-arm model must have 7 revolute joints (nq = nv = 7), not {model.nv}")
        self.model = model
        self.data = model.createData()
        self.frame = params.tcp_frame
        self.frame_id = frame_id(model, params.tcp_frame)
        self._R = self._rotation_view()          # rotation base ← TCP, updated by the Jacobian call
        model_joints = [model.names[i] for i in range(1, model.njoints)]
        missing = [n for n in params.joint_order if n not in model_joints]
        if missing:
            raise ValueError(f"joint_order names {missing} are not model joints ({model_joints})")
        # model velocity index k ← paper index paper_of_model[k]
        pos = {n: model.joints[model.getJointId(n)].idx_v for n in params.joint_order}
        self.paper_of_model = np.empty(7, dtype=np.intp)
        for i, n in enumerate(params.joint_order):
            self.paper_of_model[pos[n]] = i
        self.model_joint_names = tuple(model_joints)
        self.paper_joint_names = tuple(params.joint_order)
        idx = self.paper_of_model
        self.actuation = Actuation(params.actuation, row_index=idx)
        self.chambers = self.actuation.chambers
        self.n_chambers = n = self.actuation.n
        k = float(params.bound_sigmas)
        self.delta_model = np.stack([_per_joint(params.delta_model_stat, 7, "delta_model_stat")[idx],
                                     _per_joint(params.delta_model_dyn, 7, "delta_model_dyn")[idx]])
        self.eps = float(params.epsilon)
        thr = _per_joint(params.motion_threshold, 7, "motion_threshold")[idx]
        self._inv_thr = 1.0 / thr                                  # model order
        self._inv_thr_uniform = float(self._inv_thr[0]) if np.all(thr == thr[0]) else None
        self.motion_hold_s = float(params.motion_hold_s)
        self.fd_window_s = float(params.fd_window_s)
        self._use_dq = params.velocity == "input"
        self.force_mode = {"auto": -1, "stat": 0, "dyn": 1}[params.covariance]

        # hot-path constants: [[A, b], [C/3, δ0/3]] so that one dot gives τ_act and δ_fric/3,
        # and δ_model/3 (2×7) — then s_⋆ = δ_fric/3 + δ_model,⋆/3 and Σ_⋆ = diag(s_⋆²) (8)
        self._stacked = self.actuation.stacked.copy()
        self._stacked[7:] /= k
        self._dm_k = self.delta_model / k
        self._sqrt_eps_cols = math.sqrt(self.eps)

        # contact: published detector and the known direction of P_C,ctrl
        c = params.contact
        self.ctrl_tcp = params.ctrl_frame == "tcp"
        self._d_ctrl = None if params.ctrl_direction is None else \
            np.asarray(params.ctrl_direction, dtype=float) / np.linalg.norm(params.ctrl_direction)
        # known direction in base axes (a list of floats; refreshed every step for ctrl_frame: tcp)
        self._d_base = None if self._d_ctrl is None else self._d_ctrl.tolist()
        self._d_buf = np.zeros(3)
        self.publish_ctrl = params.publish == "ctrl"
        self.detector = ContactDetector(c.threshold, c.release, c.min_force, c.release_force,
                                        self._d_ctrl if self.publish_ctrl else None)

        # input index maps (joints: by name, else paper order; pressures: by name, else config order)
        self._joint_names_obj: Any = object()
        self._set_joint_index(self._joint_index(joint_names))
        self._p_names_obj: Any = object()
        self._p_index: np.ndarray | None = None
        self.input_error: str | None = None   # why the last inputs could not be used (logged once)

        # workspace
        self.q = np.zeros(7)                 # model order
        self.dq = np.zeros(7)
        self.p_ext = np.zeros(n + 1)         # [p; 1]
        self.p_ext[n] = 1.0
        self.p = self.p_ext[:n]
        self._tc = np.zeros(14)              # [τ_act; δ_fric/3]
        self.tau_act = self._tc[:7]
        self._dfric_k = self._tc[7:]
        self.tau_ext = np.zeros(7)           # τ̂_ext (2)
        self._Jaug = np.zeros((3, 10))       # [Γᵀ | √ε I]: Jaug Jaugᵀ = ΓᵀΓ + εI
        self._Jaug[:, 7:] = self._sqrt_eps_cols * np.eye(3)
        self.Gamma_T = self._Jaug[:, :7]     # Γᵀ = J_LWA[:3] (view)
        self.G = np.zeros((3, 3))            # ΓᵀΓ + εI
        self.Gamma_pinv = np.zeros((3, 7))   # Γ_r⁺ (4)
        self.force = np.zeros(3)             # F̂ (4)
        self.S = np.zeros((2, 7))            # s_⋆ = (δ_fric + δ_model,⋆)/3, then s_⋆²: diag Σ_⋆ (8)
        self._XW = np.zeros((2, 3, 7))
        self.Sigma_F = np.zeros((2, 3, 3))   # Γ_r⁺ Σ_⋆ Γ_r⁺ᵀ, ⋆ = stat, dyn (9)
        self._absdq = np.zeros(7)
        self._q_fd = np.zeros(7)
        self.compiled = _qs_terms is not None
        self._Sigma_F_rows = self.Sigma_F.reshape(2, 9)          # (a view, for the kernel)
        self._qs_head = pinned((self._stacked, self.p_ext))
        self._qs_tail = pinned((self._dm_k, self._sqrt_eps_cols, float(self.detector.force_level), self._tc,
                                self.tau_ext, self.Gamma_pinv, self.force, self.S, self._Sigma_F_rows))
        self.reset()

    # -- construction ------------------------------------------------------------------------------
    @classmethod
    def from_config(cls, name: str, params: Any, setup: SetupContext) -> "QuasiStaticEstimator":
        if isinstance(params, Mapping) or params is None:
            params = cls.params_model.model_validate(params or {})
        model = load_model(params.urdf, setup.config_dir)
        return cls(name, model, params, joint_names=setup.joint_names or None)

    @classmethod
    def default(cls, name: str = "quasi_static", **overrides: Any) -> "QuasiStaticEstimator":
        """With the shipped model (``package:robots/soft_arm.urdf``) and ``overrides`` as params."""
        params = QuasiStaticParams.model_validate(overrides)
        return cls(name, load_model(params.urdf), params)

    def _rotation_view(self) -> np.ndarray | None:
        """A numpy view of data.oMf[tcp].rotation that follows computeFrameJacobian (eigenpy maps
        the Eigen storage); None if this binding returns copies (then it is fetched per step)."""
        m, d, fid = self.model, self.data, self.frame_id
        self._tcp_pose = d.oMf[fid]           # keep the owner of the view alive
        R = self._tcp_pose.rotation
        ref = m.createData()
        q = pin.neutral(m)
        for k in (0.3, -0.4):
            pin.computeFrameJacobian(m, d, q + k, fid, pin.LOCAL_WORLD_ALIGNED)
            pin.framesForwardKinematics(m, ref, q + k)
            if not np.allclose(R, ref.oMf[fid].rotation, rtol=0.0, atol=1e-12):
                return None
        return R

    @property
    def delta_fric(self) -> np.ndarray:
        """δ_fric(p) of the last step (model order), N·m."""
        return self._dfric_k * float(self.params.bound_sigmas)

    def tcp_rotation(self) -> np.ndarray:
        """Rotation base ← TCP at the last step's q."""
        return (self._R if self._R is not None else self.data.oMf[self.frame_id].rotation).copy()

    def _joint_index(self, names: Sequence[str] | None) -> np.ndarray | None:
        """model-order q[k] = input[index[k]]; None: input already in model order."""
        if names:
            names = list(names)
            known = set(self.model_joint_names)
            hits = [n in known for n in names]
            if any(hits):
                if len(names) != 7 or not all(hits):
                    missing = [m for m in self.model_joint_names if m not in names]
                    raise ValueError(f"joints {missing} missing from the inputs {names}")
                idx = np.array([names.index(m) for m in self.model_joint_names], dtype=np.intp)
                return None if np.array_equal(idx, np.arange(7)) else idx
            if len(names) != 7:
                raise ValueError(f"{len(names)} joint inputs for a 7-joint model")
            if sorted(names) == [f"q{i}" for i in range(1, 8)]:     # named q1..q7 (paper order)
                pos = [names.index(f"q{i + 1}") for i in self.paper_of_model]
                idx = np.array(pos, dtype=np.intp)
                return None if np.array_equal(idx, np.arange(7)) else idx
        idx = self.paper_of_model      # unnamed: paper order q1..q7
        return None if np.array_equal(idx, np.arange(7)) else idx.copy()

    def _set_joint_index(self, index: np.ndarray | None) -> None:
        self._q_index = index
        inv = np.arange(7) if index is None else np.argsort(index)   # input i → model inv[i]
        self._inv_thr_in = self._inv_thr[inv].tolist()

    def _chamber_index(self, names: Sequence[str] | None, n_in: int) -> np.ndarray | None:
        if names:
            names = list(names)
            missing = [c for c in self.chambers if c not in names]
            if missing:
                raise ValueError(f"chambers {missing} missing from the pressure inputs")
            idx = np.array([names.index(c) for c in self.chambers], dtype=np.intp)
            return None if len(names) == self.n_chambers and np.array_equal(idx, np.arange(len(idx))) else idx
        if n_in != self.n_chambers:
            raise ValueError(f"{n_in} pressures for {self.n_chambers} configured chambers")
        return None

    def reset(self) -> None:
        self.detector.reset()
        self._moving_until = -math.inf
        self._t_fd: float | None = None
        self.dq.fill(0.0)
        self.moving = False
        self.have_estimate = False
        self.force.fill(0.0)
        self.Sigma_F[:] = np.eye(3) * 1e6    # nothing estimated yet
        self.mode = 0
        self.n_invalid = 0
        self._last_extra: dict[str, Any] = {"p_c": {"stat": 0.5, "dyn": 0.5, "ctrl": None}}
        self._last_wrench = GaussianWrench(-math.inf, self.frame, ON_ROBOT, np.zeros(3), None,
                                           np.eye(3) * 1e6, False)      # nothing estimated yet

    # -- step --------------------------------------------------------------------------------------
    def _load(self, joints: Any, pressures: Any) -> Any:
        """q and p into the workspace (model / chamber order); returns the dq input (or None)."""
        if type(joints) is dict:
            q_src, dq_src = joints["q"], joints.get("dq")
        else:
            jn = getattr(joints, "names", None)
            if jn is not self._joint_names_obj:
                self._set_joint_index(self._joint_index(jn) if jn else self._q_index)
                self._joint_names_obj = jn
            q_src, dq_src = _get(joints, "q"), _get(joints, "dq")
        if type(q_src) is not np.ndarray:
            q_src = np.asarray(q_src, dtype=float)
        if self._q_index is None:
            self.q[:] = q_src
        else:
            self.q[:] = q_src[self._q_index]
        if type(pressures) is dict:
            p_src, pn = pressures["p"], None
        else:
            p_src, pn = _get(pressures, "p"), getattr(pressures, "names", None)
        if type(p_src) is not np.ndarray:
            p_src = np.asarray(p_src, dtype=float)
        if pn is not self._p_names_obj:
            self._p_index = self._chamber_index(pn, p_src.shape[0])
            self._p_names_obj = pn
        if self._p_index is None:
            self.p[:] = p_src
        else:
            self.p[:] = p_src[self._p_index]
        return dq_src

    def _update_motion(self, t: float, dq_src: Any) -> None:
        """moving ⇔ |q̇_i| > threshold_i on any joint (held for motion_hold_s)."""
        speed = math.nan
        if dq_src is not None:
            v = dq_src.tolist() if type(dq_src) is np.ndarray else [float(x) for x in dq_src]
            if len(v) != 7:
                raise ValueError(f"joints.dq: expected 7 values, got {len(v)}")
            if self._inv_thr_uniform is not None:
                speed = max(max(v), -min(v)) * self._inv_thr_uniform
            else:
                speed = max(abs(x) * k for x, k in zip(v, self._inv_thr_in))
            total = sum(v)
            if total != total:       # NaN anywhere
                speed = math.nan
        if speed != speed:           # dq missing / NaN: finite differences of q over fd_window_s
            if self._t_fd is None or not (t > self._t_fd):
                if self._t_fd is None:
                    self.dq.fill(0.0)
                np.copyto(self._q_fd, self.q)
                self._t_fd = t
            elif t - self._t_fd >= self.fd_window_s:
                np.subtract(self.q, self._q_fd, out=self.dq)
                self.dq *= 1.0 / (t - self._t_fd)
                np.copyto(self._q_fd, self.q)
                self._t_fd = t
            np.abs(self.dq, out=self._absdq)
            self._absdq *= self._inv_thr
            speed = float(self._absdq.max())
        if speed > 1.0:
            self._moving_until = t + self.motion_hold_s
            self.moving = True
        else:
            self.moving = t < self._moving_until

    def step(self, t: float, inputs: Mapping[str, Any], valid: bool) -> EstimatorOutput:
        if not valid:
            return self._held(t)
        try:
            dq_src = self._load(inputs["joints"], inputs["pressures"])
        except (ValueError, IndexError, KeyError, TypeError) as exc:   # names / shapes don't fit
            if str(exc) != self.input_error:
                self.input_error = str(exc)
                log.error("estimator %s: inputs do not match the configuration: %s", self.name, exc)
            return self._held(t)
        self.input_error = None
        self._update_motion(t, dq_src if self._use_dq else None)
        model, data, q = self.model, self.data, self.q
        g = pin.computeGeneralizedGravity(model, data, q)      # N(q)
        J = pin.computeFrameJacobian(model, data, q, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
        projections = self._terms_compiled(g, J) if self.compiled else self._terms(g, J)
        if projections is None:                                 # singular, or F̂ not finite
            return self._held(t)
        mode = self.force_mode
        if mode < 0:
            mode = 1 if self.moving else 0
        self.mode = mode
        self.have_estimate = True
        F, S_pub = self.force, self.Sigma_F[mode]
        est, other = projections[mode], projections[1 - mode]  # along the estimated direction

        d_ctrl = None
        if self._d_ctrl is not None:
            if self.ctrl_tcp:                                   # z^T-based direction in base axes
                R = self._R if self._R is not None else data.oMf[self.frame_id].rotation
                d_ctrl = np.dot(R, self._d_ctrl, out=self._d_buf).tolist()
            else:
                d_ctrl = self._d_base
            if self.publish_ctrl:
                self.detector.direction = d_ctrl
        if self.publish_ctrl:                                   # published P_C with hysteresis
            contact = self.detector.update(F, S_pub, True)      # (16)–(18)
            ctrl = self.detector.last
        else:
            contact = self.detector.decide(est)                 # (10)–(14)
            ctrl = None if d_ctrl is None else p_contact_known(F, S_pub, d_ctrl)     # (16)–(18)
        stat, dyn = (est, other) if mode == 0 else (other, est)
        if ctrl is None:
            extra = {"p_c": {"stat": stat.p, "dyn": dyn.p, "ctrl": None},
                     "sigma_c": {"stat": stat.sigma_C, "dyn": dyn.sigma_C, "ctrl": None},
                     "mu_c": {"est": est.mu_C, "ctrl": None}, "moving": self.moving}
        else:
            extra = {"p_c": {"stat": stat.p, "dyn": dyn.p, "ctrl": ctrl.p},
                     "sigma_c": {"stat": stat.sigma_C, "dyn": dyn.sigma_C, "ctrl": ctrl.sigma_C},
                     "mu_c": {"est": est.mu_C, "ctrl": ctrl.mu_C}, "moving": self.moving}
        self._last_extra = extra
        wrench = GaussianWrench(t, self.frame, ON_ROBOT, F.copy(), None, self.Sigma_F[mode].copy(), True)
        self._last_wrench = wrench
        return EstimatorOutput(wrench, contact, extra)

    def _terms(self, g: np.ndarray, J: np.ndarray) -> tuple[Projection, Projection] | None:
        """Eqs. (2)–(14) after N(q) and J_LWA: τ̂_ext, Γ_r⁺, F̂, both Σ_F,⋆ into the workspace, and
        P_C along the estimated direction under Σ_F,stat and Σ_F,dyn; None when ΓᵀΓ + εI is
        singular or F̂ is not finite. The numpy reference of :meth:`_terms_compiled`."""
        np.dot(self._stacked, self.p_ext, out=self._tc)         # τ_act = A p + b; δ_fric(p)/3
        np.maximum(self._dfric_k, 0.0, out=self._dfric_k)
        np.subtract(g, self.tau_act, out=self.tau_ext)          # τ̂_ext = N(q) − τ_act      (2)
        self.Gamma_T[:] = J[:3]                                 # Γᵀ = J_LWA,trans         (3)
        np.dot(self._Jaug, self._Jaug.T, out=self.G)           # ΓᵀΓ + εI
        _, X, info = _dposv(self.G, self.Gamma_T)               # Γ_r⁺ = (ΓᵀΓ + εI)⁻¹Γᵀ    (4)
        if info != 0:
            return None
        self.Gamma_pinv[:] = X
        F = self.force
        np.dot(X, self.tau_ext, out=F)                          # F̂ = Γ_r⁺ τ̂_ext          (4)
        S = self.S
        np.add(self._dfric_k, self._dm_k, out=S)                # (δ_fric + δ_model,⋆)/3
        np.square(S, out=S)                                     # diag Σ_⋆               (8)
        np.multiply(X, S[:, None, :], out=self._XW)
        np.matmul(self._XW, X.T, out=self.Sigma_F)              # Γ_r⁺ Σ_⋆ Γ_r⁺ᵀ         (9)
        if not math.isfinite(float(F[0] + F[1] + F[2])):
            return None
        level = self.detector.force_level
        return (p_contact_estimated(F, self.Sigma_F[0], level),                         # (10)–(14)
                p_contact_estimated(F, self.Sigma_F[1], level))

    def _terms_compiled(self, g: np.ndarray, J: np.ndarray) -> tuple[Projection, Projection] | None:
        """:meth:`_terms` in one call (``_momentum.quasi_static_terms``)."""
        r = _qs_terms(*self._qs_head, g, J, *self._qs_tail)
        if not r:                                               # None (singular) or False (not finite)
            return None
        a, b = r
        return (_new_projection(Projection, (a[0], a[1], a[2], None if len(a) == 3 else np.array(a[3:]))),
                _new_projection(Projection, (b[0], b[1], b[2], None if len(b) == 3 else np.array(b[3:]))))

    def _held(self, t: float) -> EstimatorOutput:
        """Invalid input (stale, NaN, singular): the last valid estimate, marked invalid."""
        self.n_invalid += 1
        last = self._last_wrench
        wrench = GaussianWrench(t, self.frame, ON_ROBOT, last.force.copy(), None, last.cov.copy(), False)
        contact = self.detector.update(last.force, last.cov, False)
        return EstimatorOutput(wrench, contact, dict(self._last_extra))


# ------------------------------------------------------------------------------------------------
# Micro-benchmark
# ------------------------------------------------------------------------------------------------
def measure_step_time(n_steps: int = 20000, batch: int = 500, seed: int = 0,
                      clock: Any = None, compiled: bool | None = None, **params: Any) -> np.ndarray:
    """Per-step times (µs, one mean per batch) of the default estimator on varying inputs.

    ``clock`` defaults to ``time.perf_counter`` (wall); ``time.thread_time`` gives CPU time,
    which on a shared machine leaves out the time the thread was preempted. ``compiled``: False
    times the numpy path (None: the default, compiled where built). ``params`` go to
    ``QuasiStaticParams`` (e.g. ``ctrl_direction=[0, 0, -1]``).
    """
    import time

    est = QuasiStaticEstimator.default(**params)
    if compiled is not None:
        est.compiled = bool(compiled) and _qs_terms is not None
    rng = np.random.default_rng(seed)
    qs = rng.uniform(0.1, 0.8, (n_steps, 7))
    dqs = rng.normal(0.0, 0.02, (n_steps, 7))
    ps = rng.uniform(150e3, 350e3, (n_steps, est.n_chambers))
    joints = {"q": qs[0], "dq": dqs[0]}
    pres = {"p": ps[0]}
    inputs = {"joints": joints, "pressures": pres}
    step = est.step
    clock = clock or time.perf_counter
    means = []
    for b0 in range(0, n_steps - batch + 1, batch):
        t0 = clock()
        for k in range(b0, b0 + batch):
            joints["q"] = qs[k]
            joints["dq"] = dqs[k]
            pres["p"] = ps[k]
            step(k * 1e-3, inputs, True)
        means.append((clock() - t0) / batch)
    return np.array(means[1:]) * 1e6


if __name__ == "__main__":  # pragma: no cover
    import time as _time
    _paths = (("compiled", True), ("numpy", False)) if _qs_terms is not None else (("numpy", False),)
    for _label, _clock in (("wall", _time.perf_counter), ("cpu", _time.thread_time)):
        for _path, _compiled in _paths:
            us = measure_step_time(clock=_clock, compiled=_compiled)
            print(f"QuasiStaticEstimator step, {_path} ({_label} time): median {np.median(us):.1f} µs, "
                  f"best batch {us.min():.1f} µs (target ≤ 25 µs)")
