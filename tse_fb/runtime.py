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


def short_gil_handover(interval_s: float = SWITCH_INTERVAL_S) -> None:
    import sys
    sys.setswitchinterval(interval_s)


def realtime_priority(priority: int, *, whole_process: bool = False, log=print, hint: str = "") -> bool:
    """SCHED_FIFO at ``priority`` (1-99) for the calling thread and the threads it starts
    afterwards, or with ``whole_process`` for every thread the process has now (zenoh's,
    python-can's) and those started later: they inherit the policy.

    Returns whether it was granted. Without root, CAP_SYS_NICE or an rtprio limit it logs
    one line (with ``hint``) and the caller runs at normal priority; ``priority`` <= 0: off."""
    import os
    if priority <= 0:
        return False
    try:
        tids = [0]
        if whole_process:
            try:
                tids = [int(t) for t in os.listdir("/proc/self/task")]
            except OSError:
                pass
        for tid in tids:   # on Linux 0 and a task id name one thread, not the process
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            except ProcessLookupError:
                pass       # that thread ended since the listing
        return True
    except (PermissionError, OSError, AttributeError) as exc:
        log(f"realtime_priority = {priority} not granted ({exc}); normal scheduling "
            f"(allow it with rtprio in /etc/security/limits.conf){hint}")
        return False


def realtime(priority: int = 0, log=print) -> bool:
    """Short GIL hand-overs, and with ``priority`` > 0 SCHED_FIFO for the calling thread and
    every thread it starts afterwards (so call it before opening zenoh)."""
    short_gil_handover()
    return realtime_priority(priority, log=log)
