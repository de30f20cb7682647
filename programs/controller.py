"""The controller: state estimation plus the feedback law, every cycle.

``tse-fb control CONFIG [--mode open-loop|closed-loop] [--plan PLAN.toml] [--gains GAINS.toml]``

Inputs (zenoh): ``drives/state`` (encoders), ``mocap/markers`` (apex markers),
``target`` (a pose to go to when no plan runs). Outputs: ``drives/command``,
``estimate``, ``control/status``.

When it commands:

* closed loop: on every fused mocap frame (lowest latency from camera to
  command), and on drive-state ticks while mocap is silent (coasting on the
  encoders, the estimator's offset held);
* open loop (the paper's scheme): on drive-state ticks only. Each jog is one
  inverse-Jacobian step, eq 19: q_goal += J_I(p) dp, with J_I taken at the
  jog's midpoint p = p_des + dp/2 (``jog_jacobian = "midpoint"``: exact to
  second order, so that jogs out and back return where they started) or, as
  the paper wrote it, at the model's desired pose before the jog
  (``"start"``: each 6.35 mm jog then also moves the plate by the Jacobian's
  change, 0.17 mm down in z for an x jog at the centre pose, and 24 jogs drift
  3 mm even on an exact model); an absolute plan pose goes to the model's
  exact inverse of it instead. The slides are ramped to q_goal along a
  straight line in q, the slowest at the slide speed limit, and every move
  ends the same way (``approach_m``): the ramp stops ``approach_m`` short of
  q_goal on every slide (lower q), waits there until the encoders stand
  still, and then travels the last ``approach_m`` in +q at ``approach_speed_m_s``
  (slow, so that the servo stops without overshooting). Each ballscrew nut
  then sits at the same end of its backlash at every pose, whichever way
  the slide came from: without it a reversal moves the plate by the backlash
  (4 um of slide is 0.13 mm of z near full extension, where z is geared
  about 33:1) and the static poses of a calibration scatter by as much.
  The open loop does not use the mocap, so the estimator's fault
  (mocap and encoders disagree, as they do on a robot not yet calibrated)
  is reported in ``reason`` and does not stop it.

It stops commanding, and says why in ``control/status``, when the estimate is
unhealthy, the error is beyond ``max_error_m``, or the pose leaves the
workspace; the drive process's watchdog then stops the drives.

A plan runs on its own clock (``plan_time_s``), which runs only while the
controller commands: each step waits until its target is reached and settled
(:mod:`tse_fb.plan`), and fails the run (``plan_state = "failed"``) when not
settled within its timeout. An unhealthy estimate *pauses* the plan
(``plan_state = "paused"``, the reason in ``reason``): the clock stops, so no
step's time passes unseen, and when the estimate is healthy again the same step
goes on from the measured position. A pause longer than the plan's
``max_pause_s`` fails the run. A path step's reference follows the path
(:mod:`tse_fb.paths`), its increments fed forward through J_I (eq 19).

A sustained disagreement between mocap and the encoders (the filter's latched
fault, :attr:`estimators.pose_filter.PoseFilter.fault`) stops it for good:
``control/status`` carries the reason in ``fault`` until the operator's
release, the same ``estop`` message with ``release = true`` that clears the
drives. A message that cannot be handled is refused and counted, never raised.
"""
from __future__ import annotations

import argparse
import dataclasses
import secrets
import signal
import threading
import time
from pathlib import Path
from typing import Literal

import numpy as np

from estimators.pose_filter import EstimatorConfig, PoseFilter

from tse_fb import kinematics
from tse_fb.clock import NoClock, clock_for
from tse_fb.config import ConfigError, field, from_mapping, positive
from tse_fb.feedback import OPEN_LOOP_GAINS, FeedbackLaw, Gains, ramp_towards
from tse_fb.geometry import Geometry
from tse_fb.logs import logger
from tse_fb.messages import (ControlStatus, DriveCommand, DriveState, Estop, MarkerFrame, PoseEstimate, Target,
                             now_ns)
