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
  come from the calibration (its reported value goes into the calibrated config, the lab's step).
  Without exposure stamps a frame's age is its arrival time less the fixed delay, and on this busy
  machine the simulated cameras' frames arrive late by a varying amount (0.4-2 ms on average per run,
  measured from the frame numbers, which the simulation exposes at an exact rate), and the simulated
  Motive's markers can trail its truth stream a little more. The delay is checked against the frames'
  true age: the shift that aligns the recorded markers with the plant's true motion (sim/truth, true
  geometry, true registration), and reported against the 8 ms and against 8 ms + the mean lateness;
- for the paper_jog runs with the uncalibrated files only, the estimator's plausibility bounds
  (max_model_error_m/_rad, max_model_change_m/_rad) 0.2 m and 0.2 rad instead of 25 mm / 0.1 rad
  and 10 mm / 0.03 rad, so that the uncalibrated closed loop runs at all (the shipped bounds fit a
  calibrated robot). The calibration run keeps the shipped bounds: it runs open loop, which does not
  use the mocap, so the estimator's fault over the uncalibrated robot's large model error is reported
  and does not stop it; the calibrated config (made from the calibration run's) has them too;
- for the "bias on" pass, [motive_sim.bias] enabled (seed 1, 0.1 mm across / 0.3 mm along the line
  of sight, as configs/sim.toml describes it).

The paper_jog runs use the shipped calibration (plain least squares, [mocap.error] off). In both passes
the same calibration run is calibrated again with the measurement model on ([mocap.error],
tse_fb/mocap_error.py), stating the simulated sensor's line of sight, its bounds 0.1 / 0.3 mm as
standard deviations and its shortest wavelength 1 m: what a lab states about its cameras, never the
field itself (its seed). For that calibration the registration, the held-out absolute error and the
closed-loop error predicted at the targets are reported (the prediction matched the measured closed
loop to 0.001 mm on the runs that measured both).

Bias on, two floors are printed, labelled: the issue's (the RMS of the mocap's own bias at the targets,
the closed loop to stay within 0.05 mm above it) and the floor a calibration that knew the robot
exactly would leave (the bias at the targets less its rigid fit over the calibration poses: Motive's
frame is arbitrary, so a rigid part of the bias is a registration to any calibration). Beside them the
closed-loop error at the targets predicted from the calibrated files, split into the bias, the
registration error and the marker placement error (``target_decomposition_mm``).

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


def sim_config(out: Path, bias: bool, wide_bounds: bool = False, error_model: bool = False) -> Path:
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
    if error_model:  # the sensor's stated error, for the calibration's measurement model
        b = ms["bias"]
        data["mocap"]["error"] = {"enabled": True, "line_of_sight": b["line_of_sight"], "across_m": b["across_m"],
                                  "along_m": b["along_m"], "wavelength_m": b["wavelength_m"]}
    if wide_bounds:  # the uncalibrated closed loop: mocap and encoders disagree beyond the shipped bounds
        est = data["control"]["estimator"]
        est["max_model_error_m"] = est["max_model_error_rad"] = 0.2
        est["max_model_change_m"] = est["max_model_change_rad"] = 0.2
    data["mocap"]["natnet"]["capture_time"] = "fixed"
    data["mocap"]["natnet"]["fixed_delay_s"] = 0.0
    path = out / f"sim_bias_{'on' if bias else 'off'}{'_wide' if wide_bounds else ''}{'_model' if error_model else ''}.toml"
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


def sigma_tz_mm(cal_dir: Path) -> float:
    """The standard deviation calibration.json states for the registration's z translation (mm)."""
    cal = json.loads((cal_dir / "calibration.json").read_text())
    return next(p["sigma"] for p in cal["parameters"] if p["name"] == "registration.tz")


