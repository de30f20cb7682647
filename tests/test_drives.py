"""The CANopen master against the simulated drives, the safety guard, the setpoint
generator, and the drive process (in a thread and as a subprocess over zenoh)."""
import dataclasses
import json
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from bridges import cia402
from bridges.canopen_master import CanBusConfig, DriveError, DriveMaster, Goal, MasterSettings, Units
from bridges.cia402 import State
from bridges.drive_process import DriveProcess
from bridges.safety import CommandGuard, GuardConfig, SetpointGenerator
from bridges.sim_drive import SimDriveBus
from tse_fb import kinematics
from tse_fb.config import ConfigError, read_toml
from tse_fb.geometry import CENTRE_POSE, Actuators, Geometry
from tse_fb.messages import DriveCommand, DriveState, Estop, Truth, now_ns
from tse_fb.sysconfig import SystemConfig, loopback_mesh, write_config
from tse_fb.transport import Keys, Publisher, RefusalCounter, open_session, subscribe
from conftest import REPO, free_port_block, subprocess_env

GEOM = Geometry.reference()
Q0 = kinematics.inverse(np.asarray(CENTRE_POSE), GEOM)
PERIOD = 0.01
# slides inside travel and alpha limits that no plate pose fits (found by search, checked below)
UNASSEMBLABLE_Q = (0.030389, 0.035733, 0.027648, 0.044676, 0.03949, 0.004119)


# --- units ---------------------------------------------------------------------------------
def test_units_round_trip_with_direction_and_zero():
    act = Actuators(counts_per_m=(1.6e6, 1.6e6, 2e6, 2e6, 1e6, 1e6), zero_counts=(100, -200, 0, 5, 7, -9),
                    direction=(1, -1, 1, -1, 1, -1))
    u = Units(act)
    q = np.array([[0.01, 0.02, 0.03, 0.04, 0.0, -0.001], Q0])
    counts = u.q_to_counts(q)
    assert counts.shape == (2, 6) and counts.dtype == np.int64
    assert counts[0, 1] == -200 - 32000 and counts[0, 2] == 60000
    assert np.allclose(u.counts_to_q(counts), q, atol=1e-6 / 1.6)  # within one count
    assert u.velocity_to_m_s([16000, 16000, 0, 0, 0, 0])[:2] == pytest.approx([0.001, -0.001])
    assert u.speed_to_units(0.02, 0) == 320000  # 0.1 counts/s units


# --- master against the simulated drives ---------------------------------------------------
def run_cycles(master, n, targets=None):
    t = time.monotonic()
    for k in range(n):
        if targets is not None:
            master.set_targets(targets(k))
        master.send_rpdos()
        master.sync()
        master.wait_tpdos(0.02)
        t += PERIOD
        time.sleep(max(0.0, t - time.monotonic()))
    return master.snapshot()


def cycles_until(master, state, max_cycles=30):
    """Cycle until every drive reports ``state``; the readings then."""
    for _ in range(max_cycles):
        snap = run_cycles(master, 1)
        if all(r.state is state for r in snap):
            return snap
    raise AssertionError(f"drives not all {state.label}: {[r.state for r in snap]}")


@pytest.fixture
def drives():
    """Six simulated Accelnets at the centre pose's slides and a master, not yet started."""
    channel = f"test-drives-{uuid.uuid4().hex}"
    units = Units(GEOM.actuators)
    sim = SimDriveBus(channel, GEOM.actuators.node_ids, units.q_to_counts(Q0))
    masters = []

    def make(**settings):
        s = MasterSettings(**{"soft_limits_m": (0.0035, 0.048), **settings})
        m = DriveMaster(CanBusConfig("virtual", channel), GEOM.actuators, s).connect()
        masters.append(m)
        return m

    try:
        yield sim, make
    finally:
        for m in masters:
            m.close()
        sim.close()


