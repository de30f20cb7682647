"""The calibration's proof on the built-in simulation: calibrate a misregistered, per-scissor-errored robot.

    .venv/bin/python benchmarks/proof_calibrate.py [--out runs/proof_calibrate] [--bias off,on]

The plant is configs/plant_calibration.toml: per-scissor L (-14.5, -15, -13.8 mm), l0 (+0.6, +0.5,
+0.65 mm), d (-4 mm), slide-intersection offsets up to 0.9 mm, slide yaws (2, -1.5, -0.5 mrad) and
marker placement errors up to 0.5 mm; lead errors -2 to -4 % and zero offsets up to 30 um; 4 um
backlash; and the issue's misregistration of the simulated Motive (0.3 deg about x, 0.5 deg about z,
(2, -1, 1.5) mm) while the config's [mocap.mocap2base] stays as shipped.

The sim config is configs/sim.toml with three changes, stated here:
- marker noise 0.05 mm per axis instead of 0.3 mm: real Prime cameras measure 0.02-0.07 mm
  (issue 14); with 0.3 mm the registration's z translation has a sigma of ~0.3 mm over this plan;
- cameras without exposure stamps (camera_timestamps = false, capture_time = "fixed") with a true
  mid-exposure -> transmit latency of 8 ms, and the config's fixed_delay_s left at 0: the delay must
  come from the calibration (its reported value goes into the calibrated config, the lab's step);
- the estimator's plausibility bounds (max_model_error_m/_rad, max_model_change_m/_rad) 0.2 m and
  0.2 rad instead of 25 mm / 0.1 rad and 10 mm / 0.03 rad: the uncalibrated,
  misregistered robot's true pose is up to 117 mm and 6.1 deg from its encoder pose at the
  plan's lowest, widest poses (the shipped bounds fit a calibrated robot);
- for the "bias on" pass, [motive_sim.bias] enabled (seed 1, 0.1 mm across / 0.3 mm along the line
  of sight, as configs/sim.toml describes it).

Per pass: experiments/calibrate.toml open loop; `tse-fb calibrate`; experiments/paper_jog.toml open and
closed loop with the shipped (uncalibrated) files and with RUN/calibration/config.toml. Every error is
against the simulation's truth (sim/truth in the log, summary.json). The held-out absolute pose error
is the calibrated model's pose (forward kinematics of the encoder slides through the calibrated
actuators) against the true pose at the calibration's validation poses (every 5th, not fitted): the
error an open-loop move to an absolute pose would have at those poses.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tse_fb.config import dumps_toml, read_toml  # noqa: E402

PLANT = REPO / "configs" / "plant_calibration.toml"
NOISE_M = 0.00005
LATENCY_S = 0.008
TARGETS = {"ratio": 0.005, "holdout_rms_mm": 0.3, "closed_rms_mm": 0.1, "m2b_deg": 0.02, "m2b_mm": 0.1,
           "delay_ms": 0.5, "calibrate_s": 30.0, "bias_margin_mm": 0.05}


def run(*argv: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "tse_fb", *argv], cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        print(proc.stdout[-3000:], proc.stderr[-3000:], file=sys.stderr)
        raise SystemExit(f"tse-fb {' '.join(argv[:2])} failed ({proc.returncode})")
    return proc


FRESH = False


def experiment(*argv: str, out: Path, attempts: int = 3) -> dict:
    """A run; again (up to ``attempts``) when the drives stopped during it (a starved process on a busy machine).
    A finished run already in ``out`` is reused unless --fresh."""
    done = out / "summary.json"
    if not FRESH and done.exists() and not json.loads(done.read_text()).get("failure"):
        return json.loads(done.read_text())
    for _ in range(attempts):
        proc = subprocess.run([sys.executable, "-m", "tse_fb", "experiment", "run", *argv, "--out", str(out),
                               "--no-progress"], cwd=REPO, capture_output=True, text=True)
        path = out / "summary.json"
        s = json.loads(path.read_text()) if path.exists() else {"failure": proc.stderr[-500:]}
        if not s.get("failure"):
            return s
        print(f"  {out.name}: {s['failure']}; run again", file=sys.stderr, flush=True)
    return s


def sim_config(out: Path, bias: bool) -> Path:
    """configs/sim.toml with the proof's changes (module doc), its paths absolute."""
    src = REPO / "configs" / "sim.toml"
    data = read_toml(src)
    data["robot_file"] = str((src.parent / data["robot_file"]).resolve())
    for section, key in (("drives", "plant_file"), ("control", "gains_file")):
        if data.get(section, {}).get(key):
            data[section][key] = str((src.parent / data[section][key]).resolve())
    data["drives"]["plant_file"] = str(PLANT)
    ms = data["motive_sim"]
    ms["noise_m"] = NOISE_M
    ms["latency_s"] = LATENCY_S
    ms["camera_timestamps"] = False
    ms["bias"]["enabled"] = bias
    # the plausibility bound on mocap vs encoder pose: an uncalibrated robot, misregistered, is 31 mm off
    # at the plan's widest poses (the shipped 25 mm fits a calibrated one)
    data["control"]["estimator"]["max_model_error_m"] = 0.2
    data["control"]["estimator"]["max_model_error_rad"] = 0.2
    data["control"]["estimator"]["max_model_change_m"] = 0.2   # the model error changes that much across the plan
    data["control"]["estimator"]["max_model_change_rad"] = 0.2
    data["mocap"]["natnet"]["capture_time"] = "fixed"
    data["mocap"]["natnet"]["fixed_delay_s"] = 0.0
    path = out / f"sim_bias_{'on' if bias else 'off'}.toml"
    path.write_text(dumps_toml(data))
    return path


