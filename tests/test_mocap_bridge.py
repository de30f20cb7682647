"""The mocap bridge against the simulated Motive, end to end over real UDP and real zenoh sessions.

The test plays the simulated plant: it publishes ``sim/truth`` (a plate moving
along base x) on its own zenoh session; the simulated Motive (own session)
turns it into NatNet frames; the bridge (own session) publishes
``mocap/markers``, which the test subscribes to.
"""
import dataclasses
import json
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from bridges import natnet as nn
from bridges.mocap_bridge import MocapBridge, MocapConfig, load_config
from bridges.motive_sim import MotiveSim, MotiveSimConfig
from tests.conftest import REPO, free_port, free_port_block, loopback_sessions, subprocess_env
from tse_fb.frames import markers_plate, matrix_from_euler_xyz
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.messages import MarkerFrame, Truth, decode, encode, now_ns
from tse_fb.sysconfig import SystemConfig, loopback_mesh, write_config
from tse_fb.transport import open_session

GEOM = Geometry.reference()
SIM_TOML = REPO / "configs" / "sim.toml"
SPEED_M_S = 0.2          # the plate's speed along base x, so that a capture-time error shows as a position error


def pose_at(t_ns: int, t0_ns: int):
    p = list(CENTRE_POSE)
    p[0] = SPEED_M_S * (t_ns - t0_ns) * 1e-9
    p[5] = 0.02
    return tuple(p)


def markers_at(pose) -> np.ndarray:
    return np.asarray(pose[:3]) + markers_plate(GEOM) @ matrix_from_euler_xyz(pose[3:]).T


class Plant:
    """Publishes sim/truth at 500 Hz, as the drive process's simulated plant does."""

    def __init__(self, session, prefix="tse/tse1"):
        self.pub = session.declare_publisher(f"{prefix}/{Truth.key}")
        self.t0 = now_ns()
        self.stamps: list[int] = []     # every truth stamp published, to tell a starved test thread from a bridge error
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        seq = 0
        while not self.stop.is_set():
            t = now_ns()
            pose = pose_at(t, self.t0)
            seq += 1
            self.stamps.append(t)
            self.pub.put(encode(Truth(seq=seq, stamp_ns=t, pose=pose, q_true_m=(0.03,) * 6,
                                      markers_base_m=tuple(map(tuple, markers_at(pose).tolist())))))
            time.sleep(0.002)

    def fed(self, frames, max_gap_ns=10_000_000):
        """The frames whose exposure had a truth sample at most ``max_gap_ns`` before it.

        On a loaded machine this thread can stall for tens of ms; the simulated Motive then
        holds the last truth (by design) and the frame is wrong through no fault of the bridge.
        Those frames are left out of position checks, and most frames must remain.
        """
        stamps = np.array(self.stamps)
        t = np.array([f.stamp_ns for f in frames])
        i = np.searchsorted(stamps, t, side="right") - 1
        ok = (i >= 0) & (t - stamps[np.maximum(i, 0)] <= max_gap_ns)
        kept = [f for f, k in zip(frames, ok) if k]
        assert len(kept) >= 0.7 * len(frames), f"the test's truth thread starved for {len(frames) - len(kept)} " \
                                               f"of {len(frames)} frames"
        return kept

    def close(self):
        self.stop.set()
        self.thread.join()


class Rig:
    """Three zenoh peers on loopback (test, sim, bridge), the sim, the bridge and a subscriber."""

    def __init__(self, sim_cfg: MotiveSimConfig, mocap_cfg: MocapConfig):
        self.sessions = loopback_sessions(3)
        test, sim_s, bridge_s = self.sessions
        self.frames: list[tuple[int, MarkerFrame]] = []
        self.sub = test.declare_subscriber("tse/tse1/mocap/markers", self._on)
        self.plant = Plant(test)
        self.sim = MotiveSim(sim_cfg, GEOM, sim_s, log=lambda m: None).start()
        self.bridge = MocapBridge(mocap_cfg, bridge_s, log=lambda m: None).start()

    def _on(self, sample):
        self.frames.append((now_ns(), decode(sample.payload.to_bytes(), MarkerFrame)))

    def wait_frames(self, n, timeout=5.0):
        end = time.monotonic() + timeout
        while len(self.frames) < n and time.monotonic() < end:
            time.sleep(0.01)
        assert len(self.frames) >= n, f"only {len(self.frames)} frames in {timeout} s"
        return [f for _, f in self.frames]

    def close(self):
        self.bridge.close()
        self.sim.close()
        self.plant.close()
        self.sub.undeclare()
        for s in reversed(self.sessions):
            s.close()


