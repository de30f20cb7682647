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
