"""gatewayd.state: the validity rule (SPEC §5), per signal and per group, says the same."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

from gatewayd import state
from gatewayd.state import SignalGroup, is_fresh, sample_age


def test_one_rule_for_health_and_the_cycle():
    g = SignalGroup("joints", ("q",))
    g.add(["a", "b", "c", "d"], 0.005)
    g.freeze()
    now = 10.0
    g.stamp[:] = [-math.inf, now - 0.004, now - 0.006, now]        # never, young, too old, new
    g.ok[3] = False                                                # driver says no (heartbeat)
    per_signal = [is_fresh(sample_age(float(s), now), 0.005) for s in g.stamp]
    assert per_signal == [False, True, False, True]
    assert sample_age(-math.inf, now) is None
    np.testing.assert_array_equal(g.fresh(now), np.array(per_signal) & g.ok)
    assert g.summary(now) == g.summary_reference(now) == (False, now, 0b0010)


def test_the_compiled_summary_is_built_when_required():
    """GATEWAYD_REQUIRE_KERNELS=1 (CI): a missing gatewayd._state is a failure, not a skip."""
    if os.environ.get("GATEWAYD_REQUIRE_KERNELS", "").strip() not in ("", "0"):
        assert state._summary is not None, "GATEWAYD_REQUIRE_KERNELS=1 but gatewayd._state is missing"
    elif state._summary is None:
        pytest.skip("gatewayd._state not built")


@pytest.mark.skipif(state._summary is None, reason="the compiled summary is not built")
@pytest.mark.parametrize("n", [0, 1, 7, 64, 70])
def test_compiled_group_summary_equals_the_reference(n):
    """_state.summary against SignalGroup.summary_reference: random stamps (never measured,
    young, old, NaN), max ages and driver flags; the fresh and age arrays are left equal too."""
    rng = np.random.default_rng(n)
    g = SignalGroup("joints", ("q",))
    g.add([f"s{i}" for i in range(n)], 0.005)
    g.freeze()
    for k in range(300):
        now = 100.0 + k * 1e-3
        g.stamp[:] = now - rng.uniform(0, 0.01, n)
        g.stamp[rng.random(n) < 0.1] = -math.inf
        if k % 50 == 7 and n:
            g.stamp[rng.integers(n)] = math.nan
        g.max_age[:] = rng.choice([0.004, 0.005, math.inf], n)
        g.ok[:] = rng.random(n) > 0.1
        c = g.summary(now)
        age_c, fresh_c = g._age.copy(), g._fresh.copy()
        r = g.summary_reference(now)
        assert c[0] == r[0] and c[2] == r[2] and type(c[2]) is int
        assert c[1] == r[1] or (math.isnan(c[1]) and math.isnan(r[1]))
        np.testing.assert_array_equal(age_c, g._age)
        np.testing.assert_array_equal(fresh_c, g._fresh)


def test_health_builder_takes_the_worst_state():
    from gatewayd.drivers.base import HealthBuilder
    hb = HealthBuilder()
    hb.node("a", [], frames=3)
    assert hb.build({})["state"] == "ok"
    hb.node("b", [], ["2 gratings without a peak"])
    assert hb.state == "degraded" and hb.nodes["b"]["problems"] == ["2 gratings without a peak"]
    hb.node("c", ["stale"], degraded=True)
    hb.degraded("setup warning")
    h = hb.build({"frames": 3}, nodes_key="devices", port={"state": "up"})
    assert h["state"] == "error" and h["devices"]["c"]["state"] == "error"
    assert h["devices"]["a"] == {"state": "ok", "problems": [], "frames": 3}
    assert h["problems"] == ["setup warning"] and h["port"] == {"state": "up"} and h["counters"] == {"frames": 3}


def test_blocks_are_typed_by_their_group():
    import pytest
    from gatewayd.state import StateStore
    from gatewayd.drivers.base import SignalSpec
    store = StateStore()
    a, = store.blocks_for([SignalSpec("joints", ["j1", "j2"], ("q", "dq", "tau", "current"), 0.005)])
    b, = store.blocks_for([SignalSpec("joints", ["j3"], ("q", "dq", "tau", "current"), 0.005)])
    store.freeze()
    b.q[:] = [1.5]
    assert store.groups["joints"].values["q"][2] == 1.5 and b.field("q") is not None
    assert a.names == ["j1", "j2"] and b.names == ["j3"] and a.dq.shape == (2,)
    with pytest.raises(AttributeError, match="no field 'p'"):
        _ = a.p
    with pytest.raises(KeyError, match="no field 'p'"):
        a.field("p")
