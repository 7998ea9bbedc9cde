"""Shared machinery of the generalized-momentum estimators (Kalman filter and momentum observers).

``MomentumTerms`` computes, in preallocated arrays, everything the momentum formulation of
the dynamics needs at one sample (Wahrburg et al., eqs. 1–5, with this project's convention):

    M(q) q̈ + C q̇ + g + τ_fric = τ_joint + Jᵀ f        (f: wrench ON the robot, at the TCP,
    p = M(q) q̇                                          base axes, LWA frame Jacobian)
    ṗ = u + Jᵀ f,   u = τ_joint − τ̂_fric − g + Cᵀ q̇      (using Ṁ = C + Cᵀ)

``MomentumParams`` holds the parameters every momentum estimator shares, and
``MomentumEstimator`` the shared stepping logic: reading the ``joints`` inputs, the sample
period t − t_prev (clamped to [0.2, 5] × the nominal period), validity and outage handling,
and building the EstimatorOutput with its contact probability.

Noise parameter units (shared by all momentum estimators). The per-joint variances are the
variances of *samples* as identified at the sampling period T₀ = ``noise_sample_period_s``
(default: the setup's nominal cycle period):

* ``Q_qdot``: variance of the measured q̇, (rad/s)²;
* ``Q_p_standstill`` / ``Q_p_moving``: variance of the friction-model error τ̃_fric − τ̂_fric,
  (N·m)², switched per joint at |q̇_i| = β_i (eq. 16).

Treated as white noise, their power spectral densities are T₀ times these (the continuous
Q_c,p in (N·m)²·s, R_c = T₀·M Q_q̇ Mᵀ in (N·m·s)²·s), so that the discrete covariances of the
paper's eq. (11) (T·Q_c,p and R_c/T) equal the identified sample variances at T = T₀.

The friction-model error is not white where a joint sticks: at standstill the friction takes
whatever value inside the stiction band holds the joint, and keeps it (the paper's remark on
Fig. 3). A filter that takes its sample variance for white noise at T₀ averages it down over
its own time constant and trusts a stuck joint far too much. ``Q_p_correlation_standstill_s`` /
``Q_p_correlation_moving_s`` (integrated correlation times τ = T₀·Σ_k ρ_k over all lags, from
``calibration.correlation_time``) make the PSD σ²·τ — the low-frequency level of the coloured
error, which is what a filter that averages over ≫ τ sees; None keeps τ = T₀ (white).
"""
from __future__ import annotations

import json

from abc import abstractmethod
from collections.abc import Mapping
from typing import Annotated, Any, ClassVar, Sequence

import numpy as np
import pinocchio as pin
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, PositiveFloat
from scipy.linalg.lapack import dposv as _dposv

from gatewayd.compiled import PURE_PYTHON

from .base import ON_ROBOT, ContactEstimate, Estimator, EstimatorOutput, GaussianWrench, SetupContext
from .contact import ContactDetector, ContactParams, Projection, _new_projection
from .friction import (FrictionModel, FrictionParams, NonNegPerJoint, PosPerJoint, per_joint,  # noqa: F401
                       speed_dependent_variance)
from .identification import consistency_problem, with_inertial
from .model import frame_id, load_model

T_CLAMP = (0.2, 5.0)   # the sample period is clamped to this multiple of the nominal period

# pinocchio entry points of the hot path, bound once
_crba = pin.crba
_coriolis_matrix = pin.computeCoriolisMatrix
_gravity = pin.computeGeneralizedGravity
_get_frame_jacobian = pin.getFrameJacobian
_LWA = pin.LOCAL_WORLD_ALIGNED
_copyto = np.copyto
_multiply = np.multiply
_empty, _array = np.empty, np.array

try:                                   # compiled terms and step helpers (estimators/_momentum.c)
    from ._momentum import copy_pairs as _copy_pairs, pin as _pin, rigid_terms as _rigid_terms, \
        speed_variance as _speed_variance, wrench_output as _wrench_output