def configs(**sim_kw):
    """The sim.toml transforms (true base->Motive, calibrated Motive->base) on free UDP ports."""
    sys_cfg = SystemConfig(SIM_TOML)
    sim_cfg = sys_cfg.section("motive_sim", MotiveSimConfig)
    mocap_cfg = load_config(sys_cfg)
    cmd, data = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    sim_cfg = dataclasses.replace(sim_cfg, command_port=cmd, data_port=data, **sim_kw)
    mocap_cfg = mocap_cfg.with_source("natnet", command_port=cmd, data_port=data)
    return sim_cfg, mocap_cfg


@pytest.fixture
def rig():
    rigs = []

    def make(sim_cfg, mocap_cfg):
        r = Rig(sim_cfg, mocap_cfg)
        rigs.append(r)
        return r
    yield make
    for r in rigs:
        r.close()


@pytest.mark.parametrize("wanted", ["", "3.1"])
def test_end_to_end_markers_in_the_base_frame(rig, wanted):
    sim_cfg, mocap_cfg = configs(rate_hz=100.0, noise_m=0.0003)
    mocap_cfg = mocap_cfg.with_source("natnet", natnet_version=wanted)
    r = rig(sim_cfg, mocap_cfg)
    frames = r.wait_frames(80)[5:]
    info = r.bridge.source.server_info()
    assert info["natnet_version"] == (wanted or "4.1")
    assert r.sim.clients()[0][1][:2] == ((3, 1) if wanted else (4, 1))
    numbers = [f.frame_number for f in frames]
    assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))   # none missing
    assert all(f.valid == (True, True, True) and f.missing_frames == 0 and f.source == "natnet" for f in frames)
    t0 = r.plant.t0
    err = np.array([np.array(f.markers_base_m) - markers_at(pose_at(f.stamp_ns, t0)) for f in r.plant.fed(frames)])
    # the Motive frame is Y up and offset; after mocap2base the markers are back in the base frame, within noise
    assert np.abs(err).max() < 5 * 0.0003
    assert np.allclose(err.reshape(-1, 3).std(axis=0), 0.0003, rtol=0.35)
    assert abs(err.reshape(-1, 3).mean(axis=0)).max() < 1e-4
    for f in frames:
        assert f.stamp_ns < f.received_ns <= f.publish_ns
        # the sim sends 4 ms after exposure, later when its thread is starved (15 ms seen on a loaded
        # machine); the stamp accounts for it: never after the exposure, and no clock-offset-sized error.
        # How exact the stamp is, test_capture_time_is_the_exposure_time checks (0.3 ms).
        assert sim_cfg.latency_s - 0.3e-3 < (f.received_ns - f.stamp_ns) * 1e-9 < sim_cfg.latency_s + 50e-3
        assert f.latency_s == pytest.approx((f.publish_ns - f.stamp_ns) * 1e-9)


def test_capture_time_is_the_exposure_time(rig):
    """No noise: a capture-time error would show as position error along the motion (0.2 m/s)."""
    sim_cfg, mocap_cfg = configs(rate_hz=200.0, noise_m=0.0, latency_s=0.006)
    r = rig(sim_cfg, mocap_cfg)
    frames = r.wait_frames(100)[10:]
    t0 = r.plant.t0
    dx = np.array([np.array(f.markers_base_m)[:, 0] - markers_at(pose_at(f.stamp_ns, t0))[:, 0]
                   for f in r.plant.fed(frames)])
    dt_s = np.median(dx) / SPEED_M_S
    assert abs(dt_s) < 0.3e-3, f"capture time off by {dt_s * 1e3:.3f} ms"
    assert r.bridge.source.transit_measured


