"""The drive-stop transition table (bridges.stop_logic) and the guard's table of checks (bridges.safety)."""
import dataclasses
from collections import deque

import numpy as np
import pytest

from bridges.drive_process import DrivesConfig
from bridges.safety import (SLIDES, Candidate, Claim, Claimed, CommandGuard, Finding, Finite, Fresh, GuardConfig, InOrder,
                            Reference, Shaped, SlideLimits, SlideSpeed, Workspace, standard_checks)
from bridges.stop_logic import (RELEASED, STOPPED_STATES, TRANSITIONS, Action, Event, State, StopLogic, acts_on,
                                lookup)
from tse_fb import kinematics
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.messages import Estop, now_ns
from test_drives import hold, process  # noqa: F401  (the drive process in a thread, and its peer)

GEOM = Geometry.reference()
Q0 = kinematics.inverse(np.asarray(CENTRE_POSE), GEOM)
PERIOD = 0.01
UNASSEMBLABLE_Q = (0.030389, 0.035733, 0.027648, 0.044676, 0.03949, 0.004119)  # see test_drives


# --- the table ----------------------------------------------------------------------------
def test_rows_are_numbered_once_and_one_per_state_and_event():
    assert [t.number for t in TRANSITIONS] == list(range(1, len(TRANSITIONS) + 1))
    pairs = [(t.source, t.event) for t in TRANSITIONS]
    assert len(set(pairs)) == len(pairs)


def test_a_row_latches_exactly_when_it_ends_latched():
    for t in TRANSITIONS:
        assert t.latches == (t.target is State.LATCHED), t


def test_every_row_is_reachable_from_idle():
    seen, queue = {State.IDLE}, deque([State.IDLE])
    while queue:
        state = queue.popleft()
        for t in TRANSITIONS:
            if t.source is state and t.target not in seen:
                seen.add(t.target)
                queue.append(t.target)
    assert seen == set(State)  # every source is reached, so every row can be taken


def test_latched_is_left_only_by_a_release():
    leaving = [t for t in TRANSITIONS if t.source is State.LATCHED and t.target is not State.LATCHED]
    assert [(t.event, t.action) for t in leaving] == [(Event.RELEASE, Action.FAULT_RESET)]
    for event in Event:
        if event is not Event.RELEASE:
            assert lookup(State.LATCHED, event).target is State.LATCHED, event


def test_estop_and_fault_latch_from_every_state_that_checks_them():
    for state in State:
        for event in (Event.ESTOP, Event.FAULT):
            row = lookup(state, event)
            if row.action is Action.QUICK_STOP:
                assert row.target is State.LATCHED and row.latches
            else:  # already latched, or a reset clearing the faults
                assert row.action is Action.IGNORE and (state is State.LATCHED or event is Event.FAULT)
    assert lookup(State.RESETTING, Event.ESTOP).target is State.LATCHED  # an estop is never masked


def test_actions_agree_with_the_states_they_lead_to():
    for t in TRANSITIONS:
        if t.action is Action.QUICK_STOP:
            assert t.target in STOPPED_STATES and t.source is not State.LATCHED, t  # a new stop
        if t.action in (Action.FOLLOW, Action.RE_ENABLE):
            assert t.event is Event.COMMAND and t.target not in STOPPED_STATES, t
        if t.action is Action.REFUSE:
            assert t.event is Event.COMMAND and t.target is t.source and "{reason}" in t.note, t
        if t.action is Action.IGNORE:
            assert t.target is t.source, t


def test_every_state_a_reset_window_can_be_open_in_ends_it():
    """From a FAULT_RESET row, until an END_RESET row: each state on the way has RESET_DONE -> END_RESET."""
    open_in = set()
    queue = deque(t.target for t in TRANSITIONS if t.action is Action.FAULT_RESET)
    while queue:
        state = queue.popleft()
        if state in open_in:
            continue
        open_in.add(state)
        queue.extend(t.target for t in TRANSITIONS if t.source is state and t.action is not Action.END_RESET)
    assert open_in == {State.RESETTING, State.RESUMING, State.LATCHED}
    for state in open_in:
        assert lookup(state, Event.RESET_DONE).action is Action.END_RESET, state