except ImportError:                    # not built: pinocchio and numpy (the reference code)
    _copy_pairs = _pin = _rigid_terms = _speed_variance = _wrench_output = None
if PURE_PYTHON:
    _copy_pairs = _pin = _rigid_terms = _speed_variance = _wrench_output = None


def pinned(args: tuple) -> tuple:
    """A kernel's argument tuple, built once, with each array's buffer held (``_momentum.pin``):
    the call then skips acquiring and releasing every buffer. Only for arrays that never move
    (the workspaces); other items are kept as they are."""
    if _pin is None:
        return args
    return tuple(_pin(a) if type(a) is np.ndarray else a for a in args)

_REVOLUTE_AXES = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0),
                  "JointModelRZ": (0.0, 0.0, 1.0)}


def _rigid_model(model: pin.Model, fid: int) -> np.ndarray | None:
    """The model packed for ``rigid_terms`` (layout in estimators/_momentum.c), or None when it
    has a joint that is not a 1-DOF revolute one (those models take the pinocchio path)."""
    N = model.nv
    if model.nq != N or N > 64:
        return None
    out = [float(N), 0.0, *model.frames[fid].placement.translation, *model.gravity.linear]
    out[1] = float(model.frames[fid].parentJoint)
    for i in range(1, model.njoints):
        j = model.joints[i]
        name = j.shortname()
        if j.nq != 1 or j.nv != 1 or j.idx_v != i - 1:
            return None
        if name in _REVOLUTE_AXES:
            axis = _REVOLUTE_AXES[name]
        elif name == "JointModelRevoluteUnaligned":
            axis = tuple(j.extract().axis)
        else:
            return None
        X, Y = model.jointPlacements[i], model.inertias[i]
        out += [float(model.parents[i]), *X.rotation.ravel(), *X.translation, *axis,
                Y.mass, *Y.lever, *Y.inertia.ravel(), float(model.armature[i - 1])]
    packed = np.array(out, dtype=np.float64)
    packed.setflags(write=False)
    return packed


def spd_solve(S: np.ndarray, B: np.ndarray) -> np.ndarray:
    """X = S⁻¹B for symmetric positive-definite S (Cholesky, LAPACK dposv).

    A solve, never an inverse. dposv costs ≈ 3 µs for a 7×7 system against ≈ 11 µs for
    ``np.linalg.solve`` (numpy's gufunc overhead); if S is not numerically positive definite
    we fall back to ``np.linalg.solve`` (LU with pivoting).
    """
    _, X, info = _dposv(S, B)
    if info != 0:
        X = np.linalg.solve(S, B)
    return X