def target_decomposition_mm(cfg_path: Path, cal_run: Path, cal_dir: Path, jog_run: Path) -> dict:
    """What the closed loop's error at the jog targets is made of (RMS over the targets, mm; no run needed).

    The closed loop drives the plate position it makes of the markers onto the target, so at a target
    its error is that position's error. ``predicted``: the calibrated registration and marker placement on
    the biased markers; ``bias_only``: the true ones on the biased markers; ``registration_only`` and
    ``markers_only``: the calibrated one of each on unbiased markers. ``rigid_floor``: a calibration that
    knew the robot exactly: the registration fitted (rigid least squares) to the calibration run's
    recorded markers against the true markers of its fit poses, on the biased markers at the targets.
    Motive's frame is arbitrary, so the rigid part of the bias over the calibration poses is a registration
    to any calibration against this sensor; what it leaves at the targets is the floor none removes."""
    from bridges.motive_bias import MarkerBias
    from bridges.motive_sim import MotiveSimConfig, true_base2motive
    from bridges.plant import Plant, PlantConfig
    from tse_fb import kinematics
    from tse_fb.calibration import VALIDATION_EVERY
    from tse_fb.calibration_log import calibration_samples
    from tse_fb.frames import RigidTransform, pose_from_markers
    from tse_fb.geometry import Geometry
    from tse_fb.sysconfig import SystemConfig
    system = SystemConfig(cfg_path)
    sim = system.section("motive_sim", MotiveSimConfig)
    b2m = true_base2motive(system, sim)
    m2b_true = b2m.inverse()
    bias = MarkerBias(sim.bias)
    true_g = Plant(PlantConfig.from_toml(PLANT)).geometry
    cal_g = Geometry.from_toml(cal_dir / "robot.toml")
    m = read_toml(cal_dir / "mocap2base.toml")["mocap"]["mocap2base"]
    cal_reg = RigidTransform(tuple(map(tuple, m["rotation"])), tuple(m["translation_m"]))
    s = json.loads((jog_run / "summary.json").read_text())
    pos = np.asarray(s["start"]["target_m"]) + np.cumsum([st["desired_m"] for st in s["steps"]], axis=0)
    targets = np.array([[*p, 0.0, 0.0, 0.0] for p in pos])

    def motive(poses, biased=True):
        mk = b2m.apply(kinematics.markers(poses, true_g))
        return mk + bias(mk) if biased else mk

    def err(reg, g, biased=True):
        est = pose_from_markers(reg.apply(motive(targets, biased)), g)
        return float(np.sqrt(np.mean(np.sum((est[:, :3] - targets[:, :3]) ** 2, axis=1)))) * 1e3

    cs = calibration_samples(cal_run)
    fit = np.setdiff1d(np.arange(cs.n), np.arange(VALIDATION_EVERY - 1, cs.n, VALIDATION_EVERY))
    src = cs.markers_motive_m[fit].reshape(-1, 3)
    dst = kinematics.markers(cs.truth_pose[fit], true_g).reshape(-1, 3)
    c_s, c_d = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - c_s).T @ (dst - c_d))
    R = Vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
    rigid = RigidTransform(tuple(map(tuple, R.tolist())), tuple((c_d - R @ c_s).tolist()))
    return {"predicted": err(cal_reg, cal_g), "bias_only": err(m2b_true, true_g),
            "registration_only": err(cal_reg, true_g, False), "markers_only": err(m2b_true, cal_g, False),
            "rigid_floor": err(rigid, true_g),
            "rigid_floor_registration_mm": float(np.linalg.norm(np.asarray(rigid.t) - m2b_true.t) * 1e3)}


def frame_lateness_ms(run: Path, rate_hz: float) -> dict:
    """How late the frames of a run arrived beyond their earliest (ms): the simulated cameras expose every
    1 / rate_hz exactly, so received - frame_number / rate_hz is the transmit time plus the lateness of a
    frame (the sender or receiver scheduled late on a busy machine), measured from its 0.5 % quantile."""
    from tse_fb.log_columns import Field, read_columns
    fr = read_columns(run / "log.mcap", {"mocap/markers": (Field("frame_number", "int"),
                                                           Field("received_ns", "int"))})["mocap/markers"]
    k = np.asarray(fr["frame_number"], np.int64)
    r = np.asarray(fr["received_ns"], np.int64)
    x = (r - r[0] - np.round(k * 1e9 / rate_hz).astype(np.int64)) * 1e-6
    late = x - np.percentile(x, 0.5)
    return {"mean": float(late.mean()), "median": float(np.median(late)), "p99": float(np.percentile(late, 99))}


