"""Joint friction model (Wahrburg et al., eq. 15) and its speed-dependent error variance (eq. 16).

Eq. (15), per joint i:

    τ̂_fric,i = (c_C,i + c_S,i · exp(−(q̇_i / v_S,i)²)) · sgn(q̇_i) + c_V,i · q̇_i

with Coulomb level c_C [N·m], stiction (break-away excess over Coulomb) c_S [N·m], Stribeck
velocity v_S [rad/s] and viscous coefficient c_V [N·m·s/rad]. The paper typesets the exponent as
(q̇²/v_S)², which is not dimensionless; we use the standard Stribeck form (q̇/v_S)² (as the
project notes do). sgn(0) = 0, so the model gives no friction torque at exact standstill.

Eq. (16): the variance σ_i² of the friction-model error is σ²_standstill,i for |q̇_i| < β_i and
σ²_moving,i otherwise.

Everything is vectorised: ``dq`` may be (N,) or (..., N) and the per-joint parameters broadcast
along the last axis. Functions take ``out=`` so the estimator's hot path allocates nothing.
"""
from __future__ import annotations

from typing import Annotated, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, NonNegativeFloat, PositiveFloat

# A per-joint parameter: one value for all joints, or a list with one value per joint.
NonNegPerJoint = Union[NonNegativeFloat, Annotated[list[NonNegativeFloat], Field(min_length=1)]]
PosPerJoint = Union[PositiveFloat, Annotated[list[PositiveFloat], Field(min_length=1)]]


