"""Motor-current Kalman wrench estimator (Wahrburg et al.) and momentum-observer baselines.

Model (eqs. 5–9), with the wrench f ON the robot at the TCP in base axes (s = +1 in the notes;
the paper's A_c has −Jᵀ, i.e. the wrench the robot applies):

    ẋ = A_c x + B_c u + w,   x = [p; f],   A_c = [[0, Jᵀ], [0, 0]],   B_c = [[I], [0]]     (7)
    w ~ N(0, blkdiag(Q_c,p, Q_c,f))                                                      (8)
    y = p_meas = M(q) q̇ = C_c x + v,   C_c = [I, 0],   v ~ N(0, R_c)                     (9)

A_c is nilpotent (A_c² = 0), so with J held over a step of length T the discretization (11) has
the closed form

    A_k = [[I, T·Jᵀ], [0, I]],   B_k = [[T·I], [0]]
    Q_k = [[T·Q_c,p + (T³/3)·Jᵀ Q_c,f J,  (T²/2)·Jᵀ Q_c,f],
           [(T²/2)·Q_c,f J,               T·Q_c,f      ]]
    R_k = R_c / T,   R_c = T₀·M Q_q̇ Mᵀ                                               (11b), (13)

(``discretize_closed_form``); ``discretize_expm`` is the paper's matrix-exponential / Van Loan
route (11a, 11c–e), kept for tests and benchmarks only. Q_c,p is diagonal with the speed-
dependent friction-error variances of eq. (16); Q_c,f is the tuning knob (eq. 6). For the
noise units (sample variances at T₀) see ``dynamics``.

Each step predicts with the previous sample's u and J (zero-order hold) and corrects with the
current p_meas; the output is f̂ = [0, I] x̂ (12) with the f-block of P as its covariance.

Baselines with the same interface: ``MomentumObserverEstimator`` (``gmo``: De Luca's
generalized momentum observer, f̂ = (Jᵀ)⁺ r) and ``WeightedMomentumObserverEstimator``
(``gmo_weighted``: the weighted pseudo-inverse of eq. 17).

Compiled kernels. ``_advance`` of the three estimators runs in C (``estimators/_momentum.c``,
module ``gatewayd.estimators._momentum``: one call per step instead of ≈ 40 small numpy calls)
when the extension is built; the numpy code (``_advance_numpy``, ``_wrench``) is the reference
it is tested against and the fallback where the C kernel declines a step (S or J W Jᵀ not
numerically positive definite / ill-conditioned). ``est.kernel`` says which runs ("c" or
"numpy"); ``GATEWAYD_PURE_PYTHON=1`` makes "numpy" every estimator's default
(``DEFAULT_KERNEL``).

Run ``python -m gatewayd.estimators.kalman`` for a micro-benchmark, ``bench/estimator_step.py``
for the SPEC §6 figures (step times on simulated arm7 data, closed form vs expm).
"""
from __future__ import annotations

import math
from abc import abstractmethod
from typing import Annotated, Any, ClassVar, Union

import numpy as np
import pinocchio as pin
import scipy.linalg
from pydantic import Field, PositiveFloat
from scipy.linalg.lapack import dposv as _dposv

from gatewayd.compiled import PURE_PYTHON

from .dynamics import MomentumEstimator, MomentumParams, MomentumTerms, per_ext, pinned, spd_solve  # noqa: F401 (re-export)
from .friction import NonNegPerJoint, PosPerJoint, per_joint

try:                                                   # the compiled kernels (estimators/_momentum.c)
    from . import _momentum
except ImportError:                                    # not built (no compiler): the numpy path only
    _momentum = None

# GATEWAYD_PURE_PYTHON=1 forces the numpy path (gatewayd.compiled.PURE_PYTHON). DEFAULT_KERNEL
# is the module-level switch: the kernel ("c" or "numpy") that estimators start with
# (``est.kernel`` changes one estimator).
DEFAULT_KERNEL = "numpy" if _momentum is None or PURE_PYTHON else "c"
_kalman_advance = _momentum.kalman_advance if _momentum is not None else None
_gmo_advance = _momentum.gmo_advance if _momentum is not None else None

# numpy ufuncs of the hot paths, bound once (module globals are cheaper to load than np.<name>)
_multiply, _add, _subtract, _copyto = np.multiply, np.add, np.subtract, np.copyto

PosPerExt = Union[PositiveFloat, Annotated[list[PositiveFloat], Field(min_length=3, max_length=6)]]


# ------------------------------------------------------------------------------------------------
# Discretization (11)
# ------------------------------------------------------------------------------------------------
def continuous_model(JT: np.ndarray, Qc_p: np.ndarray, Qc_f: np.ndarray, s: float = 1.0,
                     a: float = 0.0):
    """(A_c, B_c, Q_c) of eqs. (7)–(8) for Jᵀ (N×n); Q's as diagonals (1-D) or matrices.

    ``a`` > 0 replaces the wrench random walk (6) by the first-order Gauss–Markov model
    ḟ = −a·f + w_f (``gauss_markov_coefficients``)."""
    N, n = JT.shape
    D = N + n
    A_c = np.zeros((D, D))
    A_c[:N, N:] = s * JT                                                                   # (7)
    A_c[N:, N:] = -a * np.eye(n)
    B_c = np.zeros((D, N))
    B_c[:N, :] = np.eye(N)
    Q_c = np.zeros((D, D))                                                                 # (8)
    Q_c[:N, :N] = np.diag(Qc_p) if np.ndim(Qc_p) == 1 else Qc_p
    Q_c[N:, N:] = np.diag(Qc_f) if np.ndim(Qc_f) == 1 else Qc_f
    return A_c, B_c, Q_c


