"""When the drive process stops the six drives, and when they go again: a transition table.

The drive process feeds :class:`Event`\\ s to a :class:`StopLogic` (an obeyed
command, the watchdog running out, an estop, a drive fault, an estop release,
the end of the fault-reset window) and carries out the :class:`Action` of the
row that answers. One row per (state, event) in :data:`TRANSITIONS`, numbered;
a pair without a row is ignored: the state stays and nothing is done
(:func:`lookup` answers it with row 0). A row into ``LATCHED`` latches: only a
release leaves it.

::

    IDLE --command--> RUNNING --watchdog--> STOPPED --command--> RUNNING
    any but LATCHED --estop/fault--> LATCHED --release--> RESETTING
    RESETTING --command--> RESUMING --reset done--> RUNNING
    RESETTING --reset done--> STOPPED

A new reason to stop is one :class:`Event` and one row per state it acts in::

    Transition(26, S.RUNNING, E.OVERHEAT, S.LATCHED, True, A.QUICK_STOP, "a drive too hot")

The clock is not here: the drive process times the watchdog and the reset
window (``RESET_CYCLES``) and feeds ``WATCHDOG`` and ``RESET_DONE``.
"""
from __future__ import annotations

import dataclasses
import enum


class State(enum.Enum):
    """Where the drive process stands."""

    IDLE = "idle"              # enabled and holding, no command obeyed yet: the watchdog is not armed
    RUNNING = "running"        # following commands; the watchdog is armed
    STOPPED = "stopped"        # quick-stopped by the watchdog (or released, then reset): a command resumes
    LATCHED = "latched"        # quick-stopped by an estop or a drive fault: commands refused until a release
    RESETTING = "resetting"    # released: drive faults being reset, not checked; still stopped, a command resumes
    RESUMING = "resuming"      # commanded while resetting: following, faults not checked until the reset is done


class Event(enum.Enum):
    COMMAND = "command"        # a command passed the guard (or is about to be checked: see on_command)
    WATCHDOG = "watchdog"      # no command obeyed for watchdog_s
    ESTOP = "estop"            # an Estop message that is not a release
    FAULT = "fault"            # a drive reports a fault, or fell silent
    RELEASE = "release"        # a fresh Estop message with release = true
    RESET_DONE = "reset done"  # the fault-reset window opened by a release has ended


class Action(enum.Enum):
    """What the drive process does on a row."""

    IGNORE = "ignore"            # nothing
    REFUSE = "refuse"            # refuse the command: the row's note says why
    FOLLOW = "follow"            # obey the command: its setpoints go out at once
    RE_ENABLE = "re-enable"      # obey the command: drives back to OPERATION_ENABLED (CiA 402 16), RPDOs with the cycle
    QUICK_STOP = "quick stop"    # a new stop: all six quick-stop (CiA 402 11) now; counted; the event's reason is kept
    FAULT_RESET = "fault reset"  # reset every faulted drive (CiA 402 15) for the reset window
    END_RESET = "end reset"      # the reset window is over: no more fault resets, faults are checked again


@dataclasses.dataclass(frozen=True)
class Transition:
    """One row: in ``source`` on ``event`` go to ``target``, latching or not, and do ``action``."""

    number: int
    source: State
    event: Event
    target: State
    latches: bool
    action: Action
    note: str  # why; for REFUSE rows the refusal, formatted with the stop reason as {reason}


