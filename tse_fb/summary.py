"""``summary.json`` from a run's MCAP log: the contract that reports and checks read.

Everything here is computed from the log alone, so a summary can be rebuilt
from any recorded run (``tse-fb experiment summarize RUN_DIR``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .frames import pose_from_markers
from .geometry import Geometry
from .messages import ControlStatus, DriveCommand, MarkerFrame, PoseEstimate, Truth
from .plan import Plan

SETTLE_TOL_M = 1e-4  # "enter and stay within 0.1 mm"
SETTLE_TOL_RAD = 5e-4  # rotation: within 0.5 mrad (the three-marker noise floor is a few tenths)
MOVED_M, MOVED_RAD = 1e-6, 1e-6  # an axis moved in a step when its desired increment exceeds these


def _series(msgs, attr):
    t = np.array([m.stamp_ns for m in msgs], dtype=np.int64)
    v = np.array([getattr(m, attr) for m in msgs], dtype=float)
    return t, v


def _at(t_query, t, v):
    """Values of series (t, v) at times t_query (previous sample)."""
    i = np.searchsorted(t, t_query, side="right") - 1
    return v[np.clip(i, 0, len(v) - 1)]


def step_windows(status: list[ControlStatus]) -> list[tuple[int, int, int]]:
    """(step_index, start_ns, end_ns) of each plan step, from control/status."""
    running = [s for s in status if s.plan_state in ("running", "paused", "done", "failed")]
    out = []
    cur, start = None, None
    for s in running:
        idx = s.step_index if s.plan_state in ("running", "paused") else -2
        if idx != cur:
            if cur is not None and cur >= 0:
                out.append((cur, start, s.stamp_ns))
            cur, start = idx, s.stamp_ns
        if s.plan_state in ("done", "failed"):
            break
    if cur is not None and cur >= 0 and running:
        out.append((cur, start, running[-1].stamp_ns))
    return out


def summarize(log: dict, plan: Plan, geom: Geometry, mode: str, events: list[dict] | None = None) -> dict:
    """The summary of one run (see the issue's contract): steps, errors, ratios, latency, frame counts."""
    status: list[ControlStatus] = log.get("control/status", [])
    truth: list[Truth] = log.get("sim/truth", [])
    frames: list[MarkerFrame] = log.get("mocap/markers", [])
    commands: list[DriveCommand] = log.get("drives/command", [])
    estimates: list[PoseEstimate] = log.get("estimate", [])
    targets = {t["index"]: t for t in plan.targets()}
    windows = step_windows(status)

    t_truth = p_truth = r_truth = None
    if truth:
        t_truth, poses = _series(truth, "pose")
        p_truth, r_truth = poses[:, :3], poses[:, 3:]
    t_moc = p_moc = None
    good = [f for f in frames if all(f.valid)]
    if good:
        t_moc = np.array([f.stamp_ns for f in good], dtype=np.int64)
        p_moc = pose_from_markers(np.array([f.markers_base_m for f in good], float), geom, method="svd")[:, :3]

    def settle_time(t0, t1, values, goal, tol):
        """Time from the step's start until the truth entered the tolerance and stayed, or None."""
        if t_truth is None:
            return None
        sel = (t_truth >= t0) & (t_truth <= t1)
        if not sel.any():
            return None
        inside = np.linalg.norm(values[sel] - goal, axis=1) <= tol
        if not inside[-1]:
            return None
        outside = np.nonzero(~inside)[0]
        first = 0 if len(outside) == 0 else outside[-1] + 1
        return float((t_truth[sel][first] - t0) * 1e-9)

    def end_value(t, p, t_end, span_ns=50_000_000):
        """Mean over the last 50 ms of the step (averages mocap noise)."""
        if t is None:
            return None
        sel = (t <= t_end) & (t > t_end - span_ns)
        return p[sel].mean(axis=0) if sel.any() else _at(t_end, t, p)

    steps = []
    prev_truth = prev_rot = prev_moc = None
    path_runs: dict = {}
    start_info = None
    for idx, t0, t1 in windows:
        tgt = targets.get(idx)
        if tgt is None:
            continue
        goal, goal_rot = tgt["pose"][:3], tgt["pose"][3:]
        tr_end = end_value(t_truth, p_truth, t1)
        rot_end = end_value(t_truth, r_truth, t1)
        mo_end = end_value(t_moc, p_moc, t1)
        err = None if tr_end is None else float(np.linalg.norm(tr_end - goal))
        err_rot = None if rot_end is None else float(np.linalg.norm(rot_end - goal_rot))
        settle = settle_time(t0, t1, p_truth, goal, SETTLE_TOL_M)
        settle_rot = settle_time(t0, t1, r_truth, goal_rot, SETTLE_TOL_RAD)
        if idx == 0:
            start_info = {"target_m": goal.tolist(), "target_rad": goal_rot.tolist(), "final_error_truth_m": err,
                          "final_error_truth_rad": err_rot, "settle_s": settle, "settle_rot_s": settle_rot,
                          "duration_s": float((t1 - t0) * 1e-9)}
        else:
            step = {
                "index": idx,
                "kind": tgt["path"].kind if tgt["path"] is not None else ("pose" if tgt["absolute"] else "jog"),
                "desired_m": tgt["desired"][:3].tolist(),
                "desired_rad": tgt["desired"][3:].tolist(),
                "achieved_truth_m": None if tr_end is None or prev_truth is None else (tr_end - prev_truth).tolist(),
                "achieved_truth_rad": None if rot_end is None or prev_rot is None else (rot_end - prev_rot).tolist(),
                "achieved_mocap_m": None if mo_end is None or prev_moc is None else (mo_end - prev_moc).tolist(),
                "final_error_truth_m": err,
                "final_error_truth_rad": err_rot,
                "final_error_truth_axes": None if tr_end is None else np.concatenate(
                    [tr_end - goal, rot_end - goal_rot]).tolist(),
                "settle_s": settle,
                "settle_rot_s": settle_rot,
                "duration_s": float((t1 - t0) * 1e-9),
            }
            if tgt["path"] is not None:
                step["tracking"] = path_tracking(tgt["path"], t0, t1, t_truth, p_truth)
                label = plan.steps[idx - 1].label
                if label and t_truth is not None:
                    # the attained path at 100 points evenly spaced in time along it (ISO 9283 AT, RT)
                    tp = np.linspace(0.0, tgt["path"].duration_s, 100)
                    at = np.column_stack([np.interp(t0 + tp * 1e9, t_truth, p_truth[:, k]) for k in range(3)])
                    ref = tgt["path"].pose_at_s(np.array([tgt["path"].s_at(x)[0] for x in tp]))[:, :3]
                    path_runs.setdefault(label, []).append((ref, at))
            steps.append(step)
        prev_truth, prev_rot, prev_moc = tr_end, rot_end, mo_end

    errs = [s["final_error_truth_m"] for s in steps if s["final_error_truth_m"] is not None]
    errs_rot = [s["final_error_truth_rad"] for s in steps if s["final_error_truth_rad"] is not None]
    ratios, ratio_std, ratio_n = {}, {}, {}
    for a, name in enumerate(("x", "y", "z", "roll", "pitch", "yaw")):
        if a < 3:
            key, dkey, j, moved = ("achieved_truth_m" if truth else "achieved_mocap_m"), "desired_m", a, MOVED_M
        else:
            key, dkey, j, moved = "achieved_truth_rad", "desired_rad", a - 3, MOVED_RAD
        # only steps where this axis moved, and only point steps whose start was reached (the previous
        # step ended settled): the ratio of one axis is not diluted by the others' moves
        r = [s[key][j] / s[dkey][j] for s in steps
             if s.get(key) is not None and abs(s[dkey][j]) > moved and s["kind"] in ("jog", "pose", "line")]
        ratios[name] = float(np.mean(r)) if r else None
        ratio_std[name] = float(np.std(r)) if r else None
        ratio_n[name] = len(r)
    failed = [s for s in status if s.plan_state == "failed"]
    pauses = pause_report(status)
    done = any(s.plan_state == "done" for s in status)
    if failed:
        not_as_planned = failed[0].reason
    elif not done:
        not_as_planned = "the plan did not reach its end"
    elif pauses:
        not_as_planned = (f"the plan paused {len(pauses)} time(s) on an unhealthy estimate "
                          f"(first at step {pauses[0]['step']}: {pauses[0]['reason']})")
    else:
        not_as_planned = ""
    tracking = [s["tracking"] for s in steps if "tracking" in s and s["tracking"]]

    lat = np.array([(c.publish_ns - c.source_received_ns) * 1e-9 for c in commands if c.source_received_ns > 0])
    last_est = estimates[-1] if estimates else None
    settles = [s["settle_s"] for s in steps]
    summary = {
        "mode": mode,
        "plan": plan.name,
        "start": start_info,
        "steps": steps,
        "rms_final_error_truth_m": float(np.sqrt(np.mean(np.square(errs)))) if errs else None,
        "max_final_error_truth_m": float(max(errs)) if errs else None,
        "rms_final_error_truth_rad": float(np.sqrt(np.mean(np.square(errs_rot)))) if errs_rot else None,
        "max_final_error_truth_rad": float(max(errs_rot)) if errs_rot else None,
        "max_settle_s": (max(settles) if settles and all(s is not None for s in settles) else None),
        "max_settle_rot_s": (max(s["settle_rot_s"] for s in steps)
                             if steps and all(s["settle_rot_s"] is not None for s in steps) else None),
        "steps_settled": sum(s is not None for s in settles),
        "steps_settled_rot": sum(s["settle_rot_s"] is not None for s in steps),
        "ratio_achieved_over_desired": ratios,
        "ratio_std": ratio_std,
        "ratio_steps": ratio_n,
        "path_tracking_truth_m": {
            "rms": float(np.sqrt(np.mean([t["rms_m"] ** 2 for t in tracking]))) if tracking else None,
            "max": float(max(t["max_m"] for t in tracking)) if tracking else None,
        },
        "latency_mocap_to_command_s": {
            "p50": float(np.percentile(lat, 50)) if len(lat) else None,
            "p99": float(np.percentile(lat, 99)) if len(lat) else None,
            "n": int(len(lat)),
        },
        "loop_overruns": int(status[-1].loop_overruns) if status else None,
        "mocap_frames": {
            "received": len(frames),
            "used": int(last_est.frames_fused) if last_est else 0,
            "rejected": int(last_est.frames_rejected) if last_est else 0,
            "missing": int(frames[-1].missing_frames) if frames else 0,
        },
        "commands": len(commands),
        "plan_completed": done and not not_as_planned,  # reached its end with no pause and no failure
        "plan_reached_end": done,
        "not_as_planned": not_as_planned,
        "pauses": pauses,
        "iso9283": iso_figures(steps, plan, path_runs),
        "outages": outage_report(events or [], status, estimates, truth),
    }
    return summary


def iso_figures(steps: list[dict], plan: Plan, path_runs: dict) -> dict | None:
    """ISO 9283 AP, RP (labelled poses) and AT, RT (labelled paths) of the run, or None without labels."""
    from .iso9283 import from_summary_steps, path_figures
    out = {}
    poses = from_summary_steps(steps, plan)
    if poses:
        out["poses"] = poses
    for label, runs in path_runs.items():
        out[f"path_{label}"] = path_figures(runs[0][0], np.array([a for _, a in runs]))
    return out or None


def pause_report(status: list[ControlStatus]) -> list[dict]:
    """Each stretch of ``plan_state == "paused"``: step, plan time, how long (s) and why."""
    out, cur = [], None
    for s in status:
        if s.plan_state == "paused":
            if cur is None:
                cur = {"step": s.step_index, "plan_time_s": s.plan_time_s, "start_ns": s.stamp_ns,
                       "reason": s.reason.split("): ", 1)[-1] if s.reason.startswith("plan paused") else s.reason}
            cur["end_ns"] = s.stamp_ns
        elif cur is not None:
            cur["end_ns"] = s.stamp_ns
            out.append(cur)
            cur = None
    if cur is not None:
        out.append(cur)
    return [{"step": c["step"], "plan_time_s": c["plan_time_s"], "duration_s": (c["end_ns"] - c["start_ns"]) * 1e-9,
             "reason": c["reason"]} for c in out]


def path_tracking(path, t0: int, t1: int, t_truth, p_truth) -> dict | None:
    """Tracking error of the plate centre (truth) on a path step: against the path's reference at the same
    time, split along and across the path's tangent; RMS and max over the path's travel (m)."""
    if t_truth is None:
        return None
    t_end = t0 + int(path.duration_s * 1e9)
    sel = (t_truth >= t0) & (t_truth <= min(t_end, t1))
    if sel.sum() < 2:
        return None
    ts = (t_truth[sel] - t0) * 1e-9
    s_ref = np.array([path.s_at(t)[0] for t in ts])
    ref = path.pose_at_s(s_ref)[:, :3]
    tan = np.array([path.tangent_at_s(x) for x in s_ref])
    e = p_truth[sel] - ref
    along = np.einsum("ij,ij->i", e, tan)
    across = np.linalg.norm(e - along[:, None] * tan, axis=1)
    norm = np.linalg.norm(e, axis=1)
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    return {"rms_m": rms(norm), "max_m": float(norm.max()), "along_rms_m": rms(along),
            "along_max_m": float(np.abs(along).max()), "across_rms_m": rms(across), "across_max_m": float(across.max()),
            "length_m": path.length_m, "duration_s": path.duration_s}


def outage_report(events: list[dict], status, estimates, truth) -> list[dict]:
    """For each simulated mocap outage: did the estimator coast, hold position, and recover?

    The outage starts when the runner sent it (``ev["sent_ns"]``, the stamp of its ``sim/control``
    message), else, for a plan-time event, at the plan's start plus ``at_s``.
    """
    out = []
    if not events or not status:
        return out
    running = [s for s in status if s.plan_state == "running"]
    if not running:
        return out
    plan_t0 = running[0].stamp_ns - int(running[0].plan_time_s * 1e9)
    for ev in events:
        if ev.get("mocap_outage_s", 0) <= 0:
            continue
        if "sent_ns" in ev:
            a = int(ev["sent_ns"])
        elif ev.get("step") is None:
            a = plan_t0 + int(ev["at_s"] * 1e9)
        else:
            continue  # a step-timed event that was never sent (the plan ended first)
        b = a + int(ev["mocap_outage_s"] * 1e9)
        during = [e for e in estimates if a <= e.stamp_ns <= b]
        # back to "ok" within 1 s of the outage's end, and not unhealthy in the 2 s after that (a
        # single late frame on a loaded machine may still show as a moment of "coasting": counted)
        back = [e for e in estimates if b < e.stamp_ns <= b + 1.0e9]
        after = [e for e in estimates if b + 1.0e9 <= e.stamp_ns <= b + 3.0e9]
        drift = None
        if truth:
            tt, pp = _series(truth, "pose")
            sel = (tt >= a) & (tt <= b)
            if sel.any():
                drift = float(np.max(np.linalg.norm(pp[sel, :3] - pp[sel, :3][0], axis=1)))
        out.append({
            "at_s": ev["at_s"], "duration_s": ev["mocap_outage_s"],
            "coasted": any(e.status == "coasting" for e in during),
            "statuses_during": sorted({e.status for e in during}),
            "recovered": (any(e.status == "ok" for e in back) and bool(after)
                          and all(e.status != "unhealthy" for e in after) and after[-1].status == "ok"),
            "ok_fraction_after": (sum(e.status == "ok" for e in after) / len(after)) if after else 0.0,
            "stopped_commanding": any((not s.commanding) and s.plan_state == "running"
                                      for s in status if a <= s.stamp_ns <= b),
            "max_drift_truth_m": drift,
        })
    return out


def write_summary(summary: dict, path: str | Path) -> None:
    import json
    Path(path).write_text(json.dumps(summary, indent=2))
