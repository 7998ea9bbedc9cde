"""What the daemon's data path makes of a simulated run: drive quantization and differentiation.

``gatewayd sim`` puts an :class:`~gatewayd.sim.arm7.Arm7Plant` behind emulated CiA 402 drives
(``drivers/cia402/emulator.py``); the daemon's :class:`~gatewayd.drivers.cia402.Cia402Driver`
decodes their TPDOs.  On that path, per joint and per SYNC period:

* the emulator encodes the position in encoder increments, ``round((q − offset) / k_pos)``
  (Python ``round``: half to even, clipped to the mapped integer type), and the driver turns it
  back into ``raw · k_pos + offset``;
* the current (EPOS4: 0x30D1:02 in mA; Elmo: 0x6078 per-thousand of the rated current 0x6075)
  is ``I = τ / (gear · k_t)``, sent as ``round(I / k_cur)`` and decoded as ``τ = (raw · k_cur) ·
  gear · k_t``;
* no velocity object is mapped on arm7, so the driver differentiates the decoded position over
  the SYNC periods between two samples, ``(q_k − q_{k−1}) / (n_sync · T)``, and reports 0 for
  the first sample.

:func:`drive_measurements` does the same for a whole run at once (vectorised), with the same
floating-point operations in the same order, so that it agrees bit for bit with the
emulator + driver (``tests/unit/test_measure.py`` checks that).  The scale factors come from
:func:`gatewayd.units.drive_scales`, the one place of unit conversion.

Feed it the plant's *unquantized* outputs (``Arm7SimParams(encoder_counts_per_rad=None)``, as
``gatewayd sim`` does): ``run(plant, n)["q"]`` and ``["tau"]``.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from gatewayd.units import drive_scales

__all__ = ["DriveArrays", "drive_arrays", "drive_measurements"]

# integer ranges of the mapped objects' types (struct format characters)
_LIMITS = {"b": (-128, 127), "B": (0, 255), "h": (-32768, 32767), "H": (0, 65535),
           "i": (-2**31, 2**31 - 1), "I": (0, 2**32 - 1)}


class DriveArrays:
    """Per-joint scale factors and integer limits of a list of drives (NodeParams)."""

    def __init__(self, nodes: Sequence) -> None:
        from gatewayd.drivers.cia402.frames import CURRENT_UNIT, VELOCITY_UNIT, lookup_object

        sc = [drive_scales(counts_per_turn=nd.counts_per_turn, gear_ratio=nd.gear_ratio,
                           velocity_unit=nd.velocity_unit or VELOCITY_UNIT[nd.profile],
                           current_unit=CURRENT_UNIT[nd.profile], torque_constant=nd.torque_constant,
                           rated_current_ma=nd.rated_current_ma, rated_torque_nm=nd.rated_torque,
                           direction=nd.direction, offset_rad=nd.offset) for nd in nodes]
        n = len(sc)
        self.names = [nd.name for nd in nodes]
        self.k_pos = np.array([s.position for s in sc])
        self.k_cur = np.array([s.current for s in sc])
        self.k_i2t = np.array([s.current_to_torque for s in sc])
        self.offset = np.array([s.offset for s in sc])
        self.pos_lo, self.pos_hi = np.full(n, -np.inf), np.full(n, np.inf)
        self.cur_lo, self.cur_hi = np.full(n, -np.inf), np.full(n, np.inf)
        self.has_cur = np.zeros(n, bool)
        for j, nd in enumerate(nodes):
            objs = [lookup_object(nd.profile, o) for t in nd.effective_tpdos() for o in t.objects]
            quantities = {o.quantity for o in objs}
            if "velocity" in quantities:
                raise ValueError(f"{nd.name}: a mapped velocity object is not modelled "
                                          "(the arm7 drives map none; the driver then differentiates)")
            if "current" not in quantities:
                raise ValueError(f"{nd.name}: only drives that map the current are modelled")
            for o in objs:
                lo, hi = _LIMITS[o.fmt]
                if o.quantity == "position":
                    self.pos_lo[j], self.pos_hi[j] = lo, hi
                elif o.quantity == "current":
                    self.cur_lo[j], self.cur_hi[j] = lo, hi
            self.has_cur[j] = True


def drive_arrays(nodes: Sequence) -> DriveArrays:
    """Scale factors of ``nodes`` (e.g. ``load_settings("config/arm7.yaml").sources[0].params.nodes``)."""
    return DriveArrays(nodes)


def drive_measurements(t: np.ndarray, q: np.ndarray, tau: np.ndarray, nodes: Sequence | DriveArrays,
                       period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q_meas, dq_meas, tau_meas) as the daemon receives them from the drive emulator.

    ``t`` (K,) sample times (s; one sample per SYNC, gaps of whole periods allowed), ``q``,
    ``tau`` (K, N) the plant's joint positions (rad) and joint torques (N·m) in the order of
    ``nodes``; ``period_s`` the SYNC period the driver differentiates over.

    * q_meas = round((q − offset) / k_pos) · k_pos + offset   (encoder increments)
    * dq_meas[k] = (q_meas[k] − q_meas[k−1]) / (n_sync · period_s), n_sync = round(Δt / period_s);
      dq_meas[0] = 0
    * tau_meas = (round(τ / (gear · k_t) / k_cur) · k_cur) · gear · k_t   (current units)
    """
    d = nodes if isinstance(nodes, DriveArrays) else DriveArrays(nodes)
    t = np.asarray(t, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    tau = np.asarray(tau, dtype=np.float64)
    K = t.shape[0]
    if q.ndim != 2 or q.shape != tau.shape or q.shape[0] != K or q.shape[1] != d.k_pos.size:
        raise ValueError(f"t (K,), q and tau (K, {d.k_pos.size}) expected")
    # position: emulator (q − offset) / k_pos → int(round()) clipped; driver raw · k_pos + offset
    raw = np.rint((q - d.offset) / d.k_pos)
    np.clip(raw, d.pos_lo, d.pos_hi, out=raw)
    q_meas = raw * d.k_pos
    q_meas += d.offset
    # velocity: difference over the SYNC periods between samples, first sample 0
    dq_meas = np.zeros_like(q_meas)
    if K > 1:
        n_sync = np.rint(np.diff(t) / period_s)
        if np.any(n_sync < 1):
            raise ValueError("samples closer than one SYNC period")
        dt = n_sync * period_s
        dq_meas[1:] = (q_meas[1:] - q_meas[:-1]) / dt[:, None]
    # current: emulator I = τ / (gear k_t), raw = round(I / k_cur); driver τ = (raw k_cur) gear k_t
    cur = tau / d.k_i2t
    raw_c = np.rint(cur / d.k_cur)
    np.clip(raw_c, d.cur_lo, d.cur_hi, out=raw_c)
    tau_meas = (raw_c * d.k_cur) * d.k_i2t
    return q_meas, dq_meas, tau_meas
