"""arm7: ground-truth simulation of a 7-DOF torque-controlled arm at 1 kHz.

The plant is what the CAN drive emulator puts behind its drives (one :meth:`Arm7Plant.step`
per SYNC) and what the wrench-estimator benchmarks run against.  It mirrors the setting of
Wahrburg et al., "Motor-current-based estimation of Cartesian contact forces and torques"
(paper eq. 1, eq. 15, Fig. 3):

* a NOMINAL model (the URDF ``config/robots/arm7.urdf`` plus rotor armature, the nominal
  friction of eq. 15) -- this is all an estimator or the tracking controller is told;
* a TRUE model: link masses / rotational inertias scaled per link inside +-5 %, and a true
  friction = nominal friction x (1 + per-joint gain error) + an additive error that grows
  with |qd| (the paper's Fig. 3 observation that the friction model is imperfect; the
  large standstill error of Fig. 3 arises by itself, since the truth uses a smooth sign
  while eq. 15 uses sgn);
* motor-current noise (as joint-torque noise), optional encoder quantization with a
  differentiated velocity;
* an external wrench acting ON the robot at the TCP origin, in base (world) axes,
  mapped to joint torques by tau_ext = J_LWA(q)^T f (LOCAL_WORLD_ALIGNED frame Jacobian).

Sign convention of the dynamics (f acts on the robot)::

    M(q) qdd + C(q, qd) qd + g(q) + tau_fric(qd) = tau_joint + J_LWA(q)^T f

so at standstill the motors must supply tau_joint = g(q) - J^T f (the paper's eq. 1 uses the
opposite sign: its tau_ext is what the robot exerts on the environment).

SI units everywhere: m, kg, kg m^2, s, rad, rad/s, N, N m.

Time alignment (one sample = one step = one SYNC period ``dt``): a step advances
t_k -> t_{k+1}.  The command ``tau_cmd`` is held over [t_k, t_{k+1}) and is computed from the
measurements at t_k (i.e. the ones exposed after the previous step).  After ``step()``:
``q_meas``/``dq_meas``/``q``/``dq`` are at t_{k+1}; ``tau_joint_meas``, ``f_ext``,
``tau_ext``, ``tau_fric_true`` and ``ddq`` belong to the interval [t_k, t_{k+1}) (the wrench
is evaluated at t_k and held).  :func:`run` stores rows in the same alignment.
"""

from __future__ import annotations

import copy
import importlib.resources
import math
import time
from dataclasses import dataclass, field
from os import PathLike
from typing import Sequence

import numpy as np
import pinocchio as pin

__all__ = [
    "TCP_FRAME",
    "ARM7_ARMATURE",
    "DEFAULT_Q0",
    "load_arm7_model",
    "FrictionParams",
    "FrictionError",
    "friction_torque",
    "true_friction_torque",
    "TrajectorySpec",
    "Trajectory",
    "ControllerGains",
    "WrenchSegment",
    "WrenchScript",
    "default_scenario",
    "free_motion_scenario",
    "Arm7SimParams",
    "Arm7Plant",
    "run",
]

TCP_FRAME = "tcp"
"""Name of the tool-centre-point frame (0.1 m past the flange along the flange z axis)."""

ARM7_ARMATURE = np.array([0.30, 0.30, 0.20, 0.20, 0.10, 0.10, 0.05])
"""Reflected rotor inertia per joint (kg m^2), i.e. J_rotor * gear_ratio^2.

URDF has no field for it, so :func:`load_arm7_model` writes it into ``model.armature``;
``pin.crba`` / ``pin.aba`` / ``pin.rnea`` include it.  A model built with a bare
``pin.buildModelFromUrdf`` lacks it (M would be wrong by up to 0.3 kg m^2 per joint).
"""

DEFAULT_Q0 = np.array([0.1, 0.6, -0.1, -1.4, 0.1, 0.9, 0.0])
"""Nominal non-singular pose (rad): elbow and wrist bent, tool pointing down, TCP about
(0.66, 0.03, 0.32) m.  Smallest singular value of J_LWA there is about 0.2."""


# --------------------------------------------------------------------------------------
# model
# --------------------------------------------------------------------------------------
def load_arm7_model(urdf_path: str | PathLike | None = None, *, with_armature: bool = True) -> pin.Model:
    """Load the arm7 URDF as a pinocchio model (fixed base, nq = nv = 7).

    ``urdf_path`` defaults to the packaged ``gatewayd.setups/robots/arm7.urdf``.  With
    ``with_armature`` (default) and a 7-DOF model, ``model.armature`` is set to
    :data:`ARM7_ARMATURE`.
    """
    if urdf_path is None:
        res = importlib.resources.files("gatewayd.setups") / "robots/arm7.urdf"
        with importlib.resources.as_file(res) as p:
            model = pin.buildModelFromUrdf(str(p))
    else:
        model = pin.buildModelFromUrdf(str(urdf_path))
    if with_armature and model.nv == ARM7_ARMATURE.size:
        model.armature = ARM7_ARMATURE.copy()
    return model


# --------------------------------------------------------------------------------------
# friction (paper eq. 15)
# --------------------------------------------------------------------------------------
@dataclass
class FrictionParams:
    """Per-joint coefficients of the friction model of paper eq. 15.

    tau_f = (c_C + c_S * exp(-(qd / v_S)^2)) * sgn(qd) + c_V * qd

    c_C: Coulomb (N m), c_S: stiction surplus (N m), v_S: Stribeck velocity (rad/s),
    c_V: viscous (N m s/rad).  (The paper prints exp(-(qd^2/v_S)^2); we use the usual
    Stribeck form exp(-(qd/v_S)^2), whose v_S is a velocity.)
    """

    c_C: np.ndarray
    c_S: np.ndarray
    v_S: np.ndarray
    c_V: np.ndarray

    def __post_init__(self) -> None:
        for name in ("c_C", "c_S", "v_S", "c_V"):
            setattr(self, name, np.array(getattr(self, name), dtype=float))

    @classmethod
    def arm7_nominal(cls) -> "FrictionParams":
        """Identified (nominal) friction of arm7: harmonic-drive-like, larger at the base."""
        c_C = np.array([2.0, 2.0, 1.3, 1.3, 0.7, 0.5, 0.35])
        return cls(
            c_C=c_C,
            c_S=0.4 * c_C,
            v_S=np.array([0.02, 0.02, 0.025, 0.025, 0.03, 0.03, 0.03]),
            c_V=np.array([3.0, 3.0, 2.0, 2.0, 1.0, 0.7, 0.5]),
        )

    def copy(self) -> "FrictionParams":
        """Deep copy."""
        return FrictionParams(self.c_C.copy(), self.c_S.copy(), self.v_S.copy(), self.c_V.copy())


