"""The CiA 402 drive profile: the power state machine as a transition table.

One table, numbered as in CiA 402-2 (IEC 61800-7-201) figure "state machine",
serves both sides of the bus: the simulated drive looks up which transition a
controlword causes (:func:`transition_for`), the master asks which controlword
takes a drive one step closer to where it should be (:func:`next_command`).
Statusword decoding and encoding live here too, so that the two sides cannot
disagree about a bit.

Object indices used by the profile are named constants (``CONTROLWORD`` ...);
the vendor's EDS gives them their data types.
"""
from __future__ import annotations

import dataclasses
import enum
from collections import deque

# --- object dictionary indices (CiA 402-2) -----------------------------------
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_DEMAND = 0x6062
POSITION_ACTUAL = 0x6064
FOLLOWING_ERROR_WINDOW = 0x6065
VELOCITY_ACTUAL = 0x606C
TARGET_POSITION = 0x607A
HOME_OFFSET = 0x607C
SOFTWARE_POSITION_LIMIT = 0x607D
PROFILE_VELOCITY = 0x6081
PROFILE_ACCELERATION = 0x6083
PROFILE_DECELERATION = 0x6084
QUICK_STOP_DECELERATION = 0x6085
HOMING_METHOD = 0x6098
INTERPOLATION_PERIOD = 0x60C2
FOLLOWING_ERROR_ACTUAL = 0x60F4
SUPPORTED_DRIVE_MODES = 0x6502

# --- modes of operation (0x6060) and their bits in 0x6502 ---------------------
MODE_PROFILE_POSITION = 1
MODE_HOMING = 6
MODE_CSP = 8
MODE_NAMES = {1: "pp", 2: "vl", 3: "pv", 4: "tq", 6: "hm", 7: "ip", 8: "csp", 9: "csv", 10: "cst"}
SUPPORTED_MODE_BIT = {1: 1 << 0, 2: 1 << 1, 3: 1 << 2, 4: 1 << 3, 6: 1 << 5, 7: 1 << 6,
                      8: 1 << 7, 9: 1 << 8, 10: 1 << 9}
"""Bit of 0x6502 (supported drive modes) that advertises each mode of 0x6060 (CiA 402-2)."""
HOMING_ON_CURRENT_POSITION = 35


def supported_modes(word: int) -> list[int]:
    """The modes of operation a 0x6502 value advertises, in mode order."""
    return [mode for mode, bit in SUPPORTED_MODE_BIT.items() if word & bit]


def mode_names(modes) -> str:
    """Modes as their short names ("pp, hm, csp"), for messages."""
    return ", ".join(MODE_NAMES.get(m, str(m)) for m in modes) or "none"

# --- EMCY error codes (CiA 301 / CiA 402) ------------------------------------
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_REFERENCE_LIMIT = 0x8612  # over-travel: position outside the software limits
EMCY_DESCRIPTIONS = {
    0x0000: "no error",
    0x8611: "following error too large",
    0x8612: "over-travel (software position limit)",
    0x8130: "heartbeat / life guard error",
}


def emcy_text(code: int) -> str:
    """A short description of an EMCY error code."""
    return EMCY_DESCRIPTIONS.get(code, f"EMCY 0x{code:04X}")


class State(enum.Enum):
    """The power states of CiA 402, with the statusword (mask, value) that shows each."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)

    @property
    def label(self) -> str:
        """The state as the DriveState message carries it ("OPERATION_ENABLED")."""
        return self.name


class Command(enum.Enum):
    """Device-control commands, each a (mask, value) pattern of controlword bits 0-3, 7."""

    SHUTDOWN = (0x87, 0x06)
    SWITCH_ON = (0x8F, 0x07)           # also "disable operation" from OPERATION_ENABLED
    ENABLE_OPERATION = (0x8F, 0x0F)    # also "switch on + enable operation"
    DISABLE_VOLTAGE = (0x82, 0x00)
    QUICK_STOP = (0x86, 0x02)
    FAULT_RESET = (0x80, 0x80)         # acts on the rising edge of bit 7

    @property
    def controlword(self) -> int:
        """The controlword that issues this command (bits 4-15 zero)."""
        return self.value[1]


class Ramp(enum.Enum):
    """How a quick stop slows the motor down (CiA 402-2, quick stop option code 0x605A)."""

    COAST = "coast"                  # drive function disabled at once: the motor runs down freely
    SLOW_DOWN = "slow_down"          # slow-down ramp: profile deceleration 0x6084 in the position modes
    QUICK_STOP = "quick_stop"        # quick-stop ramp: quick-stop deceleration 0x6085
    CURRENT_LIMIT = "current_limit"  # as hard as the current (torque) limit allows
    VOLTAGE_LIMIT = "voltage_limit"  # as hard as the DC-bus voltage limit allows


@dataclasses.dataclass(frozen=True)
class QuickStopOption:
    """One quick stop option code: the ramp, and where the drive ends once stopped."""

    code: int
    ramp: Ramp
    holds: bool  # True: stays in QUICK_STOP_ACTIVE, powered (16 re-enables); False: 12 to SWITCH_ON_DISABLED


QUICK_STOP_OPTIONS: dict[int, QuickStopOption] = {o.code: o for o in (
    QuickStopOption(0, Ramp.COAST, False),
    QuickStopOption(1, Ramp.SLOW_DOWN, False),
    QuickStopOption(2, Ramp.QUICK_STOP, False),
    QuickStopOption(3, Ramp.CURRENT_LIMIT, False),
    QuickStopOption(4, Ramp.VOLTAGE_LIMIT, False),
    QuickStopOption(5, Ramp.SLOW_DOWN, True),
    QuickStopOption(6, Ramp.QUICK_STOP, True),
    QuickStopOption(7, Ramp.CURRENT_LIMIT, True),
    QuickStopOption(8, Ramp.VOLTAGE_LIMIT, True),
)}
"""The standard's quick stop option codes 0-8; -32768..-1 are manufacturer-specific, 9..32767 reserved."""


