"""The two loops every supervised source repeats, written once: reconnect with backoff
(``supervise``, ``Backoff``), and a fixed-rate loop on absolute deadlines (``Ticker``).

Part of the plugin API (drivers and emulators import it; see docs/plugins.md).

``Backoff`` — waits between reconnection tries: ``min_s``, doubling after each failure up to
``max_s``, back to ``min_s`` once the link worked. ``Ticker`` — the next deadline of a loop
that runs at a fixed period: deadlines are absolute (``start + k·period``), so the rate does
not drift with the work per round; a loop that fell more than ``max_lag`` periods behind (a
stall, time-outs) starts over from now instead of bursting to catch up, and counts an overrun
whenever a round ended past its deadline.
"""
from __future__ import annotations

import threading
import time
from typing import Callable


class Backoff:
    def __init__(self, min_s: float = 0.05, max_s: float = 2.0):
        if not 0 < min_s <= max_s:
            raise ValueError("backoff needs 0 < min_s <= max_s")
        self.min_s, self.max_s = float(min_s), float(max_s)
        self.delay = self.min_s            # what the next failure waits

    def failed(self) -> float:
        """The wait after a failure (then the next one is twice as long, at most max_s)."""
        d = self.delay
        self.delay = min(d * 2.0, self.max_s)
        return d

    def reset(self) -> None:
        """The link worked: the next failure waits min_s again."""
        self.delay = self.min_s


def supervise(stop: threading.Event, session: Callable[[], None], backoff: Backoff,
              on_end: Callable[[BaseException | None], bool]) -> None:
    """The reconnect loop of a supervised link, until ``stop``: run ``session()`` (connect, then
    serve until the link fails: it raises, or returns when ``stop`` is set); then
    ``on_end(error)`` books the outcome (counters, log, state) and says whether the link had
    worked (True: the next wait starts again at ``backoff.min_s``); wait the backoff; again.
    Any exception ends only the session, never the loop (a bug must not kill the thread)."""
    while not stop.is_set():
        err: BaseException | None = None
        try:
            session()
        except Exception as e:
            err = e
        if stop.is_set():
            break
        if on_end(err):
            backoff.reset()
        if stop.wait(backoff.failed()):
            break


class Ticker:
    def __init__(self, period_s: float, *, max_lag: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        if not period_s > 0:
            raise ValueError("period_s must be > 0")
        self.period_s = float(period_s)
        self.max_lag = float(max_lag)
        self._clock = clock
        self.next_t = clock()
        self.overruns = 0

    def restart(self) -> None:
        """Deadlines from now on (after a pause or a reconnection)."""
        self.next_t = self._clock()

    def wait(self, stop: threading.Event) -> bool:
        """Wait for the next deadline; True when ``stop`` was set (the loop should end)."""
        self.next_t += self.period_s
        delay = self.next_t - self._clock()
        if delay > 0:
            return stop.wait(delay)
        self.overruns += 1
        if delay < -self.max_lag * self.period_s:     # far behind: do not burst
            self.next_t = self._clock()
        return stop.is_set()