def friction_torque(params: FrictionParams, dq, out: np.ndarray | None = None, eps: float = 0.0) -> np.ndarray:
    """Friction torque of paper eq. 15 (N m) for joint speeds ``dq`` (rad/s).

    ``dq`` has shape (..., N) and broadcasts against the per-joint coefficients.
    ``eps = 0`` (default) uses the discontinuous sgn(qd) of the paper (sgn(0) = 0);
    ``eps > 0`` replaces it by tanh(qd / eps) (the smooth sign used in the truth plant).
    ``out`` (same shape as ``dq``) receives the result without allocation of the output.
    """
    dq = np.asarray(dq, dtype=float)
    if out is None:
        out = np.empty(np.broadcast_shapes(dq.shape, params.c_C.shape))
    np.divide(dq, params.v_S, out=out)
    np.square(out, out=out)
    np.negative(out, out=out)
    np.exp(out, out=out)
    out *= params.c_S
    out += params.c_C
    if eps > 0.0:
        out *= np.tanh(dq / eps)
    else:
        out *= np.sign(dq)
    out += params.c_V * dq
    return out


@dataclass
class FrictionError:
    """Deviation of the TRUE friction from the nominal one, per joint.

    tau_f,true(qd) = (1 + gain) * tau_f,nom,smooth(qd) + quad * qd * |qd|

    gain: relative (Coulomb, stiction and viscous together) error, e.g. +-0.05;
    quad: additive error growing with speed, N m / (rad/s)^2 (sign per joint).
    """

    gain: np.ndarray
    quad: np.ndarray

    def __post_init__(self) -> None:
        self.gain = np.array(self.gain, dtype=float)
        self.quad = np.array(self.quad, dtype=float)

    @classmethod
    def zero(cls, n: int = 7) -> "FrictionError":
        """No error: the truth equals the (smooth-sign) nominal friction."""
        return cls(np.zeros(n), np.zeros(n))

    @classmethod
    def random(cls, nominal: FrictionParams, rng: np.random.Generator, gain_max: float = 0.05,
               quad_rel: float = 0.2) -> "FrictionError":
        """Draw gain ~ U(-gain_max, gain_max) and quad = +-U(0.5, 1) * quad_rel * c_C."""
        n = nominal.c_C.size
        gain = rng.uniform(-gain_max, gain_max, n)
        quad = rng.choice([-1.0, 1.0], n) * rng.uniform(0.5, 1.0, n) * quad_rel * nominal.c_C
        return cls(gain, quad)


def true_friction_torque(nominal: FrictionParams, error: FrictionError, dq, eps: float = 1e-3,
                         out: np.ndarray | None = None) -> np.ndarray:
    """True friction torque (N m): smooth-sign eq. 15 with ``error`` applied (see FrictionError)."""
    dq = np.asarray(dq, dtype=float)
    out = friction_torque(nominal, dq, out=out, eps=eps)
    out *= 1.0 + error.gain
    out += error.quad * dq * np.abs(dq)
    return out


class _TrueFrictionEval:
    """Preallocated evaluation of the true friction and its slope d tau_f / d qd."""

    def __init__(self, nominal: FrictionParams, error: FrictionError, eps: float) -> None:
        g1 = 1.0 + error.gain
        self.cC = nominal.c_C.copy()
        self.cS = nominal.c_S.copy()
        self.inv_vS = 1.0 / nominal.v_S
        self.g1 = g1
        self.g1cV = g1 * nominal.c_V
        self.g1_eps = g1 / eps
        self.k_str = 2.0 * g1 / nominal.v_S**2      # d/dv exp(-(v/vS)^2) = -2 v / vS^2 exp(.)
        self.quad = error.quad.copy()
        self.quad2 = 2.0 * error.quad
        self.inv_eps = 1.0 / eps
        n = self.cC.size
        self._e = np.empty(n)
        self._th = np.empty(n)
        self._a = np.empty(n)
        self._av = np.empty(n)
        self._tmp = np.empty(n)

    def eval(self, v: np.ndarray, tau: np.ndarray, slope: np.ndarray) -> None:
        """tau <- tau_f,true(v); slope <- max(0, d tau_f,true / dv) (clipped: used in the
        linearly-implicit integrator, where the Stribeck negative slope is left explicit)."""
        e, th, a, av, tmp = self._e, self._th, self._a, self._av, self._tmp
        np.multiply(v, self.inv_vS, out=e)
        np.multiply(e, e, out=e)
        np.negative(e, out=e)
        np.exp(e, out=e)
        e *= self.cS                         # e = c_S exp(-(v/vS)^2)
        np.add(self.cC, e, out=a)            # a = c_C + e
        np.multiply(v, self.inv_eps, out=th)
        np.tanh(th, out=th)                  # smooth sign
        np.abs(v, out=av)
        # value: g1 * a * th + g1 cV v + quad v |v|
        np.multiply(a, th, out=tau)
        tau *= self.g1
        np.multiply(self.g1cV, v, out=tmp)
        tau += tmp
        np.multiply(self.quad, av, out=tmp)
        tmp *= v
        tau += tmp
        # slope: g1 a (1 - th^2) / eps - k_str v e th + g1 cV + 2 quad |v|
        np.multiply(th, th, out=tmp)
        np.subtract(1.0, tmp, out=tmp)
        tmp *= self.g1_eps
        np.multiply(a, tmp, out=slope)
        e *= th
        e *= v
        e *= self.k_str
        slope -= e
        slope += self.g1cV
        av *= self.quad2
        slope += av
        np.maximum(slope, 0.0, out=slope)


