"""Heartbeats: the master's SDO set-up of 0x1016/0x1017/0x1029/0x6007, the simulated drives'
reaction to a lost master, and, as real processes on a python-can-remote bus, kill -9 of the
drive process (the drives quick-stop by themselves) and of the drives (the master stops)."""
import os
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import canopen
import numpy as np
import pytest

from bridges import heartbeat
from bridges.canopen_master import CanBusConfig, DriveError, DriveMaster, MasterSettings, Units
from bridges.cia402 import State, decode_state
from bridges.sim_drive import SimDriveBus
from tse_fb import kinematics
from tse_fb.config import read_toml
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.sysconfig import SystemConfig, free_port, loopback_mesh, write_config
from tse_fb.transport import Keys, open_session
from conftest import REPO, free_port_block, subprocess_env
from test_drives import Peer, cycles_until, run_cycles

GEOM = Geometry.reference()
Q0 = kinematics.inverse(np.asarray(CENTRE_POSE), GEOM)
NODES = GEOM.actuators.node_ids
MASTER_HB_S = 0.05   # the drives quick-stop 3 x 0.05 = 0.15 s after the master's last heartbeat
DRIVE_HB_S = 0.02    # the master stops 3 x 0.02 = 0.06 s after a drive's last heartbeat
QUICK_STOP_DONE_S = 3 * MASTER_HB_S + 0.02 / 1.0 + 0.05  # + ramp from 20 mm/s at 1 m/s^2 + SDO polling and ticks
HEARTBEAT_LOST_S = 3 * DRIVE_HB_S + 2 * 0.01 + 0.05      # + two SYNC cycles + zenoh delivery
STOPPED = (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)


@pytest.fixture
def drives():
    channel = f"test-hb-{uuid.uuid4().hex}"
    made = []

    def make(heartbeat_objects=True, **settings):
        sim = SimDriveBus(channel, NODES, Units(GEOM.actuators).q_to_counts(Q0), heartbeat_objects=heartbeat_objects)
        s = MasterSettings(**{"soft_limits_m": (0.0035, 0.048), "master_heartbeat_s": MASTER_HB_S,
                              "drive_heartbeat_s": DRIVE_HB_S, **settings})
        master = DriveMaster(CanBusConfig("virtual", channel), GEOM.actuators, s).connect()
        made.append((sim, master))
        return sim, master

    try:
        yield make
    finally:
        for sim, master in made:
            master.close()
            sim.close()


def _upload(master, nid, index, sub):
    fmt = heartbeat.OBJECT_FORMATS[index]
    return fmt.unpack(master.nodes[nid].sdo.upload(index, sub)[:fmt.size])[0]


def test_master_writes_and_reads_back_the_heartbeat_objects(drives):
    sim, master = drives()
    master.start()
    for nid in NODES:
        assert _upload(master, nid, heartbeat.CONSUMER_HEARTBEAT_TIME, 1) == (127 << 16) | 150
        assert _upload(master, nid, heartbeat.PRODUCER_HEARTBEAT_TIME, 0) == 20
        assert _upload(master, nid, heartbeat.ERROR_BEHAVIOUR, 1) == 0
        assert _upload(master, nid, heartbeat.ABORT_CONNECTION_OPTION, 0) == 3
    time.sleep(0.1)  # the drives' heartbeats come in, operational
    assert set(master.heartbeat_seen) == set(NODES)
    assert master.heartbeat_problem() is None


def test_master_refuses_a_drive_without_a_heartbeat_consumer(drives):
    sim, master = drives(heartbeat_objects=False)
    with pytest.raises(DriveError, match=r"drive node 1 0x1016:01 .*refused.*lacks this object.*master_heartbeat_s = 0"):
        master.start()


def test_sim_drive_refuses_an_abort_option_out_of_range(drives):
    sim, master = drives()
    master.start()
    with pytest.raises(canopen.sdo.SdoAbortedError):
        master.nodes[1].sdo.download(heartbeat.ABORT_CONNECTION_OPTION, 0, struct.pack("<h", 4))


