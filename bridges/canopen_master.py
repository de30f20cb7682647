"""The CANopen master for the six slide drives, on ``canopen`` over python-can.

The same code runs on a Kvaser Leaf (the paper's adapter), SocketCAN, PEAK or
python-can's ``virtual`` interface; :class:`CanBusConfig` picks one.

Start-up (:meth:`DriveMaster.start`), per drive: NMT reset communication and
wait for the boot-up; SDO checks (device type CiA 402; the configured mode must
be one 0x6502 advertises, else :class:`DriveError`) and configuration (mode of
operation, interpolation period 0x60C2 = SYNC period, quick-stop option code
0x605A, 6 by default: quick-stop ramp, then hold in QUICK_STOP_ACTIVE,
decelerations, following-error window and fault distance, software position
limits, profile velocity); PDO mapping
(RPDO1 = controlword + target position, TPDO1 = statusword + position actual,
TPDO2 = velocity actual + following error, all synchronous, every other PDO
switched off); NMT start.

Each cycle the caller sends the RPDOs (:meth:`DriveMaster.send_rpdos`), a SYNC
(:meth:`DriveMaster.sync`) and waits for the TPDOs of that SYNC
(:meth:`DriveMaster.wait_tpdos`). The CiA 402 state of every drive is walked
towards a *goal* (enabled, quick-stopped, disabled) one controlword per cycle
with :func:`bridges.cia402.next_command`; while a drive is not enabled its
target is its actual position, so enabling never jumps. Back from a quick stop
the walk follows the option code written: 16 (enable operation) from
QUICK_STOP_ACTIVE for codes 5-8; for 0-4 the master keeps the quick stop
command until the drive has ended its stop in SWITCH_ON_DISABLED by itself
(12), then walks 2, 3, 4.

Units: slide metres <-> encoder counts with ``counts_per_m``, ``zero_counts``
and ``direction`` of :class:`tse_fb.geometry.Actuators` (:class:`Units`).
"""
from __future__ import annotations

import dataclasses
import enum
import logging
import struct
import threading
import time
from pathlib import Path
from typing import Sequence

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError, SdoArray, SdoCommunicationError, SdoRecord

from tse_fb.geometry import Actuators

from . import cia402, heartbeat
from .accelnet import EDS_PATH, TRACKING_ERROR_DISTANCE
from .cia402 import Command, State

log = logging.getLogger(__name__)

CIA402_DEVICE_TYPE = 0x0192  # low 16 bits of 0x1000 for a CiA 402 drive

# The PDO layouts _map_pdos writes into the drives (little-endian, CiA 301).
_RPDO1 = struct.Struct("<Hi")  # controlword 0x6040, target position 0x607A
_TPDO1 = struct.Struct("<Hi")  # statusword 0x6041, position actual 0x6064
_TPDO2 = struct.Struct("<ii")  # velocity actual 0x606C, following error actual 0x60F4


class DriveError(RuntimeError):
    """A drive did not answer or refused its configuration (names the node and the object)."""


class BusOpenError(DriveError):
    """The CAN adapter could not be opened (names the interface, the channel and the cause)."""


class _Collect(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


@dataclasses.dataclass(frozen=True)
class CanBusConfig:
    """Which CAN adapter: any python-can interface."""

    interface: str = "virtual"   # "kvaser", "socketcan", "pcan", "virtual", ...
    channel: str | int = "tse-fb"
    bitrate: int = 1_000_000

    def open(self) -> can.BusABC:
        kwargs = {"interface": self.interface, "channel": self.channel}
        if self.interface == "virtual":
            kwargs["receive_own_messages"] = False
        else:
            kwargs["bitrate"] = self.bitrate
        # python-can warns through logging when an adapter's library is missing (e.g. "Kvaser canlib is
        # unavailable") and then fails with an internal NameError: fold both into one line
        can_log = logging.getLogger("can")
        collect, propagate = _Collect(), can_log.propagate
        can_log.addHandler(collect)
        can_log.propagate = False
        try:
            return can.Bus(**kwargs)
        except Exception as exc:  # noqa: BLE001 - adapters fail in many ways
            raise BusOpenError(self._why(exc, collect.messages)) from None
        finally:
            can_log.removeHandler(collect)
            can_log.propagate = propagate

    def _why(self, exc: Exception, warnings: list[str]) -> str:
        what = f"cannot open CAN interface {self.interface!r} channel {self.channel!r}"
        cause = f"{type(exc).__name__}: {exc}"
        if self.interface not in can.interfaces.VALID_INTERFACES:
            return (f"{what}: python-can has no such interface (known: "
                    f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))})")
        said = "; ".join(dict.fromkeys(w.strip().rstrip(".") for w in warnings if w.strip()))
        if isinstance(exc, (NameError, ImportError, AttributeError, can.CanInterfaceNotImplementedError)):
            return (f"{what}: its driver library is not installed on this PC"
                    f"{' (' + said + ')' if said else ''}; python-can said {cause}")
        return f"{what}: {cause}{' (' + said + ')' if said else ''}"


