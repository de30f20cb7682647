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

    [[events]]
    step = 1                       # optional: at_s counts from when step 1 (the first jog) settled
    at_s = 1.0
    mocap_outage_s = 2.0

Millimetres and degrees are the human edge; everything is converted to SI here.
The first step is implicit: go to ``start_pose`` and hold (step index 0).
A step is a jog (``jog_mm``/``jog_deg``, relative to the previous target) or
an absolute pose (``position_mm`` with optional ``rpy_deg``), not both.
A step may also be a continuous path (``path``), travelled at ``speed_mm_s``::

    [[steps]]                      # a straight line to an absolute pose (or to a jog)
    path = "line"
    position_mm = [100.0, 0.0, 1200.0]
    speed_mm_s = 10.0

    [[steps]]                      # a circular arc (a helix with rise_mm) about axis through centre_mm
    path = "arc"
    centre_mm = [75.0, 0.0, 1200.0]
    sweep_deg = 360.0
    axis = [0.0, 0.0, 1.0]         # optional, default z
    rise_mm = 0.0                  # optional: a helix
    speed_mm_s = 10.0

    [[steps]]                      # a cubic spline through absolute waypoints
    path = "spline"
    waypoints_mm = [[0.0, 20.0, 1180.0], [20.0, 0.0, 1160.0]]
    waypoints_rpy_deg = [[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]   # optional, default zeros
    speed_mm_s = 10.0

Steps wait: a step ends when its target (a path's end) is reached and settled
(the estimate's distance from it plus ``settle_sigmas`` times the estimate's standard deviation
within ``settle_tol_mm`` and ``settle_tol_mrad``, for ``settle_s``: the plate itself is then within the
tolerance at about that many sigmas), and not before ``hold_s`` from its start; then it dwells
``dwell_s``. A step not settled within its ``timeout_s`` (default: twice the
travel at the reference speeds plus 20 s) fails the run. The start pose is
step 0 and waits the same way.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Literal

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
    hold_s: float | None = field(None, doc="least time from this step's start to the next (s); the plan's hold_s if absent", check=lambda v: None if v is None or v > 0 else "must be > 0")
    dwell_s: float = field(0.0, doc="time held at the target after it settled (s)", check=non_negative)
    label: str = field("", doc="a name for the target (e.g. ISO 9283 pose P1..P5): its visits are grouped by it")
    timeout_s: float | None = field(None, doc="the step fails the run if not settled by then (s); default: the plan's", check=lambda v: None if v is None or v > 0 else "must be > 0")
    path: Literal["", "line", "arc", "spline"] = field("", doc="a continuous path to the target: line, arc (helix with rise_mm) or spline; empty: a point-to-point move")
    speed_mm_s: float | None = field(None, doc="a path's speed along it (mm/s)", check=lambda v: None if v is None or v > 0 else "must be > 0")
    centre_mm: tuple[float, float, float] | None = field(None, doc="arc: a point on its axis (mm, base frame)")
    axis: tuple[float, float, float] = field((0.0, 0.0, 1.0), doc="arc: its axis (base frame), right hand")
    sweep_deg: float = field(0.0, doc="arc: the angle the plate centre turns about the axis (deg)")
    rise_mm: float = field(0.0, doc="arc: the rise along the axis over the sweep (mm): a helix")
    waypoints_mm: tuple[tuple[float, float, float], ...] = field((), doc="spline: absolute positions it passes (mm)")
    waypoints_rpy_deg: tuple[tuple[float, float, float], ...] = field((), doc="spline: the waypoints' roll, pitch, yaw (deg); default zeros")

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
        if self.path and self.speed_mm_s is None:
            return f"path = {self.path!r} needs speed_mm_s (its speed along the path, mm/s)"
        if not self.path and self.speed_mm_s is not None:
            return f"speed_mm_s = {self.speed_mm_s} needs a path (path = \"line\", \"arc\" or \"spline\")"
        if self.path == "arc":
            if self.centre_mm is None or self.sweep_deg == 0:
                return f"path = 'arc' needs centre_mm and a non-zero sweep_deg, got {self.centre_mm}, {self.sweep_deg}"
            if self.absolute or any(self.jog_mm) or any(self.jog_deg):
                return "path = 'arc' ends where its sweep ends: no position_mm or jog with it"
            if not np.linalg.norm(self.axis) > 0:
                return f"axis = {list(self.axis)} must not be zero"
        elif self.path != "arc" and (self.centre_mm is not None or self.sweep_deg or self.rise_mm):
            return "centre_mm, sweep_deg and rise_mm belong to path = 'arc'"
        if self.path == "spline":
            if not self.waypoints_mm:
                return "path = 'spline' needs waypoints_mm (at least one absolute position)"
            if self.absolute or any(self.jog_mm) or any(self.jog_deg):
                return "path = 'spline' ends at its last waypoint: no position_mm or jog with it"
            if self.waypoints_rpy_deg and len(self.waypoints_rpy_deg) != len(self.waypoints_mm):
                return (f"waypoints_rpy_deg has {len(self.waypoints_rpy_deg)} rows, waypoints_mm "
                        f"{len(self.waypoints_mm)}: one rotation per waypoint")
        elif self.waypoints_mm or self.waypoints_rpy_deg:
            return "waypoints_mm and waypoints_rpy_deg belong to path = 'spline'"
        return None

    def make_path(self, start: np.ndarray, accel_m_s2: float):
        """This step's :class:`tse_fb.paths.Path` from pose ``start``, or None for a point-to-point step."""
        from . import paths
        if not self.path:
            return None
        v = self.speed_mm_s * 1e-3
        if self.path == "arc":
            return paths.arc(start, np.asarray(self.centre_mm) * 1e-3, np.asarray(self.axis, float),
                             math.radians(self.sweep_deg), self.rise_mm * 1e-3, v, accel_m_s2)
        if self.path == "spline":
            rpy = self.waypoints_rpy_deg or ((0.0, 0.0, 0.0),) * len(self.waypoints_mm)
            wp = np.column_stack([np.asarray(self.waypoints_mm) * 1e-3, np.radians(rpy)])
            return paths.spline(start, wp, v, accel_m_s2)
        return paths.line(start, self.end_pose(start), v, accel_m_s2)

    def end_pose(self, start: np.ndarray) -> np.ndarray:
        """The pose this step ends at (a point step's target, a line's end) from pose ``start``."""
        if self.absolute:
            return np.concatenate([np.asarray(self.position_mm) * 1e-3, np.radians(self.rpy_deg or (0.0, 0.0, 0.0))])
        return np.asarray(start, float) + np.concatenate([np.asarray(self.jog_mm) * 1e-3, np.radians(self.jog_deg)])


@dataclasses.dataclass(frozen=True)
class Event:
    at_s: float = field(doc="seconds after the plan starts, or with step after that step settled", check=non_negative)
    step: int | None = field(None, doc="at_s counts from when this step's target was reached and settled (the first "
                                       "jog is step 1, the start pose 0): steps wait for their settle, so the plan's "
                                       "clock does not say when a hold begins",
                             check=lambda v: None if v is None or v >= 0 else "must be >= 0")
    mocap_outage_s: float = field(0.0, doc="simulated Motive goes silent for this long (s)", check=non_negative)


@dataclasses.dataclass(frozen=True)
class Plan:
    name: str = field(doc="plan name")
    start_pose: tuple[float, float, float, float, float, float] = field(doc="start pose (m, rad)")
    hold_s: float = field(1.0, doc="default time at each target (s)", check=positive)
    start_hold_s: float = field(1.5, doc="least time at the start pose before the first step (s)", check=positive)
    settle_tol_mm: float = field(0.1, doc="a target is reached when the estimate is this close in position (mm)", check=positive)
    settle_tol_mrad: float = field(0.5, doc="... and this close in rotation (mrad, norm of roll pitch yaw)", check=positive)
    settle_s: float = field(0.3, doc="... for this long (s)", check=non_negative)
    settle_sigmas: float = field(
        3.0, doc="... counting this many of the estimate's standard deviations (largest direction; position and "
                 "rotation) into its distance from the target: an estimate 0.2 mrad off and 0.15 mrad uncertain "
                 "is not surely a plate within 0.5 mrad", check=non_negative)
    timeout_s: float | None = field(None, doc="a step not settled by then fails the run (s); default: twice its travel "
                                              "at the reference speeds (or its path's time) plus 20 s",
                                    check=lambda v: None if v is None or v > 0 else "must be > 0")
    accel_mm_s2: float = field(100.0, doc="paths: acceleration at their start and end (mm/s^2)", check=positive)
    max_pause_s: float = field(10.0, doc="an unhealthy estimate that lasts longer than this fails the run (s)", check=positive)
    description: str = field("", doc="what the plan is for")
    steps: tuple[Step, ...] = field((), doc="the jogs, in order")
    events: tuple[Event, ...] = field((), doc="timed events (simulation)")

    def within_tolerance(self, error, cov=None) -> bool:
        """Whether a target counts as reached: the estimate's error ``error`` (6,: target - estimate, m and rad)
        plus ``settle_sigmas`` of its standard deviation (``cov`` 6x6, largest direction) within the
        tolerances, position and rotation each; the plate itself is then within them at about that many
        sigmas, not only the estimate."""
        e = np.asarray(error, float)
        m_p = m_r = 0.0
        if cov is not None:
            c = np.asarray(cov, float)
            m_p = self.settle_sigmas * math.sqrt(max(float(np.linalg.eigvalsh(c[:3, :3])[-1]), 0.0))
            m_r = self.settle_sigmas * math.sqrt(max(float(np.linalg.eigvalsh(c[3:, 3:])[-1]), 0.0))
        return bool(np.linalg.norm(e[:3]) + m_p <= self.settle_tol_mm * 1e-3
                    and np.linalg.norm(e[3:]) + m_r <= self.settle_tol_mrad * 1e-3)

    @classmethod
    def from_toml(cls, path: str | Path) -> "Plan":
        plan = from_mapping(cls, read_toml(path), f"plan {Path(path).name}")
        if not plan.steps:
            raise ConfigError(f"plan {str(path)!r} has no [[steps]]")
        for i, step in enumerate(plan.steps, start=1):
            problem = step.problem()
            if problem:
                raise ConfigError(f"plan {str(path)!r} step {i} ([[steps]] number {i}): {problem}")
        for i, ev in enumerate(plan.events, start=1):
            if ev.step is not None and ev.step > len(plan.steps):
                raise ConfigError(f"plan {str(path)!r} [[events]] number {i}: step = {ev.step}, but the plan has "
                                  f"steps 0 (the start pose) to {len(plan.steps)}")
        return plan

    def targets(self) -> list[dict]:
        """Absolute targets: [{index, pose (6,), desired (6,) increment, absolute, start_s, end_s, hold_s,
        dwell_s, timeout_s, path}], index 0 = start.

        ``absolute`` is True for the start and for ``position_mm`` steps (the pose is the goal itself),
        False for jogs and paths (``desired`` is the increment). ``start_s``/``end_s`` are nominal (the
        least hold, or a path's time); the controller waits for each target to settle. ``timeout_s``
        is None where the controller's reference speeds decide it (see :func:`step_timeout_s`).
        """
        out = []
        pose = np.asarray(self.start_pose, float)
        t = 0.0
        out.append({"index": 0, "pose": pose.copy(), "desired": np.zeros(6), "absolute": True, "start_s": t,
                    "end_s": t + self.start_hold_s, "hold_s": self.start_hold_s, "dwell_s": 0.0,
                    "timeout_s": self.timeout_s, "path": None})
        t += self.start_hold_s
        accel = self.accel_mm_s2 * 1e-3
        for i, s in enumerate(self.steps, start=1):
            path = s.make_path(pose, accel)
            new = path.poses[-1].copy() if path is not None else s.end_pose(pose)
            inc = new - pose
            pose = new
            hold = s.hold_s if s.hold_s is not None else self.hold_s
            if path is not None:
                hold = max(hold if s.hold_s is not None else 0.0, path.duration_s)
            out.append({"index": i, "pose": pose.copy(), "desired": inc, "absolute": s.absolute and path is None,
                        "start_s": t, "end_s": t + hold, "hold_s": hold, "dwell_s": s.dwell_s,
                        "timeout_s": s.timeout_s if s.timeout_s is not None else self.timeout_s, "path": path})
            t += hold
        return out

    @property
    def duration_s(self) -> float:
        """The nominal duration: every step its least hold (or its path's time), no waiting."""
        return self.targets()[-1]["end_s"]

    def max_duration_s(self, ref_speed_m_s: float, ref_rot_speed_rad_s: float) -> float:
        """The longest the plan may take before a step times out (s)."""
        tg = self.targets()
        total, prev = 0.0, tg[0]["pose"]
        for t in tg:
            total += step_timeout_s(t, prev, ref_speed_m_s, ref_rot_speed_rad_s) + t["dwell_s"]
            prev = t["pose"]
        return total


def travel_s(a: np.ndarray, b: np.ndarray, ref_speed_m_s: float, ref_rot_speed_rad_s: float) -> float:
    """Time of the reference's straight move from pose a to pose b at the reference speeds (s)."""
    d = np.asarray(b, float) - np.asarray(a, float)
    return max(float(np.linalg.norm(d[:3])) / ref_speed_m_s, float(np.linalg.norm(d[3:])) / ref_rot_speed_rad_s)


# the time a step may take beyond twice its travel: the estimate averages at rest until it is sure of the
# target (3 sigmas within the tolerance), at 100 Hz with 0.3 mm markers up to 10-14 s after a tilt at 0.4 m
SETTLE_SLACK_S = 20.0


def step_timeout_s(target: dict, previous_pose: np.ndarray, ref_speed_m_s: float, ref_rot_speed_rad_s: float) -> float:
    """A step's timeout: its own, else twice its travel (a path's time) plus SETTLE_SLACK_S, at least its hold plus
    that."""
    if target["timeout_s"] is not None:
        return float(target["timeout_s"])
    move = (target["path"].duration_s if target["path"] is not None
            else travel_s(previous_pose, target["pose"], ref_speed_m_s, ref_rot_speed_rad_s))
    return max(2.0 * move, target["hold_s"]) + SETTLE_SLACK_S


def _move_samples(target: dict, prev_pose: np.ndarray, ref_speed_m_s: float, ref_rot_speed_rad_s: float):
    """Poses (N, 6) along the move into ``target`` and their times (N,) from the move's start (s).

    A path is sampled at least every 0.5 mm of its length; a point-to-point move along the reference's
    straight line (what :func:`tse_fb.feedback.ramp_towards` travels) every 0.5 mm and 0.5 mrad."""
    path = target["path"]
    if path is not None:
        T = path.duration_s
        n = max(int(np.ceil(path.length_m / 5e-4)), int(np.ceil(T / 0.05)), 1) + 1
        ts = np.linspace(0.0, T, n)
        return path.pose_at_s(np.array([path.s_at(t)[0] for t in ts])), ts
    d = target["pose"] - prev_pose
    n = max(int(np.ceil(np.linalg.norm(d[:3]) / 5e-4)), int(np.ceil(np.linalg.norm(d[3:]) / 5e-4)), 1) + 1
    w = np.linspace(0.0, 1.0, n)
    return prev_pose[None, :] + w[:, None] * d[None, :], w * travel_s(prev_pose, target["pose"], ref_speed_m_s,
                                                                       ref_rot_speed_rad_s)


def check_reachable(plan: Plan, geom, gains=None) -> None:
    """Refuse a plan before anything moves: a target, or any pose along a move or path into it, outside
    the workspace (slide travel, alpha hard stops), or a path faster than the slides may go.

    The error names the step, the time along its move and the limit. ``gains``
    (:class:`tse_fb.feedback.Gains`): the reference speeds and the law's slide rate limit (defaults if None)."""
    from . import kinematics
    from .feedback import Gains
    gains = gains if gains is not None else Gains()
    v_slide = min(float(geom.actuators.max_speed_m_s), float(gains.max_slide_speed_m_s))
    try:
        targets = plan.targets()
    except ValueError as exc:
        raise ConfigError(f"plan {plan.name!r}: {exc}") from None
    prev = targets[0]["pose"]
    for t in targets:
        kind = f"path ({t['path'].kind})" if t["path"] is not None else "move"
        poses, ts = _move_samples(t, prev, gains.ref_speed_m_s, gains.ref_rot_speed_rad_s)
        if t["index"] == 0:
            poses, ts = poses[-1:], ts[-1:]
        ok = kinematics.reachable(poses, geom)
        if not ok.all():
            k = int(np.argmin(ok))
            try:
                kinematics.inverse(poses[k], geom)
                why = "unreachable"
            except kinematics.WorkspaceError as exc:
                why = str(exc)
            pose_mm = ", ".join(f"{v * 1e3:.2f}" for v in poses[k][:3])
            where = ("target" if k == len(poses) - 1 else
                     f"{kind} at {ts[k]:.2f} s of {ts[-1]:.2f} s along it")
            raise ConfigError(f"plan {plan.name!r} step {t['index']} {where}: pose ({pose_mm}) mm, "
                              f"rpy {np.degrees(poses[k][3:]).round(3).tolist()} deg is unreachable: {why}")
        if t["path"] is not None and len(poses) > 1:
            # slide speeds along the path: dq/dt = J_I(p) dp/dt (eq 19)
            q = kinematics.inverse(poses, geom)
            qdot = np.abs(np.diff(q, axis=0) / np.diff(ts)[:, None])
            k, j = np.unravel_index(int(np.argmax(qdot)), qdot.shape)
            if qdot[k, j] > v_slide:
                raise ConfigError(
                    f"plan {plan.name!r} step {t['index']} {kind} at {ts[k]:.2f} s of {ts[-1]:.2f} s: slide {j + 1} "
                    f"would move at {qdot[k, j] * 1e3:.2f} mm/s, above the slides' limit {v_slide * 1e3:.2f} mm/s "
                    f"(speed_mm_s = {t['path'].speed_m_s * 1e3:g}); slow the path down")
        prev = t["pose"]


__all__ = ["Plan", "Step", "Event", "check_reachable", "travel_s", "step_timeout_s"]
