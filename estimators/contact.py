r"""Contact probability from a Gaussian force estimate (Pilch et al., eqs. 9–18).

Every estimator yields a force estimate F ~ N(μ, Σ) (the 3-D force part of its GaussianWrench,
eq. 9). Contact is decided on the force component along one direction d: the scalar
F_C = dᵀF is Gaussian,

    F_C ~ N(μ_C, σ_C²),   μ_C = dᵀμ,   σ_C² = dᵀΣd,                                   (11), (17)

and "no contact" is the event F_C ≤ 0 (a contact force can only push, so a non-positive
component along the contact direction means no contact). Hence

    ¬P_C = P(F_C ≤ 0) = ∫_{−∞}^{0} N(x | μ_C, σ_C²) dx = Φ(−μ_C / σ_C)                  (13), (18)
     P_C = 1 − ¬P_C = Φ(μ_C / σ_C),                                                  (14)

with Φ the standard normal CDF. Two choices of d:

* estimated direction (eqs. 10–14): d = û = μ/‖μ‖ (10), so μ_C = ‖μ‖ ≥ 0 (12) and
  σ_C² = ûᵀΣû (11): ``p_contact_estimated``;
* known direction (eqs. 16–18), e.g. the normal of a surface the tool is pressed onto:
  P_C,ctrl = P(dᵀF > 0) = Φ(dᵀμ / √(dᵀΣd)): ``p_contact_known``. Pilch's eq. (18) integrates
  below 0 because there the push force is negative along z; that is d = −z here. d is given in
  the wrench's axes and sign convention (for ``on_robot`` wrenches: the direction in which the
  environment pushes the robot).

On the "2·P" in the paper's eq. (13): it reads ¬P_C = 2·P(F_C ≤ 0) = ∫_{−∞}^0 N dx, and the two
right-hand sides differ by exactly that factor, so one of them is a slip. We keep the integral,
i.e. ¬P_C = P(F_C ≤ 0), because (a) it is the probability of the event the text defines as
"no contact", (b) it is the same construction as eq. (18), which has no factor 2, so both
P_C's are one function P(dᵀF > 0) and a threshold means the same for both, and (c) it is a
probability that a Monte-Carlo test can check (tests/unit/test_contact.py). Consequences:

* with the estimated direction P_C ≥ ½ (μ_C ≥ 0 by construction); a zero force estimate gives
  P_C = ½, which is the text's remark that F_C is then negative with 50 % probability;
* the default threshold 0.9973 is reached at μ_C = Φ⁻¹(0.9973)·σ_C ≈ 2.78 σ_C; the release
  default 0.95 at 1.645 σ_C. (Reading the factor 2 literally would give P'_C = 2Φ(μ_C/σ_C) − 1
  = 2P_C − 1, which equals 0.9973 exactly at the paper's "±3σ"; that reading corresponds to a
  threshold of (1 + 0.9973)/2 = 0.99865 here.)

A contact force level F₀ ≥ 0 (``force_level``) generalises the event to "the force along d
exceeds F₀": P_C = Φ((μ_C − F₀)/σ_C); F₀ = 0 is the paper's construction. Along the estimated
direction μ_C = ‖μ‖ ≥ 0, so with F₀ = 0 a pure-noise estimate already gives P_C ≈ Φ(1.6) ≈ 0.9 on
average (‖μ‖/σ_C of a 3-D noise vector); a level of a few σ_C makes P_C low in free motion and
keeps it → 1 in contact, which is what a consumer of a contact probability expects.

d is treated as fixed: for the estimated direction P_C is the probability of a positive force
along the estimated direction, conditional on that direction.

``ContactDetector`` turns P_C into a decision with hysteresis: it enters contact when
P_C ≥ ``threshold`` (and μ_C ≥ ``min_force``) and leaves when P_C < ``release`` (or
μ_C < ``release_force``), so a P_C hovering around the threshold does not chatter.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from gatewayd.compiled import PURE_PYTHON

from .base import ContactEstimate, GaussianWrench

DEFAULT_THRESHOLD = 0.9973   # Pilch: detection at 99.73 %
DEFAULT_RELEASE = 0.95

_SQRT1_2 = 1.0 / math.sqrt(2.0)


def normal_cdf(x: float) -> float:
    """Φ(x), the standard normal CDF."""
    return 0.5 * math.erfc(-x * _SQRT1_2)


class Projection(NamedTuple):
    p: float                       # P_C = P(dᵀF > 0)
    mu_C: float                    # dᵀμ, N
    sigma_C: float                 # √(dᵀΣd), N
    direction: np.ndarray | None   # unit d (None when the estimated direction is undefined)


def _p_from_moments(mu_C: float, var_C: float) -> tuple[float, float]:
    """(P(F_C > 0), σ_C) for F_C ~ N(μ_C, var_C); var_C ≤ 0 means a deterministic F_C."""
    if var_C > 0.0 and math.isfinite(var_C):
        sigma = math.sqrt(var_C)
        return normal_cdf(mu_C / sigma), sigma                                     # (14), (18)
    if not math.isfinite(var_C):
        return 0.5, math.inf
    return (1.0 if mu_C > 0.0 else 0.5 if mu_C == 0.0 else 0.0), 0.0


def _quad(S: np.ndarray, d0: float, d1: float, d2: float) -> float:
    """dᵀSd for a 3×3 S (plain floats: cheaper than numpy for 3-vectors)."""
    r0, r1, r2 = S.tolist() if isinstance(S, np.ndarray) else S
    return (d0 * (d0 * r0[0] + d1 * r0[1] + d2 * r0[2])
            + d1 * (d0 * r1[0] + d1 * r1[1] + d2 * r1[2])
            + d2 * (d0 * r2[0] + d1 * r2[1] + d2 * r2[2]))


_new_projection = tuple.__new__       # Projection(...) without the namedtuple's Python-level __new__
_ndarray = np.ndarray

try:                                  # the compiled projection (estimators/_momentum.c)
    from ._momentum import contact_projection as _contact_projection
except ImportError:                   # not built: the Python code of p_contact_estimated
    _contact_projection = None
if PURE_PYTHON:
    _contact_projection = None
_sqrt, _isfinite, _erfc = math.sqrt, math.isfinite, math.erfc


def p_contact_estimated(mu: np.ndarray, Sigma: np.ndarray, level: float = 0.0) -> Projection:
    """P_C along the estimated direction û = μ/‖μ‖, eqs. (10)–(14); ``level`` F₀ ≥ 0 gives
    P(F_C > F₀) (see the module docstring). One C call for float64 arrays (the same arithmetic,
    ``contact_projection``); :func:`p_contact_estimated_reference` otherwise."""
    if _contact_projection is not None and type(mu) is _ndarray and type(Sigma) is _ndarray:
        try:
            r = _contact_projection(mu, Sigma, level)
        except (ValueError, TypeError):          # other dtypes or shapes: the Python code
            return p_contact_estimated_reference(mu, Sigma, level)
        if len(r) == 3:
            return _new_projection(Projection, (r[0], r[1], r[2], None))
        return _new_projection(Projection, (r[0], r[1], r[2], np.array(r[3:])))
    return p_contact_estimated_reference(mu, Sigma, level)


def p_contact_estimated_reference(mu: np.ndarray, Sigma: np.ndarray, level: float = 0.0) -> Projection:
    """:func:`p_contact_estimated` in Python (the reference of the compiled projection)."""
    # (the once-per-cycle path: _quad and _p_from_moments inlined, same arithmetic)
    m0, m1, m2 = mu.tolist() if isinstance(mu, np.ndarray) else map(float, mu)
    norm = _sqrt(m0 * m0 + m1 * m1 + m2 * m2)                                    # μ_C, (12)
    if norm == 0.0 or not _isfinite(norm):
        return Projection(0.5, 0.0 if norm == 0.0 else norm, math.nan, None)
    d0, d1, d2 = m0 / norm, m1 / norm, m2 / norm                                 # (10)
    r0, r1, r2 = Sigma.tolist() if isinstance(Sigma, np.ndarray) else Sigma
    var_C = (d0 * (d0 * r0[0] + d1 * r0[1] + d2 * r0[2])                         # (11)
             + d1 * (d0 * r1[0] + d1 * r1[1] + d2 * r1[2])
             + d2 * (d0 * r2[0] + d1 * r2[1] + d2 * r2[2]))
    if var_C > 0.0 and _isfinite(var_C):                                         # (13), (14)
        sigma = _sqrt(var_C)
        p = 0.5 * _erfc(-((norm - level) / sigma) * _SQRT1_2)
    else:
        p, sigma = _p_from_moments(norm - level, var_C)
    return _new_projection(Projection, (p, norm, sigma, np.array((d0, d1, d2))))


def p_contact_known(mu: np.ndarray, Sigma: np.ndarray, d: np.ndarray, level: float = 0.0) -> Projection:
    """P_C,ctrl = P(dᵀF > F₀) along a known direction d, eqs. (16)–(18) (F₀ = ``level``, 0 in the paper)."""
    d0, d1, d2 = (float(v) for v in d)
    norm = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if norm == 0.0:
        raise ValueError("contact direction must be non-zero")
    if norm != 1.0:
        d0, d1, d2 = d0 / norm, d1 / norm, d2 / norm
    m0, m1, m2 = mu.tolist() if isinstance(mu, np.ndarray) else map(float, mu)
    mu_C = d0 * m0 + d1 * m1 + d2 * m2                                           # (17)
    var_C = _quad(Sigma, d0, d1, d2)                                             # (17)
    p, sigma = _p_from_moments(mu_C - level, var_C)                              # (18)
    return Projection(p, mu_C, sigma, np.array((d0, d1, d2)))


def force_moments(wrench: GaussianWrench) -> tuple[np.ndarray, np.ndarray]:
    """The force part N(μ, Σ) of any GaussianWrench (3-D force, upper-left 3×3 of cov)."""
    return wrench.force, wrench.cov[:3, :3]


class ContactParams(BaseModel):
    """Contact decision settings (shared by every estimator's params)."""

    model_config = ConfigDict(extra="forbid")

    threshold: float = Field(DEFAULT_THRESHOLD, gt=0.5, lt=1.0)  # enter contact at P_C ≥ this
    release: float | None = Field(None, gt=0.0, lt=1.0)   # leave at P_C < this; None: min(0.95, threshold)
    force_level: float = Field(0.0, ge=0.0)               # N; F₀: P_C = P(F_C > F₀); 0 = the paper's
    min_force: float = Field(0.0, ge=0.0)                 # N; entering also needs μ_C ≥ this
    release_force: float | None = Field(None, ge=0.0)     # N; leave at μ_C < this; None: min_force
    direction: list[float] | None = None                  # known direction (base axes) → P_C,ctrl (16–18)

    @field_validator("direction")
    @classmethod
    def _direction_3d(cls, v):
        if v is not None and (len(v) != 3 or not any(v)):
            raise ValueError("direction must be 3 numbers, not all zero")
        return v

    @model_validator(mode="after")
    def _hysteresis_order(self):
        if self.release is not None and self.release > self.threshold:
            raise ValueError("release must be <= threshold")
        if self.release_force is not None and self.release_force > self.min_force:
            raise ValueError("release_force must be <= min_force")
        return self


class ContactDetector:
    """Stateful contact decision with hysteresis on P_C (and optionally on μ_C)."""

    def __init__(
        self,
        threshold: float = DEFAULT_THRESHOLD,
        release: float | None = None,
        min_force: float = 0.0,
        release_force: float | None = None,
        direction: np.ndarray | list[float] | None = None,
        force_level: float = 0.0,
    ):
        self.force_level = float(force_level)
        self.threshold = float(threshold)
        self.release = float(min(DEFAULT_RELEASE, threshold) if release is None else release)
        self.min_force = float(min_force)
        self.release_force = float(min_force if release_force is None else release_force)
        if not (self.release <= self.threshold and self.release_force <= self.min_force):
            raise ValueError("hysteresis needs release <= threshold and release_force <= min_force")
        if direction is not None:
            d = np.asarray(direction, dtype=np.float64).reshape(3)
            n = float(np.linalg.norm(d))
            if n == 0.0:
                raise ValueError("contact direction must be non-zero")
            direction = d / n
            direction.setflags(write=False)
        self.direction: np.ndarray | None = direction
        self.reset()

    @classmethod
    def from_params(cls, params: ContactParams | None) -> "ContactDetector":
        params = params or ContactParams()
        return cls(params.threshold, params.release, params.min_force, params.release_force,
                   params.direction, params.force_level)

    def reset(self) -> None:
        self.in_contact = False
        self.last = Projection(0.5, 0.0, math.nan, None)

    def update(self, mu: np.ndarray, Sigma: np.ndarray, valid: bool = True) -> ContactEstimate:
        """Decide on the force estimate N(mu, Sigma) (3-vector, 3×3)."""
        if not valid:  # hold the decision; the estimate says it is not to be trusted
            return ContactEstimate(self.last.p, self.in_contact, self.threshold,
                                   self.last.direction, valid=False)
        if self.direction is None:
            proj = p_contact_estimated(mu, Sigma, self.force_level)
        else:
            proj = p_contact_known(mu, Sigma, self.direction, self.force_level)
        return self.decide(proj)

    def decide(self, proj: Projection) -> ContactEstimate:
        """The hysteresis decision on a valid estimate's projection (:meth:`update` computes
        it; an estimator that has it already, e.g. from a compiled output step, calls this)."""
        self.last = proj
        if self.in_contact:
            if proj.p < self.release or proj.mu_C < self.release_force:
                self.in_contact = False
        elif proj.p >= self.threshold and proj.mu_C >= self.min_force:
            self.in_contact = True
        return ContactEstimate(proj.p, self.in_contact, self.threshold, proj.direction, valid=True)

    def update_wrench(self, wrench: GaussianWrench) -> ContactEstimate:
        mu, Sigma = force_moments(wrench)
        return self.update(mu, Sigma, wrench.valid)