class Units:
    """Slide metres <-> drive counts, per actuator in q order (sA1, sB1, ..., sB3).

    ``counts = zero_counts + direction * counts_per_m * q``; velocities in the
    drive's velocity unit (``velocity_unit_counts_s`` counts/s per unit, 0.1 on
    an Accelnet), accelerations in ``accel_unit_counts_s2``.
    """

    def __init__(self, actuators: Actuators, velocity_unit_counts_s: float = 0.1,
                 accel_unit_counts_s2: float = 10.0):
        self.counts_per_m = np.asarray(actuators.counts_per_m, dtype=float)
        self.zero_counts = np.asarray(actuators.zero_counts, dtype=float)
        self.direction = np.asarray(actuators.direction, dtype=float)
        self.velocity_unit = float(velocity_unit_counts_s)
        self.accel_unit = float(accel_unit_counts_s2)

    def q_to_counts(self, q_m) -> np.ndarray:
        """Slide positions (..., 6) in m -> int64 encoder counts (..., 6)."""
        q = np.asarray(q_m, dtype=float)
        return np.rint(self.zero_counts + self.direction * self.counts_per_m * q).astype(np.int64)

    def counts_to_q(self, counts) -> np.ndarray:
        """Encoder counts (..., 6) -> slide positions in m (..., 6)."""
        c = np.asarray(counts, dtype=float)
        return (c - self.zero_counts) * self.direction / self.counts_per_m

    def velocity_to_m_s(self, vel_units) -> np.ndarray:
        """Drive velocity (0x606C, drive units) -> slide velocity in m/s."""
        return np.asarray(vel_units, dtype=float) * self.velocity_unit * self.direction / self.counts_per_m

    def speed_to_units(self, speed_m_s: float, i: int) -> int:
        """A slide speed (m/s, >= 0) -> the drive's velocity unit for actuator ``i``."""
        return int(round(abs(speed_m_s) * self.counts_per_m[i] / self.velocity_unit))

    def accel_to_units(self, accel_m_s2: float, i: int) -> int:
        return int(round(abs(accel_m_s2) * self.counts_per_m[i] / self.accel_unit))

    def length_to_counts(self, length_m: float, i: int) -> int:
        return int(round(abs(length_m) * self.counts_per_m[i]))


class Goal(enum.Enum):
    """Where the master walks a drive's CiA 402 state machine."""

    ENABLED = "enabled"          # OPERATION_ENABLED, following targets
    QUICK_STOPPED = "quick_stop"  # quick stop; then QUICK_STOP_ACTIVE (option 5-8) or SWITCH_ON_DISABLED (0-4)
    DISABLED = "disabled"        # power stage off (READY_TO_SWITCH_ON)


@dataclasses.dataclass
class DriveReading:
    """What one drive last reported (TPDO1/TPDO2 and EMCY), in drive units."""

    node_id: int
    statusword: int | None = None
    position_counts: int = 0
    velocity_units: int = 0
    following_error_counts: int = 0
    tpdo_monotonic: float = 0.0   # host time TPDO1 arrived
    tpdo_sync: int = -1           # SYNC count TPDO1 belongs to
    fault_code: int = 0           # last active EMCY code (0: none)

    @property
    def state(self) -> State | None:
        return None if self.statusword is None else cia402.decode_state(self.statusword)


_MODES = {"csp": cia402.MODE_CSP, "pp": cia402.MODE_PROFILE_POSITION}  # MasterSettings.mode -> 0x6060


