"""A simulated CiA 402 servo drive: a ``canopen`` LocalNode with the Copley Accelnet EDS.

Each :class:`SimDrive` is a CANopen slave on a python-can bus that a real
master can drive frame for frame: SDO server (from ``canopen``), NMT slave with
boot-up, RPDOs and TPDOs built from whatever mapping the master writes into
0x1400-0x1BFF, SYNC-driven process data, EMCY on faults, and the CiA 402 state
machine of :mod:`bridges.cia402`. Behind it is a servo model in encoder
counts: a position loop with velocity feed-forward, velocity and acceleration
limits (so that a following error appears when the command is too fast), and
faults that trip by themselves or on request (:meth:`SimDrive.inject_fault`,
:meth:`SimDrive.jam`).

Modes: cyclic synchronous position (8; the target of each SYNC is reached by
linear interpolation over the interpolation period 0x60C2), profile position
(1; trapezoidal profile from 0x6081/0x6083/0x6084, new set-point handshake on
controlword bit 4 / statusword bit 12) and homing (6, method 35 only: the
current position becomes the home offset 0x607C). 0x6502 advertises these three
only (a real Accelnet advertises more), and 0x6060 refuses every other mode
with SDO abort 0x06090030.

Quick stop (transition 11) follows the option code 0x605A as CiA 402-2 says
(:data:`bridges.cia402.QUICK_STOP_OPTIONS`): 0 disables the power stage at once
(the axis coasts, slowed only by friction) and goes on to SWITCH_ON_DISABLED;
1/5 ramp down on the profile deceleration 0x6084, 2/6 on the quick-stop
deceleration 0x6085, 3/7 and 4/8 as hard as the axis can (the simulation has
no electrical model, so the current and the voltage limit are both its
acceleration limit); 1-4 then go to SWITCH_ON_DISABLED (12), 5-8 hold position
in QUICK_STOP_ACTIVE until enable operation (16). Codes outside 0-8 are refused.

Units follow the Accelnet: positions in counts, velocities in 0.1 counts/s,
accelerations in 10 counts/s^2 (``VELOCITY_UNIT``, ``ACCEL_UNIT``). The Copley
EDS has two following-error objects: 0x6065 is the *warning* window (statusword
bit 13), 0x2120 the *fault* distance (EMCY 0x8611).

The simulation only advances on SYNC. A SYNC first sends the TPDOs (the state
at this SYNC, integrated ahead at the previous one, so that the drive answers
within a fraction of a millisecond however busy the host is), then latches the
RPDOs and integrates the axis up to the expected next SYNC; the integrated time
follows the real one (a late SYNC is made up), since a real drive's clock does
not wait for the master. A controlword latched at SYNC k shows in the
statusword sent at SYNC k+1.
"""
from __future__ import annotations

import dataclasses
import functools
import logging
import math
import threading
import time
from pathlib import Path

import can
import canopen
from canopen.sdo import SdoAbortedError

from . import cia402, heartbeat
from .accelnet import (ACCEL_LIMIT, ACCEL_UNIT, DECEL_LIMIT, EDS_PATH, TRACKING_ERROR_DISTANCE, VELOCITY_LIMIT,
                       VELOCITY_UNIT)
from .cia402 import Command, State

log = logging.getLogger(__name__)


# CiA 301 SDO abort codes the drive uses.
ABORT_VALUE_RANGE = 0x06090030
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_WRONG_STATE = 0x08000022

PDO_INVALID = 1 << 31


@dataclasses.dataclass
class ServoParams:
    """The simulated axis in drive units (counts, s). Tunables a caller may override."""

    max_velocity_counts_s: float = 64000.0      # 40 mm/s of slide at 1.6e6 counts/m
    max_accel_counts_s2: float = 1.6e6          # 1 m/s^2 of slide
    kp_1_s: float = 150.0                       # position loop bandwidth
    substep_s: float = 0.001                    # integration step inside one SYNC interval
    max_gap_s: float = 0.2                      # longest SYNC gap integrated in one go
    quick_stop_decel_counts_s2: float = 1.6e6   # starting value of 0x6085
    coast_decel_counts_s2: float = 3.2e5        # friction slowing the axis while the power stage is off
    tracking_error_counts: int = 16000          # starting value of 0x2120 (10 mm)
    warning_window_counts: int = 1600           # starting value of 0x6065 (1 mm)
    position_window_counts: int = 16            # starting value of 0x6067 (target reached)