# --------------------------------------------------------------------------------------
# reference trajectory
# --------------------------------------------------------------------------------------
@dataclass
class TrajectorySpec:
    """Smooth multi-sine joint trajectories around a nominal pose, with standstill stretches.

    q_d(t) = q0 + sum_k a_jk sin(2 pi f_jk s(t) + phi_jk),  a_jk = amplitude_j / K.

    The phase variable s(t) advances with rate r(t) in [0, 1], cycling through
    [standstill_s (r = 0)] [transition_s (raised-cosine up)] [move_s (r = 1)]
    [transition_s (down)].  Hence qd_d = r q'(s) and qdd_d = r^2 q''(s) + rdot q'(s); r is
    C1 (raised cosine), so q_d is C2, and both standstill (qd = 0 at arbitrary poses) and
    moving regimes occur.  Amplitudes and the bounds on qd_d / qdd_d do not depend on the
    warp (|q_d - q0| <= amplitude, r <= 1, |rdot| <= pi / (2 transition_s)).
    ``standstill_s = transition_s = 0`` gives a pure multi-sine.  ``frequencies_hz`` /
    ``phases`` of None are drawn from the run seed: f ~ U(freq_range_hz), phi ~ U(0, 2 pi),
    shape (7, n_harmonics).

    ``stagger`` (default True): every joint has its own warp s_j(t), so the joints' standstill
    windows are staggered instead of stopping the whole arm at once.  All joints start at rest
    at t = 0 with the transition up, then joint j's first move is longer by
    ``stagger_offsets_s[j]`` (default j * cycle / n, cycle = standstill_s + 2 transition_s +
    move_s), after which it repeats the cycle [transition down][standstill][transition up]
    [move]; with the defaults (cycle 6.5 s, 1.5 s standstill, 7 joints) at most two joints are
    at standstill at any time, and none during the first ~5 s.  ``stagger=False`` is the
    synchronous warp: one s(t) for all joints, starting with the standstill (the behaviour
    before staggering; bit-identical trajectories).
    """

    q0: np.ndarray = field(default_factory=lambda: DEFAULT_Q0.copy())
    amplitude: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.25, 0.4, 0.3, 0.5, 0.35, 0.6]))
    n_harmonics: int = 3
    frequencies_hz: np.ndarray | None = None
    phases: np.ndarray | None = None
    freq_range_hz: tuple[float, float] = (0.05, 0.4)
    move_s: float = 4.0
    transition_s: float = 0.5
    standstill_s: float = 1.5
    stagger: bool = True
    stagger_offsets_s: Sequence[float] | None = None

    @classmethod
    def synchronous(cls, **kw) -> "TrajectorySpec":
        """The synchronous warp: all joints stop together (``stagger=False``)."""
        return cls(stagger=False, **kw)

    @classmethod
    def hold(cls, q0: Sequence[float] | None = None) -> "TrajectorySpec":
        """Hold a constant pose (zero amplitude, no cycling)."""
        q0 = DEFAULT_Q0.copy() if q0 is None else np.array(q0, dtype=float)
        return cls(q0=q0, amplitude=np.zeros(q0.size), n_harmonics=1, standstill_s=0.0, transition_s=0.0)


