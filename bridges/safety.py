"""The drive process's last line of safety: what a slide command may ask, and how fast.

:class:`CommandGuard` decides whether a ``drives/command`` is obeyed. In order,
it refuses a command that is stale (older than ``max_command_age_s``, stamped
in the future by more than that, or older than the last one obeyed from the
same sender), not finite, outside the slide travel or the alpha hard stops
(:func:`tse_fb.kinematics.check_q`), or outside the workspace (no plate pose
fits the slides, :func:`tse_fb.kinematics.forward`). A command whose step from
the previous one asks for more than the slide speed limit is clamped (its
target is approached at the limit) or, with ``speed_policy = "refuse"``,
refused. Every verdict names the field and the value.

:class:`SetpointGenerator` turns the obeyed target into one setpoint per SYNC
period for cyclic synchronous position: straight in q (all six slides arrive
together), no slide faster than the speed limit, no faster change of speed
than the acceleration limit, and stopping on the target.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from tse_fb import kinematics
from tse_fb.geometry import CENTRE_POSE, Geometry

SLIDES = ("sA1", "sB1", "sA2", "sB2", "sA3", "sB3")


@dataclasses.dataclass(frozen=True)
class Verdict:
    """What the guard made of one command."""

    accepted: bool
    kind: str = ""        # refusal or clamp kind ("stale", "limits", "workspace", "speed", ...)
    message: str = ""     # names the command, the field and the value
    clamped: bool = False
    pose: np.ndarray | None = None  # the model pose of the target (accepted commands)


class CommandGuard:
    """Checks slide targets against the robot's limits and the speed limit.

    Parameters
    ----------
    geom : Geometry
        Model geometry: slide travel, alpha hard stops, and ``actuators.max_speed_m_s``.
    sync_period_s : float
        The shortest time a command step is spread over.
    max_command_age_s : float
        Oldest (and furthest in the future) a command stamp may be; 0 turns the check off.
    speed_policy : "clamp" or "refuse"
    speed_tolerance : float
        Fraction above the speed limit still taken as within it (timing noise of the sender).
    """

    def __init__(self, geom: Geometry, sync_period_s: float, max_command_age_s: float = 0.1,
                 speed_policy: str = "clamp", speed_tolerance: float = 0.1):
        self.geom = geom
        self.sync_period_s = sync_period_s
        self.max_age_ns = int(max_command_age_s * 1e9)
        self.speed_policy = speed_policy
        self.speed_tolerance = speed_tolerance
        self.max_speed = geom.actuators.max_speed_m_s
        self.last_stamp: dict[str, int] = {}
        self.last_q: np.ndarray | None = None
        self.last_q_stamp_ns = 0
        self.last_pose = np.asarray(CENTRE_POSE, dtype=float)

    def rebase(self, q_m, stamp_ns: int = 0) -> None:
        """Measure the next command's speed from ``q_m`` (after a stop, or at start)."""
        self.last_q = np.asarray(q_m, dtype=float).copy()
        self.last_q_stamp_ns = stamp_ns

    def check(self, seq: int, stamp_ns: int, sender: str, q_target_m, now_ns: int) -> Verdict:
        """The verdict on one command (see module doc); an accepted one becomes the new reference."""
        what = f"command seq {seq} from {sender or '?'!r}"
        if self.max_age_ns > 0:
            age = now_ns - stamp_ns
            if age > self.max_age_ns:
                return Verdict(False, "stale", f"{what} is stale: stamped {age * 1e-9:.3f} s ago "
                                               f"(max_command_age_s {self.max_age_ns * 1e-9:g})")
            if -age > self.max_age_ns:
                return Verdict(False, "stale", f"{what} is stamped {-age * 1e-9:.3f} s in the future "
                                               f"(clock skew? max_command_age_s {self.max_age_ns * 1e-9:g})")
        last = self.last_stamp.get(sender)
        if last is not None and stamp_ns < last:
            return Verdict(False, "stale", f"{what} is stale: stamp_ns {stamp_ns} is older than the last "
                                           f"obeyed command's {last} (out of order)")
        q = np.asarray(q_target_m, dtype=float)
        if q.shape != (6,):
            return Verdict(False, "malformed", f"{what}: q_target_m has shape {q.shape}, not (6,)")
        bad = np.flatnonzero(~np.isfinite(q))
        if bad.size:
            i = int(bad[0])
            return Verdict(False, "not finite", f"{what}: q_target_m[{i}] ({SLIDES[i]}) = {float(q[i])!r} is not finite")
        try:
            kinematics.check_q(q, self.geom)
        except kinematics.WorkspaceError as exc:
            return Verdict(False, "limits", f"{what} refused: {exc}")
        try:
            pose = kinematics.forward(q, self.geom, guess=self.last_pose)
        except kinematics.WorkspaceError as exc:
            return Verdict(False, "workspace", f"{what} refused, outside the workspace: {exc}")
        clamped, message = False, ""
        if self.last_q is not None:
            dt = max((stamp_ns - self.last_q_stamp_ns) * 1e-9, self.sync_period_s) if self.last_q_stamp_ns \
                else self.sync_period_s
            step = np.abs(q - self.last_q)
            i = int(np.argmax(step))
            speed = step[i] / dt
            if speed > self.max_speed * (1.0 + self.speed_tolerance):
                message = (f"{what}: step of {step[i] * 1e3:.4f} mm on q_target_m[{i}] ({SLIDES[i]}) in "
                           f"{dt:.4f} s asks {speed:.4f} m/s, above max_speed_m_s {self.max_speed:g}")
                if self.speed_policy == "refuse":
                    return Verdict(False, "speed", message + ": refused")
                clamped, message = True, message + ": approached at the limit"
        self.last_stamp[sender] = stamp_ns
        self.last_q, self.last_q_stamp_ns = q.copy(), stamp_ns
        self.last_pose = pose
        return Verdict(True, "speed" if clamped else "", message, clamped, pose)