def _starting_values(node_id: int, position_counts: int, p: ServoParams) -> dict[tuple[int, int], int]:
    """Values for objects the EDS gives no DefaultValue, as an Accelnet has after power-up."""
    v = {
        (0x1001, 0): 0, (0x1003, 0): 0, (0x1006, 0): 0, (0x1014, 0): 0x80 + node_id, (0x1015, 0): 0,
        (0x1018, 2): 0, (0x1018, 3): 6, (0x1018, 4): 0x5EED0000 + node_id, (0x1002, 0): 0,
        (cia402.CONTROLWORD, 0): 0, (cia402.STATUSWORD, 0): 0,
        (cia402.QUICK_STOP_OPTION, 0): 2, (0x605B, 0): 0, (0x605C, 0): 1, (0x605D, 0): 1,
        (cia402.MODES_OF_OPERATION, 0): 0, (cia402.MODES_OF_OPERATION_DISPLAY, 0): 0,
        (cia402.POSITION_DEMAND, 0): position_counts, (0x6063, 0): position_counts,
        (cia402.POSITION_ACTUAL, 0): position_counts,
        (cia402.FOLLOWING_ERROR_WINDOW, 0): p.warning_window_counts,
        (0x6067, 0): p.position_window_counts, (0x6068, 0): 0,
        (0x6069, 0): 0, (0x606B, 0): 0, (cia402.VELOCITY_ACTUAL, 0): 0, (0x606D, 0): 0, (0x606E, 0): 0,
        (cia402.TARGET_POSITION, 0): position_counts, (cia402.HOME_OFFSET, 0): 0,
        (cia402.SOFTWARE_POSITION_LIMIT, 1): 0, (cia402.SOFTWARE_POSITION_LIMIT, 2): 0,
        (cia402.PROFILE_ACCELERATION, 0): 0, (cia402.PROFILE_DECELERATION, 0): 0,
        (cia402.QUICK_STOP_DECELERATION, 0): int(p.quick_stop_decel_counts_s2 / ACCEL_UNIT),
        (0x6086, 0): 0, (cia402.HOMING_METHOD, 0): 0, (0x609A, 0): 0,
        (0x60C0, 0): 0, (cia402.INTERPOLATION_PERIOD, 1): 1, (cia402.INTERPOLATION_PERIOD, 2): -3,
        (cia402.FOLLOWING_ERROR_ACTUAL, 0): 0, (0x60FA, 0): 0, (0x60FC, 0): position_counts,
        (TRACKING_ERROR_DISTANCE, 0): p.tracking_error_counts,
        (VELOCITY_LIMIT, 0): int(p.max_velocity_counts_s / VELOCITY_UNIT),
        (ACCEL_LIMIT, 0): int(p.max_accel_counts_s2 / ACCEL_UNIT),
        (DECEL_LIMIT, 0): int(p.max_accel_counts_s2 / ACCEL_UNIT),
    }
    for sub in range(1, 8):
        v[(0x1003, sub)] = 0
    return v


MODES = (cia402.MODE_PROFILE_POSITION, cia402.MODE_HOMING, cia402.MODE_CSP)
"""The modes of operation the simulated drive implements (and advertises in 0x6502)."""
SUPPORTED_DRIVE_MODES = sum(cia402.SUPPORTED_MODE_BIT[m] for m in MODES)


@dataclasses.dataclass
class _Pdo:
    cob_id: int
    trans_type: int
    entries: list  # (index, subindex, nbits, ODVariable)