def test_usb_cameras_without_stamps_use_the_fixed_delay(rig):
    sim_cfg, mocap_cfg = configs(rate_hz=100.0, noise_m=0.0, camera_timestamps=False, latency_s=0.004)
    mocap_cfg = mocap_cfg.with_source("natnet", fixed_delay_s=0.004)
    r = rig(sim_cfg, mocap_cfg)
    frames = r.wait_frames(40)[5:]
    assert all(f.received_ns - f.stamp_ns == 4_000_000 for f in frames)
    t0 = r.plant.t0
    dx = np.array([np.array(f.markers_base_m)[:, 0] - markers_at(pose_at(f.stamp_ns, t0))[:, 0]
                   for f in r.plant.fed(frames)])
    assert abs(np.median(dx) / SPEED_M_S) < 0.5e-3
    assert r.bridge.source.counts["camera-stamped frames"] == 0


@pytest.mark.parametrize("style", ["flag", "omit"])
def test_occluded_markers_are_flagged_invalid(rig, style):
    sim_cfg, mocap_cfg = configs(occluded_markers=(2,), occlusion_style=style)
    r = rig(sim_cfg, mocap_cfg)
    frames = r.wait_frames(20)[3:]
    assert all(f.valid == (True, False, True) for f in frames)
    err = np.array([np.array(f.markers_base_m)[[0, 2]] - markers_at(pose_at(f.stamp_ns, r.plant.t0))[[0, 2]]
                    for f in r.plant.fed(frames)])
    assert np.abs(err).max() < 5 * 0.0003


def test_dropped_frames_are_counted_as_missing(rig):
    sim_cfg, mocap_cfg = configs(rate_hz=300.0, drop_probability=0.2, seed=5)
    r = rig(sim_cfg, mocap_cfg)
    frames = r.wait_frames(150)
    numbers = np.array([f.frame_number for f in frames])
    gaps = int((np.diff(numbers) - 1).sum())
    assert gaps > 10
    # frames queued behind newer ones (load) are skipped as stale backlog, not counted as missing
    missing = frames[-1].missing_frames - frames[0].missing_frames
    assert missing <= gaps <= missing + r.bridge.source.counts["stale backlog"]
    stats = r.bridge.stats()
    assert stats["missing_frames"] + stats["backpressure"]["stale_backlog"] >= gaps


def test_truncated_oversized_and_garbage_packets_are_counted_not_crashing(rig):
    sim_cfg, mocap_cfg = configs(rate_hz=100.0)
    r = rig(sim_cfg, mocap_cfg)
    r.wait_frames(10)
    # a real frame of this stream, to cut and pad
    sample = nn.pack_frame(r.sim.last_frame._replace(stamp_transmit=1), nn.Version(4, 1))
    bad = [sample[:37],                                             # truncated
           sample + b"\x00" * 9,                                    # header disagrees: oversized
           nn.HEADER.pack(7, len(sample) - 4 + 16) + sample[4:] + b"\xab" * 16,   # junk after the frame
           b"\x07\x00",                                             # no header
           nn.HEADER.pack(7, 200) + bytes(range(200)),              # garbage behind a plausible header
           nn.HEADER.pack(99, 0)]                                   # unknown message id
    expected = {}
    for b in bad:
        with pytest.raises(nn.NatNetError) as e:
            nn.parse_packet(b, nn.Version(4, 1))
        expected[e.value.kind] = expected.get(e.value.kind, 0) + 5
    target = r.bridge.source.local_address
    skipped_before = r.bridge.source.counts["stale backlog"]
    for _ in range(5):   # from Motive's own sockets: frames from its data port, the rest from its command port
        for b in bad:
            is_frame = len(b) >= 4 and b[0] == nn.NAT_FRAMEOFDATA and b[1] == 0
            (r.sim.data_sock if is_frame else r.sim.cmd_sock).sendto(b, target)
            time.sleep(0.01)   # one at a time: frames queued behind newer ones are skipped unparsed (stale backlog)
    before = len(r.frames)
    r.wait_frames(before + 30)                                       # frames keep flowing
    stats = r.bridge.stats()
    counts = stats["counts"]
    # A bad frame that meets a real one of the stream in the same drain is skipped unparsed as stale
    # backlog (the bridge parses only the newest frame): each bad packet is counted once, as its kind
    # or as skipped, never lost and never twice.
    skipped = r.bridge.source.counts["stale backlog"] - skipped_before
    assert all(counts[k] <= n for k, n in expected.items()), (counts, expected)
    unparsed = sum(expected.values()) - sum(counts[k] for k in expected)
    assert unparsed <= skipped, (counts, expected, skipped)
    assert unparsed <= 10         # at 100 Hz and one packet per 10 ms, a skip is the exception
    assert expected["truncated"] >= 10 and expected["oversized"] >= 10 and expected["garbage"] >= 5
    assert stats["malformed_packets"] == 30 - unparsed
    assert stats["missing_frames"] == 0


