"""Experiment plans: a start pose and a list of jogs (TOML), turned into absolute targets.

A plan file::

    name = "paper_jog"
    start_pose = [0.0, 0.0, 1.17316, 0.0, 0.0, 0.0]   # m, rad
    hold_s = 1.0                                       # default time at each target

    [[steps]]
    jog_mm = [6.35, 0.0, 0.0]      # translation from the previous target (mm, base frame)
    jog_deg = [0.0, 0.0, 0.0]      # optional rotation increment (deg)
    hold_s = 1.0                   # optional

    [[steps]]
    position_mm = [20.0, -15.0, 1100.0]  # an absolute target: plate centre, base frame (mm)
    rpy_deg = [1.0, -0.5, 2.0]     # optional with position_mm: its roll, pitch, yaw (deg, eq 1); default 0
    hold_s = 3.0                   # time from this step's start to the next (travel included)

    [[events]]
    at_s = 12.0                    # seconds after the plan starts
    mocap_outage_s = 2.0           # simulation: the simulated Motive sends nothing for this long

Millimetres and degrees are the human edge; everything is converted to SI here.
The first step is implicit: go to ``start_pose`` and hold (step index 0).
A step is a jog (``jog_mm``/``jog_deg``, relative to the previous target) or
an absolute pose (``position_mm`` with optional ``rpy_deg``), not both.
Steps are timed: each lasts its ``hold_s``, whether the robot got there or not,
so a hold must cover the travel to the target as well.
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
    position_mm: tuple[float, float, float] | None = field(
        None, doc="absolute target: plate centre in the base frame (mm); instead of a jog")
    rpy_deg: tuple[float, float, float] | None = field(
        None, doc="with position_mm: the target's roll, pitch, yaw (deg, eq 1); default zeros")
    hold_s: float | None = field(None, doc="time at this target (s); the plan's hold_s if absent", check=lambda v: None if v is None or v > 0 else "must be > 0")

    @property
    def absolute(self) -> bool:
        return self.position_mm is not None

    def problem(self) -> str | None:
        """Why this step is not a jog or an absolute pose, or None."""
        if self.rpy_deg is not None and self.position_mm is None:
            return f"rpy_deg = {list(self.rpy_deg)} needs position_mm (an absolute pose); a rotation jog is jog_deg"
        if self.absolute and (any(self.jog_mm) or any(self.jog_deg)):
            return (f"position_mm = {list(self.position_mm)} is an absolute pose, but the step also jogs "
                    f"(jog_mm = {list(self.jog_mm)}, jog_deg = {list(self.jog_deg)}): give one or the other")
        return None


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
        for i, step in enumerate(plan.steps, start=1):
            problem = step.problem()
            if problem:
                raise ConfigError(f"plan {str(path)!r} step {i} ([[steps]] number {i}): {problem}")
        return plan

    def targets(self) -> list[dict]:
        """Absolute targets: [{index, pose (6,), desired (6,) increment, absolute, start_s, end_s}], index 0 = start.

        ``absolute`` is True for the start and for ``position_mm`` steps (the pose is the goal itself),
        False for jogs (``desired`` is the jog).
        """
        out = []
        pose = np.asarray(self.start_pose, float)
        t = 0.0
        out.append({"index": 0, "pose": pose.copy(), "desired": np.zeros(6), "absolute": True, "start_s": t,
                    "end_s": t + self.start_hold_s})
        t += self.start_hold_s
        for i, s in enumerate(self.steps, start=1):
            if s.absolute:
                new = np.concatenate([np.asarray(s.position_mm) * 1e-3, np.radians(s.rpy_deg or (0.0, 0.0, 0.0))])
                inc = new - pose
            else:
                inc = np.concatenate([np.asarray(s.jog_mm) * 1e-3, np.radians(s.jog_deg)])
            pose = pose + inc
            hold = s.hold_s if s.hold_s is not None else self.hold_s
            out.append({"index": i, "pose": pose.copy(), "desired": inc, "absolute": s.absolute, "start_s": t,
                        "end_s": t + hold})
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
