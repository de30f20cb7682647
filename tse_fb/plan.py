"""Experiment plans: a start pose and a list of jogs (TOML), turned into absolute targets.

A plan file::

    name = "paper_jog"
    start_pose = [0.0, 0.0, 1.17316, 0.0, 0.0, 0.0]   # m, rad
    hold_s = 1.0                                       # default time at each target

    [[steps]]
    jog_mm = [6.35, 0.0, 0.0]      # translation from the previous target (mm, base frame)
    jog_deg = [0.0, 0.0, 0.0]      # optional rotation increment (deg)
    hold_s = 1.0                   # optional

    [[events]]
    at_s = 12.0                    # seconds after the plan starts
    mocap_outage_s = 2.0           # simulation: the simulated Motive sends nothing for this long

Millimetres and degrees are the human edge; everything is converted to SI here.
The first step is implicit: go to ``start_pose`` and hold (step index 0).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from .config import ConfigError, field, from_mapping, non_negative, positive, read_toml


@dataclasses.dataclass(frozen=True)
class Step:
    jog_mm: tuple[float, float, float] = field((0.0, 0.0, 0.0), doc="translation from the previous target (mm)")
    jog_deg: tuple[float, float, float] = field((0.0, 0.0, 0.0), doc="rotation increment roll, pitch, yaw (deg)")
    hold_s: float | None = field(None, doc="time at this target (s); the plan's hold_s if absent", check=lambda v: None if v is None or v > 0 else "must be > 0")


@dataclasses.dataclass(frozen=True)
class Event:
    at_s: float = field(doc="seconds after the plan starts", check=non_negative)
    mocap_outage_s: float = field(0.0, doc="simulated Motive goes silent for this long (s)", check=non_negative)


@dataclasses.dataclass(frozen=True)
class Plan:
    name: str = field(doc="plan name")
    start_pose: tuple[float, float, float, float, float, float] = field(doc="start pose (m, rad)")
    hold_s: float = field(1.0, doc="default time at each target (s)", check=positive)
    start_hold_s: float = field(1.5, doc="time at the start pose before the first jog (s)", check=positive)
    description: str = field("", doc="what the plan is for")
    steps: tuple[Step, ...] = field((), doc="the jogs, in order")
    events: tuple[Event, ...] = field((), doc="timed events (simulation)")

    @classmethod
    def from_toml(cls, path: str | Path) -> "Plan":
        plan = from_mapping(cls, read_toml(path), f"plan {Path(path).name}")
        if not plan.steps:
            raise ConfigError(f"plan {str(path)!r} has no [[steps]]")
        return plan

    def targets(self) -> list[dict]:
        """Absolute targets: [{index, pose (6,), desired (6,) increment, start_s, end_s}], index 0 = start."""
        out = []
        pose = np.asarray(self.start_pose, float)
        t = 0.0
        out.append({"index": 0, "pose": pose.copy(), "desired": np.zeros(6), "start_s": t, "end_s": t + self.start_hold_s})
        t += self.start_hold_s
        for i, s in enumerate(self.steps, start=1):
            inc = np.concatenate([np.asarray(s.jog_mm) * 1e-3, np.radians(s.jog_deg)])
            pose = pose + inc
            hold = s.hold_s if s.hold_s is not None else self.hold_s
            out.append({"index": i, "pose": pose.copy(), "desired": inc, "start_s": t, "end_s": t + hold})
            t += hold
        return out

    @property
    def duration_s(self) -> float:
        return self.targets()[-1]["end_s"]


def check_reachable(plan: Plan, geom) -> None:
    """Refuse a plan with a target outside the workspace, naming the step and the reason."""
    from . import kinematics
    for t in plan.targets():
        try:
            kinematics.inverse(t["pose"], geom)
        except kinematics.WorkspaceError as exc:
            pose_mm = ", ".join(f"{v * 1e3:.2f}" for v in t["pose"][:3])
            raise ConfigError(f"plan {plan.name!r} step {t['index']} target ({pose_mm}) mm, "
                              f"rpy {np.degrees(t['pose'][3:]).round(3).tolist()} deg is unreachable: {exc}") from None


__all__ = ["Plan", "Step", "Event", "check_reachable", "math"]