def test_a_pair_without_a_row_is_ignored_and_changes_nothing():
    stop = StopLogic()
    stop.feed(Event.COMMAND)
    stop.feed(Event.WATCHDOG, "watchdog: quiet")
    row = stop.feed(Event.RELEASE)  # nothing to release: a watchdog stop does not latch
    assert row.number == 0 and row.action is Action.IGNORE and "no row" in row.note
    assert stop.state is State.STOPPED and stop.reason == "watchdog: quiet"
    for state in State:
        for event in Event:
            row = lookup(state, event)
            assert row.source is state and row.event is event  # every pair has an answer


def test_the_watchdog_is_armed_by_the_first_command_and_only_while_following():
    stop = StopLogic()
    assert stop.state is State.IDLE and not stop.watching and not stop.stopped
    assert stop.feed(Event.WATCHDOG).action is Action.IGNORE and stop.state is State.IDLE
    assert stop.feed(Event.COMMAND).action is Action.FOLLOW and stop.watching
    assert {s for s in State if acts_on(s, Event.WATCHDOG)} == {State.RUNNING, State.RESUMING}


def test_a_watchdog_stop_resumes_on_the_next_command():
    stop = StopLogic()
    stop.feed(Event.COMMAND)
    row = stop.feed(Event.WATCHDOG, "watchdog: no command for 0.101 s")
    assert (row.action, row.latches, stop.state) == (Action.QUICK_STOP, False, State.STOPPED)
    assert stop.stopped and stop.reason == "watchdog: no command for 0.101 s" and not stop.watching
    assert stop.peek(Event.COMMAND).action is Action.RE_ENABLE  # not refused
    row = stop.feed(Event.COMMAND)
    assert row.action is Action.RE_ENABLE and stop.state is State.RUNNING and stop.reason == "" and stop.watching


@pytest.mark.parametrize("event, reason", [(Event.ESTOP, "estop from 'op': hand"),
                                           (Event.FAULT, "drive fault on node 3 (sA2)")])
def test_a_latched_stop_refuses_commands_until_released_and_the_reset_is_done(event, reason):
    stop = StopLogic()
    stop.feed(Event.COMMAND)
    row = stop.feed(event, reason)
    assert (row.action, row.latches, stop.state, stop.reason) == (Action.QUICK_STOP, True, State.LATCHED, reason)
    row = stop.peek(Event.COMMAND)
    assert row.action is Action.REFUSE and row.note.format(reason=stop.reason) == (
        f"drives stopped ({reason}); send an estop release first")
    # the first reason stays: a second estop or a fault while latched does not replace it
    assert stop.feed(Event.ESTOP, "estop again").action is Action.IGNORE
    assert stop.feed(Event.FAULT, "drive fault again").action is Action.IGNORE and stop.reason == reason
    assert stop.state is State.LATCHED and not stop.watching
    row = stop.feed(Event.RELEASE)
    assert row.action is Action.FAULT_RESET and stop.state is State.RESETTING and stop.reason == RELEASED
    assert stop.feed(Event.FAULT, "still faulted").action is Action.IGNORE  # the reset is clearing it
    assert stop.stopped and not stop.watching
    # a command during the reset resumes; faults are checked again once the reset window is over
    assert stop.feed(Event.COMMAND).action is Action.RE_ENABLE and stop.state is State.RESUMING
    assert not stop.stopped and stop.watching and not acts_on(stop.state, Event.FAULT)
    assert stop.feed(Event.RESET_DONE).action is Action.END_RESET and stop.state is State.RUNNING
    assert stop.feed(Event.FAULT, "again").latches and stop.state is State.LATCHED


def test_released_without_a_command_stays_stopped_after_the_reset():
    stop = StopLogic()
    stop.feed(Event.ESTOP, "estop before any command")
    stop.feed(Event.RELEASE)
    assert stop.feed(Event.RESET_DONE).action is Action.END_RESET
    assert stop.state is State.STOPPED and stop.reason == RELEASED
    assert stop.feed(Event.COMMAND).action is Action.RE_ENABLE and stop.state is State.RUNNING