class Trajectory:
    """Evaluates a :class:`TrajectorySpec` (preallocated outputs ``q``, ``dq``, ``ddq``)."""

    def __init__(self, spec: TrajectorySpec, rng: np.random.Generator) -> None:
        n = np.asarray(spec.q0).size
        k = int(spec.n_harmonics)
        self.q0 = np.array(spec.q0, dtype=float)
        amp = np.broadcast_to(np.asarray(spec.amplitude, dtype=float), (n,))
        f = rng.uniform(*spec.freq_range_hz, (n, k)) if spec.frequencies_hz is None else np.asarray(spec.frequencies_hz, float)
        ph = rng.uniform(0.0, 2.0 * np.pi, (n, k)) if spec.phases is None else np.asarray(spec.phases, float)
        a = np.broadcast_to(amp[:, None] / k, (n, k))
        w = 2.0 * np.pi * np.broadcast_to(f, (n, k))
        self.n, self.k = n, k
        self._w = np.ascontiguousarray(w).ravel()
        self._phi = np.ascontiguousarray(np.broadcast_to(ph, (n, k))).ravel()
        # one matrix product gives [q - q0; q'(s); q''(s)] from [sin(arg); cos(arg)]
        nk = n * k
        B = np.zeros((3 * n, 2 * nk))
        for j in range(n):
            sl = slice(j * k, (j + 1) * k)
            B[j, sl] = a[j]
            B[n + j, nk + j * k: nk + (j + 1) * k] = a[j] * w[j]
            B[2 * n + j, sl] = -a[j] * w[j] ** 2
        self._B = B
        self.Ts = float(spec.standstill_s)
        self.Tt = float(spec.transition_s)
        self.Tm = float(spec.move_s)
        self.Tc = self.Ts + 2.0 * self.Tt + self.Tm
        self.cycling = self.Ts > 0.0 or self.Tt > 0.0
        self.staggered = bool(spec.stagger) and self.cycling
        if self.staggered:
            off = (np.arange(n) * (self.Tc / n) if spec.stagger_offsets_s is None
                   else np.broadcast_to(np.asarray(spec.stagger_offsets_s, dtype=float), (n,)))
            if np.any(off < 0.0) or not np.all(np.isfinite(off)):
                raise ValueError("stagger_offsets_s must be finite and >= 0")
            self.offsets = np.array(off, dtype=float)
            # joint j: local time x = t + Ts on the synchronous cycle (t = 0 starts the first
            # transition up), the first move extended by offsets[j] at its middle
            self._x_mid = self.Ts + self.Tt + 0.5 * self.Tm
            self._s_mid = self.phase(self._x_mid)[0]
            self._s = np.empty(n)
            self._r = np.empty(n)
            self._rd = np.empty(n)
            self._s_rep = np.empty(nk)
        self.q = np.empty(n)
        self.dq = np.empty(n)
        self.ddq = np.empty(n)
        self._arg = np.empty(nk)
        self._sc = np.empty(2 * nk)
        self._res = np.empty(3 * n)
        self._tmp = np.empty(n)

    def phase(self, t: float) -> tuple[float, float, float]:
        """(s, r, rdot) of the time warp at time t (s)."""
        if not self.cycling:
            return t, 1.0, 0.0
        Ts, Tt, Tm = self.Ts, self.Tt, self.Tm
        n = math.floor(t / self.Tc)
        tau = t - n * self.Tc
        s0 = n * (Tm + Tt)
        if tau < Ts:
            return s0, 0.0, 0.0
        u = tau - Ts
        if u < Tt:
            x = math.pi * u / Tt
            return s0 + 0.5 * (u - Tt / math.pi * math.sin(x)), 0.5 * (1.0 - math.cos(x)), 0.5 * math.pi / Tt * math.sin(x)
        u -= Tt
        if u < Tm:
            return s0 + 0.5 * Tt + u, 1.0, 0.0
        u -= Tm
        x = math.pi * u / Tt
        return (s0 + 0.5 * Tt + Tm + 0.5 * (u + Tt / math.pi * math.sin(x)),
                0.5 * (1.0 + math.cos(x)), -0.5 * math.pi / Tt * math.sin(x))

    def joint_phase(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-joint (s_j, r_j, rdot_j) at time t (arrays of n; views of internal buffers
        when staggered).  Joint j is at standstill where r_j = 0."""
        if not self.staggered:
            s, r, rd = self.phase(t)
            return np.full(self.n, s), np.full(self.n, r), np.full(self.n, rd)
        x = t + self.Ts
        for j in range(self.n):
            d = self.offsets[j]
            if x < self._x_mid:
                sj, rj, rdj = self.phase(x)
            elif x < self._x_mid + d:
                sj, rj, rdj = self._s_mid + (x - self._x_mid), 1.0, 0.0
            else:
                sj, rj, rdj = self.phase(x - d)
                sj += d
            self._s[j], self._r[j], self._rd[j] = sj, rj, rdj
        return self._s, self._r, self._rd

    def standstill_mask(self, t: float) -> np.ndarray:
        """Joints whose reference is at standstill (r_j = 0) at time t."""
        return self.joint_phase(t)[1] == 0.0

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fill and return (q_d, qd_d, qdd_d) at time t (views of internal buffers).

        With the phase s (one value, or one per joint repeated over its harmonics), rate r and
        rdot: q_d = q0 + B_q·sin, qd_d = r·q'(s), qdd_d = r²·q''(s) + rdot·q'(s)."""
        n, nk = self.n, self._w.size
        if self.staggered:
            s_j, r, rd = self.joint_phase(t)
            self._s_rep.reshape(n, self.k)[:] = s_j[:, None]
            s = self._s_rep
        else:
            s, r, rd = self.phase(t)
        arg, sc, res, tmp = self._arg, self._sc, self._res, self._tmp
        np.multiply(self._w, s, out=arg)
        arg += self._phi
        np.sin(arg, out=sc[:nk])
        np.cos(arg, out=sc[nk:])
        np.dot(self._B, sc, out=res)
        np.add(res[:n], self.q0, out=self.q)
        np.multiply(res[n:2 * n], r, out=self.dq)
        np.multiply(r, r, out=tmp)
        np.multiply(res[2 * n:], tmp, out=self.ddq)
        np.multiply(res[n:2 * n], rd, out=tmp)
        self.ddq += tmp
        return self.q, self.dq, self.ddq


# --------------------------------------------------------------------------------------
# controller
# --------------------------------------------------------------------------------------
@dataclass
class ControllerGains:
    """Computed-torque PID tracking controller on the NOMINAL model.

    tau = rnea_nom(q_m, qd_m, a) + tau_f,nom(qd_d) (if ``friction_ff``),
    a = qdd_d + kd (qd_d - qd_m) + kp (q_d - q_m) + ki z,  zdot = q_d - q_m (|z| <= z_max),
    saturated at the URDF effort limits.  Default gains place the nominal closed-loop poles
    at a triple -omega: kp = 3 omega^2, kd = 3 omega, ki = omega^3 (omega = 30 rad/s).
    The integral term lets a held pose return exactly to the reference under a constant load.
    The friction feed-forward uses a smooth sign with ``friction_ff_eps`` (rad/s).
    """

    kp: np.ndarray = field(default_factory=lambda: np.full(7, 3.0 * 30.0**2))
    kd: np.ndarray = field(default_factory=lambda: np.full(7, 3.0 * 30.0))
    ki: np.ndarray = field(default_factory=lambda: np.full(7, 30.0**3))
    z_max: float = 0.05
    friction_ff: bool = True
    friction_ff_eps: float = 1e-2
    saturate: bool = True

    @classmethod
    def from_bandwidth(cls, omega: float, n: int = 7, integral: bool = True, **kw) -> "ControllerGains":
        """Gains for closed-loop poles at -omega (rad/s); PD with poles (s+omega)^2 if not integral."""
        if integral:
            return cls(np.full(n, 3 * omega**2), np.full(n, 3 * omega), np.full(n, omega**3), **kw)
        return cls(np.full(n, omega**2), np.full(n, 2 * omega), np.zeros(n), **kw)


# --------------------------------------------------------------------------------------
# external wrench script
# --------------------------------------------------------------------------------------
_KINDS = ("step", "ramp", "sine", "free")


@dataclass
class WrenchSegment:
    """One piece of the external wrench script, active for t0 <= t < t1 (s).

    The wrench [fx, fy, fz, mx, my, mz] (N, N m) acts ON the robot at the TCP origin,
    expressed in base (world) axes.  kind:

    * ``"step"``: f = wrench6 (abrupt on at t0 and off at t1);
    * ``"ramp"``: trapezoid, linear 0 -> wrench6 over ``ramp_s``, hold, linear back to 0 over
      the last ``ramp_s`` (default ``ramp_s`` = half the segment: a triangle);
    * ``"sine"``: f = wrench6 * sin(2 pi freq_hz (t - t0) + phase);
    * ``"free"``: f = 0 (marks a zero-wrench stretch).

    Overlapping segments add up.
    """

    t0: float
    t1: float
    kind: str
    wrench6: np.ndarray = field(default_factory=lambda: np.zeros(6))
    ramp_s: float | None = None
    freq_hz: float = 1.0
    phase: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"unknown wrench segment kind {self.kind!r}; expected one of {_KINDS}")
        if not self.t1 >= self.t0:
            raise ValueError("WrenchSegment needs t1 >= t0")
        self.wrench6 = np.array(self.wrench6, dtype=float).reshape(6)
        if self.kind == "free":
            self.wrench6[:] = 0.0

    def scale(self, t: float) -> float:
        """Scalar profile value at t (0 outside [t0, t1)); wrench = scale * wrench6."""
        if t < self.t0 or t >= self.t1 or self.kind == "free":
            return 0.0
        if self.kind == "step":
            return 1.0
        u = t - self.t0
        if self.kind == "sine":
            return math.sin(2.0 * math.pi * self.freq_hz * u + self.phase)
        dur = self.t1 - self.t0
        rs = 0.5 * dur if self.ramp_s is None else min(float(self.ramp_s), 0.5 * dur)
        if rs <= 0.0:
            return 1.0
        return min(1.0, u / rs, (dur - u) / rs)

    def scale_array(self, t: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`scale` for an array of times."""
        t = np.asarray(t, dtype=float)
        on = (t >= self.t0) & (t < self.t1)
        if self.kind == "free":
            return np.zeros(t.shape)
        u = t - self.t0
        if self.kind == "step":
            val = np.ones(t.shape)
        elif self.kind == "sine":
            val = np.sin(2.0 * np.pi * self.freq_hz * u + self.phase)
        else:
            dur = self.t1 - self.t0
            rs = 0.5 * dur if self.ramp_s is None else min(float(self.ramp_s), 0.5 * dur)
            val = np.ones(t.shape) if rs <= 0.0 else np.minimum(1.0, np.minimum(u, dur - u) / rs)
        return np.where(on, val, 0.0)


class WrenchScript:
    """Evaluates a list of :class:`WrenchSegment` (time-monotone use is O(1) per call)."""

    def __init__(self, segments: Sequence[WrenchSegment] = ()) -> None:
        self.segments = sorted((s for s in segments if s.kind != "free"), key=lambda s: s.t0)
        self.all_segments = list(segments)
        self._i = 0
        self._t_last = -math.inf

    def evaluate(self, t: float, out: np.ndarray) -> bool:
        """out <- wrench at t (6,); returns False (and out = 0) where no segment is active."""
        if t < self._t_last:
            self._i = 0
        self._t_last = t
        segs = self.segments
        i = self._i
        while i < len(segs) and segs[i].t1 <= t:
            i += 1
        self._i = i
        active = False
        j = i
        while j < len(segs) and segs[j].t0 <= t:
            sg = segs[j]
            if t < sg.t1:
                c = sg.scale(t)
                if not active:
                    np.multiply(sg.wrench6, c, out=out)
                    active = True
                else:
                    out += c * sg.wrench6
            j += 1
        if not active:
            out.fill(0.0)
        return active

    def sample(self, t: np.ndarray) -> np.ndarray:
        """Wrench at each time of ``t`` (n,) -> (n, 6)."""
        t = np.asarray(t, dtype=float)
        out = np.zeros((t.size, 6))
        for sg in self.segments:
            out += sg.scale_array(t.ravel())[:, None] * sg.wrench6
        return out


def _random_wrench(rng: np.random.Generator) -> np.ndarray:
    """Force 5-30 N and/or torque 0.5-3 N m in random directions."""
    mode = rng.choice(3, p=[0.4, 0.2, 0.4])          # 0 force, 1 torque, 2 both
    w = np.zeros(6)
    if mode in (0, 2):
        d = rng.standard_normal(3)
        w[:3] = rng.uniform(5.0, 30.0) * d / np.linalg.norm(d)
    if mode in (1, 2):
        d = rng.standard_normal(3)
        w[3:] = rng.uniform(0.5, 3.0) * d / np.linalg.norm(d)
    return w


def default_scenario(duration_s: float, seed: int = 0) -> list[WrenchSegment]:
    """Random mix of steps, ramps (trapezoids) and sines with free stretches in between.

    Starts with 1-2 s free; events last 1-3 s, free gaps 0.5-2 s; forces 5-30 N, torques
    0.5-3 N m (force only, torque only or both); sines 0.2-2 Hz starting at zero.  The
    segments tile [0, duration_s).
    """
    rng = np.random.default_rng([0x57E7C4, int(seed)])
    segs: list[WrenchSegment] = []
    t = min(rng.uniform(1.0, 2.0), duration_s)
    segs.append(WrenchSegment(0.0, t, "free"))
    while t < duration_s:
        kind = str(rng.choice(["step", "ramp", "sine"]))
        t1 = min(t + rng.uniform(1.0, 3.0), duration_s)
        w = _random_wrench(rng)
        if kind == "ramp":
            segs.append(WrenchSegment(t, t1, "ramp", w, ramp_s=rng.uniform(0.2, 0.5) * (t1 - t)))
        elif kind == "sine":
            segs.append(WrenchSegment(t, t1, "sine", w, freq_hz=rng.uniform(0.2, 2.0)))
        else:
            segs.append(WrenchSegment(t, t1, "step", w))
        t = t1
        if t >= duration_s:
            break
        t1 = min(t + rng.uniform(0.5, 2.0), duration_s)
        segs.append(WrenchSegment(t, t1, "free"))
        t = t1
    return segs


#: the constant wrench of :func:`step_scenario` (on the robot, TCP origin, base axes): N, N·m
STEP_WRENCH = np.array([12.0, -8.0, 15.0, 0.8, -0.5, 0.4])
STEP_AT_S = 4.0


def step_scenario(duration_s: float, seed: int = 0) -> list[WrenchSegment]:
    """Free for 4 s, then :data:`STEP_WRENCH` held to the end (HIL tests of convergence)."""
    del seed
    return [WrenchSegment(0.0, STEP_AT_S, "free"),
            WrenchSegment(STEP_AT_S, float(duration_s), "step", STEP_WRENCH.copy())]


def free_motion_scenario(duration_s: float, seed: int = 0) -> list[WrenchSegment]:
    """Zero wrench throughout (calibration runs); ``seed`` is accepted for symmetry."""
    del seed
    return [WrenchSegment(0.0, float(duration_s), "free")]


#: length (s) of one episode of the paper-protocol scenarios: free, one contact, free
PAPER_EPISODE_S = 8.0


def _paper_episodes(duration_s: float, seed: int, key: int, axis: int, lo: float, hi: float,
                    signs: tuple[float, ...]) -> list[WrenchSegment]:
    """Episodes of PAPER_EPISODE_S: free for U(2.5, 3.5) s, then ±U(lo, hi) on one base axis for
    U(2, 3) s (0.1 s linear rise and fall, the sign drawn from ``signs``), then free to the end of
    the episode. The segments tile [0, duration_s)."""
    rng = np.random.default_rng([key, int(seed)])
    segs: list[WrenchSegment] = []
    t, end = 0.0, float(duration_s)
    while t < end:
        t_on = t + rng.uniform(2.5, 3.5)
        t_off = t_on + rng.uniform(2.0, 3.0)
        w = np.zeros(6)
        w[axis] = float(rng.choice(signs)) * rng.uniform(lo, hi)
        t_next = t + PAPER_EPISODE_S
        segs.append(WrenchSegment(t, min(t_on, end), "free"))
        if t_on < end:
            segs.append(WrenchSegment(t_on, min(t_off, end), "ramp", w, ramp_s=0.1))
        if t_off < end:
            segs.append(WrenchSegment(t_off, min(t_next, end), "free"))
        t = t_next
    return segs


def paper_force_scenario(duration_s: float, seed: int = 0) -> list[WrenchSegment]:
    """Wahrburg et al. Sec. III-C, first experiment: the arm keeps moving, and after about 3 s a
    contact force in negative base y (10–25 N) is applied for 2–3 s; repeated every
    PAPER_EPISODE_S (one episode in an 8 s run)."""
    return _paper_episodes(duration_s, seed, 0x57E7C5, 1, 10.0, 25.0, (-1.0,))


def paper_torque_scenario(duration_s: float, seed: int = 0) -> list[WrenchSegment]:
    """Wahrburg et al. Sec. III-C, second experiment: as :func:`paper_force_scenario`, with a
    contact torque about base z of either sign (0.5–1.5 N·m) instead of the force."""
    return _paper_episodes(duration_s, seed, 0x57E7C6, 5, 0.5, 1.5, (-1.0, 1.0))


# --------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------
def _default_noise() -> np.ndarray:
    return np.array([0.4, 0.4, 0.25, 0.25, 0.12, 0.1, 0.08])


@dataclass
class Arm7SimParams:
    """All knobs of an arm7 simulation run.

    Seeds: ``robot_seed`` fixes the physical robot (inertia factors, friction error) --
    keep it equal between calibration and evaluation runs; ``seed`` fixes the run
    (trajectory frequencies/phases, current noise).

    * ``dt``: step (s), 1 kHz default.
    * ``trajectory``: :class:`TrajectorySpec`; ``gains``: :class:`ControllerGains`.
    * ``nominal_friction``: eq. 15 coefficients an estimator is told.
    * ``friction_error``: explicit :class:`FrictionError`, or None to draw one from
      ``robot_seed`` with ``friction_gain_error`` (relative, half-range) and
      ``friction_quad_error`` (fraction of c_C per (rad/s)^2).
    * ``friction_eps``: smooth-sign width of the TRUE friction, tanh(qd/eps) (rad/s).
    * ``tau_noise_std``: motor-current noise as joint-torque noise (N m), per joint.
    * ``inertia_mismatch``: half-range of the per-link factors on mass and rotational
      inertia of the TRUE model (``mass_scale``/``inertia_scale`` override them, (7,)).
    * ``encoder_counts_per_rad``: if set, ``q_meas`` is quantized to this resolution and
      ``dq_meas`` is the backward difference of the quantized ``q_meas`` (as a drive that
      differentiates its encoder would report); if None, ``q_meas = q`` and ``dq_meas = dq``
      exactly (quantization then happens in the emulator's encoder counts).
    * ``wrench``: list of :class:`WrenchSegment` (empty = no contact).
    """

    seed: int = 0
    robot_seed: int = 0
    dt: float = 1e-3
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)
    gains: ControllerGains = field(default_factory=ControllerGains)
    nominal_friction: FrictionParams = field(default_factory=FrictionParams.arm7_nominal)
    friction_error: FrictionError | None = None
    friction_gain_error: float = 0.05
    friction_quad_error: float = 0.2
    friction_eps: float = 1e-3
    tau_noise_std: np.ndarray = field(default_factory=_default_noise)
    inertia_mismatch: float = 0.05
    mass_scale: np.ndarray | None = None
    inertia_scale: np.ndarray | None = None
    encoder_counts_per_rad: float | None = None
    wrench: list[WrenchSegment] = field(default_factory=list)

    @classmethod
    def ideal(cls, seed: int = 0, **kw) -> "Arm7SimParams":
        """No noise, no inertia mismatch, no friction error (truth = nominal, smooth sign)."""
        base = dict(seed=seed, friction_error=FrictionError.zero(), tau_noise_std=np.zeros(7),
                    inertia_mismatch=0.0)
        base.update(kw)
        return cls(**base)


# --------------------------------------------------------------------------------------
# plant
# --------------------------------------------------------------------------------------
class Arm7Plant:
    """Ground-truth arm7 with its tracking controller; one :meth:`step` per ``dt``.

    Attributes (after construction and after each step; see the module docstring for the
    time alignment):

    * ``t`` (s), ``q``, ``dq`` (true state), ``ddq`` (true acceleration of the last step);
    * ``q_meas``, ``dq_meas``, ``tau_joint_meas`` (tau_cmd + current noise) -- what the
      drives report; ``tau_cmd`` the applied joint torque; ``q_ref`` the reference pose the
      controller used for the last step (reference at the step's start time);
    * ``f_ext`` (6,) true wrench ON the robot at the TCP origin, base axes; ``tau_ext`` =
      J_LWA^T f_ext; ``tau_fric_true`` the friction torque that acted over the step;
    * ``nominal_model`` / ``nominal_friction`` (what an estimator may know) vs
      ``true_model`` / ``true_friction_error`` (law: :meth:`true_friction`); ``mass_scale``,
      ``inertia_scale`` (per-link factors of the truth); ``nq``, ``joint_names``,
      ``tcp_frame_id``.

    Integration: semi-implicit (symplectic) Euler, dq += dt qdd, q += dt dq, with the stiff
    smooth-sign friction treated linearly implicitly:
    (M + dt D) qdd = tau_cmd - tau_f(dq) + J^T f - C dq - g,  D = max(0, d tau_f/d qd),
    solved with one ``pin.aba`` on a private copy of the true model whose armature is raised
    by dt D (exact: ABA with armature solves (M + diag(armature)) qdd = tau - nle).  Hence
    tau_fric_true = tau_f(dq) + D dt qdd, and M qdd + C dq + g + tau_fric_true =
    tau_cmd + J^T f holds exactly (at q, dq of the step start) for the reported quantities.
    """

    def __init__(self, params: Arm7SimParams, model: pin.Model | None = None) -> None:
        self.params = params
        self.dt = float(params.dt)
        self.nominal_model = load_arm7_model() if model is None else model
        nm = self.nominal_model
        if nm.nq != nm.nv:
            raise ValueError("Arm7Plant needs a model with nq == nv (revolute joints only)")
        self.nq = nm.nq
        n = self.nq
        self.joint_names = [nm.names[i] for i in range(1, nm.njoints)]
        if not nm.existFrame(TCP_FRAME):
            raise ValueError(f"model has no frame {TCP_FRAME!r}")
        self.tcp_frame_id = nm.getFrameId(TCP_FRAME)

        # --- the physical robot (robot_seed) ---
        rrng = np.random.default_rng([0xA7A7, int(params.robot_seed)])
        nb = nm.njoints - 1
        ms = rrng.uniform(1 - params.inertia_mismatch, 1 + params.inertia_mismatch, nb)
        js = rrng.uniform(1 - params.inertia_mismatch, 1 + params.inertia_mismatch, nb)
        if params.mass_scale is not None:
            ms = np.array(params.mass_scale, dtype=float)
        if params.inertia_scale is not None:
            js = np.array(params.inertia_scale, dtype=float)
        self.mass_scale, self.inertia_scale = ms, js
        self.true_model = copy.deepcopy(nm)
        for i in range(1, nm.njoints):
            I = nm.inertias[i]
            self.true_model.inertias[i] = pin.Inertia(I.mass * ms[i - 1], I.lever.copy(), I.inertia * js[i - 1])
        self.nominal_friction = params.nominal_friction.copy()
        ferr = params.friction_error
        if ferr is None:
            ferr = FrictionError.random(self.nominal_friction, rrng, params.friction_gain_error,
                                        params.friction_quad_error)
        self.true_friction_error = ferr
        if not params.friction_eps > 0.0:
            raise ValueError("friction_eps must be > 0 (smooth sign of the true friction)")
        self._fric = _TrueFrictionEval(self.nominal_friction, ferr, params.friction_eps)

        self.nominal_data = nm.createData()
        self.true_data = self.true_model.createData()
        # private copy for integration: its armature carries the implicit friction term
        self._sim_model = copy.deepcopy(self.true_model)
        self._sim_data = self._sim_model.createData()
        self._arm_true = np.array(self.true_model.armature, dtype=float)
        self._arm = self._arm_true.copy()

        # --- the run (seed) ---
        ss = np.random.SeedSequence([0x5EED, int(params.seed)])
        traj_ss, noise_ss = ss.spawn(2)
        self.trajectory = Trajectory(params.trajectory, np.random.default_rng(traj_ss))
        self._noise_rng = np.random.default_rng(noise_ss)
        self._noise_std = np.broadcast_to(np.asarray(params.tau_noise_std, float), (n,)).copy()
        self._noise_on = bool(np.any(self._noise_std > 0))
        self._noise_block = np.zeros((1024, n))
        self._noise_i = self._noise_block.shape[0]
        self.wrench_script = WrenchScript(params.wrench)
        self._cpr = params.encoder_counts_per_rad

        g = params.gains
        self._kp = np.broadcast_to(np.asarray(g.kp, float), (n,)).copy()
        self._kd = np.broadcast_to(np.asarray(g.kd, float), (n,)).copy()
        self._ki = np.broadcast_to(np.asarray(g.ki, float), (n,)).copy()
        self._z_max = float(g.z_max)
        self._use_i = bool(np.any(self._ki != 0))
        self._ff = bool(g.friction_ff)
        self._ff_eps = float(g.friction_ff_eps)
        self._sat = bool(g.saturate)
        self._effort = np.array(nm.effortLimit, dtype=float)
        if not np.all(np.isfinite(self._effort)) or np.any(self._effort <= 0):
            self._sat = False
        self._neg_effort = -self._effort

        # --- preallocated buffers ---
        self.q = np.empty(n)
        self.dq = np.empty(n)
        self.ddq = np.zeros(n)
        self.q_ref = np.zeros(n)
        self.q_meas = np.empty(n)
        self.dq_meas = np.empty(n)
        self.tau_cmd = np.zeros(n)
        self.tau_joint_meas = np.zeros(n)
        self.tau_fric_true = np.zeros(n)
        self.tau_ext = np.zeros(n)
        self.f_ext = np.zeros(6)
        self._z = np.zeros(n)
        self._e = np.empty(n)
        self._a = np.empty(n)
        self._tmp = np.empty(n)
        self._tf0 = np.empty(n)
        self._D = np.empty(n)
        self._tau_net = np.empty(n)
        self._qm_prev = np.empty(n)
        self._ffbuf = np.empty(n)
        self.reset()

    # ------------------------------------------------------------------
    def reset(self) -> None:
        """Back to t = 0 on the reference (q = q_d(0), dq = qd_d(0)); clears controller state.
        The noise stream and wrench script are not rewound."""
        self.k = 0
        self.t = 0.0
        qd, dqd, _ = self.trajectory.evaluate(0.0)
        self.q[:] = qd
        self.dq[:] = dqd
        self.ddq.fill(0.0)
        self._z.fill(0.0)
        self.tau_cmd.fill(0.0)
        self.tau_joint_meas.fill(0.0)
        self.tau_fric_true.fill(0.0)
        self.tau_ext.fill(0.0)
        self.f_ext.fill(0.0)
        self._measure(first=True)

    def _measure(self, first: bool = False) -> None:
        if self._cpr is None:
            self.q_meas[:] = self.q
            self.dq_meas[:] = self.dq
            return
        self._qm_prev[:] = self.q_meas
        np.multiply(self.q, self._cpr, out=self.q_meas)
        np.rint(self.q_meas, out=self.q_meas)
        self.q_meas /= self._cpr
        if first:
            self.dq_meas[:] = self.dq
        else:
            np.subtract(self.q_meas, self._qm_prev, out=self.dq_meas)
            self.dq_meas /= self.dt

    def _noise(self) -> np.ndarray:
        if self._noise_i >= self._noise_block.shape[0]:
            self._noise_rng.standard_normal(out=self._noise_block)
            self._noise_block *= self._noise_std
            self._noise_i = 0
        row = self._noise_block[self._noise_i]
        self._noise_i += 1
        return row

    def control(self) -> np.ndarray:
        """Tracking command from the current measurements (nominal model); updates the
        integral state.  Returns ``tau_cmd`` (also stored)."""
        qd, dqd, ddqd = self.trajectory.evaluate(self.t)
        self.q_ref[:] = qd
        e, a, tmp = self._e, self._a, self._tmp
        np.subtract(qd, self.q_meas, out=e)
        np.multiply(self._kp, e, out=a)
        np.subtract(dqd, self.dq_meas, out=tmp)
        tmp *= self._kd
        a += tmp
        a += ddqd
        if self._use_i:
            tmp[:] = e
            tmp *= self.dt
            self._z += tmp
            np.minimum(self._z, self._z_max, out=self._z)
            np.maximum(self._z, -self._z_max, out=self._z)
            np.multiply(self._ki, self._z, out=tmp)
            a += tmp
        tau = pin.rnea(self.nominal_model, self.nominal_data, self.q_meas, self.dq_meas, a)
        if self._ff:
            tau += friction_torque(self.nominal_friction, dqd, out=self._ffbuf, eps=self._ff_eps)
        if self._sat:
            np.minimum(tau, self._effort, out=tau)
            np.maximum(tau, self._neg_effort, out=tau)
        self.tau_cmd[:] = tau
        return self.tau_cmd

    def step(self, tau_cmd: np.ndarray | None = None) -> None:
        """Advance one ``dt`` with the TRUE dynamics.

        ``tau_cmd`` (N m, joint side) overrides the internal tracking controller for this
        step (e.g. a torque target received over CAN); by default the controller computes it
        from the measurements of the previous step.
        """
        if tau_cmd is None:
            self.control()
        else:
            self.tau_cmd[:] = tau_cmd
        sm, sd = self._sim_model, self._sim_data
        dt = self.dt
        # external wrench (held over the step) -> joint torques
        if self.wrench_script.evaluate(self.t, self.f_ext):
            J = pin.computeFrameJacobian(sm, sd, self.q, self.tcp_frame_id, pin.LOCAL_WORLD_ALIGNED)
            np.dot(J.T, self.f_ext, out=self.tau_ext)
        else:
            self.tau_ext.fill(0.0)
        # friction, linearly implicit: (M + dt D) qdd = tau_cmd + tau_ext - tau_f(dq) - nle,
        # solved by ABA on a copy of the true model whose armature is raised by dt D.
        self._fric.eval(self.dq, self._tf0, self._D)
        tn = self._tau_net
        np.subtract(self.tau_cmd, self._tf0, out=tn)
        tn += self.tau_ext
        arm = self._arm
        np.multiply(self._D, dt, out=arm)
        arm += self._arm_true
        sm.armature = arm
        ddq = pin.aba(sm, sd, self.q, self.dq, tn)
        self.ddq[:] = ddq
        np.multiply(self._D, ddq, out=self.tau_fric_true)
        self.tau_fric_true *= dt
        self.tau_fric_true += self._tf0
        # semi-implicit Euler
        ddq *= dt
        self.dq += ddq
        np.multiply(self.dq, dt, out=self._tmp)
        self.q += self._tmp
        self.k += 1
        self.t = self.k * dt
        # measurements
        self._measure()
        if self._noise_on:
            np.add(self.tau_cmd, self._noise(), out=self.tau_joint_meas)
        else:
            self.tau_joint_meas[:] = self.tau_cmd

    def true_friction(self, dq, out: np.ndarray | None = None) -> np.ndarray:
        """True friction law tau_f,true(dq) (N m) of this robot (smooth sign, with error)."""
        return true_friction_torque(self.nominal_friction, self.true_friction_error, dq,
                                    eps=self.params.friction_eps, out=out)

    def truth_wrench(self) -> tuple[np.ndarray, np.ndarray]:
        """(force (3,) N, torque (3,) N m) of the last step: ON the robot, TCP origin, base axes."""
        return self.f_ext[:3].copy(), self.f_ext[3:].copy()

    def tcp_jacobian(self, q: np.ndarray | None = None, model: str = "nominal") -> np.ndarray:
        """J_LWA (6, nq) of the TCP at ``q`` (default: true q) on the nominal or true model."""
        q = self.q if q is None else np.asarray(q, float)
        m, d = (self.nominal_model, self.nominal_data) if model == "nominal" else (self.true_model, self.true_data)
        return pin.computeFrameJacobian(m, d, q, self.tcp_frame_id, pin.LOCAL_WORLD_ALIGNED).copy()


def run(plant: Arm7Plant, n_steps: int) -> dict[str, np.ndarray]:
    """Step ``plant`` ``n_steps`` times and return preallocated arrays (row k = step k):

    ``t`` (n,) end time of the step; ``q``, ``dq`` (n, nq) measured (q_meas, dq_meas) at t;
    ``tau`` measured joint torque over the step; ``f_true`` (n, 6) true wrench over the step
    (ON the robot, TCP, base axes); truth extras ``q_true``, ``dq_true``, ``ddq_true``,
    ``tau_cmd``, ``tau_fric_true``, ``tau_ext``, and ``q_ref`` (reference at the step's start
    time, so ``q_true[k]`` compares with ``q_ref[k + 1]``).
    """
    n, nq = int(n_steps), plant.nq
    out = {"t": np.empty(n)}
    for k in ("q", "dq", "tau", "q_ref", "q_true", "dq_true", "ddq_true", "tau_cmd", "tau_fric_true", "tau_ext"):
        out[k] = np.empty((n, nq))
    out["f_true"] = np.empty((n, 6))
    t, q, dq, tau, f = out["t"], out["q"], out["dq"], out["tau"], out["f_true"]
    qt, dqt, ddqt, tc, tfr, tex, qr = (out[k] for k in ("q_true", "dq_true", "ddq_true", "tau_cmd", "tau_fric_true",
                                                        "tau_ext", "q_ref"))
    for k in range(n):
        plant.step()
        t[k] = plant.t
        q[k] = plant.q_meas
        dq[k] = plant.dq_meas
        tau[k] = plant.tau_joint_meas
        f[k] = plant.f_ext
        qt[k] = plant.q
        dqt[k] = plant.dq
        ddqt[k] = plant.ddq
        tc[k] = plant.tau_cmd
        tfr[k] = plant.tau_fric_true
        tex[k] = plant.tau_ext
        qr[k] = plant.q_ref
    return out


if __name__ == "__main__":
    _dur = 20.0
    _p = Arm7SimParams(seed=1, wrench=default_scenario(_dur, seed=1), encoder_counts_per_rad=2**20 / (2 * np.pi))
    _plant = Arm7Plant(_p)
    _n = int(_dur / _p.dt)
    for _ in range(200):        # warm-up
        _plant.step()
    _t0 = time.perf_counter()
    for _ in range(_n):
        _plant.step()
    _el = time.perf_counter() - _t0
    print(f"arm7 plant: {_n} steps, mean step time {_el / _n * 1e6:.1f} us")
    _plant2 = Arm7Plant(_p)
    _t0 = time.perf_counter()
    _res = run(_plant2, _n)
    _el = time.perf_counter() - _t0
    print(f"run(): {_n} steps, {_el / _n * 1e6:.1f} us per step incl. logging")
    _err = _res["q_true"][:-1] - _res["q_ref"][1:]
    print("tracking RMS error per joint (rad):", np.array2string(np.sqrt(np.mean(_err**2, axis=0)), precision=2))
