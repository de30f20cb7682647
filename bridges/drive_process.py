"""The drive process: ``tse-fb drives CONFIG [--sim] [--set-zero]``.

It owns the CAN bus and the six drives (:mod:`bridges.canopen_master`), obeys ``drives/command``
within the robot's limits (:mod:`bridges.safety`), listens to ``estop``, and publishes
``drives/state`` once per SYNC cycle. With ``--sim`` (or ``backend = "sim"`` in ``[drives]``) the
drives are simulated Accelnets (:mod:`bridges.sim_drive`) on a virtual bus in this process, and the
simulated robot (:mod:`bridges.plant`) publishes ``sim/truth``. ``--set-zero`` prints the
``zero_counts`` of a robot placed at ``zero_pose``. When the drives stop and go again is the
transition table of :mod:`bridges.stop_logic`; what a command may ask, the check table of
:mod:`bridges.safety`. The cycle, the watchdog, estop and fault latching, and the zero
procedure: docs/drives.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import sys
import threading
import time
from typing import Literal

import numpy as np

from tse_fb import kinematics
from tse_fb.clock import NoClock, clock_for
from tse_fb.config import ConfigError, field, non_negative, positive
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.logs import logger
from tse_fb.messages import DriveCommand, DriveState, Estop, MessageError, Truth, clip
from tse_fb.runtime import freeze_startup_objects, realtime_priority, short_gil_handover
from tse_fb.sysconfig import SystemConfig
from tse_fb.transport import Keys, Publisher, RefusalCounter, open_session, subscribe

from . import cia402
from .canopen_master import BusOpenError, CanBusConfig, DriveError, DriveMaster, Goal, MasterSettings
from .cia402 import State
from .safety import SLIDES, CommandGuard, GuardConfig, SetpointGenerator
from .stop_logic import Action, Event, StopLogic, Transition

log = logging.getLogger("tse_fb.drives")
say = logger("drives")

Pose = tuple[float, float, float, float, float, float]


def _positive_int(v) -> str | None:
    return None if v >= 1 else "must be >= 1"


def _period_ok(v) -> str | None:
    if not 0.001 <= v <= 0.255:
        return "must be between 0.001 and 0.255 s"
    if abs(v * 1e3 - round(v * 1e3)) > 1e-9:
        return "must be a whole number of milliseconds (0x60C2 interpolation period)"
    return None


def _heartbeat_ok(v) -> str | None:
    if v == 0:
        return None
    if not 0.001 <= v <= 20.0 or abs(v * 1e3 - round(v * 1e3)) > 1e-9:
        return "must be 0 (off) or a whole number of milliseconds, 0.001 to 20 s (3 periods fit 0x1016's 16 bits)"
    return None


@dataclasses.dataclass(frozen=True)
class DrivesConfig:
    """``[drives]``: the drive process (see ``configs/sim.toml`` for one comment per key)."""

    backend: Literal["sim", "can"] = field("sim", doc="sim: simulated drives and plant in the drive process (virtual CAN); can: real drives over CAN")
    can_interface: str = field("virtual", doc="python-can interface: kvaser (Kvaser Leaf), socketcan, pcan, virtual, ...")
    can_channel: str | int = field("tse-fb", doc="python-can channel: 0 for a Kvaser Leaf, 'can0' for SocketCAN, 'PCAN_USBBUS1' for PEAK")
    can_bitrate: int = field(1_000_000, doc="CAN bit rate (bit/s), as set in the drives", check=positive)
    eds_file: str = field("", doc="the drives' EDS; empty: the Copley Accelnet EDS shipped with tse-fb")
    mode: Literal["csp", "pp"] = field("csp", doc="csp: cyclic synchronous position (mode 8; needs realtime_priority granted); pp: profile position (mode 1)")
    sync_period_s: float = field(0.01, doc="SYNC period = the drives' interpolation period 0x60C2, whole ms (s)", check=_period_ok)
    watchdog_s: float = field(0.1, doc="quick stop of all six when no command was obeyed for this long (s); armed by the first command", check=positive)
    max_command_age_s: float = field(0.1, doc="refuse commands stamped longer ago than this (s; across PCs needs NTP/PTP); 0: off",
                                     check=non_negative)
    max_clock_skew_s: float = field(0.02, doc="refuse commands and releases stamped further ahead of this "
                                    "host's clock than this (s)", check=non_negative)
    lease_s: float = field(0.5, doc="a controller's claim on the drives lapses this long after its last obeyed "
                           "command (s); longer than watchdog_s, so lapsed means stopped", check=positive)
    speed_policy: Literal["clamp", "refuse"] = field("clamp", doc="a step above the slide speed limit: 'clamp' (approach at the limit) or 'refuse'")
    speed_tolerance: float = field(0.1, doc="fraction above max_speed_m_s taken as timing noise, not a too-fast step", check=non_negative)
    max_accel_m_s2: float = field(1.0, doc="slide acceleration limit of the CSP setpoints (m/s^2)", check=positive)
    quick_stop_decel_m_s2: float = field(1.0, doc="drive quick-stop deceleration 0x6085 (m/s^2)", check=positive)
    following_error_warning_m: float = field(0.001, doc="following error warning window 0x6065 (m)", check=positive)
    following_error_fault_m: float = field(0.003, doc="following error that faults a drive (EMCY 0x8611), 0x2120 (m)",
                                           check=positive)
    soft_limit_margin_m: float = field(0.0005, doc="drive software limits 0x607D this far outside slide travel (m)",
                                       check=non_negative)
    tpdo_timeout_cycles: int = field(10, doc="a drive silent for this many cycles counts as a fault", check=_positive_int)
    velocity_unit_counts_s: float = field(0.1, doc="counts/s per unit of the drive's velocity objects", check=positive)
    accel_unit_counts_s2: float = field(10.0, doc="counts/s^2 per unit of the drive's acceleration objects",
                                        check=positive)
    plant_file: str = field("plant_default.toml", doc="sim: the simulated robot's deviations from the model, a plant TOML ([plant]) relative to this config")
    truth_every: int = field(1, doc="sim: publish sim/truth every this many cycles", check=_positive_int)
    sim_max_speed_m_s: float = field(0.04, doc="sim: the simulated drives' own velocity limit (m/s)", check=positive)
    sim_max_accel_m_s2: float = field(2.0, doc="sim: the simulated drives' own acceleration limit (m/s^2)",
                                      check=positive)
    realtime_priority: int = field(0, doc="SCHED_FIFO priority (1-99) of the drive process's threads if the OS grants it (rtprio in /etc/security/limits.conf); 0: off",
                                   check=lambda v: None if 0 <= v <= 99 else "must be 0 (off) or 1..99")
    gil_switch_interval_s: float = field(0.0005, doc="Python's thread switch interval in the drive process (s): "
                                         "bounds how long the SYNC loop waits for the GIL", check=positive)
    zero_pose: Pose = field(CENTRE_POSE, doc="`tse-fb drives CONFIG --set-zero`: the pose the robot stands at (m, rad)")
    master_node_id: int = field(127, doc="the drive process's own CANopen node id (heartbeat COB-ID 0x700 + id)",
                                check=lambda v: None if 1 <= v <= 127 else "must be 1..127")
    master_heartbeat_s: float = field(0.05, doc="heartbeat period of the drive process; a drive that misses 3 "
                                      "(0x1016) quick-stops on its own (0x6007 = 3); 0: off", check=_heartbeat_ok)
    drive_heartbeat_s: float = field(0.05, doc="heartbeat period of each drive (0x1017); 3 missed is a drive "
                                     "fault; 0: off", check=_heartbeat_ok)


@dataclasses.dataclass
class Counters:
    """What the process counted, for the state message and the exit line."""

    cycles: int = 0
    overruns: int = 0
    tpdo_timeouts: int = 0
    clamped: int = 0
    stops: int = 0
    rpdo_unchanged: int = 0  # obeyed commands whose setpoints the drives already had (no frames sent)


class DriveProcess:
    """The drive process on one system config (see the module doc).

    Parameters
    ----------
    config : SystemConfig
    sim : bool or None
        Simulated drives and plant; None: ``[drives].backend``.
    stop_event : threading.Event, optional
        Set it to end :meth:`run`.
    allow_realtime : bool
        Apply ``realtime_priority`` (to every thread of this process). Only the
        ``tse-fb drives`` command does; in a thread of another program it is ignored.
    """

    RESET_CYCLES = 20  # cycles a fault reset may take before a fault counts again

    def __init__(self, config: SystemConfig, sim: bool | None = None, stop_event: threading.Event | None = None,
                 allow_realtime: bool = False):
        self.system = config
        self.allow_realtime = allow_realtime  # only a process of its own takes realtime_priority
        self.cfg: DrivesConfig = config.section("drives", DrivesConfig, required=False)
        self.sim = self.cfg.backend == "sim" if sim is None else bool(sim)
        if self.cfg.lease_s <= self.cfg.watchdog_s:
            raise ConfigError(f"[drives] lease_s = {self.cfg.lease_s:g} must be longer than watchdog_s = "
                              f"{self.cfg.watchdog_s:g} (a lapsed claim must find the drives stopped)")
        self.geom: Geometry = config.robot()
        self.zenoh_cfg = config.zenoh("drives")
        self.keys = Keys(self.zenoh_cfg.prefix)
        self.stop_event = stop_event or threading.Event()
        self.refusals = RefusalCounter(log=say)
        self.counters = Counters()
        self.guard = CommandGuard(self.geom, GuardConfig.from_drives(self.cfg))
        self._lock = threading.RLock()
        self._target: np.ndarray | None = None
        self._last_seq = -1
        self._last_obeyed = 0.0           # monotonic time of the last obeyed command
        self.last_obeyed_ns = 0           # the same, host wall clock (ns)
        self.stop = StopLogic()           # running, stopped, latched, ... (bridges.stop_logic)
        self.clock = NoClock()            # the controller's clock against ours (tse_fb.clock), once measured
        self._reset_end_cycle: int | None = None  # the cycle at which the fault-reset window ends
        self._last_release: dict[str, int] = {}   # estop release: the last obeyed seq per sender
        self.ready = threading.Event()    # set once the drives are configured and the cycle runs
        self.master: DriveMaster | None = None
        self.simbus = None
        self.plant = None
        self.generator: SetpointGenerator | None = None
        self.q0 = kinematics.inverse(np.asarray(CENTRE_POSE), self.geom)
        self.last_state: DriveState | None = None
        self.quick_stop_ns = 0            # host time the last quick stop RPDOs went out
        # measurements (benchmarks/bench_drives.py reads them through --stats)
        self.command_rpdo_latency_s: list[float] = []  # command received -> its RPDOs sent
        self.watchdog_delay_s: list[float] = []        # last obeyed command -> quick-stop RPDOs sent
        self.sync_ns: list[int] = []                   # host time of every SYNC
        self.realtime = False                          # SCHED_FIFO granted
        self._cpu_start: tuple[float, int] | None = None  # process CPU time and cycle count when the cycle began
        self.tpdo_wait_s: list[float] = []             # SYNC sent -> every drive's TPDO in
        self.publish_delay_s: list[float] = []         # SYNC sent -> drives/state published

    # --- set-up --------------------------------------------------------------------------
    def _bus_config(self) -> CanBusConfig:
        if self.sim:
            # a channel of our own: other simulations in this process cannot hear it
            return CanBusConfig("virtual", f"tse-fb-sim-{os.getpid()}-{id(self):x}", self.cfg.can_bitrate)
        return CanBusConfig(self.cfg.can_interface, self.cfg.can_channel, self.cfg.can_bitrate)

    def _settings(self) -> MasterSettings:
        c = self.cfg
        m = c.soft_limit_margin_m
        return MasterSettings(mode=c.mode, sync_period_s=c.sync_period_s,
                              max_speed_m_s=self.geom.actuators.max_speed_m_s, accel_m_s2=c.max_accel_m_s2,
                              quick_stop_decel_m_s2=c.quick_stop_decel_m_s2,
                              following_error_warning_m=c.following_error_warning_m,
                              following_error_fault_m=c.following_error_fault_m,
                              soft_limits_m=(self.geom.slide_min - m, self.geom.slide_max + m),
                              tpdo_timeout_s=min(0.5 * c.sync_period_s, 0.02), master_node_id=c.master_node_id,
                              master_heartbeat_s=c.master_heartbeat_s, drive_heartbeat_s=c.drive_heartbeat_s)

    def _start_sim(self, bus: CanBusConfig) -> None:
        from .plant import DEFAULT_PLANT_FILE, Plant, PlantConfig
        from .sim_drive import ServoParams, SimDriveBus
        from .canopen_master import Units
        units = Units(self.geom.actuators, self.cfg.velocity_unit_counts_s, self.cfg.accel_unit_counts_s2)
        cpm = float(np.mean(np.abs(units.counts_per_m)))
        params = ServoParams(max_velocity_counts_s=self.cfg.sim_max_speed_m_s * cpm,
                             max_accel_counts_s2=self.cfg.sim_max_accel_m_s2 * cpm,
                             quick_stop_decel_counts_s2=self.cfg.quick_stop_decel_m_s2 * cpm)
        path = self.system.resolve(self.cfg.plant_file) if self.cfg.plant_file else DEFAULT_PLANT_FILE
        # the simulated robot is its own (plant file's robot_file), standing at its centre pose
        self.plant = Plant(PlantConfig.from_toml(path))
        self.simbus = SimDriveBus(bus.channel, self.geom.actuators.node_ids,
                                  self.plant.counts_from_slides(self.plant.q_motor0_m), params)
        self._units = units

    def _open(self) -> None:
        bus = self._bus_config()
        if self.sim:
            self._start_sim(bus)
        eds = self.system.resolve(self.cfg.eds_file) if self.cfg.eds_file else None
        self.master = DriveMaster(bus, self.geom.actuators, self._settings(), eds,
                                  self.cfg.velocity_unit_counts_s, self.cfg.accel_unit_counts_s2).connect()
        self.master.start()
        # from here on the cycle reads the bus itself; the simulated drives answer within the cycle
        if self.simbus is not None:
            self.simbus.start_polling()
            self.master.sync_hooks.append(self.simbus.poll)
        self.master.start_polling()

    def close(self) -> None:
        """Quick stop and disable the drives, close the bus (and the simulation); idempotent."""
        if self.master is not None:
            self.master.shutdown()
            self.master.close()
        if self.simbus is not None:
            self.simbus.close()
            self.simbus = None

    # --- inputs (zenoh callback threads) ---------------------------------------------------
    def on_command(self, msg: DriveCommand) -> None:
        t_in = time.time_ns()
        with self._lock:
            if msg.release:
                verdict = self.guard.release(msg.seq, self.clock.to_local("control", msg.stamp_ns), msg.sender, t_in,
                                             msg.claim_id)
                if verdict.accepted:
                    say(f"released by {msg.sender!r} (claim {msg.claim_id})")
                else:
                    self.refusals.refuse(verdict.kind, verdict.message)
                return
            row = self.stop.peek(Event.COMMAND)
            if row.action is Action.REFUSE:
                self.refusals.refuse("stopped", f"command seq {msg.seq} from {msg.sender!r} refused: "
                                                + row.note.format(reason=self.stop.reason))
                return
            # the command is stamped on the controller's clock (only it may put drives/command: tse_fb.access)
            stamp_ns = self.clock.to_local("control", msg.stamp_ns)
            verdict = self.guard.check(msg.seq, stamp_ns, msg.sender, msg.q_target_m, t_in, msg.claim_id)
            if not verdict.accepted:
                self.refusals.refuse(verdict.kind, verdict.message)
                return
            if verdict.clamped:
                self.counters.clamped += 1
                if self.counters.clamped <= 5 or self.counters.clamped % 1000 == 0:
                    say(f"clamped (#{self.counters.clamped}): {verdict.message}")
            self._target = np.asarray(msg.q_target_m, dtype=float)
            self._last_seq = msg.seq
            self._last_obeyed = time.monotonic()
            self.last_obeyed_ns = t_in
            row = self._feed(Event.COMMAND)
            if row.action is Action.FOLLOW and self.master is not None and self.ready.is_set():
                # at once, unless the drives already have these setpoints (a repeated target)
                sent_ns = self._send_setpoints(only_if_changed=True)
                if sent_ns:
                    _bounded_append(self.command_rpdo_latency_s, (sent_ns - t_in) * 1e-9)
                else:
                    self.counters.rpdo_unchanged += 1

    def on_estop(self, msg: Estop) -> None:
        """Any estop stops, whatever its stamp; a release must be fresh and in order (an old one
        replayed must not unlatch): stamped within max_command_age_s ago, at most max_clock_skew_s
        ahead, and after the sender's last obeyed release."""
        with self._lock:
            if msg.release:
                problem = self._stale_release(msg)
                if problem:
                    self.refusals.refuse("stale", f"estop release seq {msg.seq} from {msg.sender!r} refused: "
                                                  + problem)
                    return
                self._last_release[msg.sender] = msg.seq
                if self._feed(Event.RELEASE).action is Action.FAULT_RESET:
                    log.warning("estop released by %r", msg.sender)
                return
            self._feed(Event.ESTOP, clip(f"estop from {msg.sender or '?'!r}: {msg.reason or 'no reason given'}"))

    def on_malformed_estop(self, exc: MessageError) -> None:
        """A payload on ``estop`` that does not decode stops too (fail-safe): only a release must be valid."""
        self._feed(Event.ESTOP, clip(f"malformed estop: {exc}"))

    def _stale_release(self, msg: Estop) -> str:
        age = (time.time_ns() - msg.stamp_ns) * 1e-9
        if self.cfg.max_command_age_s > 0 and age > self.cfg.max_command_age_s:
            return f"stamped {age:.3f} s ago (max_command_age_s {self.cfg.max_command_age_s:g})"
        if -age > self.cfg.max_clock_skew_s:
            return f"stamped {-age:.3f} s in the future (max_clock_skew_s {self.cfg.max_clock_skew_s:g})"
        last = self._last_release.get(msg.sender)
        if last is not None and msg.seq <= last:
            return f"seq {msg.seq} is not after the last obeyed release's {last} (replayed?)"
        return ""

    # --- the stop logic's actions ------------------------------------------------------------
    def _feed(self, event: Event, reason: str = "") -> Transition:
        """Take the stop logic's row for ``event`` and do its action (FOLLOW is the caller's); the row."""
        with self._lock:
            row = self.stop.feed(event, reason)
            m = self.master
            if row.action is Action.QUICK_STOP:
                self._quick_stop(reason)
            elif row.action is Action.RE_ENABLE and m is not None:
                m.goal = Goal.ENABLED  # the RPDOs go out with the cycle
            elif row.action is Action.FAULT_RESET and m is not None:
                m.reset_faults = True  # CiA 402 transition 15 for every faulted drive
                self._reset_end_cycle = self.counters.cycles + self.RESET_CYCLES
            elif row.action is Action.END_RESET and m is not None:
                m.reset_faults = False
            return row

    def _quick_stop(self, reason: str) -> None:
        say(f"quick stop of all six: {reason}")
        self.counters.stops += 1
        if self.master is not None:
            self.master.goal = Goal.QUICK_STOPPED
            if self.ready.is_set():
                self.master.send_rpdos()  # quick stop now, not at the next cycle
                self.quick_stop_ns = self.master.rpdo_sent_ns

    # --- the cycle -------------------------------------------------------------------------
    def _watchdog_deadline(self) -> float | None:
        """Monotonic time at which the watchdog trips if no command comes (None: not armed or stopped)."""
        with self._lock:
            if not self.stop.watching:
                return None
            return self._last_obeyed + self.cfg.watchdog_s

    def _check_watchdog(self) -> None:
        with self._lock:
            if self.stop.watching and time.monotonic() - self._last_obeyed > self.cfg.watchdog_s:
                self._feed(Event.WATCHDOG, f"watchdog: no command for {time.monotonic() - self._last_obeyed:.3f} s "
                                           f"(watchdog_s {self.cfg.watchdog_s:g})")
                _bounded_append(self.watchdog_delay_s, (self.quick_stop_ns - self.last_obeyed_ns) * 1e-9)

    def _sleep_until(self, t: float) -> None:
        """Sleep to the next SYNC; if the watchdog runs out before it, wake then and stop the drives
        (the quick-stop RPDOs go out at once and the drives latch them at the next SYNC)."""
        deadline = self._watchdog_deadline()
        if deadline is not None and deadline < t:
            delay = deadline - time.monotonic() + 1e-4
            if delay > 0:
                time.sleep(delay)
            self._check_watchdog()
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def _send_setpoints(self, only_if_changed: bool = False) -> int:
        """Plan the next setpoint towards the target and send the RPDOs (lock held); the send time (ns)."""
        m = self.master
        if self._target is None:
            q_next = self.generator.plan(self.generator.q)
        elif self.cfg.mode == "csp":
            q_next = self.generator.plan(self._target)
        else:
            q_next = self._target  # profile position: the drive makes the trajectory
        m.set_targets(self._units.q_to_counts(q_next))
        return m.send_rpdos(only_if_changed)

    def _check_drives(self, readings) -> str:
        """A reason to stop from the drives' own reports, or ''."""
        sync = self.master.sync_count
        for i, r in enumerate(readings):
            name = f"node {r.node_id} ({SLIDES[i]})"
            if r.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) or r.fault_code:
                code = r.fault_code
                return (f"drive fault on {name}: " + (f"EMCY 0x{code:04X} {cia402.emcy_text(code)}" if code
                                                      else f"state {r.state.label}"))
            if sync - r.tpdo_sync > self.cfg.tpdo_timeout_cycles:
                return f"drive {name} silent: no TPDO for {sync - r.tpdo_sync} cycles"
        return ""

    def _check_heartbeats(self) -> str:
        """A reason to stop when a drive's heartbeat stopped or says it left OPERATIONAL, or ''."""
        found = self.master.heartbeat_problem()
        if found is None:
            return ""
        nid, why = found
        i = self.geom.actuators.node_ids.index(nid)
        return f"drive {nid} ({SLIDES[i]}) {why}"

    def _cycle(self, sync_ns: int, publish_state, publish_truth) -> None:
        m = self.master
        with self._lock:  # the setpoint the drives latch at this SYNC becomes the generator's state
            m.sync(hooks=False)
            self.generator.commit()
        m.run_sync_hooks()  # the simulated drives answer (outside the lock: commands need not wait)
        t_sync = time.perf_counter()
        if not m.wait_tpdos():
            self.counters.tpdo_timeouts += 1
        _bounded_append(self.tpdo_wait_s, time.perf_counter() - t_sync)
        readings = m.snapshot()
        q = m.units.counts_to_q([r.position_counts for r in readings])
        qdot = m.units.velocity_to_m_s([r.velocity_units for r in readings])
        with self._lock:
            if self._reset_end_cycle is not None and self.counters.cycles >= self._reset_end_cycle:
                self._reset_end_cycle = None
                self._feed(Event.RESET_DONE)
            if self.stop.peek(Event.FAULT).action is not Action.IGNORE:  # ignored while latched or resetting
                problem = self._check_drives(readings) or self._check_heartbeats()
                if problem:
                    self._feed(Event.FAULT, problem)
            self._check_watchdog()
            stopped = self.stop.stopped
            holder = self.guard.holder(sync_ns)
            enabled = all(r.state is State.OPERATION_ENABLED for r in readings)
            if not enabled or stopped:
                # not following: the next motion starts where the drives stand
                self.generator.reset(q)
                self.guard.rebase(q)
                if stopped:
                    self._target = None
            state = DriveState(
                seq=self.counters.cycles, stamp_ns=sync_ns, q_m=tuple(q.tolist()), qdot_m_s=tuple(qdot.tolist()),
                cia402_state=tuple(cia402.state_label(r.statusword) for r in readings),
                fault_codes=tuple(int(r.fault_code) for r in readings),
                enabled=enabled and not stopped, stop_reason=self.stop.reason,
                last_command_seq=self._last_seq, refused_commands=self.refusals.total,
                clamped_commands=self.counters.clamped, last_refusal=self.refusals.last,
                # CSP: the setpoint latched at this SYNC, where the drives will be at the next one
                q_demand_m=tuple(self.generator.q.tolist()) if self.cfg.mode == "csp" else (),
                claim_id=holder.claim_id if holder else "", claimed_by=holder.sender if holder else "",
                claim_refusals=self.refusals.counts.get("claimed", 0))
        self.last_state = publish_state(state)  # first: the state is what the controller waits for
        _bounded_append(self.publish_delay_s, (self.last_state.publish_ns - sync_ns) * 1e-9)
        with self._lock:
            self._send_setpoints()  # the RPDOs for the next SYNC
        if self.plant is not None and self.counters.cycles % self.cfg.truth_every == 0:
            pose, q_true, markers = self.plant.update(self.plant.slides_from_counts(self.simbus.physical_counts()))
            # the simulated axes were just integrated to the next SYNC: that is the instant this truth is of
            publish_truth(Truth(seq=self.counters.cycles, stamp_ns=sync_ns + int(round(self.cfg.sync_period_s * 1e9)),
                                pose=tuple(pose.tolist()),
                                q_true_m=tuple(q_true.tolist()), markers_base_m=tuple(map(tuple, markers.tolist()))))
        self.counters.cycles += 1

    def run(self) -> int:
        """Open everything, run the cycle until ``stop_event``, then stop the drives; returns the exit status."""
        period = self.cfg.sync_period_s
        # the session first: once the drives are armed the cycle must run, and opening a session
        # can take a second (a TLS handshake with a router on another PC); the drives' heartbeats
        # would run out meanwhile
        session = open_session(self.zenoh_cfg)
        try:
            self._open()
        except BusOpenError as exc:   # no adapter, no driver, a wrong interface name: the config's fault
            say(f"{exc}")
            self.close()
            return 2
        except DriveError as exc:
            say(f"{exc}")
            self.close()
            session.close()
            return 1
        self._units = self.master.units
        self.generator = SetpointGenerator(self.master.positions_m(), period,
                                           self.geom.actuators.max_speed_m_s, self.cfg.max_accel_m_s2)
        try:
            with session:
                pub_state = Publisher(session, self.keys, DriveState)
                pub_truth = Publisher(session, self.keys, Truth) if self.sim else None
                self.clock = clock_for(session, self.zenoh_cfg, "drives",
                                       log=say)
                subs = [subscribe(session, self.keys, DriveCommand, self.on_command, self.refusals),
                        subscribe(session, self.keys, Estop, self.on_estop, self.refusals,
                                  on_malformed=self.on_malformed_estop)]
                say(f"{'simulated' if self.sim else self.cfg.can_interface} drives "
                      f"{list(self.geom.actuators.node_ids)} ready, {self.cfg.mode.upper()}, "
                      f"SYNC {period * 1e3:g} ms, watchdog {self.cfg.watchdog_s:g} s")
                # everything allocated so far lives for the whole run: keep it out of the garbage
                # collector's way, so that a full collection (25-50 ms measured) never stalls a cycle
                freeze_startup_objects()
                # real-time only now: start-up (imports, EDS, SDO set-up) must not hog a CPU at SCHED_FIFO
                self._tune_timing()
                self.ready.set()
                # drive heartbeats are watched from the first SYNC: until the cycle runs nothing serves
                # simulated drives, and start-up above can take longer than 3 heartbeat periods
                self.master.watch_heartbeats()
                self._cpu_start = (time.process_time(), self.counters.cycles)
                next_t = time.monotonic()
                while not self.stop_event.is_set():
                    sync_ns = time.time_ns()
                    _bounded_append(self.sync_ns, sync_ns)
                    self._cycle(sync_ns, pub_state.put, pub_truth.put if pub_truth else None)
                    next_t += period
                    delay = next_t - time.monotonic()
                    if delay < -period:  # fell more than a cycle behind: skip, do not burst
                        self.counters.overruns += 1
                        next_t = time.monotonic()
                    elif delay > 0:
                        self._sleep_until(next_t)
                self.ready.clear()
                for s in subs:
                    s.undeclare()
                self.clock.close()
                with self._lock:
                    self.close()
        finally:
            self.ready.clear()
            self.close()
        c = self.counters
        say(f"stopped after {c.cycles} cycles; overruns {c.overruns}, TPDO timeouts {c.tpdo_timeouts}, "
              f"refused {self.refusals.total} {self.refusals.counts or ''}, clamped {c.clamped}, stops {c.stops}")
        return 0

    def _tune_timing(self) -> None:
        """Shorter GIL hand-overs; with ``realtime_priority``, SCHED_FIFO for every thread of the
        process (the SYNC loop, the CAN receive threads, zenoh's): a thread holding the GIL must
        not be pre-empted by ordinary processes while the SYNC loop waits for it."""
        if not self.allow_realtime:
            return
        short_gil_handover(self.cfg.gil_switch_interval_s)
        hint = "; SYNC jitter will be ms, not tenths of ms: consider mode = \"pp\"" if self.cfg.mode == "csp" else ""
        self.realtime = realtime_priority(self.cfg.realtime_priority, whole_process=True, hint=hint,
                                          log=say)

    def stats(self) -> dict:
        """Timing and counts of this run (seconds), for ``--stats`` and the benchmark."""
        def pct(values):
            a = np.asarray(values, dtype=float)
            return {"n": int(a.size), **({k: float(np.percentile(a, p)) for k, p in
                                          (("p50", 50), ("p99", 99), ("max", 100))} if a.size else {})}
        periods = np.diff(np.asarray(self.sync_ns, dtype=np.int64)) * 1e-9
        return {"mode": self.cfg.mode, "sync_period_s": self.cfg.sync_period_s, "realtime": self.realtime,
                "sync_period_error_s": pct(np.abs(periods - self.cfg.sync_period_s)),
                "command_to_rpdo_s": pct(self.command_rpdo_latency_s),
                "tpdo_wait_s": pct(self.tpdo_wait_s), "sync_to_state_publish_s": pct(self.publish_delay_s),
                "watchdog_stop_after_last_command_s": pct(self.watchdog_delay_s),
                "watchdog_s": self.cfg.watchdog_s, **dataclasses.asdict(self.counters),
                # the whole process (every thread; with --sim the simulated drives too) per SYNC cycle
                "cpu_per_cycle_s": ((time.process_time() - self._cpu_start[0])
                                    / max(self.counters.cycles - self._cpu_start[1], 1)) if self._cpu_start else None,
                "refused": self.refusals.total}

    # --- zero --------------------------------------------------------------------------------
    def set_zero(self) -> int:
        """Print the zero_counts that make the drives' present counts read as ``zero_pose``."""
        try:
            self._open()
            master = self.master
            master.goal = Goal.DISABLED
            for _ in range(3):
                master.send_rpdos()
                master.sync()
                master.wait_tpdos(0.1)
                time.sleep(self.cfg.sync_period_s)
            counts = np.array([r.position_counts for r in master.snapshot()], dtype=float)
        except DriveError as exc:
            say(f"{exc}")
            return 2 if isinstance(exc, BusOpenError) else 1
        finally:
            self.close()
        q_ref = kinematics.inverse(np.asarray(self.cfg.zero_pose), self.geom)
        a = self.geom.actuators
        zero = counts - np.asarray(a.direction) * np.asarray(a.counts_per_m) * q_ref
        zero = [int(round(z)) for z in zero]
        print(f"# the drives' counts {counts.astype(int).tolist()} at zero_pose {list(self.cfg.zero_pose)}")
        print(f"# (slides {np.round(q_ref * 1e3, 6).tolist()} mm); put this into [robot.actuators]:")
        print(f"zero_counts = {zero}")
        return 0