from tse_fb.plan import Plan, check_reachable
from tse_fb.runtime import freeze_startup_objects, realtime
from tse_fb.sysconfig import SystemConfig
from tse_fb.transport import Keys, Publisher, RefusalCounter, open_session, subscribe

Mode = Literal["open-loop", "closed-loop"]
APPROACH_STILL_M = 1e-6
"""Open loop: encoders within this of the approach's start count as standing there (m)."""
APPROACH_STILL_STATES = 3
"""... for this many drive states in a row before the approach's last travel starts."""
APPROACH_WAIT_S = 0.5
"""... or this long at most after the ramp reached it."""
MAX_LEARNT_GAIN = 0.5
"""The largest learnt gain error fed forward on a path (spectral norm of G's translation block)."""
say = logger("control")


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    """``[control]``: the controller's settings."""

    mode: Mode = field("closed-loop", doc="open-loop (the paper's scheme) or closed-loop (mocap feedback)")
    gains_file: str = field("", doc="gains TOML ([gains]); empty: the built-in defaults")
    plan_file: str = field("", doc="experiment plan TOML run at start; empty: follow target messages")
    mocap_rate_hz: float = field(100.0, doc="expected mocap frame rate; a slower update is a loop overrun", check=positive)
    command_period_s: float = field(0.01, doc="command period while mocap is silent (drive SYNC period)", check=positive)
    ready_frames: int = field(20, doc="closed loop: fused frames needed before the plan starts", check=lambda v: None if v >= 1 else "must be >= 1")
    ready_timeout_s: float = field(20.0, doc="give up if drives/mocap are not ready by then", check=positive)
    sender: str = field("controller", doc="name in the commands' sender field")
    realtime_priority: int = field(0, doc="SCHED_FIFO priority (1-99) of the controller's threads (needs root or CAP_SYS_NICE; else normal); 0: off",
                                   check=lambda v: None if 0 <= v <= 99 else "must be 0..99")
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig, doc="pose filter (estimators.pose_filter.EstimatorConfig); every key optional")
    jog_jacobian: Literal["midpoint", "start"] = field(
        "midpoint", doc="open loop: eq 19's J_I at the jog's midpoint (exact to second order) or at its start "
                        "(the paper's literal scheme, which drifts by the Jacobian's change)")
    approach_m: float = field(2e-5, doc="open loop: every move ends from a stop with this travel of every slide in "
                                        "+q, so that each nut's backlash is taken up the same way at every pose "
                                        "(more than the ballscrews' backlash); 0: off",
                              check=lambda v: None if 0 <= v <= 0.005 else "must be 0..0.005 m")
    approach_speed_m_s: float = field(2e-4, doc="open loop: slide speed of that last travel (slow: a servo that "
                                                "overshoots the goal would move the nut off its end again)",
                                      check=positive)


def estimator_config(est, gains: Gains):
    """The estimator's settings for these gains: with a ``model_gain`` (tse-fb tune's identified plant gain) its
    gain states start there (``initial_gain`` = model_gain - I) rather than at zero."""
    if not gains.model_gain:
        return est
    g = np.asarray(gains.model_gain, float).reshape(3, 3) - np.eye(3)
    return dataclasses.replace(est, initial_gain=tuple(float(v) for v in g.ravel()))


