"""The NatNet source against a scripted Motive on loopback: who may send, and the multicast hint
(issue 10, item 7)."""
import socket
import threading
import time

import pytest

from bridges import natnet as nn
from bridges.mocap_bridge import MAX_GAP_FRAMES, MocapBridge, MocapConfig
from bridges.natnet_client import HINT_AFTER_RECONNECTS, NatNetConfig, NatNetSource
from tse_fb.messages import MarkerFrame, decode

V41 = nn.Version(4, 1)
APEX = tuple((1 << 16) | k for k in (1, 2, 3))


def frame(fn: int) -> bytes:
    labeled = tuple(nn.LabeledMarker(i, (0.1 * k, 0.2, 0.3), 0.01, 0, 0.0) for k, i in enumerate(APEX))
    return nn.pack_frame(nn.FrameOfData(frame_number=fn, labeled_markers=labeled, timestamp=1.0), V41)


class ScriptedMotive:
    """Motive's two sockets on loopback: answers NAT_CONNECT (server info, model definitions) from the
    command port; frames are sent by the test."""

    def __init__(self, multicast: bool = False):
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind(("127.0.0.1", 0))
        self.data.bind(("127.0.0.1", 0))
        self.cmd.settimeout(0.05)
        self.multicast = multicast
        self.connects = 0
        self.client = None
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    @property
    def ports(self):
        return self.cmd.getsockname()[1], self.data.getsockname()[1]

    def _run(self):
        info = nn.ServerInfo("Motive", nn.Version(3, 1), V41, 10_000_000, self.ports[1], self.multicast,
                             "239.255.42.99")
        while not self._stop.is_set():
            try:
                data, addr = self.cmd.recvfrom(65536)
            except (socket.timeout, OSError):
                continue
            if data[0] == nn.NAT_CONNECT:
                self.connects += 1
                self.client = addr
                self.cmd.sendto(nn.pack_server_info(info), addr)
            elif data[0] == nn.NAT_REQUEST_MODELDEF:
                self.cmd.sendto(nn.pack_model_definitions(nn.ModelDefinitions(()), V41), addr)

    def close(self):
        self._stop.set()
        self._t.join()
        self.cmd.close()
        self.data.close()


class Running:
    def __init__(self, motive: ScriptedMotive, **kw):
        cmd, data = motive.ports
        cfg = NatNetConfig(command_port=cmd, data_port=data, marker_ids=APEX, echo_count=0, **kw)
        self.lines: list[str] = []
        self.frames = []
        self.source = NatNetSource(cfg, self.lines.append)
        self.source.open()
        self.stop = threading.Event()
        self.t = threading.Thread(target=self.source.run, args=(self.frames.append, self.stop), daemon=True)
        self.t.start()

    def wait(self, cond, timeout=5.0):
        end = time.monotonic() + timeout
        while not cond() and time.monotonic() < end:
            time.sleep(0.01)
        assert cond(), self.lines

    def close(self):
        self.stop.set()
        self.t.join()
        self.source.close()


@pytest.fixture
def motive():
    made = []

    def make(**kw):
        m = ScriptedMotive(**kw)
        made.append(m)
        return m
    yield make
    for m in made:
        m.close()


def test_frames_only_from_motives_data_port(motive):
    m = motive()
    r = Running(m)
    try:
        r.wait(lambda: r.source.info is not None)
        target = r.source.local_address
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.1", 0))
        try:
            m.data.sendto(frame(100), target)                  # Motive's data port: taken
            r.wait(lambda: len(r.frames) == 1)                 # (else 101 behind it makes it stale backlog)
            stranger.sendto(frame(200), target)                # Motive's address, another port: refused
            stranger_key = f"127.0.0.1:{stranger.getsockname()[1]}"
            m.cmd.sendto(frame(300), target)                   # frames never come from the command port
            stranger.sendto(nn.pack_empty(nn.NAT_MODELDEF), target)
            m.data.sendto(frame(101), target)
            r.wait(lambda: len(r.frames) >= 2 and r.source.counts["wrong source"] >= 3)
            time.sleep(0.1)
        finally:
            stranger.close()
        assert [f.frame_number for f in r.frames] == [100, 101]
        assert r.source.counts["wrong source"] == 3
        wrong = r.source.server_info()["wrong_sources"]
        assert sum(wrong.values()) == 3 and wrong.get(stranger_key) == 2 and wrong.get(f"127.0.0.1:{m.ports[0]}") == 1
        assert any("wrong source" in line and "127.0.0.1:" in line for line in r.lines), r.lines
    finally:
        r.close()


