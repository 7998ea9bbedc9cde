"""A synthetic plant of any number of joints, for load and scaling runs (bench/scaling.py).

No dynamics and no contact: joint i follows q_i(t) = A·sin(2π f_i t + φ_i) with a smooth
torque τ_i(t), so that drive emulators of any count (1–64 joints over several buses) have
values to send. ``sim.params``: ``joints`` (count, default 7), ``dt`` (s, default 1 ms).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np


class JointsPlant:
    def __init__(self, joints: int = 7, dt: float = 1e-3, seed: int = 0):
        if not 1 <= int(joints) <= 64:
            raise ValueError(f"joints plant: 1 to 64 joints, got {joints}")
        n = int(joints)
        rng = np.random.default_rng(seed)
        self.n, self.dt, self.t = n, float(dt), 0.0
        self.joint_names = [f"joint{i + 1}" for i in range(n)]
        self._f = rng.uniform(0.1, 0.5, n)
        self._ph = rng.uniform(0, 2 * math.pi, n)
        self.q_meas = np.zeros(n)
        self.dq_meas = np.zeros(n)
        self.tau_joint_meas = np.zeros(n)
        self.step()

    def step(self) -> None:
        self.t += self.dt
        w = 2 * math.pi * self._f
        arg = w * self.t + self._ph
        np.multiply(0.8, np.sin(arg), out=self.q_meas)
        np.multiply(0.8 * w, np.cos(arg), out=self.dq_meas)
        np.multiply(2.0, np.sin(2 * arg), out=self.tau_joint_meas)


def make_plant(sim: Any) -> JointsPlant:
    p = dict(sim.params)
    unknown = set(p) - {"joints", "dt"}
    if unknown:
        raise ValueError(f"joints plant: unknown params {sorted(unknown)} (have: joints, dt)")
    return JointsPlant(joints=p.get("joints", 7), dt=p.get("dt", 1e-3), seed=sim.seed)