@dataclasses.dataclass(frozen=True)
class MasterSettings:
    """Drive parameters written at start-up, in SI units (converted per actuator)."""

    mode: str = "csp"                       # "csp" (mode 8) or "pp" (mode 1)
    sync_period_s: float = 0.01             # SYNC and interpolation period
    max_speed_m_s: float = 0.02             # PP profile velocity
    accel_m_s2: float = 0.5                 # PP profile acceleration / deceleration
    quick_stop_decel_m_s2: float = 1.0      # 0x6085
    quick_stop_option: int = 6              # 0x605A (CiA 402-2, 0-8): 6 = quick-stop ramp 0x6085, then hold
    following_error_warning_m: float = 0.001  # 0x6065 (statusword bit 13)
    following_error_fault_m: float = 0.003    # 0x2120 (Copley tracking error -> fault)
    soft_limits_m: tuple[float, float] | None = None  # 0x607D in slide metres, None: leave the drive's
    boot_timeout_s: float = 2.0
    tpdo_timeout_s: float = 0.004           # wait for a cycle's TPDOs
    master_node_id: int = 127               # the master's own node id (its heartbeat COB-ID 0x700 + id)
    master_heartbeat_s: float = 0.0         # master heartbeat period; drives quick-stop after 3 missed; 0: off
    drive_heartbeat_s: float = 0.0          # drives' heartbeat period 0x1017; lost after 3 missed; 0: off

    def __post_init__(self):
        if self.mode not in _MODES:
            raise ValueError(f"MasterSettings.mode must be one of {sorted(_MODES)}, got {self.mode!r}")
        try:
            cia402.quick_stop_option(self.quick_stop_option)
        except ValueError as exc:
            raise ValueError(f"MasterSettings.quick_stop_option: {exc}") from None


