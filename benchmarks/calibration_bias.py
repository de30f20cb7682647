"""What a smooth mocap bias leaves after calibration, and where it goes: the fit on a biased Motive, no processes.

    .venv/bin/python benchmarks/calibration_bias.py [--seeds 1-10] [--los 0,-1,0] [--wavelength M]
        [--bias-scale K] [--weighted [--model-los X,Y,Z] [--model-wavelength M] [--sigma ACROSS,ALONG]]
        [--absorbed] [--out FILE.json]

``--weighted`` fits with the measurement model ([mocap.error], tse_fb/mocap_error.py), by default stating
the field's own line of sight, its bounds as standard deviations and a shortest wavelength of 1 m (the
statistics, never the field's seed); the --model-* options state them wrong on purpose. Each field
has its own white-noise draw (seed: the field's seed plus --noise-seed).

The plant of benchmarks/proof_calibrate.py (configs/plant_calibration.toml: per-scissor geometry, lead and
zero errors, the issue's misregistration; no backlash), the poses of experiments/calibrate.toml put there
open loop by the nominal robot, markers through the simulated Motive's bias field ([motive_sim.bias] of
configs/sim.toml: 0.1 mm across / 0.3 mm along the line of sight, 1 m shortest wavelength; the seed and the
line of sight varied here) plus 0.05 mm noise per frame averaged over 100 frames. Per bias field:

- ``full``: the closed loop's error at the paper_jog targets predicted from the calibration: the plate
  position the calibrated registration and marker placement make of the biased markers at the target,
  against the target (the closed loop drives that estimate onto the target; measured 0.154 mm against a
  prediction of 0.153 mm on seed 1 in the proof);
- ``bias_only``: the same with the true registration and marker placement (the sensor's own error at
  the targets, as the plate position sees it) and ``bias_rms``: the bias of the markers' mean at the
  targets (the issue's floor);
- ``reg_only`` / ``markers_only``: the calibrated registration (marker placement) alone, without bias;
- ``rigid_floor``: what a calibration that knew the robot exactly would leave: the registration fitted
  to the biased markers of the calibration poses against the true markers (a rigid least-squares fit),
  at the targets. Motive's frame is arbitrary, so a rigid component of the bias over the calibration
  volume is a registration to any calibration: this is the floor that no calibration against this
  sensor removes;
- ``absorbed``: the linearised parameter change the bias causes (the fit's Jacobian's least-squares
  projection of the bias field at the fit poses), per parameter group, with each group's share of the
  predicted target error.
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

import calibration_sag  # noqa: E402  (benchmarks/, the synthetic static samples)
from bridges.motive_bias import BiasConfig, MarkerBias  # noqa: E402
from bridges.plant import Plant, PlantConfig  # noqa: E402
from tse_fb import calibration as cb  # noqa: E402
from tse_fb.calibration_log import CalibrationSamples  # noqa: E402
from tse_fb.frames import RigidTransform, pose_from_markers  # noqa: E402
from tse_fb.mocap_error import MocapError  # noqa: E402
from tse_fb.plan import Plan  # noqa: E402
from tse_fb.sysconfig import SystemConfig  # noqa: E402



def misregistered(m2b_cfg: RigidTransform) -> RigidTransform:
    """The proof's true Motive -> base: 0.3 deg about x, 0.5 deg about z, (2, -1, 1.5) mm on the base side."""
    rx, rz = np.radians(0.3), np.radians(0.5)
    Rx = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
    Rz = np.array([[np.cos(rz), -np.sin(rz), 0], [np.sin(rz), np.cos(rz), 0], [0, 0, 1]])
    R = Rz @ Rx
    return RigidTransform(tuple(map(tuple, (R @ m2b_cfg.R).tolist())),
                          tuple((R @ m2b_cfg.t + np.array([0.002, -0.001, 0.0015])).tolist()))