def discretize_expm(A_c: np.ndarray, B_c: np.ndarray, Q_c: np.ndarray, T: float):
    """(A_k, B_k, Q_k) by matrix exponentials, eqs. (11a), (11c)–(11e). Tests/benchmarks only."""
    D, m = B_c.shape
    F = np.zeros((D + m, D + m))
    F[:D, :D] = A_c
    F[:D, D:] = B_c
    E = scipy.linalg.expm(F * T)                                                          # (11a)
    A_k, B_k = E[:D, :D], E[:D, D:]
    H = np.zeros((2 * D, 2 * D))                                                          # (11c)
    H[:D, :D] = A_c
    H[:D, D:] = Q_c
    H[D:, D:] = -A_c.T
    EH = scipy.linalg.expm(H * T)                                                         # (11d)
    M11, M12 = EH[:D, :D], EH[:D, D:]
    Q_k = M12 @ M11.T                                                                     # (11e)
    return A_k, B_k, Q_k


GM_SERIES_X = 0.2          # below this aT the coefficients come from their Taylor series …
GM_TERMS = 16              # … of this many terms (truncation < 1e-17 relative at aT = 0.2)
# g₁/T = Σ_{k≥0} (−x)^k/(k+1)!, c₁/T = Σ (−2x)^k/(k+1)!, c₂/T² = Σ_{k≥1} (−1)^{k+1}(2^k − 1) x^{k−1}/(k+1)!,
# c₃/T³ = Σ_{k≥2} (−1)^k (2^k − 2) x^{k−2}/(k+1)!   (x = aT)
_GM_SERIES = tuple(
    tuple(f(k) for k in range(GM_TERMS))
    for f in (lambda k: (-1) ** k / math.factorial(k + 1),
              lambda k: (-2) ** k / math.factorial(k + 1),
              lambda k: (-1) ** k * (2 ** (k + 1) - 1) / math.factorial(k + 2),
              lambda k: (-1) ** k * (2 ** (k + 2) - 2) / math.factorial(k + 3)))


def _series(coeffs: tuple[float, ...], x: float) -> float:
    s = 0.0
    for c in reversed(coeffs):
        s = s * x + c
    return s


def gauss_markov_coefficients(a: float, T: float) -> tuple[float, float, float, float, float]:
    """(g₁, e, c₁, c₂, c₃) of the discretization over T of ḟ = −a·f + w_f coupled into ṗ by Jᵀ.

    With e^{A_c t} = [[I, s·φ(t)·Jᵀ], [0, ε(t)·I]], ε(t) = e^{−at}, φ(t) = (1 − e^{−at})/a:
    A_k = [[I, s·g₁·Jᵀ], [0, e·I]] with g₁ = φ(T), e = ε(T), and Q_k = ∫₀ᵀ e^{A_c t} Q_c e^{A_cᵀ t} dt
    has the blocks T·Q_c,p + c₃·Jᵀ Q_c,f J, s·c₂·Jᵀ Q_c,f, c₁·Q_c,f with c₁ = ∫ε², c₂ = ∫φε,
    c₃ = ∫φ². a = 0 gives the random walk's (T, 1, T, T²/2, T³/3). The closed forms of c₂ and
    c₃ cancel digits for small aT (c₃ loses ≈ log₁₀(3/(aT)²) of them), so below aT = 0.2 all
    four come from their Taylor series (``GM_TERMS`` terms); both branches are within 2e-14
    relative of the exact values for every aT (tests/unit/test_kalman.py, against 60-digit
    decimal arithmetic).
    """
    x = a * T
    if x < GM_SERIES_X:
        sg, sc1, sc2, sc3 = (_series(c, x) for c in _GM_SERIES)
        return T * sg, math.exp(-x), T * sc1, T * T * sc2, T * T * T * sc3
    g1 = -math.expm1(-x) / a
    c1 = -math.expm1(-2.0 * x) / (2.0 * a)
    c2 = (g1 - c1) / a
    c3 = (T - 2.0 * g1 + c1) / (a * a)
    return g1, math.exp(-x), c1, c2, c3


