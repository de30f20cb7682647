"""The drive process's last line of safety: what a slide command may ask, and how fast.

:class:`CommandGuard` decides whether a ``drives/command`` is obeyed by running
its table of checks in order (:func:`standard_checks`, built from a
:class:`GuardConfig`): a command that is stale (older than
``max_command_age_s``, or stamped ahead of the receiver's clock by more than
``max_clock_skew_s``), from another controller than the one that claims the
drives (:class:`Claimed`: one claim, renewed by its commands, lapses after
``lease_s``), not after the claimant's last obeyed ``seq``, malformed, not finite, outside the
slide travel or the alpha hard stops (:func:`tse_fb.kinematics.check_q`), or
outside the workspace (no plate pose fits the slides,
:func:`tse_fb.kinematics.forward`) is refused. A command whose step from the
previous one asks for more than the slide speed limit is clamped (its target is
approached at the limit) or, with ``speed_policy = "refuse"``, refused. Every
verdict names the field and the value.

Each check is one small object with one signature, ``check(cmd, ref) ->
Finding | None`` (None: passes), as ros2_control's joint limiters: a new limit
is one check and one row, e.g. ``GuardConfig(0.01, extra_checks=(MaxStep(1e-3),))``
with::

    @dataclasses.dataclass(frozen=True)
    class MaxStep:
        max_step_m: float
        kind = "step"
        def __call__(self, cmd, ref):
            if ref.last_q is not None and np.max(np.abs(cmd.q - ref.last_q)) > self.max_step_m:
                return Finding(self.kind, f"{cmd.what}: step above max_step_m {self.max_step_m:g}")

:class:`SetpointGenerator` turns the obeyed target into one setpoint per SYNC
period for cyclic synchronous position: straight in q (all six slides arrive
together), no slide faster than the speed limit, no faster change of speed
than the acceleration limit, and stopping on the target.
"""
from __future__ import annotations

import dataclasses
from typing import Literal, Protocol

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


@dataclasses.dataclass
class Candidate:
    """One command under check."""

    seq: int
    stamp_ns: int
    sender: str
    q: np.ndarray          # q_target_m as given (m); its shape is checked by :class:`Shaped`
    now_ns: int            # host time it arrived (ns)
    pose: np.ndarray | None = None  # the model pose of the target, once :class:`Workspace` found it
    claim: str = ""        # the sender's claim id (DriveCommand.claim_id)

    @property
    def what(self) -> str:
        """How messages name the command."""
        return f"command seq {self.seq} from {self.sender or '?'!r}"


@dataclasses.dataclass(frozen=True)
class Claim:
    """The controller the drives obey: its id, its name, and its last obeyed command."""

    claim_id: str
    sender: str
    last_seq: int
    last_ns: int    # host time its last command was obeyed (ns): the lease runs from here

    def __str__(self) -> str:
        return f"{self.sender or '?'!r} (claim {self.claim_id})"


@dataclasses.dataclass
class Reference:
    """The last obeyed command, which the checks measure a new one against."""

    claim: Claim | None = None  # who holds the drives (None: nobody yet, or released)
    last_q: np.ndarray | None = None
    last_q_stamp_ns: int = 0
    last_pose: np.ndarray = dataclasses.field(default_factory=lambda: np.asarray(CENTRE_POSE, dtype=float))


@dataclasses.dataclass(frozen=True)
class Finding:
    """A check's objection: a refusal, or (``refuse=False``) a note the command is obeyed with."""

    kind: str
    message: str
    refuse: bool = True


class Check(Protocol):
    """One limit: None if ``cmd`` passes, else what is wrong with it."""

    kind: str

    def __call__(self, cmd: Candidate, ref: Reference) -> Finding | None: ...


# --- the checks, one per limit ---------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Fresh:
    """Stamped no longer ago than ``max_age_s`` (0: off), and no further ahead of the receiver's
    clock than ``max_skew_s`` (a stamp from the future would outlive every genuine command)."""

    max_age_s: float
    max_skew_s: float = 0.02
    kind = "stale"

    def __call__(self, cmd, ref):
        max_age_ns, max_skew_ns = int(self.max_age_s * 1e9), int(self.max_skew_s * 1e9)
        age = cmd.now_ns - cmd.stamp_ns
        if max_age_ns > 0 and age > max_age_ns:
            return Finding(self.kind, f"{cmd.what} is stale: stamped {age * 1e-9:.3f} s ago "
                                      f"(max_command_age_s {max_age_ns * 1e-9:g})")
        if -age > max_skew_ns:
            return Finding(self.kind, f"{cmd.what} is stamped {-age * 1e-9:.3f} s in the future "
                                      f"(stamp_ns {cmd.stamp_ns}; max_clock_skew_s {self.max_skew_s:g})")
        return None


