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
    running = [s for s in status if s.plan_state in ("running", "done")]
    out = []
    cur, start = None, None
    for s in running:
        idx = s.step_index if s.plan_state == "running" else -2
        if idx != cur:
            if cur is not None and cur >= 0:
                out.append((cur, start, s.stamp_ns))
            cur, start = idx, s.stamp_ns
        if s.plan_state == "done":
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

    t_truth = p_truth = None
    if truth:
        t_truth, poses = _series(truth, "pose")
        p_truth = poses[:, :3]
    t_moc = p_moc = None
    good = [f for f in frames if all(f.valid)]
    if good:
        t_moc = np.array([f.stamp_ns for f in good], dtype=np.int64)
        p_moc = pose_from_markers(np.array([f.markers_base_m for f in good], float), geom, method="svd")[:, :3]

    def end_value(t, p, t_end, span_ns=50_000_000):
        """Mean over the last 50 ms of the step (averages mocap noise)."""
        if t is None:
            return None
        sel = (t <= t_end) & (t > t_end - span_ns)
        return p[sel].mean(axis=0) if sel.any() else _at(t_end, t, p)

    steps = []
    prev_truth = prev_moc = None
    start_info = None
    for idx, t0, t1 in windows:
        tgt = targets.get(idx)
        if tgt is None:
            continue
        goal = tgt["pose"][:3]
        tr_end = end_value(t_truth, p_truth, t1)
        mo_end = end_value(t_moc, p_moc, t1)
        err = None if tr_end is None else float(np.linalg.norm(tr_end - goal))
        settle = None
        if t_truth is not None:
            sel = (t_truth >= t0) & (t_truth <= t1)
            if sel.any():
                inside = np.linalg.norm(p_truth[sel] - goal, axis=1) <= SETTLE_TOL_M
                if inside[-1]:
                    outside = np.nonzero(~inside)[0]
                    first = 0 if len(outside) == 0 else outside[-1] + 1
                    settle = float((t_truth[sel][first] - t0) * 1e-9)
        if idx == 0:
            start_info = {"target_m": goal.tolist(), "final_error_truth_m": err, "settle_s": settle}
        else:
            steps.append({
                "index": idx,
                "desired_m": tgt["desired"][:3].tolist(),
                "achieved_truth_m": None if tr_end is None or prev_truth is None else (tr_end - prev_truth).tolist(),
                "achieved_mocap_m": None if mo_end is None or prev_moc is None else (mo_end - prev_moc).tolist(),
                "final_error_truth_m": err,
                "settle_s": settle,
                "duration_s": float((t1 - t0) * 1e-9),
            })
        prev_truth, prev_moc = tr_end, mo_end

    errs = [s["final_error_truth_m"] for s in steps if s["final_error_truth_m"] is not None]
    ratios, ratio_std = {}, {}
    for a, name in enumerate("xyz"):
        key = "achieved_truth_m" if truth else "achieved_mocap_m"
        r = [s[key][a] / s["desired_m"][a] for s in steps
             if s[key] is not None and abs(s["desired_m"][a]) > 1e-9]
        ratios[name] = float(np.mean(r)) if r else None
        ratio_std[name] = float(np.std(r)) if r else None

    lat = np.array([(c.publish_ns - c.source_received_ns) * 1e-9 for c in commands if c.source_received_ns > 0])
    last_est = estimates[-1] if estimates else None
    settles = [s["settle_s"] for s in steps]
    summary = {
        "mode": mode,
        "plan": plan.name,
        "start": start_info,
        "steps": steps,
        "rms_final_error_truth_m": float(np.sqrt(np.mean(np.square(errs)))) if errs else None,
        "max_settle_s": (max(settles) if settles and all(s is not None for s in settles) else None),
        "steps_settled": sum(s is not None for s in settles),
        "ratio_achieved_over_desired": ratios,
        "ratio_std": ratio_std,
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
        "plan_completed": any(s.plan_state == "done" for s in status),
        "outages": outage_report(events or [], status, estimates, truth),
    }
    return summary


def outage_report(events: list[dict], status, estimates, truth) -> list[dict]:
    """For each simulated mocap outage: did the estimator coast, hold position, and recover?"""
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
        a = plan_t0 + int(ev["at_s"] * 1e9)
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
