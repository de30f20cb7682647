"""Benchmark of the drives' own reaction to a dead drive process (heartbeat consumer 0x1016, 0x6007).

For each repeat: a python-can-remote CAN server, ``tse-fb sim-drives`` and ``tse-fb drives``
(``backend = "can"``, ``can_interface = "remote"``) as processes on loopback; the drives are
enabled and moving under commands, the drive process is killed with SIGKILL, and the time from
the kill to the first SDO reading of every drive showing Quick Stop Active (or Switch On
Disabled) at velocity 0 is measured (tests/test_heartbeat.py, ``kill_master_and_time_quick_stop``).
Stated bound: 3 x master_heartbeat_s after the master's last heartbeat, plus the ramp.

Usage::

    python benchmarks/bench_heartbeat.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from test_heartbeat import MASTER_HB_S, QUICK_STOP_DONE_S, kill_master_and_time_quick_stop  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    times = []
    for k in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            t = kill_master_and_time_quick_stop(Path(tmp))
        times.append(t)
        print(f"repeat {k + 1}: kill -9 -> all six quick-stopped and standing {t * 1e3:.1f} ms", flush=True)
    a = np.asarray(times) * 1e3
    print(f"master_heartbeat_s {MASTER_HB_S:g} (drives' consumer time {3 * MASTER_HB_S * 1e3:.0f} ms): "
          f"kill -9 -> quick stop, n={a.size}: min {a.min():.1f} ms, median {np.median(a):.1f} ms, "
          f"max {a.max():.1f} ms (bound {QUICK_STOP_DONE_S * 1e3:.0f} ms)")
    return 0 if a.max() <= QUICK_STOP_DONE_S * 1e3 else 1


if __name__ == "__main__":
    sys.exit(main())