def _bounded_append(values: list, x, limit: int = 200_000) -> None:
    values.append(x)
    if len(values) > limit:
        del values[: limit // 2]


def run(config_path, sim: bool = True, stop_event: threading.Event | None = None) -> int:
    """Run the drive process on a system config file until ``stop_event`` is set (for tests and tools)."""
    return DriveProcess(SystemConfig(config_path), sim=sim, stop_event=stop_event).run()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="system config TOML (uses [drives], [zenoh] and the robot)")
    p.add_argument("--sim", action="store_true", default=None,
                   help="simulated drives and plant on a virtual CAN bus in this process")
    p.add_argument("--set-zero", action="store_true",
                   help="print the zero_counts that make the present position read as [drives].zero_pose")
    p.add_argument("--stats", metavar="JSON", help="write timing statistics (SYNC jitter, latencies) here at exit")
    p.add_argument("-v", "--verbose", action="store_true", help="log CANopen details")


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(name)s: %(message)s", stream=sys.stderr)
    stop = threading.Event()
    process = DriveProcess(SystemConfig(args.config), sim=args.sim, stop_event=stop, allow_realtime=True)
    if args.set_zero:
        return process.set_zero()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    status = process.run()
    if args.stats:
        import json
        with open(args.stats, "w") as f:
            json.dump(process.stats(), f, indent=2)
    return status


__all__ = ["DriveProcess", "DrivesConfig", "run", "add_arguments", "main"]
