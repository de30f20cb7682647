"""The simulated Motive: NatNet over real loopback UDP, read by the independent `natnet` client and by ours."""
import math
import socket
import threading
import time

import natnet
import numpy as np
import pytest

from bridges import natnet as nn
from bridges.motive_sim import MotiveSim, MotiveSimConfig
from tests.conftest import free_port
from tse_fb.frames import BASE2MOTIVE_Y_UP, RigidTransform, markers_plate, matrix_from_euler_xyz
from tse_fb.geometry import CENTRE_POSE, Geometry

GEOM = Geometry.reference()


def udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def sim_config(**kw) -> MotiveSimConfig:
    kw.setdefault("command_port", udp_port())
    kw.setdefault("data_port", udp_port())
    return MotiveSimConfig(**kw)


def markers_at(pose) -> np.ndarray:
    """The apex markers (base frame) of the nominal robot at a pose: X + R m_plate."""
    R = matrix_from_euler_xyz(pose[3:])
    return np.asarray(pose[:3]) + markers_plate(GEOM) @ R.T


class RawClient:
    """A bare NatNet client: our packers to send, our parsers to read."""

    def __init__(self, server):
        self.server = server
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.version = None

    def send(self, data):
        self.sock.sendto(data, self.server)

    def recv(self, want_id, timeout=2.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                data, _ = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            if nn.HEADER.unpack_from(data)[0] == want_id:
                return data
        raise AssertionError(f"no message {want_id} within {timeout} s")

    def connect(self, version=(4, 1, 0, 0)):
        self.send(nn.pack_connect(version))
        info = nn.parse_packet(self.recv(nn.NAT_SERVERINFO)).body
        self.version = info.natnet_version
        return info

    def frames(self, n, timeout=3.0):
        out = []
        end = time.monotonic() + timeout
        while len(out) < n and time.monotonic() < end:
            out.append(nn.parse_packet(self.recv(nn.NAT_FRAMEOFDATA, timeout), self.version).body)
        return out

    def close(self):
        self.sock.close()


@pytest.fixture
def running_sim(request):
    sims, clients = [], []

    def make(cfg, pose=CENTRE_POSE):
        sim = MotiveSim(cfg, GEOM, log=lambda m: None).start()
        sims.append(sim)
        if pose is not None:
            sim.set_truth(markers_at(pose), pose)  # before any client connects: no frame goes out without markers
            feed = threading.Event()

            def feeder():
                while not feed.is_set():
                    sim.set_truth(markers_at(pose), pose)
                    time.sleep(0.002)
            t = threading.Thread(target=feeder, daemon=True)
            t.start()
            sims.append((feed, t))
        c = RawClient(sim.command_address)
        clients.append(c)
        return sim, c

    yield make
    for c in clients:
        c.close()
    for s in sims:
        if isinstance(s, tuple):
            s[0].set()
            s[1].join()
    for s in sims:
        if not isinstance(s, tuple):
            s.close()


def test_the_natnet_package_client_reads_the_sim_over_udp(running_sim):
    """An independent NatNet client (PyPI `natnet`) connects, gets the model and frames."""
    cfg = sim_config(rate_hz=100.0, noise_m=0.0003)
    sim, _ = running_sim(cfg)
    frames, descs = [], []
    client = natnet.NatNetClient(server_ip_address="127.0.0.1", local_ip_address="127.0.0.1",
                                 command_port=cfg.command_port, data_port=cfg.data_port, use_multicast=False)
    client.on_data_frame_received_event.handlers.append(frames.append)
    client.on_data_description_received_event.handlers.append(descs.append)
    try:
        client.connect(timeout=3.0)
        assert client.server_info.application_name == "Motive"
        assert str(client.protocol_version) == "4.1.0.0"
        client.request_modeldef()
        client.run_async()
        end = time.monotonic() + 3.0
        while (len(frames) < 30 or not descs) and time.monotonic() < end:
            time.sleep(0.02)
        client.stop_async()
    finally:
        client.shutdown()
    assert len(frames) >= 30 and descs
    (rb_desc,) = descs[0].rigid_bodies
    assert rb_desc.name == "plate" and rb_desc.id_num == 1 and len(rb_desc.markers) == 3
    numbers = [f.prefix.frame_number for f in frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers)
    true_motive = RigidTransform(BASE2MOTIVE_Y_UP).apply(markers_at(CENTRE_POSE))
    for f in frames[-10:]:
        lm = {m.id_num: m for m in f.labeled_markers}
        assert sorted(lm) == [65537, 65538, 65539]
        for k in range(3):
            assert np.allclose(lm[65537 + k].pos, true_motive[k], atol=5 * 0.0003)
        (rb,) = f.rigid_bodies
        assert rb.tracking_valid and np.allclose(rb.pos, true_motive.mean(axis=0), atol=0.002)
        # Y up: the plate (1.173 m above the base) is ~1.18 m up Motive's y axis
        assert 1.17 < lm[65537].pos[1] < 1.20


def test_streams_the_version_a_client_asks_for_and_switches_on_bitstream(running_sim):
    sim, c = running_sim(sim_config(rate_hz=200.0))
    info = c.connect((3, 1, 0, 0))
    assert info.natnet_version == (3, 1, 0, 0) and info.clock_frequency_hz == 10_000_000
    raw = c.recv(nn.NAT_FRAMEOFDATA)
    f31 = nn.parse_packet(raw, (3, 1)).body          # no section sizes, no assets, no precision time
    assert [m.id for m in f31.labeled_markers] == [65537, 65538, 65539]
    with pytest.raises(nn.NatNetError):
        nn.parse_packet(raw, (4, 1))
    c.send(nn.pack_request("Bitstream"))
    assert nn.parse_packet(c.recv(nn.NAT_RESPONSE)).body.text == "Bitstream,3.1"
    c.send(nn.pack_request("Bitstream,4.2"))
    assert nn.parse_packet(c.recv(nn.NAT_RESPONSE)).body.code == 0
    c.version = (4, 2)
    time.sleep(0.05)
    c.sock.settimeout(0.1)
    for f in c.frames(5):
        assert len(f.labeled_markers) == 3
    c.send(nn.pack_request("Bitstream,2.5"))
    assert nn.parse_packet(c.recv(nn.NAT_RESPONSE)).body.code == -1
    c.send(nn.pack_request("FlyToTheMoon"))
    c.recv(nn.NAT_UNRECOGNIZED_REQUEST)


def test_model_definitions_echo_and_disconnect(running_sim):
    sim, c = running_sim(sim_config())
    c.connect()
    c.send(nn.pack_empty(nn.NAT_REQUEST_MODELDEF))
    defs = nn.parse_packet(c.recv(nn.NAT_MODELDEF), c.version).body
    rb = defs.rigid_body("plate")
    offsets = np.array([m.offset for m in rb.markers])
    assert np.allclose(offsets.mean(axis=0), 0.0, atol=1e-7)   # pivot at the markers' centroid
    assert np.allclose(np.linalg.norm(offsets, axis=1), GEOM.lt, atol=1e-6)
    t = time.time_ns()
    c.send(nn.pack_echo_request(t))
    echo = nn.parse_packet(c.recv(nn.NAT_ECHORESPONSE)).body
    assert echo.client_stamp == t and echo.server_received > 0
    c.send(nn.pack_empty(nn.NAT_DISCONNECT))
    time.sleep(0.1)
    assert sim.clients() == []


def test_garbage_on_the_command_port_is_counted_and_the_sim_goes_on(running_sim):
    sim, c = running_sim(sim_config())
    for junk in (b"", b"\x01", b"\x00\x00\xff\xff", b"\x02\x00\x04\x00\xff\xfe\xfd\xfc", b"\x0c\x00\x02\x00ab"):
        c.send(junk)
    c.send(b"\x63\x00\x00\x00")            # unknown message id 99: Motive answers "unrecognized"
    c.recv(nn.NAT_UNRECOGNIZED_REQUEST)
    info = c.connect()
    assert info.app_name == "Motive"
    assert sim.counts["malformed commands"] >= 5


def test_drops_and_outage_skip_frame_numbers(running_sim):
    sim, c = running_sim(sim_config(rate_hz=250.0, drop_probability=0.3, seed=3))
    c.connect()
    frames = c.frames(60)
    numbers = np.array([f.frame_number for f in frames])
    gaps = np.diff(numbers) - 1
    assert gaps.min() >= 0 and 5 <= gaps.sum() <= 60
    sim.outage(0.3)
    t0 = time.monotonic()
    c.sock.settimeout(0.05)
    while True:
        try:
            data, _ = c.sock.recvfrom(65536)
        except socket.timeout:
            continue
        f = nn.parse_packet(data, c.version).body
        if f.frame_number > numbers[-1] + 40:
            break
    assert time.monotonic() - t0 > 0.25    # nothing came during the outage
    assert sim.counts["frames in outage"] >= 0.25 * 250 * 0.9


def test_silent_clients_are_dropped(running_sim):
    sim, c = running_sim(sim_config(client_timeout_s=0.3))
    c.connect()
    assert len(sim.clients()) == 1
    time.sleep(0.8)                         # no keep-alive
    assert sim.clients() == []


def test_y_up_transform_noise_and_latency_stamps():
    cfg = MotiveSimConfig(noise_m=0.0, base2motive=RigidTransform(BASE2MOTIVE_Y_UP, (0.4, 0.0, -0.25)),
                          latency_s=0.004)
    sim = MotiveSim(cfg, GEOM)
    pose = (0.01, -0.02, 1.17316, 0.01, -0.02, 0.03)
    t = 1_000_000_000_000
    sim.set_truth(markers_at(pose), pose, stamp_ns=t)
    f = sim.build_frame(t)
    base = markers_at(pose)
    motive = np.array([m.pos for m in f.labeled_markers])
    # x stays, base z is Motive y, base y is Motive -z; plus the base origin's place in Motive
    expect = np.stack([base[:, 0] + 0.4, base[:, 2], -base[:, 1] - 0.25], axis=1)
    assert np.allclose(motive, expect, atol=1e-7)
    (rb,) = f.rigid_bodies
    assert rb.tracking_valid and rb.mean_error < 1e-6
    assert f.stamp_camera_mid_exposure > 0
    assert f.stamp_data_received - f.stamp_camera_mid_exposure == 30_000   # 3/4 of 4 ms at 10 MHz
    sim2 = MotiveSim(MotiveSimConfig(camera_timestamps=False), GEOM)
    sim2.set_truth(base, pose, stamp_ns=t)
    f2 = sim2.build_frame(t)
    assert f2.stamp_camera_mid_exposure == 0 and f2.stamp_data_received == 0   # USB cameras: no stamps


def test_noise_is_gaussian_per_axis_and_seeded():
    def errors(seed):
        sim = MotiveSim(MotiveSimConfig(noise_m=0.0003, seed=seed), GEOM)
        true = RigidTransform(BASE2MOTIVE_Y_UP).apply(markers_at(CENTRE_POSE))
        out = []
        for k in range(2000):
            sim.set_truth(markers_at(CENTRE_POSE), CENTRE_POSE, stamp_ns=10**12 + k * 10**7)
            f = sim.build_frame(10**12 + k * 10**7)
            out.append(np.array([m.pos for m in f.labeled_markers]) - true)
        return np.array(out)
    e = errors(7)
    std = e.reshape(-1, 3).std(axis=0)
    assert np.allclose(std, 0.0003, rtol=0.05)
    assert np.abs(e.reshape(-1, 3).mean(axis=0)).max() < 2e-5
    assert np.array_equal(e[:5], errors(7)[:5]) and not np.array_equal(e[:5], errors(8)[:5])


def test_occlusion_flagged_or_omitted_and_rigid_body_lost():
    pose = CENTRE_POSE
    t = 10**12
    sim = MotiveSim(MotiveSimConfig(occluded_markers=(2,), noise_m=0.0), GEOM)
    sim.set_truth(markers_at(pose), pose, stamp_ns=t)
    f = sim.build_frame(t)
    lm = {m.id: m for m in f.labeled_markers}
    assert lm[65538].occluded and lm[65538].model_solved and not lm[65537].occluded
    assert not f.rigid_bodies[0].tracking_valid
    sim = MotiveSim(MotiveSimConfig(occluded_markers=(1, 3), occlusion_style="omit"), GEOM)
    sim.set_truth(markers_at(pose), pose, stamp_ns=t)
    f = sim.build_frame(t)
    assert [m.id for m in f.labeled_markers] == [65538]


def test_stray_reflections():
    pose, t = CENTRE_POSE, 10**12
    true = RigidTransform(BASE2MOTIVE_Y_UP).apply(markers_at(pose))
    sim = MotiveSim(MotiveSimConfig(stray_probability=1.0, noise_m=0.0, stray_distance_m=0.02), GEOM)
    sim.set_truth(markers_at(pose), pose, stamp_ns=t)
    f = sim.build_frame(t)
    assert len(f.labeled_markers) == 4
    stray = f.labeled_markers[3]
    assert stray.unlabeled and stray.model_id == 0
    assert min(np.linalg.norm(np.array(stray.pos) - true, axis=1)) == pytest.approx(0.02, abs=1e-6)
    sim = MotiveSim(MotiveSimConfig(stray_probability=1.0, stray_kind="mislabeled", noise_m=0.0), GEOM)
    sim.set_truth(markers_at(pose), pose, stamp_ns=t)
    f = sim.build_frame(t)
    assert len(f.labeled_markers) == 3
    off = np.linalg.norm(np.array([m.pos for m in f.labeled_markers]) - true, axis=1)
    assert sorted(np.round(off, 6)) == [0.0, 0.0, 0.02]   # one apex label sits on the reflection


def test_markers_are_interpolated_to_the_exposure_time_and_vanish_without_truth():
    sim = MotiveSim(MotiveSimConfig(noise_m=0.0, truth_timeout_s=0.2), GEOM)
    a = markers_at(CENTRE_POSE)
    sim.set_truth(a, CENTRE_POSE, stamp_ns=10**12)
    sim.set_truth(a + [0.001, 0.0, 0.0], CENTRE_POSE, stamp_ns=10**12 + 10**6)
    f = sim.build_frame(10**12 + 250_000)     # a quarter of the way
    x = [m.pos[0] for m in f.labeled_markers]
    assert np.allclose(x, a[:, 0] + 0.00025, atol=1e-7)
    time.sleep(0.3)
    f = sim.build_frame(10**12 + 10**9)
    assert f.labeled_markers == () and f.rigid_bodies == ()


def test_config_refuses_bad_values():
    from tse_fb.config import ConfigError, from_mapping
    with pytest.raises(ConfigError, match=r"motive_sim.natnet_version = '2.5' is not a supported NatNet version"):
        from_mapping(MotiveSimConfig, {"natnet_version": "2.5"}, "motive_sim")
    with pytest.raises(ConfigError, match=r"motive_sim.rate_hz = 5000.0 must be within 1 .. 1000 Hz"):
        from_mapping(MotiveSimConfig, {"rate_hz": 5000.0}, "motive_sim")
    with pytest.raises(ConfigError, match=r"motive_sim.occluded_markers = \[4\] must list apex numbers"):
        from_mapping(MotiveSimConfig, {"occluded_markers": [4]}, "motive_sim")
    with pytest.raises(ConfigError, match=r"motive_sim.base2motive.rotation = .* must be orthonormal"):
        from_mapping(MotiveSimConfig, {"base2motive": {"rotation": [[1, 0, 0], [0, 2, 0], [0, 0, 1]]}}, "motive_sim")
    with pytest.raises(ConfigError, match=r"command_port and data_port must differ"):
        from_mapping(MotiveSimConfig, {"command_port": 7000, "data_port": 7000}, "motive_sim")
    assert math.isclose(from_mapping(MotiveSimConfig, {}, "motive_sim").noise_m, 0.0003)


def test_plate_marker_layout_matches_the_kinematics():
    """The rigid body the sim describes is the kinematics' marker model (eq 4 plus the marker offsets)."""
    from tse_fb import kinematics
    for pose in (CENTRE_POSE, (0.01, -0.02, 1.1, 0.03, -0.02, 0.05)):
        assert np.allclose(markers_at(pose), kinematics.markers(np.asarray(pose), GEOM), atol=1e-12)
