"""Fuzzing that stays: the CiA 402 receive path with the estimators behind it, the YAML loader,
and the replay reader (the trust-boundary issue). Each suite runs a few hundred examples in
`make test`; `make fuzz` runs them long (GATEWAYD_FUZZ_EXAMPLES, default here 150).

What must hold for every input: nothing escapes as an exception (handlers that raise are caught
and counted by the transport, so the suites assert those counters stay 0: an escape is a
failure here, not a count); bad input is counted (malformed, implausible, bad_records) or
refused as a ConfigError with FILE:LINE; every published sample decodes, and one published as
valid carries finite numbers.
"""
from __future__ import annotations

import math
import os
import string
from pathlib import Path

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import CONFIG
from gatewayd import codec
from gatewayd.errors import ConfigError
from gatewayd.replay import _LogClock, feed_log
from gatewayd.runtime import Runtime
from gatewayd.settings import load_settings

FUZZ = settings(max_examples=int(os.environ.get("GATEWAYD_FUZZ_EXAMPLES", "150")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

_ARM7 = load_settings(CONFIG / "arm7.yaml")
# the ids the arm7 drives use (SYNC, TPDO1/2, heartbeats, EMCY), and any other
_IDS = [0x080] + [0x180 + n for n in range(1, 8)] + [0x280 + n for n in range(1, 5)] + \
       [0x700 + n for n in range(1, 8)] + [0x080 + n for n in range(1, 8)]
frames = st.lists(st.tuples(st.one_of(st.sampled_from(_IDS), st.integers(0, 0x7FF)),
                            st.binary(max_size=8), st.floats(0.0, 0.004)), max_size=300)


class _Rig:
    """A live=False runtime of config/arm7.yaml (estimators included) and what it publishes."""

    def __init__(self):
        self.clock = _LogClock()
        self.published: list[tuple[str, str, bytes]] = []
        self.rt = Runtime(_ARM7, session=None, clock=self.clock, live=False,
                          sink=lambda k, e, p: self.published.append((k, e, p)))
        self.rt.start()
        self.bus = next(iter(self.rt.buses.values()))
        self.t = 1.8e9


_RIG: list[_Rig] = []


def _rig() -> _Rig:
    if not _RIG:
        _RIG.append(_Rig())
    return _RIG[0]


def _check_published(published):
    for key, enc, payload in published:
        body = codec.decode(enc, payload)
        if body.get("valid"):
            for name in ("q", "dq", "tau", "force", "torque"):
                v = body.get(name)
                if v is not None:
                    assert all(math.isfinite(x) for x in v), (key, name, v)


@FUZZ
@given(frames=frames)
def test_cia402_receive_path_with_estimators(frames):
    r = _rig()
    r.published.clear()
    errors0 = r.bus.bus_errors, r.rt.cycle_errors, sum(s["errors"] for s in r.rt.est_stats.values())
    for aid, data, dt in frames:
        r.t += dt
        r.clock.now = r.t
        r.rt.trigger.poll(r.t)
        r.bus.dispatch(can.Message(arbitration_id=aid, data=data, timestamp=r.t, is_extended_id=False))
    r.t += 0.01
    r.clock.now = r.t
    r.rt.trigger.poll(r.t)
    assert (r.bus.bus_errors, r.rt.cycle_errors,
            sum(s["errors"] for s in r.rt.est_stats.values())) == errors0, "an exception escaped"
    _check_published(r.published)
    h = r.rt.health(r.t)
    assert h["sources"]["drives"]["counters"]["malformed"] >= 0


i32 = st.integers(-2**31, 2**31 - 1)
rounds = st.lists(st.tuples(st.lists(st.integers(-3, 3), min_size=7, max_size=7),
                            st.lists(i32, min_size=7, max_size=7)), min_size=1, max_size=60)


@FUZZ
@given(base=st.lists(i32, min_size=7, max_size=7), rounds=rounds)
def test_well_formed_rounds_with_extreme_values(base, rounds):
    """Complete SYNC rounds whose positions move by a few counts (plausible, so valid) and whose
    currents are anything an i32 holds: the estimators run on them and what they publish as
    valid is finite."""
    import struct
    r = _rig()
    r.published.clear()
    errors0 = r.bus.bus_errors, r.rt.cycle_errors, sum(s["errors"] for s in r.rt.est_stats.values())
    pos = list(base)
    for steps, currents in rounds:
        r.t += 1e-3
        r.clock.now = r.t
        r.rt.trigger.poll(r.t)
        r.bus.dispatch(can.Message(arbitration_id=0x080, data=b"", timestamp=r.t, is_extended_id=False))
        for n in range(7):
            pos[n] = max(-2**31, min(2**31 - 1, pos[n] + steps[n]))
            if n < 4:        # EPOS4: position i32 + current i32 (mA)
                data = struct.pack("<ii", pos[n], currents[n])
            else:            # Elmo: position i32 + current i16 (‰ of rated) + statusword
                data = struct.pack("<ihH", pos[n], max(-2**15, min(2**15 - 1, currents[n])), 0x0637)
            r.bus.dispatch(can.Message(arbitration_id=0x181 + n, data=data, timestamp=r.t + 1e-5 * (n + 1),
                                       is_extended_id=False))
        for n in range(7):   # heartbeats: operational
            r.bus.dispatch(can.Message(arbitration_id=0x701 + n, data=b"\x05", timestamp=r.t + 2e-4,
                                       is_extended_id=False))
    assert (r.bus.bus_errors, r.rt.cycle_errors,
            sum(s["errors"] for s in r.rt.est_stats.values())) == errors0, "an exception escaped"
    _check_published(r.published)


_YAML = (CONFIG / "arm7.yaml").read_text().splitlines()
line_edit = st.tuples(st.integers(0, len(_YAML) - 1), st.sampled_from(["replace", "delete", "dup", "indent"]),
                      st.text(string.printable, max_size=40))


@FUZZ
@given(edits=st.lists(line_edit, min_size=1, max_size=4))
def test_yaml_loader_refuses_with_a_location(tmp_path_factory, edits):
    lines = list(_YAML)
    for i, op, text in edits:
        i %= len(lines)
        if op == "replace":
            lines[i] = text
        elif op == "delete" and len(lines) > 1:
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        else:
            lines[i] = "  " + lines[i]
    d = tmp_path_factory.mktemp("yaml")
    p = d / "cfg.yaml"
    p.write_text("\n".join(lines) + "\n")
    try:
        load_settings(p)
    except ConfigError as e:
        first = str(e).splitlines()[0]
        assert first.startswith(f"{p}:"), first          # FILE:LINE: message
        assert first.split(":")[1].isdigit(), first


@FUZZ
@given(text=st.text(string.printable, max_size=400))
def test_yaml_loader_on_any_text(tmp_path_factory, text):
    p = tmp_path_factory.mktemp("yaml") / "any.yaml"
    p.write_text(text)
    try:
        load_settings(p)
    except ConfigError:
        pass


_real = [l for l in (Path(__file__).parents[1] / "data" / "arm7_short.log").read_text().splitlines()[:400]]
record = st.one_of(
    st.sampled_from(_real),
    st.text(string.printable, max_size=60),
    st.builds(lambda t, i, d: f"({t}) can0 {i:03X}#{d.hex().upper()}",
              st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 2**70)),
              st.integers(0, 0x7FF), st.binary(max_size=10)))


@FUZZ
@given(records=st.lists(record, max_size=120))
def test_replay_reader_counts_what_it_cannot_use(tmp_path_factory, records):
    p = tmp_path_factory.mktemp("log") / "fuzz.log"
    p.write_text("\n".join(records) + "\n")
    clock = _LogClock()
    published: list = []
    rt = Runtime(_ARM7, session=None, clock=clock, live=False, sink=lambda k, e, b: published.append((k, e, b)))
    try:
        stats = feed_log(rt, clock, str(p))
    finally:
        rt.stop()
    with open(p) as f:                                   # (\r in a record is a line break too)
        n_lines = len(f.readlines())
    assert stats["records"] + stats["bad_records"] <= n_lines
    bus = next(iter(rt.buses.values()))
    assert bus.bus_errors == 0 and rt.cycle_errors == 0, "an exception escaped"
    _check_published(published)


@pytest.fixture(autouse=True, scope="module")
def _stop_rig():
    yield
    for r in _RIG:
        r.rt.stop()
