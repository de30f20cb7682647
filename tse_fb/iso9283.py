"""ISO 9283 performance figures: pose accuracy and repeatability (AP, RP), path accuracy and repeatability
(AT, RT), for position and orientation, from the attained poses of repeated cycles.

Definitions (ISO 9283:1998, 7.2 and 7.3, 8.4 and 8.5), per commanded pose j over n cycles:

* AP_p = |x_mean - x_c|: the distance of the barycentre of the attained positions from the commanded;
* AP_a, AP_b, AP_c = mean attained angle - commanded, per axis (roll, pitch, yaw here);
* RP_l = l_mean + 3 S_l, with l_i = |x_i - x_mean| and S_l their standard deviation;
* RP_a = +-3 S_a per axis (reported as 3 S_a);
* AT_p: over the path, the largest distance of the barycentre of the attained paths from the commanded;
* RT_p: over the path, the largest l_mean + 3 S_l of the attained points about their barycentre.

The cube of the standard (7.2.1): its five poses lie on the cube's diagonal plane, P1 at the centre and P2
to P5 on the diagonals at 10 % of the diagonal's length from its corners (``cube_poses``).
"""
from __future__ import annotations

import numpy as np


def cube_poses(centre_m, side_m: float, rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The standard's P1..P5 (5, 6) on the diagonal plane of a cube (side ``side_m``, centred at ``centre_m``).

    The plane holds the cube's edges C1 C2 (bottom, along -x-y to +x+y) and C7 C8 (top); P2..P5 sit on its
    diagonals at 10 % of their length from the corners C1 (bottom), C2, C7 (top), C8."""
    c = np.asarray(centre_m, float)
    h = side_m / 2.0
    corners = np.array([[-h, -h, -h], [h, h, -h], [h, h, h], [-h, -h, h]])  # C1, C2, C7, C8 of the plane
    pts = [c] + [c + 0.8 * k for k in corners]  # 10 % of the diagonal from each corner towards the centre
    return np.array([np.concatenate([p, rpy]) for p in pts])


def pose_figures(commanded: np.ndarray, attained: np.ndarray) -> dict:
    """AP and RP per pose: ``commanded`` (J, 6), ``attained`` (n cycles, J, 6); m and rad."""
    commanded, attained = np.asarray(commanded, float), np.asarray(attained, float)
    mean = attained.mean(axis=0)  # (J, 6) barycentres
    ap_p = np.linalg.norm(mean[:, :3] - commanded[:, :3], axis=1)
    ap_abc = mean[:, 3:] - commanded[:, 3:]
    l = np.linalg.norm(attained[:, :, :3] - mean[None, :, :3], axis=2)  # (n, J)
    rp_l = l.mean(axis=0) + 3.0 * l.std(axis=0, ddof=1)
    rp_abc = 3.0 * attained[:, :, 3:].std(axis=0, ddof=1)
    return {"AP_m": ap_p.tolist(), "AP_rad": ap_abc.tolist(), "RP_m": rp_l.tolist(), "RP_rad": rp_abc.tolist(),
            "AP_max_m": float(ap_p.max()), "RP_max_m": float(rp_l.max()),
            "AP_max_rad": float(np.abs(ap_abc).max()), "RP_max_rad": float(rp_abc.max()),
            "cycles": int(attained.shape[0]), "poses": int(attained.shape[1])}


def path_figures(commanded: np.ndarray, attained: np.ndarray) -> dict:
    """AT and RT: ``commanded`` (M, 3) points along the path, ``attained`` (n, M, 3) at the same points (m)."""
    commanded, attained = np.asarray(commanded, float), np.asarray(attained, float)
    mean = attained.mean(axis=0)
    at = np.linalg.norm(mean - commanded, axis=1)
    l = np.linalg.norm(attained - mean[None], axis=2)
    rt = l.mean(axis=0) + 3.0 * (l.std(axis=0, ddof=1) if attained.shape[0] > 1 else 0.0)
    return {"AT_m": float(at.max()), "RT_m": float(rt.max()), "cycles": int(attained.shape[0])}


def from_summary_steps(steps: list[dict], plan) -> dict | None:
    """Pose figures from a run's steps labelled ``P1``..``P5`` (the plan's step ``label``): the final truth
    pose of each visit; None if the plan has no labelled poses."""
    targets = {t["index"]: t for t in plan.targets()}
    labels = {i: s.label for i, s in enumerate(plan.steps, start=1) if s.label and not s.path}
    names = sorted(set(labels.values()))
    if not names:
        return None
    visits = {n: [] for n in names}
    commanded = {}
    for st in steps:
        n = labels.get(st["index"])
        if n is None or st.get("final_error_truth_axes") is None:
            continue
        goal = targets[st["index"]]["pose"]
        commanded[n] = goal
        visits[n].append(goal + np.asarray(st["final_error_truth_axes"]))
    n_cycles = min(len(v) for v in visits.values())
    if n_cycles < 2:
        return None
    att = np.array([[visits[n][k] for n in names] for k in range(n_cycles)])
    out = pose_figures(np.array([commanded[n] for n in names]), att)
    out["labels"] = names
    return out


__all__ = ["cube_poses", "pose_figures", "path_figures", "from_summary_steps"]


def plan_text(centre_m=(0.0, 0.0, 1.35), side_m: float = 0.16, cycles: int = 30, path_cycles: int = 3,
              speed_mm_s: float = 10.0, settle_tol_mm: float = 0.025, timeout_s: float = 60.0) -> str:
    """The ISO 9283 plan TOML: ``cycles`` times P1..P5 (each labelled), then ``path_cycles`` times the line
    P2 -> P4 and back, and a circle of a quarter of the side's radius about P1 in the horizontal plane.
    Each target is taken as attained once the plate is within ``settle_tol_mm`` of it at three sigmas of the
    estimate (the plan's ``settle_sigmas``), so the pose figures measure the robot, not the estimate's noise."""
    P = cube_poses(centre_m, side_m)
    mm = lambda v: ", ".join(f"{x * 1e3:.3f}" for x in v)  # noqa: E731
    lines = [f"# ISO 9283 pose and path test: the cube (side {side_m * 1e3:.0f} mm) centred at ({mm(centre_m)}) mm,",
             f"# its five poses P1..P5 on the diagonal plane, {cycles} cycles; the line P2-P4 and a circle,",
             f"# {path_cycles} cycles at {speed_mm_s:g} mm/s. Made by: python -m tse_fb.iso9283",
             'name = "iso9283"', 'description = "ISO 9283 pose accuracy/repeatability and path accuracy/repeatability"',
             f"start_pose = [{', '.join(f'{x:.5f}' for x in P[0])}]", "start_hold_s = 1.0", "hold_s = 0.3",
             "# the standard takes the attained pose once it is stable: here once the estimate puts the plate",
             f"# within {settle_tol_mm * 1e3:g} um of it at three sigmas (RP is to show 30 um; with 0.3 mm markers at 100 Hz",
             "# that takes 8-12 s at each pose)",
             f"settle_tol_mm = {settle_tol_mm:g}", f"timeout_s = {timeout_s:g}", ""]
    for _ in range(cycles):
        for j, p in enumerate(P, start=1):
            lines += ["[[steps]]", f'label = "P{j}"', f"position_mm = [{mm(p[:3])}]", "dwell_s = 0.2", ""]
    r = side_m / 4.0
    for _ in range(path_cycles):
        lines += ["[[steps]]", f"position_mm = [{mm(P[1][:3])}]", "",
                  "[[steps]]", 'path = "line"', 'label = "line"', f"position_mm = [{mm(P[3][:3])}]",
                  f"speed_mm_s = {speed_mm_s:g}", "",
                  "[[steps]]", f"position_mm = [{mm(P[0][:3] + [r, 0, 0])}]", "",
                  "[[steps]]", 'path = "arc"', 'label = "circle"', f"centre_mm = [{mm(P[0][:3])}]",
                  "sweep_deg = 360.0", f"speed_mm_s = {speed_mm_s:g}", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys
    from pathlib import Path
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "experiments/iso9283.toml")
    out.write_text(plan_text())
    print(f"wrote {out}")