class Controller:
    """The control logic, free of transport: feed it messages, it returns what to publish."""

    def __init__(self, geom: Geometry, cfg: ControlConfig, gains: Gains, plan: Plan | None = None):
        kinematics.warmup(geom)  # JIT compile / cache load before the first frame, not inside the loop
        self.geom = geom
        self.cfg = cfg
        self.mode: Mode = cfg.mode
        self.gains = gains if self.mode == "closed-loop" else dataclasses.replace(
            OPEN_LOOP_GAINS, max_slide_speed_m_s=gains.max_slide_speed_m_s)
        self.plan = plan
        self.targets = plan.targets() if plan is not None else None
        self.filter = PoseFilter(geom, estimator_config(cfg.estimator, self.gains))
        self.law = FeedbackLaw(geom, self.gains)
        self.refusals = RefusalCounter(log=say)
        self.lock = threading.Lock()
        self.seq = 0
        self.q_meas: np.ndarray | None = None
        self.plan_start_ns: int | None = None
        self.plan_state = "waiting" if plan is not None else ""
        self.plan_clock_s = 0.0  # the plan's own clock: runs only while running (not paused)
        self.plan_last_ns: int | None = None  # when the plan clock last advanced
        self.plan_k = 0  # index into targets of the present step
        self.step_start_s = 0.0  # plan clock at the present step's start
        self.step_timeout_s = 0.0
        self.settled_since: float | None = None  # plan clock since when the target is within tolerance
        self.plan_failure = ""  # why the plan failed ("" unless plan_state == "failed")
        self.pause_since_ns: int | None = None
        self.pauses: list[dict] = []  # {step, plan_time_s, duration_s, reason}
        self.goal = None  # pose the reference heads for (target message or plan step)
        self.p_ref: np.ndarray | None = None
        self.step_index = -1
        self.last_command_ns = 0
        self.stop_reason = ""
        self.loop_overruns = 0
        self.fused = 0
        # open loop: the model's desired pose and the slide goal of the present jog
        self.p_des: np.ndarray | None = None
        self.q_goal: np.ndarray | None = None
        self.q_pre: np.ndarray | None = None  # the approach's start: q_goal less approach_m (None: approaching)
        self.pre_since_ns: int | None = None  # when the ramp reached q_pre
        self.pre_still = 0                    # drive states in a row standing at q_pre
        self.approaching = False              # on the approach's last travel (at approach_speed_m_s)
        self.last_error = np.zeros(6)
        self.command_sink = None  # if set, called with each command the moment it exists
        self.clock = NoClock()    # other hosts' stamps onto this clock (tse_fb.clock)
        self.drives_stopped = ""  # the drive process's present stop reason ("" while they run)
        self.claim_id = secrets.token_hex(8)  # this run's claim on the drives (64 random bits)
        self.drives_claimed = ""  # who else holds the drives, from drives/state ("" if free or ours)
        self.fault = ""  # latched: the filter's fault, until release()

    # --- inputs: never raise (one bad message must not stop the loop) ----------
    def _guarded(self, kind: str, handler, msg, *args):
        try:
            return handler(msg, *args)
        except Exception as exc:  # noqa: BLE001 - counted and logged, the loop goes on
            self.refusals.refuse(f"{kind} failed", f"{kind} seq {getattr(msg, 'seq', '?')}: "
                                                   f"{type(exc).__name__}: {exc}")
            return None

    def on_drive_state(self, msg: DriveState, now: int | None = None):
        """Encoders: feed the estimator; command while mocap is silent or in open loop."""
        return self._guarded("drive state", self._on_drive_state, msg, now)

    def on_markers(self, msg: MarkerFrame, now: int | None = None):
        """A mocap frame: fuse it at its capture time, then command (closed loop)."""
        return self._guarded("mocap frame", self._on_markers, msg, now)

    def on_target(self, msg: Target):
        return self._guarded("target", self._on_target, msg)

    def on_estop(self, msg: Estop):
        """The operator's ``estop`` with ``release = true`` clears a latched fault (a stop needs nothing here:
        this controller stops commanding once the drives report stopped)."""
        if msg.release:
            return self._guarded("estop release", lambda m: self.release(f"estop release from {m.sender!r}"), msg)
        return None

    def release(self, why: str = "operator release") -> str:
        """Clear the latched fault; the loop starts again from the measured position. Returns the fault cleared."""
        with self.lock:
            was = self.fault or self.filter.fault
            self.filter.release_fault()
            self.fault = ""
            self.law.q_cmd = None  # start again from where the slides stand, not from before the fault
            if was:
                say(f"fault released ({why}): {was}")
            return was

    def _on_drive_state(self, msg: DriveState, now: int | None = None):
        now = now_ns() if now is None else now
        self.drives_stopped = msg.stop_reason or ("" if msg.enabled else "drives not enabled")
        self.drives_claimed = (f"{msg.claimed_by!r} (claim {msg.claim_id})"
                               if msg.claim_id and msg.claim_id != self.claim_id else "")
        stamp_ns = self.clock.to_local("drives", msg.stamp_ns)  # the drive host's clock onto ours
        if not self.filter.on_drive_state(msg.q_m, stamp_ns, msg.q_demand_m, now_ns=now):
            self.refusals.refuse("drive state refused", self.filter.last_refusal)
            return None
        self.q_meas = np.asarray(msg.q_m, float)
        if self.mode == "open-loop" or now - self.last_command_ns > 1.5 * self.cfg.command_period_s * 1e9:
            return self._cycle(now, source_stamp_ns=stamp_ns, source_received_ns=0)
        return None

    def _on_markers(self, msg: MarkerFrame, now: int | None = None):
        now = now_ns() if now is None else now
        if self.q_meas is None:
            self.refusals.refuse("mocap before encoders", f"mocap frame {msg.frame_number} before any drive state")
            return None
        stamp_ns = self.clock.to_local("mocap", msg.stamp_ns)  # the mocap host's clock onto ours
        self.filter.on_markers(np.asarray(msg.markers_base_m, float), np.asarray(msg.valid, bool), stamp_ns,
                               now_ns=now)
        if self.mode != "closed-loop":
            return None
        return self._cycle(now, source_stamp_ns=stamp_ns, source_received_ns=self.clock.to_local("mocap", msg.received_ns))

    def _on_target(self, msg: Target):
        if self.plan is not None:
            self.refusals.refuse("target during plan", f"target seq {msg.seq} ignored: a plan is running")
            return
        pose = np.asarray(msg.pose, float)
        try:
            kinematics.inverse(pose, self.geom)
        except kinematics.WorkspaceError as exc:
            self.refusals.refuse("unreachable target", f"target {np.round(pose, 6).tolist()} refused: {exc}")
            return
        with self.lock:
            self.goal = pose
            self.step_index += 1
            if self.mode == "open-loop" and self.p_des is not None and self.q_goal is not None:
                self._open_loop_jog(pose)

    def release_command(self) -> DriveCommand | None:
        """The command that gives the drives up (at shutdown); None if this run never commanded."""
        if self.q_meas is None or self.seq == 0:
            return None
        with self.lock:
            self.seq += 1
            return DriveCommand(seq=self.seq, stamp_ns=now_ns(), q_target_m=tuple(self.q_meas.tolist()),
                                sender=self.cfg.sender, claim_id=self.claim_id, release=True)

    # --- the cycle ------------------------------------------------------------
    def _estimate(self, now: int):
        pose, cov, status = self.filter.estimate(now)
        return np.asarray(pose, float), cov, status

    def _ready(self) -> bool:
        if self.q_meas is None:
            return False
        if self.mode == "closed-loop":
            return self.filter.frames_fused >= self.cfg.ready_frames
        return True

    def _plan_goal(self, now: int, pose: np.ndarray, cov: np.ndarray | None = None):
        """Advance the plan on its clock; returns the goal pose for this moment.

        A step ends once its target is reached and settled (and not before its least hold), then its
        dwell; it fails the plan when its timeout passes first."""
        from tse_fb.plan import step_timeout_s
        if self.plan_start_ns is None:
            self.plan_start_ns = now
            self.plan_state = "running"
        if self.plan_last_ns is not None:
            self.plan_clock_s += max(now - self.plan_last_ns, 0) * 1e-9
        self.plan_last_ns = now
        t = self.plan_clock_s
        plan = self.plan
        while True:
            tgt = self.targets[self.plan_k]
            if tgt["index"] != self.step_index:
                self.step_index = tgt["index"]
                self.step_start_s = t
                self.settled_since = None
                self.step_timeout_s = step_timeout_s(tgt, pose, self.gains.ref_speed_m_s,
                                                     self.gains.ref_rot_speed_rad_s)
                if self.mode == "open-loop":
                    self._open_loop_jog(tgt["pose"], tgt["absolute"])
            if self.plan_state == "done":
                return tgt["pose"]
            elapsed = t - self.step_start_s
            path = tgt["path"]
            if self.mode == "open-loop":
                # the paper's scheme knows no pose error: reached when the slides' ramp is done
                at = (self.law.q_cmd is not None and self.q_goal is not None
                      and float(np.max(np.abs(self.q_goal - self.law.q_cmd))) < 1e-9)
            else:
                at = plan.within_tolerance(np.asarray(tgt["pose"]) - pose, cov)
            at = at and (path is None or elapsed >= path.duration_s)
            if not at:
                self.settled_since = None
            elif self.settled_since is None:
                self.settled_since = t
            settled_at = None if self.settled_since is None else self.settled_since + plan.settle_s
            if settled_at is not None and t >= settled_at + tgt["dwell_s"] and elapsed >= tgt["hold_s"]:
                if self.plan_k + 1 < len(self.targets):
                    self.plan_k += 1
                    continue
                self.plan_state = "done"
                return tgt["pose"]
            if elapsed > self.step_timeout_s:
                e = np.asarray(tgt["pose"]) - pose
                self._fail(f"step {tgt['index']} not settled within its timeout {self.step_timeout_s:.1f} s "
                           f"(error {np.linalg.norm(e[:3]) * 1e3:.3f} mm, {np.linalg.norm(e[3:]) * 1e3:.3f} mrad; "
                           f"tolerance {plan.settle_tol_mm} mm, {plan.settle_tol_mrad} mrad)")
            return tgt["pose"]

    def _path_reference(self):
        """The reference pose on the present step's path at this plan time, or None off a path."""
        if self.plan is None or self.plan_state != "running":
            return None
        tgt = self.targets[self.plan_k]
        if tgt["path"] is None:
            return None
        return tgt["path"].pose_at(self.plan_clock_s - self.step_start_s)

    def _fail(self, why: str) -> None:
        if self.plan_state != "failed":
            self.plan_state = "failed"
            self.plan_failure = why
            say(f"plan failed: {why}")

    def _pause(self, now: int, why: str) -> str:
        """The estimate cannot be trusted: hold the plan's clock; fail after ``max_pause_s``. Returns the reason."""
        if self.plan is None or self.plan_state not in ("running", "paused"):
            return why
        if self.plan_state == "running":
            self.plan_state = "paused"
            self.pause_since_ns = now
            self.plan_last_ns = None
            self.pauses.append({"step": self.step_index, "plan_time_s": self.plan_clock_s, "duration_s": 0.0,
                                "reason": why})
            say(f"plan paused at step {self.step_index}: {why}")
        paused = (now - self.pause_since_ns) * 1e-9
        self.pauses[-1]["duration_s"] = paused
        if paused > self.plan.max_pause_s:
            self._fail(f"paused at step {self.step_index} for {paused:.1f} s > max_pause_s "
                       f"{self.plan.max_pause_s:g} s: {self.pauses[-1]['reason']}")
            return f"plan failed: {self.plan_failure}"
        return f"plan paused ({paused:.1f} s): {why}"

    def _resume(self, now: int) -> None:
        """The estimate is healthy again: the same step goes on from where the slides stand."""
        say(f"plan resumed at step {self.step_index} after {(now - self.pause_since_ns) * 1e-9:.2f} s")
        self.plan_state = "running"
        self.pause_since_ns = None
        self.law.q_cmd = None  # start again from the measured slides and the estimate

    def _open_loop_jog(self, pose_goal: np.ndarray, absolute: bool = False) -> None:
        """The paper's jog: one inverse-Jacobian step from the model's desired pose (eq 19); an absolute
        plan target goes to the model's exact inverse of its pose instead."""
        if absolute or self.step_index == 0 or self.p_des is None:
            # start: the known state of the paper's experiment, q = f(p) of the model
            self.q_goal = kinematics.inverse(pose_goal, self.geom)
        else:
            dp = pose_goal - self.p_des
            at = self.p_des + 0.5 * dp if self.cfg.jog_jacobian == "midpoint" else self.p_des
            self.q_goal = self.q_goal + kinematics.inverse_jacobian(at, self.geom) @ dp
        self.p_des = np.array(pose_goal, float)
        self._start_approach()

    def _start_approach(self) -> None:
        """The move to q_goal ends from a stop approach_m below it on every slide (within the slide limits)."""
        a = self.cfg.approach_m
        if a <= 0 or self.q_goal is None:
            self.q_pre = None
            return
        self.q_pre = np.minimum(self.q_goal, np.maximum(self.q_goal - a, self.geom.slide_min))
        self.pre_since_ns, self.pre_still, self.approaching = None, 0, False

    def _ramp_target(self, now: int) -> np.ndarray:
        """Open loop: where the slides ramp to now (q_pre until the drives stand there, then q_goal)."""
        if self.q_pre is None:
            return self.q_goal
        if float(np.max(np.abs(self.q_pre - self.law.q_cmd))) >= 1e-9:
            return self.q_pre
        if self.pre_since_ns is None:
            self.pre_since_ns = now
        # still at q_pre: encoders within APPROACH_STILL_M for APPROACH_STILL_STATES states (a servo's
        # overshoot and return is over), or APPROACH_WAIT_S at most (a drive that settles a little off)
        still = self.q_meas is not None and float(np.max(np.abs(self.q_meas - self.q_pre))) <= APPROACH_STILL_M
        self.pre_still = self.pre_still + 1 if still else 0
        if self.pre_still >= APPROACH_STILL_STATES or (now - self.pre_since_ns) * 1e-9 >= APPROACH_WAIT_S:
            self.q_pre, self.approaching = None, True
            return self.q_goal
        return self.q_pre

    def _cycle(self, now: int, source_stamp_ns: int, source_received_ns: int):
        """One control update; returns (command or None, estimate msg, status msg)."""
        t0 = time.perf_counter()
        with self.lock:
            pose, cov, status = self._estimate(now)
            commanding = False
            command = None
            reason = ""
            if self.plan is not None and self.plan_state == "waiting" and self._ready():
                self.plan_state = "running"
            open_fault = self.mode == "open-loop" and bool(self.filter.fault)
            if self.filter.fault and not self.fault and not open_fault:
                self.fault = self.filter.fault
                say(f"fault latched, commanding stopped until an estop release: {self.fault}")
            if self.fault:
                reason = f"fault latched ({self.fault}): not commanding until an operator release (estop release)"
            elif self.plan_state == "failed":
                reason = f"plan failed: {self.plan_failure}"
            elif self.q_meas is None:
                reason = "waiting for drive state"
            elif self.plan is not None and self.plan_state == "waiting":
                reason = "waiting for estimate" if self.mode == "closed-loop" else "waiting for drives"
            elif self.drives_claimed:
                # another controller holds the drives: commanding would only be refused, and must not
                # look like control in this status; the law starts again from the drives once free
                reason = f"drives claimed by {self.drives_claimed}: not commanding"
                self.law.q_cmd = None
            elif status == "unhealthy" and self.mode == "closed-loop":
                reason = self._pause(now, f"estimate unhealthy ({self.filter.status_reason})")
            elif not np.isfinite(pose).all():
                reason = self._pause(now, f"estimate not finite ({self.filter.status_reason})")
            else:
                if self.plan_state == "paused":
                    self._resume(now)
                if self.plan is not None:
                    self.goal = self._plan_goal(now, pose, cov)
                if self.goal is None:
                    self.goal = pose.copy()
                if self.plan_state == "failed":
                    reason = f"plan failed: {self.plan_failure}"
                else:
                    reason, command = self._command(now, pose, status)
                    if open_fault and not reason:
                        reason = (f"open loop, mocap not used: the estimator's fault does not stop it "
                                  f"({self.filter.fault})")
                commanding = command is not None
            if command is not None:
                self.seq += 1
                command = DriveCommand(seq=self.seq, stamp_ns=now, q_target_m=tuple(command.tolist()),
                                       sender=self.cfg.sender, source_stamp_ns=source_stamp_ns,
                                       source_received_ns=source_received_ns, claim_id=self.claim_id)
                self.last_command_ns = now
                if self.command_sink is not None:
                    command = self.command_sink(command)  # out first: estimate and status can wait
            self.stop_reason = reason
            est = self.filter.to_message(self.seq, now)
            target = self.goal if self.goal is not None else pose
            elapsed = time.perf_counter() - t0
            if elapsed > 1.0 / self.cfg.mocap_rate_hz:
                self.loop_overruns += 1
            stat = ControlStatus(
                seq=self.seq, stamp_ns=now, mode=self.mode, target_pose=tuple(np.asarray(target).tolist()),
                error_pose=tuple(self.last_error.tolist()), kp=self.gains.kp, ki=self.gains.ki,
                step_index=self.step_index, commanding=commanding, reason=reason,
                loop_overruns=self.loop_overruns, plan_state=self.plan_state,
                plan_time_s=self.plan_clock_s,
                step_settled_s=-1.0 if self.settled_since is None else self.plan_clock_s - self.settled_since,
                fault=self.fault)
        return command, est, stat

    def _plant_gain(self) -> np.ndarray | None:
        """On a path, the plate's translation per model translation the filter has learnt, ``I + G_xyz,xyz``
        (6x6, identity in the rotation), while that block's spectral norm is below MAX_LEARNT_GAIN; None
        for a filter without gain states. Its rotation block is left out: the loop's own small corrections
        during a translation path drive it past 0.5 rad/rad, values no plate has. Point moves do not use
        it: fed forward (both blocks) over the workspace plan's large moves and tilts, the learnt gain
        spoilt the filter's consistency (rotation NEES 11 instead of 3) and a tilt at 0.4 m never settled;
        a point move settles on the feedback, the feed-forward only shapes its transient."""
        if not self.filter.config.initial_sigma_gain:
            return None
        A = self.filter.gain[:3, :3]
        out = np.eye(6)
        if np.all(np.isfinite(A)) and np.linalg.norm(A, 2) < MAX_LEARNT_GAIN:
            out[:3, :3] += A
        return out

    def _command(self, now: int, pose: np.ndarray, status: str = "ok"):
        """The slide targets for this cycle, or (reason, None) to stop commanding."""
        if self.law.q_cmd is None:
            self.law.reset(self.q_meas, pose if self.mode == "closed-loop" else self.goal)
            self.p_ref = pose.copy()
            self.last_cycle_ns = now
        dt = min(max((now - self.last_cycle_ns) * 1e-9, 0.0), 0.05)
        self.last_cycle_ns = now
        if self.mode == "open-loop":
            if self.q_goal is None:
                self._open_loop_jog(self.goal)
            # all slides along one straight line in q, the slowest at the speed limit: slides clipped one by
            # one would leave that line and can pass through slide vectors no pose fits
            dq = self._ramp_target(now) - self.law.q_cmd
            big = float(np.max(np.abs(dq)))
            step = (self.cfg.approach_speed_m_s if self.approaching else self.gains.max_slide_speed_m_s) * dt
            self.law.q_cmd = self.law.q_cmd + (dq * (step / big) if big > step else dq)
            self.last_error = np.asarray(self.goal) - pose
            return "", self.law.q_cmd.copy()
        if self.drives_stopped:
            # Stopped drives do not follow: integrating the error into them would wind up and
            # jump when they resume. Hold where they stand and start again from there, re-basing
            # the reference only on an estimate fused from mocap just now ("ok"), never on one coasting
            # past refused frames.
            if status == "ok":
                self.law.reset(self.q_meas, pose)
                self.p_ref = pose.copy()
            return f"drives stopped ({self.drives_stopped}): holding at the measured position", self.q_meas.copy()
        on_path = self._path_reference()
        # on a path the reference is the path's pose now: its increment is the path's velocity times dt,
        # fed forward through J_I (eq 19); between point targets, a straight ramp at the reference speeds
        self.p_ref = on_path if on_path is not None else ramp_towards(self.p_ref, self.goal, dt, self.gains)
        try:
            gain = self._plant_gain() if self.gains.ff_gain_states and on_path is not None else None
            q_cmd, e = self.law.step(self.p_ref, pose, dt, gain)
        except kinematics.WorkspaceError as exc:
            return f"estimate outside the workspace: {exc}", None
        self.last_error = np.asarray(self.goal) - pose
        if np.linalg.norm(e[:3]) > self.gains.max_error_m:
            return (f"position error {np.linalg.norm(e[:3]) * 1e3:.2f} mm exceeds max_error_m "
                    f"{self.gains.max_error_m * 1e3:.2f} mm"), None
        if np.linalg.norm(e[3:]) > self.gains.max_error_rad:
            return (f"rotation error {np.degrees(np.linalg.norm(e[3:])):.3f} deg exceeds max_error_rad "
                    f"{np.degrees(self.gains.max_error_rad):.3f} deg"), None
        return "", q_cmd


