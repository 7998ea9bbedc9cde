r"""fbg_tendon: ground truth of the 210 mm tendon-driven continuum manipulator with 3 × 8 FBGs.

**Rod.** A Kirchhoff rod (Cosserat rod without shear and extension in the kinematics), base
clamped at the origin with its axis along +z, loaded by a tip force F (ON the robot, base axes)
and by four tendons. Tendon i runs through guides at constant offset p_i = ρ_i [cos β_i, sin β_i, 0]
(local) and is tied to the tip: for the backbone this is the follower moment
m_ac = Σ T_i (e3 × p_i) (constant in the local frame) and an axial compression ΣT_i (which only
strains the fibres axially); tendon friction and O(ρκ) path terms are neglected
(:mod:`gatewayd.estimators.fbg_force` makes the same approximation). With the moment
m_F(s) = (r(L) − r(s)) × F of the tip force (what the distal part exerts on the proximal part):

    r' = R e3,   R' = R û,   m_F' = −r' × F,   u = K(s)⁻¹ (Rᵀ m_F + m_ac),   K = diag(EI, EI, GJ)

with m_F(L) = 0 at the free tip. **Shooting**: the unknown base moment m_F(0) (3) is found by
``scipy.optimize.least_squares`` (Levenberg–Marquardt) on the tip condition m_F(L) = 0, each
residual an integration by ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-11). Torsion is
included (GJ = EI/(1 + ν), ν = 1/3: GJ = 0.75 EI): a tip force with a moment about the tangent
(out of the bending plane of a tendon-bent rod) twists the rod; the Cosserat estimator models it
(``twist_iterations``), the rigid-link model does not. No gravity (the paper neglects the rod's
weight).

**Sensors.** Fibre f at site k sits at r_fk [cos α_f, sin α_f, 0] (Table I radii, α = 0°, 120°,
240°); its strain is ε = |e3 + u × p| − 1 + (F·t − ΣT)/EA (exact fibre stretch for the rod's
curvature + axial strain), its Bragg wavelength λ = λ0 (1 + (1 − p_e) ε + K_T ΔT_k) + N(0, σ_λ²)
with σ_λ = 1 pm and a temperature drift ΔT_k(t) common to the three gratings of site k (a slow
sine plus a gradient along the rod). Tendon tensions T_i → motor torques after the gear
τ_i = T_i r_p + noise (the CiA 402 emulator turns them into currents), motor angles
q_i = (tendon pulled in) / r_p from the bending path length and tendon stretch.

**Experiment (scenario "default", the paper's Sec. V-C).** Trials with the tip tethered and pulled
along α_ft = 0°, 90°, 180° in the base x-y plane (10 per direction, interleaved), with the rod
straight or bent towards +x by tendon 1 (three actuation levels, 0 / 2.5 / 5 N above a 1 N
pretension: tip angle up to 6°), force ramps (cosine ramp up 1 s, hold 0.5 s, down 1 s) or steps
(1.5 s), peak 0.06–0.16 N, separated by free stretches in which the tendons move to the next
level. The cycle of 30 trials (≈ 111 s) repeats. Scenario "free": tendons only, no tip force:
40 tension sets drawn like "random"'s (cosine transitions, 1 s hold each) — the data of the
self-calibration (:func:`gatewayd.estimators.fbg_calibration.calibrate_free`).

**Scenario "random"** (held-out load cases over the drives' range): ``n_random`` trials, each a
step load (``step_hold_s``) with its own tendon tensions — every tendon U(pretension_range_N),
plus U(0, T_max − pretension max) on none, one or two neighbouring tendons (equally likely;
T_max = ``tension_range_N[1]``, i.e. up to ≈ 8 N above the pretension) — and its own tip force:
magnitude log-uniform in ``force_log_range_N`` (20–400 mN), azimuth uniform, in the base x-y
plane; with ``axial_share`` > 0 that share of the loads gets an elevation U(−60°, 60°) out of
the plane (an axial component along the base z axis). One rod solve per trial (amplitude nodes
0 and 1: step loads only).

**Never solving the rod in step().** With the tendons fixed during a trial, the solution is a
smooth function of the force amplitude along the trial's direction: each (actuation level,
direction) family is solved at 5 amplitudes (Chebyshev–Lobatto nodes on [0, F_max]) at
construction and :meth:`step` interpolates (barycentric polynomial; interpolation error ≪ 1 pm,
see the tests). Without tip force the solution is closed-form (u = K⁻¹ m_ac) whatever the tensions,
so free stretches and scenario "free" need no solves. The 9 × 4 solves take ~1–3 s; they are
cached on disk (``$GATEWAYD_CACHE_DIR`` or ``~/.cache/gatewayd/fbg_tendon``, keyed by a hash of
every input), so later start-ups load them in milliseconds.

Contract (emulators, benchmarks): ``wavelengths_nm`` (24, grating order f1_s1 … f3_s8, a new
array every step), ``grating_names``, ``nominal_nm``, ``q_meas``, ``dq_meas``, ``tau_joint_meas``
(4 tendon motors, ``joint_names`` tendon1 … tendon4), ``truth_wrench()`` → (F (3,), None) at the
tip in base axes, on the robot; ``true_shape()`` → (s, points); ``t``, ``dt``, ``step()``. Ground
truth besides: ``f_true``, ``tension``, ``temperature_K`` (per site), ``loaded``,
``direction_deg`` (NaN in free stretches), ``trial`` (index in the cycle, −1 free), ``tip_true``.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from gatewayd.estimators.fbg_force import EI_DEFAULT, TendonParams, tendon_moment_matrix
from gatewayd.estimators.fbg_shape import (K_T, LENGTH_M, P_E, TABLE_I_RADII_UM, default_grating_names,
                                           default_nominal_nm, default_sites)

__all__ = ["RodParams", "RodSolution", "solve_rod", "FbgTendonSimParams", "FbgTendonPlant",
           "make_plant", "SCENARIOS", "JOINT_NAMES", "F_MAX_N", "draw_tensions", "draw_radii_error_um"]

SCENARIOS = ("default", "free", "random")
JOINT_NAMES = tuple(f"tendon{i + 1}" for i in range(4))
F_MAX_N = 0.14                   # largest tip force of the default scenario (amplitude grid top)
SOLVER_VERSION = 2               # bump when the solver or the cached quantities change


# ------------------------------------------------------------------------------------------------
# Rod and shooting solver
# ------------------------------------------------------------------------------------------------
@dataclass
class RodParams:
    length_m: float = LENGTH_M
    EI: float = EI_DEFAULT                    # N·m², bending stiffness
    nu: float = 1.0 / 3.0                     # GJ = EI / (1 + ν) = 0.75 EI
    EA: float = 2.0e4                         # N, axial stiffness (fibre axial strain only)
    EI_profile: tuple[float, ...] | None = None   # relative EI at the sensor sites (linear in s)
    sites_m: tuple[float, ...] | None = None  # for EI_profile (default sites)

    @property
    def GJ(self) -> float:
        return self.EI / (1.0 + self.nu)

    def EI_at(self, s):
        if self.EI_profile is None:
            return np.full_like(np.asarray(s, float), self.EI)
        xs = np.array(self.sites_m or default_sites(self.length_m), float)
        return self.EI * np.interp(s, xs, np.array(self.EI_profile, float))


@dataclass
class RodSolution:
    s: np.ndarray            # (n,) arc lengths
    r: np.ndarray            # (n, 3)
    R: np.ndarray            # (n, 3, 3)
    u: np.ndarray            # (n, 3) local curvature (κx, κy, torsion)
    U: np.ndarray            # (n, 2) ∫₀ˢ (κx, κy) ds
    F: np.ndarray            # tip force
    m_ac: np.ndarray         # (2,) local actuation moment
    m0: np.ndarray           # base moment of F (shooting unknown)
    nfev: int

    @property
    def tip(self) -> np.ndarray:
        return self.r[-1]


def _rhs_factory(F: np.ndarray, m_ac: np.ndarray, rod: RodParams):
    Fx, Fy, Fz = (float(v) for v in F)
    ax, ay = (float(v) for v in m_ac)
    GJi = 1.0 / rod.GJ
    uniform = rod.EI_profile is None
    EIi0 = 1.0 / rod.EI

    def rhs(s, y):
        (_, _, _, R00, R01, R02, R10, R11, R12, R20, R21, R22, mx, my, mz, _, _) = y.tolist()
        EIi = EIi0 if uniform else 1.0 / float(rod.EI_at(s))
        # local moment Rᵀ m + m_ac → u
        lx = R00 * mx + R10 * my + R20 * mz
        ly = R01 * mx + R11 * my + R21 * mz
        lz = R02 * mx + R12 * my + R22 * mz
        ux = (lx + ax) * EIi
        uy = (ly + ay) * EIi
        uz = lz * GJi
        # R' = R û, û = [[0, −uz, uy], [uz, 0, −ux], [−uy, ux, 0]]
        return np.array((
            R02, R12, R22,
            R01 * uz - R02 * uy, R02 * ux - R00 * uz, R00 * uy - R01 * ux,
            R11 * uz - R12 * uy, R12 * ux - R10 * uz, R10 * uy - R11 * ux,
            R21 * uz - R22 * uy, R22 * ux - R20 * uz, R20 * uy - R21 * ux,
            -(R12 * Fz - R22 * Fy), -(R22 * Fx - R02 * Fz), -(R02 * Fy - R12 * Fx),   # −t × F
            ux, uy))

    return rhs


def _arc_guess(m_ac: np.ndarray, rod: RodParams) -> np.ndarray:
    """Tip of the tendon-only arc (u = m_ac/EI), the initial guess's lever arm."""
    L = rod.length_m
    k = np.asarray(m_ac, float) / rod.EI
    kk = float(np.hypot(*k))
    if kk * L < 1e-9:
        return np.array([0.0, 0.0, L])
    n = np.array([k[0], k[1], 0.0]) / kk                 # rotation axis
    th = kk * L
    side = np.cross(n, [0.0, 0.0, 1.0])
    return np.array([0.0, 0.0, math.sin(th) / kk]) + side * (1.0 - math.cos(th)) / kk