class ClosedFormDiscretization:
    """A_k and Q_k of eq. (11) in closed form, written into preallocated arrays.

    For diagonal Q_c,p (N,) and Q_c,f (n,). Both come out of two small matrix products whose
    operands are contiguous workspace arrays, so that a call is a handful of BLAS/ufunc calls
    (the cost of this code is the Python/numpy call overhead, ≈ 0.3–0.6 µs a call, not flops):

        L = [[I_N, Jᵀ, 0], [0, 0, I_n]]                                 (D × D', D' = N + 2n)
        Ω = blkdiag(T·Q_c,p, [[T³/3, s·T²/2], [s·T²/2, T]] ⊗ Q_c,f)      (D' × D')
        Γ = [[I_N, 0], [0, s·T·I_n], [0, I_n]]                           (D' × D)

        A_k = L Γ = [[I, s·T·Jᵀ], [0, I]],    Q_k = L Ω Lᵀ                           (11)

    (expanding L Ω Lᵀ gives exactly the blocks of the closed form in the module docstring).
    The products: [Ω; Γᵀ] Lᵀ = [Ω Lᵀ; A_kᵀ] (one product, stacked rows), then Q_k = L (Ω Lᵀ);
    ``A`` is the (Fortran-ordered) transpose of the A_kᵀ block. J enters only through L (one
    copy of Jᵀ), T only through three scalars: Ω without its T·Q_c,p diagonal is one
    vector–matrix product [T, T², T³]·[Ω₁; Ω₂; Ω₃] with Ω_i fixed by Q_c,f and s, and Γ needs
    one ``fill``.

    ``JT`` is the workspace view of Jᵀ inside L (kept as Lᵀ, so that every product has
    contiguous operands): a caller that writes Jᵀ there (the Kalman filter stores the previous
    sample's Jacobian in it) saves the copy.

    ``a`` > 0 (1/s): Gauss–Markov wrench ḟ = −a·f + w_f instead of the random walk (6); then
    [T, T², T³] become [c₁, 2c₂, 3c₃] and Γ's blocks s·g₁·I and e·I
    (``gauss_markov_coefficients``), and the cost is the same plus a few scalar exp calls.
    """

    def __init__(self, N: int, n: int, a: float = 0.0):
        D, Dp = N + n, N + 2 * n
        self.N, self.n, self.D = N, n, D
        if not (a >= 0.0 and math.isfinite(a)):
            raise ValueError("Gauss–Markov rate a must be finite and >= 0")
        self.a = float(a)
        self._T_gm, self._s_gm = math.nan, math.nan      # T, s that tp and Γ were filled for (a > 0)
        self._LT = LT = np.zeros((Dp, D))                # Lᵀ = [[I_N, 0], [J, 0], [0, I_n]]
        LT[:N, :N] = np.eye(N)
        LT[N + n:, N:] = np.eye(n)
        self.JT = LT[N:N + n, :N].T                      # Jᵀ lives here (a view of Lᵀ)
        self._WG = WG = np.zeros((Dp + D, Dp))           # [Ω; Γᵀ]
        W, GT = WG[:Dp], WG[Dp:]
        GT[:N, :N] = np.eye(N)
        GT[N:, N + n:] = np.eye(n)
        self._GT_sT = GT.reshape(-1)[N * (Dp + 1):N * (Dp + 1) + n * (Dp + 1):Dp + 1]
        self._GT_e = GT.reshape(-1)[N * (Dp + 1) + n:N * (Dp + 1) + n + n * (Dp + 1):Dp + 1]   # e·I
        self._W_diag_p = W.reshape(-1)[:N * (Dp + 1):Dp + 1]  # T·Q_c,p entries of Ω
        self._W_f = W[N:].reshape(-1)                    # rows of the Q_c,f entries (a view)
        self._W_stack = np.zeros((3, n * 2 * Dp))        # Ω[N:] = T·Ω₁ + T²·Ω₂ + T³·Ω₃
        self._tp = np.zeros(3)                           # [T, T², T³]
        self._T = np.zeros(())                           # T, as a ufunc operand
        self._Z = Z = np.zeros((Dp + 2 * D, D))          # [Ω Lᵀ; A_kᵀ; I]
        Z[Dp:] = np.vstack([np.eye(D), np.eye(D)])
        self._WLT = Z[:Dp]
        self.A = Z[Dp:Dp + D].T                          # A_k (a view)
        self.AI = Z[Dp:].T                               # [A_k | I] (a view), see ``Q``
        self._QV = QV = np.zeros((2 * D, D))             # [X; Q_k]
        self.Q = QV[D:]
        self.X = QV[:D]                                  # scratch right above Q_k: [A_k | I] [X; Q_k]
                                                         # = A_k X + Q_k is one product
        self._qf: np.ndarray | None = None               # the Q_c,f array the stack was built for
        self._qf_key: list | None = None                 # the values it was built with (and _s)
        self._qf_vals = np.zeros(n)
        self._s = 0.0
        # what __call__ touches, fetched with one attribute load (the arrays never move)
        self._hot = (self.JT, self._tp, self._tp.dot, self._W_stack, self._W_f, self._T,
                     self._W_diag_p, self._GT_sT.fill, WG.dot, LT, Z[:Dp + D], LT.T.dot,
                     self._WLT, self.A, self.Q)

    def _set_qf(self, Qc_f: np.ndarray, s: float) -> None:
        """Make Ω₁…Ω₃ those of Q_c,f and s (rebuilt only when the values change)."""
        qf = np.array(Qc_f, dtype=np.float64).reshape(self.n)
        key = qf.tolist()
        if key != self._qf_key or s != self._s:
            N, n = self.N, self.n
            Dp = N + 2 * n
            W1, W2, W3 = (w.reshape(2 * n, Dp) for w in self._W_stack)   # rows N: of Ω
            i, j = np.arange(n), np.arange(n, 2 * n)
            W1[j, j + N] = qf                            # T·Q_c,f
            W2[i, j + N] = W2[j, i + N] = s * 0.5 * qf   # s·T²/2·Q_c,f
            W3[i, i + N] = qf / 3.0                      # T³/3·Q_c,f
            qf.setflags(write=False)
            self._qf_vals, self._qf_key, self._s = qf, key, s
        # a read-only caller array cannot change behind our back: next time identity suffices
        read_only = isinstance(Qc_f, np.ndarray) and not Qc_f.flags.writeable
        self._qf = Qc_f if read_only else None

    @property
    def _JQJ(self) -> np.ndarray:
        """Jᵀ Q_c,f J for the Jᵀ in the workspace (inspection/tests; not used by the filter)."""
        JT = self.JT
        return (JT * self._qf_vals) @ JT.T

    def __call__(self, JT: np.ndarray, Qc_p: np.ndarray, Qc_f: np.ndarray, T: float,
                 s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        (JT_ws, tp, tp_dot, W_stack, W_f, Ta, W_diag_p, GT_sT_fill, WG_dot, LT, Z, L_dot, WLT, A,
         Q) = self._hot
        if JT is not JT_ws:
            _copyto(JT_ws, JT)
        if Qc_f is not self._qf or s != self._s:
            if (s != self._s or type(Qc_f) is not np.ndarray or not Qc_f.flags.writeable
                    or Qc_f.tolist() != self._qf_key):   # (a writeable array: compare values)
                self._set_qf(Qc_f, s)
        a = self.a
        if a == 0.0:                                     # random walk (6)
            T2 = T * T
            tp[0] = T
            tp[1] = T2
            tp[2] = T2 * T
            GT_sT_fill(s * T)                            # Γ
        elif T != self._T_gm or s != self._s_gm:        # Gauss–Markov wrench (T rarely changes)
            g1, e, c1, c2, c3 = gauss_markov_coefficients(a, T)
            tp[0] = c1
            tp[1] = 2.0 * c2
            tp[2] = 3.0 * c3
            GT_sT_fill(s * g1)
            self._GT_e.fill(e)
            self._T_gm, self._s_gm = T, s
        tp_dot(W_stack, W_f)                             # Ω without its Q_c,p block
        Ta[()] = T
        _multiply(Qc_p, Ta, W_diag_p)                    # … and with it
        WG_dot(LT, Z)                                    # [Ω Lᵀ; Γᵀ Lᵀ] = [Ω Lᵀ; A_kᵀ]
        L_dot(WLT, Q)                                    # Q_k = L Ω Lᵀ
        return A, Q


def discretize_closed_form(JT: np.ndarray, Qc_p: np.ndarray, Qc_f: np.ndarray, T: float,
                           s: float = 1.0, a: float = 0.0):
    """(A_k, B_k, Q_k) of eq. (11) in closed form (A_c² = 0 for the random walk; a > 0: the
    Gauss–Markov wrench, ``gauss_markov_coefficients``). Q's as diagonals or matrices."""
    N, n = JT.shape
    D = N + n
    A = np.eye(D)
    Q = np.zeros((D, D))
    if np.ndim(Qc_p) == 1 and np.ndim(Qc_f) == 1:
        disc = ClosedFormDiscretization(N, n, a)
        A, Q = disc(JT, np.asarray(Qc_p, float), np.asarray(Qc_f, float), T, s)
        A, Q = A.copy(), Q.copy()
    else:
        Qp = np.diag(Qc_p) if np.ndim(Qc_p) == 1 else np.asarray(Qc_p, float)
        Qf = np.diag(Qc_f) if np.ndim(Qc_f) == 1 else np.asarray(Qc_f, float)
        g1, e, c1, c2, c3 = gauss_markov_coefficients(a, T)
        A[:N, N:] = s * g1 * JT
        A[N:, N:] = e * np.eye(n)
        Q[:N, :N] = T * Qp + c3 * JT @ Qf @ JT.T
        Q[:N, N:] = s * c2 * JT @ Qf
        Q[N:, :N] = Q[:N, N:].T
        Q[N:, N:] = c1 * Qf
    B = np.zeros((D, N))
    B[:N, :] = T * np.eye(N)
    return A, B, Q


# ------------------------------------------------------------------------------------------------
# Compiled kernel or numpy reference
# ------------------------------------------------------------------------------------------------
class _KernelChoice:
    """``kernel``: which code runs ``_advance``, "c" (``_momentum``) or "numpy" (the reference).

    Setting "c" binds the estimator's arrays into the argument tuple of the C call once (the
    arrays never move, as for ``_hot``); "numpy" drops it. Initialised to ``DEFAULT_KERNEL``.
    """

    _c_args: tuple | None = None

    @abstractmethod
    def _kernel_args(self) -> tuple:
        """The arguments of the estimator's C kernel after T (the arrays it reads and writes)."""

    @property
    def kernel(self) -> str:
        return "numpy" if self._c_args is None else "c"

    @kernel.setter
    def kernel(self, value: str) -> None:
        if value == "numpy":
            self._c_args = None
        elif value == "c":
            if _momentum is None:
                raise RuntimeError("the compiled kernels (gatewayd.estimators._momentum) are not built")
            self._c_args = pinned(self._kernel_args())
        else:
            raise ValueError(f"kernel must be 'c' or 'numpy', got {value!r}")


# ------------------------------------------------------------------------------------------------
# Kalman filter
# ------------------------------------------------------------------------------------------------
class KalmanParams(MomentumParams):
    """Params of ``KalmanWrenchEstimator`` (shared fields: see ``dynamics.MomentumParams``)."""

    # Q_c,f (6): PSD of the wrench random walk, N²/s for forces, (N·m)²/s for torques; the one
    # tuning knob (larger: faster, noisier). Scalar, n_ext values, or 6 (first 3 used if point contact).
    Q_f: PosPerExt = [100.0, 100.0, 100.0, 1.0, 1.0, 1.0]
    # s; None: the wrench is a random walk, ḟ = w_f (eq. 6). A time constant τ_f: first-order
    # Gauss–Markov wrench ḟ = −f/τ_f + w_f (the "dynamic model of a non-constant wrench" the
    # paper allows in place of (6)): f̂ relaxes towards 0 with τ_f where the joints do not see
    # it, and its stationary covariance is Q_f·τ_f/2. See docs/estimators.md for the bias.
    wrench_time_constant_s: PositiveFloat | None = None
    # initial covariance of f: N², (N·m)²
    P0_f: PosPerExt = [100.0, 100.0, 100.0, 4.0, 4.0, 4.0]


class KalmanWrenchEstimator(_KernelChoice, MomentumEstimator):
    """Kalman filter on x = [p; f] (Wahrburg et al.); entry-point name ``kalman``.

    The step is written for the interpreter: at N = 7 every numpy/LAPACK call costs
    ≈ 0.3–0.6 µs whatever it computes, so the workspace is laid out for few calls on contiguous
    operands (views, 0-d operands and bound methods made once, in ``_hot``):

    * predict: A_k, Q_k from ``ClosedFormDiscretization`` (the previous Jᵀ is stored straight
      into its workspace: ``JT_prev``); x⁻ = [A_k | I]·[x̂; T·u; 0] and
      P⁻ = [A_k | I]·[P A_kᵀ; Q_k], one product each (x̂ and P A_kᵀ are kept right above T·u
      and Q_k in memory for that);
    * correct: S = P⁻_pp + R_k and [Kᵀ | S⁻¹ν] = S⁻¹[C P⁻ | ν] in one LAPACK ``dposv`` on
      Fortran-ordered views of preallocated arrays (in place, no copies, no checks); K is then
      a C-contiguous view of the solution, so K C P⁻ and K ν are plain products.

    With ``kernel == "c"`` the same step is one call of ``_momentum.kalman_advance``, which
    leaves A_k, Q_k (in ``discretize``), Q_c,p, R_k, ν, K and S⁻¹ν where this code does; where
    S is not numerically positive definite it declines and this code (LU fallback) runs.
    """

    params_model: ClassVar[type[Any] | None] = KalmanParams

    def __init__(self, name: str, model: pin.Model, params: KalmanParams,
                 cycle_period_s: float = 1e-3, input_index: np.ndarray | None = None,
                 terms: MomentumTerms | None = None):
        super().__init__(name, model, params, cycle_period_s, input_index, terms)
        N, n = self.N, self.n_ext
        D = N + n
        self.D = D
        self.Qc_f = per_ext(params.Q_f, n, "Q_f")
        self.P0_f = per_ext(params.P0_f, n, "P0_f")
        # workspace
        self._xw = np.zeros(2 * D)            # [x̂; T·u; 0]: x⁻ = [A_k | I] · this
        self.x = self._xw[:D]                 # x̂ = [p̂; f̂]
        self.P = np.zeros((D, D))
        tau_f = params.wrench_time_constant_s
        self.wrench_rate = 0.0 if tau_f is None else 1.0 / float(tau_f)     # a of ḟ = −a·f + w_f
        self.discretize = ClosedFormDiscretization(N, n, self.wrench_rate)   # holds A_k, Q_k
        self.JT_prev = self.discretize.JT     # the previous Jᵀ is kept in the discretization's workspace
        self.R = np.zeros((N, N))             # R_k
        self.S = np.zeros((N, N))             # innovation covariance (overwritten by its Cholesky factor)
        self._rhsT = np.zeros((D + 1, N))     # [C P⁻ | ν]ᵀ, then [Kᵀ | S⁻¹ν]ᵀ
        self.rhs = self._rhsT.T               # [C P⁻ | ν] (Fortran-ordered view, solved in place)
        self.nu = np.zeros(N)                 # innovation ν
        self.qc_p = np.zeros(N)               # diagonal of Q_c,p
        self._t1 = np.zeros((D, D))
        self._MQ = np.zeros((N, N))
        self._QqN = np.ascontiguousarray(np.broadcast_to(self.Q_qdot, (N, N)))   # M Q_q̇ = M ∘ this
        self._Qq_scalar = float(self.Q_qdot[0]) if np.all(self.Q_qdot == self.Q_qdot[0]) else None
        self._T0 = np.array(self.T0)          # 0-d arrays: cheaper ufunc operands than Python floats
        self._Ta = np.zeros(())               # T of the current step
        self._R_scale = np.zeros(())          # T₀/T
        self._half = np.array(0.5)
        self._xm = np.zeros(D)                # x⁻
        self._dx = np.zeros(D)
        self.nis = float("nan")               # νᵀ S⁻¹ ν of the last update
        # views (made once: slicing costs as much as a small numpy call)
        P, rhsT = self.P, self._rhsT
        self._P_pp, self._P_top, self._P_topT, self._PT = P[:N, :N], P[:N], P[:N].T, P.T
        self._P_f, self._f = P[N:, N:], self.x[N:]
        self._xm_p = self._xm[:N]
        self._Tu = self._xw[D:D + N]
        self._K, self._Sinv_nu, self._S_F = rhsT[:D], rhsT[D], self.S.T
        self._AT = self.discretize.A.T
        disc = self.discretize
        # everything _advance touches, fetched with one attribute load (the arrays never move)
        self._hot = (self.x, P, self._t1, self._xw, self._Tu, self._xm, self._xm_p, self._Ta,
                     self._dx, self.sigma2_p_prev, self.qc_p, self._T0, self.u_prev, self.JT_prev,
                     self.Qc_f, disc, disc.AI.dot, P.dot, self._AT, disc.X, disc._QV,
                     self.terms.p, self.R, self.S, self.nu, self.nu.dot, self._P_pp, self._P_top,
                     self._P_topT, self._PT, self._K, self._K.dot, self._Sinv_nu, self._S_F,
                     self.rhs, self._half)
        disc._set_qf(self.Qc_f, 1.0)          # (Ω of Q_c,f, also for _JQJ when the C kernel runs)
        self._reset_state()
        self.kernel = DEFAULT_KERNEL

    def _kernel_args(self) -> tuple:
        """The arguments of ``_momentum.kalman_advance`` after T (see its docstring)."""
        terms, disc = self.terms, self.discretize
        return (self.T0, self.wrench_rate, self.x, self.P, terms.p, self.u_prev, self.JT_prev,
                self.sigma2_p_prev, terms.M, self.Qc_f, self.Q_qdot, self.qc_p, disc.A, disc.Q,
                self.R, self.nu, self._K, self._Sinv_nu)

    def _reset_state(self) -> None:
        N = self.N
        self.x[:] = 0.0
        self.P[:] = 0.0
        self.P[N:, N:] = np.diag(self.P0_f)
        self.nis = float("nan")

    def _measurement_cov(self, T: float, out: np.ndarray) -> np.ndarray:
        """R_k = R_c/T with R_c = T₀·M Q_q̇ Mᵀ (13), (11b)."""
        M = self.terms.M
        scale = self._R_scale
        if self._Qq_scalar is None:
            MQ = self._MQ
            _multiply(M, self._QqN, MQ)                     # M Q_q̇ (Q_q̇ diagonal)
            MQ.dot(M, out)                                  # M Q_q̇ Mᵀ (M symmetric)
            scale[()] = self.T0 / T
        else:                                               # Q_q̇ = q·I: q·M Mᵀ, one call fewer
            M.dot(M, out)
            scale[()] = self._Qq_scalar * self.T0 / T
        out *= scale
        return out

    def _initialise(self) -> None:
        N = self.N
        self._reset_state()
        self.x[:N] = self.terms.p                          # p̂ from the measurement, f̂ = 0
        self.P[:N, :N] = self._measurement_cov(self.T0, self.R)

    def _reanchor(self, T: float) -> None:
        N = self.N
        self.x[:N] = self.terms.p
        self.P[:N, :] = 0.0
        self.P[N:, :N] = 0.0
        self.P[:N, :N] = self._measurement_cov(self.T0, self.R)
        _, e, c1, _, _ = gauss_markov_coefficients(self.wrench_rate, T)   # random walk: e = 1, c1 = T
        self.x[N:] *= e
        self.P[N:, N:] *= e * e
        self.P[N:, N:].flat[:: self.n_ext + 1] += c1 * self.Qc_f

    def _advance(self, T: float) -> dict[str, Any]:
        c_args = self._c_args
        if c_args is not None:
            nis = _kalman_advance(T, *c_args)       # (16), (11), (10a), (11b), (13), correct, in C
            if nis is not None:
                self.nis = nis
                return {"dt": T, "nis": nis}
            # S not numerically positive definite (x, P untouched): the numpy step, LU fallback
        return self._advance_numpy(T)

    def _advance_numpy(self, T: float) -> dict[str, Any]:
        """The reference step (and the fallback of the C kernel)."""
        (x, P, t1, xw, Tu, xm, xm_p, Ta, dx, sigma2_prev, qc_p, T0, u_prev, JT_prev, Qc_f,
         disc, AI_dot, P_dot, AT, PAT, XQ, p_meas, R, S, nu, nu_dot, P_pp, P_top, P_topT, PT, K,
         K_dot, Sinv_nu, S_F, rhs, half) = self._hot
        Tf = float(T)                          # (a numpy scalar T would make the scalar arithmetic slower)

        # -- predict over [t_{k-1}, t_k] with u, J, Q_c,p of sample k−1 (zero-order hold) ------------
        _multiply(sigma2_prev, T0, qc_p)                            # Q_c,p = T₀·diag(σ_i²)  (16)
        disc(JT_prev, qc_p, Qc_f, Tf)                               # A_k, Q_k closed form (11)
        Ta[()] = Tf
        _multiply(u_prev, Ta, Tu)                                   # B_k u = [T·u; 0]
        AI_dot(xw, xm)                                              # x⁻ = A_k x + B_k u    (10a)
        P_dot(AT, PAT)                                              # P Aᵀ_k, right above Q_k
        AI_dot(XQ, P)                                               # P⁻ = A_k (P Aᵀ_k) + Q_k

        # -- correct with y = p_meas = M(q_k) q̇_k -----------------------------------------------------
        self._measurement_cov(Tf, R)                                # R_k = R_c/T   (11b), (13)
        _copyto(S, P_pp)
        S += R                                                      # S = C P⁻ Cᵀ + R_k
        _subtract(p_meas, xm_p, nu)                                 # ν = y − C x⁻
        _copyto(K, P_topT)                                          # rhs = [C P⁻ | ν]
        _copyto(Sinv_nu, nu)
        # [S⁻¹ C P⁻ | S⁻¹ ν] = [Kᵀ | S⁻¹ν] in place (upper triangle of S, as spd_solve reads it);
        # K (D × N) is then a C-contiguous view of the solution
        if _dposv(S_F, rhs, 1, 1, 1)[2] != 0:
            self._solve_fallback(R)
        K_dot(nu, dx)
        _add(xm, dx, x)                                             # x̂ = x⁻ + K ν
        K_dot(P_top, t1)
        P -= t1                                                     # P = P⁻ − K C P⁻
        _copyto(t1, PT)                                             # (a transposed copy is cheaper
        _add(P, t1, t1)                                             #  than a transposed operand)
        _multiply(t1, half, P)                                      # symmetrize: (P + Pᵀ)/2
        self.nis = nis = float(nu_dot(Sinv_nu))                     # νᵀ S⁻¹ ν ~ χ²_N
        return {"dt": T, "nis": nis}

    def _solve_fallback(self, R: np.ndarray) -> None:
        """S not numerically positive definite: LU solve (``spd_solve``'s fallback)."""
        S = self.S
        np.add(self._P_pp, R, S)                                    # dposv overwrote S
        np.copyto(self._K, self._P_topT)
        np.copyto(self._Sinv_nu, self.nu)
        np.copyto(self.rhs, np.linalg.solve(S, self.rhs))

    def _estimate(self) -> tuple[np.ndarray, np.ndarray]:
        return self._f, self._P_f                                   # (12)


# ------------------------------------------------------------------------------------------------
# Generalized momentum observer baselines
# ------------------------------------------------------------------------------------------------
class MomentumObserverParams(MomentumParams):
    """Params of the momentum-observer baselines (shared fields: ``dynamics.MomentumParams``)."""

    K_O: PosPerJoint = 50.0                       # 1/s, observer gain per joint (bandwidth)
    # (N·m)², per joint: residual error variance; None derives it from Q_p / Q_qdot (see class doc)
    residual_var: NonNegPerJoint | None = None
    rcond: PositiveFloat = 1e-6                   # pseudo-inverse cut-off (relative singular value)


def weighted_pinv_T(JT: np.ndarray, w: np.ndarray | None = None, rcond: float = 1e-6) -> np.ndarray:
    """Π with Π Jᵀ = I minimising the w-weighted residual: (J W Jᵀ)⁻¹ J W, W = diag(w) (17).

    w = None gives the Moore–Penrose inverse (Jᵀ)⁺ = (J Jᵀ)⁻¹ J. Solved through Cholesky of
    J W Jᵀ; when that is singular or worse conditioned than rcond⁻² it falls back to
    ``np.linalg.pinv`` of W^½ Jᵀ (truncated SVD).
    """
    JW = JT.T if w is None else (JT * w[:, None]).T            # J W  (n×N)
    G = JW @ JT                                                 # J W Jᵀ
    c, X, info = _dposv(G, JW)
    if info == 0:
        d = [abs(v) for v in c.diagonal().tolist()]            # (plain floats: cheaper for n ≤ 6)
        threshold = rcond * max(d)
        if all(v > threshold for v in d):                      # min > rcond·max; cond(G) ≈ (max/min)²
            return X
    if w is None:
        return np.linalg.pinv(JT, rcond=rcond)
    sw = np.sqrt(w)
    return np.linalg.pinv(JT * sw[:, None], rcond=rcond) * sw[None, :]


class MomentumObserverEstimator(_KernelChoice, MomentumEstimator):
    """De Luca's generalized momentum observer with f̂ = (Jᵀ)⁺ r; entry-point name ``gmo``.

    Residual (discrete, zero-order hold like the Kalman prediction):

        p̂_k = p̂_{k−1} + T·(u_{k−1} + r_{k−1}),   r_k = K_O (p_k − p̂_k)
        (r = K_O (p − ∫(u + r) dt − p₀), so ṙ = K_O (Jᵀf − r): r is Jᵀf low-passed at K_O)

    Covariance. With white friction error w (per-sample variance σ_i², eq. 16) and momentum
    measurement noise v (covariance M Q_q̇ Mᵀ), the residual error e = r − Jᵀf obeys
    e_k = a e_{k−1} + b w_{k−1} + K (v_k − v_{k−1}), a = 1 − K_O T₀, b = K_O T₀, whose stationary
    covariance is, element-wise (∘) with F_ij = b_i b_j / (1 − a_i a_j),

        Σ_r = diag(σ²) ∘ F + (K M Q_q̇ Mᵀ K) ∘ (1 + F).

    ``residual_var`` replaces it by diag(residual_var). The wrench covariance is Π Σ_r Πᵀ for
    the pseudo-inverse Π in use, so P_C follows from it exactly as for the Kalman filter.

    With ``kernel == "c"`` a step is one call of ``_momentum.gmo_advance`` (residual, Σ_r, Π by
    Cholesky with ``weighted_pinv_T``'s rcond test, f̂, P_f); where J W Jᵀ fails that test it
    declines the wrench and ``_wrench`` (pinv fallback) runs.
    """

    params_model: ClassVar[type[Any] | None] = MomentumObserverParams
    weighted: ClassVar[bool] = False

    def __init__(self, name: str, model: pin.Model, params: MomentumObserverParams,
                 cycle_period_s: float = 1e-3, input_index: np.ndarray | None = None,
                 terms: MomentumTerms | None = None):
        super().__init__(name, model, params, cycle_period_s, input_index, terms)
        N, n = self.N, self.n_ext
        self.K_O = per_joint(params.K_O, N, "K_O")
        self.rcond = float(params.rcond)
        b = self.K_O * self.T0
        if np.any(b >= 1.0):
            raise ValueError(f"K_O·T must be < 1 for the discrete observer (K_O ≤ {1 / self.T0:g} 1/s)")
        a = 1.0 - b
        F = np.outer(b, b) / (1.0 - np.outer(a, a))
        self._F_diag = np.diag(F).copy()                        # for diag(σ²) ∘ F
        self._KKF = np.outer(self.K_O, self.K_O) * (1.0 + F)    # K_i K_j (1 + F_ij)
        self._residual_var = (None if params.residual_var is None
                              else np.diag(per_joint(params.residual_var, N, "residual_var")))
        # workspace
        self.p_hat = np.zeros(N)
        self.r = np.zeros(N)                     # residual ≈ τ_ext = Jᵀ f
        self.f = np.zeros(n)
        self.P_f = np.zeros((n, n))
        self.Sigma_r = np.zeros((N, N))
        self._Sigma_r_diag = self.Sigma_r.reshape(-1)[:: N + 1]
        self._MQ = np.zeros((N, N))
        self._QqN = np.ascontiguousarray(np.broadcast_to(self.Q_qdot, (N, N)))   # M Q_q̇ = M ∘ this
        self._sF = np.zeros(N)
        self._dp = np.zeros(N)
        self._w = np.zeros(N)
        self._reset_state()
        self.kernel = DEFAULT_KERNEL

    def _kernel_args(self) -> tuple:
        """The arguments of ``_momentum.gmo_advance`` after T (see its docstring)."""
        terms, given = self.terms, self._residual_var is not None
        return (self.p_hat, terms.p, self.u_prev, self.K_O, self.r, self.f, self.P_f,
                self._residual_var if given else self.Sigma_r, terms.JT, terms.M, self.Q_qdot,
                self._KKF, self._F_diag, self.sigma2_p, self.rcond, self.weighted, given)

    def _reset_state(self) -> None:
        self.p_hat[:] = 0.0
        self.r[:] = 0.0
        self.f[:] = 0.0
        self.P_f[:] = np.eye(self.n_ext) * 1e6   # no estimate yet

    def _initialise(self) -> None:
        np.copyto(self.p_hat, self.terms.p)      # p₀
        self.r[:] = 0.0
        self._wrench()

    def _reanchor(self, T: float) -> None:
        np.multiply(self.r, 1.0 / self.K_O, out=self._dp)
        np.subtract(self.terms.p, self._dp, out=self.p_hat)   # keep r = K_O (p − p̂)
        self._wrench()

    def _advance(self, T: float) -> dict[str, Any]:
        c_args = self._c_args
        if c_args is None:
            return self._advance_numpy(T)
        if not _gmo_advance(T, *c_args):             # residual, Σ_r, Π (17), f̂, P_f, in C
            self._wrench()                           # J W Jᵀ singular/ill-conditioned: pinv fallback
        return {"dt": T}

    def _advance_numpy(self, T: float) -> dict[str, Any]:
        """The reference step."""
        dp = self._dp
        np.add(self.u_prev, self.r, out=dp)
        dp *= T
        self.p_hat += dp                          # ∫(u + r) dt
        np.subtract(self.terms.p, self.p_hat, out=self.r)
        self.r *= self.K_O                        # r = K_O (p − ∫(u + r) dt − p₀)
        self._wrench()
        return {"dt": T}

    def _residual_cov(self) -> np.ndarray:
        if self._residual_var is not None:
            return self._residual_var
        M = self.terms.M
        np.multiply(M, self._QqN, self._MQ)
        self._MQ.dot(M, self.Sigma_r)             # M Q_q̇ Mᵀ
        self.Sigma_r *= self._KKF                 # (K M Q_q̇ Mᵀ K) ∘ (1 + F)
        np.multiply(self.sigma2_p, self._F_diag, self._sF)
        self._Sigma_r_diag += self._sF            # + diag(σ²) ∘ F
        return self.Sigma_r

    def _wrench(self) -> None:
        JT = self.terms.JT
        if self.weighted:
            np.divide(1.0, self.sigma2_p, out=self._w)           # W = Q_c,p⁻¹ (16)
            Pi = weighted_pinv_T(JT, self._w, self.rcond)         # (J W Jᵀ)⁻¹ J W   (17)
        else:
            Pi = weighted_pinv_T(JT, None, self.rcond)            # (Jᵀ)⁺
        np.dot(Pi, self.r, out=self.f)                            # f̂ = Π r
        np.dot(Pi @ self._residual_cov(), Pi.T, out=self.P_f)     # Π Σ_r Πᵀ

    def _estimate(self) -> tuple[np.ndarray, np.ndarray]:
        return self.f, self.P_f


class WeightedMomentumObserverEstimator(MomentumObserverEstimator):
    """Momentum observer with the weighted pseudo-inverse of eq. (17), W = Q_c,p⁻¹ from eq. (16);
    entry-point name ``gmo_weighted``."""

    weighted: ClassVar[bool] = True


ESTIMATORS = {
    "kalman": KalmanWrenchEstimator,
    "gmo": MomentumObserverEstimator,
    "gmo_weighted": WeightedMomentumObserverEstimator,
}


# ------------------------------------------------------------------------------------------------
# Micro-benchmark
# ------------------------------------------------------------------------------------------------
def _benchmark(n_steps: int = 20000, batch: int = 500) -> None:  # pragma: no cover - manual tool
    """Step times per estimator and closed-form vs expm discretization, in one run.

    Times are per-step means over batches of ``batch`` steps; the median and the best batch
    are printed (the best batch is the figure least disturbed by other load on the machine).
    The two discretizations alternate batch by batch so that their ratio sees the same load.
    """
    import time
    from pathlib import Path
    from types import SimpleNamespace

    from .model import build_serial_arm, load_model

    urdf = Path(__file__).resolve().parent.parent / "config" / "robots" / "arm7.urdf"
    model, label = None, "programmatic 7-DOF arm (model.build_serial_arm)"
    if urdf.is_file():
        try:
            model, label = load_model(str(urdf)), str(urdf)
        except Exception:
            model = None
    if model is None:
        model = build_serial_arm(7)
    frame = "tcp" if model.existFrame("tcp") else model.frames[-1].name
    N = model.nv
    rng = np.random.default_rng(0)
    T = 1e-3
    t_grid = np.arange(n_steps) * T
    qs = 0.4 * np.sin(2 * np.pi * 0.3 * t_grid[:, None] + np.arange(N)) + 0.3
    dqs = np.gradient(qs, T, axis=0)
    taus = rng.normal(0.0, 1.0, (n_steps, N))
    friction = {"c_C": 0.5, "c_S": 0.2, "v_S": 0.05, "c_V": 0.3}
    clock = time.perf_counter
    print(f"model: {label}, N = {N}, frame {frame!r}")

    def run(est) -> np.ndarray:
        j = SimpleNamespace(q=qs[0], dq=dqs[0], tau=taus[0])
        inputs = {"joints": j}
        step = est.step
        means = []
        for b0 in range(0, n_steps - batch + 1, batch):
            t0 = clock()
            for k in range(b0, b0 + batch):
                j.q, j.dq, j.tau = qs[k], dqs[k], taus[k]
                step(t_grid[k], inputs, True)
            means.append((clock() - t0) / batch)
        return np.array(means[1:]) * 1e6          # first batch: warm-up

    cases = [("KalmanWrenchEstimator", KalmanWrenchEstimator, {}),
             ("KalmanWrenchEstimator (n_ext = 3)", KalmanWrenchEstimator, {"point_contact": True}),
             ("MomentumObserverEstimator (gmo)", MomentumObserverEstimator, {}),
             ("WeightedMomentumObserverEstimator", WeightedMomentumObserverEstimator, {})]
    for name, cls, kw in cases:
        params = cls.params_model(tcp_frame=frame, friction=friction, **kw)
        us = run(cls("bench", model, params, T))
        print(f"{name:36s} step: median {np.median(us):6.1f} µs, best {us.min():6.1f} µs")

    JT = rng.normal(size=(N, 6))
    qcp = rng.uniform(1e-4, 1e-2, N)
    r = time_discretization(JT, qcp, np.array([100.0, 100, 100, 1, 1, 1]), T)
    print(f"discretization: closed form median {r['closed_med']:5.1f} µs (best {r['closed_best']:5.1f}), "
          f"expm/Van Loan median {r['expm_med']:5.1f} µs (best {r['expm_best']:5.1f}); "
          f"ratio of medians {r['ratio_med']:4.1f}x, of bests {r['ratio_best']:4.1f}x; "
          f"max difference {r['max_diff']:.1e}")


def time_discretization(JT: np.ndarray, qcp: np.ndarray, qcf: np.ndarray, T: float,
                        reps: int = 20) -> dict[str, float]:
    """Closed-form discretization (in place, exactly as the filter calls it: the previous Jᵀ in
    its workspace, a read-only Q_c,f) vs expm + Van Loan (11a, 11c–e) on the same (Jᵀ, Q, T),
    in alternating batches so both see the same load; µs and their ratios, and the largest
    difference of the results. Used by ``python -m gatewayd.estimators.kalman`` and bench/."""
    from time import perf_counter as clock
    N, n = JT.shape
    disc = ClosedFormDiscretization(N, n)
    np.copyto(disc.JT, JT)
    qcf = np.array(qcf, dtype=np.float64)
    qcf.setflags(write=False)
    A_c, B_c, Q_c = continuous_model(JT, qcp, qcf)
    closed, van_loan = [], []
    for _ in range(reps):
        t0 = clock()
        for _ in range(200):
            disc(disc.JT, qcp, qcf, T)
        closed.append((clock() - t0) / 200)
        t0 = clock()
        for _ in range(20):
            A_c[:N, N:] = JT
            Q_c[:N, :N].flat[:: N + 1] = qcp
            discretize_expm(A_c, B_c, Q_c, T)
        van_loan.append((clock() - t0) / 20)
    c, v = np.array(closed) * 1e6, np.array(van_loan) * 1e6
    A1, B1, Q1 = discretize_closed_form(JT, qcp, qcf, T)
    A2, B2, Q2 = discretize_expm(A_c, B_c, Q_c, T)
    err = max(np.abs(A1 - A2).max(), np.abs(B1 - B2).max(), np.abs(Q1 - Q2).max() / np.abs(Q2).max())
    return {"closed_med": float(np.median(c)), "closed_best": float(c.min()),
            "expm_med": float(np.median(v)), "expm_best": float(v.min()),
            "ratio_med": float(np.median(v) / np.median(c)), "ratio_best": float(v.min() / c.min()),
            "max_diff": float(err)}


if __name__ == "__main__":  # pragma: no cover
    _benchmark()