S, E, A = State, Event, Action
TRANSITIONS: tuple[Transition, ...] = (
    Transition(1, S.IDLE, E.COMMAND, S.RUNNING, False, A.FOLLOW, "the first command arms the watchdog"),
    Transition(2, S.IDLE, E.WATCHDOG, S.IDLE, False, A.IGNORE, "holding before the first command is no trip"),
    Transition(3, S.IDLE, E.ESTOP, S.LATCHED, True, A.QUICK_STOP, "estop"),
    Transition(4, S.IDLE, E.FAULT, S.LATCHED, True, A.QUICK_STOP, "drive fault"),
    Transition(5, S.RUNNING, E.COMMAND, S.RUNNING, False, A.FOLLOW, "follow"),
    Transition(6, S.RUNNING, E.WATCHDOG, S.STOPPED, False, A.QUICK_STOP, "no live controller"),
    Transition(7, S.RUNNING, E.ESTOP, S.LATCHED, True, A.QUICK_STOP, "estop"),
    Transition(8, S.RUNNING, E.FAULT, S.LATCHED, True, A.QUICK_STOP, "drive fault"),
    Transition(9, S.STOPPED, E.COMMAND, S.RUNNING, False, A.RE_ENABLE, "a live controller again: resume"),
    Transition(10, S.STOPPED, E.ESTOP, S.LATCHED, True, A.QUICK_STOP, "estop"),
    Transition(11, S.STOPPED, E.FAULT, S.LATCHED, True, A.QUICK_STOP, "drive fault"),
    Transition(12, S.LATCHED, E.COMMAND, S.LATCHED, True, A.REFUSE,
               "drives stopped ({reason}); send an estop release first"),
    Transition(13, S.LATCHED, E.ESTOP, S.LATCHED, True, A.IGNORE, "already stopped; the first reason stays"),
    Transition(14, S.LATCHED, E.FAULT, S.LATCHED, True, A.IGNORE, "already stopped; the first reason stays"),
    Transition(15, S.LATCHED, E.RELEASE, S.RESETTING, False, A.FAULT_RESET, "released; waiting for a command"),
    Transition(16, S.LATCHED, E.RESET_DONE, S.LATCHED, True, A.END_RESET, "an estop during the reset window"),
    Transition(17, S.RESETTING, E.COMMAND, S.RESUMING, False, A.RE_ENABLE, "resume while the reset ends"),
    Transition(18, S.RESETTING, E.ESTOP, S.LATCHED, True, A.QUICK_STOP, "estop"),
    Transition(19, S.RESETTING, E.FAULT, S.RESETTING, False, A.IGNORE, "the reset is clearing it"),
    Transition(20, S.RESETTING, E.RESET_DONE, S.STOPPED, False, A.END_RESET, "reset; still waiting for a command"),
    Transition(21, S.RESUMING, E.COMMAND, S.RESUMING, False, A.FOLLOW, "follow"),
    Transition(22, S.RESUMING, E.WATCHDOG, S.RESETTING, False, A.QUICK_STOP, "no live controller"),
    Transition(23, S.RESUMING, E.ESTOP, S.LATCHED, True, A.QUICK_STOP, "estop"),
    Transition(24, S.RESUMING, E.FAULT, S.RESUMING, False, A.IGNORE, "the reset is clearing it"),
    Transition(25, S.RESUMING, E.RESET_DONE, S.RUNNING, False, A.END_RESET, "reset done: faults checked again"),
)
del S, E, A

_BY_SOURCE: dict[tuple[State, Event], Transition] = {(t.source, t.event): t for t in TRANSITIONS}

STOPPED_STATES = frozenset({State.STOPPED, State.LATCHED, State.RESETTING})  # the drives quick-stop and hold
RELEASED = "released; waiting for a command"  # the stop reason after a release


def lookup(state: State, event: Event) -> Transition:
    """The row for ``event`` in ``state``; without one, row 0: ignored, the state stays."""
    row = _BY_SOURCE.get((state, event))
    return row if row is not None else Transition(0, state, event, state, state is State.LATCHED, Action.IGNORE,
                                                  "no row: ignored")


def acts_on(state: State, event: Event) -> bool:
    """Whether ``event`` does anything in ``state`` (the process need not even look for it otherwise)."""
    return lookup(state, event).action is not Action.IGNORE


class StopLogic:
    """The present state and stop reason; :meth:`feed` an event, act on the row it returns."""

    def __init__(self, state: State = State.IDLE):
        self.state = state
        self._reason = ""

    @property
    def stopped(self) -> bool:
        """The drives are to quick-stop and hold."""
        return self.state in STOPPED_STATES

    @property
    def reason(self) -> str:
        """Why the drives are stopped ('' when they are not)."""
        return self._reason if self.stopped else ""

    @property
    def watching(self) -> bool:
        """The watchdog is armed (a WATCHDOG event would act)."""
        return acts_on(self.state, Event.WATCHDOG)

    def peek(self, event: Event) -> Transition:
        """The row ``event`` would take, without taking it."""
        return lookup(self.state, event)

    def feed(self, event: Event, reason: str = "") -> Transition:
        """Take the row for ``event``; ``reason`` names the stop for a QUICK_STOP row."""
        row = lookup(self.state, event)
        if row.action is Action.QUICK_STOP:
            self._reason = reason or event.value
        elif row.action is Action.FAULT_RESET:
            self._reason = RELEASED
        self.state = row.target
        return row


__all__ = ["State", "Event", "Action", "Transition", "TRANSITIONS", "STOPPED_STATES", "RELEASED", "lookup",
           "acts_on", "StopLogic"]
