"""The run report: desired and measured translation and rotation against time, as in the paper's Fig. 11."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .frames import pose_from_markers
from .geometry import Geometry
from .plan import Plan
from .summary import step_windows


def plot_run(log: dict, plan: Plan, geom: Geometry, title: str, path: str | Path) -> Path:
    """PNG of x, y, z (mm) and roll, pitch, yaw (mrad), relative to the plan's start pose, against time.

    The desired trace is the plan's targets over the step windows, and the path's reference along a path
    step; truth (simulation) and mocap drawn over it."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    status = log.get("control/status", [])
    windows = step_windows(status)
    targets = {t["index"]: t for t in plan.targets()}
    start = np.asarray(plan.start_pose, float)
    t0 = windows[0][1] if windows else (status[0].stamp_ns if status else 0)

    fig, axes = plt.subplots(3, 2, figsize=(13, 7.5), sharex=True)
    frames = [f for f in log.get("mocap/markers", []) if all(f.valid)]
    if frames:
        tm = (np.array([f.stamp_ns for f in frames]) - t0) * 1e-9
        pm = pose_from_markers(np.array([f.markers_base_m for f in frames], float), geom, method="svd")
    truth = log.get("sim/truth", [])
    if truth:
        tt = (np.array([m.stamp_ns for m in truth]) - t0) * 1e-9
        pt = np.array([m.pose for m in truth])
    # desired: each step's target over its window, or its path's reference while the path runs
    ts, ds = [], []
    for idx, a0, a1 in windows:
        tgt = targets.get(idx)
        if tgt is None:
            continue
        w0, w1 = (a0 - t0) * 1e-9, (a1 - t0) * 1e-9
        if tgt["path"] is not None:
            tp = np.linspace(0.0, w1 - w0, 200)
            ts += list(w0 + tp)
            ds += [tgt["path"].pose_at(x) for x in tp]
        else:
            ts += [w0, w1]
            ds += [tgt["pose"], tgt["pose"]]
    ds = np.array(ds) if ds else np.zeros((0, 6))
    for a in range(6):
        ax = axes[a % 3, a // 3]
        scale, unit = (1e3, "mm") if a < 3 else (1e3, "mrad")
        name = ("x", "y", "z", "roll", "pitch", "yaw")[a]
        ax.plot(ts, (ds[:, a] - start[a]) * scale, "k-", lw=1.5, label="desired")
        if frames:
            ax.plot(tm, (pm[:, a] - start[a]) * scale, ".", ms=1.5, color="tab:blue", label="measured (mocap)")
        if truth:
            ax.plot(tt, (pt[:, a] - start[a]) * scale, "-", lw=0.8, color="tab:red", alpha=0.7, label="truth (sim)")
        ax.set_ylabel(f"{name} ({unit})")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time since plan start (s)")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
