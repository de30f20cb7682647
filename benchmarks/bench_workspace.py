"""Issue 11's targets over the whole workspace, in the one-process loop (programs.loopsim, simulated clock).

``python benchmarks/bench_workspace.py [--write-plan] [--plants NAME ...]`` on the default plant,
configs/plant_doubled_error.toml and configs/plant_other_error.toml (errors of other kinds, as a check): a
whole-workspace plan per plant (heights 0.4-1.55 m, offsets at 0.8 of the x-y range both the model and that
robot reach, tilts up to 5 deg where reachable; written to benchmarks/results/workspace_<plant>.toml;
experiments/workspace.toml is the model's, at 0.9), the ISO 9283 plan,
a 50 mm (diameter) circle at 10 mm/s, and a 300 mm move in z. Prints one row per plant and target.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bridges.plant import DEFAULT_PLANT_FILE, PlantConfig  # noqa: E402
from programs.loopsim import run  # noqa: E402
from tse_fb import kinematics  # noqa: E402
from tse_fb.calibration_plan import margin_geometry  # noqa: E402
from tse_fb.feedback import Gains  # noqa: E402
from tse_fb.geometry import Geometry  # noqa: E402
from tse_fb.plan import Plan, Step  # noqa: E402

GEOM = Geometry.reference()


# kept from the slide travel and the alpha stops, by the model and by the simulated robot: the loop's transients
# and the model's error near a stop (at 1.55 m a true scissor within 0.3 deg of its stop reached it) need room
MARGIN_M, MARGIN_RAD = 1e-3, np.radians(1.0)


def reach_check(plant: PlantConfig | None = None):
    """Whether a true pose is reachable with the margins: by the nominal model (the plan's own check) and, given a
    simulated robot, by it too (its true slides inside its travel and alpha stops, the load's deflection undone)."""
    model = margin_geometry(GEOM, MARGIN_M, MARGIN_RAD)
    if plant is None:
        return lambda p: bool(kinematics.reachable(p, model))
    truth = margin_geometry(plant.true_geometry(plant.robot()), MARGIN_M, MARGIN_RAD)
    return lambda p: bool(kinematics.reachable(p, model)) and bool(kinematics.reachable(plant.undeflect(p), truth))


def largest(pose, axis, sign, hi, ok=None, frac=0.9):
    """The largest reachable offset along one pose axis from ``pose`` (bisection), times ``frac``."""
    ok = ok or reach_check()
    lo = 0.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        p = np.array(pose, float)
        p[axis] += sign * mid
        lo, hi = (mid, hi) if ok(p) else (lo, mid)
    return frac * lo


def workspace_text(plant: PlantConfig | None = None, name: str = "", frac: float = 0.9,
                   heights=(0.4, 0.7, 1.0, 1.3, 1.55)) -> str:
    """The whole-workspace plan; given a simulated robot, at 0.9 of what both it and the model reach (a robot
    with model errors reaches less than the model near the edges: 0.4 to 0.7 of it at 0.4 m on the shipped
    plants, whose true slides run out of travel first)."""
    ok = reach_check(plant)
    lines = ["# whole-workspace plan: heights 0.4-1.55 m; at each, x and y offsets at 0.9 of the reachable range",
             "# and roll, pitch, yaw of up to 5 deg (0.9 of the reachable, if less)"
             + (f", reachable by the simulated robot {name}" if plant is not None else "") + ". Made by:",
             "# python benchmarks/bench_workspace.py --write-plan",
             'name = "workspace"', f"start_pose = [0.0, 0.0, {heights[0]}, 0.0, 0.0, 0.0]", "start_hold_s = 0.5",
             "hold_s = 0.3", ""]
    for z in heights:
        c = [0.0, 0.0, z, 0.0, 0.0, 0.0]
        poses = [c]
        for axis in (0, 1):
            for sign in (1, -1):
                p = list(c)
                p[axis] = sign * largest(c, axis, sign, 0.3, ok, frac)
                poses.append(p)
        for axis in (3, 4, 5):
            p = list(c)
            p[axis] = min(np.radians(5.0), largest(c, axis, 1, np.radians(10.0), ok, frac))
            poses.append(p)
        t = list(c)  # combined tilt
        for axis in (3, 4, 5):
            t[axis] = 0.5 * min(np.radians(5.0), largest(c, axis, 1, np.radians(10.0), ok, frac))
        if ok(np.array(t)):
            poses.append(t)
        poses.append(c)
        for p in poses:
            lines += ["[[steps]]", f"position_mm = [{p[0] * 1e3:.3f}, {p[1] * 1e3:.3f}, {p[2] * 1e3:.3f}]",
                      f"rpy_deg = [{np.degrees(p[3]):.4f}, {np.degrees(p[4]):.4f}, {np.degrees(p[5]):.4f}]", ""]
    return "\n".join(lines)


def row(name, plant_name, value, target, ok):
    print(f"| {name} | {plant_name} | {value} | {target} | {'PASS' if ok else 'FAIL'} |", flush=True)
    return {"target": name, "plant": plant_name, "value": value, "bound": target, "pass": bool(ok)}


def workspace_rows(rows: list, ws: Plan, plant: PlantConfig, pname: str, label: str) -> bool:
    """Run one whole-workspace plan, append its rows; True if it completed as planned."""
    s = run(ws, 100.0, 1, plant=plant, keep_log=True)
    done = [x for x in s["steps"] if x["final_error_truth_m"] is not None]
    stat = s["log"]["control/status"][-1] if s["log"]["control/status"] else None
    name = f"workspace{label}"
    if stat is not None and stat.fault:
        rows.append(row(f"{name}: stopped by a latched fault", pname,
                        f"at step {stat.step_index} of {len(ws.steps)}: {stat.fault[:160]}", "none", False))
    elif not s["plan_completed"]:
        rows.append(row(f"{name}: not completed as planned", pname, s["not_as_planned"][:200], "completes", False))
    if done:
        et = max(x["final_error_truth_m"] for x in done)
        er = max(x["final_error_truth_rad"] for x in done)
        n_t = sum(x["final_error_truth_m"] > 1e-4 for x in done)
        n_r = sum(x["final_error_truth_rad"] > 5e-4 for x in done)
        slow = max((x["settle_s"] or 0.0) for x in done)
        rows.append(row(f"{name}: max final error ({len(done)} of {len(ws.steps)} steps)", pname,
                        f"{et * 1e3:.3f} mm, {er * 1e3:.3f} mrad ({n_t} steps over 0.1 mm, {n_r} over 0.5 mrad; "
                        f"slowest settle {slow:.2f} s)", "0.1 mm, 0.5 mrad",
                        et <= 1e-4 and er <= 5e-4 and len(done) == len(ws.steps)))
    rows.append(row(f"{name}: unhealthy pauses / completed", pname, f"{len(s['pauses'])} / {s['plan_completed']}",
                    "0 / True", not s["pauses"] and s["plan_completed"]))
    for d in missed_steps(s, ws):
        print(f"    step {d['index']} {d['final_mm']:.3f} mm {d['final_mrad']:.3f} mrad: estimate - truth "
              f"{d['est_mrad']:.3f} mrad (NEES {d['nees_rot']:.1f} of 3 dof), target - estimate {d['residual_mrad']:.3f} "
              f"mrad, estimate sigma {d['sigma_mrad']:.3f} mrad", flush=True)
    return bool(s["plan_completed"])


def missed_steps(s: dict, ws: Plan) -> list[dict]:
    """Per step that ended over 0.1 mm or 0.5 mrad: what the final error is made of, over the step's last 50 ms
    (as the summary's final error): the estimate's error against the truth (with its NEES against the
    estimate's own covariance: about 3 when the filter is consistent, far more for a bias) and what the
    controller left between the target and the estimate."""
    from tse_fb.summary import step_windows
    log = s["log"]
    tt = np.array([m.stamp_ns for m in log["sim/truth"]])
    tp = np.array([m.pose for m in log["sim/truth"]])
    te = np.array([m.stamp_ns for m in log["estimate"]])
    targets = {t["index"]: np.asarray(t["pose"]) for t in ws.targets()}
    out = []
    for x in s["steps"]:
        if x["final_error_truth_m"] is None or (x["final_error_truth_m"] <= 1e-4 and x["final_error_truth_rad"] <= 5e-4):
            continue
        end = [b for i, _, b in step_windows(log["control/status"]) if i == x["index"]][-1]
        sel = np.flatnonzero((te <= end) & (te > end - 50_000_000))
        if not len(sel):
            continue
        ep = np.array([log["estimate"][k].pose for k in sel])
        truth = np.stack([np.interp(te[sel], tt, tp[:, i]) for i in range(6)], 1)
        d = (ep - truth).mean(axis=0)
        cov = np.asarray(log["estimate"][sel[-1]].cov_pose).reshape(6, 6)
        r = targets[x["index"]] - ep.mean(axis=0)
        out.append({"index": x["index"], "final_mm": x["final_error_truth_m"] * 1e3,
                    "final_mrad": x["final_error_truth_rad"] * 1e3, "est_mrad": float(np.linalg.norm(d[3:])) * 1e3,
                    "nees_rot": float(d[3:] @ np.linalg.solve(cov[3:, 3:], d[3:])),
                    "residual_mrad": float(np.linalg.norm(r[3:])) * 1e3,
                    "sigma_mrad": float(np.sqrt(np.linalg.eigvalsh(cov[3:, 3:])[-1])) * 1e3})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--write-plan", action="store_true", help="write experiments/workspace.toml and stop")
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--plants", nargs="+", default=["default", "doubled_error", "other_error"],
                    help="which simulated robots (default: all three)")
    args = ap.parse_args()
    if args.write_plan:
        (REPO / "experiments" / "workspace.toml").write_text(workspace_text())
        return 0
    files = {"default": DEFAULT_PLANT_FILE, "doubled_error": REPO / "configs" / "plant_doubled_error.toml",
             "other_error": REPO / "configs" / "plant_other_error.toml"}
    unknown = [n for n in args.plants if n not in files]
    if unknown:
        print(f"bench_workspace: unknown plant {unknown[0]!r} (one of {', '.join(files)})", file=sys.stderr)
        return 2
    plants = {n: PlantConfig.from_toml(files[n]) for n in args.plants}
    iso = Plan.from_toml(REPO / "experiments" / "iso9283.toml")
    z = 1.17316
    circle = Plan(name="circle", start_pose=(0.025, 0.0, z, 0, 0, 0), start_hold_s=0.5, hold_s=0.3,
                  steps=(Step(path="arc", centre_mm=(0.0, 0.0, z * 1e3), sweep_deg=360.0, speed_mm_s=10.0),))
    zmove = Plan(name="z300", start_pose=(0.0, 0.0, 1.45, 0, 0, 0), start_hold_s=0.5, hold_s=0.3,
                 steps=(Step(position_mm=(0.0, 0.0, 1150.0)),))
    g = Gains()
    rows = []
    print("| target | plant | value | bound | |\n|---|---|---|---|---|")
    for pname, plant in plants.items():
        # 0.8 of the reach: at 0.9 the loop's transients near the bottom took the true slides past their travel.
        # Where the whole range fails (the uncalibrated model cannot describe the robot near the bottom), the
        # same plan from 0.7 m up says how the rest of the workspace does.
        for label, heights in (("", (0.4, 0.7, 1.0, 1.3, 1.55)), (" from 0.7 m", (0.7, 1.0, 1.3, 1.55))):
            ws_file = REPO / "benchmarks" / "results" / f"workspace_{pname}{label.replace(' ', '_')}.toml"
            ws_file.write_text(workspace_text(plant, pname, 0.8, heights))
            ws = Plan.from_toml(ws_file)
            if workspace_rows(rows, ws, plant, pname, label):
                break
        s = run(iso, 100.0, 1, plant=plant)
        rows.append(row("ISO 9283 plan completed", pname, f"{s['plan_completed']} {s['not_as_planned'][:100]}",
                        "True", s["plan_completed"]))
        f = (s["iso9283"] or {}).get("poses")
        if f:
            rows.append(row("ISO 9283 AP / RP (position)", pname,
                            f"{f['AP_max_m'] * 1e3:.4f} / {f['RP_max_m'] * 1e3:.4f} mm", "0.1 / 0.03 mm",
                            f["AP_max_m"] <= 1e-4 and f["RP_max_m"] <= 3e-5))
            rows.append(row("ISO 9283 AP / RP (orientation)", pname,
                            f"{f['AP_max_rad'] * 1e3:.4f} / {f['RP_max_rad'] * 1e3:.4f} mrad", "-", True))
        for key in ("path_line", "path_circle"):
            if s["iso9283"] and key in s["iso9283"]:
                h = s["iso9283"][key]
                rows.append(row(f"ISO 9283 AT / RT ({key[5:]})", pname,
                                f"{h['AT_m'] * 1e3:.4f} / {h['RT_m'] * 1e3:.4f} mm", "-", True))
        s = run(circle, 100.0, 1, plant=plant)
        rms = s["path_tracking_truth_m"]["rms"]
        rows.append(row("50 mm circle at 10 mm/s: RMS tracking", pname, f"{rms * 1e3:.4f} mm", "0.1 mm", rms <= 1e-4))
        s = run(zmove, 100.0, 1, plant=plant, trace=True)
        dq = np.abs(kinematics.inverse(np.array(zmove.targets()[1]["pose"]), GEOM)
                    - kinematics.inverse(np.array(zmove.start_pose), GEOM))
        t_min = max(float(dq.max()) / g.max_slide_speed_m_s, 0.3 / g.ref_speed_m_s)
        t = s["steps"][0]["settle_s"]
        rows.append(row("300 mm in z: settle time / limit-allowed", pname,
                        f"{t if t is None else round(t, 2)} s / {t_min:.2f} s", "<= 1.1 x",
                        t is not None and t <= 1.1 * t_min))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0 if all(r["pass"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
