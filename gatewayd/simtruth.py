"""Ground truth of a simulated plant on ``<prefix>/sim/truth/...`` (simulators only).

``sim/truth/joints`` carries what the emulated drives were told to report (before encoder and
current quantization), ``sim/truth/wrench`` the external wrench acting on the plant, in the same
frame, convention and schema as the estimators' ``wrench/<name>`` streams.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from . import codec
from .zenohio import Streams


class TruthPublisher:
    def __init__(self, session: Any, settings: Any, *, every: int = 1):
        self.streams = Streams(session, f"{settings.prefix}/sim/truth")
        self.every = max(1, every)
        self._n = 0
        self._joints = None
        self._wrench = codec.WrenchCodec("truth", "tcp", codec.ON_ROBOT)
        self.streams.declare("wrench", self._wrench.encoding)
        self._cov = np.zeros((6, 6))

    def on_step(self, t: float, plant: Any) -> None:
        self._n += 1
        if self._n % self.every:
            return
        seq = self._n
        q = getattr(plant, "q_meas", None)
        if q is not None:
            if self._joints is None:
                names = list(getattr(plant, "joint_names", [f"joint{i + 1}" for i in range(len(q))]))
                self._joints = codec.JointsCodec(len(names), names)
                self.streams.declare("joints", self._joints.encoding)
            self.streams.put("joints", self._joints.binary(
                seq=seq, t=t, q=q, dq=getattr(plant, "dq_meas", None) if getattr(plant, "dq_meas", None)
                is not None else np.zeros(len(q)), tau=getattr(plant, "tau_joint_meas", None), current=None))
        if hasattr(plant, "truth_wrench"):
            f, m = plant.truth_wrench()
            contact = bool(np.any(f) or (m is not None and np.any(m)))
            if m is None and self._cov.shape != (3, 3):
                self._cov = np.zeros((3, 3))
            self.streams.put("wrench", self._wrench.binary(seq=seq, t=t, force=f, torque=m, cov=self._cov,
                                                           p_contact=1.0 if contact else 0.0,
                                                           contact=contact))

    def close(self) -> None:
        self.streams.close()
