"""Real-time and process helpers: SCHED_FIFO for the daemon's hot threads (receive loops, cycle
timer); children that die with their parent (the demo's simulator, the benchmarks' pairs)."""
from __future__ import annotations

import ctypes
import logging
import os
import signal

log = logging.getLogger("gatewayd.realtime")


def set_realtime(priority: int | None) -> None:
    """SCHED_FIFO for the calling thread (Linux: pid 0 is the thread); needs LimitRTPRIO=."""
    if not priority:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as e:
        log.warning("realtime priority %s not set: %s (LimitRTPRIO= in the unit?)", priority, e)


def die_with_parent() -> None:
    """In a child between fork and exec (``preexec_fn``): SIGTERM when the parent dies
    (Linux PR_SET_PDEATHSIG); a no-op where prctl is not there."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
