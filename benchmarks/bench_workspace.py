"""Issue 11's targets over the whole workspace, in the one-process loop (programs.loopsim, simulated clock).

``python benchmarks/bench_workspace.py [--write-plan]`` on the default plant and on
configs/plant_doubled_error.toml: a whole-workspace plan (experiments/workspace.toml: heights 0.4-1.55 m,
offsets at 0.9 of the reachable x-y range there, tilts up to 5 deg where reachable), the ISO 9283 plan,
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
from tse_fb.feedback import Gains  # noqa: E402
from tse_fb.geometry import Geometry  # noqa: E402
from tse_fb.plan import Plan, Step  # noqa: E402

GEOM = Geometry.reference()


def largest(pose, axis, sign, hi):
    """The largest reachable offset along one pose axis from ``pose`` (bisection), times 0.9."""
    lo = 0.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        p = np.array(pose, float)
        p[axis] += sign * mid
        lo, hi = (mid, hi) if kinematics.reachable(p, GEOM) else (lo, mid)
    return 0.9 * lo


def workspace_text() -> str:
    lines = ["# whole-workspace plan: heights 0.4-1.55 m; at each, x and y offsets at 0.9 of the reachable range",
             "# and roll, pitch, yaw of up to 5 deg (0.9 of the reachable, if less). Made by:",
             "# python benchmarks/bench_workspace.py --write-plan",
             'name = "workspace"', "start_pose = [0.0, 0.0, 0.4, 0.0, 0.0, 0.0]", "start_hold_s = 0.5",
             "hold_s = 0.3", ""]
    for z in (0.4, 0.7, 1.0, 1.3, 1.55):
        c = [0.0, 0.0, z, 0.0, 0.0, 0.0]
        poses = [c]
        for axis in (0, 1):
            for sign in (1, -1):
                p = list(c)
                p[axis] = sign * largest(c, axis, sign, 0.3)
                poses.append(p)
        for axis in (3, 4, 5):
            p = list(c)
            p[axis] = min(np.radians(5.0), largest(c, axis, 1, np.radians(10.0)))
            poses.append(p)
        t = list(c)  # combined tilt
        for axis in (3, 4, 5):
            t[axis] = 0.5 * min(np.radians(5.0), largest(c, axis, 1, np.radians(10.0)))
        if kinematics.reachable(np.array(t), GEOM):
            poses.append(t)
        poses.append(c)
        for p in poses:
            lines += ["[[steps]]", f"position_mm = [{p[0] * 1e3:.3f}, {p[1] * 1e3:.3f}, {p[2] * 1e3:.3f}]",
                      f"rpy_deg = [{np.degrees(p[3]):.4f}, {np.degrees(p[4]):.4f}, {np.degrees(p[5]):.4f}]", ""]
    return "\n".join(lines)


def row(name, plant_name, value, target, ok):
    print(f"| {name} | {plant_name} | {value} | {target} | {'PASS' if ok else 'FAIL'} |", flush=True)
    return {"target": name, "plant": plant_name, "value": value, "bound": target, "pass": bool(ok)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--write-plan", action="store_true", help="write experiments/workspace.toml and stop")
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args()
    if args.write_plan:
        (REPO / "experiments" / "workspace.toml").write_text(workspace_text())
        return 0
    plants = {"default": PlantConfig.from_toml(DEFAULT_PLANT_FILE),
              "doubled_error": PlantConfig.from_toml(REPO / "configs" / "plant_doubled_error.toml")}
    ws = Plan.from_toml(REPO / "experiments" / "workspace.toml")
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
        s = run(ws, 100.0, 1, plant=plant, keep_log=True)
        done = [x for x in s["steps"] if x["final_error_truth_m"] is not None]
        stat = s["log"]["control/status"][-1] if s["log"]["control/status"] else None
        if stat is not None and stat.fault:
            rows.append(row("workspace: stopped by a latched fault", pname,
                            f"at step {stat.step_index} of {len(ws.steps)}: {stat.fault[:120]}", "none", False))
        if done:
            et = max(x["final_error_truth_m"] for x in done)
            er = max(x["final_error_truth_rad"] for x in done)
            rows.append(row(f"workspace: max final error ({len(done)} steps)", pname,
                            f"{et * 1e3:.3f} mm, {er * 1e3:.3f} mrad", "0.1 mm, 0.5 mrad", et <= 1e-4 and er <= 5e-4))
        rows.append(row("workspace: unhealthy pauses / completed", pname,
                        f"{len(s['pauses'])} / {s['plan_completed']}", "0 / True",
                        not s["pauses"] and s["plan_completed"]))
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
