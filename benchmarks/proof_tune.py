"""The tuner's proof on the built-in simulation: default gains, tune, tuned gains, and the doubled plant error.

    /work/venv/bin/python benchmarks/proof_tune.py [--out runs/proof_tune] [--plan experiments/paper_jog.toml]

1. ``tse-fb experiment run PLAN`` closed loop with the default gains (configs/gains_default.toml);
2. ``tse-fb tune`` on that run (x, y, z: the paper's jogs move only the translations);
3. the same run with the tuned gains;
4. both gains again on configs/plant_doubled_error.toml (every plant error doubled).

For each run it prints, from the summary and the log's truth: the jogs settled into 0.1 mm, the mean
and slowest settling time, the largest overshoot along the jog (percent of the jog), the RMS final
error, and whether the run finished. Targets: tuned at least 1.5x faster than default on the default
plant, overshoot <= 10 %, stable (all jogs settled, no stop) with the doubled error.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def run(*argv: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "tse_fb", *argv], cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        print(proc.stdout[-2000:], proc.stderr[-2000:], file=sys.stderr)
        raise SystemExit(f"tse-fb {' '.join(argv[:2])} failed ({proc.returncode})")


def drives_stopped_early(run_dir: Path) -> str:
    """Why the drives stopped before the plan was done (a starved process on a busy machine), or ''."""
    from tse_fb.log_reader import read_log
    log = read_log(run_dir / "log.mcap")
    done = [s.stamp_ns for s in log.get("control/status", []) if s.plan_state == "done"]
    end = done[0] if done else None
    for d in log.get("drives/state", []):
        if d.stop_reason and (end is None or d.stamp_ns < end):
            return d.stop_reason
    return ""


def experiment(*argv: str, out: Path, attempts: int = 5) -> None:
    """An experiment run, repeated (up to ``attempts``) when the drives stopped during the plan: the runs
    share this machine's two cores with whatever else runs, and a starved process trips the watchdog."""
    for i in range(attempts):
        run("experiment", "run", *argv, "--out", str(out), "--no-progress")
        why = drives_stopped_early(out)
        if not why:
            return
        print(f"  {out.name}: drives stopped during the plan ({why}); run again", file=sys.stderr)
    raise SystemExit(f"{out.name}: the drives stopped during the plan in {attempts} attempts")


def overshoot_percent(run_dir: Path) -> float:
    """Largest overshoot of the true plate along a jog, beyond its target, in percent of the jog."""
    from tse_fb.identify import load_run
    d = load_run(run_dir)
    worst = 0.0
    for _, k0, k1 in d.steps:
        if k0 < 2:
            continue
        before, after = d.target[k0 - 2, :3], d.target[min(k0 + 2, d.n - 1), :3]
        jog = after - before
        size = float(np.linalg.norm(jog))
        if size < 1e-4:
            continue
        u = jog / size
        along = (d.truth[k0:k1, :3] - after) @ u
        worst = max(worst, float(np.max(along)) / size * 100.0)
    return worst


def describe(name: str, run_dir: Path) -> dict:
    s = json.loads((run_dir / "summary.json").read_text())
    settle = [st["settle_s"] for st in s["steps"]]
    done = [v for v in settle if v is not None]
    return {
        "run": name, "dir": str(run_dir), "settled": f"{len(done)}/{len(settle)}",
        "mean_settle_s": float(np.mean(done)) if done else None, "max_settle_s": s["max_settle_s"],
        "overshoot_percent": overshoot_percent(run_dir), "rms_final_error_mm": (s["rms_final_error_truth_m"] or 0) * 1e3,
        "failure": s["failure"], "loop_overruns": s["loop_overruns"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/proof_tune")
    ap.add_argument("--plan", default="experiments/paper_jog.toml")
    args = ap.parse_args()
    out = (REPO / args.out).resolve()
    plan = str(REPO / args.plan)
    doubled = str(REPO / "configs" / "plant_doubled_error.toml")
    default_gains = str(REPO / "configs" / "gains_default.toml")
    rows = []
    experiment(plan, "--gains", default_gains, out=out / "default")
    rows.append(describe("default gains, default plant", out / "default"))
    run("tune", str(out / "default"), "--axes", "x,y,z", "--out", str(out / "tune"))
    tuned = str(out / "tune" / "gains.toml")
    experiment(plan, "--gains", tuned, out=out / "tuned")
    rows.append(describe("tuned gains, default plant", out / "tuned"))
    experiment(plan, "--gains", default_gains, "--plant", doubled, out=out / "default_2x")
    rows.append(describe("default gains, doubled plant error", out / "default_2x"))
    experiment(plan, "--gains", tuned, "--plant", doubled, out=out / "tuned_2x")
    rows.append(describe("tuned gains, doubled plant error", out / "tuned_2x"))

    print((out / "tune" / "tune_report.txt").read_text())
    fmt = lambda v, f="{:.3f}": "-" if v is None else f.format(v)  # noqa: E731
    print(f"{'run':36} {'settled':>8} {'mean s':>7} {'max s':>7} {'overshoot %':>11} {'RMS mm':>7} {'overruns':>8}  failure")
    for r in rows:
        print(f"{r['run']:36} {r['settled']:>8} {fmt(r['mean_settle_s']):>7} {fmt(r['max_settle_s']):>7} "
              f"{fmt(r['overshoot_percent'], '{:.1f}'):>11} {fmt(r['rms_final_error_mm'], '{:.4f}'):>7} "
              f"{r['loop_overruns']!s:>8}  {r['failure'] or ''}")
    d, t = rows[0], rows[1]
    if d["mean_settle_s"] and t["mean_settle_s"]:
        print(f"speed-up (mean settle): {d['mean_settle_s'] / t['mean_settle_s']:.2f}x; "
              f"(slowest): {(d['max_settle_s'] or float('nan')) / (t['max_settle_s'] or float('nan')):.2f}x")
    (out / "proof.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