def test_master_enables_all_six_and_follows_csp_targets(drives):
    sim, make = drives
    master = make()
    master.start()
    snap = cycles_until(master, State.OPERATION_ENABLED, 12)  # 3 transitions, one SYNC each way
    assert all(sim[n].nmt_state == "OPERATIONAL" for n in GEOM.actuators.node_ids)
    assert np.allclose(master.positions_m(snap), Q0, atol=1e-6)  # enabling did not move anything
    u = master.units
    goal = Q0 + np.array([1, -1, 1, -1, 1, -1]) * 0.5e-3
    snap = run_cycles(master, 40, lambda k: u.q_to_counts(Q0 + (goal - Q0) * min(1.0, (k + 1) / 30)))
    assert np.allclose(master.positions_m(snap), goal, atol=5e-6)
    # the drives were configured over SDO as the master asked
    node = sim[GEOM.actuators.node_ids[0]]
    assert node._get(cia402.INTERPOLATION_PERIOD, 1) == 10 and node._get(cia402.MODES_OF_OPERATION) == 8
    assert node._get(cia402.QUICK_STOP_OPTION) == 6
    master.shutdown()
    assert all(r.state in (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON) for r in master.snapshot())


def test_master_quick_stop_holds_and_fault_reset_recovers(drives):
    sim, make = drives
    master = make()
    master.start()
    cycles_until(master, State.OPERATION_ENABLED)
    master.goal = Goal.QUICK_STOPPED
    cycles_until(master, State.QUICK_STOP_ACTIVE, 3)
    snap = run_cycles(master, 5)
    assert all(r.state is State.QUICK_STOP_ACTIVE for r in snap)  # option code 6: stop and hold
    master.goal = Goal.ENABLED
    cycles_until(master, State.OPERATION_ENABLED, 3)  # transition 16
    # a jammed axis builds a following error until the drive faults and says so by EMCY
    nid = GEOM.actuators.node_ids[2]
    sim[nid].jam()
    u = master.units
    run_cycles(master, 40, lambda k: u.q_to_counts(Q0 + 0.0002 * (k + 1)))
    r = master.snapshot()[2]
    assert r.state is State.FAULT and r.fault_code == cia402.EMCY_FOLLOWING_ERROR
    sim[nid].jam(False)
    master.reset_faults = True
    snap = cycles_until(master, State.OPERATION_ENABLED, 15)  # 15, 2, 3, 4
    assert snap[2].fault_code == 0


def test_master_profile_position_handshake(drives):
    sim, make = drives
    master = make(mode="pp")
    master.start()
    cycles_until(master, State.OPERATION_ENABLED)
    goal = master.units.q_to_counts(Q0 + 1e-3)
    snap = run_cycles(master, 30, lambda k: goal)  # 1 mm at 20 mm/s with 0.5 m/s^2 ramps: ~0.09 s
    assert [r.position_counts for r in snap] == pytest.approx(list(goal), abs=3)
    assert all(r.statusword & cia402.SW_TARGET_REACHED for r in snap)
    assert sim[1]._get(cia402.MODES_OF_OPERATION) == cia402.MODE_PROFILE_POSITION


@pytest.mark.parametrize("mode, advertised, names", [
    ("csp", 0x21, "pp, hm"),     # bits 0 and 5: no cyclic synchronous position (bit 7)
    ("pp", 0x80, "csp"),         # bit 7 only: no profile position (bit 0)
])
def test_master_refuses_a_mode_the_drive_does_not_advertise(drives, mode, advertised, names):
    sim, make = drives
    sim[4].node.data_store[cia402.SUPPORTED_DRIVE_MODES] = {0: advertised.to_bytes(4, "little")}
    master = make(mode=mode)
    number = {"csp": 8, "pp": 1}[mode]
    with pytest.raises(DriveError, match=rf"drive node 4 does not support the configured mode '{mode}' "
                                         rf"\(0x6060 = {number}\): its 0x6502 = 0x{advertised:08X} "
                                         rf"advertises {names}$"):
        master.start()
    assert sim[4]._get(cia402.MODES_OF_OPERATION) == 0  # nothing written to the drive that cannot