def solve_rod(F: Sequence[float], m_ac: Sequence[float], rod: RodParams | None = None,
              s_eval: Sequence[float] | None = None, rtol: float = 1e-11,
              m0_guess: np.ndarray | None = None) -> RodSolution:
    """Static Kirchhoff rod under tip force F and local actuation moment m_ac, by shooting on the
    base moment (module docstring). ``s_eval``: arc lengths to report (default 43 points)."""
    from scipy.integrate import solve_ivp
    from scipy.optimize import least_squares

    rod = rod or RodParams()
    L = rod.length_m
    F = np.asarray(F, float).reshape(3)
    m_ac = np.asarray(m_ac, float).reshape(2)
    rhs = _rhs_factory(F, m_ac, rod)
    y0 = np.zeros(17)
    y0[3:12] = np.eye(3).ravel()
    scale = 1.0 / rod.EI
    nfev = [0]

    def shoot(m0, t_eval=None):
        y0[12:15] = m0
        nfev[0] += 1
        return solve_ivp(rhs, (0.0, L), y0, method="DOP853", rtol=rtol, atol=1e-14,
                         t_eval=t_eval)

    def res(m0):
        return shoot(m0).y[12:15, -1] * scale

    fn = float(np.linalg.norm(F))
    if fn == 0.0:
        m0 = np.zeros(3)
    else:
        x0 = np.cross(_arc_guess(m_ac, rod), F) if m0_guess is None else np.asarray(m0_guess, float)
        sol = least_squares(res, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15,
                            x_scale=max(fn * L, 1e-12))
        m0 = sol.x
    s = np.linspace(0.0, L, 43) if s_eval is None else np.asarray(s_eval, float)
    out = shoot(m0, t_eval=s)
    y = out.y.T
    R = y[:, 3:12].reshape(-1, 3, 3)
    m = y[:, 12:15]
    loc = np.einsum("nba,nb->na", R, m)
    EI = rod.EI_at(s)
    u = np.stack([(loc[:, 0] + m_ac[0]) / EI, (loc[:, 1] + m_ac[1]) / EI, loc[:, 2] / rod.GJ], 1)
    return RodSolution(s=s, r=y[:, 0:3].copy(), R=R.copy(), u=u, U=y[:, 15:17].copy(), F=F.copy(),
                       m_ac=m_ac.copy(), m0=np.asarray(m0, float).copy(), nfev=nfev[0])


