"""Settle times of a plan in the closed loop simulated in one process (:mod:`programs.loopsim`), over seeds.

    python benchmarks/sim_closed_loop.py [--rate 100] [--seeds 1 2 3] [--plan experiments/paper_jog.toml]
                                         [--stamp-error 0.002] [--steps] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from programs.loopsim import run  # noqa: E402
from tse_fb.plan import Plan  # noqa: E402


def settle_line(s: dict) -> str:
    st = np.array([np.nan if x["settle_s"] is None else x["settle_s"] for x in s["steps"]])
    return (f"max_settle {np.nanmax(st):.3f} s (unsettled {int(np.isnan(st).sum())}), "
            f"p50 {np.nanmedian(st):.3f}, p90 {np.nanpercentile(st, 90):.3f}, >0.5 s: {int(np.sum(~(st <= 0.5)))}, "
            f"rms_final {s['rms_final_error_truth_m'] * 1e3:.4f} mm")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plan", default=str(REPO / "experiments" / "paper_jog.toml"))
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--json", help="write the per-seed settle times here")
    ap.add_argument("--steps", action="store_true", help="print every step's settle time")
    ap.add_argument("--stamp-error", type=float, default=0.0, help="add this to every capture stamp (s)")
    args = ap.parse_args()
    plan = Plan.from_toml(args.plan)
    out = {}
    all_st = []
    for seed in args.seeds:
        t0 = time.perf_counter()
        s = run(plan, args.rate, seed, stamp_error_s=args.stamp_error)
        st = [x["settle_s"] for x in s["steps"]]
        all_st += [np.nan if v is None else v for v in st]
        out[seed] = {"settle_s": st, "max_settle_s": s["max_settle_s"],
                     "rms_final_error_truth_m": s["rms_final_error_truth_m"]}
        print(f"seed {seed:3d} ({time.perf_counter() - t0:4.1f} s): {settle_line(s)}")
        if args.steps:
            print("    " + " ".join("None" if v is None else f"{v:.2f}" for v in st))
    a = np.array(all_st)
    print(f"all {len(args.seeds)} seeds, {a.size} steps at {args.rate:g} Hz: max {np.nanmax(a):.3f} s, "
          f"p50 {np.nanmedian(a):.3f}, p90 {np.nanpercentile(a, 90):.3f}, p99 {np.nanpercentile(a, 99):.3f}, "
          f">0.5 s {int(np.sum(~(a <= 0.5)))}, unsettled {int(np.isnan(a).sum())}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