def test_master_settings_refuse_a_quick_stop_option_outside_the_standard():
    with pytest.raises(ValueError, match=r"quick_stop_option: .*0x605A must be one of 0-8 .*got 9"):
        MasterSettings(quick_stop_option=9)


@pytest.mark.parametrize("option, between", [
    (2, {State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON}),  # 12 by itself, then 2, 3, 4
    (6, set()),                                                                     # 16
])
def test_master_re_enables_after_a_quick_stop_as_the_option_code_says(drives, option, between):
    sim, make = drives
    master = make(quick_stop_option=option, quick_stop_decel_m_s2=0.1)  # 10 mm/s stop in 0.1 s
    master.start()
    assert all(d._get(cia402.QUICK_STOP_OPTION) == option for d in sim.drives.values())
    cycles_until(master, State.OPERATION_ENABLED)
    u = master.units
    # all slides ramped at 10 mm/s for 20 cycles at least; a starved drive thread simulates less time per
    # late SYNC, so go on (the same ramp) until they are at speed
    for k in range(60):
        snap = run_cycles(master, 1, lambda _: u.q_to_counts(Q0 + 1e-4 * (k + 1)))
        if k >= 19 and all(abs(r.velocity_units) * 0.1 > 10000 for r in snap):
            break
    assert all(abs(r.velocity_units) * 0.1 > 10000 for r in master.snapshot())
    master.goal = Goal.QUICK_STOPPED
    snap = run_cycles(master, 2)
    assert all(r.state is State.QUICK_STOP_ACTIVE for r in snap)
    master.goal = Goal.ENABLED  # at once, while the drives are still ramping down
    states, words = [], []
    for _ in range(30):
        snap = run_cycles(master, 1)
        states.append({r.state for r in snap})
        words.append(set(master._cw.values()))
        if states[-1] == {State.OPERATION_ENABLED}:
            break
    assert states[-1] == {State.OPERATION_ENABLED}
    assert set().union(*states) - {State.QUICK_STOP_ACTIVE, State.OPERATION_ENABLED} == between
    stopping = [w for s, w in zip(states, words) if s == {State.QUICK_STOP_ACTIVE}]
    # option 2: the quick stop held until the drives ended it (no disable voltage that lets them coast);
    # option 6: at rest the drives are told enable operation (16)
    assert set().union(*stopping) <= ({0x02} if option == 2 else {0x02, 0x0F})
    held = master.positions_m(snap)
    run_cycles(master, 5)  # enabled again, the target is where the drives stopped: nothing moves
    assert np.allclose(master.positions_m(), held, atol=2e-6)
    assert np.all(held > Q0 + 2e-3)  # they stopped on the ramp, beyond the last target before it


def test_master_names_a_drive_that_does_not_boot(drives):
    sim, make = drives
    sim.drives.pop(6).node.remove_network()  # node 6 is not on the bus
    master = make(boot_timeout_s=0.3)
    with pytest.raises(DriveError, match=r"node\(s\) \[6\] sent no boot-up"):
        master.start()


def test_master_refuses_a_period_the_drive_cannot_take(drives):
    sim, make = drives
    master = make(sync_period_s=0.0005)
    with pytest.raises(DriveError, match="0x60C2"):
        master.start()


# --- the guard and the setpoint generator --------------------------------------------------
def make_guard(**kw):
    guard = CommandGuard(GEOM, GuardConfig(PERIOD, **kw))
    guard.rebase(Q0)
    return guard


def test_guard_accepts_a_good_command_and_knows_its_pose():
    v = make_guard().check(1, now_ns(), "c", Q0, now_ns(), claim="k")
    assert v.accepted and not v.clamped and np.allclose(v.pose, CENTRE_POSE, atol=1e-9)


