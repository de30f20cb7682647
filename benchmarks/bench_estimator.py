"""Per-call cost of the pose filter on this machine.

Runs the realistic simulated scenario (true geometry L +0.5 %, encoder lead and
zero errors, paper jogs, 0.3 mm marker noise, 20 ms mocap latency) through a
:class:`~estimators.pose_filter.PoseFilter` and times each call with
``time.perf_counter_ns`` (wall clock; on a busy machine its tail includes
preemption, so the per-frame sum is also given in thread CPU time):
``on_drive_state``, ``on_markers`` (normal frames,
frames with a stray marker that take the leave-one-out path, and frames with
one or two markers missing), ``estimate`` and ``to_message``, and what the
controller pays per frame (on_markers, then estimate, then to_message, which
reuses the forward kinematics that estimate cached).

``--kind`` picks the filter core (``ekf``, ``ukf`` or ``both``, one after the other).

    python benchmarks/bench_estimator.py [--kind ekf|ukf|both] [--rate 360] [--seconds 4.5] [--repeat 3]
"""
from __future__ import annotations

import argparse
import dataclasses
import gc
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimators import sim  # noqa: E402
from estimators.pose_filter import EstimatorConfig, PoseFilter  # noqa: E402
from tse_fb.geometry import Geometry  # noqa: E402


PER_FRAME = "per frame (on_markers, estimate, to_message)"
PER_FRAME_CPU = "  the same, thread CPU time (no preemption)"


def stats(us: list[float]) -> str:
    a = np.asarray(us)
    return (f"n {a.size:6d}  p50 {np.median(a):7.1f} us  p99 {np.percentile(a, 99):7.1f} us  "
            f"max {a.max():8.1f} us")


def run(rate_hz: float, seconds: float, seed: int, core: str = "ekf") -> dict[str, list[float]]:
    geom = Geometry.reference()
    true_geom = dataclasses.replace(geom, L=geom.L * 1.005)
    enc = sim.EncoderErrors(lead_scale=(1.01, 1, 1, 1, 1, 1), zero_m=(0, 1e-4, 0, 0, 0, 0))
    jogs = sim.paper_jogs()
    rng = np.random.default_rng(seed)
    sc = sim.geometry_error_scenario(geom, true_geom, enc, lambda t: sim.jog_trajectory(t, jogs), seconds, rng,
                                     enc_rate_hz=1000.0, mocap_rate_hz=rate_hz)
    # Every 10th frame: a stray marker 3 (leave-one-out path); every 7th: marker 2 missing; every 11th: only 1.
    m = sc.markers_base_m.copy()
    valid = sc.valid.copy()
    kind = np.array(["full"] * len(m), dtype=object)
    for j in range(len(m)):
        if j % 10 == 5:
            m[j, 2] += (0.0, 0.02, 0.0)
            kind[j] = "stray"
        elif j % 7 == 3:
            valid[j, 1] = False
            kind[j] = "two markers"
        elif j % 11 == 4:
            valid[j, 1:] = False
            kind[j] = "one marker"
    f = PoseFilter(geom, EstimatorConfig(kind=core))
    t = {k: [] for k in ("on_drive_state", "on_markers full", "on_markers stray", "on_markers two markers",
                         "on_markers one marker", "estimate", "to_message", PER_FRAME, PER_FRAME_CPU)}
    j = 0
    seq = 0
    gc.disable()  # as the controller should in its loop; collections show up as rare outliers otherwise
    try:
        for i in range(sc.enc_ns.size):
            q = sc.q_enc_m[i]
            s = int(sc.enc_ns[i])
            # the CSP demand latched with this state: where the slides are at the next one
            demand = sc.q_enc_m[i + 1] if i + 1 < sc.enc_ns.size else q
            a = time.perf_counter_ns()
            f.on_drive_state(q, s, demand)
            t["on_drive_state"].append((time.perf_counter_ns() - a) / 1e3)
            t_next = sc.enc_ns[i + 1] if i + 1 < sc.enc_ns.size else np.iinfo(np.int64).max
            while j < len(m) and sc.arrival_ns[j] < t_next:
                now = int(sc.arrival_ns[j])
                mj, vj = m[j], valid[j]  # the controller hands over arrays, as here
                cpu = time.thread_time_ns()
                a = time.perf_counter_ns()
                f.on_markers(mj, vj, int(sc.capture_ns[j]))
                b = time.perf_counter_ns()
                f.estimate(now)
                c = time.perf_counter_ns()
                seq += 1
                f.to_message(seq, now)
                d = time.perf_counter_ns()
                cpu = time.thread_time_ns() - cpu
                if f.frames_fused > 20:  # after the start-up
                    t[f"on_markers {kind[j]}"].append((b - a) / 1e3)
                    t["estimate"].append((c - b) / 1e3)
                    t["to_message"].append((d - c) / 1e3)
                    t[PER_FRAME].append((d - a) / 1e3)
                    t[PER_FRAME_CPU].append(cpu / 1e3)
                j += 1
    finally:
        gc.enable()
    return t, f


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=360.0, help="mocap frame rate (Hz)")
    ap.add_argument("--seconds", type=float, default=4.5, help="simulated time per repeat (s)")
    ap.add_argument("--repeat", type=int, default=3, help="repeats (the first also warms up numba)")
    ap.add_argument("--kind", choices=("ekf", "ukf", "both"), default="ekf", help="filter core (estimators.core)")
    args = ap.parse_args()
    print(f"python {platform.python_version()} on {platform.machine()} ({platform.processor() or '?'}), "
          f"mocap {args.rate:.0f} Hz, encoders 1000 Hz")
    for kind in ("ekf", "ukf") if args.kind == "both" else (args.kind,):
        run(args.rate, 0.5, 0, kind)  # warm-up: numba kernels, scipy imports
        total: dict[str, list[float]] = {}
        for r in range(args.repeat):
            t, f = run(args.rate, args.seconds, r + 1, kind)
            for k, v in t.items():
                total.setdefault(k, []).extend(v)
        print(f"-- kind = {kind}")
        for k, v in total.items():
            print(f"{k:46s} {stats(v)}")
        c = f.counters
        print(f"last run: fused {c.frames_fused}, partial {c.frames_partial}, rejected {c.frames_rejected}, "
              f"markers rejected {c.markers_rejected}, refused {c.refused}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