def test_drives_quick_stop_when_the_master_heartbeat_stops(drives):
    sim, master = drives()
    master.start()
    assert cycles_until(master, State.OPERATION_ENABLED), [r.state for r in master.snapshot()]
    run_cycles(master, 5)
    t_last = time.monotonic()  # no more SYNC, no more master heartbeat from here
    while time.monotonic() - t_last < 1.0 and not all(d.state in STOPPED for d in sim.drives.values()):
        sim.run_alone()
        time.sleep(0.002)
    t_stop = time.monotonic() - t_last
    assert all(d.state is State.QUICK_STOP_ACTIVE for d in sim.drives.values()), [d.state for d in sim.drives.values()]
    assert 3 * MASTER_HB_S - 0.06 <= t_stop <= 3 * MASTER_HB_S + 0.03, t_stop  # within one heartbeat of 0.15 s
    assert all(d.nmt_state == "PRE-OPERATIONAL" for d in sim.drives.values())  # 0x1029:1 = 0
    assert all("0x6007 = 3" in d.communication_lost for d in sim.drives.values())
    time.sleep(0.05)
    assert {r.fault_code for r in master.snapshot()} == {heartbeat.EMCY_HEARTBEAT}  # EMCY 0x8130 from each


def test_master_names_a_drive_whose_heartbeat_stops(drives):
    sim, master = drives()
    master.start()
    time.sleep(0.1)
    assert master.heartbeat_problem() is None
    sim[3].node.nmt.stop_heartbeat()
    time.sleep(0.1)
    nid, why = master.heartbeat_problem()
    assert nid == 3 and "heartbeat lost" in why and "limit 0.06 s" in why


# --- real processes on a python-can-remote bus ------------------------------------------------
def _config(tmp_path: Path, port: int, drive_heartbeat_s: float = DRIVE_HB_S) -> Path:
    data = read_toml(REPO / "configs" / "sim.toml")
    data["robot_file"] = str(REPO / "configs" / "robot_reference.toml")
    data["drives"].update(backend="can", can_interface="remote", can_channel=f"127.0.0.1:{port}",
                          master_heartbeat_s=MASTER_HB_S, drive_heartbeat_s=drive_heartbeat_s, realtime_priority=0)
    data = loopback_mesh(data, free_port_block(2), ("drives", "control"))
    return write_config(data, tmp_path / "config.toml")


def _wait_port(port: int, timeout: float = 15.0) -> None:
    import socket
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"CAN server on 127.0.0.1:{port} did not start")


class Rig:
    """CAN server, simulated drives and drive process as processes; a zenoh peer; an SDO observer."""

    def __init__(self, tmp_path: Path, drive_heartbeat_s: float = DRIVE_HB_S):
        self.port = free_port()
        self.path = _config(tmp_path, self.port, drive_heartbeat_s)
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs = tmp_path
        self.observer = None

    def start(self, name, argv):
        log = open(self.logs / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen(argv, env=subprocess_env(), stdout=log, stderr=subprocess.STDOUT)

    def __enter__(self):
        self.start("can", [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", f"hb-{uuid.uuid4().hex}",
                           "-H", "127.0.0.1", "-p", str(self.port)])
        _wait_port(self.port)
        self.start("sim", [sys.executable, "-m", "tse_fb", "sim-drives", str(self.path)])
        time.sleep(1.0)  # the drives boot before the master resets them
        self.start("drives", [sys.executable, "-m", "tse_fb", "drives", str(self.path)])
        return self

    def observe(self):
        """A bus client of our own that reads the drives over SDO (works in pre-operational too)."""
        net = canopen.Network()
        net.connect(interface="remote", channel=f"127.0.0.1:{self.port}")
        self.observer = net
        nodes = {}
        for nid in NODES:
            sdo = canopen.sdo.SdoClient(0x600 + nid, 0x580 + nid, canopen.ObjectDictionary())
            sdo.network = net
            net.subscribe(0x580 + nid, sdo.on_response)
            sdo.RESPONSE_TIMEOUT = 0.3
            nodes[nid] = sdo
        return nodes

    def log(self, name):
        return (self.logs / f"{name}.log").read_text()

    def __exit__(self, *exc):
        if self.observer is not None:
            self.observer.disconnect()
        for name in ("drives", "sim", "can"):
            p = self.procs.get(name)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)


