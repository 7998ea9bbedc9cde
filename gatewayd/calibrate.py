"""``gatewayd calibrate``: identify an estimator's noise model from recorded free-motion data.

The log (e.g. from ``gatewayd run --record free.log`` while the robot moves freely, without
contact) is replayed through the configured drivers exactly as the daemon would decode it; the
valid joint samples go to :func:`gatewayd.estimators.calibration.calibrate` (Wahrburg eqs. 13,
14, 16): Q_q̇, the friction-model error variances at standstill and moving, and β per joint.
The result is written as a config fragment (the estimator's entry with updated params).
"""
from __future__ import annotations

import sys
from typing import Any

import numpy as np

from .estimators.calibration import calibrate
from .estimators.model import load_model
from .replay import _LogClock, feed_log
from .runtime import Runtime
from .yamlconf import write_estimators_fragment


def record_joints(settings: Any, path: str) -> dict[str, np.ndarray]:
    """(t, q, dq, tau) of every valid cycle of a CAN log, through the configured drivers."""
    clock = _LogClock()
    rows: list[tuple] = []
    rt_box: list[Runtime] = []

    def sink(key: str, encoding: str, payload: bytes) -> None:
        if not key.endswith("/joints"):
            return
        rt = rt_box[0]
        g = rt.state.groups["joints"]
        if g.fresh(clock.now).all():
            v = g.values
            rows.append((g.newest(), v["q"].copy(), v["dq"].copy(), v["tau"].copy(),
                         rt.trigger.sync_count))

    quiet = settings.model_copy(update={"estimators": []})
    rt = Runtime(quiet, session=None, clock=clock, live=False, sink=sink)
    rt_box.append(rt)
    try:
        feed_log(rt, clock, path)
    finally:
        rt.stop()
    if len(rows) < 3:
        raise ValueError(f"{path}: no valid joint samples")
    return {**uniform_grid(rows, settings.cycle.period_s),
            "names": list(rt.state.groups["joints"].names)}


def uniform_grid(rows: list[tuple], period_s: float) -> dict[str, np.ndarray]:
    """Samples on the SYNC grid: cycle k at k·T (receive times jitter; the drives sample on SYNC).

    Missed cycles are filled by linear interpolation (counted in ``filled``); without SYNC
    counts the nominal grid nearest to each receive time is used.
    """
    t_rx = np.array([r[0] for r in rows])
    k = np.array([r[4] for r in rows], dtype=np.int64)
    if not k.any():
        k = np.round((t_rx - t_rx[0]) / period_s).astype(np.int64)
    k, first = np.unique(k, return_index=True)          # one sample per cycle
    full = np.arange(k[0], k[-1] + 1)
    out = {"t": (full - k[0]) * period_s + t_rx[first[0]], "filled": np.array(len(full) - len(k))}
    for j, name in ((1, "q"), (2, "dq"), (3, "tau")):
        a = np.array([rows[i][j] for i in first])
        out[name] = np.column_stack([np.interp(full, k, a[:, c]) for c in range(a.shape[1])])
    return out


def cmd_calibrate(settings: Any, log_path: str, estimator: str | None, out: str | None,
                  refit: bool = False) -> int:
    cands = [e for e in settings.estimators if estimator in (None, e.name)]
    cands = [e for e in cands if hasattr(e.params, "friction")]
    if not cands:
        print(f"{settings.path}: no momentum estimator {estimator or ''} to calibrate", file=sys.stderr)
        return 2
    est = cands[0]
    data = record_joints(settings, log_path)
    model = load_model(est.params.urdf, settings.config_dir)
    if getattr(est.params, "armature", None) is not None:
        from .estimators.friction import per_joint
        model.armature = per_joint(est.params.armature, model.nv, "armature")
    cal = calibrate(data["t"], data["q"], data["dq"], data["tau"], model, est.params.friction,
                    refit=refit, joint_names=data["names"])
    print(f"{len(data['t'])} cycles ({int(data['filled'])} missed cycles interpolated)", file=sys.stderr)
    print(cal.report(), file=sys.stderr)
    params = est.params.model_dump(mode="json", exclude_none=True)
    params.update(cal.to_config())
    if params.get("covariance_scale", 1.0) != 1.0:
        print(f"note: covariance_scale {params['covariance_scale']:g} is kept from the config; it was calibrated "
              "with the previous noise model: recalibrate it on runs with a known wrench (docs/estimators.md)",
              file=sys.stderr)
    write_estimators_fragment([{"name": est.name, "type": est.type, **params}],
                              f"# gatewayd calibrate: {len(data['t'])} free-motion samples of {log_path}\n", out)
    return 0
