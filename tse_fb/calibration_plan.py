"""The calibration plan: static poses spread over the reachable workspace, made reproducibly.

``python -m tse_fb.calibration_plan --n 120 --seed 1 --out experiments/calibrate.toml``
writes a plan of ``n`` absolute poses (``position_mm``/``rpy_deg`` steps,
:mod:`tse_fb.plan`): heights evenly from ``--z-min-mm`` to ``--z-max-mm``, at
each height x-y offsets out to ``--reach`` of the travel limit in that
direction (and some at the centre), roll, pitch and yaw drawn within
``--max-tilt-deg`` / ``--max-yaw-deg``. Every pose is reachable with a margin
(slides ``--margin-mm`` inside their travel, alpha ``--margin-deg`` inside its
stops). Poses are ordered by height and around each height so that moves are
short. Plans are timed, not waited on: each step's ``hold_s`` is the slowest
slide's travel at ``--speed`` (the controller's open-loop ramp), plus
``--settle-s``, plus ``--average-s`` of standing still to average frames.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from . import kinematics
from .geometry import CENTRE_POSE, Geometry
from .logs import logger

say = logger("calibration_plan")

DEFAULT_ROBOT = Path(__file__).resolve().parents[1] / "configs" / "robot_reference.toml"


@dataclasses.dataclass(frozen=True)
class PlanSpec:
    """What :func:`generate` makes (SI units inside, the CLI's mm and deg converted once)."""

    n: int = 120
    seed: int = 1
    z_min_m: float = 0.40
    z_max_m: float = 1.55
    levels: int = 8
    reach: float = 0.9            # fraction of the limit offset in each direction
    max_tilt_rad: float = math.radians(4.0)
    max_yaw_rad: float = math.radians(4.0)
    margin_m: float = 0.001
    margin_rad: float = math.radians(1.0)
    speed_m_s: float = 0.015
    settle_s: float = 0.6
    average_s: float = 1.2


def margin_geometry(geom: Geometry, margin_m: float, margin_rad: float) -> Geometry:
    """``geom`` with the slide travel and alpha stops pulled in by the margins."""
    return dataclasses.replace(geom, slide_min=geom.slide_min + margin_m, slide_max=geom.slide_max - margin_m,
                               alpha_min=geom.alpha_min + margin_rad, alpha_max=geom.alpha_max - margin_rad)


def _max_offset(z, phi, rpy, geom, r_hi=0.4) -> float:
    """Largest x-y offset (m) along direction phi at height z and rotation rpy that stays reachable."""
    r = np.linspace(0.0, r_hi, 401)
    P = np.zeros((r.size, 6))
    P[:, 0], P[:, 1], P[:, 2], P[:, 3:] = r * math.cos(phi), r * math.sin(phi), z, rpy
    ok = kinematics.reachable(P, geom)
    if not ok[0]:
        return -1.0
    return float(r[np.argmin(ok) - 1]) if not ok.all() else float(r[-1])


def generate(spec: PlanSpec, geom: Geometry) -> np.ndarray:
    """The plan's poses (n, 6), m and rad, in the order they are visited; each reachable on the margin geometry."""
    rng = np.random.default_rng(spec.seed)
    safe = margin_geometry(geom, spec.margin_m, spec.margin_rad)
    heights = np.linspace(spec.z_min_m, spec.z_max_m, spec.levels)
    per = np.full(spec.levels, spec.n // spec.levels)
    per[: spec.n - per.sum()] += 1
    poses = []
    for li, (z, m) in enumerate(zip(heights, per)):
        phis = (np.arange(m) / m * 2.0 * np.pi + rng.uniform(0, 2 * np.pi)) % (2 * np.pi)
        phis.sort()
        if li % 2:
            phis = phis[::-1]                    # serpentine: next height starts where this one ended
        for k, phi in enumerate(phis):
            for _ in range(20):
                rpy = np.array([rng.uniform(-1, 1) * spec.max_tilt_rad, rng.uniform(-1, 1) * spec.max_tilt_rad,
                                rng.uniform(-1, 1) * spec.max_yaw_rad])
                r_max = _max_offset(z, phi, rpy, safe)
                if r_max >= 0:
                    break
                rpy *= 0.5
            else:
                raise ValueError(f"no reachable pose at height {z:.3f} m, direction {math.degrees(phi):.1f} deg")
            frac = 0.0 if k % 5 == 4 else spec.reach * rng.uniform(0.8, 1.0)   # every fifth at the centre
            p = np.array([frac * r_max * math.cos(phi), frac * r_max * math.sin(phi), z, *rpy])
            poses.append(p)
    P = np.array(poses)
    kinematics.check_pose(P, safe)
    return P


def hold_times(poses, start_pose, geom: Geometry, spec: PlanSpec) -> np.ndarray:
    """Each step's hold (s): the slowest slide's travel at ``spec.speed_m_s`` plus settle and averaging."""
    Q = kinematics.inverse(np.vstack([start_pose, poses]), geom)
    travel = np.max(np.abs(np.diff(Q, axis=0)), axis=1) / spec.speed_m_s
    return np.round(travel * 1.1 + spec.settle_s + spec.average_s, 1)


def to_toml(poses, holds, start_pose, start_hold_s: float, header: str) -> str:
    lines = [header.rstrip(), "", 'name = "calibrate"',
             'description = "static poses over the reachable workspace for tse-fb calibrate"',
             f"start_pose = [{', '.join(f'{v:.6g}' for v in start_pose)}]   # m, rad",
             f"start_hold_s = {start_hold_s:g}", ""]
    for p, h in zip(poses, holds):
        pos = ", ".join(f"{v:.3f}" for v in p[:3] * 1e3)
        rpy = ", ".join(f"{v:.4f}" for v in np.degrees(p[3:]))
        lines += ["[[steps]]", f"position_mm = [{pos}]", f"rpy_deg = [{rpy}]", f"hold_s = {h:g}", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tse_fb.calibration_plan", description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=120, help="number of poses (60-150 is the useful range)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--robot", default=str(DEFAULT_ROBOT), help="robot TOML whose workspace is sampled")
    ap.add_argument("--z-min-mm", type=float, default=400.0)
    ap.add_argument("--z-max-mm", type=float, default=1550.0)
    ap.add_argument("--levels", type=int, default=8, help="heights")
    ap.add_argument("--reach", type=float, default=0.9, help="fraction of the x-y limit in each direction")
    ap.add_argument("--max-tilt-deg", type=float, default=4.0, help="largest roll and pitch")
    ap.add_argument("--max-yaw-deg", type=float, default=4.0)
    ap.add_argument("--margin-mm", type=float, default=1.0, help="slides this far inside their travel")
    ap.add_argument("--margin-deg", type=float, default=1.0, help="alpha this far inside its stops")
    ap.add_argument("--speed-mm-s", type=float, default=15.0, help="slide speed the holds allow for")
    ap.add_argument("--settle-s", type=float, default=0.6)
    ap.add_argument("--average-s", type=float, default=1.2, help="standing still at each pose")
    ap.add_argument("--out", help="plan TOML to write (default: stdout)")
    a = ap.parse_args(argv)
    if not 1 <= a.n <= 1000 or a.levels < 1 or not 0 < a.reach <= 1:
        say(f"--n {a.n}, --levels {a.levels} or --reach {a.reach} out of range")
        return 2
    spec = PlanSpec(n=a.n, seed=a.seed, z_min_m=a.z_min_mm * 1e-3, z_max_m=a.z_max_mm * 1e-3, levels=a.levels,
                    reach=a.reach, max_tilt_rad=math.radians(a.max_tilt_deg), max_yaw_rad=math.radians(a.max_yaw_deg),
                    margin_m=a.margin_mm * 1e-3, margin_rad=math.radians(a.margin_deg), speed_m_s=a.speed_mm_s * 1e-3,
                    settle_s=a.settle_s, average_s=a.average_s)
    geom = Geometry.from_toml(a.robot)
    try:
        poses = generate(spec, geom)
    except (ValueError, kinematics.WorkspaceError) as exc:
        say(f"{exc}")
        return 1
    start = np.array([0.0, 0.0, poses[0, 2], 0.0, 0.0, 0.0])
    holds = hold_times(poses, start, geom, spec)
    start_hold = max(5.0, float(hold_times(start[None], np.asarray(CENTRE_POSE), geom, spec)[0]))  # from the centre
    total = float(holds.sum()) + start_hold
    cmd = " ".join(["python -m tse_fb.calibration_plan"] + (list(argv) if argv is not None else sys.argv[1:]))
    header = (f"# Calibration plan: {len(poses)} static poses, heights {spec.z_min_m * 1e3:g}-{spec.z_max_m * 1e3:g} mm "
              f"on {spec.levels} levels,\n# x-y to {spec.reach:g} of the limit, tilt <= {a.max_tilt_deg:g} deg, "
              f"yaw <= {a.max_yaw_deg:g} deg; every pose reachable with\n# {a.margin_mm:g} mm slide and "
              f"{a.margin_deg:g} deg alpha margin on {Path(a.robot).name}. Steps are timed: hold_s = slowest slide's\n"
              f"# travel at {a.speed_mm_s:g} mm/s x 1.1 + {a.settle_s:g} s settle + {a.average_s:g} s still. "
              f"Plan time {total / 60:.1f} min.\n# Made by: {cmd}")
    text = to_toml(poses, holds, start, start_hold, header)
    if a.out:
        Path(a.out).write_text(text)
        say(f"wrote {a.out}: {len(poses)} poses, {total / 60:.1f} min")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