@dataclasses.dataclass(frozen=True)
class Claimed:
    """From the controller that holds the drives, or the drives are free: no claim yet, released,
    or the holder's lease (``lease_s`` since its last obeyed command) lapsed. A command without a
    claim id is refused: two unnamed controllers would both be obeyed."""

    lease_s: float
    kind = "claimed"

    def __call__(self, cmd, ref):
        if not cmd.claim:
            return Finding(self.kind, f"{cmd.what} refused: it carries no claim_id")
        held = ref.claim
        if held is None or held.claim_id == cmd.claim:
            return None
        since = (cmd.now_ns - held.last_ns) * 1e-9
        if since > self.lease_s:
            return None
        return Finding(self.kind, f"{cmd.what} (claim {cmd.claim}) refused: the drives are claimed by {held}, "
                                  f"lease renewed {since:.3f} s ago (lease_s {self.lease_s:g})")


@dataclasses.dataclass(frozen=True)
class InOrder:
    """After the last command obeyed from the same claimant, by the claimant's own ``seq``."""

    kind = "stale"

    def __call__(self, cmd, ref):
        held = ref.claim
        if held is not None and held.claim_id == cmd.claim and cmd.seq <= held.last_seq:
            return Finding(self.kind, f"{cmd.what} is out of order: seq {cmd.seq} is not after the last "
                                      f"obeyed seq {held.last_seq} of claim {held.claim_id}")
        return None


@dataclasses.dataclass(frozen=True)
class Shaped:
    """Six slide targets."""

    kind = "malformed"

    def __call__(self, cmd, ref):
        if cmd.q.shape != (6,):
            return Finding(self.kind, f"{cmd.what}: q_target_m has shape {cmd.q.shape}, not (6,)")
        return None


@dataclasses.dataclass(frozen=True)
class Finite:
    """No NaN or infinity."""

    kind = "not finite"

    def __call__(self, cmd, ref):
        bad = np.flatnonzero(~np.isfinite(cmd.q))
        if bad.size:
            i = int(bad[0])
            return Finding(self.kind, f"{cmd.what}: q_target_m[{i}] ({SLIDES[i]}) = {float(cmd.q[i])!r} "
                                      f"is not finite")
        return None


@dataclasses.dataclass(frozen=True)
class SlideLimits:
    """Inside the slide travel and the alpha hard stops (:func:`tse_fb.kinematics.check_q`)."""

    geom: Geometry
    kind = "limits"

    def __call__(self, cmd, ref):
        try:
            kinematics.check_q(cmd.q, self.geom)
        except kinematics.WorkspaceError as exc:
            return Finding(self.kind, f"{cmd.what} refused: {exc}")
        return None


@dataclasses.dataclass(frozen=True)
class Workspace:
    """A plate pose fits the slides (:func:`tse_fb.kinematics.forward`); sets ``cmd.pose``."""

    geom: Geometry
    kind = "workspace"

    def __call__(self, cmd, ref):
        try:
            cmd.pose = kinematics.forward(cmd.q, self.geom, guess=ref.last_pose)
        except kinematics.WorkspaceError as exc:
            return Finding(self.kind, f"{cmd.what} refused, outside the workspace: {exc}")
        return None


@dataclasses.dataclass(frozen=True)
class SlideSpeed:
    """The step from the last obeyed command, over its time (at least one period), within the speed limit."""

    max_speed_m_s: float
    sync_period_s: float   # the shortest time a command step is spread over
    tolerance: float       # fraction above the limit still taken as within it (timing noise of the sender)
    policy: Literal["clamp", "refuse"]
    kind = "speed"

    def __call__(self, cmd, ref):
        if ref.last_q is None:
            return None
        dt = max((cmd.stamp_ns - ref.last_q_stamp_ns) * 1e-9, self.sync_period_s) if ref.last_q_stamp_ns \
            else self.sync_period_s
        step = np.abs(cmd.q - ref.last_q)
        i = int(np.argmax(step))
        speed = step[i] / dt
        if speed <= self.max_speed_m_s * (1.0 + self.tolerance):
            return None
        message = (f"{cmd.what}: step of {step[i] * 1e3:.4f} mm on q_target_m[{i}] ({SLIDES[i]}) in "
                   f"{dt:.4f} s asks {speed:.4f} m/s, above max_speed_m_s {self.max_speed_m_s:g}")
        if self.policy == "refuse":
            return Finding(self.kind, message + ": refused")
        return Finding(self.kind, message + ": approached at the limit", refuse=False)