def truth_registration(cfg_path: Path):
    """The simulation's true Motive -> base (the inverse of motive_sim's true base -> Motive)."""
    from bridges.motive_sim import MotiveSimConfig, true_base2motive
    from tse_fb.sysconfig import SystemConfig
    system = SystemConfig(cfg_path)
    return true_base2motive(system, system.section("motive_sim", MotiveSimConfig)).inverse()


def rot_deg(R1, R2) -> float:
    c = (np.trace(np.asarray(R1) @ np.asarray(R2).T) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def holdout_error_mm(cal_run: Path, cal_dir: Path) -> tuple[float, float, int]:
    """RMS and max position error (mm) of the calibrated model at the validation poses, against the truth."""
    from tse_fb import kinematics
    from tse_fb.calibration import VALIDATION_EVERY
    from tse_fb.calibration_log import calibration_samples
    from tse_fb.geometry import Geometry
    from tse_fb.sysconfig import SystemConfig
    s = calibration_samples(cal_run)
    nominal = SystemConfig(cal_run / "config.toml").robot().actuators
    g = Geometry.from_toml(cal_dir / "robot.toml")
    a, n = g.actuators, nominal
    counts = np.asarray(n.zero_counts) + s.q_m * np.asarray(n.direction) * np.asarray(n.counts_per_m)
    q_cal = (counts - np.asarray(a.zero_counts)) * np.asarray(a.direction) / np.asarray(a.counts_per_m)
    val = np.arange(VALIDATION_EVERY - 1, s.n, VALIDATION_EVERY)
    err = []
    for k in val:
        p = kinematics.forward(q_cal[k], g, guess=s.truth_pose[k])
        err.append(np.linalg.norm(p[:3] - s.truth_pose[k, :3]) * 1e3)
    err = np.array(err)
    return float(np.sqrt(np.mean(err ** 2))), float(err.max()), len(val)


def bias_at_targets_mm(cfg_path: Path, jog_run: Path) -> float:
    """RMS over the jog targets of the mocap's own bias of the plate position (mean of the three markers'
    bias, base frame): the floor no calibration against this sensor removes."""
    from bridges.motive_bias import MarkerBias
    from bridges.motive_sim import MotiveSimConfig, true_base2motive
    from bridges.plant import Plant, PlantConfig
    from tse_fb import kinematics
    from tse_fb.sysconfig import SystemConfig
    system = SystemConfig(cfg_path)
    sim = system.section("motive_sim", MotiveSimConfig)
    if not sim.bias.enabled:
        return 0.0
    b2m = true_base2motive(system, sim)
    bias = MarkerBias(sim.bias)
    geom = Plant(PlantConfig.from_toml(PLANT)).geometry
    s = json.loads((jog_run / "summary.json").read_text())
    pos = np.asarray(s["start"]["target_m"]) + np.cumsum([st["desired_m"] for st in s["steps"]], axis=0)
    out = []
    for p in pos:
        mk = kinematics.markers(np.array([*p, 0.0, 0.0, 0.0]), geom)
        b = bias(b2m.apply(mk)) @ b2m.R   # Motive-frame bias back into the base frame (a direction)
        out.append(np.linalg.norm(b.mean(axis=0)) * 1e3)
    return float(np.sqrt(np.mean(np.square(out))))


def jog_row(s: dict) -> dict:
    st = s["steps"]
    settle = [x["settle_s"] for x in st]
    done = [v for v in settle if v is not None]
    errs = np.array([x["final_error_truth_m"] for x in st if x["final_error_truth_m"] is not None]) * 1e3
    r = s["ratio_achieved_over_desired"]
    return {"ratios": [r.get(a) for a in "xyz"], "rms_mm": (s["rms_final_error_truth_m"] or float("nan")) * 1e3,
            "within_0.1mm": int((errs <= 0.1).sum()), "jogs": len(st), "settled": len(done),
            "mean_settle_s": float(np.mean(done)) if done else None, "max_settle_s": s["max_settle_s"],
            "failure": s.get("failure")}


def one_pass(out: Path, bias: bool) -> dict:
    tag = "bias on" if bias else "bias off"
    out.mkdir(parents=True, exist_ok=True)
    cfg = sim_config(out, bias)
    res = {"pass": tag, "noise_mm": NOISE_M * 1e3, "true_latency_ms": LATENCY_S * 1e3}
    t0 = time.time()
    s = experiment(str(REPO / "experiments" / "calibrate.toml"), "--mode", "open-loop", "--config", str(cfg),
                   "--plant", str(PLANT), out=out / "calrun")
    res["calibration_run"] = {"failure": s.get("failure"), "wall_s": time.time() - t0}
    print(f"[{tag}] calibration run done in {time.time() - t0:.0f} s ({s.get('failure') or 'ok'})", flush=True)
    t0 = time.perf_counter()
    proc = run("calibrate", str(out / "calrun"), "--out", str(out / "calrun" / "calibration"))
    res["calibrate_wall_s"] = time.perf_counter() - t0
    print(proc.stdout, proc.stderr, flush=True)
    cal_dir = out / "calrun" / "calibration"
    cal = json.loads((cal_dir / "calibration.json").read_text())
    res["calibrate_seconds_inside"] = cal["seconds"]
    res["poses"] = cal["poses"]
    res["residual_mm"] = cal["residual_mm"]
    # the registration against the truth
    truth = truth_registration(out / "calrun" / "config.toml")
    m2b = read_toml(cal_dir / "mocap2base.toml")["mocap"]["mocap2base"]
    res["m2b_rot_err_deg"] = rot_deg(m2b["rotation"], truth.R)
    res["m2b_trans_err_mm"] = float(np.linalg.norm(np.asarray(m2b["translation_m"]) - truth.t) * 1e3)
    shipped = read_toml(cfg)["mocap"]["mocap2base"]
    res["m2b_shipped_rot_err_deg"] = rot_deg(shipped["rotation"], truth.R)
    res["m2b_shipped_trans_err_mm"] = float(np.linalg.norm(np.asarray(shipped["translation_m"]) - truth.t) * 1e3)
    # the delay (camera_timestamps off, fixed_delay_s configured 0, true latency 8 ms)
    d = cal["delay"]
    res["delay_config_value_ms"] = d.get("config_value_s", float("nan")) * 1e3
    res["delay_err_ms"] = res["delay_config_value_ms"] - LATENCY_S * 1e3
    # the lab's step: the reported fixed_delay_s into the calibrated config
    calcfg = read_toml(cal_dir / "config.toml")
    calcfg["mocap"]["natnet"]["fixed_delay_s"] = d["config_value_s"]
    calcfg_path = cal_dir / "config_with_delay.toml"
    calcfg_path.write_text(dumps_toml(calcfg))
    res["holdout_rms_mm"], res["holdout_max_mm"], res["holdout_n"] = holdout_error_mm(out / "calrun", cal_dir)
    plan = str(REPO / "experiments" / "paper_jog.toml")
    for files, path in (("uncalibrated", cfg), ("calibrated", calcfg_path)):
        for mode in ("open-loop", "closed-loop"):
            s = experiment(plan, "--mode", mode, "--config", str(path), "--plant", str(PLANT),
                           out=out / f"jog_{files}_{mode}")
            res[f"{files} {mode}"] = jog_row(s)
            print(f"[{tag}] {files} {mode}: {res[f'{files} {mode}']}", flush=True)
    res["bias_rms_at_targets_mm"] = bias_at_targets_mm(cfg, out / "jog_calibrated_closed-loop")
    return res


def verdicts(r: dict) -> list[tuple[str, str, bool]]:
    T = TARGETS
    ol, cl, clu = r["calibrated open-loop"], r["calibrated closed-loop"], r["uncalibrated closed-loop"]
    ratio_err = max(abs(x - 1) for x in ol["ratios"] if x is not None)
    floor = r["bias_rms_at_targets_mm"]
    slower = (cl["max_settle_s"] or math.inf) - (clu["max_settle_s"] or math.inf)
    rows = [
        ("open-loop jog ratios (calibrated), worst |r - 1|", f"{ratio_err * 100:.2f} % ({', '.join(f'{x:.4f}' for x in ol['ratios'])})",
         ratio_err <= T["ratio"]),
        ("open-loop absolute error, held-out poses, RMS", f"{r['holdout_rms_mm']:.3f} mm (max {r['holdout_max_mm']:.3f}, "
         f"{r['holdout_n']} poses)", r["holdout_rms_mm"] <= T["holdout_rms_mm"]),
        ("closed-loop RMS final error vs truth (calibrated)", f"{cl['rms_mm']:.4f} mm ({cl['within_0.1mm']}/{cl['jogs']} "
         f"within 0.1 mm; uncalibrated {clu['rms_mm']:.3f} mm)",
         cl["rms_mm"] <= T["closed_rms_mm"] + floor),
        ("mocap2base rotation error", f"{r['m2b_rot_err_deg']:.4f} deg (shipped {r['m2b_shipped_rot_err_deg']:.3f})",
         r["m2b_rot_err_deg"] <= T["m2b_deg"]),
        ("mocap2base translation error", f"{r['m2b_trans_err_mm']:.3f} mm (shipped {r['m2b_shipped_trans_err_mm']:.3f})",
         r["m2b_trans_err_mm"] <= T["m2b_mm"]),
        ("delay (fixed_delay_s) vs the true 8 ms", f"{r['delay_config_value_ms']:.2f} ms ({r['delay_err_ms']:+.2f})",
         abs(r["delay_err_ms"]) <= T["delay_ms"]),
        ("closed-loop settle (mean, slowest), calibrated vs uncalibrated",
         f"{cl['mean_settle_s']}, {cl['max_settle_s']} s vs {clu['mean_settle_s']}, {clu['max_settle_s']} s "
         f"({cl['settled']}/{cl['jogs']} vs {clu['settled']}/{clu['jogs']} settled)",
         cl["settled"] >= clu["settled"] and (clu["max_settle_s"] is None or slower <= 0.0)),
        ("tse-fb calibrate time", f"{r['calibrate_wall_s']:.1f} s wall ({r['poses']['fit'] + r['poses']['validation']} poses)",
         r["calibrate_wall_s"] <= T["calibrate_s"]),
    ]
    if floor:
        rows.append(("closed-loop error above the mocap's own bias RMS at the targets",
                     f"{cl['rms_mm'] - floor:+.4f} mm (bias RMS {floor:.4f} mm)", cl["rms_mm"] - floor <= T["bias_margin_mm"]))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/proof_calibrate")
    ap.add_argument("--bias", default="off,on", help="passes to run: off, on or both")
    ap.add_argument("--fresh", action="store_true", help="run again what a previous run left finished in --out")
    args = ap.parse_args()
    global FRESH
    FRESH = args.fresh
    out = (REPO / args.out).resolve()
    results = []
    for b in args.bias.split(","):
        r = one_pass(out / f"bias_{b}", b == "on")
        results.append(r)
        (out / "proof.json").write_text(json.dumps(results, indent=1, default=str))
        print(f"\n=== {r['pass']} ===")
        for name, value, ok in verdicts(r):
            print(f"{'PASS' if ok else 'MISS'}  {name}: {value}")
        for k in ("uncalibrated open-loop", "calibrated open-loop", "uncalibrated closed-loop", "calibrated closed-loop"):
            print(f"      {k}: {r[k]}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
