"""gatewayd.state: the validity rule (SPEC §5), per signal and per group, says the same."""
from __future__ import annotations

import math

import numpy as np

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
