"""Benchmark of the drive process: SYNC / state period jitter, command -> RPDO latency, watchdog stop.

Runs ``tse-fb drives CONFIG --sim --stats`` as its own OS process (as the
experiment does), on loopback zenoh, for each mode and SYNC period asked for,
idle and next to ``--load`` busy processes that stand in for the other four
programs of an experiment. A peer session here sends commands at the SYNC rate
(a slow motion of all six slides), pauses now and then for longer than the
watchdog, and reads ``drives/state``.

Measured:

* SYNC period error |T_k - T| (the drive process's own SYNC send times), and the
  period error of the ``drives/state`` publish times, p50/p99/max;
* command received -> its RPDOs sent on the bus (inside the drive process), p50/p99;
* last obeyed command -> quick-stop RPDOs sent, against watchdog + one cycle.

Usage::

    python benchmarks/bench_drives.py [--seconds 20] [--modes csp pp] [--periods 0.01] [--load 4]
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tse_fb import kinematics  # noqa: E402
from tse_fb.config import read_toml  # noqa: E402
from tse_fb.geometry import CENTRE_POSE  # noqa: E402
from tse_fb.messages import DriveCommand, DriveState, now_ns  # noqa: E402
from tse_fb.sysconfig import SystemConfig, free_port_block, loopback_mesh, write_config  # noqa: E402
from tse_fb.transport import Keys, Publisher, RefusalCounter, open_session, subscribe  # noqa: E402


def _busy(stop, duty: float, period: float = 0.01):
    """A stand-in for another program: computes for duty*period of every period."""
    a = np.random.default_rng(0).normal(size=(60, 60))
    while not stop.is_set():
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < duty * period:
            a = np.tanh(a @ a.T * 1e-3)
        time.sleep(max(0.0, period - (time.perf_counter() - t0)))


def run_case(mode: str, period: float, seconds: float, workdir: Path, extra: dict | None = None) -> dict:
    data = read_toml(REPO / "configs" / "sim.toml")
    data["robot_file"] = str(REPO / "configs" / "robot_reference.toml")
    data["drives"].update(plant_file=str(REPO / "configs" / "plant_default.toml"), mode=mode, sync_period_s=period,
                          **(extra or {}))
    data = loopback_mesh(data, free_port_block(2), ("drives", "control"))
    cfg_path = write_config(data, workdir / f"bench-{mode}-{period}.toml")
    stats_path = workdir / f"stats-{mode}-{period}.json"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "tse_fb", "drives", str(cfg_path), "--sim", "--stats",
                             str(stats_path)], env=env, stderr=subprocess.PIPE, text=True)
    system = SystemConfig(cfg_path)
    geom = system.robot()
    q0 = kinematics.inverse(np.asarray(CENTRE_POSE), geom)
    states: list[tuple[int, DriveState]] = []
    try:
        zcfg = system.zenoh("control")
        with open_session(zcfg) as session:
            keys = Keys(zcfg.prefix)
            sub = subscribe(session, keys, DriveState, lambda m: states.append((time.time_ns(), m)), RefusalCounter())
            pub = Publisher(session, keys, DriveCommand)
            end = time.monotonic() + 60
            while not (states and states[-1][1].enabled):
                if time.monotonic() > end or proc.poll() is not None:
                    raise RuntimeError("drive process did not come up")
                time.sleep(0.02)
            states.clear()
            t0 = time.monotonic()
            seq, next_t = 0, t0
            pause_every, pause_s = 2.0, 0.25  # every 2 s stop commanding for longer than the watchdog
            while (t := time.monotonic()) - t0 < seconds:
                phase = (t - t0) % pause_every
                if phase < pause_every - pause_s:
                    seq += 1
                    q = q0 + 0.5e-3 * math.sin(2 * math.pi * 0.25 * (t - t0)) * np.array([1, 1, 1, 1, 1, 1])
                    pub.put(DriveCommand(seq=seq, stamp_ns=now_ns(), q_target_m=tuple(q.tolist()), sender="bench",
                                         claim_id="bench"))
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
            sub.undeclare()
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    if proc.returncode != 0:
        raise RuntimeError(f"drive process exit {proc.returncode}: {err[-2000:]}")
    stats = json.loads(stats_path.read_text())
    pub_ns = np.array([m.publish_ns for _, m in states], dtype=np.int64)
    recv_ns = np.array([r for r, _ in states], dtype=np.int64)
    seqs = np.array([m.seq for _, m in states])
    consecutive = np.diff(seqs) == 1
    pub_err = np.abs(np.diff(pub_ns)[consecutive] * 1e-9 - period)
    stats["state_publish_period_error_s"] = {"n": int(pub_err.size), "p50": float(np.percentile(pub_err, 50)),
                                             "p99": float(np.percentile(pub_err, 99)), "max": float(pub_err.max())}
    stats["state_missing"] = int(np.sum(np.diff(seqs) - 1))
    stats["state_delivery_s_p99"] = float(np.percentile((recv_ns - pub_ns) * 1e-9, 99))
    stats["stderr_tail"] = err.strip().splitlines()[-1] if err.strip() else ""
    return stats


def fmt_ms(d: dict, key: str = "p99") -> str:
    return f"{d[key] * 1e3:7.3f}" if key in d else "    n/a"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--modes", nargs="+", default=["csp", "pp"])
    ap.add_argument("--periods", nargs="+", type=float, default=[0.01])
    ap.add_argument("--load", type=int, default=4, help="busy processes next to the drive process (0: idle only)")
    ap.add_argument("--duty", type=float, default=0.25, help="busy fraction of each load process")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="extra [drives] keys, e.g. realtime_priority=10 gil_switch_interval_s=0.005")
    ap.add_argument("--json", help="write all results here")
    args = ap.parse_args()
    extra = {}
    for item in args.set:
        key, value = item.split("=", 1)
        extra[key] = json.loads(value)
    print(f"host: {os.cpu_count()} CPUs, python {sys.version.split()[0]}, load average {os.getloadavg()[0]:.2f}")
    results = []
    loads = [0] + ([args.load] if args.load else [])
    with tempfile.TemporaryDirectory() as tmp:
        for load in loads:
            stop = mp.Event()
            workers = [mp.Process(target=_busy, args=(stop, args.duty), daemon=True) for _ in range(load)]
            for w in workers:
                w.start()
            try:
                for mode in args.modes:
                    for period in args.periods:
                        s = run_case(mode, period, args.seconds, Path(tmp), extra)
                        s["load_processes"] = load
                        s["extra"] = extra
                        results.append(s)
                        print(f"{mode:>4} T={period * 1e3:4.1f} ms load={load}: "
                              f"SYNC |dT-T| p50/p99/max {fmt_ms(s['sync_period_error_s'], 'p50')}/"
                              f"{fmt_ms(s['sync_period_error_s'])}/{fmt_ms(s['sync_period_error_s'], 'max')} ms, "
                              f"state publish p99 {fmt_ms(s['state_publish_period_error_s'])} ms, "
                              f"command->RPDO p50/p99 {fmt_ms(s['command_to_rpdo_s'], 'p50')}/"
                              f"{fmt_ms(s['command_to_rpdo_s'])} ms (n={s['command_to_rpdo_s']['n']}), "
                              f"watchdog stop after last command max {fmt_ms(s['watchdog_stop_after_last_command_s'], 'max')}"
                              f" ms (limit {(s['watchdog_s'] + period) * 1e3:.0f}, n={s['watchdog_stop_after_last_command_s']['n']}), "
                              f"SYNC->TPDOs in p99 {fmt_ms(s['tpdo_wait_s'])} ms, SYNC->state p99 "
                              f"{fmt_ms(s['sync_to_state_publish_s'])} ms, "
                              f"overruns {s['overruns']}, TPDO timeouts {s['tpdo_timeouts']}, "
                              f"states missing {s['state_missing']}", flush=True)
            finally:
                stop.set()
                for w in workers:
                    w.join(5)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