def test_an_estop_during_the_reset_latches_and_the_window_still_ends():
    stop = StopLogic()
    stop.feed(Event.FAULT, "drive fault")
    stop.feed(Event.RELEASE)
    stop.feed(Event.COMMAND)
    row = stop.feed(Event.ESTOP, "estop from 'op': again")
    assert row.latches and stop.state is State.LATCHED and stop.reason == "estop from 'op': again"
    row = stop.feed(Event.RESET_DONE)
    assert row.action is Action.END_RESET and stop.state is State.LATCHED


# --- the guard's checks ----------------------------------------------------------------------
def candidate(q=Q0, stamp_ns=None, sender="ctl", now=None, seq=7, claim="k"):
    now = now_ns() if now is None else now
    return Candidate(seq, now if stamp_ns is None else stamp_ns, sender, np.asarray(q, dtype=float), now, claim=claim)


def reference(q=Q0, **kw):
    return Reference(last_q=np.asarray(q, dtype=float).copy(), **kw)


def with_q(i, value):
    q = Q0.copy()
    q[i] = value
    return q


NOW = 1_700_000_000_000_000_000
CHECK_CASES = [  # (check, command, reference, kind, text naming the value)
    (Fresh(0.1), candidate(stamp_ns=NOW - 250_000_000, now=NOW), reference(), "stale", "stamped 0.250 s ago"),
    (Fresh(0.1, 0.02), candidate(stamp_ns=NOW + 90_000_000, now=NOW), reference(), "stale",
     f"0.090 s in the future (stamp_ns {NOW + 90_000_000}; max_clock_skew_s 0.02)"),
    (Claimed(0.5), candidate(now=NOW, claim="b"), reference(claim=Claim("a", "other", 3, NOW - 100_000_000)),
     "claimed", "(claim b) refused: the drives are claimed by 'other' (claim a), lease renewed 0.100 s ago"),
    (InOrder(), candidate(now=NOW), reference(claim=Claim("k", "ctl", 7, NOW)), "stale",
     "seq 7 is not after the last obeyed seq 7 of claim k"),
    (Shaped(), candidate(q=[0.03, 0.03]), reference(), "malformed", "q_target_m has shape (2,), not (6,)"),
    (Finite(), candidate(q=with_q(4, float("inf"))), reference(), "not finite", f"q_target_m[4] ({SLIDES[4]}) = inf"),
    (SlideLimits(GEOM), candidate(q=with_q(3, 0.06)), reference(), "limits", "scissor 2 alpha"),
    (Workspace(GEOM), candidate(q=UNASSEMBLABLE_Q), reference(), "workspace", "outside the workspace"),
    (SlideSpeed(0.02, PERIOD, 0.1, "refuse"), candidate(q=with_q(1, Q0[1] + 0.001)), reference(), "speed",
     "step of 1.0000 mm on q_target_m[1] (sB1) in 0.0100 s asks 0.1000 m/s, above max_speed_m_s 0.02: refused"),
]


@pytest.mark.parametrize("check, cmd, ref, kind, text", CHECK_CASES, ids=lambda x: type(x).__name__)
def test_each_check_refuses_naming_the_value(check, cmd, ref, kind, text):
    finding = check(cmd, ref)
    assert isinstance(finding, Finding) and finding.refuse and finding.kind == kind == check.kind
    assert text in finding.message and finding.message.startswith("command seq 7 from 'ctl'"), finding.message


@pytest.mark.parametrize("check", list({type(c): c for c, *_ in CHECK_CASES}.values()), ids=lambda c: type(c).__name__)
def test_each_check_passes_a_good_command(check):
    assert check(candidate(), reference()) is None


