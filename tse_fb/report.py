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


def plot_iso9283(figures: dict, title: str, path: str | Path) -> Path:
    """PNG of a run's ISO 9283 figures (``summary["iso9283"]``): pose accuracy AP and repeatability RP per pose,
    position (mm) and orientation (mrad, per axis a, b, c), and each path's AT and RT in a table."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    poses = figures.get("poses")
    paths = {k[5:]: v for k, v in figures.items() if k.startswith("path_")}
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5), gridspec_kw={"width_ratios": [1, 1.4, 0.9]})
    if poses:
        labels = poses["labels"]
        x = np.arange(len(labels))
        ax = axes[0]
        ax.bar(x - 0.2, np.asarray(poses["AP_m"]) * 1e3, 0.4, label="AP")
        ax.bar(x + 0.2, np.asarray(poses["RP_m"]) * 1e3, 0.4, label="RP")
        ax.set_xticks(x, labels)
        ax.set_ylabel("position (mm)")
        ax.set_title(f"pose accuracy and repeatability, {poses['cycles']} cycles")
        ax.legend()
        ax = axes[1]
        ap, rp = np.asarray(poses["AP_rad"]) * 1e3, np.asarray(poses["RP_rad"]) * 1e3
        for k, name in enumerate("abc"):
            ax.bar(x + (k - 1) * 0.13 - 0.07, np.abs(ap[:, k]), 0.13, label=f"|AP_{name}|")
            ax.bar(x + (k - 1) * 0.13 + 0.33, rp[:, k], 0.13, label=f"RP_{name}", hatch="//", alpha=0.7)
        ax.set_xticks(x + 0.13, labels)
        ax.set_ylabel("orientation (mrad)")
        ax.set_title("orientation (roll a, pitch b, yaw c)")
        ax.legend(ncol=2, fontsize=8)
    else:
        for ax in axes[:2]:
            ax.text(0.5, 0.5, "no labelled poses (P1..P5) with 2 or more cycles", ha="center", va="center")
            ax.set_axis_off()
    ax = axes[2]
    ax.set_axis_off()
    rows = [["", "AT (mm)", "RT (mm)", "cycles"]]
    rows += [[k, f"{v['AT_m'] * 1e3:.4f}", f"{v['RT_m'] * 1e3:.4f}", str(v["cycles"])] for k, v in paths.items()]
    if poses:
        rows += [["AP / RP max", f"{poses['AP_max_m'] * 1e3:.4f}", f"{poses['RP_max_m'] * 1e3:.4f}", "mm"],
                 ["", f"{poses['AP_max_rad'] * 1e3:.4f}", f"{poses['RP_max_rad'] * 1e3:.4f}", "mrad"]]
    ax.table(cellText=rows, loc="center").scale(1.0, 1.6)
    ax.set_title("paths (ISO 9283 AT, RT) and maxima")
    fig.suptitle(f"{title}: ISO 9283")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