# ------------------------------------------------------------------------------------------------
# Plant
# ------------------------------------------------------------------------------------------------
@dataclass
class FbgTendonSimParams:
    seed: int = 0
    scenario: str = "default"
    dt: float = 1e-3
    rod: RodParams = field(default_factory=RodParams)
    # sensors
    radii_um: tuple = tuple(map(tuple, TABLE_I_RADII_UM.tolist()))   # true fibre radii (Table I)
    radii_error_um: tuple | None = None       # 3×8 added to radii_um (calibration-error studies)
    fibre_angles_deg: tuple = (0.0, 120.0, 240.0)
    sites_m: tuple | None = None              # default (k − ½) L / 8
    nominal_nm: tuple | None = None           # λ0 (default 1520 + 5 k nm per fibre)
    p_e: float = P_E
    k_T: float = K_T
    wavelength_noise_pm: float = 1.0
    temp_drift_K: float = 1.0                 # amplitude of the common slow drift
    temp_period_s: float = 37.0
    temp_gradient_K: float = 0.3              # base-to-tip difference (amplitude, slower)
    # tendons and motors
    tendon_offset_mm: float = 4.0
    tendon_angles_deg: tuple = (0.0, 90.0, 180.0, 270.0)
    pulley_radius_m: float = 0.005
    pretension_N: float = 1.0
    tendon_stiffness_N_per_m: float = 5000.0
    tau_noise_Nm: float = 5e-5                # motor torque noise after the gear (0.01 N tension)
    # experiment
    actuation_levels_N: tuple = (0.0, 2.0, 4.0)   # extra tension on tendon 1 (bends towards +x)
    # scenarios "random" / "free": tensions over the drives' range (config tendons.tension_range_N)
    tension_range_N: tuple = (0.5, 9.5)       # [T_min, T_max] per tendon
    pretension_range_N: tuple = (0.5, 1.5)    # every tendon; the extra goes up to T_max − 1.5 N
    n_random: int = 40                        # trials of scenario "random"
    force_log_range_N: tuple = (0.02, 0.4)    # log-uniform tip-force magnitude ("random")
    axial_share: float = 0.0                  # share of "random" loads with an axial component
    directions_deg: tuple = (0.0, 90.0, 180.0)    # α_ft in the base x-y plane
    repetitions: int = 10
    force_range_N: tuple = (0.05, 0.14)
    step_fraction: float = 1.0 / 3.0          # share of step profiles (else ramps)
    ramp_s: float = 1.0
    hold_s: float = 0.5
    step_hold_s: float = 1.5
    free_move_s: float = 0.5
    free_hold_s: float = 0.35
    n_amp: int = 5                            # amplitude nodes per family
    cache: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.rod, dict):
            self.rod = RodParams(**self.rod)
        if self.scenario not in SCENARIOS:
            raise ValueError(f"fbg_tendon has no scenario {self.scenario!r} ({', '.join(SCENARIOS)})")
        lo, hi = self.tension_range_N
        plo, phi = self.pretension_range_N
        if not (0.0 <= lo <= plo <= phi <= hi):
            raise ValueError("tension_range_N / pretension_range_N: T_min <= pretension range <= T_max")