def frame_age_vs_truth_ms(run: Path) -> float:
    """The frames' true age on arrival (ms): the shift that aligns the recorded markers, put back into the
    true base frame (the bridge's mocap2base undone, then the simulated Motive's true base -> Motive), with
    the plant's true pose from its true slides (sim/truth), on the plant's true geometry; the same
    alignment as tse_fb.mocap_delay, with the truth in place of the calibrated model and the encoders."""
    from bridges.motive_sim import MotiveSimConfig, true_base2motive
    from bridges.plant import Plant, PlantConfig
    from tse_fb.frames import RigidTransform
    from tse_fb.log_columns import Field, read_columns
    from tse_fb.mocap_delay import estimate_delay
    from tse_fb.sysconfig import SystemConfig
    system = SystemConfig(run / "config.toml")
    b2m = true_base2motive(system, system.section("motive_sim", MotiveSimConfig))
    m = system.data["mocap"]["mocap2base"]
    m2b = RigidTransform(tuple(map(tuple, m["rotation"])), tuple(m["translation_m"]))
    d = read_columns(run / "log.mcap", {
        "sim/truth": (Field("q_true_m", count=6), Field("stamp_ns", "int")),
        "mocap/markers": (Field("markers_base_m", count=9), Field("valid", "bool", 3), Field("received_ns", "int"),
                          Field("stamp_ns", "int"))})
    tr, fr = d["sim/truth"], d["mocap/markers"]
    v = fr["valid"].astype(bool).all(axis=1)
    mk = b2m.inverse().apply(m2b.inverse().apply(fr["markers_base_m"][v].reshape(-1, 3, 3)))
    e = estimate_delay(fr["stamp_ns"][v], mk, tr["stamp_ns"], np.asarray(tr["q_true_m"], float),
                       Plant(PlantConfig.from_toml(PLANT)).geometry, received_ns=fr["received_ns"][v])
    return e.value_s * 1e3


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
    # the frames' true mean age on arrival: the 8 ms latency plus how late they came on this machine
    late = frame_lateness_ms(out / "calrun", read_toml(cfg)["motive_sim"].get("rate_hz", 100.0))
    res["frame_lateness_ms"] = late
    res["delay_latency_plus_lateness_ms"] = LATENCY_S * 1e3 + late["mean"]
    res["delay_true_age_ms"] = frame_age_vs_truth_ms(out / "calrun")
    res["delay_err_vs_true_age_ms"] = res["delay_config_value_ms"] - res["delay_true_age_ms"]
    # the lab's step: the reported fixed_delay_s into the calibrated config
    calcfg = read_toml(cal_dir / "config.toml")
    calcfg["mocap"]["natnet"]["fixed_delay_s"] = d["config_value_s"]
    calcfg_path = cal_dir / "config_with_delay.toml"
    calcfg_path.write_text(dumps_toml(calcfg))
    res["holdout_rms_mm"], res["holdout_max_mm"], res["holdout_n"] = holdout_error_mm(out / "calrun", cal_dir)
    res["sigma_tz_mm"] = sigma_tz_mm(cal_dir)
    plan = str(REPO / "experiments" / "paper_jog.toml")
    for files, path in (("uncalibrated", sim_config(out, bias, wide_bounds=True)), ("calibrated", calcfg_path)):
        for mode in ("open-loop", "closed-loop"):
            s = experiment(plan, "--mode", mode, "--config", str(path), "--plant", str(PLANT),
                           out=out / f"jog_{files}_{mode}")
            res[f"{files} {mode}"] = jog_row(s)
            print(f"[{tag}] {files} {mode}: {res[f'{files} {mode}']}", flush=True)
    res["bias_rms_at_targets_mm"] = bias_at_targets_mm(cfg, out / "jog_calibrated_closed-loop")
    res["target_decomposition_mm"] = target_decomposition_mm(cfg, out / "calrun", cal_dir,
                                                             out / "jog_calibrated_closed-loop")
    # the same run calibrated with the measurement model (the simulated sensor's stated error)
    alt = out / "calrun" / "calibration_with_error_model"
    t0 = time.perf_counter()
    alt_cfg = read_toml(out / "calrun" / "config.toml")  # the run's own config, the sensor's stated error added
    alt_cfg["mocap"]["error"] = read_toml(sim_config(out, bias, error_model=True))["mocap"]["error"]
    (out / "calrun" / "config_with_error_model.toml").write_text(dumps_toml(alt_cfg))
    run("calibrate", str(out / "calrun"), "--config", str(out / "calrun" / "config_with_error_model.toml"),
        "--out", str(alt))
    m2b = read_toml(alt / "mocap2base.toml")["mocap"]["mocap2base"]
    h_rms, h_max, _ = holdout_error_mm(out / "calrun", alt)
    res["with_error_model"] = {
        "calibrate_wall_s": time.perf_counter() - t0, "m2b_rot_err_deg": rot_deg(m2b["rotation"], truth.R),
        "m2b_trans_err_mm": float(np.linalg.norm(np.asarray(m2b["translation_m"]) - truth.t) * 1e3),
        "holdout_rms_mm": h_rms, "holdout_max_mm": h_max, "sigma_tz_mm": sigma_tz_mm(alt),
        "target_decomposition_mm": target_decomposition_mm(cfg, out / "calrun", alt,
                                                           out / "jog_calibrated_closed-loop")}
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
        (f"delay (fixed_delay_s) vs the frames' true age {r['delay_true_age_ms']:.2f} ms (aligned on the truth; "
         f"8 ms latency + mean late arrival {r['frame_lateness_ms']['mean']:.2f} ms = "
         f"{r['delay_latency_plus_lateness_ms']:.2f})",
         f"{r['delay_config_value_ms']:.2f} ms ({r['delay_err_vs_true_age_ms']:+.2f}; vs 8 ms {r['delay_err_ms']:+.2f})",
         abs(r["delay_err_vs_true_age_ms"]) <= T["delay_ms"]),
        ("closed-loop settle (mean, slowest), calibrated vs uncalibrated",
         f"{cl['mean_settle_s']}, {cl['max_settle_s']} s vs {clu['mean_settle_s']}, {clu['max_settle_s']} s "
         f"({cl['settled']}/{cl['jogs']} vs {clu['settled']}/{clu['jogs']} settled)",
         cl["settled"] >= clu["settled"] and (clu["max_settle_s"] is None or slower <= 0.0)),
        ("tse-fb calibrate time", f"{r['calibrate_wall_s']:.1f} s wall ({r['poses']['fit'] + r['poses']['validation']} poses)",
         r["calibrate_wall_s"] <= T["calibrate_s"]),
    ]
    if floor:
        dec = r["target_decomposition_mm"]
        rows.append(("closed-loop error above the issue's floor, the mocap's own bias RMS at the targets",
                     f"{cl['rms_mm'] - floor:+.4f} mm (bias RMS {floor:.4f} mm)", cl["rms_mm"] - floor <= T["bias_margin_mm"]))
        rows.append(("closed-loop error above the floor of a calibration that knew the robot exactly (the bias at "
                     "the targets less its rigid fit over the calibration poses)",
                     f"{cl['rms_mm'] - dec['rigid_floor']:+.4f} mm (that floor {dec['rigid_floor']:.4f} mm)",
                     cl["rms_mm"] - dec["rigid_floor"] <= T["bias_margin_mm"]))
    return rows