@pytest.mark.parametrize("mutate, kind, text", [
    (lambda q: q.__setitem__(2, float("nan")), "not finite", "q_target_m[2] (sA2) = nan is not finite"),
    (lambda q: q.__setitem__(3, 0.06), "limits", "scissor 2 alpha"),
    (lambda q: (q.__setitem__(0, 0.050), q.__setitem__(1, 0.015)), "limits", "travel limit"),
    (lambda q: q.__setitem__(slice(None), UNASSEMBLABLE_Q), "workspace", "outside the workspace"),
])
def test_guard_refusals_name_what_they_refused(mutate, kind, text):
    q = Q0.copy()
    mutate(q)
    v = make_guard().check(7, now_ns(), "ctl", q, now_ns(), claim="k")
    assert not v.accepted and v.kind == kind and text in v.message and "command seq 7 from 'ctl'" in v.message


def test_unassemblable_slides_pass_the_slide_check():
    kinematics.check_q(np.array(UNASSEMBLABLE_Q), GEOM)
    with pytest.raises(kinematics.WorkspaceError):
        kinematics.forward(np.array(UNASSEMBLABLE_Q), GEOM)


def test_guard_refuses_stale_future_and_out_of_order_commands():
    guard, now = make_guard(max_command_age_s=0.1), now_ns()
    v = guard.check(1, now - 300_000_000, "c", Q0, now, claim="k")
    assert not v.accepted and v.kind == "stale" and "0.300 s ago" in v.message
    v = guard.check(1, now + 300_000_000, "c", Q0, now, claim="k")
    assert not v.accepted and "in the future" in v.message
    assert guard.check(2, now, "c", Q0, now, claim="k").accepted
    v = guard.check(2, now, "c", Q0, now, claim="k")  # ordered by the claimant's own seq, not by stamps
    assert not v.accepted and "out of order" in v.message
    assert guard.check(3, now - 1_000_000, "c", Q0, now, claim="k").accepted


def test_guard_clamps_or_refuses_too_fast_steps():
    now = now_ns()
    far = Q0.copy()
    far[4] += 0.002  # 2 mm in one 10 ms step: 0.2 m/s against 0.02 m/s
    v = make_guard().check(1, now, "c", far, now, claim="k")
    assert v.accepted and v.clamped and "sA3" in v.message and "0.2000 m/s" in v.message
    v = make_guard(speed_policy="refuse").check(1, now, "c", far, now, claim="k")
    assert not v.accepted and v.kind == "speed" and "refused" in v.message
    slow = Q0.copy()
    slow[4] += 0.00015  # 0.015 m/s
    assert not make_guard(speed_policy="refuse").check(1, now, "c", slow, now, claim="k").clamped


def test_setpoint_generator_respects_speed_and_acceleration():
    vmax, amax = 0.02, 1.0
    gen = SetpointGenerator(Q0, PERIOD, vmax, amax)
    target = Q0 + np.array([3, -1.5, 0, 0.5, 1, -3]) * 1e-3
    path = [Q0]
    for _ in range(60):
        path.append(gen.plan(target))
        gen.commit()
    path = np.array(path)
    v = np.diff(path, axis=0) / PERIOD
    assert np.max(np.abs(v)) <= vmax * (1 + 1e-9)
    assert np.max(np.abs(np.diff(v, axis=0))) <= amax * PERIOD * (1 + 1e-9) + 1e-12
    assert np.allclose(path[-1], target, atol=1e-12)        # arrives exactly, no overshoot
    moving = target != Q0
    d = (path - Q0)[:, moving] / (target - Q0)[moving]
    assert np.allclose(d, d[:, :1]) and np.all(path[:, ~moving] == Q0[~moving])  # a straight line in q


# --- the drive process ---------------------------------------------------------------------
def process_config(tmp_path: Path, **drives) -> Path:
    data = read_toml(REPO / "configs" / "sim.toml")
    data["robot_file"] = str(REPO / "configs" / "robot_reference.toml")
    data["drives"]["plant_file"] = str(REPO / "configs" / "plant_default.toml")
    data["drives"].update(drives)
    data = loopback_mesh(data, free_port_block(2), ("drives", "control"))
    return write_config(data, tmp_path / "config.toml")


