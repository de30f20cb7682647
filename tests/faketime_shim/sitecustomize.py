"""Loaded only in the netns lab's programs that run under libfaketime (tests/netlab.py): libfaketime
0.9 fails clock_nanosleep with EINVAL when the monotonic clock is left real, and Python's
time.sleep uses it; sleep by select instead (same precision)."""
import select
import time


def _sleep(seconds):
    if seconds < 0:
        raise ValueError("sleep length must be non-negative")
    end = time.monotonic() + seconds
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return
        select.select([], [], [], left)


time.sleep = _sleep

# The kernel's receive timestamps (SO_TIMESTAMPNS) are on the real clock, which libfaketime
# does not shift: the mocap bridge must stamp arrivals with the (faked) host clock instead,
# as a PC whose clock really is off would.
try:
    import bridges.natnet_client as _natnet
    _natnet.SO_TIMESTAMPNS = None
except ImportError:
    pass