def quick_stop_option(code: int) -> QuickStopOption:
    """The meaning of quick stop option ``code`` (0x605A); ValueError for a code outside 0-8."""
    try:
        return QUICK_STOP_OPTIONS[code]
    except (KeyError, TypeError):
        raise ValueError(f"quick stop option code 0x605A must be one of 0-8 (CiA 402-2), got {code!r}") from None


# Controlword bits beyond the device-control command.
CW_NEW_SETPOINT = 1 << 4        # profile position: new set-point (rising edge)
CW_HOMING_START = 1 << 4        # homing: start homing (rising edge)
CW_CHANGE_SET_IMMEDIATELY = 1 << 5
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8

# Statusword bits beyond the state.
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_SETPOINT_ACK = 1 << 12       # profile position
SW_HOMING_ATTAINED = 1 << 12    # homing
SW_FOLLOWING_ERROR = 1 << 13    # profile position / CSP
SW_HOMING_ERROR = 1 << 13       # homing


@dataclasses.dataclass(frozen=True)
class Transition:
    """One numbered arc of the CiA 402 state machine."""

    number: int
    source: State
    target: State
    command: Command | None  # None: the drive takes it by itself


S, C = State, Command
TRANSITIONS: tuple[Transition, ...] = (
    Transition(1, S.NOT_READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, None),  # self-test done
    Transition(2, S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(3, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, C.SWITCH_ON),
    Transition(3, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, C.ENABLE_OPERATION),  # then 4 at once
    Transition(4, S.SWITCHED_ON, S.OPERATION_ENABLED, C.ENABLE_OPERATION),
    Transition(5, S.OPERATION_ENABLED, S.SWITCHED_ON, C.SWITCH_ON),  # "disable operation"
    Transition(6, S.SWITCHED_ON, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(7, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(7, S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, C.QUICK_STOP),
    Transition(8, S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON, C.SHUTDOWN),
    Transition(9, S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(10, S.SWITCHED_ON, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(10, S.SWITCHED_ON, S.SWITCH_ON_DISABLED, C.QUICK_STOP),
    Transition(11, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, C.QUICK_STOP),
    Transition(12, S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, C.DISABLE_VOLTAGE),
    Transition(12, S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, None),  # stop done, option code 0-4
    # 13: any state -> FAULT_REACTION_ACTIVE on a fault (see FAULT_TRANSITION)
    Transition(14, S.FAULT_REACTION_ACTIVE, S.FAULT, None),  # fault reaction done
    Transition(15, S.FAULT, S.SWITCH_ON_DISABLED, C.FAULT_RESET),
    Transition(16, S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED, C.ENABLE_OPERATION),  # option code 5-8
)
FAULT_TRANSITION = 13
del S, C

_BY_SOURCE: dict[tuple[State, Command], Transition] = {
    (t.source, t.command): t for t in TRANSITIONS if t.command is not None}

# States in which the power stage drives the motor.
POWERED = frozenset({State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE})


def decode_state(statusword: int) -> State | None:
    """The power state a statusword shows, or None if no pattern matches."""
    for state in State:
        mask, value = state.value
        if statusword & mask == value:
            return state
    return None


def state_label(statusword: int | None) -> str:
    """The state name for a status message ("UNKNOWN" before any statusword arrived)."""
    state = None if statusword is None else decode_state(statusword)
    return state.label if state is not None else "UNKNOWN"


def encode_statusword(state: State, *, target_reached: bool = False, warning: bool = False,
                      internal_limit: bool = False, mode_bit12: bool = False,
                      mode_bit13: bool = False, remote: bool = True) -> int:
    """The statusword a drive in ``state`` sends, with the extra bits given."""
    word = state.value[1]
    if state not in (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED, State.FAULT):
        word |= SW_VOLTAGE_ENABLED
    if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED):
        word |= SW_QUICK_STOP  # bit 5 low means a quick stop is active
    for flag, bit in ((target_reached, SW_TARGET_REACHED), (warning, SW_WARNING),
                      (internal_limit, SW_INTERNAL_LIMIT), (mode_bit12, 1 << 12),
                      (mode_bit13, 1 << 13), (remote, SW_REMOTE)):
        if flag:
            word |= bit
    return word


def decode_command(controlword: int, previous: int = 0) -> Command | None:
    """The device-control command a controlword gives (None: no command pattern).

    A fault reset is the rising edge of bit 7, so it needs the ``previous``
    controlword; a steady bit 7 is no command.
    """
    if controlword & CW_FAULT_RESET:
        return Command.FAULT_RESET if not previous & CW_FAULT_RESET else None
    for command in (Command.DISABLE_VOLTAGE, Command.QUICK_STOP, Command.SHUTDOWN,
                    Command.SWITCH_ON, Command.ENABLE_OPERATION):
        mask, value = command.value
        if controlword & mask == value:
            return command
    return None


def transition_for(state: State, command: Command | None, *,
                   quick_stop_option: int = 6) -> Transition | None:
    """The transition ``command`` causes from ``state`` (None: the command does nothing there).

    Enable operation re-enables a quick-stopped drive (16) only with a quick stop
    option code (0x605A) of 5-8; with 0-4 the quick stop runs on to SWITCH_ON_DISABLED.
    """
    if command is None:
        return None
    t = _BY_SOURCE.get((state, command))
    if t is not None and t.number == 16 and not quick_stop_option_holds(quick_stop_option):
        return None
    return t


def quick_stop_option_holds(code: int) -> bool:
    """True if option ``code`` keeps a stopped drive in QUICK_STOP_ACTIVE (5-8), False if it ends in
    SWITCH_ON_DISABLED (0-4)."""
    return quick_stop_option(code).holds


def automatic_transition(state: State, *, quick_stop_done: bool = False,
                         fault_reaction_done: bool = True,
                         quick_stop_option: int = 6) -> Transition | None:
    """The transition a drive takes by itself from ``state`` (1, 12 or 14), if any.

    Transition 12 is automatic only when the quick stop has finished and the
    quick-stop option code (0x605A) is 0-4 ("then switch on disabled"; 0 has no
    ramp, so it is finished at once); codes 5-8 keep the drive in QUICK_STOP_ACTIVE,
    holding position.
    """
    for t in TRANSITIONS:
        if t.source is state and t.command is None:
            if t.number == 12 and not (quick_stop_done and not quick_stop_option_holds(quick_stop_option)):
                continue
            if t.number == 14 and not fault_reaction_done:
                continue
            return t
    return None


def _commanded_graph() -> dict[State, list[Transition]]:
    graph: dict[State, list[Transition]] = {}
    for t in TRANSITIONS:
        if t.command is not None:
            graph.setdefault(t.source, []).append(t)
    return graph


_GRAPH = _commanded_graph()


def path(source: State, goal: State) -> list[Transition]:
    """The shortest list of commanded transitions from ``source`` to ``goal`` ([] if there)."""
    if source is goal:
        return []
    seen = {source}
    queue = deque([(source, [])])
    while queue:
        state, route = queue.popleft()
        for t in _GRAPH.get(state, ()):
            if t.target in seen:
                continue
            if t.target is goal:
                return route + [t]
            seen.add(t.target)
            queue.append((t.target, route + [t]))
    raise ValueError(f"CiA 402 has no commanded path from {source.label} to {goal.label}")


def next_command(state: State | None, goal: State, *, quick_stop_option: int = 6) -> Command | None:
    """The command to send now to walk a drive from ``state`` towards ``goal``.

    None when the drive is there, when the state is unknown, or when only the
    drive itself can move on (NOT_READY_TO_SWITCH_ON, FAULT_REACTION_ACTIVE, and
    QUICK_STOP_ACTIVE with a quick stop option code of 0-4: the drive ends its
    stop in SWITCH_ON_DISABLED by itself, 12, where a disable voltage now would
    let a moving axis coast). With option codes 5-8 the way back from
    QUICK_STOP_ACTIVE is enable operation (16).
    """
    if state is None or state is goal:
        return None
    if state in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE):
        return None
    if state is State.QUICK_STOP_ACTIVE and not quick_stop_option_holds(quick_stop_option):
        return None
    route = path(state, goal)
    return route[0].command if route else None
