"""``gatewayd calibrate``: identify a momentum estimator's dynamic model and noise from free motion.

Each log (e.g. from ``gatewayd run --record free.log`` while the robot moves freely, without
contact) is replayed through the configured drivers exactly as the daemon would decode it; the
valid joint samples of all logs go to
:func:`gatewayd.estimators.free_motion.calibrate_free_motion` — the same function
``bench/kalman_vs_gmo.py`` calibrates with: the link parameters (pinocchio's joint-torque
regressor, physically consistent), armature and eq. (15) friction identified with the
configured model as the prior (``--no-identify`` keeps it), then Wahrburg eqs. 13, 14, 16:
Q_q̇, the friction-model error variances at standstill and moving, and β per joint. Outcomes
that make no sense are printed as warnings. The result is written as a config fragment (the
estimator's entry with updated params: ``inertial``, ``armature``, ``friction`` and the noise).
"""
from __future__ import annotations

import sys
from typing import Any

import numpy as np

from .estimators.free_motion import calibrate_free_motion
from .estimators.dynamics import robot_model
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


def cmd_calibrate(settings: Any, log_paths: str | list[str], estimator: str | None, out: str | None,
                  refit: bool = False, identify: bool = True) -> int:
    cands = [e for e in settings.estimators if estimator in (None, e.name)]
    cands = [e for e in cands if hasattr(e.params, "friction")]
    if not cands:
        print(f"{settings.path}: no momentum estimator {estimator or ''} to calibrate", file=sys.stderr)
        return 2
    est = cands[0]
    paths = [log_paths] if isinstance(log_paths, str) else list(log_paths)
    runs = [record_joints(settings, p) for p in paths]
    names = runs[0]["names"]
    if any(r["names"] != names for r in runs):
        print("the logs carry different joints", file=sys.stderr)
        return 2
    model = robot_model(est.params, settings.config_dir)
    friction = est.params.friction
    try:
        cal = calibrate_free_motion(runs, model, friction, joint_names=names, identify_model=identify,
                                    refit_friction=refit)
    except ValueError as e:
        print(f"calibrate: {e}", file=sys.stderr)
        return 1
    cycles = sum(len(r["t"]) for r in runs)
    filled = sum(int(r["filled"]) for r in runs)
    print(f"{cycles} cycles in {len(runs)} log(s) ({filled} missed cycles interpolated)", file=sys.stderr)
    print(cal.report(), file=sys.stderr)
    params = est.params.model_dump(mode="json", exclude_none=True)
    params.update(cal.to_config())
    if params.get("covariance_scale", 1.0) != 1.0:
        print(f"note: covariance_scale {params['covariance_scale']:g} is kept from the config; it was calibrated "
              "with the previous noise model: recalibrate it on runs with a known wrench (docs/estimators.md)",
              file=sys.stderr)
    write_estimators_fragment([{"name": est.name, "type": est.type, **params}],
                              f"# gatewayd calibrate: {cycles} free-motion samples of {', '.join(paths)}\n", out)
    return 0