def per_joint(value: float | list[float] | np.ndarray, n: int, name: str) -> np.ndarray:
    """Broadcast a scalar-or-list parameter to a read-only float64 array of length ``n``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    elif arr.shape != (n,):
        raise ValueError(f"{name}: expected one value or {n} values (one per joint), got {arr.size}")
    else:
        arr = arr.copy()
    arr.setflags(write=False)
    return arr


class FrictionParams(BaseModel):
    """Eq. (15) coefficients, per joint (a scalar applies to every joint)."""

    model_config = ConfigDict(extra="forbid")

    c_C: NonNegPerJoint = 0.0   # Coulomb friction, N·m
    c_S: NonNegPerJoint = 0.0   # stiction (break-away excess over Coulomb), N·m
    v_S: PosPerJoint = 0.01     # Stribeck velocity, rad/s
    c_V: NonNegPerJoint = 0.0   # viscous friction, N·m·s/rad


def friction_torque(
    dq: np.ndarray,
    c_C: np.ndarray,
    c_S: np.ndarray,
    v_S: np.ndarray,
    c_V: np.ndarray,
    out: np.ndarray | None = None,
    work: np.ndarray | None = None,
) -> np.ndarray:
    """τ̂_fric(q̇), eq. (15). ``out`` and ``work`` (same shape as ``dq``, not aliasing it)
    avoid allocation."""
    dq = np.asarray(dq, dtype=np.float64)
    if out is None:
        out = np.empty(np.broadcast_shapes(dq.shape, np.shape(c_C)))
    if work is None:
        work = np.empty_like(out)
    np.divide(dq, v_S, out=out)          # q̇ / v_S
    np.square(out, out=out)
    np.negative(out, out=out)
    np.exp(out, out=out)                 # exp(−(q̇/v_S)²)
    out *= c_S
    out += c_C                           # c_C + c_S·exp(…)
    np.sign(dq, out=work)
    out *= work                          # (…)·sgn(q̇)
    np.multiply(dq, c_V, out=work)
    out += work                          # + c_V·q̇                                         (15)
    return out


def speed_dependent_variance(
    dq: np.ndarray,
    beta: np.ndarray,
    var_standstill: np.ndarray,
    var_moving: np.ndarray,
    out: np.ndarray | None = None,
    work: np.ndarray | None = None,
) -> np.ndarray:
    """σ_i²(q̇_i), eq. (16): ``var_standstill`` where |q̇_i| < β_i, else ``var_moving``."""
    dq = np.asarray(dq, dtype=np.float64)
    if out is None:
        out = np.empty(np.broadcast_shapes(dq.shape, np.shape(beta)))
    if work is None:
        work = np.empty(out.shape, dtype=bool)
    np.abs(dq, out=out)
    np.less(out, beta, out=work)         # |q̇_i| < β_i
    np.copyto(out, var_moving)
    np.copyto(out, var_standstill, where=work)                                          # (16)
    return out


class FrictionModel:
    """Eq. (15) with fixed per-joint coefficients; ``model(dq, out=)`` evaluates it.

    The coefficient arrays are read-only (the model is the immutable half of the estimator);
    a scratch array for the (N,) case is kept so that the hot path allocates nothing.
    """

    def __init__(self, c_C, c_S, v_S, c_V, n: int | None = None):
        if n is None:
            n = int(np.size(c_C)) if np.ndim(c_C) else 1
        self.n = n
        self.c_C = per_joint(c_C, n, "friction.c_C")
        self.c_S = per_joint(c_S, n, "friction.c_S")
        self.v_S = per_joint(v_S, n, "friction.v_S")
        self.c_V = per_joint(c_V, n, "friction.c_V")
        if np.any(self.v_S <= 0.0):
            raise ValueError("friction.v_S must be > 0")
        self._work = np.empty(n)
        self._neg_inv_vS2 = -1.0 / (self.v_S * self.v_S)
        # τ̂_fric = [diag c_V | diag c_C | diag c_S] · [q̇; sgn q̇; sgn q̇ · exp(−(q̇/v_S)²)]: the
        # per-joint weighted sum of (15) as one matrix–vector product (fewer numpy calls)
        self._coef = np.hstack([np.diag(self.c_V), np.diag(self.c_C), np.diag(self.c_S)])
        self._coef.setflags(write=False)
        self._z = np.zeros(3 * n)
        self._z_parts = (self._z[:n], self._z[n:2 * n], self._z[2 * n:])

    @classmethod
    def from_params(cls, params: FrictionParams | None, n: int) -> "FrictionModel":
        params = params or FrictionParams()
        return cls(params.c_C, params.c_S, params.v_S, params.c_V, n=n)

    @classmethod
    def zero(cls, n: int) -> "FrictionModel":
        return cls(0.0, 0.0, 1.0, 0.0, n=n)

    def __call__(self, dq: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """τ̂_fric(q̇), eq. (15); ``out`` must not alias ``dq``."""
        if type(dq) is not np.ndarray or dq.dtype != np.float64:
            dq = np.asarray(dq, dtype=np.float64)
        if out is None or dq.shape != (self.n,):
            return friction_torque(dq, self.c_C, self.c_S, self.v_S, self.c_V, out=out)
        z = self._z                          # hot path: same terms, fewer calls
        zq, zs, ze = self._z_parts
        np.copyto(zq, dq)
        return self._stacked(z, zq, zs, ze, out)

    def _stacked(self, z: np.ndarray, zq: np.ndarray, zs: np.ndarray, ze: np.ndarray,
                 out: np.ndarray) -> np.ndarray:
        """τ̂_fric from z = [q̇; ·; ·] (3n, with its thirds zq, zs, ze as views): fills zs, ze."""
        np.sign(zq, zs)                      # sgn q̇
        np.multiply(zq, zq, ze)
        ze *= self._neg_inv_vS2              # −(q̇/v_S)²
        np.exp(ze, ze)
        ze *= zs                             # sgn q̇ · exp(−(q̇/v_S)²)
        self._coef.dot(z, out)               # c_V q̇ + (c_C + c_S exp(…)) sgn q̇                 (15)
        return out

    def to_params(self) -> FrictionParams:
        return FrictionParams(c_C=self.c_C.tolist(), c_S=self.c_S.tolist(),
                              v_S=self.v_S.tolist(), c_V=self.c_V.tolist())
