"""Benchmark: a mocap frame's UDP arrival to its zenoh publication, and frames lost, at 360 Hz.

Runs the real programs as separate OS processes on loopback, as a lab would:
``tse-fb motive-sim`` (NatNet server, 360 Hz by default) and ``tse-fb mocap``
(the bridge). This process plays the simulated plant (publishes ``sim/truth``
at 500 Hz) and subscribes to ``mocap/markers``. Per frame it takes:

* bridge latency: ``publish_ns - received_ns``, from the kernel's receive
  timestamp of the UDP datagram (SO_TIMESTAMPNS) to the bridge's zenoh put;
* delivery latency: this subscriber's receive time - ``received_ns`` (adds the
  zenoh hop to another process);
* frames lost: gaps in the frame numbers the bridge saw (``missing_frames``:
  lost between Motive and the bridge) and gaps in what arrived here (lost by the
  bridge or zenoh).

Usage::

    python benchmarks/bench_mocap.py                 # 60 s at 360 Hz
    python benchmarks/bench_mocap.py --minutes 10    # the 10-minute soak
    python benchmarks/bench_mocap.py --rate 100 --seconds 20 --json out.json
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tse_fb.frames import markers_plate, matrix_from_euler_xyz  # noqa: E402
from tse_fb.geometry import CENTRE_POSE, Geometry  # noqa: E402
from tse_fb.messages import MarkerFrame, Truth, decode, encode, now_ns  # noqa: E402
from tse_fb.sysconfig import SystemConfig, free_port, free_port_block, loopback_mesh, write_config  # noqa: E402
from tse_fb.transport import open_session  # noqa: E402


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rate", type=float, default=360.0, help="mocap frame rate (Hz)")
    ap.add_argument("--seconds", type=float, default=60.0, help="measured duration (s)")
    ap.add_argument("--minutes", type=float, help="measured duration in minutes (overrides --seconds)")
    ap.add_argument("--natnet-version", default="4.1", help="NatNet version the simulated Motive streams")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds before measuring")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="[mocap] realtime_priority of the bridge's receive thread (SCHED_FIFO; 0: off)")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    duration = args.minutes * 60.0 if args.minutes else args.seconds

    geom = Geometry.reference()
    plate = markers_plate(geom)
    tmp = Path(tempfile.mkdtemp(prefix="bench_mocap_"))
    data = loopback_mesh(SystemConfig(REPO / "configs" / "sim.toml").data, free_port_block(5))
    data["robot_file"] = str(REPO / "configs" / "robot_reference.toml")
    cmd, dport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    data["motive_sim"].update(command_port=cmd, data_port=dport, rate_hz=args.rate,
                              natnet_version=args.natnet_version)
    data["mocap"]["natnet"] = dict(data["mocap"]["natnet"], command_port=cmd, data_port=dport)
    data["mocap"]["mocap2base"] = dict(data["mocap"]["mocap2base"])
    data["mocap"]["realtime_priority"] = args.rt_priority
    cfg_path = write_config(data, tmp / "bench.toml")

    session = open_session(SystemConfig(cfg_path).zenoh("recorder"))
    rows = []          # (frame_number, received_ns, publish_ns, here_ns, missing_frames)
    measuring = threading.Event()

    def on_markers(sample):
        here = now_ns()
        if measuring.is_set():
            m = decode(sample.payload.to_bytes(), MarkerFrame)
            rows.append((m.frame_number, m.received_ns, m.publish_ns, here, m.missing_frames, all(m.valid)))

    sub = session.declare_subscriber("tse/tse1/mocap/markers", on_markers)
    truth_pub = session.declare_publisher("tse/tse1/sim/truth")
    stop = threading.Event()

    def plant():
        seq, t0 = 0, now_ns()
        while not stop.is_set():
            t = now_ns()
            pose = list(CENTRE_POSE)
            pose[0] = float(0.005 * np.sin(2 * np.pi * 0.5 * (t - t0) * 1e-9))
            markers = np.asarray(pose[:3]) + plate @ matrix_from_euler_xyz(pose[3:]).T
            seq += 1
            truth_pub.put(encode(Truth(seq=seq, stamp_ns=t, pose=tuple(pose), q_true_m=(0.03,) * 6,
                                       markers_base_m=tuple(map(tuple, markers.tolist())))))
            time.sleep(0.002)

    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               PYTHONUNBUFFERED="1")
    logs = {n: open(tmp / f"{n}.log", "w") for n in ("motive_sim", "mocap")}
    procs = {
        "motive_sim": subprocess.Popen([sys.executable, "-m", "tse_fb", "motive-sim", str(cfg_path)], env=env,
                                       stdout=logs["motive_sim"], stderr=subprocess.STDOUT),
        "mocap": subprocess.Popen([sys.executable, "-m", "tse_fb", "mocap", str(cfg_path)], env=env,
                                  stdout=logs["mocap"], stderr=subprocess.STDOUT),
    }
    pt = threading.Thread(target=plant, daemon=True)
    pt.start()
    try:
        print(f"bench_mocap: {args.rate:g} Hz, NatNet {args.natnet_version}, rt priority {args.rt_priority}, warm-up {args.warmup:g} s, "
              f"measuring {duration:g} s (logs in {tmp})", flush=True)
        time.sleep(args.warmup)
        load0 = os.getloadavg()[0]
        cpu0 = {n: _cpu_seconds(p.pid) for n, p in procs.items()}
        t_start = time.monotonic()
        measuring.set()
        next_note = t_start + 60
        while time.monotonic() - t_start < duration:
            time.sleep(0.5)
            if any(p.poll() is not None for p in procs.values()):
                raise RuntimeError(f"a program died: { {n: p.poll() for n, p in procs.items()} }")
            if time.monotonic() >= next_note:
                next_note += 60
                print(f"  {time.monotonic() - t_start:5.0f} s: {len(rows)} frames", flush=True)
        measuring.clear()
        elapsed = time.monotonic() - t_start
        cpu = {n: (_cpu_seconds(p.pid) - cpu0[n]) / elapsed for n, p in procs.items()}
        replies = list(session.get("tse/tse1/mocap/stats", timeout=3.0))
        bridge_stats = json.loads(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok else {}
    finally:
        stop.set()
        pt.join()
        for p in procs.values():
            p.terminate()
        for p in procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in logs.values():
            f.close()
        sub.undeclare()
        session.close()

    a = np.array(rows, dtype=np.int64)
    fn, rx, pub, here, missing, valid = a.T
    bridge_us = (pub - rx) / 1e3
    deliver_us = (here - rx) / 1e3
    gaps_here = int((np.diff(fn) - 1).clip(min=0).sum())
    missing_bridge = int(missing[-1] - missing[0])
    expected = int(round(elapsed * args.rate))
    res = {
        "rate_hz": args.rate, "natnet_version": args.natnet_version, "realtime_priority": args.rt_priority, "seconds": round(elapsed, 1),
        "frames_received": int(len(a)), "frames_expected_approx": expected,
        "frames_lost_before_bridge": missing_bridge, "frames_lost_after_bridge": gaps_here - missing_bridge,
        "frames_all_markers_valid": int(valid.sum()),
        "arrival_to_publish_us": {"p50": float(np.percentile(bridge_us, 50)), "p99": float(np.percentile(bridge_us, 99)),
                                  "p99.9": float(np.percentile(bridge_us, 99.9)), "max": float(bridge_us.max())},
        "arrival_to_subscriber_us": {"p50": float(np.percentile(deliver_us, 50)),
                                     "p99": float(np.percentile(deliver_us, 99)), "max": float(deliver_us.max())},
        "bridge_arrival_to_put_done_since_start_us": {
            k: (None if v is None else (v if k == "n" else v * 1e6))
            for k, v in bridge_stats.get("latency_arrival_to_put_done_since_start_s", {}).items()},
        "bridge_malformed_packets": bridge_stats.get("malformed_packets"),
        "cpu_fraction": {n: round(c, 3) for n, c in cpu.items()},
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                    "load_average_1min_before_after": [round(load0, 2), round(os.getloadavg()[0], 2)]},
    }
    print(json.dumps(res, indent=2))
    put = res["bridge_arrival_to_put_done_since_start_us"]
    ok = res["arrival_to_publish_us"]["p99"] < 1000 and gaps_here == 0 and (put.get("p99") or 0) < 1000
    print(f"target (p99 < 1 ms, no frame lost): {'MET' if ok else 'NOT MET'}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
