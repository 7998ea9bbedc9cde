r"""soft_arm: quasi-static ground truth of the bionic soft arm (Pilch et al.), for the pressure
and joint-angle sensor emulators, the demo and the quasi-static estimator's tests and benchmark.

The arm is ``config/robots/soft_arm.urdf`` (q ∈ R⁷: rotary drives q1..q3, bellows segments
q4..q7). The plant moves it slowly (min-jerk moves between random poses, within the joint limits)
and holds still in between. TCP contacts happen like in the paper's experiments:

* ``pull``: a nylon thread pulls the TCP along a fixed direction u (base axes, drawn uniformly
  on the sphere: well and badly observable directions alike), force ramped 0 → F_max (3–8 N)
  → 0 with cosine ramps, during a hold or during a slow move;
* ``push``: the tool presses along its axis z^T onto a surface below, so the surface pushes
  back along −z^T (the paper's eq. 18: "negative for push"), during a hold at a pose whose tool
  axis points down within ``push_cone_deg`` (30°) of −z^W (the paper's Figs. 5–6 setting);
* free stretches: moves and holds without contact.

Quasi-static balance (the paper's eq. 1 without q̇, q̈; the force F acts ON the robot at the TCP
origin, base axes, τ_ext = J_LWAᵀ F):

    τ_act = N(q) − J_LWA(q)ᵀ F_true + τ_dev,      τ_dev = −τ_fric − (model deviation)

so the estimator's τ̂_ext = N(q) − τ_act = Jᵀ F_true − τ_dev and F̂ − F_true = −Γ_r⁺ τ_dev.

Deviations "follow the model" (``deviation: model``, the default): per joint, independent,

    τ_dev,i = s_i · clip(z_i, −3, 3),   s = (δ_fric(p) + δ_model,⋆) / 3,   z_i ~ N(0, 1)

with ⋆ = dyn while the arm moves and stat while it rests, decided as the estimator does by
default (|q̇_i| > 0.02 rad/s on any joint, held 0.1 s; here on the true q̇). That is the
estimator's N(0, Σ_⋆) of eq. (8), clipped at the 3σ bound, so |τ_dev,i| ≤ δ_fric,i + δ_model,i:
the deviations are drawn within the δ bounds. The share δ_fric/(δ_fric + δ_model) of τ_dev is
reported as friction (``tau_fric_dev``), the rest as model deviation (``tau_model_dev``). In time:
at rest z is constant (a static friction state; a new one is drawn each time the arm comes to
rest), while moving z is an Ornstein–Uhlenbeck process (correlation time ``deviation_tau_s``,
stationary N(0, 1)). ``deviation: zero`` switches the deviations off; ``deviation: uniform``
draws z uniform in [−3, 3] (worst-case within the bounds, std √3: NOT the model, for stress tests).

Pressures: the required τ_act is inverted through the actuation map (``soft_arm_actuation``,
the same map the estimator uses): p = p_level + A⁺(τ_act − b − A p_level), the antagonistic
split around a co-contraction level p_level (drawn per joint in [200, 300] kPa for each pose,
blended during moves), kept within [100, 400] kPa (absolute) by moving the level; saturations are
counted in ``n_saturated``. The estimator recovers τ_act from the measured pressures.

Measurements (all optional, defaults small): q_meas = q + N(0, 1e-4 rad), dq_meas = q̇ +
N(0, 1e-3 rad/s), pressures + N(0, 50 Pa) quantized to 10 Pa (the DBC's resolution).

Attributes (the emulator contract): ``pressures`` (Pa, order ``chamber_names`` =
``pressure_names``: rot1_a rot1_b … rot3_b seg1_a seg1_b seg1_c … seg4_c), ``q_meas``,
``dq_meas`` (rad, rad/s, order ``joint_names`` = the paper's q1..q7: rot1 rot2 rot3 seg1 seg2 seg3
seg4), ``t``, ``dt``, ``step()``, ``truth_wrench()`` → (F_true (3,), None). Ground truth besides:
``q``, ``dq``, ``f_true``, ``tau_act``, ``tau_dev``, ``moving``, ``segment`` and ``contact``
(the current :class:`ContactEvent` or None), ``contact_id`` (index of the contact event, −1 none).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import pinocchio as pin

from gatewayd.estimators.model import load_model
from gatewayd.estimators.quasi_static import DELTA_MODEL_DYN, DELTA_MODEL_STAT
from gatewayd.estimators.soft_arm_actuation import PAPER_JOINTS, Actuation, ActuationParams

__all__ = ["ContactEvent", "Segment", "SoftArmSimParams", "SoftArmPlant", "HybridPush", "HybridPushParams",
           "run", "SCENARIOS"]

TCP_FRAME = "tcp"


@dataclass
class ContactEvent:
    """A TCP force: kind 'pull' (thread along ``direction``) or 'push' (along −z^T)."""

    kind: Literal["pull", "push"]
    f_max: float                 # N
    t_on: float                  # s after the segment start
    ramp: float                  # s, each of the up and down ramps
    plateau: float               # s
    direction: np.ndarray | None = None   # unit, base axes, ON the robot (push: set at onset)
    index: int = -1

    def magnitude(self, tau: float) -> float:
        """|F| at time ``tau`` after the segment start (cosine ramps)."""
        x = tau - self.t_on
        if x <= 0.0:
            return 0.0
        r, h = self.ramp, self.plateau
        if x < r:
            return self.f_max * 0.5 * (1.0 - math.cos(math.pi * x / r))
        if x < r + h:
            return self.f_max
        if x < 2 * r + h:
            return self.f_max * 0.5 * (1.0 + math.cos(math.pi * (x - r - h) / r))
        return 0.0

    @property
    def duration(self) -> float:
        return self.t_on + 2 * self.ramp + self.plateau


@dataclass
class Segment:
    """A hold (q0 = q1) or a min-jerk move q0 → q1 over ``T``, with optional contact."""

    kind: Literal["hold", "move"]
    T: float
    q0: np.ndarray               # model order
    q1: np.ndarray
    level0: np.ndarray           # co-contraction level per chamber, Pa
    level1: np.ndarray
    contact: ContactEvent | None = None


@dataclass
class SoftArmSimParams:
    seed: int = 0
    dt: float = 1e-3
    scenario: str = "default"            # default | free | contacts (see SCENARIOS)
    urdf: str = "package:robots/soft_arm.urdf"
    actuation: dict | ActuationParams | None = None    # default: the estimator's default map
    delta_model_stat: list[float] = field(default_factory=lambda: list(DELTA_MODEL_STAT))   # (5)
    delta_model_dyn: list[float] = field(default_factory=lambda: list(DELTA_MODEL_DYN))     # (6)
    bound_sigmas: float = 3.0
    deviation: Literal["model", "zero", "uniform"] = "model"
    deviation_tau_s: float = 1.0         # s, correlation time of the deviations while moving
    motion_threshold: float = 0.02       # rad/s (the estimator's default)
    motion_hold_s: float = 0.1           # s (the estimator's default)
    p_min: float = 100e3                 # Pa, absolute
    p_max: float = 400e3
    p_level: tuple[float, float] = (200e3, 300e3)     # co-contraction level range, Pa
    q_noise_std: float = 1e-4            # rad
    dq_noise_std: float = 1e-3           # rad/s
    p_noise_std: float = 50.0            # Pa
    p_quantum: float = 10.0              # Pa (0 = none)
    v_max: float = 0.12                  # rad/s, peak joint speed of a move
    rot_range: tuple[float, float, float] = (1.2, 1.0, 1.0)   # |q1..q3| ≤ (rad)
    bend_range: tuple[float, float] = (0.15, 0.85)             # q4..q7 in (rad)
    hold_s: tuple[float, float] = (8.0, 12.0)
    force_n: tuple[float, float] = (3.0, 8.0)        # F_max range, N
    ramp_s: tuple[float, float] = (1.0, 2.0)
    plateau_s: tuple[float, float] = (2.0, 4.0)
    push_cone_deg: float = 30.0          # pushes: tool axis within this angle of straight down
    p_contact_hold: float | None = None   # None: from the scenario
    p_contact_move: float | None = None
    p_push: float | None = None


#: scenario → (P(contact in a hold), P(pull during a move), P(push | hold contact))
SCENARIOS: dict[str, tuple[float, float, float]] = {
    "default": (0.65, 0.25, 0.5),   # mix of contacts and free stretches
    "free": (0.0, 0.0, 0.5),        # no contact at all
    "contacts": (1.0, 0.5, 0.5),    # a contact in every hold, pulls in half of the moves
}


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


class SoftArmPlant:
    """Quasi-static bionic soft arm with scripted TCP contacts (see the module docstring)."""

    def __init__(self, params: SoftArmSimParams | None = None, model: pin.Model | None = None):
        p = params or SoftArmSimParams()
        self.params = p
        if p.scenario not in SCENARIOS:
            raise ValueError(f"soft_arm has no scenario {p.scenario!r} ({', '.join(SCENARIOS)})")
        pc_hold, pc_move, p_push = SCENARIOS[p.scenario]
        self._pc_hold = pc_hold if p.p_contact_hold is None else p.p_contact_hold
        self._pc_move = pc_move if p.p_contact_move is None else p.p_contact_move
        self._p_push = p_push if p.p_push is None else p.p_push
        self.dt = float(p.dt)
        if not self.dt > 0:
            raise ValueError("dt must be > 0")
        self.model = load_model(p.urdf) if model is None else model
        self.data = self.model.createData()
        m = self.model
        self.tcp_frame_id = m.getFrameId(TCP_FRAME)
        model_joints = [m.names[i] for i in range(1, m.njoints)]
        # model index k ← paper index paper_of_model[k]; paper index i ← model index model_of_paper[i]
        self.model_of_paper = np.array([m.joints[m.getJointId(n)].idx_v for n in PAPER_JOINTS])
        self.paper_of_model = np.argsort(self.model_of_paper)
        self.joint_names = list(PAPER_JOINTS)
        self.model_joint_names = model_joints
        act = p.actuation
        if isinstance(act, dict):
            act = ActuationParams.model_validate(act)
        self.actuation = Actuation(act, row_index=self.paper_of_model)   # rows in model order
        self.chamber_names = list(self.actuation.chambers)
        self.pressure_names = self.chamber_names     # the name the DBC / serial emulators look up
        n = self.actuation.n
        idx = self.paper_of_model
        k = float(p.bound_sigmas)
        self._dm_k = np.stack([np.asarray(p.delta_model_stat, float)[idx],
                               np.asarray(p.delta_model_dyn, float)[idx]]) / k
        self._k = k
        self._lo = np.array(m.lowerPositionLimit)
        self._hi = np.array(m.upperPositionLimit)

        ss = np.random.SeedSequence([0x50F7, int(p.seed)])
        scen_ss, dev_ss, noise_ss = ss.spawn(3)
        self._rng_scen = np.random.default_rng(scen_ss)
        self._rng_dev = np.random.default_rng(dev_ss)
        self._rng_noise = np.random.default_rng(noise_ss)
        self._noise_block = np.zeros((1024, 14 + len(self.actuation.chambers)))
        self._noise_i = self._noise_block.shape[0]

        # state (model order internally)
        self.t = 0.0
        self.k = 0
        self.q = np.zeros(7)
        self.dq = np.zeros(7)
        self.f_true = np.zeros(3)
        self.tau_act = np.zeros(7)
        self.tau_dev = np.zeros(7)
        self.tau_fric_dev = np.zeros(7)
        self.tau_model_dev = np.zeros(7)
        self.delta_fric = np.zeros(7)
        self.p_true = np.zeros(n)
        self.level = np.zeros(n)
        self.pressures = np.zeros(n)
        self.q_meas = np.zeros(7)       # paper order
        self.dq_meas = np.zeros(7)
        self.moving = False
        self._moving_until = -math.inf
        self.n_saturated = 0
        self.n_contacts = 0
        self._z = np.zeros(7)
        self._u = np.zeros(7)           # OU state (z = clip(u) in "model" mode)
        self._rho = math.exp(-self.dt / p.deviation_tau_s) if p.deviation_tau_s > 0 else 0.0
        self.contact: ContactEvent | None = None
        self.contact_id = -1
        self._next_hold: str | None = None

        q_start = self._random_pose()
        lvl = self._random_level()
        self.segment = Segment("hold", 2.0, q_start, q_start, lvl, lvl, None)   # settle first
        self._seg_t0 = 0.0
        self.q[:] = q_start
        self.level[:] = lvl
        self._draw_static()
        self._evaluate()
        self._measure()

    # -- scenario ----------------------------------------------------------------------------------
    def _random_pose(self) -> np.ndarray:
        r = self._rng_scen
        p = self.params
        qp = np.empty(7)
        qp[:3] = r.uniform(-1.0, 1.0, 3) * np.asarray(p.rot_range)
        qp[3:] = r.uniform(p.bend_range[0], p.bend_range[1], 4)
        q = qp[self.paper_of_model]
        return np.clip(q, self._lo, self._hi)

    def _push_pose(self) -> np.ndarray:
        """A pose for pressing onto a surface below: the tool axis z^T within ``push_cone_deg``
        of −z^W (the paper's Fig. 5 setting), the arm bent into a hook."""
        r = self._rng_scen
        p = self.params
        cos_max = math.cos(math.radians(p.push_cone_deg))
        q = self._random_pose()
        for _ in range(200):
            qp = np.empty(7)
            qp[0] = r.uniform(-1.0, 1.0) * p.rot_range[0]
            qp[1:3] = r.uniform(-0.3, 0.3, 2)
            b = r.uniform(0.5, 1.0, 4)
            qp[3:] = b * (r.uniform(0.8, 1.0) * math.pi / b.sum())
            q = np.clip(qp[self.paper_of_model], self._lo, self._hi)
            pin.framesForwardKinematics(self.model, self.data, q)
            if -self.data.oMf[self.tcp_frame_id].rotation[2, 2] >= cos_max:
                return q
        return q

    def random_pose(self, push: bool = False) -> np.ndarray:
        """A pose of the scenario's distribution (paper order q1..q7); ``push``: tool pointing down.
        Draws from the scenario's random stream."""
        q = self._push_pose() if push else self._random_pose()
        return q[self.model_of_paper]

    def _random_level(self) -> np.ndarray:
        lo, hi = self.params.p_level
        per_joint = self._rng_scen.uniform(lo, hi, 7)
        # a chamber's level is that of the joint whose row uses it most
        owner = np.argmax(np.abs(self.actuation.A), axis=0)
        return per_joint[owner]

    def _contact_event(self, kind: str, T_avail: float) -> ContactEvent | None:
        r = self._rng_scen
        p = self.params
        ramp = r.uniform(*p.ramp_s)
        plateau = r.uniform(*p.plateau_s)
        t_on = r.uniform(0.5, 1.5)
        if t_on + 2 * ramp + plateau > T_avail:
            plateau = T_avail - t_on - 2 * ramp
            if plateau < 0.5:
                return None
        u = None
        if kind == "pull":
            u = _unit(r.normal(size=3))        # thread direction, uniform on the sphere
        ev = ContactEvent(kind, float(r.uniform(*p.force_n)), t_on, ramp, plateau, u, self.n_contacts)
        self.n_contacts += 1
        return ev

    def _next_segment(self) -> None:
        r = self._rng_scen
        p = self.params
        prev = self.segment
        q0, lvl0 = prev.q1.copy(), prev.level1.copy()
        if prev.kind == "hold":
            # what the next hold does decides where to go: pushes need a tool pointing down
            self._next_hold = None
            if r.random() < self._pc_hold:
                self._next_hold = "push" if r.random() < self._p_push else "pull"
            q1 = self._push_pose() if self._next_hold == "push" else self._random_pose()
            lvl1 = self._random_level()
            T = max(3.0, 1.875 * float(np.max(np.abs(q1 - q0))) / p.v_max)   # min-jerk peak speed
            ev = self._contact_event("pull", T) if r.random() < self._pc_move else None
            self.segment = Segment("move", T, q0, q1, lvl0, lvl1, ev)
        else:
            T = float(r.uniform(*p.hold_s))
            kind = self._next_hold
            ev = None if kind is None else self._contact_event(kind, T)
            self.segment = Segment("hold", T, q0, q0, lvl0, lvl0, ev)

    # -- deviations ----------------------------------------------------------------------------------
    def _draw_static(self) -> None:
        mode = self.params.deviation
        if mode == "zero":
            self._z.fill(0.0)
        elif mode == "uniform":
            self._z[:] = self._rng_dev.uniform(-3.0, 3.0, 7)
        else:
            self._u[:] = self._rng_dev.standard_normal(7)
            np.clip(self._u, -3.0, 3.0, out=self._z)

    def _advance_dynamic(self) -> None:
        mode = self.params.deviation
        if mode == "zero":
            return
        rho = self._rho
        self._u *= rho
        self._u += math.sqrt(1.0 - rho * rho) * self._rng_dev.standard_normal(7)
        if mode == "uniform":       # uniform marginal through Φ
            self._z[:] = 3.0 * np.array([math.erf(v / math.sqrt(2.0)) for v in self._u])
        else:
            np.clip(self._u, -3.0, 3.0, out=self._z)

    # -- step ----------------------------------------------------------------------------------------
    def step(self) -> None:
        """Advance by dt: trajectory, contact force, deviations, pressures, measurements."""
        self.k += 1
        self.t = self.k * self.dt
        tau = self.t - self._seg_t0
        while tau >= self.segment.T:
            self._seg_t0 += self.segment.T
            tau = self.t - self._seg_t0
            self._next_segment()
        seg = self.segment
        if seg.kind == "move":
            s = tau / seg.T
            sh = s * s * s * (10.0 + s * (-15.0 + 6.0 * s))          # min-jerk
            dsh = 30.0 * s * s * (1.0 - s) ** 2 / seg.T
            np.subtract(seg.q1, seg.q0, out=self.dq)
            np.multiply(self.dq, sh, out=self.q)
            self.q += seg.q0
            self.dq *= dsh
            np.multiply(seg.level1 - seg.level0, s, out=self.level)
            self.level += seg.level0
        else:
            self.q[:] = seg.q0
            self.dq.fill(0.0)
            self.level[:] = seg.level0
        self._update_motion()
        self._evaluate(tau)
        self._measure()

    def _update_motion(self) -> None:
        """Motion state (the estimator's default criterion, on the true q̇) and the deviations'
        time course: OU while moving, a fresh static draw on coming to rest."""
        was_moving = self.moving
        if float(np.max(np.abs(self.dq))) > self.params.motion_threshold:
            self._moving_until = self.t + self.params.motion_hold_s
            self.moving = True
        else:
            self.moving = self.t < self._moving_until
        if self.moving:
            self._advance_dynamic()
        elif was_moving:
            self._draw_static()                     # came to rest: a new static friction state

    def drive(self, q: np.ndarray, dq: np.ndarray, force: np.ndarray | None,
              contact_id: int = 0) -> None:
        """Advance by dt along an externally given path (a controller's, e.g.
        :class:`HybridPush`) instead of the scripted scenario: true q, q̇ (MODEL order) and the TCP
        force (ON the robot, base axes; None or 0: free). Deviations, pressures and measurements as
        in :meth:`step`; ``contact_id`` is reported while the force is non-zero."""
        self.k += 1
        self.t = self.k * self.dt
        np.clip(q, self._lo, self._hi, out=self.q)
        self.dq[:] = dq
        self._update_motion()
        g = pin.computeGeneralizedGravity(self.model, self.data, self.q)
        J = pin.computeFrameJacobian(self.model, self.data, self.q, self.tcp_frame_id,
                                     pin.LOCAL_WORLD_ALIGNED)
        if force is not None and np.any(force):
            self.f_true[:] = force
            self.contact_id = contact_id
        else:
            self.f_true.fill(0.0)
            self.contact_id = -1
        self.contact = None
        self._balance(g, J)
        self._measure()

    def _evaluate(self, tau: float = 0.0) -> None:
        m, d = self.model, self.data
        seg = self.segment
        ev = seg.contact
        fmag = ev.magnitude(tau) if ev is not None else 0.0
        g = pin.computeGeneralizedGravity(m, d, self.q)                      # N(q)
        J = pin.computeFrameJacobian(m, d, self.q, self.tcp_frame_id, pin.LOCAL_WORLD_ALIGNED)
        if ev is not None and fmag > 0.0:
            if ev.direction is None:                 # push: −z^T at the onset, fixed in space
                ev.direction = -d.oMf[self.tcp_frame_id].rotation[:, 2].copy()
            np.multiply(ev.direction, fmag, out=self.f_true)
            self.contact, self.contact_id = ev, ev.index
        else:
            self.f_true.fill(0.0)
            self.contact, self.contact_id = None, -1
        self._balance(g, J)

    def _balance(self, g: np.ndarray, J: np.ndarray) -> None:
        """τ_act = N(q) − Jᵀ F_true + τ_dev and the pressures that give it (module docstring)."""
        tau0 = g - J[:3].T @ self.f_true                                     # N(q) − Jᵀ F
        act = self.actuation
        lvl = self.level
        # antagonistic split around the level: p = level + A⁺(τ − b − A·level) (linear in τ)
        p_base = lvl + act.A_pinv @ (tau0 - act.b - act.A @ lvl)
        np.copyto(self.delta_fric, act.delta_fric(p_base))
        mode = 1 if self.moving else 0
        dm = self._dm_k[mode]
        s = self.delta_fric / self._k + dm                                   # (δ_fric + δ_model,⋆)/3
        np.multiply(s, self._z, out=self.tau_dev)
        tot = self.delta_fric + dm * self._k
        share = np.divide(self.delta_fric, tot, out=np.zeros(7), where=tot > 0)
        np.multiply(self.tau_dev, share, out=self.tau_fric_dev)
        np.subtract(self.tau_dev, self.tau_fric_dev, out=self.tau_model_dev)
        np.add(tau0, self.tau_dev, out=self.tau_act)
        p = p_base + act.A_pinv @ self.tau_dev
        pmin, pmax = self.params.p_min, self.params.p_max
        if p.min() < pmin or p.max() > pmax:                                 # move the level
            p, ok = act.pressures_for(self.tau_act, lvl, pmin, pmax)
            if not ok:
                self.n_saturated += 1
                self.tau_act[:] = act.tau_act(p)     # what the saturated pressures really give
        self.p_true[:] = p

    def _noise(self) -> np.ndarray:
        """One row of standard normals (7 + 7 + n), drawn in blocks."""
        if self._noise_i >= self._noise_block.shape[0]:
            self._rng_noise.standard_normal(out=self._noise_block)
            self._noise_i = 0
        row = self._noise_block[self._noise_i]
        self._noise_i += 1
        return row

    def _measure(self) -> None:
        p = self.params
        w = self._noise()
        mo = self.model_of_paper
        np.take(self.q, mo, out=self.q_meas)
        np.take(self.dq, mo, out=self.dq_meas)
        self.q_meas += p.q_noise_std * w[:7]
        self.dq_meas += p.dq_noise_std * w[7:14]
        pm = self.pressures
        np.multiply(w[14:], p.p_noise_std, out=pm)
        pm += self.p_true
        if p.p_quantum > 0:
            pm /= p.p_quantum
            np.round(pm, out=pm)
            pm *= p.p_quantum

    def pose(self, q: np.ndarray, force: np.ndarray | None = None, *, moving: bool = False,
             redraw: bool = True, level: float | np.ndarray | None = None) -> None:
        """Put the arm at rest (or, with ``moving``, in the dynamic deviation state) at ``q``
        (paper order q1..q7) with the TCP force ``force`` (ON the robot, base axes), outside the
        scripted scenario: a fresh deviation draw (``redraw``), pressures and measurements.
        For tests and calibration studies of independent samples."""
        q = np.asarray(q, dtype=float)
        self.q[:] = np.clip(q[self.paper_of_model], self._lo, self._hi)
        self.dq.fill(0.0)
        self.moving = bool(moving)
        if level is not None:
            self.level[:] = level
        if redraw:
            self._draw_static()
        ev = None
        if force is not None and np.any(force):
            f = np.asarray(force, dtype=float)
            fn = float(np.linalg.norm(f))
            ev = ContactEvent("pull", fn, -1.0, 1e-9, math.inf, f / fn, -1)
        self.segment = Segment("hold", math.inf, self.q.copy(), self.q.copy(), self.level.copy(),
                               self.level.copy(), ev)
        self._evaluate(0.0)
        self._measure()

    def deviation_std(self) -> np.ndarray:
        """s = (δ_fric(p) + δ_model,⋆)/3 of the current state (model order), N·m."""
        dm = self._dm_k[1 if self.moving else 0]
        return self.delta_fric / self._k + dm

    # -- truth ---------------------------------------------------------------------------------------
    def truth_wrench(self) -> tuple[np.ndarray, None]:
        """(F_true (3,) N, None): ON the robot, at the TCP origin, base axes (force only)."""
        return self.f_true.copy(), None

    def tcp_pose(self) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, self.q)
        return self.data.oMf[self.tcp_frame_id].copy()

    def tcp_jacobian(self, q: np.ndarray | None = None) -> np.ndarray:
        """J_LWA (6, 7) at the true q (model order columns)."""
        q = self.q if q is None else q
        return pin.computeFrameJacobian(self.model, self.data, q, self.tcp_frame_id,
                                        pin.LOCAL_WORLD_ALIGNED).copy()


