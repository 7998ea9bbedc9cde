"""The human-readable health (gatewayd/status.py): SI prefixes, the reason for a state, widths."""
from __future__ import annotations

import pytest

from gatewayd.status import fit, health_table, reason, si, status_line


@pytest.mark.parametrize("v, unit, text", [
    (0.0123, "N", "12.3 mN"), (12.3, "N", "12.3 N"), (0.000456, "N", "456 µN"), (1000.0, "Hz", "1.00 kHz"),
    (999.96, "Hz", "1.00 kHz"), (0.0, "N", "0 N"), (-0.25, "N·m", "-250 mN·m"), (None, "s", "— s"),
    (float("inf"), "s", "— s"), (1.0, "s", "1.00 s")])
def test_si_prefixes(v, unit, text):
    assert si(v, unit) == text


HEALTH = {
    "t": 0.0, "state": "error", "uptime_s": 12.0,
    "sources": {
        "drives": {"state": "error", "rate_hz": 0.0, "age_s": None, "problems": [],
                   "nodes": {"joint3": {"state": "error", "problems": ["heartbeat lost"]},
                             "joint1": {"state": "ok", "problems": []}},
                   "bus": {"name": "can0", "state": "up", "last_error": None},
                   "counters": {"frames": 10, "bus_errors": 2, "missed_cycles": 0}},
        "tip": {"state": "ok", "rate_hz": 250.0, "age_s": 0.002, "counters": {"scans": 5}},
    },
    "cycle": {"rate_hz": 999.7, "missed": 3},
    "estimators": {"kf": {"state": "ok", "steps": 5, "errors": 0, "force_norm": 0.0123, "p_contact": 0.5}},
}


def test_a_non_ok_state_names_its_reason():
    assert reason(HEALTH) == "drives: joint3: heartbeat lost"
    line = status_line(HEALTH)
    assert line.startswith("error (drives: joint3: heartbeat lost), drives error 0 Hz")
    assert "kf |F| 12.3 mN P_C 0.50" in line          # not "|F| 0.0 N"
    ok = {**HEALTH, "state": "ok", "sources": {"tip": HEALTH["sources"]["tip"]}}
    assert reason(ok) is None and status_line(ok).startswith("ok, tip ok 250 Hz")
    down = {**HEALTH, "sources": {"drives": {**HEALTH["sources"]["drives"], "nodes": {},
                                             "bus": {"name": "can0", "state": "reconnecting",
                                                     "last_error": "No such device"}}}}
    assert reason(down) == "drives: bus can0 reconnecting (No such device)"


def test_lines_fit_their_width_at_field_boundaries():
    line = status_line(HEALTH, 60)
    assert len(line) <= 60 and line.endswith(", …") and line.startswith("error (drives: joint3")
    assert fit(["a" * 50], 20) == "a" * 19 + "…"
    assert fit(["ab", "cd"], None) == "ab, cd"


def test_top_table_rows():
    rows = health_table("gatewayd/arm7", HEALTH, 0.5)
    assert rows[0].startswith("gatewayd/arm7  ERROR — drives: joint3: heartbeat lost  cycle 1000 Hz, missed 3")
    drives = next(r for r in rows if r.strip().startswith("drives"))
    assert "bus_errors 2" in drives and "frames" not in drives
    assert any("|F| 12.3 mN, P_C 0.50" in r for r in rows)
    assert health_table("gatewayd/x", None, None) == ["gatewayd/x: no health received yet"]
    assert "(last health 9 s ago)" in health_table("gatewayd/arm7", HEALTH, 9.0)[0]
