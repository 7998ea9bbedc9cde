"""gatewayd.supervision: reconnect backoff and the fixed-rate ticker, in explicit time."""
from __future__ import annotations

import threading

import pytest

from gatewayd.supervision import Backoff, Ticker


def test_backoff_doubles_to_its_cap_and_resets():
    b = Backoff(0.05, 0.3)
    assert [b.failed() for _ in range(5)] == [0.05, 0.1, 0.2, 0.3, 0.3]
    b.reset()
    assert b.failed() == 0.05
    with pytest.raises(ValueError):
        Backoff(0.5, 0.1)


class _Clock:
    def __init__(self):
        self.t = 100.0
        self.waits: list[float] = []

    def __call__(self):
        return self.t


class _Stop(threading.Event):
    """wait() advances the fake clock instead of sleeping."""

    def __init__(self, clock):
        super().__init__()
        self.clock = clock

    def wait(self, timeout=None):
        self.clock.waits.append(timeout)
        self.clock.t += timeout
        return self.is_set()


def test_ticker_keeps_absolute_deadlines_and_does_not_burst():
    c = _Clock()
    stop = _Stop(c)
    tk = Ticker(0.1, max_lag=1.0, clock=c)
    c.t += 0.03                       # 30 ms of work: waits the 70 ms left, no drift
    tk.wait(stop)
    assert c.waits[-1] == pytest.approx(0.07) and c.t == pytest.approx(100.1)
    c.t += 0.15                       # a round 50 ms past its deadline: overrun, catch up
    tk.wait(stop)
    assert tk.overruns == 1 and tk.next_t == pytest.approx(100.2)
    tk.wait(stop)                     # the next deadline is still on the grid
    assert c.t == pytest.approx(100.3)
    c.t += 1.0                        # a stall of 10 periods: start over from now
    tk.wait(stop)
    assert tk.overruns == 2 and tk.next_t == pytest.approx(c.t)
    stop.set()
    assert tk.wait(stop) is True


def test_supervise_books_each_end_and_backs_off():
    from gatewayd.supervision import supervise
    c = _Clock()
    stop = _Stop(c)
    ends: list = []
    runs = iter([OSError("refused"), OSError("refused"), None, KeyError("bug"), "stop"])

    def session():
        r = next(runs)
        if r == "stop":
            stop.set()
            return
        if r is not None:
            raise r

    def on_end(e):
        ends.append(type(e).__name__ if e else None)
        return e is None                       # a session that returned had worked
    supervise(stop, session, Backoff(0.1, 1.0), on_end)
    assert ends == ["OSError", "OSError", None, "KeyError"]     # a bug ends only its session
    assert c.waits == [0.1, 0.2, 0.1, 0.2]                      # reset after the good session