def decomposition_text(r: dict) -> str:
    d = r["target_decomposition_mm"]
    text = (f"      at the targets, predicted from the calibrated files (RMS, mm): {d['predicted']:.4f}; the bias alone "
            f"{d['bias_only']:.4f}, the registration error alone {d['registration_only']:.4f}, the marker placement "
            f"alone {d['markers_only']:.4f}; exact-robot floor {d['rigid_floor']:.4f} (its registration "
            f"{d['rigid_floor_registration_mm']:.3f} mm off)")
    w = r.get("with_error_model")
    if w:
        text += (f"\n      the same run calibrated with [mocap.error] on: mocap2base "
                 f"{w['m2b_rot_err_deg']:.4f} deg / {w['m2b_trans_err_mm']:.3f} mm, held-out absolute "
                 f"{w['holdout_rms_mm']:.3f} mm, closed loop predicted {w['target_decomposition_mm']['predicted']:.4f} mm "
                 f"(the registration alone {w['target_decomposition_mm']['registration_only']:.4f}); registration z sigma "
                 f"stated {w['sigma_tz_mm']:.3f} mm (plain fit: {r['sigma_tz_mm']:.3f} mm)")
    return text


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
        print(decomposition_text(r))
        for k in ("uncalibrated open-loop", "calibrated open-loop", "uncalibrated closed-loop", "calibrated closed-loop"):
            print(f"      {k}: {r[k]}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