def kabsch(src, dst) -> RigidTransform:
    """The rigid transform T minimising sum |T src - dst|^2 (points (n, 3))."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return RigidTransform(tuple(map(tuple, R.tolist())), tuple((cd - R @ cs).tolist()))


class World:
    """The plant, the true registration and one bias field; biased Motive markers of true poses."""

    def __init__(self, plant: Plant, m2b_true: RigidTransform, bias: MarkerBias):
        self.plant, self.m2b_true, self.bias = plant, m2b_true, bias
        self.b2m = m2b_true.inverse()

    def motive(self, poses, biased=True) -> np.ndarray:
        m = self.b2m.apply(self.plant.markers(poses))
        return m + self.bias(m) if biased else m


def samples_on(world: World, nominal, m2b_cfg, poses, seed=0) -> CalibrationSamples:
    return calibration_sag.samples_on(world.plant, nominal, m2b_cfg, world.m2b_true, poses, seed, bias=world.bias)


def target_error_mm(world: World, targets, reg: RigidTransform, geom, biased=True) -> float:
    """RMS over the targets of |plate position from the registered markers - target| (mm)."""
    est = pose_from_markers(reg.apply(world.motive(targets, biased)), geom)
    return float(np.sqrt(np.mean(np.sum((est[:, :3] - targets[:, :3]) ** 2, axis=1)))) * 1e3


def bias_rms_mm(world: World, targets) -> float:
    m = world.motive(targets, False)
    b = world.bias(m) @ world.b2m.R  # Motive-frame bias as a base-frame direction
    return float(np.sqrt(np.mean(np.sum(b.mean(axis=1) ** 2, axis=1)))) * 1e3


def analyse(world: World, nominal, m2b_cfg, poses, targets, fit_kw: dict, noise_seed: int = 0) -> dict:
    s = samples_on(world, nominal, m2b_cfg, poses, seed=noise_seed)
    t0 = time.perf_counter()
    cal = cb.fit(s, nominal, **fit_kw)
    fit_s = time.perf_counter() - t0
    true_g = world.plant.geometry
    reg, g = cal.registration, cal.geometry
    rigid = kabsch(world.motive(s.truth_pose[cal.fit_idx]).reshape(-1, 3),
                   world.plant.markers(s.truth_pose[cal.fit_idx]).reshape(-1, 3))
    dR = reg.R @ world.m2b_true.R.T
    row = {
        "poses": int(s.n), "fit_s": fit_s,
        "full": target_error_mm(world, targets, reg, g),
        "bias_rms": bias_rms_mm(world, targets),
        "bias_only": target_error_mm(world, targets, world.m2b_true, true_g),
        "reg_only": target_error_mm(world, targets, reg, true_g, biased=False),
        "markers_only": target_error_mm(world, targets, world.m2b_true, g, biased=False),
        "rigid_floor": target_error_mm(world, targets, rigid, true_g),
        "rigid_floor_reg_mm": float(np.linalg.norm(np.asarray(rigid.t) - world.m2b_true.t) * 1e3),
        "m2b_rot_deg": float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))),
        "m2b_trans_mm": float(np.linalg.norm(reg.t - world.m2b_true.t) * 1e3),
        "m2b_dt_mm": ((reg.t - world.m2b_true.t) * 1e3).round(4).tolist(),
        "target_err_mm": ((pose_from_markers(reg.apply(world.motive(targets)), g)[:, :3] - targets[:, :3]).mean(axis=0)
                          * 1e3).round(4).tolist(),
        "fit_rms_mm": cal.fit_rms_m * 1e3, "validation_rms_mm": cal.val_rms_m * 1e3,
    }
    return row, cal, s


def absorbed(world, nominal, m2b_cfg, poses, targets, cal, s) -> dict:
    """Linearised: the parameter change the bias alone causes, and each group's share of the target error."""
    model = cal.model
    names = [p.name for p in cb.parameters()]
    fi = np.flatnonzero(cal.free)
    rows = cal.fit_idx
    guess = s.truth_pose

    def res(x, biased):
        motive = world.motive(s.truth_pose[rows], biased)
        pred, _ = model.predict(x, s.q_m[rows], guess=guess[rows])
        return (model.observed(x, motive) - pred).reshape(-1)

    x0 = cal.x
    r0 = res(x0, True)
    J = np.empty((r0.size, len(fi)))
    scale = np.array([p.scale for p in cb.parameters()])
    for j, k in enumerate(fi):
        h = 1e-3 * scale[k]
        xp = x0.copy()
        xp[k] += h
        J[:, j] = (res(xp, True) - r0) / h
    db = (res(x0, True) - res(x0, False))              # the bias field's residual at the fit poses
    dx = np.zeros_like(x0)
    dx[fi] = np.linalg.lstsq(J, db, rcond=None)[0]     # what the fit moves to absorb it (the solution moves by -dx)

    def target_err_of(dxg):
        x = cb._regauge(model, x0 - dxg)
        est = pose_from_markers(model.registration(x).apply(world.motive(targets)), model.geometry(x))
        return est[:, :3] - targets[:, :3]

    base = target_err_of(np.zeros_like(x0))
    groups = {"registration": "registration.", "scissor L, l0": ("scissor1.L", "scissor2.L", "scissor3.L",
                                                                   "scissor1.l0", "scissor2.l0", "scissor3.l0"),
              "slide intersections, yaw": ("scissor2.base", "scissor3.base", "scissor2.slide", "scissor3.slide"),
              "apexes": ("scissor2.apex_x", "scissor3.apex_x", "scissor3.apex_y"), "markers": "marker",
              "lead": "lead_scale", "zero": "zero_offset"}
    out = {"explained_fraction": float(1 - np.sum((db - J @ dx[fi]) ** 2) / np.sum(db ** 2))}
    for g, pre in groups.items():
        mask = np.array([nm.startswith(pre) for nm in names])
        d = np.where(mask, dx, 0.0)
        shift = target_err_of(-d) - base          # removing this group's absorption from the solution
        out[g] = float(np.sqrt(np.mean(np.sum(shift ** 2, axis=1))) * 1e3)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-10", help="bias seeds, a-b or comma list")
    ap.add_argument("--los", default="0,-1,0", help="line(s) of sight, Motive frame; ';' between several")
    ap.add_argument("--plan", default=str(REPO / "experiments" / "calibrate.toml"))
    ap.add_argument("--weighted", action="store_true", help="the fit's measurement model with the mocap's error")
    ap.add_argument("--model-wavelength", type=float, default=1.0, help="its shortest wavelength (m); 0: uncorrelated")
    ap.add_argument("--sigma", default="", help="its across,along standard deviations (mm; default: the field's bounds)")
    ap.add_argument("--model-los", default="", help="its line of sight (default: the field's)")
    ap.add_argument("--bias-scale", type=float, default=1.0, help="the field's amplitude times this (0: no bias)")
    ap.add_argument("--wavelength", type=float, default=0.0, help="the field's shortest wavelength (m; default sim.toml)")
    ap.add_argument("--absorbed", action="store_true", help="also the linearised absorption per parameter group")
    ap.add_argument("--noise-seed", type=int, default=0, help="the white noise's seed (plus the bias seed)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    seeds = (list(range(int(args.seeds.split("-")[0]), int(args.seeds.split("-")[1]) + 1)) if "-" in args.seeds
             else [int(v) for v in args.seeds.split(",")])
    system = SystemConfig(REPO / "configs" / "sim.toml")
    nominal = system.robot()
    m2b_cfg = RigidTransform(**{k: tuple(map(tuple, v)) if k == "rotation" else tuple(v)
                                for k, v in system.data["mocap"]["mocap2base"].items()})
    m2b_true = misregistered(m2b_cfg)
    poses = np.array([t["pose"] for t in Plan.from_toml(args.plan).targets()])
    targets = np.array([t["pose"] for t in Plan.from_toml(REPO / "experiments" / "paper_jog.toml").targets()[1:]])
    base = PlantConfig.from_toml(REPO / "configs" / "plant_calibration.toml")
    plant = Plant(dataclasses.replace(base, backlash_m=(0.0,) * 6))
    bias_cfg = BiasConfig(**{**system.data["motive_sim"]["bias"], "enabled": True})
    rows = []
    for los in args.los.split(";"):
        los_v = tuple(float(v) for v in los.split(","))
        for seed in seeds:
            bc = dataclasses.replace(bias_cfg, seed=seed, line_of_sight=los_v)
            if args.bias_scale != 1.0:
                bc = dataclasses.replace(bc, across_m=bc.across_m * args.bias_scale, along_m=bc.along_m * args.bias_scale)
            if args.wavelength:
                bc = dataclasses.replace(bc, wavelength_m=args.wavelength)
            world = World(plant, m2b_true, MarkerBias(bc))
            kw = {}
            if args.weighted:
                sig = ([float(v) * 1e-3 for v in args.sigma.split(",")] if args.sigma
                       else [bias_cfg.across_m, bias_cfg.along_m])
                mlos = tuple(float(v) for v in args.model_los.split(",")) if args.model_los else los_v
                kw["mocap_error"] = MocapError(enabled=True, line_of_sight=mlos, across_m=sig[0], along_m=sig[1],
                                               wavelength_m=args.model_wavelength)
            row, cal, s = analyse(world, nominal, m2b_cfg, poses, targets, kw, args.noise_seed + seed)
            row = {"seed": seed, "los": los_v, "wavelength_m": bc.wavelength_m, "bias_scale": args.bias_scale,
                   "weighted": args.weighted, **row}
            if args.absorbed:
                row["absorbed_mm"] = absorbed(world, nominal, m2b_cfg, poses, targets, cal, s)
            rows.append(row)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    keys = ("full", "bias_rms", "bias_only", "rigid_floor", "reg_only", "markers_only", "m2b_trans_mm")
    print("RMS over fields: " + ", ".join(f"{k} {np.sqrt(np.mean([r[k] ** 2 for r in rows])):.4f}" for k in keys))
    if args.out:
        Path(REPO / args.out).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
