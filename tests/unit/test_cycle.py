"""The cycle trigger: complete cycles, deadlines, idle cycles, late SYNC — in explicit time."""
from __future__ import annotations

from gatewayd.cycle import CycleTrigger


def make(n=3):
    fired = []
    trig = CycleTrigger(n, lambda t, complete: fired.append((t, complete)), period_s=1e-3,
                        deadline_s=0.9e-3, idle_rate_hz=10)
    return trig, fired


def test_fires_once_when_all_inputs_arrived():
    trig, fired = make()
    trig.sync(0.0)
    trig.mark(0, 0.0001)
    trig.mark(2, 0.0002)
    assert fired == []
    trig.mark(1, 0.0003)
    assert fired == [(0.0003, True)]
    trig.poll(0.0009)            # nothing left to fire
    assert len(fired) == 1 and trig.missed == 0


def test_deadline_fires_incomplete_cycle_as_missed():
    trig, fired = make()
    trig.sync(0.0)
    trig.mark(0, 0.0001)
    trig.poll(0.0005)
    assert fired == []
    trig.poll(0.00091)
    assert fired == [(0.0001, False)] and trig.missed == 1


def test_next_sync_fires_incomplete_cycle():
    trig, fired = make()
    trig.sync(0.0)
    trig.mark(0, 0.0001)
    trig.sync(0.0010)
    assert fired == [(0.0001, False)] and trig.late_syncs == 1


def test_inputs_of_another_bus_ahead_of_the_sync_are_not_a_missed_cycle():
    # two buses, SYNC on the first: the second bus's thread hands on its TPDOs (bits 1, 2) of the
    # round before the first bus's thread has processed that round's SYNC
    trig, fired = make()
    for k in range(5):
        t = k * 1e-3
        trig.mark(1, t + 1e-5)
        trig.mark(2, t + 2e-5)
        trig.sync(t)
        trig.mark(0, t + 3e-5)
    assert fired == [(k * 1e-3 + 3e-5, True) for k in range(5)]
    assert trig.missed == 0 and trig.late_syncs == 0
    # inputs received BEFORE the SYNC (late ones of the previous round, after its deadline
    # fired) are not this round's: the SYNC fires them as missed
    trig.sync(0.008)
    trig.mark(0, 0.0081)
    trig.poll(0.008 + 0.00091)                # deadline: fired missed with input 0 only
    assert fired[-1] == (0.0081, False)
    trig.mark(1, 0.00892)
    trig.mark(2, 0.00893)                     # late inputs of the 0.008 round
    trig.sync(0.009)
    assert fired[-1] == (0.00893, False) and trig.late_syncs == 1
    trig.mark(0, 0.00901)
    trig.mark(1, 0.00902)
    trig.mark(2, 0.00903)
    assert fired[-1] == (0.00903, True)
    # a cycle the SYNC opened and that is still incomplete at the next SYNC is still missed
    trig.sync(0.010)
    trig.mark(1, 0.01001)
    trig.sync(0.011)
    assert fired[-1] == (0.01001, False) and trig.late_syncs == 2


def test_idle_cycles_when_silent():
    trig, fired = make()
    for k in range(1, 101):
        trig.poll(0.05 + k * 0.01)       # the timer polls often; idle cycles come at 10 Hz
    assert 9 <= trig.idle <= 11 and all(not c for _, c in fired)
    # SYNCs that bring no inputs at all (drives silent, SYNC producer alive) still give idle cycles
    n = trig.idle
    for k in range(100):
        trig.sync(2.0 + k * 1e-3)
        trig.poll(2.0 + k * 1e-3 + 5e-4)
    assert trig.idle == n + 1          # one at 2.0 (silent since 1.05), none again before 2.1
    for k in range(100, 300):
        trig.sync(2.0 + k * 1e-3)
        trig.poll(2.0 + k * 1e-3 + 5e-4)
    assert trig.idle == n + 3


def test_without_sync_first_input_opens_the_cycle():
    trig, fired = make(2)
    trig.mark(1, 5.0)
    trig.mark(0, 5.0002)
    assert fired == [(5.0002, True)]
    trig.mark(0, 5.001)
    trig.poll(5.001 + 0.00091)
    assert fired[-1] == (5.001, False)