def test_queryables_liveliness_and_statistics(rig):
    sim_cfg, mocap_cfg = configs(rate_hz=100.0)
    mocap_cfg = dataclasses.replace(mocap_cfg, stats_period_s=0.3)
    r = rig(sim_cfg, mocap_cfg)
    r.wait_frames(30)
    test = r.sessions[0]
    stats_seen = []
    sub = test.declare_subscriber("tse/tse1/mocap/stats", lambda s: stats_seen.append(json.loads(s.payload.to_bytes())))
    try:
        def get(key):
            replies = list(test.get(key, timeout=2.0))
            assert replies and replies[0].ok is not None, key
            return json.loads(replies[0].ok.payload.to_bytes())
        info = get("tse/tse1/mocap/server_info")
        assert info["connected"] and info["server_info"]["app_name"] == "Motive"
        assert info["server_info"]["clock_frequency_hz"] == 10_000_000
        assert info["apex_marker_ids"] == [65537, 65538, 65539]
        model = get("tse/tse1/mocap/model")
        names = [d["name"] for d in model["model_definitions"]]
        assert names == ["plate", "all", "plate"]
        alive = list(test.liveliness().get("tse/tse1/mocap/alive", timeout=2.0))
        assert [str(a.ok.key_expr) for a in alive] == ["tse/tse1/mocap/alive"]
        end = time.monotonic() + 3.0
        while not stats_seen and time.monotonic() < end:
            time.sleep(0.05)
        assert stats_seen
        st = get("tse/tse1/mocap/stats")
        assert 80 < st["rate_hz"] < 120
        assert st["latency_arrival_to_publish_s"]["p99"] < 0.005
        assert st["valid"] == [True, True, True]
    finally:
        sub.undeclare()


