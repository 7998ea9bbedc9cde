"""Health and meta: what the daemon says about itself, apart from the cycle that produces data.

``HealthReporter.health(now)`` assembles ``<prefix>/health`` from the drivers' own records
(``Driver.health``: ``HealthBuilder``), the buses, the state blocks' ages, the cycle and the
estimators' counters, with the per-source and cycle rates measured between reports;
``meta()`` the ``<prefix>/meta`` reply. The runtime's health thread calls them (and replay, in
log time); neither writes anything the cycle reads.
"""
from __future__ import annotations

import math
import os
import socket
from typing import Any

import numpy as np

from . import __version__
from .drivers.base import Driver, worse


class _Rate:
    """Rate of a monotonically increasing counter between health reports."""

    def __init__(self) -> None:
        self.n = 0
        self.t = math.nan
        self.hz = 0.0

    def update(self, n: int, now: float) -> float:
        if math.isfinite(self.t) and now > self.t:
            self.hz = (n - self.n) / (now - self.t)
        self.n, self.t = n, now
        return self.hz


class HealthReporter:
    def __init__(self, rt: Any):
        self.rt = rt                                  # the Runtime it reports on
        self._src_rates = [_Rate() for _ in rt.drivers]
        self._cycle_rate = _Rate()
        self.last: dict[str, Any] | None = None       # the last health record (meta's rates)

    def health(self, now: float) -> dict[str, Any]:
        """The ``<prefix>/health`` record at ``now`` (docs/topics.md)."""
        rt = self.rt
        sources = {}
        worst = "ok"
        for i, d in enumerate(rt.drivers):
            h = d.health(now)
            bus = rt.buses.get(d.bus) if d.bus else None
            counters = dict(h.get("counters", {}))
            counters["missed_cycles"] = rt.trigger.missed
            state = h.get("state", "ok")
            entry: dict[str, Any] = {"state": state}
            if bus is not None:
                bh = bus.health()
                counters["reconnects"] = bh["reconnects"]
                counters["bus_errors"] = bh["bus_errors"] + bh["error_frames"]
                entry["bus"] = {"name": bus.name, "state": bh["state"], "last_error": bh["last_error"]}
                if rt.live and bh["state"] != "up":
                    entry["state"] = state = "error"
            n_frames = counters.get("frames", 0)
            n_in = max(1, sum(1 for _ in d.cycle_inputs()))
            entry["rate_hz"] = round(self._src_rates[i].update(n_frames, now) / n_in, 2)
            ages = [b.stamp for b in rt.blocks[i]]
            age = max((float(np.max(now - a)) for a in ages if len(a)), default=math.inf)
            entry["age_s"] = age if math.isfinite(age) else None
            entry["counters"] = counters
            entry.update({k: v for k, v in h.items() if k not in ("state", "counters")})
            sources[d.name] = entry
            worst = worse(worst, state)
        ests = {}
        for e in rt.estimators:
            st = rt.est_stats[e.name]
            est_state = "ok" if st["steps"] and not st["errors"] else ("error" if st["errors"] else "degraded")
            ests[e.name] = {"state": est_state, **st, **self._output_summary(e.name)}
            worst = worse(worst, est_state)
        self.last = {"t": now, "state": worst, "uptime_s": now - rt.started_at,
                "cycle": {"rate_hz": round(self._cycle_rate.update(rt.trigger.cycles, now), 2),
                          "cycles": rt.trigger.cycles, "missed": rt.trigger.missed,
                          "idle": rt.trigger.idle, "errors": rt.cycle_errors},
                "sources": sources, "estimators": ests}
        return self.last

    def _output_summary(self, name: str) -> dict[str, Any]:
        rt = self.rt
        """p_contact, contact and |F| of an estimator's last output (computed here, not per cycle)."""
        out = rt._last_out.get(name)
        if out is None:
            return {"p_contact": None, "contact": False, "force_norm": None}
        return {"p_contact": float(out.contact.p_contact), "contact": bool(out.contact.contact),
                "force_norm": float(np.linalg.norm(out.wrench.force))}

    def _rates(self) -> dict[str, Any] | None:
        """Measured rates and state from the last health record (None before the first)."""
        h = self.last
        if h is None:
            return None
        return {"state": h["state"], "uptime_s": round(h["uptime_s"], 1), "cycle_hz": h["cycle"]["rate_hz"],
                "sources_hz": {n: v.get("rate_hz") for n, v in h["sources"].items()}}

    def meta(self) -> dict[str, Any]:
        """The ``<prefix>/meta`` reply (docs/topics.md)."""
        rt = self.rt
        s = rt.settings
        groups = {g.name: {"names": g.names, "fields": list(g.fields)} for g in rt.state.groups.values()}
        return {
            "version": __version__, "robot": s.robot, "prefix": rt.prefix, "zid": rt.publisher.zid,
            "host": socket.gethostname(), "pid": os.getpid(), "config": str(s.path),
            "description": s.description,
            "cycle": {"rate_hz": s.cycle.rate_hz, "deadline_ms": s.cycle.deadline_s * 1e3,
                      "inputs": rt.cycle_input_names},
            "sources": [{"name": src.name, "driver": src.driver, "bus": Driver.bus_of(src.params)}
                        for src in s.sources],
            "estimators": [{"name": e.name, "type": st.type, "frame": e.frame,
                            "convention": e.convention, "kernel": getattr(e, "kernel", None),
                            **_model_entry(e, st, s.config_dir)}
                           for e, st in zip(rt.estimators, s.estimators)],
            "signals": groups,
            "streams": {f"{rt.prefix}/{k}": v for k, v in rt.encodings.items()},
            "rates": self._rates(),
            "units": {"q": "rad", "dq": "rad/s", "tau": "N·m (joint)", "current": "A (motor)",
                      "force": "N", "torque": "N·m", "p": "Pa", "peaks": "nm", "t": "s since epoch"},
        }


def _model_entry(est: Any, st: Any, config_dir: str) -> dict[str, Any]:
    """``{"model": {"urdf", "frame"}}`` for an estimator with a robot model (its ``urdf``
    param: ``package:…`` as configured, a relative path made absolute against the config's
    directory, so that a viewer on this host can load it), else {}. ``frame`` is the model frame
    the wrench acts at (``tcp_frame``; the estimator's frame)."""
    spec = getattr(st.params, "urdf", None)
    if not isinstance(spec, str) or not spec:
        return {}
    from .resources import is_packaged, resolve
    if not is_packaged(spec):
        spec = str(resolve(spec, config_dir).absolute())
    return {"model": {"urdf": spec, "frame": getattr(st.params, "tcp_frame", None) or est.frame}}
