"""What a plate sag that the calibration does not model leaves behind: the fit on a sagging robot.

    .venv/bin/python benchmarks/calibration_sag.py [--sag-mm 0,0.05,0.1,0.3] [--exponent 1] [--plan PLAN.toml]

The calibration's model (tse_fb/calibration.py) has no sag term, and the robot file has none for the
controller either. This measures what happens when the real robot sags: the plant of
benchmarks/proof_calibrate.py (configs/plant_calibration.toml: per-scissor geometry, lead and zero
errors) with its sag set to each value at 1.17316 m and 11.34 kg (growing as (z / 1.17316) ** exponent,
bridges/plant.py), the poses of experiments/calibrate.toml put there open loop by the nominal robot,
markers through a misregistered Motive with 0.05 mm noise per frame averaged over 100 frames (no
backlash, no mocap bias: only the sag differs between rows). For each sag: the fit's marker residuals
(fit, validation) and the held-out absolute position error of the calibrated model against the truth
(every 5th pose), as in the proof.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bridges.plant import Plant, PlantConfig  # noqa: E402
from tse_fb import calibration as cb  # noqa: E402
from tse_fb import kinematics  # noqa: E402
from tse_fb.calibration_log import CalibrationSamples  # noqa: E402
from tse_fb.frames import RigidTransform  # noqa: E402
from tse_fb.plan import Plan  # noqa: E402
from tse_fb.sysconfig import SystemConfig  # noqa: E402

NOISE_M, FRAMES = 5e-5, 100


def samples_on(plant: Plant, nominal, m2b_cfg: RigidTransform, m2b_true: RigidTransform, poses, seed=0,
               bias=None):
    """Static samples of ``poses`` reached open loop with the nominal model on ``plant``; ``bias``: a
    systematic marker error of the Motive frame (markers (n, 3, 3) -> their error), added before the noise."""
    rng = np.random.default_rng(seed)
    q = kinematics.inverse(poses, nominal)                      # what the open loop commands (encoder slides)
    truth, keep = [], []
    for k, qk in enumerate(q):
        try:
            truth.append(plant._solve(plant.true_slides(qk), poses[k]))
            keep.append(k)
        except kinematics.WorkspaceError:
            continue
    truth, q = np.array(truth), q[keep]
    motive = m2b_true.inverse().apply(plant.markers(truth))
    if bias is not None:
        motive = motive + bias(motive)
    motive = motive + rng.normal(0, NOISE_M / np.sqrt(FRAMES), motive.shape)
    n = len(q)
    return CalibrationSamples(
        markers_motive_m=motive, markers_base_m=m2b_cfg.apply(motive), marker_std_m=np.full((n, 3, 3), NOISE_M),
        frame_counts=np.full(n, FRAMES), q_m=q, q_std_m=np.zeros((n, 6)), truth_pose=truth, truth_q_m=q,
        step_index=np.arange(n), hold_start_ns=np.zeros(n, int), hold_end_ns=np.ones(n, int), mocap2base=m2b_cfg,
        source="synthetic")


def holdout_mm(cal, s, nominal) -> tuple[float, float]:
    """RMS and max position error (mm) of the calibrated model at the validation poses."""
    g = cal.geometry
    a, n = g.actuators, nominal.actuators
    counts = np.asarray(n.zero_counts) + s.q_m * np.asarray(n.direction) * np.asarray(n.counts_per_m)
    q_cal = (counts - np.asarray(a.zero_counts)) * np.asarray(a.direction) / np.asarray(a.counts_per_m)
    err = np.array([np.linalg.norm(kinematics.forward(q_cal[k], g, guess=s.truth_pose[k])[:3] - s.truth_pose[k, :3])
                    for k in cal.val_idx]) * 1e3
    return float(np.sqrt(np.mean(err ** 2))), float(err.max())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sag-mm", default="0,0.05,0.1,0.3", help="sag at the reference height and payload (mm)")
    ap.add_argument("--exponent", type=float, default=1.0)
    ap.add_argument("--plan", default=str(REPO / "experiments" / "calibrate.toml"), help="the poses (a plan TOML)")
    ap.add_argument("--out", default="benchmarks/results/calibration_sag.json")
    args = ap.parse_args()
    system = SystemConfig(REPO / "configs" / "sim.toml")
    nominal = system.robot()
    m2b_cfg = RigidTransform(**{k: tuple(map(tuple, v)) if k == "rotation" else tuple(v)
                                for k, v in system.data["mocap"]["mocap2base"].items()})
    # the proof's misregistration: 0.3 deg about x, 0.5 deg about z, (2, -1, 1.5) mm, on the base side
    rx, rz = np.radians(0.3), np.radians(0.5)
    Rx = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
    Rz = np.array([[np.cos(rz), -np.sin(rz), 0], [np.sin(rz), np.cos(rz), 0], [0, 0, 1]])
    off = RigidTransform(tuple(map(tuple, (Rz @ Rx).tolist())), (0.002, -0.001, 0.0015))
    m2b_true = RigidTransform(tuple(map(tuple, (off.R @ m2b_cfg.R).tolist())),
                              tuple((off.R @ m2b_cfg.t + off.t).tolist()))
    poses = np.array([t["pose"] for t in Plan.from_toml(args.plan).targets()])
    base = PlantConfig.from_toml(REPO / "configs" / "plant_calibration.toml")
    base = dataclasses.replace(base, backlash_m=(0.0,) * 6)
    rows = []
    for sag_mm in (float(v) for v in args.sag_mm.split(",")):
        plant = Plant(dataclasses.replace(base, sag_at_ref_m=sag_mm * 1e-3, sag_exponent=args.exponent))
        s = samples_on(plant, nominal, m2b_cfg, m2b_true, poses)
        t0 = time.perf_counter()
        cal = cb.fit(s, nominal)
        rms, mx = holdout_mm(cal, s, nominal)
        sag_lo_hi = [float(plant.config.sag_m(z)) * 1e3 for z in (s.truth_pose[:, 2].min(), s.truth_pose[:, 2].max())]
        row = {"sag_at_ref_mm": sag_mm, "exponent": args.exponent, "poses": s.n,
               "sag_over_plan_mm": sag_lo_hi, "fit_rms_mm": cal.fit_rms_m * 1e3,
               "validation_rms_mm": cal.val_rms_m * 1e3, "validation_max_mm": cal.val_max_m * 1e3,
               "holdout_abs_rms_mm": rms, "holdout_abs_max_mm": mx, "outliers": len(cal.outliers),
               "m2b_trans_err_mm": float(np.linalg.norm(cal.registration.t - m2b_true.t) * 1e3),
               "fit_s": time.perf_counter() - t0}
        rows.append(row)
        print(json.dumps(row), flush=True)
    Path(REPO / args.out).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