def test_programs_as_processes_with_print(tmp_path):
    """`tse-fb motive-sim` and `tse-fb mocap --print` as real processes, on their own ports."""
    data = loopback_mesh(SystemConfig(SIM_TOML).data, free_port_block(5))
    data["robot_file"] = str(REPO / "configs" / "robot_reference.toml")
    cmd, dport = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    data["motive_sim"].update(command_port=cmd, data_port=dport)
    data["mocap"]["natnet"] = dict(data["mocap"]["natnet"], command_port=cmd, data_port=dport)
    data["mocap"]["mocap2base"] = dict(data["mocap"]["mocap2base"])
    cfg_path = write_config(data, tmp_path / "sys.toml")
    # the test joins as the recorder's peer
    test = open_session(SystemConfig(cfg_path).zenoh("recorder"))
    frames = []
    sub = test.declare_subscriber("tse/tse1/mocap/markers",
                                  lambda s: frames.append(decode(s.payload.to_bytes(), MarkerFrame)))
    plant = Plant(test)
    env = subprocess_env()
    procs = []
    try:
        procs.append(subprocess.Popen([sys.executable, "-m", "tse_fb", "motive-sim", str(cfg_path)], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
        procs.append(subprocess.Popen([sys.executable, "-m", "tse_fb", "mocap", str(cfg_path), "--print"], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE))
        end = time.monotonic() + 15.0
        while len(frames) < 150 and time.monotonic() < end:
            time.sleep(0.05)
        assert len(frames) >= 150
        assert all(f.valid == (True, True, True) for f in frames[-50:])
        err = np.array([np.array(f.markers_base_m) - markers_at(pose_at(f.stamp_ns, plant.t0))
                        for f in plant.fed(frames[-50:])])
        assert np.abs(err).max() < 5 * 0.0003
    finally:
        for p in reversed(procs):
            p.terminate()
        outs = [p.communicate(timeout=10) for p in reversed(procs)]
        plant.close()
        sub.undeclare()
        test.close()
    assert all(p.returncode == 0 for p in procs), outs
    status = outs[0][0].decode()
    assert "\r\x1b[2K" in status                          # rewritten in place
    line = status.split("\r\x1b[2K")[-2]
    assert " Hz |" in line and "valid 3/3 +++" in line and "missing 0" in line, line


def test_frame_number_gaps_stale_frames_and_restarts():
    """The bridge core's bookkeeping, fed directly (no network)."""
    class Pub:
        def __init__(self):
            self.sent = []

        def put(self, data):
            self.sent.append(decode(data, MarkerFrame))

    bridge = MocapBridge(MocapConfig(), None, log=lambda m: None)
    bridge._pub = Pub()
    zero = ((0.0, 0.0, 0.0),) * 3
    for fn in (10, 11, 12, 14, 14, 13, 3, 120, 1, 2):
        bridge._emit(nn_frame(fn, zero))
    sent = [m.frame_number for m in bridge._pub.sent]
    assert sent == [10, 11, 12, 14, 120, 1, 2]           # 14 again, 13 and 3: late or repeated, dropped
    assert bridge.stale == 3 and bridge.restarts == 1     # 120 -> 1: Motive restarted
    assert [m.missing_frames for m in bridge._pub.sent] == [0, 0, 0, 1, 106, 106, 106]
    # Y up -> z up: Motive's (x, y, z) = (1, 2, 3) is base (1, -3, 2) with the default mocap2base
    bridge._emit(nn_frame(3, ((1.0, 2.0, 3.0),) * 3))
    assert bridge._pub.sent[-1].markers_base_m[0] == (1.0, -3.0, 2.0)


def nn_frame(fn, markers):
    from bridges.mocap_source import SourceFrame
    t = now_ns()
    return SourceFrame(fn, markers, (True, True, True), "mocap", t, t - 4_000_000)


def test_sim_outage_and_motive_restart(rig):
    sim_cfg, mocap_cfg = configs(rate_hz=100.0)
    mocap_cfg = mocap_cfg.with_source("natnet", reconnect_s=0.5)
    r = rig(sim_cfg, mocap_cfg)
    r.wait_frames(20)
    from tse_fb.messages import SimControl
    ctl = r.sessions[0].declare_publisher("tse/tse1/sim/control")
    ctl.put(encode(SimControl(seq=1, stamp_ns=now_ns(), mocap_outage_s=0.3, sender="test")))
    time.sleep(0.6)
    n = len(r.frames)
    frames = r.wait_frames(n + 20)
    gap = frames[-1].missing_frames
    assert 22 <= gap <= 38, gap                            # ~0.3 s of 100 Hz frames never sent
    # Motive restarts: new server, frame numbers from 1 again; the bridge connects again by itself
    r.sim.close()
    r.sim = MotiveSim(sim_cfg, GEOM, r.sessions[1], log=lambda m: None).start()
    n = len(r.frames)
    frames = r.wait_frames(n + 20, timeout=8.0)
    assert frames[-1].frame_number < 200 and all(f.valid == (True, True, True) for f in frames[-10:])
    assert r.bridge.restarts == 1 and r.bridge.source.counts["reconnects"] >= 1
