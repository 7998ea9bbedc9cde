"""Human-readable health: the one-line status (``demo``, systemd's STATUS=, ``top``) and the
``top`` table, from a ``<prefix>/health`` record (docs/topics.md).

Rules: quantities with SI prefixes (a 12 mN tip force reads ``12.0 mN``, not ``0.0 N``); a state
other than ``ok`` names its reason (the first problem of the first source or device that is not
ok, or its bus error); lines are cut to the width they are given, at a field boundary.
"""
from __future__ import annotations

import math
from typing import Any, Iterable

_PREFIXES = ((1e9, "G"), (1e6, "M"), (1e3, "k"), (1.0, ""), (1e-3, "m"), (1e-6, "µ"), (1e-9, "n"))


def si(value: float | None, unit: str, digits: int = 3) -> str:
    """``value`` with an SI prefix and ``digits`` significant digits: 0.0123 N → "12.3 mN"."""
    if value is None or not math.isfinite(value):
        return f"— {unit}"
    if value == 0.0:
        return f"0 {unit}"
    a = abs(value)
    for scale, p in _PREFIXES:
        if a >= scale * 0.9995:
            break
    x = float(f"{value / scale:.{digits}g}")            # rounded first: 0.99996 → 1.00
    decimals = max(0, digits - 1 - int(math.floor(math.log10(abs(x)))))
    return f"{x:.{decimals}f} {p}{unit}"


def reason(h: dict[str, Any]) -> str | None:
    """Why a health record is not ``ok``: "source: problem" of the first source, device or
    estimator that is not ok (None when everything is)."""
    for name, s in (h.get("sources") or {}).items():
        if s.get("state", "ok") == "ok":
            continue
        probs = list(s.get("problems") or [])
        for key in ("nodes", "devices", "channels"):
            for dev, d in (s.get(key) or {}).items():
                if isinstance(d, dict) and d.get("state", "ok") != "ok":
                    probs += [f"{dev}: {p}" for p in d.get("problems") or [d["state"]]]
        bus = s.get("bus") or {}
        if bus.get("state") not in (None, "up"):
            probs.insert(0, f"bus {bus.get('name')} {bus.get('state')}"
                         + (f" ({bus['last_error']})" if bus.get("last_error") else ""))
        if s.get("age_s") is None:
            probs.append("no data yet")
        return f"{name}: {probs[0] if probs else s.get('state')}"
    for name, e in (h.get("estimators") or {}).items():
        if e.get("state", "ok") != "ok":
            why = "errors" if e.get("errors") else "no valid step yet" if not e.get("steps") else e["state"]
            return f"{name}: {why}"
    return None


def _fields(h: dict[str, Any]) -> list[str]:
    state = h.get("state", "?")
    why = reason(h) if state != "ok" else None
    out = [state + (f" ({why})" if why else "")]
    for name, s in (h.get("sources") or {}).items():
        out.append(f"{name} {s.get('state', '?')} {s.get('rate_hz') or 0:.0f} Hz")
    c = h.get("cycle") or {}
    if c:
        out.append(f"cycle {c.get('rate_hz') or 0:.0f} Hz missed {c.get('missed', 0)}")
    for name, e in (h.get("estimators") or {}).items():
        if e.get("force_norm") is not None:
            pc = e.get("p_contact")
            out.append(f"{name} |F| {si(e['force_norm'], 'N')}" + (f" P_C {pc:.2f}" if pc is not None else ""))
    return out


def fit(fields: Iterable[str], width: int | None, sep: str = ", ") -> str:
    """Join ``fields``, dropping whole fields from the end (marked "…") to fit ``width``."""
    fields = list(fields)
    line = sep.join(fields)
    if width is None or len(line) <= width:
        return line
    while len(fields) > 1:
        fields.pop()
        line = sep.join(fields) + sep + "…"
        if len(line) <= width:
            return line
    return line[:max(width - 1, 1)] + "…"


def status_line(h: dict[str, Any], width: int | None = None) -> str:
    """One line: state (and why), sources' rates, the cycle, each estimator's |F| and P_C."""
    return fit(_fields(h), width)


def health_table(prefix: str, h: dict[str, Any] | None, age_s: float | None) -> list[str]:
    """``gatewayd top``'s rows for one daemon: a header line, then one row per source and
    estimator (state, rate, data age, the counters that count trouble)."""
    if h is None:
        return [f"{prefix}: no health received yet"]
    c = h.get("cycle") or {}
    stale = "" if age_s is None or age_s < 3.0 else f"  (last health {age_s:.0f} s ago)"
    why = reason(h)
    rows = [f"{prefix}  {h.get('state', '?').upper()}" + (f" — {why}" if why else "")
            + f"  cycle {c.get('rate_hz') or 0:.0f} Hz, missed {c.get('missed', 0)}, "
            f"up {h.get('uptime_s', 0):.0f} s{stale}"]
    rows.append(f"  {'name':18s} {'state':9s} {'rate':>9s} {'age':>9s}  trouble")
    for name, s in (h.get("sources") or {}).items():
        ctr = s.get("counters") or {}
        trouble = ", ".join(f"{k} {v}" for k, v in ctr.items()
                            if v and k not in ("frames", "samples", "scans", "replies", "missed_cycles"))
        rows.append(f"  {name:18s} {s.get('state', '?'):9s} {si(s.get('rate_hz'), 'Hz'):>9s} "
                    f"{si(s.get('age_s'), 's'):>9s}  {trouble or '—'}")
    for name, e in (h.get("estimators") or {}).items():
        pc = e.get("p_contact")
        rows.append(f"  {name:18s} {e.get('state', '?'):9s} {'':>9s} {'':>9s}  "
                    f"|F| {si(e.get('force_norm'), 'N')}" + (f", P_C {pc:.2f}" if pc is not None else "")
                    + (f", errors {e['errors']}" if e.get("errors") else ""))
    return rows
