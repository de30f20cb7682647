"""Cost of the recorder's write per message, at the experiment's mix of messages.

Writes ``--seconds`` of an experiment's traffic (mocap markers at 360 Hz; drive
state, drive command, estimate and control status at 100 Hz each, realistic
payloads) through :class:`tse_fb.recorder.McapLog` as fast as it goes, and
times each write (wall clock, so a busy machine's preemption is in the tail).
Prints the cost per message and the share of one core that recording at the
experiment's rates takes.

    python benchmarks/bench_recorder.py [--seconds 60] [--repeat 3]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tse_fb import messages as m  # noqa: E402
from tse_fb.recorder import McapLog  # noqa: E402

PREFIX = "tse/tse1"
MOCAP_HZ, OTHERS_HZ = 360, 100


def traffic(seconds: float) -> list[tuple[str, bytes]]:
    """(key, payload) in the order a run publishes them."""
    six = (0.001, 0.0, 0.25, 0.0, 0.0, 0.0)
    now = m.now_ns()
    other = {
        "drives/state": m.DriveState(seq=0, stamp_ns=now, q_m=six, qdot_m_s=six, cia402_state=("operation enabled",) * 6,
                                     fault_codes=(0,) * 6, enabled=True, q_demand_m=six),
        "drives/command": m.DriveCommand(seq=0, stamp_ns=now, q_target_m=six, sender="controller"),
        "estimate": m.PoseEstimate(seq=0, stamp_ns=now, pose=(0, 0, 1.17, 0, 0, 0), cov_pose=(1e-9,) * 36, status="ok"),
        "control/status": m.ControlStatus(seq=0, stamp_ns=now, mode="closed-loop", target_pose=(0, 0, 1.17, 0, 0, 0),
                                          error_pose=(0,) * 6, kp=(0.5,) * 6, ki=(0.1,) * 6),
    }
    markers = m.encode(m.MarkerFrame(seq=0, stamp_ns=now, frame_number=0, valid=(True, True, True),
                                     markers_base_m=((0.1, 0.0, 1.1), (-0.05, 0.087, 1.1), (-0.05, -0.087, 1.1))))
    other_bytes = {k: m.encode(v) for k, v in other.items()}
    out, sent_other = [], 0
    for tick in range(int(seconds * MOCAP_HZ)):
        out.append((f"{PREFIX}/mocap/markers", markers))
        while sent_other / OTHERS_HZ <= tick / MOCAP_HZ:
            out.extend((f"{PREFIX}/{k}", b) for k, b in other_bytes.items())
            sent_other += 1
    return out


def run(msgs: list[tuple[str, bytes]], path: Path) -> np.ndarray:
    """The wall time of each write (us)."""
    log = McapLog(path, PREFIX)
    cost = np.empty(len(msgs))
    clock = time.perf_counter_ns
    for i, (key, data) in enumerate(msgs):
        t = clock()
        log.write(key, data)
        cost[i] = clock() - t
    log.close()
    return cost / 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="seconds of traffic per repeat")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    msgs = traffic(args.seconds)
    rate_hz = len(msgs) / args.seconds
    print(f"{len(msgs)} messages ({args.seconds:g} s at {rate_hz:.0f} msg/s), mean payload "
          f"{np.mean([len(d) for _, d in msgs]):.0f} B")
    print(f"{'repeat':>6} {'mean us':>8} {'p50 us':>7} {'p99 us':>7} {'max msg/s':>10} {'core share at run rates':>24}")
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):
            us = run(msgs, Path(tmp) / "bench.mcap")
            print(f"{r:>6} {us.mean():8.2f} {np.percentile(us, 50):7.2f} {np.percentile(us, 99):7.2f} "
                  f"{1e6 / us.mean():10.0f} {rate_hz * us.mean() / 1e6:23.2%}")


if __name__ == "__main__":
    main()
