"""Benchmark: ``tse-fb tune`` on a one-hour 360 Hz log (target: under 30 s and under 2 GB peak memory).

The log is synthetic (:mod:`tse_fb.simlog`: the closed-loop identification
plan repeated for an hour at 360 Hz, about 1.3 million mocap frames and the
commands, drive states, estimates, status and truth a real run records, six
messages per frame) and written once with McapLog into a cache folder.
The tuner then runs in a child process, ``python -m tse_fb tune LOG``, timed
by wall clock; its peak resident memory is the child's ``ru_maxrss``.

    /work/venv/bin/python benchmarks/bench_tune.py [--cache /tmp/tse_fb_bench] [--minutes 60]
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def make_log(path: Path, minutes: float, rate_hz: float) -> None:
    from tse_fb.feedback import Gains
    from tse_fb.plan import Plan
    from tse_fb.simlog import LoopPlant, write_log

    plan = Plan.from_toml(REPO / "experiments" / "identify.toml")
    repeat = max(1, int(round(minutes * 60 / plan.duration_s)))
    t0 = time.perf_counter()

    def progress(k, n):
        if k % 200_000 == 0:
            print(f"  writing frame {k}/{n} ({time.perf_counter() - t0:.0f} s)", flush=True)

    tmp = path.with_suffix(".part")
    write_log(tmp, plan, rate_hz, "closed-loop", Gains(kp=(10.0,) * 6),
              LoopPlant(delay_frames=5, pole=0.6), repeat=repeat, seed=1, progress=progress)
    tmp.rename(path)
    print(f"  wrote {path} ({path.stat().st_size / 2**30:.2f} GiB) in {time.perf_counter() - t0:.0f} s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default="/tmp/tse_fb_bench", help="folder of the cached log")
    ap.add_argument("--minutes", type=float, default=60.0, help="length of the log (min)")
    ap.add_argument("--rate", type=float, default=360.0, help="mocap rate (Hz)")
    ap.add_argument("--axes", default="x,y,z,roll,pitch,yaw")
    args = ap.parse_args()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    log = cache / f"identify_{args.minutes:g}min_{args.rate:g}hz.mcap"
    if not log.exists():
        print(f"generating {log} (once)")
        make_log(log, args.minutes, args.rate)
    out = cache / "tune"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # numba compiles its kernels on first use and caches them on disk: warm the cache outside the timing
    # with a tune of a one-minute log, as any run after the first would find it
    small = cache / "warmup_1min.mcap"
    if not small.exists():
        make_log(small, 1.0, args.rate)
    subprocess.run([sys.executable, "-m", "tse_fb", "tune", str(small), "--out", str(cache / "warmup_tune"),
                    "--axes", args.axes], env=env, check=True, capture_output=True)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "tse_fb", "tune", str(log), "--out", str(out), "--axes", args.axes],
                          env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    peak_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # kB on Linux
    print(proc.stdout)
    if proc.returncode != 0:
        print(proc.stderr, file=sys.stderr)
        return proc.returncode
    import json
    timings = json.loads((out / "tune.json").read_text()).get("timings_s", {})
    print("stages (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    size = log.stat().st_size
    frames = int(round(args.minutes * 60 * args.rate))
    print(f"log: {size / 2**30:.2f} GiB, ~{frames} mocap frames, {args.minutes:g} min at {args.rate:g} Hz")
    print(f"tse-fb tune: {wall:.1f} s wall (target < 30 s), peak RSS {peak_mib:.0f} MiB (target < 2048 MiB), "
          f"on {os.cpu_count()} cores, load average before/after {load0:.2f}/{os.getloadavg()[0]:.2f}")
    ok = wall < 30 and peak_mib < 2048
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