class SimDrive:
    """One simulated Accelnet on a ``canopen.Network`` (see module doc).

    Parameters
    ----------
    network : canopen.Network
        The slave side's network (its own python-can bus instance).
    node_id : int
        CANopen node id (1..127).
    position_counts : int
        Encoder count at power-up; the axis is at rest there.
    params : ServoParams
        The simulated axis.
    """

    def __init__(self, network: canopen.Network, node_id: int, position_counts: int = 0,
                 params: ServoParams | None = None, eds: str | Path = EDS_PATH, heartbeat_objects: bool = True):
        self.params = params or ServoParams()
        od = canopen.import_od(str(eds), node_id)
        if heartbeat_objects:  # 0x1016/0x1029/0x6007, which the shipped EDS does not list (bridges.heartbeat)
            heartbeat.add_objects(od)
        self.node = canopen.LocalNode(node_id, od)
        self._heartbeat_seen: dict[int, float] = {}  # producer node -> monotonic time of its last heartbeat
        self._heartbeat_subscribed: set[int] = set()
        self.communication_lost = ""  # why the drive reacted to a lost master ("" = it did not)
        self.id = node_id
        self._lock = threading.RLock()
        self._start_counts = int(position_counts)
        # physical axis (counts relative to the encoder's power-up zero), and the homing shift
        self._x = float(position_counts)
        self._v = 0.0
        self._home_shift = 0
        self._demand = float(position_counts)
        self._demand_v = 0.0
        self._ramp = (float(position_counts), float(position_counts))
        self._t_phys: float | None = None  # host time up to which the axis is integrated
        self._sync_count = 0
        self._state = State.NOT_READY_TO_SWITCH_ON
        self._controlword = 0
        self._pending_rpdo: dict[int, bytes] = {}
        self._rpdos: list[_Pdo] = []
        self._tpdos: list[_Pdo] = []
        self._tpdo_last: dict[int, bytes] = {}
        self._pdo_dirty = True
        self._rpdo_subscribed: list[int] = []
        self._jammed = False
        self._unplugged = False
        self._fault_code = 0
        self.fault_kind = ""
        self._pp_target: float | None = None
        self._pp_next: float | None = None
        self._setpoint_ack = False
        self._homing_attained = False
        self._homing_error = False
        self.frames_sent = 0
        self._od_cache: dict = {}
        self._values: dict = {}   # (index, sub) -> (stored raw bytes, its value): see _get

        for (index, sub), value in _starting_values(node_id, self._start_counts, self.params).items():
            self._put(index, sub, value)
        self._put_supported_modes()
        self.node.add_write_callback(self._on_sdo_write)
        network.add_node(self.node)
        self.network = network
        network.subscribe(0, self._on_nmt)
        self._take_transition(cia402.automatic_transition(self._state))  # 1: self-test passed
        self._publish_status()

    # --- object dictionary helpers ---------------------------------------------------
    def _od(self, index: int, sub: int = 0):
        key = (index, sub)
        obj = self._od_cache.get(key)
        if obj is None:
            obj = self.node.object_dictionary[index]
            obj = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
            self._od_cache[key] = obj
        return obj

    def _put(self, index: int, sub: int, value) -> None:
        """Store a value without running the write callbacks (the drive's own updates)."""
        slot = self.node.data_store.setdefault(index, {})
        key = (index, sub)
        known = self._values.get(key)
        if known is not None and known[0] is slot.get(sub) and type(known[1]) is type(value) and known[1] == value:
            return  # the same value stored already (most actual values of a standing axis)
        raw = self._od(index, sub).encode_raw(value)
        slot[sub] = raw
        if type(value) is int:  # an int stored is read back exactly; anything else is decoded once by _get
            self._values[key] = (raw, value)

    def _put_supported_modes(self) -> None:
        """0x6502: the modes this simulation implements. Stored raw, since the Copley EDS pins the
        object to a real Accelnet's 1005 (pp, pv, tq, hm, ip, csp, csv, cst) by its limits."""
        self.node.data_store.setdefault(cia402.SUPPORTED_DRIVE_MODES, {})[0] = \
            SUPPORTED_DRIVE_MODES.to_bytes(4, "little")

    def _quick_stop(self) -> cia402.QuickStopOption:
        return cia402.quick_stop_option(self._get(cia402.QUICK_STOP_OPTION))

    def _raw(self, index: int, sub: int) -> bytes:
        raw = self.node.data_store.get(index, {}).get(sub)
        return self.node.get_data(index, sub) if raw is None else raw

    def _get(self, index: int, sub: int = 0):
        """An object's present value (the stored one, else the EDS default).

        Decoded once per stored value: the value is kept with the very bytes object it came from,
        and every write (ours, an SDO download, an RPDO) stores a new one, so an identity check
        tells a kept value from a stale one without any bookkeeping at the writers."""
        raw = self.node.data_store.get(index, {}).get(sub)
        key = (index, sub)
        known = self._values.get(key)
        if known is not None and known[0] is raw:   # (bytes are immutable: the same object, the same value)
            return known[1]
        value = self._od(index, sub).decode_raw(self.node.get_data(index, sub) if raw is None else raw)
        if raw is None or type(raw) is bytes:
            self._values[key] = (raw, value)   # raw None: the EDS default, which never changes
        return value

    # --- public state ------------------------------------------------------------------
    @property
    def state(self) -> State:
        return self._state

    @property
    def nmt_state(self) -> str:
        return self.node.nmt.state

    @property
    def physical_counts(self) -> float:
        """Where the motor shaft really is, in counts from the power-up zero (homing does not move it)."""
        return self._x

    @property
    def position_counts(self) -> int:
        """What the drive reports in 0x6064."""
        return int(round(self._x)) + self._home_shift

    @property
    def fault_code(self) -> int:
        return self._fault_code

    def unplug(self, unplugged: bool = True) -> None:
        """Pull the drive's CAN cable: it stops answering SYNC and sending frames (the axis stands)."""
        with self._lock:
            self._unplugged = unplugged

    def jam(self, jammed: bool = True) -> None:
        """Block the axis mechanically: commanded motion builds a following error until the drive faults."""
        with self._lock:
            self._jammed = jammed

    def inject_fault(self, kind: str) -> None:
        """Trip a fault now: ``"following_error"`` (EMCY 0x8611) or ``"over_travel"`` (EMCY 0x8612)."""
        codes = {"following_error": cia402.EMCY_FOLLOWING_ERROR, "over_travel": cia402.EMCY_REFERENCE_LIMIT}
        if kind not in codes:
            raise ValueError(f"unknown fault kind {kind!r}; known: {sorted(codes)}")
        with self._lock:
            self._fault(codes[kind], kind)

    # --- NMT ---------------------------------------------------------------------------
    def _on_nmt(self, can_id, data, timestamp):
        if len(data) < 2 or data[1] not in (0, self.id):
            return
        cmd = data[0]
        with self._lock:
            if cmd in (0x81, 0x82):  # reset node / reset communication: boot up again
                self._reset(application=cmd == 0x81)
                self.node.nmt.send_command(0x81)   # INITIALISING, sends the boot-up frame
                self.node.nmt.send_command(0x80)   # PRE-OPERATIONAL
            elif cmd == 0x01:
                self._rebuild_pdos()

    def boot(self) -> None:
        """Power on: send the boot-up frame and enter PRE-OPERATIONAL."""
        self.node.nmt.send_command(0x81)
        self.node.nmt.send_command(0x80)

    def _reset(self, application: bool) -> None:
        """Back to power-up values: communication objects (0x1000-0x1FFF), and with
        ``application`` every object and the power state. The encoder keeps its count."""
        store = self.node.data_store
        for index in list(store):
            if application or 0x1000 <= index < 0x2000:
                del store[index]
        for (index, sub), value in _starting_values(self.id, self.position_counts, self.params).items():
            if application or 0x1000 <= index < 0x2000:
                self._put(index, sub, value)
        if application:
            self._put_supported_modes()
            self._state = State.SWITCH_ON_DISABLED
            self._controlword = 0
            self._demand, self._demand_v = self._x, 0.0
            self._ramp = (self._x, self._x)
        self._pending_rpdo.clear()
        self._pdo_dirty = True
        self._heartbeat_seen.clear()  # 0x1016 is back to 0: nothing watched
        self._publish_status()

    # --- SDO writes (and RPDO contents) ----------------------------------------------
    def _on_sdo_write(self, index, subindex, od, data, **_):
        with self._lock:
            if 0x1400 <= index <= 0x1BFF:
                self._check_pdo_write(index, subindex, od, data)
                self._pdo_dirty = True
            elif index == cia402.CONTROLWORD:
                self._on_controlword(od.decode_raw(data))
            elif index == cia402.MODES_OF_OPERATION:
                mode = od.decode_raw(data)  # 0: no mode; any mode 0x6502 does not advertise is refused
                if mode != 0 and mode not in cia402.supported_modes(self._get(cia402.SUPPORTED_DRIVE_MODES)):
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
                self._put(cia402.MODES_OF_OPERATION_DISPLAY, 0, mode)
                self._homing_attained = self._homing_error = False
            elif index == cia402.QUICK_STOP_OPTION:
                if od.decode_raw(data) not in cia402.QUICK_STOP_OPTIONS:  # no manufacturer-specific codes
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
            elif index == cia402.INTERPOLATION_PERIOD and subindex == 1:
                if od.decode_raw(data) == 0:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
            elif index in (heartbeat.CONSUMER_HEARTBEAT_TIME, heartbeat.ERROR_BEHAVIOUR,
                           heartbeat.ABORT_CONNECTION_OPTION):
                self._on_heartbeat_object(index, subindex, od.decode_raw(data))

    def _check_pdo_write(self, index, subindex, od, data):
        """Refuse a mapping the drive could not carry (CiA 301 abort codes)."""
        if not (0x1600 <= index <= 0x17FF or 0x1A00 <= index <= 0x1BFF):
            return
        value = od.decode_raw(data)
        if subindex == 0:
            total = 0
            for sub in range(1, value + 1):
                entry = self._get(index, sub)
                total += entry & 0xFF
            if total > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
            return
        obj_index, obj_sub, nbits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        if obj_index == 0:
            return
        try:
            obj = self._od(obj_index, obj_sub)
        except KeyError:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE) from None
        if not obj.pdo_mappable or nbits != len(obj):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    # --- CiA 402 state machine ---------------------------------------------------------
    def _mode(self) -> int:
        return self._get(cia402.MODES_OF_OPERATION_DISPLAY)

    def _on_controlword(self, cw: int) -> None:
        previous, self._controlword = self._controlword, cw
        if cw == previous:
            return  # the same word every cycle: no command, no edge
        command = cia402.decode_command(cw, previous)
        option = self._get(cia402.QUICK_STOP_OPTION)
        transition = cia402.transition_for(self._state, command, quick_stop_option=option)
        if transition is not None:
            self._take_transition(transition)
            if transition.number == 3 and command is Command.ENABLE_OPERATION:
                self._take_transition(cia402.transition_for(self._state, command))  # 3 then 4
        mode = self._mode()
        rising4 = bool(cw & cia402.CW_NEW_SETPOINT) and not previous & cia402.CW_NEW_SETPOINT
        if not cw & cia402.CW_NEW_SETPOINT:
            self._setpoint_ack = False
        if self._state is State.OPERATION_ENABLED and rising4:
            if mode == cia402.MODE_PROFILE_POSITION:
                target = float(self._get(cia402.TARGET_POSITION) - self._home_shift)
                if cw & cia402.CW_CHANGE_SET_IMMEDIATELY or self._pp_target is None:
                    self._pp_target = target
                else:
                    self._pp_next = target
                self._setpoint_ack = True
            elif mode == cia402.MODE_HOMING:
                self._home()
        self._publish_status()
        self._send_tpdos(sync=False)

    def _take_transition(self, t: cia402.Transition | None) -> None:
        if t is None:
            return
        log.debug("node %d: transition %d %s -> %s", self.id, t.number, t.source.label, t.target.label)
        self._state = t.target
        if t.number == 11:  # quick-stop ramp starts from where the axis is and how fast it moves
            self._demand, self._demand_v = self._x, self._v
            option = self._quick_stop()
            if option.ramp is cia402.Ramp.COAST:  # option code 0: drive function off at once, stop done: 12
                self._take_transition(cia402.automatic_transition(
                    self._state, quick_stop_done=True, quick_stop_option=option.code))
        if t.number in (4, 16):  # power stage on: hold where the axis is, then follow targets
            self._demand, self._demand_v = self._x, 0.0
            target = float(self._get(cia402.TARGET_POSITION) - self._home_shift)
            self._ramp = (self._x, target if self._mode() == cia402.MODE_CSP else self._x)
            self._pp_target = self._pp_next = None
        if t.number == 15:
            self._fault_code = 0
            self.fault_kind = ""
            self._put(0x1001, 0, 0)
            self.node.emcy.reset()
            self.frames_sent += 1

    def _fault(self, code: int, kind: str) -> None:
        if self._state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        log.info("node %d: fault %s (EMCY 0x%04X)", self.id, kind, code)
        self._fault_code = code
        self.fault_kind = kind
        self._state = State.FAULT_REACTION_ACTIVE  # transition 13
        self._demand, self._demand_v = self._x, self._v
        history = [self._get(0x1003, s) for s in range(1, 8)]
        for s, value in enumerate([code] + history[:6], start=1):
            self._put(0x1003, s, value)
        self._put(0x1003, 0, min(7, self._get(0x1003, 0) + 1))
        self._put(0x1001, 0, 0x21)  # generic + device-profile error
        if self.node.nmt.state in ("OPERATIONAL", "PRE-OPERATIONAL"):
            self.node.emcy.send(code, 0x21)
            self.frames_sent += 1
        self._publish_status()
        self._send_tpdos(sync=False)

    # --- heartbeat consumer and communication-loss reaction (bridges.heartbeat) ------------
    def _on_heartbeat_object(self, index: int, sub: int, value: int) -> None:
        if index == heartbeat.ERROR_BEHAVIOUR and sub == 1 and not 0 <= value <= 2:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == heartbeat.ABORT_CONNECTION_OPTION and value > 3:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == heartbeat.CONSUMER_HEARTBEAT_TIME and sub >= 1:
            producer = (value >> 16) & 0xFF
            if producer and value & 0xFFFF and producer not in self._heartbeat_subscribed:
                self.network.subscribe(0x700 + producer, self._on_consumed_heartbeat)
                self._heartbeat_subscribed.add(producer)
            self._heartbeat_seen.pop(producer, None)  # CiA 301: watching starts at its next heartbeat

    def _on_consumed_heartbeat(self, can_id, data, timestamp) -> None:
        with self._lock:
            self._heartbeat_seen[can_id - 0x700] = time.monotonic()

    def _consumers(self) -> list[tuple[int, float]]:
        """(producer node, consumer time s) of every active 0x1016 entry."""
        if heartbeat.CONSUMER_HEARTBEAT_TIME not in self.node.object_dictionary:
            return []
        out = []
        for sub in range(1, self._get(heartbeat.CONSUMER_HEARTBEAT_TIME, 0) + 1):
            value = self._get(heartbeat.CONSUMER_HEARTBEAT_TIME, sub)
            if (value >> 16) & 0xFF and value & 0xFFFF:
                out.append(((value >> 16) & 0xFF, (value & 0xFFFF) * 1e-3))
        return out

    def check_communication(self, now: float | None = None) -> None:
        """Heartbeat consumer: a watched producer silent for its consumer time is a communication
        error; the drive reacts as 0x1029:1 and 0x6007 say (call every few ms)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            for producer, limit in self._consumers():
                seen = self._heartbeat_seen.get(producer)
                if seen is not None and now - seen > limit:
                    del self._heartbeat_seen[producer]  # watched again from its next heartbeat
                    self._communication_lost_reaction(producer, now - seen)

    def _communication_lost_reaction(self, producer: int, silent_s: float) -> None:
        option = self._get(heartbeat.ABORT_CONNECTION_OPTION) if (
            heartbeat.ABORT_CONNECTION_OPTION in self.node.object_dictionary) else 0
        self.communication_lost = f"node {producer} heartbeat silent for {silent_s:.3f} s, 0x6007 = {option}"
        log.info("node %d: %s", self.id, self.communication_lost)
        if self.node.nmt.state in ("OPERATIONAL", "PRE-OPERATIONAL"):
            self.node.emcy.send(heartbeat.EMCY_HEARTBEAT, 0x11)  # communication + generic error
            self.frames_sent += 1
        # CiA 402 0x6007: the state machine's own commands (the same entry points as the controlword's)
        if option == 1:
            self._fault(heartbeat.EMCY_HEARTBEAT, "heartbeat_lost")
        elif option in (2, 3):
            command = Command.DISABLE_VOLTAGE if option == 2 else Command.QUICK_STOP
            self._take_transition(cia402.transition_for(self._state, command))
        behaviour = self._get(heartbeat.ERROR_BEHAVIOUR, 1) if (
            heartbeat.ERROR_BEHAVIOUR in self.node.object_dictionary) else 1
        if behaviour == 0 and self.node.nmt.state == "OPERATIONAL":
            self.node.nmt.state = "PRE-OPERATIONAL"
        elif behaviour == 2:
            self.node.nmt.state = "STOPPED"
        self._publish_status()

    def free_run(self, now: float | None = None) -> None:
        """Run the servo on when the SYNCs stopped (a real drive's clock does not wait for the master):
        integrate the axis up to ``now`` if the expected SYNC is more than one period overdue."""
        now = time.monotonic() if now is None else now
        with self._lock:
            period = self._interpolation_period()
            if self._t_phys is None:
                self._t_phys = now
                return
            if now - self._t_phys < period:
                return
            dt = min(now - self._t_phys, self.params.max_gap_s)
            self._t_phys = now
            if self._mode() == cia402.MODE_CSP:
                self._ramp = (self._ramp[1], self._ramp[1])  # no new target: hold the last one
            self._advance(dt, period)
            self._publish_status()

    def _home(self) -> None:
        method = self._get(cia402.HOMING_METHOD)
        if method != cia402.HOMING_ON_CURRENT_POSITION:
            self._homing_error = True
            return
        # the current position is the home position: 0x6064 shows the home offset from now on
        self._home_shift = self._get(cia402.HOME_OFFSET) - int(round(self._x))
        self._demand, self._demand_v = self._x, 0.0
        self._ramp = (self._x, self._x)
        self._homing_attained, self._homing_error = True, False

    # --- process data ------------------------------------------------------------------
    def _rebuild_pdos(self) -> None:
        for cob in self._rpdo_subscribed:
            try:
                self.network.unsubscribe(cob, self._on_rpdo)
            except (KeyError, ValueError):
                pass
        self._rpdo_subscribed = []
        self._rpdos = self._read_pdos(0x1400, 0x1600)
        self._tpdos = self._read_pdos(0x1800, 0x1A00)
        for pdo in self._rpdos:
            self.network.subscribe(pdo.cob_id, self._on_rpdo)
            self._rpdo_subscribed.append(pdo.cob_id)
        self._tpdo_last.clear()
        self._pdo_dirty = False

    def _read_pdos(self, comm_base: int, map_base: int) -> list[_Pdo]:
        out = []
        for n in range(512):
            if comm_base + n not in self.node.object_dictionary:
                break
            cob = self._get(comm_base + n, 1)
            if cob & PDO_INVALID:
                continue
            entries = []
            for sub in range(1, self._get(map_base + n, 0) + 1):
                value = self._get(map_base + n, sub)
                index, obj_sub, nbits = value >> 16, (value >> 8) & 0xFF, value & 0xFF
                if index:
                    entries.append((index, obj_sub, nbits, self._od(index, obj_sub)))
            out.append(_Pdo(cob & 0x7FF, self._get(comm_base + n, 2), entries))
        return out

    def _on_rpdo(self, can_id, data, timestamp):
        if self.node.nmt.state != "OPERATIONAL":
            return
        with self._lock:
            for pdo in self._rpdos:
                if pdo.cob_id == can_id:
                    if pdo.trans_type <= 240:
                        self._pending_rpdo[can_id] = bytes(data)  # applied at the next SYNC
                    else:
                        self._apply_rpdo(pdo, bytes(data))

    def _apply_rpdo(self, pdo: _Pdo, data: bytes) -> None:
        """Write the mapped objects, the controlword last: it acts on the values beside it (a new set-point)."""
        offset, writes = 0, []
        for index, sub, nbits, obj in pdo.entries:
            raw = data[offset // 8: (offset + nbits) // 8]
            offset += nbits
            if len(raw) * 8 != nbits:
                return  # a short frame is ignored
            writes.append((index, sub, raw))
        writes.sort(key=lambda w: w[0] == cia402.CONTROLWORD)
        for index, sub, raw in writes:
            self.node.set_data(index, sub, raw)  # runs _on_sdo_write, as a real drive would

    def _send_tpdos(self, sync: bool) -> None:
        """Synchronous TPDOs (types 1-240) at their SYNC; the others (0, 254, 255) when their content changed."""
        if self.node.nmt.state != "OPERATIONAL" or self._pdo_dirty:
            return
        for pdo in self._tpdos:
            cyclic = 1 <= pdo.trans_type <= 240
            if cyclic and not sync or pdo.trans_type == 0 and not sync:
                continue
            payload = b"".join(self._raw(i, s) for i, s, _, _ in pdo.entries)
            if cyclic:
                due = self._sync_count % pdo.trans_type == 0
            else:
                due = self._tpdo_last.get(pdo.cob_id) != payload
            if due:
                self._tpdo_last[pdo.cob_id] = payload
                self.network.send_message(pdo.cob_id, payload)
                self.frames_sent += 1

    def on_sync(self, now: float | None = None) -> None:
        """SYNC: send the TPDOs sampled now, then latch the RPDOs and advance the axis (see sync_advance)."""
        self.sync_sample()
        self.sync_advance(now)

    def sync_sample(self) -> None:
        """First half of a SYNC: the synchronous TPDOs, with the state sampled at this SYNC.

        The axis was integrated up to the expected time of this SYNC at the previous
        one, so the drive answers at once, as a real drive does, whatever the host
        is busy with; :meth:`sync_advance` makes the integrated time match the real one.
        """
        with self._lock:
            if self.node.nmt.state != "OPERATIONAL" or self._unplugged:
                return
            if self._pdo_dirty:
                self._rebuild_pdos()
            self._sync_count += 1
            self._send_tpdos(sync=True)

    def sync_advance(self, now: float | None = None) -> None:
        """Second half of a SYNC: apply synchronous RPDOs, integrate the axis to the next SYNC, sample."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if self.node.nmt.state != "OPERATIONAL" or self._unplugged:
                self._t_phys = None
                return
            period = self._interpolation_period()
            pending, self._pending_rpdo = self._pending_rpdo, {}
            for pdo in self._rpdos:
                if pdo.cob_id in pending:
                    self._apply_rpdo(pdo, pending[pdo.cob_id])
            if self._mode() == cia402.MODE_CSP and self._state is State.OPERATION_ENABLED:
                target = float(self._get(cia402.TARGET_POSITION) - self._home_shift)
                self._ramp = (self._ramp[1], target)
            # integrate to the expected next SYNC; a late or early SYNC is made up here next time
            t_next = now + period
            dt = period if self._t_phys is None else min(max(t_next - self._t_phys, 0.0), self.params.max_gap_s)
            self._t_phys = t_next
            self._advance(dt, period)
            self._publish_status()
            self._send_tpdos(sync=False)  # event-driven TPDOs whose content changed

    def _interpolation_period(self) -> float:
        value = self._get(cia402.INTERPOLATION_PERIOD, 1)
        exponent = self._get(cia402.INTERPOLATION_PERIOD, 2)
        return max(value, 1) * 10.0 ** exponent

    # --- the axis ----------------------------------------------------------------------
    def _advance(self, dt: float, period: float) -> None:
        p = self.params
        steps = max(1, int(math.ceil(dt / p.substep_s)))
        h = dt / steps
        # the drive's parameters, read once per SYNC (they change only by SDO)
        qs_decel = max(self._get(cia402.QUICK_STOP_DECELERATION) * ACCEL_UNIT, 1.0)
        vmax = min(p.max_velocity_counts_s, self._get(VELOCITY_LIMIT) * VELOCITY_UNIT or p.max_velocity_counts_s)
        amax = min(p.max_accel_counts_s2, self._get(ACCEL_LIMIT) * ACCEL_UNIT or p.max_accel_counts_s2)
        limits = (self._get(TRACKING_ERROR_DISTANCE), self._get(cia402.SOFTWARE_POSITION_LIMIT, 1),
                  self._get(cia402.SOFTWARE_POSITION_LIMIT, 2))
        mode = self._mode()
        profile = (self._profile_limits(vmax, amax) if mode == cia402.MODE_PROFILE_POSITION else None)
        option = self._quick_stop()
        stop_decel = {cia402.Ramp.SLOW_DOWN: self._profile_limits(vmax, amax)[2],
                      cia402.Ramp.QUICK_STOP: qs_decel}.get(option.ramp, amax)  # current/voltage limit: amax
        for k in range(steps):
            powered = self._state in cia402.POWERED
            if not powered:
                self._coast(h)
                if self._v == 0.0:
                    break
                continue
            if self._state is State.QUICK_STOP_ACTIVE:
                self._stop_demand(h, stop_decel)
            elif self._state is State.FAULT_REACTION_ACTIVE:
                self._stop_demand(h, qs_decel)
            elif mode == cia402.MODE_CSP:
                # linear interpolation of the last two SYNC targets over the interpolation period
                a, b = self._ramp
                rate = (b - a) / period
                new = self._demand + rate * h
                if (rate > 0 and new >= b) or (rate < 0 and new <= b) or rate == 0:
                    new, rate = b, 0.0
                self._demand, self._demand_v = new, rate
            elif mode == cia402.MODE_PROFILE_POSITION:
                self._profile_demand(h, *profile)
            else:
                self._demand_v = 0.0
            # position loop with velocity feed-forward, limited in velocity and acceleration
            v_cmd = self._demand_v + p.kp_1_s * (self._demand - self._x)
            v_cmd = max(-vmax, min(vmax, v_cmd))
            dv = max(-amax * h, min(amax * h, v_cmd - self._v))
            self._v = 0.0 if self._jammed else self._v + dv
            self._x += self._v * h
            self._check_limits(*limits)
            if self._state is State.FAULT:
                break
        if self._state is State.QUICK_STOP_ACTIVE and (
                option.ramp is cia402.Ramp.COAST or self._demand_v == 0.0 and abs(self._v) < 1.0):
            self._take_transition(cia402.automatic_transition(
                self._state, quick_stop_done=True, quick_stop_option=option.code))
        if self._state is State.FAULT_REACTION_ACTIVE and self._demand_v == 0.0 and abs(self._v) < 1.0:
            self._take_transition(cia402.automatic_transition(self._state))  # 14
            self._v = 0.0

    def _profile_limits(self, vmax: float, amax: float) -> tuple[float, float, float]:
        """Profile velocity, acceleration, deceleration (counts/s, counts/s^2) from 0x6081/0x6083/0x6084."""
        pv = self._get(cia402.PROFILE_VELOCITY) * VELOCITY_UNIT or vmax
        acc = self._get(cia402.PROFILE_ACCELERATION) * ACCEL_UNIT or amax
        dec = self._get(cia402.PROFILE_DECELERATION) * ACCEL_UNIT or acc
        return min(pv, vmax), acc, dec

    def _coast(self, h: float) -> None:
        """Power stage off: no torque, friction slows the axis; the demand follows it."""
        step = self.params.coast_decel_counts_s2 * h
        v = 0.0 if self._jammed or abs(self._v) <= step else self._v - math.copysign(step, self._v)
        self._x += 0.5 * (self._v + v) * h
        self._v = v
        self._demand, self._demand_v = self._x, 0.0
        self._ramp = (self._x, self._x)

    def _stop_demand(self, h: float, decel: float) -> None:
        v = self._demand_v
        step = decel * h
        v = 0.0 if abs(v) <= step else v - math.copysign(step, v)
        self._demand_v = v
        self._demand += v * h

    def _profile_demand(self, h: float, pv: float, acc: float, dec: float) -> None:
        target = self._pp_target
        if target is None:
            self._demand_v = 0.0
            return
        dist = target - self._demand
        v = self._demand_v
        v_des = math.copysign(min(pv, math.sqrt(2.0 * dec * abs(dist))), dist) if dist else 0.0
        limit = (acc if abs(v_des) > abs(v) and v_des * v >= 0 else dec) * h
        v += max(-limit, min(limit, v_des - v))
        new = self._demand + v * h
        if (dist > 0 and new >= target) or (dist < 0 and new <= target) or dist == 0:
            new, v = target, 0.0
            if self._pp_next is not None:
                self._pp_target, self._pp_next = self._pp_next, None
        self._demand, self._demand_v = new, v

    def _check_limits(self, tracking: int, lo: int, hi: int) -> None:
        error = self._demand - self._x
        if abs(error) > tracking > 0:
            self._fault(cia402.EMCY_FOLLOWING_ERROR, "following_error")
            return
        if lo < hi:
            pos = self._x + self._home_shift
            if (pos > hi and self._v > 0) or (pos < lo and self._v < 0):
                self._fault(cia402.EMCY_REFERENCE_LIMIT, "over_travel")

    def _publish_status(self) -> None:
        """Refresh the objects the drive reports (statusword, actual values)."""
        mode = self._mode()
        error = self._demand - self._x
        bit12 = bit13 = False
        reached = False
        window = self._get(0x6067)
        if mode == cia402.MODE_PROFILE_POSITION:
            bit12 = self._setpoint_ack
            bit13 = abs(error) > self._get(cia402.FOLLOWING_ERROR_WINDOW)
            reached = self._pp_target is None or (self._demand == self._pp_target and abs(error) <= window)
        elif mode == cia402.MODE_CSP:
            bit12 = self._state is State.OPERATION_ENABLED  # drive follows the command value
            bit13 = abs(error) > self._get(cia402.FOLLOWING_ERROR_WINDOW)
            reached = abs(error) <= window and self._demand_v == 0.0
        elif mode == cia402.MODE_HOMING:
            bit12, bit13, reached = self._homing_attained, self._homing_error, self._homing_attained
        word = cia402.encode_statusword(self._state, target_reached=reached, warning=bit13,
                                        mode_bit12=bit12, mode_bit13=bit13)
        self._put(cia402.STATUSWORD, 0, word)
        pos = int(round(self._x)) + self._home_shift
        self._put(cia402.POSITION_ACTUAL, 0, pos)
        self._put(0x6063, 0, pos)
        self._put(cia402.POSITION_DEMAND, 0, int(round(self._demand)) + self._home_shift)
        self._put(0x60FC, 0, int(round(self._demand)) + self._home_shift)
        vel = int(round(self._v / VELOCITY_UNIT))
        self._put(cia402.VELOCITY_ACTUAL, 0, vel)
        self._put(0x6069, 0, vel)
        self._put(0x606B, 0, int(round(self._demand_v / VELOCITY_UNIT)))
        self._put(cia402.FOLLOWING_ERROR_ACTUAL, 0, int(round(error)))


class SimDriveBus:
    """The simulated drives of one robot, on their own bus instance of a virtual channel.

    Parameters
    ----------
    channel : str
        python-can ``virtual`` channel shared with the master.
    node_ids : sequence of int
        One drive per id.
    position_counts : sequence of int
        Encoder count of each drive at power-up.
    params : ServoParams, optional
    """

    def __init__(self, channel: str, node_ids, position_counts, params: ServoParams | None = None,
                 interface: str = "virtual", heartbeat_objects: bool = True):
        self.channel = channel
        self.network = canopen.Network()
        self.network.NOTIFIER_SHUTDOWN_TIMEOUT = 2.0
        self.network.NOTIFIER_CYCLE = 0.1  # idle wake-up of the receive thread; bounds close() time
        extra = {"receive_own_messages": False} if interface == "virtual" else {}
        self.network.connect(interface=interface, channel=channel, **extra)
        if interface == "remote":  # periodic frames (the heartbeats) from a thread here, not the server:
            bus = self.network.bus  # they must stop when this process dies or stalls, as a drive's would
            bus._send_periodic_internal = functools.partial(can.BusABC._send_periodic_internal, bus)
        self.drives: dict[int, SimDrive] = {}
        for nid, counts in zip(node_ids, position_counts):
            self.drives[nid] = SimDrive(self.network, nid, int(counts), params, heartbeat_objects=heartbeat_objects)
        self.network.subscribe(0x80, self._on_sync)
        self.sync_hooks = []
        self._polling = False
        for drive in self.drives.values():
            drive.boot()

    def _on_sync(self, can_id, data, timestamp):
        now = time.monotonic()
        for drive in self.drives.values():  # the TPDOs first, as one burst, as real drives answer ...
            drive.sync_sample()
        for drive in self.drives.values():  # ... then every drive's servo runs on to the next SYNC
            drive.sync_advance(now)
        for hook in self.sync_hooks:
            hook(now)

    def start_polling(self) -> None:
        """Answer frames only when :meth:`poll` is called (by the master's cycle, after each SYNC),
        instead of in a receive thread: the drives then answer a SYNC at once, whatever else the
        host is doing. Call after the master's start-up (its SDO transfers need the thread)."""
        if self.network.notifier is not None and not self._polling:
            self.network.notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)
            self._polling = True

    def poll(self) -> None:
        """Handle every frame waiting on the drives' side of the bus (RPDOs, SYNC, NMT, SDO)."""
        for _ in range(1000):
            msg = self.network.bus.recv(0.0)
            if msg is None:
                break
            if not (msg.is_error_frame or msg.is_remote_frame):
                self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        self.check_communication()

    def check_communication(self, now: float | None = None) -> None:
        """Every drive's heartbeat consumer (see :meth:`SimDrive.check_communication`)."""
        now = time.monotonic() if now is None else now
        for drive in self.drives.values():
            drive.check_communication(now)

    def run_alone(self, now: float | None = None) -> None:
        """What the drives do between frames: heartbeat consumers, and the servo when SYNCs stopped."""
        now = time.monotonic() if now is None else now
        for drive in self.drives.values():
            drive.check_communication(now)
            drive.free_run(now)

    def __getitem__(self, node_id: int) -> SimDrive:
        return self.drives[node_id]

    def physical_counts(self) -> list[float]:
        """The true shaft position of every drive, in node order given at construction."""
        return [d.physical_counts for d in self.drives.values()]

    def close(self) -> None:
        try:
            self.network.disconnect()
        except can.CanError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


__all__ = ["SimDrive", "SimDriveBus", "ServoParams", "EDS_PATH", "MODES", "SUPPORTED_DRIVE_MODES"]
