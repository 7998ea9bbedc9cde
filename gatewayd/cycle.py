"""When a cycle runs.

A cycle opens at a SYNC (or, on buses without SYNC, at the first cycle input after the previous
cycle) and fires as soon as every cycle input (e.g. each drive's type-1 TPDO) has arrived, in the
thread that delivered the last one — the lowest-latency path. If inputs are missing at the
configured deadline after the cycle opened, it fires anyway (the missing inputs show up as stale
and the cycle is counted as missed). When no cycle opens at all (the bus went quiet), idle cycles
fire at ``idle_rate_hz`` so that consumers see invalid samples instead of silence.

The trigger is clock-agnostic: live operation calls :meth:`poll` from a timer thread with wall
time, replay calls it with log time.
"""
from __future__ import annotations

import threading
from typing import Callable


class CycleTrigger:
    def __init__(self, n_inputs: int, run: Callable[[float, bool], None], *, period_s: float,
                 deadline_s: float, idle_rate_hz: float, clock: Callable[[], float] | None = None):
        if n_inputs > 63:
            raise ValueError("at most 63 cycle inputs")
        self.full = (1 << n_inputs) - 1
        self.mask = 0
        self._run = run                     # run(t_newest_input, complete)
        # the deadline counts from when the opening frame was PROCESSED (clock), not from its
        # receive timestamp: a receive thread that is behind must not see its backlog as late
        self._clock = clock
        self.period_s = period_s
        self.deadline_s = deadline_s
        self.idle_period_s = 1.0 / idle_rate_hz
        self._lock = threading.Lock()
        self.opened_at: float | None = None  # time the open cycle started (SYNC or first input)
        self._sync_opened = False            # a SYNC has been seen for the open cycle
        self._first_input_t = float("inf")   # receive time of the input that opened it (no SYNC)
        self.last_input_t = float("-inf")
        self.last_fire_t = float("-inf")     # clock time of the last fire
        self.sync_count = 0
        self.cycles = 0
        self.missed = 0
        self.idle = 0
        self.late_syncs = 0                  # SYNC / repeated input while the cycle was incomplete

    # -- called from receive threads -------------------------------------------------------
    def sync(self, t: float) -> None:
        self.sync_count += 1
        if self.mask and self.mask != self.full and self.opened_at is not None:
            if not self._sync_opened and self._first_input_t >= t:
                # inputs opened this cycle before its SYNC was processed, and every one of them
                # was received after it: another bus's frames handed on ahead of the SYNC bus's
                # (SYNC producers on several buses send together). They belong to this SYNC's
                # round; the deadline keeps counting from the first of them
                self._sync_opened = True
                return
            # previous cycle incomplete when the next SYNC came: fire it as missed
            self.late_syncs += 1
            self._fire(self.last_input_t, False, t)
        self._sync_opened = True
        self.opened_at = self._clock() if self._clock else t

    def mark(self, bit: int, t: float) -> None:
        b = 1 << bit
        if self.mask & b and self.mask != self.full:
            # this input again before the cycle completed: the next round has begun (a source
            # without SYNC, or a SYNC we do not see) — the open cycle is missed
            self.late_syncs += 1
            self._fire(self.last_input_t, False, t)
        with self._lock:                 # the deadline thread clears the mask under this lock
            if self.mask == 0 and self.opened_at is None:
                self.opened_at = self._clock() if self._clock else t
                self._first_input_t = t
            self.mask |= b
            if t > self.last_input_t:
                self.last_input_t = t
            complete = self.mask == self.full
        if complete:
            self._fire(t, True, t)

    # -- called from a timer (live) or the log feeder (replay) -----------------------------
    def poll(self, now: float) -> None:
        opened = self.opened_at
        if self.mask:
            if opened is not None and now - opened >= self.deadline_s:
                self._fire(self.last_input_t, False, now)
        elif now - self.last_fire_t >= self.idle_period_s:
            # no input at all for an idle period (with or without SYNCs on the bus)
            self._fire(self.last_input_t, False, now, idle=True)

    def next_deadline(self, now: float) -> float:
        """Clock time at which :meth:`poll` next has something to do."""
        if self.mask and self.opened_at is not None:
            return self.opened_at + self.deadline_s
        return self.last_fire_t + self.idle_period_s

    def _fire(self, t_input: float, complete: bool, now: float, idle: bool = False) -> None:
        with self._lock:
            if complete and self.mask != self.full:
                return                      # someone else fired this cycle already
            self.mask = 0
            if not idle:
                self.opened_at = None
                self._sync_opened = False
            self.last_fire_t = now
            self.cycles += 1
            if idle:
                self.idle += 1
            elif not complete:
                self.missed += 1
            self._run(t_input, complete)


class TimerThread:
    """Polls a trigger at its deadlines with wall time; ticks a heartbeat every loop."""

    def __init__(self, trigger: CycleTrigger, clock: Callable[[], float], tick: Callable[[], None],
                 rt_priority: int | None = None):
        self.rt_priority = rt_priority
        self.trigger = trigger
        self.clock = clock
        self.tick = tick
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="gatewayd-cycle", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)

    def _loop(self) -> None:
        from .realtime import set_realtime
        set_realtime(self.rt_priority)
        trig = self.trigger
        while not self._stop.is_set():
            now = self.clock()
            trig.poll(now)
            self.tick()
            wait = trig.next_deadline(self.clock()) - self.clock()
            # never sleep longer than 50 ms so that the heartbeat keeps ticking. The receive path
            # itself ends an incomplete cycle at the next SYNC or repeated input, so this thread
            # does not wake per cycle (a wake-up per cycle costs the receive thread the GIL)
            self._stop.wait(min(max(wait, 2e-4), 0.05))