@dataclass
class _Segment:
    t0: float
    dur: float
    kind: str                 # "free" or "load"
    T_from: np.ndarray
    T_to: np.ndarray
    family: int = -1
    f_max: float = 0.0
    profile: str = ""         # "ramp" | "step"
    direction_deg: float = math.nan
    trial: int = -1


def _smooth(x: float) -> float:
    """C¹ cosine ramp 0 → 1 on [0, 1]."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return 0.5 - 0.5 * math.cos(math.pi * x)


def draw_tensions(rng: np.random.Generator, tension_range_N=(0.5, 9.5),
                  pretension_range_N=(0.5, 1.5)) -> np.ndarray:
    """Four tendon tensions over the drives' range: every tendon U(pretension range), plus
    U(0, T_max − pretension max) on none, one or two neighbouring tendons (equally likely)."""
    T = rng.uniform(pretension_range_N[0], pretension_range_N[1], 4)
    k = int(rng.integers(0, 3))
    i = int(rng.integers(0, 4))
    extra = float(tension_range_N[1]) - float(pretension_range_N[1])
    for j in range(k):
        T[(i + j) % 4] += rng.uniform(0.0, extra)
    return T


def draw_radii_error_um(seed: int, std_um=None) -> tuple:
    """True-minus-Table-I fibre radii (3 × 8, µm) drawn from N(0, Table I σ) (calibration-error
    studies: ``radii_error_um``); ``seed`` picks the draw."""
    from gatewayd.estimators.fbg_shape import TABLE_I_STD_UM
    sd = TABLE_I_STD_UM if std_um is None else np.asarray(std_um, float)
    return tuple(map(tuple, (np.random.default_rng(seed).normal(0.0, 1.0, sd.shape) * sd).tolist()))


def _lobatto(n: int) -> np.ndarray:
    return 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / (n - 1))


def _bary_weights(n: int) -> np.ndarray:
    w = (-1.0) ** np.arange(n)
    w[0] *= 0.5
    w[-1] *= 0.5
    return w


class FbgTendonPlant:
    """The fbg_tendon ground truth; see the module docstring for the contract."""

    joint_names = JOINT_NAMES

    def __init__(self, params: FbgTendonSimParams | None = None):
        p = self.params = params or FbgTendonSimParams()
        self.rng = np.random.default_rng(p.seed)
        rod = p.rod
        self.L = rod.length_m
        self.dt = float(p.dt)
        self.t = 0.0
        # sensor geometry (the truth)
        self.s_sites = np.array(p.sites_m or default_sites(self.L), float)
        ns = len(self.s_sites)
        self.grating_names = default_grating_names(3, ns)
        self.nominal_nm = np.array(p.nominal_nm or default_nominal_nm(3, ns), float)
        radii = np.array(p.radii_um, float)
        if p.radii_error_um is not None:
            radii = radii + np.array(p.radii_error_um, float)
        self.radii = radii * 1e-6
        alpha = np.deg2rad(np.array(p.fibre_angles_deg, float))
        self._fib = np.stack([np.cos(alpha), np.sin(alpha)], 1)            # (3, 2)
        # tendons
        self.tendons = TendonParams(offset_mm=p.tendon_offset_mm, angles_deg=list(p.tendon_angles_deg),
                                    pulley_radius_m=p.pulley_radius_m)
        self.M_T = tendon_moment_matrix(self.tendons)                      # m_ac = M_T T
        rho = p.tendon_offset_mm * 1e-3
        beta = np.deg2rad(np.array(p.tendon_angles_deg, float))
        self._tp = rho * np.stack([np.cos(beta), np.sin(beta)], 1)         # tendon offsets (4, 2)
        self.EI_sites = rod.EI_at(self.s_sites)
        self.s_shape = np.linspace(0.0, self.L, 43)
        self._s_eval = np.union1d(self.s_shape, self.s_sites)
        self._i_sites = np.searchsorted(self._s_eval, self.s_sites)
        self._i_shape = np.searchsorted(self._s_eval, self.s_shape)
        # fine grid for closed-form free shapes: ∫ 1/EI
        self._s_fine = np.linspace(0.0, self.L, 841)
        inv = 1.0 / rod.EI_at(self._s_fine)
        self._g_fine = np.concatenate(([0.0], np.cumsum(0.5 * (inv[1:] + inv[:-1]) * np.diff(self._s_fine))))
        # scenario
        self.segments, fams = self._build_scenario()
        self.families = [(T, d) for T, d, _, _ in fams]                  # (tensions, azimuth °)
        self._fam_dir = [np.asarray(v, float) for _, _, v, _ in fams]     # unit load directions
        self._fam_fmax = [fm for _, _, _, fm in fams]                      # amplitude 1 ↔ this force
        self.cycle_s = self.segments[-1].t0 + self.segments[-1].dur
        n_amp = 2 if p.scenario == "random" else p.n_amp                  # step loads only: 0, 1
        self._amp_nodes = _lobatto(n_amp)
        self._bw = _bary_weights(n_amp)
        self._fmax = self._fmax_family()
        self.cache_hit = False
        self._Y = self._precompute()
        ne = 3 * len(self.s_sites)
        self._Y_eps = [np.ascontiguousarray(y[:, :ne + 2]) for y in self._Y]      # strains, U
        self._Y_pts = [np.ascontiguousarray(y[:, ne + 2:]) for y in self._Y]      # shape points
        # free (F = 0) strains are linear in m_ac: ε = G_free m_ac − ΣT/EA, eq. (1') with u = m_ac/EI
        G = np.zeros((3, len(self.s_sites), 2))
        for f in range(3):
            G[f, :, 0] = self.radii[f] * self._fib[f, 1] / self.EI_sites
            G[f, :, 1] = -self.radii[f] * self._fib[f, 0] / self.EI_sites
        self._G_free = G.reshape(-1, 2)
        self._lam_scale = self.nominal_nm * (1.0 - p.p_e)
        self._lam_kT = self.nominal_nm * p.k_T
        self._site_of_grating = np.tile(np.arange(len(self.s_sites)), 3)
        self._s_rel = self.s_sites / self.L - 0.5
        self._interp_state: tuple[int, float] | None = None
        # state
        n_t = 4
        self.tension = np.array(self.segments[0].T_from, float)
        self.f_true = np.zeros(3)
        self.loaded = False
        self.direction_deg = math.nan
        self.trial = -1
        self.q_meas = np.zeros(n_t)
        self.dq_meas = np.zeros(n_t)
        self.tau_joint_meas = np.zeros(n_t)
        self.temperature_K = np.zeros(ns)
        self.eps_true = np.zeros(3 * ns)
        self.wavelengths_nm = self.nominal_nm.copy()
        self._seg_i = 0
        self._U = np.zeros(2)
        self._temp_phase = self.rng.uniform(0, 2 * np.pi, 2)
        self._q_prev: np.ndarray | None = None
        self._update(0.0)

    # -- scenario ------------------------------------------------------------------------------
    def _build_scenario(self):
        p = self.params
        rng = np.random.default_rng(p.seed + 7919)
        pre = p.pretension_N
        segs: list[_Segment] = []
        fams: list[tuple] = []                          # (tensions, azimuth °, unit direction, F max)
        t = 0.0

        def tens(level):
            T = np.full(4, pre)
            T[0] += level
            return T

        T_cur = tens(0.0)
        if p.scenario == "random":
            fmax_all = float(p.force_log_range_N[1])
            for trial in range(p.n_random):
                T_new = draw_tensions(rng, p.tension_range_N, p.pretension_range_N)
                f = math.exp(rng.uniform(math.log(p.force_log_range_N[0]), math.log(fmax_all)))
                az = rng.uniform(0.0, 2 * math.pi)
                el = rng.uniform(-math.pi / 3, math.pi / 3) if rng.uniform() < p.axial_share else 0.0
                dirv = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
                fams.append((T_new, math.degrees(az), dirv, f))
                segs.append(_Segment(t, p.free_move_s, "free", T_cur, T_new))
                t += p.free_move_s
                segs.append(_Segment(t, p.free_hold_s, "free", T_new, T_new))
                t += p.free_hold_s
                segs.append(_Segment(t, p.step_hold_s, "load", T_new, T_new, trial, f, "step",
                                     math.degrees(az), trial))
                t += p.step_hold_s
                T_cur = T_new
            segs.append(_Segment(t, p.free_move_s, "free", T_cur, segs[0].T_from))
            return segs, fams
        if p.scenario == "free":
            for _ in range(40):
                T_new = draw_tensions(rng, p.tension_range_N, p.pretension_range_N)
                segs.append(_Segment(t, 1.0, "free", T_cur, T_new))
                t += 1.0
                segs.append(_Segment(t, 1.0, "free", T_new, T_new))
                t += 1.0
                T_cur = T_new
            segs.append(_Segment(t, 1.0, "free", T_cur, segs[0].T_from))
            return segs, fams
        fam_index: dict[tuple[int, int], int] = {}
        trial = 0
        nlev = len(p.actuation_levels_N)
        for rep in range(p.repetitions):
            dirs = list(p.directions_deg)
            rng.shuffle(dirs)
            for d in dirs:
                li = (rep + int(round(d / 90.0))) % nlev
                T_new = tens(p.actuation_levels_N[li])
                key = (li, p.directions_deg.index(d))
                if key not in fam_index:
                    fam_index[key] = len(fams)
                    fams.append((T_new, float(d), (math.cos(math.radians(d)), math.sin(math.radians(d)), 0.0),
                                 self._fmax_family()))
                segs.append(_Segment(t, p.free_move_s, "free", T_cur, T_new))
                t += p.free_move_s
                segs.append(_Segment(t, p.free_hold_s, "free", T_new, T_new))
                t += p.free_hold_s
                prof = "step" if rng.uniform() < p.step_fraction else "ramp"
                dur = p.step_hold_s if prof == "step" else 2 * p.ramp_s + p.hold_s
                fmax = float(rng.uniform(*p.force_range_N))
                segs.append(_Segment(t, dur, "load", T_new, T_new, fam_index[key], fmax, prof,
                                     float(d), trial))
                t += dur
                segs.append(_Segment(t, p.free_hold_s, "free", T_new, T_new))
                t += p.free_hold_s
                T_cur = T_new
                trial += 1
        segs.append(_Segment(t, p.free_move_s, "free", T_cur, segs[0].T_from))
        return segs, fams

    def _fmax_family(self) -> float:
        return max(F_MAX_N, float(self.params.force_range_N[1]))

    # -- precompute (rod solves) ---------------------------------------------------------------
    def _case_vector(self, sol: RodSolution, T: np.ndarray) -> np.ndarray:
        """Per-case quantities interpolated in step(): 24 strains, U(L) (2), tip, shape points."""
        u = sol.u[self._i_sites]                                           # (8, 3)
        R = sol.R[self._i_sites]
        t = R[:, :, 2]
        eps_ax = (t @ sol.F - float(np.sum(T))) / self.params.rod.EA      # axial strain
        eps = np.empty((3, len(self.s_sites)))
        for f in range(3):
            px = self.radii[f] * self._fib[f, 0]
            py = self.radii[f] * self._fib[f, 1]
            # |e3 + u × p| − 1, p = (px, py, 0): u × p = (−uz py, uz px, ux py − uy px)
            ax = -u[:, 2] * py
            ay = u[:, 2] * px
            az = 1.0 + u[:, 0] * py - u[:, 1] * px
            eps[f] = np.sqrt(ax * ax + ay * ay + az * az) - 1.0 + eps_ax
        pts = sol.r[self._i_shape]
        return np.concatenate([eps.ravel(), sol.U[-1], pts.ravel()])

    def _cache_key(self) -> str:
        p = self.params
        d = {"v": SOLVER_VERSION, "rod": asdict(p.rod), "radii": self.radii.tolist(),
             "fib": self._fib.tolist(), "sites": self.s_sites.tolist(), "MT": self.M_T.tolist(),
             "fams": [(T.tolist(), dd, list(v), fm) for (T, dd), v, fm
                      in zip(self.families, self._fam_dir, self._fam_fmax)],
             "nodes": self._amp_nodes.tolist(), "shape": self.s_shape.tolist()}
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:20]

    def _cache_path(self) -> Path:
        base = os.environ.get("GATEWAYD_CACHE_DIR")
        root = Path(base) if base else Path.home() / ".cache" / "gatewayd"
        return root / "fbg_tendon" / f"cases-{self._cache_key()}.npz"

    def _precompute(self) -> list[np.ndarray]:
        if not self.families:
            return []
        p = self.params
        path = self._cache_path() if p.cache else None
        if path is not None and path.exists():
            try:
                with np.load(path) as z:
                    Y = [z[f"f{i}"] for i in range(len(self.families))]
                self.cache_hit = True
                return Y
            except Exception:
                pass
        out = []
        for (T, d), dirv, fmax in zip(self.families, self._fam_dir, self._fam_fmax):
            m_ac = self.M_T @ T
            rows = []
            prev = None                                   # continuation: m0 ≈ ∝ amplitude
            for a in self._amp_nodes:
                guess = None if prev is None else prev[1] * (a / prev[0])
                sol = solve_rod(dirv * (a * fmax), m_ac, p.rod, self._s_eval, m0_guess=guess)
                if a > 0:
                    prev = (a, sol.m0)
                rows.append(self._case_vector(sol, T))
            out.append(np.array(rows))
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
                with os.fdopen(fd, "wb") as fh:
                    np.savez(fh, **{f"f{i}": y for i, y in enumerate(out)})
                os.replace(tmp, path)
            except OSError:
                pass
        return out

    # -- evaluation ---------------------------------------------------------------------------
    def _weights(self, a: float) -> np.ndarray:
        """Barycentric interpolation weights of the amplitude nodes at a."""
        diff = a - self._amp_nodes
        hit = np.flatnonzero(np.abs(diff) < 1e-14)
        if hit.size:
            w = np.zeros(len(diff))
            w[hit[0]] = 1.0
            return w
        w = self._bw / diff
        return w / w.sum()

    def _interp(self, fam: int, a: float) -> np.ndarray:
        """All per-case quantities of family ``fam`` at amplitude a (tests)."""
        return self._weights(a) @ self._Y[fam]

    def _free_vector(self, T: np.ndarray):
        """Closed form without tip force: u = K⁻¹ m_ac (local, constant direction)."""
        m_ac = self.M_T @ T
        eps = self._G_free @ m_ac
        eps -= float(T.sum()) / self.params.rod.EA
        return eps, m_ac * self._g_fine[-1], m_ac

    def _free_shape(self, m_ac: np.ndarray) -> np.ndarray:
        mag = float(np.hypot(*m_ac))
        s = self.s_shape
        if mag == 0.0:
            return np.stack([np.zeros_like(s), np.zeros_like(s), s], 1)
        n = np.array([m_ac[0], m_ac[1], 0.0]) / mag
        th = mag * self._g_fine                                            # θ(s) = |m_ac| ∫ 1/EI
        sf = self._s_fine
        c, sn = np.cos(th), np.sin(th)
        ic = np.concatenate(([0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * np.diff(sf))))
        is_ = np.concatenate(([0.0], np.cumsum(0.5 * (sn[1:] + sn[:-1]) * np.diff(sf))))
        if self.params.rod.EI_profile is None:            # exact arc
            k = mag / self.params.rod.EI
            ic = np.sin(k * sf) / k
            is_ = (1.0 - np.cos(k * sf)) / k
        side = np.cross(n, [0.0, 0.0, 1.0])
        zc = np.interp(s, sf, ic)
        sc = np.interp(s, sf, is_)
        return np.outer(zc, [0.0, 0.0, 1.0]) + np.outer(sc, side)

    def _segment(self, t: float) -> tuple[_Segment, float]:
        tc = t % self.cycle_s
        segs = self.segments
        i = self._seg_i
        if not (segs[i].t0 <= tc < segs[i].t0 + segs[i].dur):
            i = int(np.searchsorted([s.t0 for s in segs], tc, side="right")) - 1
            i = min(max(i, 0), len(segs) - 1)
            self._seg_i = i
        seg = segs[i]
        return seg, tc - seg.t0

    def _amplitude(self, seg: _Segment, x: float) -> float:
        p = self.params
        if seg.profile == "step":
            return 1.0
        if x < p.ramp_s:
            return _smooth(x / p.ramp_s)
        if x < p.ramp_s + p.hold_s:
            return 1.0
        return 1.0 - _smooth((x - p.ramp_s - p.hold_s) / p.ramp_s)

    def _update(self, t: float) -> None:
        p = self.params
        seg, x = self._segment(t)
        if seg.kind == "load":
            T = seg.T_to
            fm = self._fam_fmax[seg.family]
            a = self._amplitude(seg, x) * seg.f_max / fm
            w = self._weights(a)
            y = w @ self._Y_eps[seg.family]
            ne = len(y) - 2
            eps = y[:ne]
            self._U = y[ne:]
            self._interp_state = (seg.family, w)
            f = a * fm
            self.f_true = f * self._fam_dir[seg.family]
            self.loaded = f > 0.0
            self.direction_deg = seg.direction_deg
            self.trial = seg.trial
            self._m_ac_free = None
        else:
            T = seg.T_from + _smooth(x / seg.dur) * (seg.T_to - seg.T_from)
            eps, self._U, m_ac = self._free_vector(T)
            self._interp_state = None
            self._m_ac_free = m_ac
            self.f_true = np.zeros(3)
            self.loaded = False
            self.direction_deg = math.nan
            self.trial = -1
        self.tension = np.array(T, float)
        self.eps_true = eps
        # temperature drift, common to the three gratings of a site
        w1 = 2 * math.pi / p.temp_period_s
        base = p.temp_drift_K * math.sin(w1 * t + self._temp_phase[0])
        grad = p.temp_gradient_K * math.sin(0.37 * w1 * t + self._temp_phase[1])
        self.temperature_K = base + grad * self._s_rel
        # λ = λ0 (1 + (1 − p_e) ε + K_T ΔT) + noise
        lam = self._lam_scale * eps
        lam += self._lam_kT * self.temperature_K[self._site_of_grating]
        lam += self.nominal_nm
        if p.wavelength_noise_pm > 0:
            lam += self.rng.normal(0.0, p.wavelength_noise_pm * 1e-3, lam.shape)
        self.wavelengths_nm = lam                                          # new array: atomic swap
        # motors: pulled-in tendon length / r_p; torque after the gear τ = T r_p (+ noise)
        U = self._U
        dl = self._tp[:, 1] * U[0] - self._tp[:, 0] * U[1]                 # path length change
        q = (-dl + (self.tension - p.pretension_N) / p.tendon_stiffness_N_per_m) / p.pulley_radius_m
        if self._q_prev is not None:
            self.dq_meas[:] = (q - self._q_prev) / self.dt
        self._q_prev = q
        self.q_meas[:] = q
        np.multiply(self.tension, p.pulley_radius_m, out=self.tau_joint_meas)
        if p.tau_noise_Nm > 0:
            self.tau_joint_meas += self.rng.normal(0.0, p.tau_noise_Nm, 4)

    # -- contract ------------------------------------------------------------------------------
    def step(self) -> None:
        self.t += self.dt
        self._update(self.t)

    def truth_wrench(self) -> tuple[np.ndarray, None]:
        """(F on the robot at the tip, base axes; None: no torque)."""
        return self.f_true.copy(), None

    def true_shape(self) -> tuple[np.ndarray, np.ndarray]:
        """(s (43,), points (43 × 3)) of the true centre line (base frame)."""
        if self._interp_state is None:
            return self.s_shape, self._free_shape(self._m_ac_free)
        fam, w = self._interp_state
        return self.s_shape, (w @ self._Y_pts[fam]).reshape(-1, 3)

    @property
    def tip_true(self) -> np.ndarray:
        """True tip position r(L) (base frame)."""
        return self.true_shape()[1][-1]

    def family_solution(self, fam: int, amplitude: float, s_eval=None) -> RodSolution:
        """Direct rod solve of a family's case (tests: check the interpolation)."""
        T, d = self.families[fam]
        return solve_rod(self._fam_dir[fam] * amplitude * self._fam_fmax[fam], self.M_T @ T, self.params.rod,
                         self._s_eval if s_eval is None else s_eval)


def make_plant(sim: Any) -> FbgTendonPlant:
    """Factory for ``PLANTS["fbg_tendon"]``: sim.seed, sim.scenario, sim.params
    (FbgTendonSimParams fields; ``rod`` as a mapping); dt from sim.params["dt"], else
    1/sim.rate_hz, else 1 ms."""
    kw = dict(getattr(sim, "params", None) or {})
    if "dt" not in kw and getattr(sim, "rate_hz", None):
        kw["dt"] = 1.0 / float(sim.rate_hz)
    unknown = set(kw) - set(FbgTendonSimParams.__dataclass_fields__) - {"seed", "scenario"}
    if unknown:
        raise ValueError(f"fbg_tendon sim params: unknown keys {sorted(unknown)}")
    for k, v in list(kw.items()):
        if isinstance(v, list):
            kw[k] = tuple(tuple(x) if isinstance(x, list) else x for x in v)
    if isinstance(kw.get("rod"), dict):
        kw["rod"] = RodParams(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in kw["rod"].items()})
    kw["seed"] = int(getattr(sim, "seed", 0))
    kw["scenario"] = str(getattr(sim, "scenario", "default"))
    return FbgTendonPlant(FbgTendonSimParams(**kw))