def load(config: SystemConfig, mode: str | None, plan_path: str | None, gains_path: str | None):
    """The controller's geometry, config, gains and plan from files (CLI options win over [control])."""
    geom = config.robot()
    cfg = config.section("control", ControlConfig, required=False)
    if mode is not None:
        cfg = dataclasses.replace(cfg, mode=mode)
    gains_path = gains_path or (str(config.resolve(cfg.gains_file)) if cfg.gains_file else None)
    gains = Gains.from_toml(gains_path) if gains_path else Gains()
    plan_path = plan_path or (str(config.resolve(cfg.plan_file)) if cfg.plan_file else None)
    plan = Plan.from_toml(plan_path) if plan_path else None
    if plan is not None:
        check_reachable(plan, geom, gains)
    return geom, cfg, gains, plan


def run(config: SystemConfig, controller: Controller, stop: threading.Event) -> Controller:
    """Run the controller on zenoh until ``stop`` is set (or the plan is done and ``stop_when_done``)."""
    zcfg = config.zenoh("control")
    keys = Keys(zcfg.prefix)
    with open_session(zcfg) as session:
        pub_cmd = Publisher(session, keys, DriveCommand)
        pub_est = Publisher(session, keys, PoseEstimate)
        pub_stat = Publisher(session, keys, ControlStatus)

        controller.command_sink = pub_cmd.put
        controller.clock = clock_for(session, zcfg, "control", log=say)

        def publish(result):
            if result is None:
                return
            _, est, stat = result
            if est is not None:
                pub_est.put(est)
            pub_stat.put(stat)

        subs = [
            subscribe(session, keys, DriveState, lambda m: publish(controller.on_drive_state(m)), controller.refusals),
            subscribe(session, keys, MarkerFrame, lambda m: publish(controller.on_markers(m)), controller.refusals),
            subscribe(session, keys, Target, controller.on_target, controller.refusals),
            subscribe(session, keys, Estop, controller.on_estop, controller.refusals),
        ]
        t_start = time.monotonic()
        warned = False
        try:
            while not stop.wait(0.05):
                if (not warned and controller.plan_state == "waiting"
                        and time.monotonic() - t_start > controller.cfg.ready_timeout_s):
                    warned = True
                    say(f"not ready after {controller.cfg.ready_timeout_s:.0f} s: {controller.stop_reason}")
        finally:
            # in order: no more commands, no more callbacks, publishers closed (a callback still
            # running puts into nothing), and only then the session
            controller.command_sink = None
            for s in subs:
                s.undeclare()
            controller.clock.close()
            release = controller.release_command()
            if release is not None:
                pub_cmd.put(release)  # hand the drives over now, not after the lease
            for p in (pub_cmd, pub_est, pub_stat):
                p.close()
    return controller


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="system config TOML (uses [control], [zenoh] and the robot)")
    p.add_argument("--mode", choices=["open-loop", "closed-loop"], help="override [control].mode")
    p.add_argument("--plan", help="experiment plan TOML to run")
    p.add_argument("--gains", help="gains TOML ([gains])")


def main(args: argparse.Namespace) -> int:
    config = SystemConfig(args.config)
    geom, cfg, gains, plan = load(config, args.mode, args.plan, args.gains)
    controller = Controller(geom, cfg, gains, plan)
    realtime(cfg.realtime_priority, log=say)
    freeze_startup_objects()
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    run(config, controller, stop)
    say(f"stopped; {controller.seq} commands, refusals {controller.refusals.counts}")
    return 0


__all__ = ["ControlConfig", "Controller", "load", "run", "ConfigError", "from_mapping", "Path"]