class SetpointGenerator:
    """One setpoint per period towards a target, limited in slide speed and acceleration.

    ``plan(target)`` proposes the next setpoint from the committed state (it may
    be called again when a new target arrives before the SYNC); ``commit()``
    makes the proposal the state once the SYNC that latches it has gone out.
    """

    def __init__(self, q0_m, period_s: float, max_speed_m_s: float, max_accel_m_s2: float):
        self.period = float(period_s)
        self.vmax = float(max_speed_m_s)
        self.amax = float(max_accel_m_s2)
        self.reset(q0_m)

    def reset(self, q_m) -> None:
        """Stand still at ``q_m`` (after a stop, or while the drives are not enabled)."""
        self.q = np.asarray(q_m, dtype=float).copy()
        self.v = np.zeros(6)
        self._pending = (self.q.copy(), self.v.copy())

    def plan(self, target_m) -> np.ndarray:
        """The setpoint for the next SYNC (m, (6,))."""
        T, a = self.period, self.amax
        e = np.asarray(target_m, dtype=float) - self.q
        dist = float(np.max(np.abs(e)))
        if dist < 1e-12:
            self._pending = (self.q.copy(), np.zeros(6))
            return self.q.copy()
        u = e / dist  # direction in q, largest component 1: speeds below are of the fastest slide
        speed_along = float(np.dot(self.v, u))  # current speed of the fastest slide towards the target
        # the speed that still stops on the target: v^2 = 2 a d, with one period of margin
        v_stop = max(0.0, -a * T / 2 + np.sqrt((a * T / 2) ** 2 + 2 * a * dist))
        v_des = min(self.vmax, v_stop, dist / T)
        v_new = np.clip(v_des, speed_along - a * T, speed_along + a * T)
        v_new = max(0.0, min(v_new, self.vmax))
        step = min(v_new * T, dist)
        q_next = self.q + u * step
        self._pending = (q_next, u * (step / T))
        return q_next.copy()

    def commit(self) -> None:
        self.q, self.v = (x.copy() for x in self._pending)


__all__ = ["CommandGuard", "SetpointGenerator", "Verdict", "SLIDES"]