@dataclass
class HybridPushParams:
    """The paper's hybrid force-position push (Sec. IV-B, Figs. 5–6); see :class:`HybridPush`."""

    settle_s: float = 3.0                # s at rest at the start pose
    gap: float = 0.04                    # m, TCP → object surface along z^T at the start
    approach_speed: float = 0.0087       # m/s, the reference's speed along z^T (Fig. 6: 2 cm in 2.3 s)
    ramp_in_s: float = 1.0               # s, cosine ramp of the reference speed from 0
    stiffness: float = 100.0             # N/m, F = k·(s_d − s_c) once the TCP is blocked (see class doc)
    max_overtravel: float = 0.1          # m, the approach reference stops this far past the surface
    force_ref: tuple[float, ...] = (3.0, 5.0, 7.0, 4.0)   # N, reference steps after the switch
    force_ref_s: float = 8.0             # s per reference step
    force_gain: float = 0.01             # m/(N·s): ṡ_d = k_f·(F_ref − μ_C,ctrl), integral force loop
    ik_damping: float = 1e-6             # damped least squares of the pose IK


class HybridPush:
    r"""The validation procedure of the paper's hybrid force-position control (Sec. IV-B, Fig. 5,
    measured in Fig. 6) on the quasi-static plant, with the estimator in the loop.

    Procedure. The arm rests (``settle_s``) at a pose with the tool pointing down (the scenario's
    push poses: z^T within ``push_cone_deg`` of −z^W); an object's surface lies ``gap`` ahead
    along z^T, normal to it (in Fig. 6 the push is along z^W, "parallel to z^T"; here the line of
    the push is z^T at the start pose, within the cone of the vertical). Position control moves the TCP
    reference s_d towards it along z^T at ``approach_speed`` (orientation and the other two
    position coordinates held: 6-D IK on the 7 joints, one damped Newton step per period). The
    TCP reaches the surface at s_c = ``gap`` and is stopped there (rigid object: q freezes), while
    the reference goes on; the position loop then presses with F = k·(s_d − s_c), k =
    ``stiffness`` (the closed loop's stiffness along z^T in series with the object's), so the
    force grows at k·v — the surface pushes the robot along −(z^T at onset). As soon as the
    estimator reports P_C,ctrl ≥ 99.73 % (its decision, ``publish: ctrl``) hybrid control takes
    over (the switch of Fig. 6): along z^T an integral force loop on μ_C,ctrl, ṡ_d = k_f·(F_ref −
    μ_C,ctrl), tracks ``force_ref`` (steps of ``force_ref_s``), the other directions hold
    position ("no desired motion during contact": the arm rests, Σ_stat).

    Not from the paper: the paper gives neither the closed-loop stiffness nor the force reference.
    ``approach_speed`` is the slope of Fig. 6's reference (it passes the contact height by 2 cm,
    −0.18 → −0.20 m, during the 2.3 s delay), ``stiffness`` 100 N/m makes those 2 cm the "> 2 N"
    the paper says detection needs; both are parameters, and the delay scales as
    F_detect / (k·v).

    Loop: ``step(detected, mu_ctrl)`` with the estimator's output of the previous period, then
    run the estimator on ``plant``'s measurements. ``t_contact`` (first period with F > 0),
    ``t_switch`` (first period the controller saw ``detected``), ``phase`` (settle, approach,
    force, done), ``f_normal`` (the true force along −z^T at onset), ``ik_residual`` (m).
    """

    def __init__(self, seed: int, dt: float = 0.01, params: HybridPushParams | None = None,
                 **sim: Any):
        self.params = hp = params or HybridPushParams()
        self.plant = plant = SoftArmPlant(SoftArmSimParams(seed=seed, dt=dt, scenario="free", **sim))
        self.dt = plant.dt
        m = plant.model
        self._data = m.createData()
        self._lam = float(hp.ik_damping)
        self._dq = np.zeros(7)
        for _ in range(20):                # a push pose from which the TCP can reach the surface
            q_paper = plant.random_pose(push=True)
            if self._reachable(q_paper[plant.paper_of_model]):
                break
        plant.pose(q_paper)                                   # at rest, a static deviation draw
        self.q = plant.q.copy()                               # model order
        pin.framesForwardKinematics(m, self._data, self.q)
        T0 = self._data.oMf[plant.tcp_frame_id]
        self.x0 = T0.translation.copy()
        self.R0 = T0.rotation.copy()
        self.axis = self.R0[:, 2].copy()                      # z^T at the start: towards the object
        self.s_c = float(hp.gap)
        self.s_d = 0.0                                        # reference along z^T
        self.s = 0.0                                          # TCP along z^T (≤ s_c)
        self.phase = "settle"
        self.t_approach: float | None = None
        self.t_contact: float | None = None
        self.t_switch: float | None = None
        self.f_normal = 0.0
        self.f_ref = 0.0
        self.ik_residual = 0.0
        self._force = np.zeros(3)

    @property
    def t(self) -> float:
        return self.plant.t

    @property
    def duration(self) -> float:
        """Upper bound of the experiment's length (s) if detection comes at the latest."""
        hp = self.params
        return (hp.settle_s + hp.ramp_in_s + (hp.gap + hp.max_overtravel) / hp.approach_speed
                + len(hp.force_ref) * hp.force_ref_s)

    def _speed(self, t: float) -> float:
        hp = self.params
        x = t - (self.t_approach or 0.0)
        if x < hp.ramp_in_s:
            return hp.approach_speed * 0.5 * (1.0 - math.cos(math.pi * x / hp.ramp_in_s))
        return hp.approach_speed

    def _reachable(self, q: np.ndarray, tol: float = 1e-3) -> bool:
        """Whether the IK follows the straight approach from q to the surface within ``tol`` (m)
        inside the joint limits (1 mm steps)."""
        m, d = self.plant.model, self._data
        self.q = q.copy()
        pin.framesForwardKinematics(m, d, self.q)
        T0 = d.oMf[self.plant.tcp_frame_id]
        self.x0, self.R0, self.axis = T0.translation.copy(), T0.rotation.copy(), T0.rotation[:, 2].copy()
        for s in np.arange(1, int(round(self.params.gap * 1000)) + 1) * 1e-3:
            for _ in range(3):
                self._ik(float(s))
            if self.ik_residual > tol:
                return False
        return True

    def _ik(self, s: float) -> None:
        """One damped Newton step of q towards TCP pose (x0 + s·axis, R0); sets q and q̇.
        ``ik_residual``: the position error before the step."""
        m, d, fid = self.plant.model, self._data, self.plant.tcp_frame_id
        pin.framesForwardKinematics(m, d, self.q)
        T = d.oMf[fid]
        e = np.empty(6)
        e[:3] = self.x0 + s * self.axis - T.translation
        e[3:] = pin.log3(self.R0 @ T.rotation.T)                # world-axes rotation error
        J = pin.computeFrameJacobian(m, d, self.q, fid, pin.LOCAL_WORLD_ALIGNED)
        dq = J.T @ np.linalg.solve(J @ J.T + self._lam * np.eye(6), e)
        q_new = np.clip(self.q + dq, self.plant._lo, self.plant._hi)
        np.subtract(q_new, self.q, out=self._dq)
        self._dq /= self.dt
        self.q[:] = q_new
        self.ik_residual = float(np.linalg.norm(e[:3]))

    def step(self, detected: bool, mu_ctrl: float) -> None:
        """One period: the controller acts on the estimator's last output (``detected``: its
        P_C,ctrl decision; ``mu_ctrl``: μ_C,ctrl, N), then the plant advances."""
        hp = self.params
        dt = self.dt
        t = self.plant.t + dt
        if self.phase == "settle" and t >= hp.settle_s:
            self.phase, self.t_approach = "approach", t
        if self.phase == "approach" and detected:
            self.phase, self.t_switch = "force", t            # hybrid force-position control on
        if self.phase == "approach":
            self.s_d = min(self.s_d + self._speed(t) * dt, self.s_c + hp.max_overtravel)
        elif self.phase == "force":
            k = int((t - self.t_switch) / hp.force_ref_s)
            if k >= len(hp.force_ref):
                self.phase = "done"
            else:
                self.f_ref = hp.force_ref[k]
                if math.isfinite(mu_ctrl):
                    self.s_d += hp.force_gain * (self.f_ref - mu_ctrl) * dt     # integral force loop
        s_new = min(self.s_d, self.s_c)                       # the object stops the TCP
        if s_new != self.s:
            self._ik(s_new)
            self.s = s_new
        else:
            self._dq.fill(0.0)                                # blocked: the arm rests
        self.f_normal = hp.stiffness * max(0.0, self.s_d - self.s_c)
        if self.f_normal > 0.0 and self.t_contact is None:
            self.t_contact = t
        np.multiply(self.axis, -self.f_normal, out=self._force)   # ON the robot: along −z^T
        self.plant.drive(self.q, self._dq, self._force)