@dataclasses.dataclass(frozen=True)
class GuardConfig:
    """The guard's limits (from ``[drives]``: :meth:`from_drives`)."""

    sync_period_s: float                     # the shortest time a command step is spread over (s)
    max_command_age_s: float = 0.1           # oldest (and furthest in the future) a stamp may be (s); 0: off
    speed_policy: Literal["clamp", "refuse"] = "clamp"
    speed_tolerance: float = 0.1             # fraction above max_speed_m_s still taken as within it
    extra_checks: tuple[Check, ...] = ()     # limits beyond the standard ones, checked after them
    lease_s: float = 0.5                     # a claim lapses this long after its last obeyed command (s)
    max_clock_skew_s: float = 0.02           # furthest ahead of the receiver's clock a stamp may be (s)

    @classmethod
    def from_drives(cls, drives) -> GuardConfig:
        """From a ``DrivesConfig`` (``[drives]``): its keys of the same names."""
        return cls(drives.sync_period_s, drives.max_command_age_s, drives.speed_policy, drives.speed_tolerance,
                   lease_s=drives.lease_s, max_clock_skew_s=drives.max_clock_skew_s)


def standard_checks(geom: Geometry, config: GuardConfig) -> tuple[Check, ...]:
    """The table of limits, one row each, in the order they are checked (then ``extra_checks``)."""
    return (
        Fresh(config.max_command_age_s, config.max_clock_skew_s),
        Claimed(config.lease_s),
        InOrder(),
        Shaped(),
        Finite(),
        SlideLimits(geom),
        Workspace(geom),
        SlideSpeed(geom.actuators.max_speed_m_s, config.sync_period_s, config.speed_tolerance, config.speed_policy),
    ) + tuple(config.extra_checks)


class CommandGuard:
    """Checks slide targets against the table of limits (see module doc).

    Parameters
    ----------
    geom : Geometry
        Model geometry: slide travel, alpha hard stops, and ``actuators.max_speed_m_s``.
    config : GuardConfig
    """

    def __init__(self, geom: Geometry, config: GuardConfig):
        self.geom = geom
        self.config = config
        self.checks = standard_checks(geom, config)
        self.ref = Reference()

    def rebase(self, q_m, stamp_ns: int = 0) -> None:
        """Measure the next command's speed from ``q_m`` (after a stop, or at start)."""
        self.ref.last_q = np.asarray(q_m, dtype=float).copy()
        self.ref.last_q_stamp_ns = stamp_ns

    def check(self, seq: int, stamp_ns: int, sender: str, q_target_m, now_ns: int, claim: str = "") -> Verdict:
        """The verdict on one command (see module doc); an accepted one becomes the new reference
        and renews (or takes) the claim."""
        cmd = Candidate(seq, stamp_ns, sender, np.asarray(q_target_m, dtype=float), now_ns, claim=claim)
        note: Finding | None = None
        for check in self.checks:
            finding = check(cmd, self.ref)
            if finding is None:
                continue
            if finding.refuse:
                return Verdict(False, finding.kind, finding.message)
            note = note or finding
        ref = self.ref
        ref.claim = Claim(claim, sender, seq, now_ns)
        ref.last_q, ref.last_q_stamp_ns = cmd.q.copy(), stamp_ns
        if cmd.pose is not None:
            ref.last_pose = cmd.pose
        if note is not None:
            return Verdict(True, note.kind, note.message, True, cmd.pose)
        return Verdict(True, pose=cmd.pose)

    def release(self, seq: int, stamp_ns: int, sender: str, now_ns: int, claim: str) -> Verdict:
        """Give the drives up: the holder's own fresh, in-order release frees the claim."""
        cmd = Candidate(seq, stamp_ns, sender, np.zeros(6), now_ns, claim=claim)
        for check in (c for c in self.checks if isinstance(c, (Fresh, Claimed, InOrder))):  # the holder's, new
            finding = check(cmd, self.ref)
            if finding is not None:
                return Verdict(False, finding.kind, "release: " + finding.message)
        if self.ref.claim is None or self.ref.claim.claim_id != claim:
            return Verdict(False, "claimed", f"release: {cmd.what} (claim {claim}) holds no claim")
        self.ref.claim = None
        return Verdict(True)

    def holder(self, now_ns: int) -> Claim | None:
        """The claim whose lease is live at ``now_ns`` (None: the drives are free)."""
        held = self.ref.claim
        if held is None or (now_ns - held.last_ns) * 1e-9 > self.config.lease_s:
            return None
        return held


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


__all__ = ["CommandGuard", "GuardConfig", "standard_checks", "Check", "Candidate", "Reference", "Finding",
           "Fresh", "Claimed", "Claim", "InOrder", "Shaped", "Finite", "SlideLimits", "Workspace", "SlideSpeed",
           "SetpointGenerator", "Verdict", "SLIDES"]