def per_ext(value: float | Sequence[float], n_ext: int, name: str) -> np.ndarray:
    """A per-wrench-component parameter: scalar, n_ext values, or 6 values (first 3 for forces)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n_ext, float(arr))
    elif arr.shape == (6,) and n_ext == 3:
        arr = arr[:3].copy()
    elif arr.shape != (n_ext,):
        raise ValueError(f"{name}: expected one value or {n_ext} values, got {arr.size}")
    arr.setflags(write=False)
    return arr


class MomentumTerms:
    """M, p = M q̇, Cᵀq̇, g, J (LWA at the TCP frame), τ̂_fric and u for one sample.

    The Model/Data split: ``model`` and the friction coefficients are immutable; ``data`` and
    the arrays below are the workspace that ``compute`` overwrites. ``JT`` is Jᵀ restricted to
    the n_ext estimated wrench components (a view of ``J``).

    ``input_index`` maps input order to model order: model_vector = input_vector[input_index]
    (None: the inputs are in the model's velocity order).
    """

    def __init__(
        self,
        model: pin.Model,
        frame: str,
        n_ext: int = 6,
        friction: FrictionModel | None = None,
        input_index: np.ndarray | None = None,
    ):
        if n_ext not in (3, 6):
            raise ValueError("n_ext must be 6 (wrench) or 3 (point contact, force only)")
        self.model = model
        self.data = model.createData()
        self.frame = frame
        self.frame_id = frame_id(model, frame)
        self.N = N = model.nv
        self.n_ext = n_ext
        self.friction = friction if friction is not None else FrictionModel.zero(N)
        if self.friction.n != N:
            raise ValueError(f"friction model has {self.friction.n} joints, robot model {N}")
        if input_index is not None:
            input_index = np.asarray(input_index, dtype=np.intp)
            if sorted(input_index.tolist()) != list(range(N)):
                raise ValueError("input_index must be a permutation of the joints")
            if np.array_equal(input_index, np.arange(N)):
                input_index = None
        self.input_index = input_index
        self._setup_configuration()
        # shared by several estimators (SetupContext.shared): a sample is loaded and computed
        # once, by the first estimator that steps on it; the others read the same arrays
        self.shared = False
        self._loaded_key: Any = None
        self._computed_key: Any = None
        # workspace (some vectors are rows of a stack so that one product combines them)
        self.q = np.zeros(N)
        self._fric_in = np.zeros(3 * N)     # [q̇, sgn q̇, sgn q̇ · exp(−(q̇/v_S)²)] for the friction model
        self.dq = self._fric_in[:N]
        self._sgn, self._stribeck = self._fric_in[N:2 * N], self._fric_in[2 * N:]
        self._u_terms = np.zeros((4, N))    # rows τ_joint, τ̂_fric, g, Cᵀq̇:  u = [1, −1, −1, 1] · rows
        self.tau, self.tau_fric, self.g, self.CTdq = self._u_terms
        self._u_coef = np.array([1.0, -1.0, -1.0, 1.0])
        self.M = np.zeros((N, N))
        self.p = np.zeros(N)
        self.J = np.zeros((6, N))
        self.JT = self.J[:n_ext].T          # view: (N, n_ext)
        self.u = np.zeros(N)
        self._shape = (N,)
        # pinocchio's Python crba fills the lower triangle from the upper one (M exactly
        # symmetric, so symmetrizing would be a no-op); check once rather than assume it
        qc = self.configuration()
        M0 = pin.crba(model, self.data, qc)
        self._crba_symmetric = bool(np.array_equal(M0, M0.T))
        # the compiled path: one call for everything compute() does (None: pinocchio's calls)
        packed = _rigid_model(model, self.frame_id) if _rigid_terms is not None else None
        self._c_all = self._c_args = None
        if packed is not None:
            f = self.friction
            coef = np.array([f.c_C, f.c_S, f._neg_inv_vS2, f.c_V], dtype=np.float64)
            self._c_all = self._c_args = pinned((packed, coef, self.q, self.dq, self.tau, self.M,
                                                 self.p, self.CTdq, self.J, self.g, self.tau_fric,
                                                 self.u))
        # what compute() touches, fetched with one attribute load (the arrays never move)
        self._hot = (model, self.data, self.frame_id, self.M, self.M.dot, self.p, self.dq,
                     self.dq.dot, self.CTdq, self.J, self.g, self.friction._stacked,
                     self._fric_in, self._sgn, self._stribeck, self.tau_fric, self._u_coef.dot,
                     self._u_terms, self.u)

    # -- configuration vector: revolute (nq = 1) and unbounded revolute (cos, sin) joints --------
    def _setup_configuration(self) -> None:
        m = self.model
        simple_q, simple_v, rub_q, rub_v = [], [], [], []
        for j in list(m.joints)[1:]:
            if j.nq == 1 and j.nv == 1:
                simple_q.append(j.idx_q)
                simple_v.append(j.idx_v)
            elif j.nq == 2 and j.nv == 1:
                rub_q.append(j.idx_q)
                rub_v.append(j.idx_v)
            else:
                raise ValueError(f"joint type {j.shortname()} is not supported (revolute/prismatic only)")
        self._identity_config = m.nq == m.nv and simple_q == simple_v
        self._simple = (np.array(simple_q, dtype=np.intp), np.array(simple_v, dtype=np.intp))
        self._rub = (np.array(rub_q, dtype=np.intp), np.array(rub_v, dtype=np.intp))
        self.q_config = pin.neutral(m)

    def configuration(self) -> np.ndarray:
        """Pinocchio's configuration vector for the joint angles in ``self.q``."""
        if self._identity_config:
            return self.q
        qc = self.q_config
        sq, sv = self._simple
        qc[sq] = self.q[sv]
        rq, rv = self._rub
        if rq.size:
            angles = self.q[rv]
            qc[rq] = np.cos(angles)
            qc[rq + 1] = np.sin(angles)
        return qc

    def _load(self, dst: np.ndarray, src: Any, name: str) -> None:
        if type(src) is not np.ndarray:
            src = np.asarray(src, dtype=np.float64)
        if src.shape != dst.shape:
            raise ValueError(f"joints.{name}: expected {dst.shape[0]} values, got shape {src.shape}")
        if self.input_index is None:
            np.copyto(dst, src)
        else:
            np.take(src, self.input_index, out=dst)

    def load_joints(self, joints: Any) -> None:
        """Copy ``joints.q``, ``.dq``, ``.tau`` (attributes or mapping keys) into the workspace."""
        if isinstance(joints, dict) or isinstance(joints, Mapping):   # (dict first: no ABC check)
            q, dq, tau = joints["q"], joints["dq"], joints["tau"]
        else:
            q, dq, tau = joints.q, joints.dq, joints.tau
        shape = self._shape
        if (self.input_index is None and type(q) is np.ndarray and type(dq) is np.ndarray
                and type(tau) is np.ndarray and q.shape == shape and dq.shape == shape
                and tau.shape == shape):                 # the common case, without the checks below
            np.copyto(self.q, q)
            np.copyto(self.dq, dq)
            np.copyto(self.tau, tau)
            return
        self._load(self.q, q, "q")
        self._load(self.dq, dq, "dq")
        self._load(self.tau, tau, "tau")

    def load_sample(self, joints: Any, key: Any) -> None:
        """:meth:`load_joints`, skipped when the same ``key`` was loaded last (None: always load)."""
        if key is None or key != self._loaded_key:
            self.load_joints(joints)
            self._loaded_key = key
            self._computed_key = None

    def compute_sample(self, key: Any) -> None:
        """:meth:`compute`, skipped when the same ``key`` was computed last (None: always)."""
        if key is None or key != self._computed_key:
            self.compute()
            self._computed_key = key

    @property
    def compiled(self) -> bool:
        """Whether :meth:`compute` runs the compiled ``rigid_terms`` (settable: False selects the
        reference; True needs the extension and a model of revolute joints)."""
        return self._c_args is not None

    @compiled.setter
    def compiled(self, value: bool) -> None:
        if value and self._c_all is None:
            raise RuntimeError("rigid_terms is not available for this model (extension not built, "
                               "GATEWAYD_PURE_PYTHON set, or a joint that is not revolute)")
        self._c_args = self._c_all if value else None

    def compute(self) -> None:
        """All terms at the loaded (q, q̇, τ_joint): one call of the compiled ``rigid_terms``
        where the model is a tree of revolute joints, else :meth:`compute_reference`."""
        c_args = self._c_args
        if c_args is not None:
            _rigid_terms(*c_args)
        else:
            self.compute_reference()

    def compute_reference(self) -> None:
        """:meth:`compute` with pinocchio (crba, Coriolis matrix, frame Jacobian, gravity) and
        numpy: the reference of the compiled path."""
        (model, data, fid, M, M_dot, p, dq, dq_dot, CTdq, J, g, friction, fric_in, sgn, stribeck,
         tau_fric, u_coef_dot, u_terms, u) = self._hot
        qc = self.q if self._identity_config else self.configuration()
        Mraw = _crba(model, data, qc)
        if self._crba_symmetric:
            _copyto(M, Mraw)
        else:
            np.add(Mraw, Mraw.T, M)                         # symmetrize
            M *= 0.5
        M_dot(dq, p)                                        # p = M(q) q̇
        C = _coriolis_matrix(model, data, qc, dq)           # (also fills data.J, data.oMi)
        dq_dot(C, CTdq)                                     # Cᵀ q̇ = (q̇ᵀ C)ᵀ
        _copyto(J, _get_frame_jacobian(model, data, fid, _LWA))
        _copyto(g, _gravity(model, data, qc))
        friction(fric_in, dq, sgn, stribeck, tau_fric)      # (15)
        u_coef_dot(u_terms, u)                              # u = τ_joint − τ̂_fric − g + Cᵀq̇  (4), (5)


def input_index_for(model: pin.Model, joint_names: Sequence[str]) -> np.ndarray | None:
    """Permutation from the setup's joint order to the model's velocity order.

    None when no names are given or none of them are model joints (inputs are then taken to be in
    model order); an error when only some match.
    """
    if not joint_names:
        return None
    model_names = {}
    for name, j in zip(list(model.names)[1:], list(model.joints)[1:]):
        model_names[name] = j.idx_v
    found = [n in model_names for n in joint_names]
    if not any(found):
        if len(joint_names) != model.nv:
            raise ValueError(f"setup has {len(joint_names)} joints, the robot model {model.nv}")
        return None
    if not all(found) or len(joint_names) != model.nv:
        missing = [n for n, f in zip(joint_names, found) if not f]
        raise ValueError(f"setup joints {missing} are not in the robot model "
                         f"(model joints: {list(model_names)})")
    index = np.empty(model.nv, dtype=np.intp)
    for i, n in enumerate(joint_names):
        index[model_names[n]] = i
    return None if np.array_equal(index, np.arange(model.nv)) else index


def _physical_link(pi: list[float]) -> list[float]:
    why = consistency_problem(pi)
    if why:
        raise ValueError(why)
    return pi


PhysicalLink = Annotated[list[float], AfterValidator(_physical_link)]   # 10 dynamic parameters


class MomentumParams(BaseModel):
    """Parameters shared by the momentum estimators (units in comments; see module docstring)."""

    model_config = ConfigDict(extra="forbid")

    urdf: str = "package:robots/arm7.urdf"     # path (relative to the config dir) or package:…
    tcp_frame: str = "tcp"                      # frame whose origin the wrench acts at
    armature: NonNegPerJoint | None = None      # kg·m², reflected rotor inertia per joint (added to M)
    # identified link parameters (``gatewayd calibrate``, estimators/identification.py), replacing the
    # URDF's: joint name → [m, m·c_x, m·c_y, m·c_z, I_xx, I_xy, I_yy, I_xz, I_yz, I_zz] in that joint's
    # frame (kg, kg·m, kg·m²; inertia about the frame origin); each must be a physical rigid body
    inertial: dict[str, PhysicalLink] | None = None
    point_contact: bool = False                 # True: n_ext = 3, forces only
    friction: FrictionParams = Field(default_factory=FrictionParams)   # eq. (15)
    Q_qdot: PosPerJoint = 1e-6                  # (rad/s)², variance of measured q̇ samples
    Q_p_standstill: PosPerJoint = 0.25          # (N·m)², friction-model error variance, |q̇| < β
    Q_p_moving: PosPerJoint = 0.01              # (N·m)², friction-model error variance, |q̇| ≥ β
    beta: NonNegPerJoint = 0.02                 # rad/s, standstill/moving switch, eq. (16)
    noise_sample_period_s: PositiveFloat | None = None   # s, T₀ of the variances; None: cycle period
    # s, per joint: integrated correlation time τ of the friction-model error below / above β;
    # its PSD is σ²·τ instead of σ²·T₀ (None: white, τ = T₀). See the module docstring.
    Q_p_correlation_standstill_s: PosPerJoint | None = None
    Q_p_correlation_moving_s: PosPerJoint | None = None
    reset_after_s: PositiveFloat = 0.5          # s, forget the state after this long invalid
    # κ: the reported wrench covariance (and so P_C) is κ·Σ̂; the filter's own state, gain and mean
    # are not changed. Calibrated so that the mean NEES on runs with a known wrench is n_ext
    # (bench/kalman_vs_gmo.py); 1 reports the filter's covariance as it is. See docs/estimators.md.
    covariance_scale: PositiveFloat = 1.0
    contact: ContactParams = Field(default_factory=ContactParams)


def robot_model(params: MomentumParams, config_dir: Any = None) -> pin.Model:
    """The estimator's robot model: the URDF, with the identified ``inertial`` links and the
    ``armature`` of the params (the one place a momentum config becomes a ``pin.Model``)."""
    model = load_model(params.urdf, config_dir)
    arm = None if params.armature is None else per_joint(params.armature, model.nv, "armature")
    return with_inertial(model, params.inertial, arm)


class MomentumEstimator(Estimator):
    """Shared step logic of the momentum estimators; subclasses implement the filter itself.

    Per valid step: load and compute the terms at sample k; on the first sample (or after a
    reset) ``_initialise``; otherwise ``_advance(T)`` with T = t_k − t_{k−1} clamped to
    [0.2, 5]·T_nom — the prediction uses the inputs of sample k−1 (zero-order hold, stored by
    ``_store_previous``) and the correction the measurement of sample k. A gap longer than
    5·T_nom (but shorter than ``reset_after_s``) re-anchors the momentum on the measurement
    (``_reanchor``) instead of predicting across it, so an outage is not mistaken for a wrench.

    Invalid steps output the held estimate with ``valid=False`` and leave the state untouched;
    once inputs have been invalid for ``reset_after_s`` the state is reset.
    """

    inputs: ClassVar[tuple[str, ...]] = ("joints",)
    params_model: ClassVar[type[Any] | None] = MomentumParams

    def __init__(
        self,
        name: str,
        model: pin.Model,
        params: MomentumParams,
        cycle_period_s: float = 1e-3,
        input_index: np.ndarray | None = None,
        terms: MomentumTerms | None = None,
    ):
        super().__init__(name)
        self.params = params
        N = model.nv
        self.N = N
        self.n_ext = n_ext = 3 if params.point_contact else 6
        self.frame = params.tcp_frame
        self.T_nom = float(cycle_period_s)
        if not self.T_nom > 0.0:
            raise ValueError("cycle_period_s must be > 0")
        self.T_min, self.T_max = T_CLAMP[0] * self.T_nom, T_CLAMP[1] * self.T_nom
        self.T0 = float(params.noise_sample_period_s or self.T_nom)
        self.reset_after_s = float(params.reset_after_s)
        if terms is None:
            friction = FrictionModel.from_params(params.friction, N)
            terms = MomentumTerms(model, params.tcp_frame, n_ext, friction, input_index)
        elif (terms.N, terms.n_ext, terms.frame) != (N, n_ext, params.tcp_frame):
            raise ValueError("shared terms of another robot model, contact model or frame")
        self.terms = terms
        self.Q_qdot = per_joint(params.Q_qdot, N, "Q_qdot")
        # σ² scaled by τ/T₀, so that T₀·σ² (the PSD the filters use) is σ²·τ
        self.Q_p_standstill = per_joint(params.Q_p_standstill, N, "Q_p_standstill") * self._corr(
            params.Q_p_correlation_standstill_s, N, "Q_p_correlation_standstill_s")
        self.Q_p_moving = per_joint(params.Q_p_moving, N, "Q_p_moving") * self._corr(
            params.Q_p_correlation_moving_s, N, "Q_p_correlation_moving_s")
        self.beta = per_joint(params.beta, N, "beta")
        self.covariance_scale = params.covariance_scale
        self.detector = ContactDetector.from_params(params.contact)
        # shared workspace
        self.sigma2_p = np.zeros(N)            # (16) at the current sample
        self._mask = np.zeros(N, dtype=bool)
        self.u_prev = np.zeros(N)
        self.JT_prev = np.zeros((N, n_ext))
        self.sigma2_p_prev = np.zeros(N)
        # the compiled helpers' arguments (the arrays never move): σ² (16) here, the previous
        # sample's copies at the first step (a subclass may place JT_prev in its own workspace)
        self._sv_args = pinned((terms.dq, self.beta, self.Q_p_moving, self.Q_p_standstill,
                                self.sigma2_p))
        self._prev_pairs: tuple | None = None
        # counters and timing
        self.initialised = False
        self.t_prev: float | None = None
        self._invalid_since: float | None = None
        self.n_resets = 0
        self.n_reanchors = 0
        self.n_repeated = 0

    @property
    def covariance_scale(self) -> float:
        """κ: the published covariance is κ·Σ."""
        return self._kappa_f

    @covariance_scale.setter
    def covariance_scale(self, value: float) -> None:
        self._kappa_f = float(value)
        self._kappa = np.array(self._kappa_f)

    def _corr(self, tau: Any, N: int, name: str) -> np.ndarray:
        """τ/T₀ per joint (1 for white noise)."""
        return np.ones(N) if tau is None else per_joint(tau, N, name) / self.T0

    @classmethod
    def from_config(cls, name: str, params: Any, setup: SetupContext) -> "MomentumEstimator":
        if isinstance(params, Mapping):
            params = cls.params_model.model_validate(params)
        model = robot_model(params, setup.config_dir)
        index = input_index_for(model, setup.joint_names)
        key, terms = None, None
        if setup.shared is not None:            # one terms workspace per identical robot model
            key = ("momentum_terms", setup.config_dir, tuple(setup.joint_names), json.dumps(
                params.model_dump(mode="json", include={"urdf", "tcp_frame", "armature", "inertial",
                                                        "point_contact", "friction"}), sort_keys=True))
            terms = setup.shared.get(key)
        est = cls(name, model, params, cycle_period_s=setup.cycle_period_s, input_index=index,
                  terms=terms)
        if key is not None:
            setup.shared.setdefault(key, est.terms)
            est.terms.shared = True
        return est

    # -- to implement ------------------------------------------------------------------------------
    @abstractmethod
    def _initialise(self) -> None:
        """Start the filter from the terms of the current sample."""

    @abstractmethod
    def _advance(self, T: float) -> dict[str, Any]:
        """Predict over T with the stored inputs of the previous sample, correct with this one."""

    @abstractmethod
    def _reanchor(self, T: float) -> None:
        """Restart the momentum at the current measurement, keeping the wrench estimate."""

    @abstractmethod
    def _estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """(f̂, its covariance), n_ext and n_ext×n_ext; views are fine (the output copies)."""

    @abstractmethod
    def _reset_state(self) -> None:
        """Forget the filter state."""

    # -- shared --------------------------------------------------------------------------------
    def reset(self) -> None:
        self._reset_state()
        self.detector.reset()
        self.initialised = False
        self.t_prev = None

    def _store_previous(self) -> None:
        if _copy_pairs is not None:         # one call for the three copies
            pairs = self._prev_pairs
            if pairs is None:
                pairs = self._prev_pairs = pinned((self.u_prev, self.terms.u, self.JT_prev,
                                                   self.terms.JT, self.sigma2_p_prev, self.sigma2_p))
            _copy_pairs(*pairs)
            return
        np.copyto(self.u_prev, self.terms.u)
        np.copyto(self.JT_prev, self.terms.JT)
        np.copyto(self.sigma2_p_prev, self.sigma2_p)

    def step(self, t: float, inputs: Mapping[str, Any], valid: bool) -> EstimatorOutput:
        if not valid:
            if self._invalid_since is None:
                self._invalid_since = t
            if self.initialised and t - self._invalid_since >= self.reset_after_s:
                self.reset()
                self.n_resets += 1
            return self._output(t, False, {})
        self._invalid_since = None
        terms = self.terms
        joints = inputs["joints"]
        # shared terms: this sample (time, source arrays) may be loaded and computed already
        key = (t, id(joints["q"] if isinstance(joints, dict) or isinstance(joints, Mapping)
                     else joints.q)) if terms.shared else None
        terms.load_sample(joints, key)
        if self.initialised and t <= self.t_prev:        # repeated/out-of-order sample: no update
            self.n_repeated += 1
            return self._output(t, True, {"repeated": True})
        terms.compute_sample(key)
        sigma2 = self.sigma2_p                                  # (16)
        if _speed_variance is not None:
            _speed_variance(*self._sv_args)
        else:
            speed_dependent_variance(terms.dq, self.beta, self.Q_p_standstill, self.Q_p_moving,
                                     out=sigma2, work=self._mask)
        extra: dict[str, Any]
        if self.initialised:
            dt = t - self.t_prev
            if dt >= self.reset_after_s:
                self.reset()
                self.n_resets += 1
        if not self.initialised:
            self._initialise()
            self.initialised = True
            extra = {"initialised": True}
        else:
            T = min(max(dt, self.T_min), self.T_max)
            if dt > self.T_max:
                self._reanchor(T)
                self.n_reanchors += 1
                extra = {"dt": T, "reanchored": True}
            else:
                extra = self._advance(T)
        self.t_prev = t
        self._store_previous()
        return self._output(t, True, extra)

    def _output(self, t: float, valid: bool, extra: dict[str, Any]) -> EstimatorOutput:
        det = self.detector
        if _wrench_output is not None and det.direction is None:
            return self._output_compiled(t, valid, extra)
        return self._output_reference(t, valid, extra)

    def _output_compiled(self, t: float, valid: bool, extra: dict[str, Any]) -> EstimatorOutput:
        """:meth:`_output_reference` with the copies, κ·Σ and the contact projection in one
        call (``wrench_output``): the same arithmetic, fewer small numpy calls."""
        f, P_f = self._estimate()
        det, n = self.detector, self.n_ext
        force, cov = _empty(3), _empty((n, n))
        torque = _empty(3) if n == 6 else None
        r = _wrench_output(f, P_f, self._kappa_f, det.force_level, force, torque, cov)
        wrench = GaussianWrench(t, self.frame, ON_ROBOT, force, torque, cov, valid)
        if not valid:
            return EstimatorOutput(wrench, det.update(force, cov[:3, :3], False), extra)
        proj = _new_projection(Projection, (r[0], r[1], r[2], None if len(r) == 3 else _array(r[3:])))
        return EstimatorOutput(wrench, det.decide(proj), extra)

    def _output_reference(self, t: float, valid: bool, extra: dict[str, Any]) -> EstimatorOutput:
        f, P_f = self._estimate()
        fc = f.copy()                       # (the output keeps its own copy: the filter moves on)
        force = fc[:3]
        torque = fc[3:6] if self.n_ext == 6 else None
        # κ·Σ; (a 0-d array operand: numpy's Python-float path costs a few µs more per call)
        cov = _multiply(P_f, self._kappa) if self.covariance_scale != 1.0 else P_f.copy()
        wrench = GaussianWrench(t, self.frame, ON_ROBOT, force, torque, cov, valid)
        contact: ContactEstimate = self.detector.update(force, cov[:3, :3], valid)
        return EstimatorOutput(wrench, contact, extra)
