r"""Actuator torque τ_act from chamber pressures, and the pressure-dependent static friction bound
δ_fric(p), for the bionic soft arm (Pilch et al., eqs. 1, 2 and 8).

Both are linear in the vector p ∈ Rⁿ of measured absolute chamber pressures (Pa):

    τ_act(p)  = A p + b                      A ∈ R^{7×n} (N·m/Pa), b ∈ R⁷ (N·m)
    δ_fric(p) = max(0, δ_fric,0 + C p)        C ∈ R^{7×n} (N·m/Pa, ≥ 0), δ_fric,0 ∈ R⁷ (N·m)

Row i belongs to joint q_i in the paper's order q = [rot1 rot2 rot3 seg1 seg2 seg3 seg4]
(three rotary drives, four bellows segments; Fig. 2). A is the identified actuation map; its
physical reading for the default chambers (those of config/soft_arm.dbc: two per rotary drive,
three per bellows segment):

* rotary vane drive i, chambers a/b: a_ia = +V_i, a_ib = −V_i (displacement per radian, m³/rad),
  τ = V·(p_a − p_b);
* bellows segment i, chambers a, b, c at 120° around the segment axis, a on the side that
  lengthens for positive bending q_i, b and c at ±60° from the opposite side: the axial chamber
  forces A_eff·p_j act at lever arms r·cos φ_j from the bending axis, so
  τ = A_eff·r·(p_a − (p_b + p_c)/2), i.e. a_ia = +A_eff·r, a_ib = a_ic = −A_eff·r/2 (effective
  area × lever arm × pressure difference). The out-of-plane moment ∝ (p_b − p_c) bends the
  segment out of its plane, which q does not describe (the rotary drives choose the plane); it is
  not part of τ_act.

b absorbs a constant bias of the identification (e.g. a pre-bent bellows); the ambient pressure
cancels because every row sums to zero.

The paper names δ_fric(p) "the pressure-dependent static friction values" without giving their
form. We use the affine bound above: the friction of a seal grows with the pressure that presses
it onto its running surface (rotary vane drives), while a bellows has no sliding seals and only a
small hysteresis. With equal coefficients for all chambers of a drive, δ_fric depends on the
pressure level Σ_j p_j (co-contraction), not on the pressure differences that set the torque.

Default chambers (n = 18, in this order, the order of config/soft_arm.dbc): rot1_a rot1_b rot2_a
rot2_b rot3_a rot3_b seg1_a seg1_b seg1_c … seg4_a seg4_b seg4_c. A configuration with another
set of chambers just gives other A and C (and ``chambers`` names that match the pressure inputs).

``ActuationParams`` is the pydantic config block; ``Actuation`` the evaluated map. For the hot
path ``Actuation.stacked`` is [[A, b], [C, δ_fric,0]] (14 × (n+1)): one ``np.dot`` with
[p; 1] yields τ_act and δ_fric together.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

#: the paper's order of q (Fig. 2): rotary drives q1..q3, bellows segments q4..q7
PAPER_JOINTS: tuple[str, ...] = ("rot1", "rot2", "rot3", "seg1", "seg2", "seg3", "seg4")
N_JOINTS = 7

#: displacement of the rotary vane drives, m³/rad (τ = V·(p_a − p_b): 12 N·m at 300 kPa for rot1)
ROTARY_V = (4.0e-5, 3.0e-5, 2.0e-5)
#: bellows: effective area of a chamber (m², ø50/45/40/40 mm) × its lever arm (m) for chamber a
BELLOWS_AREA = (1.963e-3, 1.590e-3, 1.257e-3, 1.257e-3)
BELLOWS_LEVER = (0.045, 0.040, 0.035, 0.035)
#: static friction bound at zero pressure (N·m) and its growth per Pa of each chamber (N·m/Pa)
FRICTION_0 = (0.05, 0.05, 0.04, 0.02, 0.02, 0.02, 0.02)
FRICTION_PER_PA = (2.0e-7, 2.0e-7, 1.5e-7, 5.0e-8, 5.0e-8, 5.0e-8, 5.0e-8)
#: chambers per drive: rotary drives two (a, b), bellows segments three (a, b, c)
CHAMBER_SUFFIXES = (("a", "b"),) * 3 + (("a", "b", "c"),) * 4


def default_chambers() -> list[str]:
    return [f"{j}_{s}" for j, sfx in zip(PAPER_JOINTS, CHAMBER_SUFFIXES) for s in sfx]


def _default_rows() -> list[list[float]]:
    """Per drive, the coefficients of its own chambers (N·m/Pa)."""
    rows = [[v, -v] for v in ROTARY_V]
    rows += [[a * r, -a * r / 2, -a * r / 2] for a, r in zip(BELLOWS_AREA, BELLOWS_LEVER)]
    return rows


def _block(rows: list[list[float]]) -> list[list[float]]:
    n = sum(len(r) for r in rows)
    M = np.zeros((N_JOINTS, n))
    j = 0
    for i, r in enumerate(rows):
        M[i, j:j + len(r)] = r
        j += len(r)
    return M.tolist()


def default_A() -> list[list[float]]:
    """7 × 18 map of the default chambers: ±V (rotary), A_eff·r·[1, −½, −½] (bellows), N·m/Pa."""
    return _block(_default_rows())


def default_C() -> list[list[float]]:
    return _block([[c] * len(sfx) for c, sfx in zip(FRICTION_PER_PA, CHAMBER_SUFFIXES)])


class ActuationParams(BaseModel):
    """τ_act = A p + b and δ_fric(p) = max(0, δ_fric,0 + C p); rows in the paper's q order."""

    model_config = ConfigDict(extra="forbid")

    chambers: list[str] = Field(default_factory=default_chambers)     # names of p's entries
    A: list[list[float]] = Field(default_factory=default_A)           # 7 × n, N·m/Pa
    offset: list[float] = Field(default_factory=lambda: [0.0] * N_JOINTS)        # b, N·m
    friction_delta0: list[float] = Field(default_factory=lambda: list(FRICTION_0))   # N·m, ≥ 0
    friction_coeff: list[list[float]] = Field(default_factory=default_C)          # 7 × n, N·m/Pa, ≥ 0

    @model_validator(mode="after")
    def _shapes(self):
        n = len(self.chambers)
        if n == 0:
            raise ValueError("chambers: at least one chamber")
        if len(set(self.chambers)) != n:
            raise ValueError("chambers: names must be unique")
        for key in ("A", "friction_coeff"):
            M = getattr(self, key)
            if len(M) != N_JOINTS or any(len(r) != n for r in M):
                raise ValueError(f"{key}: expected {N_JOINTS} rows of {n} values (one per chamber)")
        for key in ("offset", "friction_delta0"):
            if len(getattr(self, key)) != N_JOINTS:
                raise ValueError(f"{key}: expected {N_JOINTS} values")
        if any(v < 0 for v in self.friction_delta0) or any(v < 0 for r in self.friction_coeff for v in r):
            raise ValueError("friction_delta0 and friction_coeff must be >= 0 (δ_fric is a bound)")
        A = np.asarray(self.A, dtype=float)
        if not np.all(np.isfinite(A)) or np.linalg.matrix_rank(A) < N_JOINTS:
            raise ValueError("A must be finite with rank 7 (every joint actuated independently)")
        return self