class DriveMaster:
    """The CANopen master of one robot's drives.

    Parameters
    ----------
    bus_config : CanBusConfig
    actuators : tse_fb.geometry.Actuators
        Node ids (q order) and count conversions.
    settings : MasterSettings
    eds : path
        The drives' EDS (the Copley Accelnet file by default).
    velocity_unit_counts_s, accel_unit_counts_s2 : float
        The drives' velocity and acceleration units.
    """

    STANDSTILL_M_S = 1e-4  # slide speed below which a quick-stopped drive counts as stopped (re-enable, 16)

    def __init__(self, bus_config: CanBusConfig, actuators: Actuators, settings: MasterSettings,
                 eds: str | Path | None = None, velocity_unit_counts_s: float = 0.1,
                 accel_unit_counts_s2: float = 10.0):
        self.bus_config = bus_config
        self.settings = settings
        self.units = Units(actuators, velocity_unit_counts_s, accel_unit_counts_s2)
        self.node_ids = tuple(actuators.node_ids)
        self.eds = Path(eds) if eds is not None else EDS_PATH
        self.network = canopen.Network()
        self.network.NOTIFIER_SHUTDOWN_TIMEOUT = 2.0
        self.network.NOTIFIER_CYCLE = 0.1  # idle wake-up of the receive thread; bounds close() time
        self.nodes: dict[int, canopen.RemoteNode] = {}
        self.readings = {nid: DriveReading(nid) for nid in self.node_ids}
        self.mode = _MODES[settings.mode]
        self.goal = Goal.ENABLED
        self.reset_faults = False
        self.sync_count = 0
        self._tpdo_fresh = 0  # drives whose TPDO1 of the present SYNC arrived
        self._polling = False
        self._last_rpdos: list = []  # (node, controlword, target) of the last RPDO burst
        self.sync_hooks: list = []  # called after each SYNC (the simulated drives' bus, when polled)
        self._cw = {nid: 0 for nid in self.node_ids}
        self._target_counts = {nid: 0 for nid in self.node_ids}
        self._pp_sent = {nid: None for nid in self.node_ids}  # last target handed over in PP
        self._lock = threading.Lock()
        self._tpdo_cond = threading.Condition(self._lock)
        self._rpdo_lock = threading.Lock()
        self._connected = False
        self.rpdo_sent_ns = 0  # host clock of the last RPDO burst (for latency measurement)
        self._heartbeat_due = 0.0  # monotonic time the master's next heartbeat is due
        self.heartbeat_seen: dict[int, float] = {}  # node -> monotonic time of its last heartbeat
        self.heartbeat_state: dict[int, int] = {}   # node -> NMT state byte of its last heartbeat
        self._heartbeat_since: float | None = None  # monotonic time heartbeats are watched from (start)
        self._heartbeat_operational: set[int] = set()  # drives whose heartbeat said OPERATIONAL since start

    # --- connection --------------------------------------------------------------------
    def connect(self) -> "DriveMaster":
        bus = self.bus_config.open()
        self.network.bus = bus
        self.network.connect()
        self._connected = True
        for nid in self.node_ids:
            node = canopen.RemoteNode(nid, canopen.import_od(str(self.eds), nid))
            node.sdo.RESPONSE_TIMEOUT = 0.5
            self.network.add_node(node)
            node.emcy.add_callback(lambda entry, nid=nid: self._on_emcy(nid, entry))
            self.network.subscribe(0x700 + nid, self._on_heartbeat)
            self.nodes[nid] = node
        return self

    def close(self) -> None:
        if not self._connected:
            return
        self._connected = False
        try:
            self.network.disconnect()
        except (can.CanError, RuntimeError) as exc:
            log.warning("closing the CAN bus: %s", exc)

    def __enter__(self):
        return self.connect()

    def __exit__(self, *exc):
        self.close()

    # --- start-up ----------------------------------------------------------------------
    def start(self) -> None:
        """NMT reset communication, SDO configuration and PDO mapping, NMT start (see module doc)."""
        self._reset_communication()
        for nid in self.node_ids:
            self._configure(nid)
        for nid in self.node_ids:
            self.nodes[nid].nmt.state = "OPERATIONAL"
        self.watch_heartbeats()  # the boot-up and pre-operational ones are past
        log.info("drives %s operational, mode %s, SYNC %.1f ms", list(self.node_ids),
                 "CSP" if self.mode == cia402.MODE_CSP else "PP", self.settings.sync_period_s * 1e3)

    def watch_heartbeats(self) -> None:
        """Watch the drives' heartbeats from now on (a drive is lost 3 periods after now or its last one)."""
        self.heartbeat_seen.clear()
        self.heartbeat_state.clear()
        self._heartbeat_operational.clear()
        self._heartbeat_since = time.monotonic()

    def _reset_communication(self) -> None:
        booted: set[int] = set()
        cond = threading.Condition()

        def on_heartbeat(nid, state):
            if state == 0:
                with cond:
                    booted.add(nid)
                    cond.notify_all()

        for nid in self.node_ids:
            self.nodes[nid].nmt.add_heartbeat_callback(lambda s, nid=nid: on_heartbeat(nid, s))
        for nid in self.node_ids:
            self.nodes[nid].nmt.send_command(0x82)  # reset communication
        deadline = time.monotonic() + self.settings.boot_timeout_s
        with cond:
            while len(booted) < len(self.node_ids):
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(set(self.node_ids) - booted)
                    raise DriveError(f"drive node(s) {missing} sent no boot-up within "
                                     f"{self.settings.boot_timeout_s} s of NMT reset communication "
                                     f"(bus {self.bus_config.interface}:{self.bus_config.channel})")
                cond.wait(left)
        for nid in self.node_ids:
            self.nodes[nid].nmt._callbacks.clear()

    def _sdo_var(self, nid: int, index: int, sub: int):
        obj = self.nodes[nid].sdo[index]
        return obj[sub] if isinstance(obj, (SdoRecord, SdoArray)) else obj

    def _write(self, nid: int, index: int, sub: int, value) -> None:
        try:
            self._sdo_var(nid, index, sub).raw = value
        except SdoAbortedError as exc:
            raise DriveError(f"drive node {nid} refused SDO write 0x{index:04X}:{sub:02X} = {value!r}: {exc}") from None
        except SdoCommunicationError as exc:
            raise DriveError(f"drive node {nid} did not answer SDO write 0x{index:04X}:{sub:02X}: {exc}") from None

    def _read(self, nid: int, index: int, sub: int = 0):
        try:
            return self._sdo_var(nid, index, sub).raw
        except SdoAbortedError as exc:
            raise DriveError(f"drive node {nid} refused SDO read 0x{index:04X}:{sub:02X}: {exc}") from None
        except SdoCommunicationError as exc:
            raise DriveError(f"drive node {nid} did not answer SDO read 0x{index:04X}:{sub:02X}: {exc}") from None

    def _configure(self, nid: int) -> None:
        s = self.settings
        i = self.node_ids.index(nid)
        u = self.units
        device_type = self._read(nid, 0x1000)
        if device_type & 0xFFFF != CIA402_DEVICE_TYPE:
            raise DriveError(f"drive node {nid}: device type 0x{device_type:08X} is not a CiA 402 drive")
        supported = self._read(nid, cia402.SUPPORTED_DRIVE_MODES)
        mode = self.mode
        if not supported & cia402.SUPPORTED_MODE_BIT[mode]:
            raise DriveError(f"drive node {nid} does not support the configured mode {s.mode!r} "
                             f"(0x6060 = {mode}): its 0x6502 = 0x{supported:08X} advertises "
                             f"{cia402.mode_names(cia402.supported_modes(supported))}")
        period_ms = s.sync_period_s * 1e3
        self._write(nid, cia402.CONTROLWORD, 0, 0)
        self._write(nid, cia402.MODES_OF_OPERATION, 0, mode)
        self._write(nid, 0x1006, 0, int(round(s.sync_period_s * 1e6)))  # communication cycle period (us)
        exponent = self._read(nid, cia402.INTERPOLATION_PERIOD, 2)
        value = period_ms * 10.0 ** (-3 - exponent)
        if abs(value - round(value)) > 1e-9 or not 1 <= round(value) <= 255:
            raise DriveError(f"drive node {nid}: SYNC period {s.sync_period_s} s is not a whole number of "
                             f"10^{exponent} s units in 1..255 (0x60C2)")
        self._write(nid, cia402.INTERPOLATION_PERIOD, 1, int(round(value)))
        # 6 by default: stop on the quick-stop ramp 0x6085 (a known stopping distance) and hold position
        # with the loop closed, instead of letting the slides go slack in SWITCH_ON_DISABLED (0-4)
        self._write(nid, cia402.QUICK_STOP_OPTION, 0, s.quick_stop_option)
        self._write(nid, cia402.QUICK_STOP_DECELERATION, 0, u.accel_to_units(s.quick_stop_decel_m_s2, i))
        self._write(nid, cia402.FOLLOWING_ERROR_WINDOW, 0, u.length_to_counts(s.following_error_warning_m, i))
        self._write(nid, TRACKING_ERROR_DISTANCE, 0, u.length_to_counts(s.following_error_fault_m, i))
        self._write(nid, cia402.PROFILE_VELOCITY, 0, u.speed_to_units(s.max_speed_m_s, i))
        self._write(nid, cia402.PROFILE_ACCELERATION, 0, u.accel_to_units(s.accel_m_s2, i))
        self._write(nid, cia402.PROFILE_DECELERATION, 0, u.accel_to_units(s.accel_m_s2, i))
        if s.soft_limits_m is not None:
            ends = sorted(int(c) for c in (u.q_to_counts(np.full(6, s.soft_limits_m[0]))[i],
                                           u.q_to_counts(np.full(6, s.soft_limits_m[1]))[i]))
            self._write(nid, cia402.SOFTWARE_POSITION_LIMIT, 1, ends[0])
            self._write(nid, cia402.SOFTWARE_POSITION_LIMIT, 2, ends[1])
        self._configure_heartbeat(nid)
        self._map_pdos(nid)

    # --- heartbeats (bridges.heartbeat) -------------------------------------------------
    def _write_checked(self, nid: int, index: int, sub: int, value: int, what: str) -> None:
        """Write an object by raw SDO (the EDS need not list it) and read it back; DriveError if the
        drive lacks it, refuses it or keeps another value."""
        fmt = heartbeat.OBJECT_FORMATS[index]
        sdo = self.nodes[nid].sdo
        where = f"drive node {nid} 0x{index:04X}:{sub:02X} ({what})"
        try:
            sdo.download(index, sub, fmt.pack(value))
            back, = fmt.unpack(sdo.upload(index, sub)[:fmt.size].ljust(fmt.size, b"\0"))
        except SdoAbortedError as exc:
            hint = (" the drive lacks this object: set [drives] master_heartbeat_s = 0 and drive_heartbeat_s = 0 "
                    "only if you accept that it will not stop on its own when the drive process dies"
                    if exc.code == heartbeat.ABORT_NO_OBJECT else "")
            raise DriveError(f"{where} = {value}: refused ({exc}){hint}") from None
        except SdoCommunicationError as exc:
            raise DriveError(f"{where}: no answer ({exc})") from None
        if back != value:
            raise DriveError(f"{where}: wrote {value}, the drive reads back {back}")

    def _configure_heartbeat(self, nid: int) -> None:
        """Drive heartbeat producer 0x1017; consumer of the master's heartbeat 0x1016 with the
        communication-loss reaction 0x1029:1 = pre-operational and 0x6007 = quick stop."""
        s = self.settings
        hb = heartbeat
        if s.drive_heartbeat_s > 0:
            self._write_checked(nid, hb.PRODUCER_HEARTBEAT_TIME, 0, hb.consumer_time_ms(s.drive_heartbeat_s),
                                "producer heartbeat time, ms")
        if s.master_heartbeat_s > 0:
            entry = hb.consumer_entry(s.master_node_id, s.master_heartbeat_s * hb.CONSUMER_FACTOR)
            self._write_checked(nid, hb.CONSUMER_HEARTBEAT_TIME, 1, entry, "consumer heartbeat time of the master")
            self._write_checked(nid, hb.ERROR_BEHAVIOUR, 1, hb.COMM_ERROR_PRE_OPERATIONAL,
                                "error behaviour on communication error")
            self._write_checked(nid, hb.ABORT_CONNECTION_OPTION, 0, hb.ABORT_QUICK_STOP,
                                "abort connection option code")

    def _on_heartbeat(self, can_id: int, data, timestamp) -> None:
        if data:
            nid = can_id - 0x700
            self.heartbeat_seen[nid] = time.monotonic()
            self.heartbeat_state[nid] = data[0] & 0x7F
            if data[0] & 0x7F == 5:
                self._heartbeat_operational.add(nid)

    def produce_heartbeat(self, now: float | None = None) -> None:
        """Send the master's heartbeat when due (called from :meth:`sync`: a stalled cycle stops it)."""
        s = self.settings
        if s.master_heartbeat_s <= 0:
            return
        now = time.monotonic() if now is None else now
        if now >= self._heartbeat_due:
            self.network.send_message(0x700 + s.master_node_id, bytes([0x05]))  # OPERATIONAL
            self._heartbeat_due = max(self._heartbeat_due + s.master_heartbeat_s, now - s.master_heartbeat_s)

    def heartbeat_problem(self, now: float | None = None) -> tuple[int, str] | None:
        """(node, why) for the first drive whose heartbeat stopped for 3 periods, or says it left
        OPERATIONAL (reset, pre-operational, stopped); None if all are fine or drive heartbeats are off."""
        s = self.settings
        if s.drive_heartbeat_s <= 0 or self._heartbeat_since is None:
            return None
        now = time.monotonic() if now is None else now
        limit = s.drive_heartbeat_s * heartbeat.CONSUMER_FACTOR
        for nid in self.node_ids:
            seen = self.heartbeat_seen.get(nid, self._heartbeat_since)
            if now - seen > limit:
                return nid, f"heartbeat lost (none for {now - seen:.3f} s; limit {limit:g} s = 3 x drive_heartbeat_s)"
            state = self.heartbeat_state.get(nid, 5)
            if nid in self._heartbeat_operational and state != 5:  # it was operational and left it
                return nid, f"heartbeat says NMT {heartbeat.NMT_STATE_NAMES.get(state, state)}, not operational"
        return None

    def _map_pdos(self, nid: int) -> None:
        node = self.nodes[nid]
        try:
            for maps, used in ((node.rpdo.map, {1}), (node.tpdo.map, {1, 2})):
                for number, pdo in maps.items():  # every PDO but ours off: bit 31 of its COB-ID
                    if number not in used:
                        cob = self._read(nid, pdo.com_record.od.index, 1)
                        if not cob & (1 << 31):
                            self._write(nid, pdo.com_record.od.index, 1, cob | (1 << 31))
            rpdo = node.rpdo[1]
            rpdo.clear()
            rpdo.add_variable(cia402.CONTROLWORD)
            rpdo.add_variable(cia402.TARGET_POSITION)
            rpdo.cob_id, rpdo.trans_type, rpdo.enabled = 0x200 + nid, 1, True  # applied at the next SYNC
            rpdo.save()
            tpdo1 = node.tpdo[1]
            tpdo1.clear()
            tpdo1.add_variable(cia402.STATUSWORD)
            tpdo1.add_variable(cia402.POSITION_ACTUAL)
            tpdo1.cob_id, tpdo1.trans_type, tpdo1.enabled = 0x180 + nid, 1, True  # every SYNC
            tpdo1.save()
            tpdo2 = node.tpdo[2]
            tpdo2.clear()
            tpdo2.add_variable(cia402.VELOCITY_ACTUAL)
            tpdo2.add_variable(cia402.FOLLOWING_ERROR_ACTUAL)
            tpdo2.cob_id, tpdo2.trans_type, tpdo2.enabled = 0x280 + nid, 1, True
            tpdo2.save()
        except SdoAbortedError as exc:
            raise DriveError(f"drive node {nid} refused the PDO mapping: {exc}") from None
        except SdoCommunicationError as exc:
            raise DriveError(f"drive node {nid} did not answer during PDO mapping: {exc}") from None
        tpdo1.add_callback(lambda m, nid=nid: self._on_tpdo1(nid, m))
        tpdo2.add_callback(lambda m, nid=nid: self._on_tpdo2(nid, m))

    # --- receive -----------------------------------------------------------------------
    def _on_tpdo1(self, nid: int, pdo) -> None:
        sw, pos = _TPDO1.unpack_from(pdo.data)
        with self._tpdo_cond:
            r = self.readings[nid]
            r.statusword, r.position_counts = sw, pos
            r.tpdo_monotonic = time.monotonic()
            if r.tpdo_sync != self.sync_count:
                r.tpdo_sync = self.sync_count
                self._tpdo_fresh += 1
                if self._tpdo_fresh >= len(self.readings):
                    self._tpdo_cond.notify_all()  # wake the cycle once, when the last drive answered

    def _on_tpdo2(self, nid: int, pdo) -> None:
        vel, fe = _TPDO2.unpack_from(pdo.data)
        with self._lock:
            r = self.readings[nid]
            r.velocity_units, r.following_error_counts = vel, fe

    def _on_emcy(self, nid: int, entry) -> None:
        with self._lock:
            self.readings[nid].fault_code = entry.code
        if entry.code:
            log.warning("drive node %d EMCY 0x%04X (%s)", nid, entry.code, cia402.emcy_text(entry.code))

    # --- cycle -------------------------------------------------------------------------
    def set_targets(self, target_counts: Sequence[int]) -> None:
        """Targets (drive counts, q order) for the next RPDOs; ignored for drives that are not enabled."""
        with self._rpdo_lock:
            for nid, c in zip(self.node_ids, target_counts):
                self._target_counts[nid] = int(c)

    def _controlword(self, nid: int) -> tuple[int, int]:
        """(controlword, target counts) for a drive this cycle."""
        r = self.readings[nid]
        state = r.state
        previous = self._cw[nid]
        hold = r.position_counts  # where the drive is: the target while it is not following
        if state is not State.OPERATION_ENABLED:
            self._target_counts[nid] = hold
        if state is None:
            return 0, hold
        option = self.settings.quick_stop_option
        if state is State.QUICK_STOP_ACTIVE and not cia402.quick_stop_option_holds(option):
            # option 0-4: the drive ends its stop in SWITCH_ON_DISABLED by itself (12); whatever the goal,
            # keep the quick stop until then (a disable voltage now would let a moving axis coast)
            return Command.QUICK_STOP.controlword, hold
        if state is State.FAULT:
            if self.reset_faults:  # fault reset is the rising edge of bit 7
                cw = 0 if previous & cia402.CW_FAULT_RESET else Command.FAULT_RESET.controlword
            else:
                cw = 0
            return cw, hold
        if self.goal is Goal.ENABLED:
            if state is State.OPERATION_ENABLED:
                target = self._target_counts[nid]
                cw = Command.ENABLE_OPERATION.controlword
                if self.mode == cia402.MODE_PROFILE_POSITION:
                    cw, target = self._pp_handshake(nid, r, cw, target)
                return cw, target
            cmd = cia402.next_command(state, State.OPERATION_ENABLED, quick_stop_option=option)  # 16 or 2, 3, 4
            if state is State.QUICK_STOP_ACTIVE:
                self._pp_sent[nid] = None
                if not self._standstill(nid, r):  # 16 only from rest: its target is where the drive stopped
                    return Command.QUICK_STOP.controlword, hold
            return (cmd.controlword if cmd else previous & 0x8F), hold
        if self.goal is Goal.QUICK_STOPPED:
            if state is State.OPERATION_ENABLED:
                return Command.QUICK_STOP.controlword, hold
            if state is State.QUICK_STOP_ACTIVE:
                return Command.QUICK_STOP.controlword, hold
            steady = {State.READY_TO_SWITCH_ON: 0x06, State.SWITCHED_ON: 0x07}
            return steady.get(state, 0x00), hold
        cmd = cia402.next_command(state, State.READY_TO_SWITCH_ON, quick_stop_option=option)
        return (cmd.controlword if cmd else Command.SHUTDOWN.controlword), hold

    def _standstill(self, nid: int, r: DriveReading) -> bool:
        """True if the drive's last velocity actual is below ``STANDSTILL_M_S``."""
        i = self.node_ids.index(nid)
        return abs(r.velocity_units) * self.units.velocity_unit / self.units.counts_per_m[i] <= self.STANDSTILL_M_S

    def _pp_handshake(self, nid, r, cw, target):
        """Profile position: hand a new target over with bit 4 until the drive acknowledges (bit 12)."""
        acked = bool(r.statusword & cia402.SW_SETPOINT_ACK)
        handed = self._pp_sent[nid]
        if self._cw[nid] & cia402.CW_NEW_SETPOINT:  # bit 4 is up: keep it until the ack, then drop it
            return (cw if acked else cw | cia402.CW_NEW_SETPOINT | cia402.CW_CHANGE_SET_IMMEDIATELY), handed
        if acked or target == handed:  # wait for the drive to drop its ack; or nothing new
            return cw, handed if handed is not None else r.position_counts
        self._pp_sent[nid] = target
        return cw | cia402.CW_NEW_SETPOINT | cia402.CW_CHANGE_SET_IMMEDIATELY, target

    def send_rpdos(self, only_if_changed: bool = False) -> int:
        """Send every drive's RPDO1 (controlword + target position); returns the host ns after sending.

        With ``only_if_changed`` (cyclic synchronous position only) nothing is sent, and 0 returned,
        when every frame would repeat the last one sent: the drives already have it.
        """
        with self._rpdo_lock:
            frames = []
            for nid in self.node_ids:
                cw, target = self._controlword(nid)
                self._cw[nid] = cw
                frames.append((nid, cw, int(target)))
            if only_if_changed and self.mode == cia402.MODE_CSP and frames == self._last_rpdos:
                return 0
            for nid, cw, target in frames:
                self.network.send_message(0x200 + nid, _RPDO1.pack(cw, target))
            self._last_rpdos = frames
            self.rpdo_sent_ns = time.time_ns()
            return self.rpdo_sent_ns

    def sync(self, hooks: bool = True) -> None:
        """Send one SYNC (the drives latch their RPDOs and answer with TPDOs), then run
        ``sync_hooks`` unless ``hooks`` is false (the caller then runs :meth:`run_sync_hooks`)."""
        with self._lock:
            self.sync_count += 1
            self._tpdo_fresh = 0
        self.network.sync.transmit()
        self.produce_heartbeat()
        if hooks:
            self.run_sync_hooks()

    def run_sync_hooks(self) -> None:
        for hook in self.sync_hooks:
            hook()

    def start_polling(self) -> None:
        """From now on the cycle's thread reads the bus itself (in :meth:`wait_tpdos`), instead of
        canopen's receive thread: no thread hand-over between a TPDO arriving and the cycle going
        on. Call after :meth:`start` (start-up's SDO transfers need the receive thread)."""
        if self.network.notifier is not None and not self._polling:
            self.network.notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)
            self._polling = True

    def _read_bus(self, timeout: float) -> bool:
        """Dispatch one received frame to canopen (TPDO, EMCY, ...); False if none came in ``timeout``."""
        msg = self.network.bus.recv(timeout)
        if msg is None:
            return False
        if not (msg.is_error_frame or msg.is_remote_frame):
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        return True

    def wait_tpdos(self, timeout: float | None = None) -> bool:
        """Wait until every drive's TPDO1 of the last SYNC arrived; False on timeout."""
        timeout = self.settings.tpdo_timeout_s if timeout is None else timeout
        deadline = time.monotonic() + timeout
        if self._polling:
            while any(r.tpdo_sync < self.sync_count for r in self.readings.values()):
                left = deadline - time.monotonic()
                if left <= 0 or not self._read_bus(left):
                    return False
            for _ in range(64):  # and whatever else is waiting (TPDO2, EMCY), without blocking
                if not self._read_bus(0.0):
                    break
            return True
        with self._tpdo_cond:
            while any(r.tpdo_sync < self.sync_count for r in self.readings.values()):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._tpdo_cond.wait(left)
        return True

    def snapshot(self) -> list[DriveReading]:
        """A copy of every drive's last reading, q order."""
        with self._lock:
            return [dataclasses.replace(self.readings[nid]) for nid in self.node_ids]

    def positions_m(self, readings: Sequence[DriveReading] | None = None) -> np.ndarray:
        readings = self.snapshot() if readings is None else readings
        return self.units.counts_to_q([r.position_counts for r in readings])

    # --- shutdown ----------------------------------------------------------------------
    def shutdown(self, timeout_s: float = 1.0) -> None:
        """Quick stop, wait until the drives stand still, power stage off, NMT pre-operational.

        Each phase waits at most ``timeout_s``; a drive that stopped answering is not waited for.
        """
        if not self._connected:
            return
        period = self.settings.sync_period_s
        off = (State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED, State.FAULT, None)
        try:
            for goal in (Goal.QUICK_STOPPED, Goal.DISABLED):
                self.goal = goal
                deadline = time.monotonic() + timeout_s
                while time.monotonic() < deadline:
                    self.send_rpdos()
                    self.sync()
                    self.wait_tpdos(period)
                    alive = [r for r in self.snapshot() if self.sync_count - r.tpdo_sync <= 3]
                    if goal is Goal.QUICK_STOPPED and all(
                            r.velocity_units == 0 and r.state is not State.OPERATION_ENABLED for r in alive):
                        break
                    if goal is Goal.DISABLED and all(r.state in off for r in alive):
                        break
                    time.sleep(period)
            for nid in self.node_ids:
                self.nodes[nid].nmt.state = "PRE-OPERATIONAL"
        except (can.CanError, RuntimeError) as exc:
            log.warning("drive shutdown incomplete: %s", exc)


__all__ = ["BusOpenError", "DriveMaster", "DriveError", "CanBusConfig", "MasterSettings", "Units", "Goal", "DriveReading"]