class Peer:
    """A test session on the drive process's zenoh network: commands out, state and truth in."""

    def __init__(self, session, keys):
        self.session, self.keys = session, keys
        self.states: list[DriveState] = []
        self.truth: list[Truth] = []
        rc = RefusalCounter()
        self.subs = [subscribe(session, keys, DriveState, self.states.append, rc),
                     subscribe(session, keys, Truth, self.truth.append, rc)]
        self.cmd = Publisher(session, keys, DriveCommand)
        self.estop = Publisher(session, keys, Estop)
        self.seq = 0
        self.claim_id = uuid.uuid4().hex

    def command(self, q, stamp_ns=None):
        self.seq += 1
        self.cmd.put(DriveCommand(seq=self.seq, stamp_ns=stamp_ns or now_ns(), q_target_m=tuple(map(float, q)),
                                  sender="test", claim_id=self.claim_id))

    def raw(self, payload: bytes):
        self.session.put(self.keys.drives_command, payload)

    def wait(self, pred, timeout=2.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.states and pred(self.states[-1]):
                return self.states[-1]
            time.sleep(0.005)
        raise AssertionError(f"state not reached in {timeout} s; last: {self.states[-1] if self.states else None}")


@pytest.fixture
def process(tmp_path, request):
    """The drive process with --sim in a thread, and a peer session (``[drives]`` keys by indirect param)."""
    path = process_config(tmp_path, **getattr(request, "param", {}))
    system = SystemConfig(path)
    stop = threading.Event()
    proc = DriveProcess(system, sim=True, stop_event=stop)
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault("rc", proc.run()), daemon=True)
    thread.start()
    try:
        assert proc.ready.wait(15), "drive process did not start"
        zcfg = system.zenoh("control")
        with open_session(zcfg) as session:
            peer = Peer(session, Keys(zcfg.prefix))
            peer.wait(lambda s: s.enabled)
            yield proc, peer
    finally:
        stop.set()
        thread.join(10)
    assert not thread.is_alive() and result.get("rc") == 0