def test_a_burst_of_forged_frames_is_counted_as_wrong_source_not_backlog(motive):
    """Forged frames queued behind one another are refused as 'wrong source', every one: a stranger's
    flood is not Motive's backlog (it was counted as 'stale backlog' when drained)."""
    m = motive()
    r = Running(m)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        r.wait(lambda: r.source.info is not None)
        stranger.bind(("127.0.0.1", 0))
        for k in range(300):  # faster than the bridge reads: they queue in the socket
            stranger.sendto(frame(10_000 + k), r.source.local_address)
        m.data.sendto(frame(1), r.source.local_address)
        r.wait(lambda: r.source.counts["wrong source"] + r.source.kernel_drops >= 300 and r.frames)
        time.sleep(0.05)
    finally:
        stranger.close()
        r.close()
    assert [f.frame_number for f in r.frames] == [1]
    assert r.source.counts["stale backlog"] == 0
    assert r.source.counts["wrong source"] + r.source.kernel_drops == 300


def test_unicast_config_against_multicast_motive_says_so_once(motive):
    m = motive(multicast=True)
    r = Running(m, reconnect_s=0.2)
    try:
        r.wait(lambda: r.source.counts["reconnects"] >= HINT_AFTER_RECONNECTS + 2)
    finally:
        r.close()
    hints = [line for line in r.lines if "[mocap.natnet] multicast = true" in line]
    assert len(hints) == 1, r.lines
    assert "239.255.42.99" in hints[0]


def test_reconnects_without_frames_suggest_multicast_once(motive):
    m = motive(multicast=False)          # a server info that does not say (e.g. a proxy): the reconnects tell
    r = Running(m, reconnect_s=0.2)
    try:
        r.wait(lambda: r.source.counts["reconnects"] >= HINT_AFTER_RECONNECTS + 2)
        assert len([x for x in r.lines if "[mocap.natnet] multicast = true" in x]) == 1, r.lines
        # frames flowing: no hint, and the count of connections without a frame starts again
        m.data.sendto(frame(1), r.source.local_address)
        r.wait(lambda: len(r.frames) == 1)
    finally:
        r.close()
    assert r.source._reconnects_without_frame == 0


def test_implausible_frame_number_jumps_are_restarts_not_missing_frames():
    class Pub:
        def __init__(self):
            self.sent = []

        def put(self, data):
            self.sent.append(decode(data, MarkerFrame))

    from bridges.mocap_source import SourceFrame
    lines = []
    bridge = MocapBridge(MocapConfig(), None, log=lines.append)
    bridge._pub = Pub()
    zero = ((0.0, 0.0, 0.0),) * 3

    def emit(fn):
        t = time.time_ns()
        bridge._emit(SourceFrame(fn, zero, (True, True, True), "mocap", t, t - 4_000_000))
    # garbage numbers (as edited datagrams carry them) between genuine ones
    for fn in (1000, 1001, 2**31 - 1, 1002, 1003, 1005, 1003 + MAX_GAP_FRAMES + 5, 1006):
        emit(fn)
    assert bridge.missing == 1                      # only 1003 -> 1005 is a gap
    assert bridge.restarts == 4
    assert bridge._pub.sent[-1].missing_frames == 1
    assert any("jumped" in line for line in lines)