class Actuation:
    """The evaluated actuation map, rows permuted by ``row_index`` (default: paper order).

    ``row_index[k]`` is the paper-order row that becomes row k (e.g. the model's velocity order).
    """

    def __init__(self, params: ActuationParams | None = None, row_index: Sequence[int] | None = None):
        params = params or ActuationParams()
        self.params = params
        self.chambers: tuple[str, ...] = tuple(params.chambers)
        self.n = n = len(self.chambers)
        idx = np.arange(N_JOINTS) if row_index is None else np.asarray(row_index, dtype=np.intp)
        self.A = np.asarray(params.A, dtype=float)[idx]
        self.b = np.asarray(params.offset, dtype=float)[idx]
        self.C = np.asarray(params.friction_coeff, dtype=float)[idx]
        self.delta0 = np.asarray(params.friction_delta0, dtype=float)[idx]
        # [[A, b], [C, δ0]]: one dot with [p; 1] gives [τ_act; δ_fric]
        self.stacked = np.zeros((2 * N_JOINTS, n + 1))
        self.stacked[:N_JOINTS, :n] = self.A
        self.stacked[:N_JOINTS, n] = self.b
        self.stacked[N_JOINTS:, :n] = self.C
        self.stacked[N_JOINTS:, n] = self.delta0
        self.A_pinv = np.linalg.pinv(self.A)
        for arr in (self.A, self.b, self.C, self.delta0, self.stacked, self.A_pinv):
            arr.setflags(write=False)

    def tau_act(self, p: np.ndarray) -> np.ndarray:
        """τ_act = A p + b (N·m)."""
        return self.A @ np.asarray(p, dtype=float) + self.b

    def delta_fric(self, p: np.ndarray) -> np.ndarray:
        """δ_fric(p) = max(0, δ_fric,0 + C p) (N·m): static friction bound per joint."""
        return np.maximum(self.C @ np.asarray(p, dtype=float) + self.delta0, 0.0)

    def pressures_for(self, tau: np.ndarray, p_level: np.ndarray | float, p_min: float = 100e3,
                      p_max: float = 400e3, iters: int = 200) -> tuple[np.ndarray, bool]:
        """Chamber pressures p with A p + b = τ, closest to the level ``p_level`` (the inverse map).

        p = p_level + A⁺(τ − b − A p_level): for an antagonistic pair the symmetric split
        p_a,b = p_level ± Δp/2 (the pressure level sets the co-contraction, i.e. stiffness and
        δ_fric). If that leaves [p_min, p_max], alternating projections onto the box and the affine
        set {A p + b = τ} move the pressure level (a null-space direction of A) until it fits.
        Returns (p, feasible); when infeasible p is clipped and A p + b ≠ τ.
        """
        tau = np.asarray(tau, dtype=float)
        level = np.asarray(p_level, dtype=float)
        if level.shape != (self.n,):
            level = np.full(self.n, float(level))
        p = level + self.A_pinv @ (tau - self.b - self.A @ level)
        tol = 1e-6 * max(p_max, 1.0)
        if p.min() >= p_min - tol and p.max() <= p_max + tol:
            return p, True
        for _ in range(iters):
            np.clip(p, p_min, p_max, out=p)
            r = tau - self.b - self.A @ p
            p += self.A_pinv @ r
            if p.min() >= p_min - tol and p.max() <= p_max + tol:
                return p, True
        np.clip(p, p_min, p_max, out=p)
        return p, False
