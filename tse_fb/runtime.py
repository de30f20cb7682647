"""Process-level habits for the programs' control loops."""
from __future__ import annotations

import gc


def freeze_startup_objects() -> None:
    """Move everything allocated during start-up (numba, scipy, zenoh...: ~10^5 objects)
    out of the cyclic garbage collector's reach. Without it a full collection scans
    them all and stalls a loop for ~4 ms every few dozen cycles; with it the loop's
    own short-lived objects are all the collector sees. Call once, after warm-up."""
    gc.collect()
    gc.freeze()


SWITCH_INTERVAL_S = 1e-4
"""GIL hand-over interval for the control programs: a callback thread must not wait
Python's default 5 ms behind another thread of the same process."""


def realtime(priority: int = 0, log=print) -> bool:
    """Short GIL hand-overs, and with ``priority`` > 0 SCHED_FIFO for the calling thread and
    every thread it starts afterwards (so call it before opening zenoh). Returns whether
    SCHED_FIFO was granted; without root or CAP_SYS_NICE it falls back to normal scheduling."""
    import os
    import sys
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (PermissionError, OSError, AttributeError) as exc:
        log(f"realtime_priority = {priority} not granted ({exc}); normal scheduling")
        return False