@pytest.mark.parametrize("version", [nn.Version(3, 1), nn.Version(4, 1)])
def test_a_frame_whose_declared_lengths_disagree_with_the_packet_is_refused(version):
    """Every 32-bit length or count in a frame, edited, is refused or parses to the same frame."""
    import random
    import struct
    rng = random.Random(7)
    labeled = tuple(nn.LabeledMarker(i, (0.1 * k, 0.2, 0.3), 0.01, 0, 0.0) for k, i in enumerate(APEX))
    f = nn.FrameOfData(frame_number=1000, marker_sets=(nn.MarkerSet("plate", ((0.1, 0.2, 0.3),) * 3),),
                       unlabeled_markers=((1.0, 2.0, 3.0),),
                       rigid_bodies=(nn.RigidBody(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.001, 1),),
                       labeled_markers=labeled, timestamp=1.0)
    data = nn.pack_frame(f, version)
    want = nn.parse_frame_lean(nn.split_header(data)[1], version)
    refused = 0
    for off in list(range(2, 4)) + list(range(8, len(data) - 3)):     # the header size, then all but the number
        for val in (0, 1, 3, 28, 1000, 2**31 - 1, -1, rng.randrange(-2**31, 2**31)):
            d = bytearray(data)
            if off < 4:
                struct.pack_into("<H", d, 2, val & 0xFFFF)
            else:
                struct.pack_into("<i", d, off, val)
            if bytes(d) == data:
                continue
            try:
                got = nn.parse_frame_lean(nn.split_header(bytes(d))[1], version)
            except nn.NatNetError:
                refused += 1
                continue
            assert got.frame_number == want.frame_number and len(got.labeled_markers) == 3
    assert refused > 100


def test_a_burst_publishes_the_newest_frames_and_reports_the_backlog():
    """10,000 real frames in 0.2 s (issue 10: 0.55 s arrival -> publish p99 before): the bridge skips
    the frames queued behind newer ones, counts them, and stays current."""
    import importlib.util
    from tests.conftest import REPO
    spec = importlib.util.spec_from_file_location("bench_mocap_burst", REPO / "benchmarks" / "bench_mocap_burst.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    out = bench.burst(10_000, 0.2)
    bp = out["backpressure"]
    assert out["last_frame_number"] == 10_000                      # the newest pose was published
    assert bp["stale_backlog"] > 0
    assert out["frames_published"] + bp["stale_backlog"] + bp["kernel_drops"] >= 10_000 - 10
    assert out["missing_frames"] <= bp["kernel_drops"] + 10         # skipped frames are not missing ones
    assert out["arrival_to_publish_p99_s"] < 0.1, out              # was 0.26 s here (0.55 s in the issue)


def test_the_print_line_shows_backpressure():
    bridge = MocapBridge(MocapConfig(), None, log=lambda m: None)
    assert "behind" not in bridge.status_line()
    bridge.source.counts["stale backlog"] += 7
    bridge.late = 2
    line = bridge.status_line()
    assert "behind: kernel drops 0 skipped 7 late 2" in line, line
    assert bridge.stats()["backpressure"] == {"kernel_drops": 0, "stale_backlog": 7, "late_frames": 2,
                                              "late_bound_s": 0.005}


def test_a_frame_exposed_long_before_it_was_sent_is_dropped_not_dated_by_its_arrival():
    """A Motive PC that stalls sends its backlog late: by its own stamps such a frame is old, and dated by its
    arrival it would put an old plate pose at the present one's time. Frames with a system latency under the
    bound are dated by their stamps; those over it are dropped and counted."""
    from bridges.natnet_client import MAX_SYSTEM_LATENCY_S
    lines = []
    src = NatNetSource(NatNetConfig(), lines.append)
    hz = 10_000_000
    src.info = nn.ServerInfo("Motive", nn.Version(3, 1), V41, clock_frequency_hz=hz)
    src.transit_s = 0.0002
    received = 5_000_000_000
    fresh = nn.FrameOfData(frame_number=7, stamp_camera_mid_exposure=10 * hz, stamp_transmit=10 * hz + hz // 100)
    assert src.capture_ns(fresh, received) == received - int((0.01 + 0.0002) * 1e9)
    old = fresh._replace(frame_number=8, stamp_transmit=10 * hz + int(1.2 * hz))
    assert 1.2 > MAX_SYSTEM_LATENCY_S
    assert src.capture_ns(old, received) is None
    assert src.counts["frames exposed long before sent (dropped)"] == 1
    assert any("frame 8 dropped" in line and "1.200 s" in line for line in lines)
    # stamps that cannot be right (sent before exposed) fall back to the fixed delay, counted
    bad = fresh._replace(stamp_transmit=9 * hz)
    assert src.capture_ns(bad, received) == received
    assert src.counts["implausible camera stamps"] == 1