def run(plant: SoftArmPlant, n_steps: int) -> dict[str, np.ndarray]:
    """Step ``plant`` n times; rows k = after step k: t, q_meas, dq_meas, pressures, f_true,
    moving, contact_id, q_true (model order), tau_dev (model order)."""
    n = int(n_steps)
    out = {"t": np.empty(n), "q": np.empty((n, 7)), "dq": np.empty((n, 7)),
           "p": np.empty((n, len(plant.chamber_names))), "f_true": np.empty((n, 3)),
           "moving": np.empty(n, bool), "contact_id": np.empty(n, int), "q_true": np.empty((n, 7)),
           "tau_dev": np.empty((n, 7))}
    for k in range(n):
        plant.step()
        out["t"][k] = plant.t
        out["q"][k] = plant.q_meas
        out["dq"][k] = plant.dq_meas
        out["p"][k] = plant.pressures
        out["f_true"][k] = plant.f_true
        out["moving"][k] = plant.moving
        out["contact_id"][k] = plant.contact_id
        out["q_true"][k] = plant.q
        out["tau_dev"][k] = plant.tau_dev
    return out


def make_plant(sim: Any) -> SoftArmPlant:
    """Factory for ``PLANTS["soft_arm"]``: sim.seed, sim.scenario, sim.params (SoftArmSimParams
    fields); dt from sim.params["dt"], else 1/sim.rate_hz, else 1 ms."""
    kw = dict(getattr(sim, "params", None) or {})
    if "dt" not in kw and getattr(sim, "rate_hz", None):
        kw["dt"] = 1.0 / float(sim.rate_hz)
    for key in ("p_level", "rot_range", "bend_range", "hold_s", "force_n", "ramp_s", "plateau_s"):
        if key in kw:
            kw[key] = tuple(kw[key])
    unknown = set(kw) - set(SoftArmSimParams.__dataclass_fields__) - {"seed", "scenario"}
    if unknown:
        raise ValueError(f"soft_arm sim params: unknown keys {sorted(unknown)}")
    return SoftArmPlant(SoftArmSimParams(seed=int(sim.seed), scenario=str(sim.scenario), **kw))
