"""The run report: desired and measured translation against time, as in the paper's Fig. 11."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .frames import pose_from_markers
from .geometry import Geometry
from .plan import Plan
from .summary import step_windows


def plot_run(log: dict, plan: Plan, geom: Geometry, title: str, path: str | Path) -> Path:
    """PNG of x, y, z translation (mm, relative to the plan's start pose) against time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    status = log.get("control/status", [])
    windows = step_windows(status)
    targets = {t["index"]: t for t in plan.targets()}
    start = np.asarray(plan.start_pose[:3])
    t0 = windows[0][1] if windows else (status[0].stamp_ns if status else 0)

    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    frames = [f for f in log.get("mocap/markers", []) if all(f.valid)]
    if frames:
        tm = (np.array([f.stamp_ns for f in frames]) - t0) * 1e-9
        pm = pose_from_markers(np.array([f.markers_base_m for f in frames], float), geom, method="svd")[:, :3]
    truth = log.get("sim/truth", [])
    if truth:
        tt = (np.array([m.stamp_ns for m in truth]) - t0) * 1e-9
        pt = np.array([m.pose[:3] for m in truth])
    for a, ax in enumerate(axes):
        # desired: a staircase of plan targets over the step windows
        ts, ds = [], []
        for idx, a0, a1 in windows:
            if idx in targets:
                d = (targets[idx]["pose"][a] - start[a]) * 1e3
                ts += [(a0 - t0) * 1e-9, (a1 - t0) * 1e-9]
                ds += [d, d]
        ax.plot(ts, ds, "k-", lw=1.5, label="desired")
        if frames:
            ax.plot(tm, (pm[:, a] - start[a]) * 1e3, ".", ms=1.5, color="tab:blue", label="measured (mocap)")
        if truth:
            ax.plot(tt, (pt[:, a] - start[a]) * 1e3, "-", lw=0.8, color="tab:red", alpha=0.7, label="truth (sim)")
        ax.set_ylabel(f"{'xyz'[a]} (mm)")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time since plan start (s)")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
