"""The README's main job: the paper's jog experiment on the built-in simulation, open loop then
closed loop, with the two summaries printed side by side."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from .experiment import REPO, format_table, run_experiment


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--plan", default=str(REPO / "experiments" / "paper_jog.toml"), help="plan TOML")
    p.add_argument("--out", default="runs", help="folder for the two run folders")
    p.add_argument("--rate", type=float, help="simulated Motive frame rate (Hz), default the config's")
    p.add_argument("--gains", help="gains TOML for the closed-loop run")


def main(args: argparse.Namespace) -> int:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    summaries = []
    for mode in ("open-loop", "closed-loop"):
        out = Path(args.out) / f"demo-{stamp}-{mode}"
        summaries.append(run_experiment(args.plan, mode, out=out, rate_hz=args.rate,
                                        gains=args.gains if mode == "closed-loop" else None))
    print()
    print(format_table(summaries))
    for s in summaries:
        print(f"{s['mode']}: {s['run_dir']}/summary.json, report.png, log.mcap"
              + (f"  [FAILED: {s['failure']}]" if s["failure"] else ""))
    return 1 if any(s["failure"] for s in summaries) else 0
