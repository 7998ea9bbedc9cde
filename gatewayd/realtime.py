"""Real-time helpers of the daemon's hot threads (receive loops, cycle timer)."""
from __future__ import annotations

import logging
import os

log = logging.getLogger("gatewayd.realtime")


def set_realtime(priority: int | None) -> None:
    """SCHED_FIFO for the calling thread (Linux: pid 0 is the thread); needs LimitRTPRIO=."""
    if not priority:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as e:
        log.warning("realtime priority %s not set: %s (LimitRTPRIO= in the unit?)", priority, e)