def _statuses(nodes):
    out = {}
    for nid, sdo in nodes.items():
        sw = struct.unpack("<H", sdo.upload(0x6041, 0)[:2])[0]
        vel = struct.unpack("<i", sdo.upload(0x606C, 0)[:4])[0]
        out[nid] = (decode_state(sw), vel)
    return out


def kill_master_and_time_quick_stop(tmp_path: Path) -> float:
    """Enable and move the drives through the drive process, kill -9 it, and return the seconds
    from the kill to the first SDO reading with every drive stopped (for the benchmark too)."""
    # The drives' own heartbeat is not what this measures: slower (0.15 s to lost), so that a loaded
    # machine delaying the sim-drives' heartbeats through the CAN server cannot stop the drives first.
    with Rig(tmp_path, drive_heartbeat_s=0.05) as rig:
        system = SystemConfig(rig.path)
        zcfg = system.zenoh("control")
        with open_session(zcfg) as session:
            peer = Peer(session, Keys(zcfg.prefix))
            peer.wait(lambda s: s.enabled, timeout=40)
            nodes = rig.observe()
            commanding = threading.Event()

            def command():  # towards a goal 4 mm away, within the watchdog, until the kill
                while not commanding.is_set():
                    peer.command(Q0 + 0.004)
                    time.sleep(0.01)

            sender = threading.Thread(target=command, daemon=True)
            sender.start()
            try:
                time.sleep(0.15)  # moving when the process dies
                assert peer.states[-1].enabled and not peer.states[-1].stop_reason, peer.states[-1]
                before = _statuses(nodes)
                assert all(s is State.OPERATION_ENABLED for s, _ in before.values()), before
                rig.procs["drives"].send_signal(signal.SIGKILL)
                t_kill = time.monotonic()
            finally:
                commanding.set()
                sender.join(2)
            rig.procs["drives"].wait(5)
            seen = None
            while time.monotonic() - t_kill < 2.0:
                now = _statuses(nodes)
                if all(s in STOPPED and v == 0 for s, v in now.values()):
                    seen = time.monotonic() - t_kill
                    break
            assert seen is not None, f"drives not stopped 2 s after kill -9 of the drive process: {now}"
            for sub in peer.subs:
                sub.undeclare()
        assert "heartbeat silent" in rig.log("sim") or rig.procs["sim"].poll() is None
        return seen


def test_kill_9_of_the_drive_process_quick_stops_the_drives(tmp_path):
    t = kill_master_and_time_quick_stop(tmp_path)
    print(f"kill -9 of the drive process -> every drive quick-stopped and standing: {t * 1e3:.1f} ms "
          f"(stated: 3 x master_heartbeat_s = {3 * MASTER_HB_S * 1e3:.0f} ms + ramp)")
    assert t <= QUICK_STOP_DONE_S, t


def test_kill_9_of_the_drives_stops_the_drive_process_naming_the_heartbeat(tmp_path):
    with Rig(tmp_path) as rig:
        system = SystemConfig(rig.path)
        zcfg = system.zenoh("control")
        with open_session(zcfg) as session:
            peer = Peer(session, Keys(zcfg.prefix))
            peer.wait(lambda s: s.enabled, timeout=40)
            rig.procs["sim"].send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            s = peer.wait(lambda s: bool(s.stop_reason), timeout=2.0)
            t = time.monotonic() - t_kill
            for sub in peer.subs:
                sub.undeclare()
        print(f"kill -9 of the simulated drives -> drives/state says {s.stop_reason!r} after {t * 1e3:.1f} ms")
        assert "heartbeat lost" in s.stop_reason and s.stop_reason.startswith("drive "), s.stop_reason
        assert not s.enabled
        assert t <= HEARTBEAT_LOST_S, t
