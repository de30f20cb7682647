"""The tuner's proof on three simulated robots: default gains, tune, tuned gains, on each.

    .venv/bin/python benchmarks/proof_tune.py [--out runs/proof_tune] [--plan experiments/paper_jog.toml] [--reuse]

For each plant (configs/plant_default.toml, configs/plant_doubled_error.toml, configs/plant_backlash.toml):
1. ``tse-fb experiment run PLAN --mode closed-loop`` with the default gains (configs/gains_default.toml);
2. ``tse-fb tune`` on that run (the axes the log excites: no --axes);
3. the same run with the tuned gains.

It prints per run, from the summary (settling on the simulation's truth): jogs settled into 0.1 mm, the mean
settle counting an unsettled jog at the hold time, the slowest, the largest overshoot along a jog, and
against the targets: 24/24 settled within 0.5 s, >= 1.5x faster by that mean, no jog slower than under the
defaults by more than 10 %, overshoot <= 10 % (the plan's jogs; the approach to the start pose, about 1 mm from
where the plate stood, is printed beside it), the tuner's predicted worst jog within 20 % of the measured.
``--reuse``: keep runs already in OUT (a summary.json there). Writes OUT/proof.json and, only when every
target is met on every plant, copies the default plant's tuned gains to configs/gains_tuned_sim.toml.
The predicted worst jog is the tuner's prediction through the real loop (programs.tune_check) of the run's
per-step settle (all translations, as the summary measures it) with the gains it wrote: each step's worst of its
runs on the identified plant and its two corners.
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


def overshoot_percent(run_dir: Path, start: bool = False) -> float:
    """Largest overshoot of the true plate along a jog, beyond its target, in percent of the jog; with ``start``,
    of the approach to the start pose instead (step 0: from where the plate stood, about 1 mm, not one of the
    plan's jogs)."""
    from tse_fb.identify import load_run
    d = load_run(run_dir)
    worst = 0.0
    for index, k0, k1 in d.steps:
        if k0 < 2 or (index == 0) != start:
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


HOLD_S = 1.0  # the paper plan's hold: an unsettled jog counts as this


def describe(name: str, run_dir: Path) -> dict:
    s = json.loads((run_dir / "summary.json").read_text())
    settle = [st["settle_s"] for st in s["steps"]]
    counted = [HOLD_S if v is None else v for v in settle]
    return {
        "run": name, "dir": str(run_dir), "settled": sum(v is not None for v in settle), "jogs": len(settle),
        "settle_s": settle, "mean_counted_s": float(np.mean(counted)), "max_counted_s": float(np.max(counted)),
        "overshoot_percent": overshoot_percent(run_dir),
        "start_overshoot_percent": overshoot_percent(run_dir, start=True),
        "failure": s["failure"], "loop_overruns": s["loop_overruns"],
    }


PLANTS = (("default", "plant_default.toml"), ("doubled", "plant_doubled_error.toml"),
          ("backlash", "plant_backlash.toml"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/proof_tune")
    ap.add_argument("--plan", default="experiments/paper_jog.toml")
    ap.add_argument("--reuse", action="store_true", help="keep runs already in OUT")
    args = ap.parse_args()
    out = (REPO / args.out).resolve()
    plan = str(REPO / args.plan)
    default_gains = str(REPO / "configs" / "gains_default.toml")
    report = []

    def run_once(gains, plant, d):
        if not (args.reuse and (d / "summary.json").exists()):
            experiment(plan, "--mode", "closed-loop", "--gains", gains, "--plant", plant, out=d)

    for key, plant_file in PLANTS:
        plant = str(REPO / "configs" / plant_file)
        d_def, d_tune, d_tuned = out / f"default_{key}", out / f"tune_{key}", out / f"tuned_{key}"
        run_once(default_gains, plant, d_def)
        if not (args.reuse and (d_tune / "gains.toml").exists()):
            run("tune", str(d_def), "--out", str(d_tune))
        run_once(str(d_tune / "gains.toml"), plant, d_tuned)
        tj = json.loads((d_tune / "tune.json").read_text())
        loop = next(iter(tj["axes"].values()))["check"].get("loop") or {}
        pred_steps = loop.get("run_predicted_step_settle_s") or []
        predicted = max((HOLD_S if v is None else v) for v in pred_steps) if pred_steps else max(
            a["check"]["chosen"]["predicted_worst_s"] or HOLD_S for a in tj["axes"].values())
        dflt, tuned = describe(f"default gains, {key}", d_def), describe(f"tuned gains, {key}", d_tuned)
        slower = [(i, a, b) for i, (a, b) in enumerate(zip(dflt["settle_s"], tuned["settle_s"]))
                  if (b if b is not None else HOLD_S) > 1.1 * (a if a is not None else HOLD_S)]
        report.append({"plant": key, "default": dflt, "tuned": tuned, "tuned_axes": list(tj["axes"]),
                       "speedup": dflt["mean_counted_s"] / tuned["mean_counted_s"],
                       "within_0_5": sum(v is not None and v <= 0.5 for v in tuned["settle_s"]),
                       "slower_than_default_10pct": slower, "predicted_worst_s": predicted,
                       "prediction_error": predicted / tuned["max_counted_s"] - 1.0})
        print((d_tune / "tune_report.txt").read_text().split("\n\n\n")[0][:3000])
    fmt = "{:10} {:>9} {:>9} {:>9} {:>11} {:>8} {:>10} {:>9} {:>9} {:>8} {:>10}"
    print(fmt.format("plant", "default", "tuned", "<=0.5 s", "mean s", "speedup", "over %", "slower>10", "pred wst",
                     "meas wst", "start ov %"))
    for r in report:
        d, t = r["default"], r["tuned"]
        print(fmt.format(r["plant"], f"{d['settled']}/{d['jogs']}", f"{t['settled']}/{t['jogs']}",
                         f"{r['within_0_5']}/{t['jogs']}", f"{d['mean_counted_s']:.3f}>{t['mean_counted_s']:.3f}",
                         f"{r['speedup']:.2f}x", f"{d['overshoot_percent']:.1f}>{t['overshoot_percent']:.1f}",
                         str(len(r["slower_than_default_10pct"])), f"{r['predicted_worst_s']:.3f}",
                         f"{t['max_counted_s']:.3f}",
                         f"{d['start_overshoot_percent']:.0f}>{t['start_overshoot_percent']:.0f}"))
    (out / "proof.json").write_text(json.dumps(report, indent=2))
    met = [r["within_0_5"] == r["tuned"]["jogs"] and r["speedup"] >= 1.5 and not r["slower_than_default_10pct"]
           and r["tuned"]["overshoot_percent"] <= 10.0 and abs(r["prediction_error"]) <= 0.2 for r in report]
    if all(met):
        import shutil
        shutil.copy(out / "tune_default" / "gains.toml", REPO / "configs" / "gains_tuned_sim.toml")
        print("every target met: configs/gains_tuned_sim.toml written")
    else:
        print("targets missed on: " + ", ".join(r["plant"] for r, ok in zip(report, met) if not ok)
              + " (configs/gains_tuned_sim.toml left as it was)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