def hold(peer, q, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        peer.command(q)
        time.sleep(PERIOD)


def test_process_holds_before_the_first_command_then_follows(process):
    proc, peer = process
    time.sleep(0.25)  # longer than the watchdog: holding without commands is not a trip
    s = peer.states[-1]
    assert s.enabled and s.stop_reason == "" and set(s.cia402_state) == {"OPERATION_ENABLED"}
    assert np.allclose(s.q_m, Q0, atol=1e-6)
    goal = Q0 + np.array([1, 1, 1, 1, 1, 1]) * 0.4e-3  # all slides out: the plate goes down
    hold(peer, goal, 0.25)
    s = peer.wait(lambda s: np.allclose(s.q_m, goal, atol=2e-6) and s.last_command_seq == peer.seq)
    assert s.refused_commands == 0
    assert s.clamped_commands >= 1  # the first 0.4 mm step asked 0.04 m/s and was approached at 0.02
    assert np.allclose(s.q_demand_m, goal, atol=1e-9)  # CSP: the latched setpoint, here the goal reached
    # while moving, each state's demand lies ahead of the slides, toward where the next state finds them
    moving = [(a, b) for a, b in zip(peer.states, peer.states[1:]) if b.seq == a.seq + 1
              and np.abs(np.subtract(b.q_m, a.q_m)).min() > 20e-6]
    assert moving
    for a, b in moving:
        assert np.all(np.sign(np.subtract(a.q_demand_m, a.q_m)) == np.sign(np.subtract(b.q_m, a.q_m))), (a, b)
    t = peer.truth[-1]
    assert t.pose[2] < 1.17316 and np.allclose(t.markers_base_m, kinematics.markers(
        np.asarray(t.pose), proc.plant.geometry), atol=1e-12)
    # one state per SYNC: consecutive cycle numbers, each stamped with its SYNC's time (the
    # period's jitter is benchmarks/bench_drives.py's to measure, not a unit test's)
    last = peer.states[-50:]
    assert [m.seq for m in last] == list(range(last[0].seq, last[0].seq + 50))
    sync = list(proc.sync_ns)
    first = sync.index(last[0].stamp_ns)
    assert [m.stamp_ns for m in last] == sync[first:first + 50]
    span_s = (last[-1].stamp_ns - last[0].stamp_ns) * 1e-9
    assert span_s >= 49 * PERIOD * 0.95          # never faster than the SYNC period


@pytest.mark.parametrize("process", [{"mode": "pp"}], indirect=True)
def test_process_in_profile_position_mode(process):
    proc, peer = process
    assert proc.master.mode == cia402.MODE_PROFILE_POSITION
    goal = Q0 + np.array([-1, 1, -1, 1, 0.5, 0.5]) * 0.5e-3
    hold(peer, goal, 0.3)  # the drive's own profile (0x6081 = the slide speed limit) gets there
    s = peer.wait(lambda s: np.allclose(s.q_m, goal, atol=2e-6))
    assert s.refused_commands == 0 and all(abs(v) < 1e-9 for v in s.qdot_m_s)
    assert s.q_demand_m == ()  # the drive plans its own motion: no demand to extrapolate along


def quick_stop_frames(channel, nodes):
    """Record when every node's RPDO1 first carries the quick-stop controlword."""
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    seen: dict[int, float] = {}
    done = threading.Event()

    def listen():
        while not done.is_set():
            m = bus.recv(0.05)
            if m is not None and 0x200 < m.arbitration_id <= 0x27F:
                nid = m.arbitration_id - 0x200
                if nid in nodes and nid not in seen and m.data[0] & 0x8F == 0x02:
                    seen[nid] = m.timestamp
    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    return seen, done, bus, thread


def test_watchdog_quick_stops_all_six_within_watchdog_plus_a_cycle(process):
    proc, peer = process
    nodes = set(GEOM.actuators.node_ids)
    seen, done, bus, thread = quick_stop_frames(proc.master.bus_config.channel, nodes)
    try:
        hold(peer, Q0, 0.15)
        s = peer.wait(lambda s: s.stop_reason.startswith("watchdog"), timeout=1.0)
        time.sleep(0.05)
    finally:
        done.set()
        thread.join()
        bus.shutdown()
    assert set(seen) == nodes
    # CAN timestamps are the host wall clock, as is the process's record of the last obeyed command;
    # the quick stop goes out when the watchdog runs out, the drives latch it at the next SYNC
    after_last = max(seen.values()) - proc.last_obeyed_ns * 1e-9
    assert proc.cfg.watchdog_s < after_last <= proc.cfg.watchdog_s + PERIOD, after_last
    assert "watchdog_s 0.1" in s.stop_reason and not s.enabled
    peer.wait(lambda s: set(s.cia402_state) == {"QUICK_STOP_ACTIVE"})
    hold(peer, Q0, 0.1)  # a live controller again: motion resumes
    s = peer.wait(lambda s: s.enabled and s.stop_reason == "")
    assert set(s.cia402_state) == {"OPERATION_ENABLED"}


def test_estop_latches_until_released(process):
    proc, peer = process
    hold(peer, Q0, 0.05)
    peer.estop.put(Estop(seq=1, stamp_ns=now_ns(), sender="operator", reason="hand in the machine"))
    s = peer.wait(lambda s: set(s.cia402_state) == {"QUICK_STOP_ACTIVE"})
    assert s.stop_reason == "estop from 'operator': hand in the machine" and not s.enabled
    refused = s.refused_commands
    hold(peer, Q0, 0.15)  # no watchdog business while stopped, and no motion
    s = peer.wait(lambda s: s.refused_commands > refused)
    assert "drives stopped (estop from 'operator'" in s.last_refusal and set(s.cia402_state) == {"QUICK_STOP_ACTIVE"}
    peer.estop.put(Estop(seq=2, stamp_ns=now_ns() - 5_000_000_000, sender="operator", release=True))  # replayed
    s = peer.wait(lambda s: "estop release seq 2 from 'operator' refused: stamped 5.0" in s.last_refusal)
    assert s.stop_reason.startswith("estop from 'operator'")
    peer.estop.put(Estop(seq=3, stamp_ns=now_ns(), sender="operator", release=True))
    peer.wait(lambda s: s.stop_reason == "released; waiting for a command")
    hold(peer, Q0, 0.1)
    assert peer.wait(lambda s: s.enabled).stop_reason == ""


def test_drive_fault_stops_all_six_and_names_the_drive(process):
    proc, peer = process
    hold(peer, Q0, 0.05)
    proc.simbus[3].inject_fault("following_error")
    s = peer.wait(lambda s: s.stop_reason.startswith("drive fault"))
    assert s.stop_reason == "drive fault on node 3 (sA2): EMCY 0x8611 following error too large"
    assert s.fault_codes[2] == 0x8611 and not s.enabled
    s = peer.wait(lambda s: s.cia402_state[2] == "FAULT" and all(
        x == "QUICK_STOP_ACTIVE" for i, x in enumerate(s.cia402_state) if i != 2))
    peer.estop.put(Estop(seq=1, stamp_ns=now_ns(), sender="operator", release=True))  # resets the fault
    peer.wait(lambda s: s.fault_codes[2] == 0 and s.cia402_state[2] != "FAULT")
    hold(peer, Q0, 0.15)
    s = peer.wait(lambda s: s.enabled)
    assert set(s.cia402_state) == {"OPERATION_ENABLED"} and s.stop_reason == ""


def test_a_silent_drive_stops_all_six(process):
    proc, peer = process
    hold(peer, Q0, 0.05)
    proc.simbus[4].unplug()  # node 4 no longer answers SYNC
    s = peer.wait(lambda s: "silent" in s.stop_reason)
    assert s.stop_reason.startswith("drive node 4 (sB2) silent: no TPDO for 11 cycles") and not s.enabled
    s = peer.wait(lambda s: all(x == "QUICK_STOP_ACTIVE" for i, x in enumerate(s.cia402_state) if i != 3))


def test_refused_commands_over_zenoh_name_the_value(process):
    proc, peer = process
    hold(peer, Q0, 0.05)
    cases = []
    bad = Q0.copy()
    bad[1] = 0.06
    cases.append((lambda: peer.command(bad), "scissor 1 alpha"))
    cases.append((lambda: peer.command(UNASSEMBLABLE_Q), "outside the workspace"))
    cases.append((lambda: peer.command(Q0, stamp_ns=now_ns() - 2_000_000_000), "stale: stamped 2.0"))
    cases.append((lambda: peer.raw(b"{not json"), "not valid JSON"))
    # JSON has no NaN; an infinite number is refused at decode, naming the field
    payload = json.dumps({"seq": 99, "stamp_ns": now_ns(), "q_target_m": [1e999] + [0.03] * 5}).encode()
    cases.append((lambda: peer.raw(payload.replace(b"Infinity", b"1e999")), "out of range - at `$.q_target_m[0]`"))
    cases.append((lambda: peer.raw(b'{"seq": 1, "stamp_ns": 5, "q_target_m": [0.03, 0.03]}'), "DriveCommand"))
    for send, text in cases:
        before = peer.states[-1].refused_commands
        send()
        s = peer.wait(lambda s: s.refused_commands == before + 1)
        assert text in s.last_refusal, (text, s.last_refusal)
    hold(peer, Q0, 0.05)
    s = peer.states[-1]
    assert s.enabled and np.allclose(s.q_m, Q0, atol=2e-6)  # none of them moved anything


# --- config errors and the real subprocess -------------------------------------------------
def test_drives_config_errors_name_field_and_value(tmp_path):
    with pytest.raises(ConfigError, match=r"drives.sync_period_s = 0.0105 must be a whole number"):
        DriveProcess(SystemConfig(process_config(tmp_path, sync_period_s=0.0105)))
    with pytest.raises(ConfigError, match=r"drives.mode must be one of \['csp', 'pp'\], got 'cst'"):
        DriveProcess(SystemConfig(process_config(tmp_path, mode="cst")))
    with pytest.raises(ConfigError, match=r"unknown key drives.watchdog = 0.1"):
        DriveProcess(SystemConfig(process_config(tmp_path, watchdog=0.1)))
    env = subprocess_env()
    out = subprocess.run([sys.executable, "-m", "tse_fb", "drives", str(process_config(tmp_path, watchdog_s=-1.0)),
                          "--sim"], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 2 and "drives.watchdog_s = -1.0 must be > 0" in out.stderr
    assert "Traceback" not in out.stderr


def test_drive_process_subprocess_over_zenoh(tmp_path):
    path = process_config(tmp_path)
    system = SystemConfig(path)
    proc = subprocess.Popen([sys.executable, "-m", "tse_fb", "drives", str(path), "--sim"], env=subprocess_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        zcfg = system.zenoh("control")
        with open_session(zcfg) as session:
            peer = Peer(session, Keys(zcfg.prefix))
            peer.wait(lambda s: s.enabled, timeout=30)
            goal = Q0 + np.array([1, -1, 0, 0, -1, 1]) * 0.3e-3
            hold(peer, goal, 0.4)
            s = peer.wait(lambda s: np.allclose(s.q_m, goal, atol=2e-6) and s.last_command_seq == peer.seq)
            assert s.refused_commands == 0
            assert peer.truth and abs(peer.truth[-1].pose[2] - CENTRE_POSE[2]) < 0.01
            for sub in peer.subs:
                sub.undeclare()
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "drives: stopped after" in err and "Traceback" not in err


def test_set_zero_prints_the_zero_counts_of_the_present_position(tmp_path):
    """--set-zero: the simulated robot stands at the centre pose's slides; with zero_pose a
    little higher, zero_counts must shift by exactly the slide difference in counts."""
    pose = (0.0, 0.0, 1.18, 0.0, 0.0, 0.0)
    path = process_config(tmp_path, zero_pose=list(pose))
    out = subprocess.run([sys.executable, "-m", "tse_fb", "drives", str(path), "--sim", "--set-zero"],
                         capture_output=True, text=True, env=subprocess_env(), timeout=60)
    assert out.returncode == 0, out.stderr
    line = [x for x in out.stdout.splitlines() if x.startswith("zero_counts = ")][0]
    zero = np.array(json.loads(line.split("=", 1)[1]))
    a = GEOM.actuators
    counts_now = Units(a).q_to_counts(Q0)  # where the simulation starts
    expected = counts_now - np.asarray(a.counts_per_m) * kinematics.inverse(np.asarray(pose), GEOM)
    assert np.all(np.abs(zero - expected) <= 1)
    # with those zero counts the present position reads as zero_pose's slides
    units = Units(dataclasses.replace(a, zero_counts=tuple(int(z) for z in zero)))
    assert np.allclose(units.counts_to_q(counts_now), kinematics.inverse(np.asarray(pose), GEOM), atol=1e-6)


def test_missing_can_adapter_is_one_line_naming_it(tmp_path):
    path = process_config(tmp_path, backend="can", can_interface="no-such-adapter", can_channel=0)
    out = subprocess.run([sys.executable, "-m", "tse_fb", "drives", str(path)], capture_output=True, text=True,
                         env=subprocess_env(), timeout=60)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "cannot open CAN interface 'no-such-adapter' channel 0" in out.stderr
