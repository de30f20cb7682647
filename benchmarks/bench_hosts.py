"""The cross-host proof's figures: paper_jog closed loop across three network namespaces
(mocap +2.5 s, drives -1.3 s wall clock, 1 ms +-0.2 ms netem per link, mutual TLS through the
router), then a run with the control host's link cut for 1 s and the router killed and restarted.

    sudo .venv/bin/python benchmarks/bench_hosts.py [--out DIR] [--faults-only]
"""
import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from netlab import run_lab, why_not  # noqa: E402


def figures(got: dict) -> dict:
    s = got["summary"]
    st = got.get("drives_stats") or {}
    wd = st.get("watchdog_stop_after_last_command_s", {})
    return {"steps_settled": f"{sum(1 for x in s['steps'] if x.get('settle_s') is not None and x['settle_s'] <= 0.5)}"
                             f"/{len(s['steps'])}",
            "max_settle_s": s["max_settle_s"], "rms_final_error_mm": (s["rms_final_error_truth_m"] or 0) * 1e3,
            "mocap_to_command_p50_ms": s["latency_mocap_to_command_s"]["p50"] * 1e3,
            "mocap_to_command_p99_ms": s["latency_mocap_to_command_s"]["p99"] * 1e3,
            "watchdog_stops": wd.get("n"), "watchdog_stop_max_s": wd.get("max"),
            "drives_cpu_per_cycle_ms": (st.get("cpu_per_cycle_s") or 0) * 1e3, "drives_overruns": st.get("overruns"),
            "failure": s.get("failure"), "stranger": got.get("stranger"), "netem": got.get("netem")}


def latency_split(log_path: Path) -> dict:
    """mocap -> command split at the controller's callback (the command's stamp): the frame's way from the
    bridge's receipt through the router (its host's clock moved onto the control host's by the measured
    offset), and the controller's own work (one clock). p50 / p99 in ms."""
    from tse_fb.log_reader import read_log
    commands = [c for c in read_log(log_path).get("drives/command", []) if c.source_received_ns > 0]
    out = {}
    for name, values in (("transport", [c.stamp_ns - c.source_received_ns for c in commands]),
                         ("controller", [c.publish_ns - c.stamp_ns for c in commands])):
        a = np.asarray(values, dtype=float) * 1e-6
        out[f"{name}_p50_ms"], out[f"{name}_p99_ms"] = (float(np.percentile(a, 50)), float(np.percentile(a, 99))) \
            if a.size else (None, None)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", help="folder for the runs (default: a temporary one)")
    p.add_argument("--faults-only", action="store_true")
    args = p.parse_args()
    reason = why_not()
    if reason:
        print(f"bench_hosts: cannot run: {reason}", file=sys.stderr)
        return 2
    out = Path(args.out or tempfile.mkdtemp(prefix="bench_hosts-"))
    results = {}
    if not args.faults_only:
        results["clean"] = c = figures(run_lab(out / "clean", stranger=True))
        c.update(latency_split(out / "clean" / "run" / "log.mcap"))
        print("clean:", json.dumps(c, indent=1), flush=True)
        settled = int(c["steps_settled"].split("/")[0])
        for what, ok in ((f"every jog settled within 0.5 s: {c['steps_settled']}", settled == 24),
                         (f"RMS final error {c['rms_final_error_mm']:.4f} mm <= 0.1 mm", c["rms_final_error_mm"] <= 0.1),
                         (f"mocap->command p99 {c['mocap_to_command_p99_ms']:.2f} ms <= 5 ms",
                          c["mocap_to_command_p99_ms"] <= 5.0)):
            print(f"target {'met   ' if ok else 'MISSED'} {what}", flush=True)
    results["faults"] = figures(run_lab(out / "faults", faults=True))
    print("faults:", json.dumps(results["faults"], indent=1), flush=True)
    print(f"runs in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