def test_the_standard_table_is_every_check_in_order_from_the_drives_config():
    cfg = GuardConfig.from_drives(DrivesConfig(speed_policy="refuse", max_command_age_s=0.2, speed_tolerance=0.3))
    assert cfg == GuardConfig(0.01, 0.2, "refuse", 0.3, lease_s=0.5, max_clock_skew_s=0.02)
    checks = standard_checks(GEOM, cfg)
    assert [type(c) for c in checks] == [Fresh, Claimed, InOrder, Shaped, Finite, SlideLimits, Workspace,
                                         SlideSpeed]
    assert checks[0].max_age_s == 0.2 and checks[-1] == SlideSpeed(GEOM.actuators.max_speed_m_s, 0.01, 0.3, "refuse")


def test_a_clamp_is_obeyed_with_its_note():
    guard = CommandGuard(GEOM, GuardConfig(PERIOD))
    guard.rebase(Q0)
    v = guard.check(1, now_ns(), "c", with_q(0, Q0[0] + 0.001), now_ns(), claim="k")
    assert v.accepted and v.clamped and v.kind == "speed" and "approached at the limit" in v.message


@dataclasses.dataclass(frozen=True)
class MaxStep:
    """A limit the robot does not have: no slide step above ``max_step_m`` (the module doc's example)."""

    max_step_m: float
    kind = "step"

    def __call__(self, cmd, ref):
        if ref.last_q is not None and np.max(np.abs(cmd.q - ref.last_q)) > self.max_step_m:
            return Finding(self.kind, f"{cmd.what}: step of {np.max(np.abs(cmd.q - ref.last_q)):.4g} m "
                                      f"above max_step_m {self.max_step_m:g}")
        return None


def test_a_new_limit_is_one_check_and_one_row():
    guard = CommandGuard(GEOM, GuardConfig(PERIOD, extra_checks=(MaxStep(0.0002),)))
    assert isinstance(guard.checks[-1], MaxStep)
    guard.rebase(Q0)
    now = now_ns()
    assert guard.check(1, now, "c", with_q(2, Q0[2] + 0.0001), now, claim="k").accepted
    v = guard.check(2, now + 1, "c", with_q(2, Q0[2] + 0.0005), now + 1, claim="k")
    assert not v.accepted and v.kind == "step" and "step of 0.0004 m above max_step_m 0.0002" in v.message
    assert np.allclose(guard.ref.last_q, with_q(2, Q0[2] + 0.0001))  # a refused command is no reference
    v = guard.check(3, now + 2, "c", with_q(2, float("nan")), now + 2, claim="k")
    assert v.kind == "not finite"  # the standard rows still run first
    without = CommandGuard(GEOM, GuardConfig(PERIOD))
    without.rebase(with_q(2, Q0[2] + 0.0001))
    assert without.check(2, now + 1, "c", with_q(2, Q0[2] + 0.0005), now + 1, claim="k").accepted


# --- the drive process acts on the rows ---------------------------------------------------


def test_the_drive_process_opens_and_closes_the_reset_window_by_the_table(process):  # noqa: F811
    proc, peer = process
    assert proc.stop.state is State.IDLE
    hold(peer, Q0, 0.05)
    assert proc.stop.state is State.RUNNING
    peer.estop.put(Estop(seq=1, stamp_ns=now_ns(), sender="operator", reason="test"))
    peer.wait(lambda s: s.stop_reason == "estop from 'operator': test")
    assert proc.stop.state is State.LATCHED and not proc.master.reset_faults
    peer.estop.put(Estop(seq=2, stamp_ns=now_ns(), sender="operator", release=True))
    s = peer.wait(lambda s: s.stop_reason == RELEASED)
    assert proc.master.reset_faults and proc.stop.state is State.RESETTING  # CiA 402 15 for the window
    released_at = s.seq
    s = peer.wait(lambda s: s.seq >= released_at + proc.RESET_CYCLES + 1)
    assert proc.stop.state is State.STOPPED and not proc.master.reset_faults and s.stop_reason == RELEASED
    hold(peer, Q0, 0.1)
    assert peer.wait(lambda s: s.enabled).stop_reason == "" and proc.stop.state is State.RUNNING
