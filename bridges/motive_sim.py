"""A simulated OptiTrack Motive: a NatNet server on UDP, fed by the simulated plant.

``tse-fb motive-sim CONFIG`` reads ``[motive_sim]`` of the system config. It
listens for NatNet commands on ``host:command_port`` (127.0.0.1 by default) and
behaves as Motive 3.x in unicast mode:

* ``NAT_CONNECT`` -> ``NAT_SERVERINFO`` (NatNet 4.1 by default; the version a
  client asks for in its connect, or later with ``Bitstream,X.Y``, if supported:
  3.0, 3.1, 4.0, 4.1, 4.2). The client is then streamed to at the address it
  connected from, until it disconnects or is silent for ``client_timeout_s``
  (clients send ``NAT_KEEPALIVE``).
* ``NAT_REQUEST_MODELDEF`` -> the plate: a marker set of the three apex
  markers, the ``all`` marker set, and a rigid body with the three markers.
* ``NAT_ECHOREQUEST`` -> ``NAT_ECHORESPONSE`` with the server clock.
* Frames of mocap data at ``rate_hz`` from the data port: labeled markers on
  the three apexes (ids ``rigid_body_id << 16 | k``), the plate marker sets,
  the plate rigid body, frame numbers, Motive timestamps, and camera
  mid-exposure / data received / transmit stamps on a 10 MHz server clock
  (zero exposure stamps with ``camera_timestamps = false``, as USB cameras
  such as the Flex 3 give).

The true marker positions come from ``sim/truth`` (``Truth.markers_base_m``,
base frame, published by the simulated plant), are interpolated to each
frame's exposure time, mapped to Motive's frame by ``base2motive`` (Y up by
default; the plant file's ``[registration]`` moves the base first, see
:func:`true_base2motive`) and disturbed as configured: a smooth systematic
bias (``[motive_sim.bias]``, :mod:`bridges.motive_bias`, off by default),
Gaussian noise per axis (seeded),
transmit latency, dropped frames, occluded markers, a stray reflection.
``sim/control`` (``SimControl.mocap_outage_s``) stops the frames for a while.
"""
from __future__ import annotations

import collections
import dataclasses
import heapq
import math
import signal
import socket
import sys
import threading
import time
from typing import Literal

import numpy as np

from tse_fb.config import ConfigError, field, ipv4, non_negative, positive
from tse_fb.frames import BASE2MOTIVE_Y_UP, RigidTransform, markers_plate, matrix_from_euler_xyz, matrix_from_point_pairs, quat_from_matrix
from tse_fb.geometry import Geometry
from tse_fb.logs import logger
from tse_fb.messages import SimControl, Truth, now_ns
from tse_fb.runtime import realtime_priority

from . import natnet as nn
from .motive_bias import BiasConfig, MarkerBias

CLOCK_HZ = 10_000_000          # Motive's high-resolution clock (ticks per second)
CLOCK_EPOCH_S = 5000.0         # the server clock reads this long after "boot" when the sim starts
EXTRAPOLATE_MAX_NS = 20_000_000  # beyond the newest truth, extrapolate at most this far, then hold


def _probability(v: float) -> str | None:
    return None if 0.0 <= v <= 1.0 else "must be within 0 .. 1"


def _apexes(v) -> str | None:
    return None if all(k in (1, 2, 3) for k in v) and len(set(v)) == len(v) else "must list apex numbers 1, 2, 3"


def _rate(v: float) -> str | None:
    return None if 1.0 <= v <= 1000.0 else "must be within 1 .. 1000 Hz"


@dataclasses.dataclass(frozen=True)
class MotiveSimConfig:
    """``[motive_sim]``: the simulated Motive."""

    host: str = field("127.0.0.1", doc="address the NatNet sockets bind to (loopback unless a lab wants more)",
                      check=ipv4)
    command_port: int = field(1510, doc="NatNet command port (Motive's default 1510)")
    data_port: int = field(1511, doc="NatNet data port, frames are sent from it (Motive's default 1511)")
    multicast: bool = field(False, doc="stream to multicast_group:data_port instead of unicast to each client "
                                       "(lab only, never in tests)")
    multicast_group: str = field("239.255.42.99", doc="multicast group for multicast streaming", check=ipv4)
    natnet_version: str = field("4.1", doc="NatNet version streamed unless a client asks for another (3.0, 3.1, 4.0, 4.1, 4.2)",
                                check=nn.version_field_check)
    app_name: str = field("Motive", doc="server application name in the server info")
    app_version: str = field("3.1.0.0", doc="server application version in the server info")
    rate_hz: float = field(100.0, doc="frame rate (Hz): 100 like the paper's Flex 3 cameras, up to 360+",
                           check=_rate)
    noise_m: float = field(0.0003, doc="marker noise, standard deviation per axis (m)", check=non_negative)
    seed: int = field(1, doc="seed of the noise, drop, occlusion and stray draws")
    latency_s: float = field(0.004, doc="camera mid-exposure to transmit (s): the frame is sent this late",
                             check=non_negative)
    camera_timestamps: bool = field(True, doc="send mid-exposure / data-received stamps (false: zeros, as USB "
                                              "cameras such as the Flex 3)")
    drop_probability: float = field(0.0, doc="probability that a frame is not sent (its number is skipped)",
                                    check=_probability)
    occluded_markers: tuple[int, ...] = field((), doc="apexes (1, 2, 3) whose marker is always occluded",
                                              check=_apexes)
    occlusion_probability: float = field(0.0, doc="probability per marker per frame of an occlusion",
                                         check=_probability)
    occlusion_style: Literal["flag", "omit"] = field(
        "flag", doc="'flag': stream an occluded marker with Motive's occluded bit and a model-filled position; "
                    "'omit': leave it out of the labeled markers")
    stray_probability: float = field(0.0, doc="probability per frame of a stray reflection", check=_probability)
    stray_kind: Literal["unlabeled", "mislabeled"] = field(
        "unlabeled", doc="'unlabeled': an extra unlabeled marker near an apex; 'mislabeled': the stray takes an "
                         "apex's label and that apex's true marker is lost")
    stray_distance_m: float = field(0.02, doc="distance of the stray reflection from the apex marker (m)",
                                    check=positive)
    rigid_body_name: str = field("plate", doc="name of the plate rigid body (and its marker set)")
    rigid_body_id: int = field(1, doc="streaming id of the plate rigid body; its markers' ids are id << 16 | k",
                               check=lambda v: None if 1 <= v <= 0x7FFF else "must be within 1 .. 32767")
    marker_size_m: float = field(0.0127, doc="marker diameter reported (m)", check=positive)
    first_frame: int = field(1, doc="number of the first frame", check=non_negative)
    truth_timeout_s: float = field(0.5, doc="with no sim/truth for this long the plate is out of view "
                                            "(frames carry no plate markers)", check=positive)
    client_timeout_s: float = field(10.0, doc="a unicast client silent this long (no keep-alive) is dropped",
                                    check=positive)
    realtime_priority: int = field(0, doc="SCHED_FIFO priority (1-99) of the frame thread: cameras expose on "
                                          "their own clock whatever else the PC runs (needs root or "
                                          "CAP_SYS_NICE; 0: normal scheduling)",
                                   check=lambda v: None if 0 <= v <= 99 else "must be 0 .. 99")
    base2motive: RigidTransform = field(
        default_factory=lambda: RigidTransform(BASE2MOTIVE_Y_UP, (0.0, 0.0, 0.0)),
        doc="the true base -> Motive transform: p_motive = R p_base + t (Y up by default)")
    bias: BiasConfig = field(default_factory=BiasConfig, doc="smooth systematic marker bias (off by default)")

    def __post_init__(self):
        if self.command_port == self.data_port:
            raise ValueError(f"command_port and data_port must differ, both are {self.command_port}")
        for name in ("command_port", "data_port"):
            p = getattr(self, name)
            if not 0 <= p <= 65535:
                raise ValueError(f"{name} = {p} is not a UDP port")
        try:
            nn.Version.parse(self.app_version)
        except ValueError:
            raise ValueError(f"app_version = {self.app_version!r} is not a version like '3.1.0.0'") from None


class _Client:
    __slots__ = ("addr", "version", "last_seen_s")

    def __init__(self, addr, version: nn.Version, now_s: float):
        self.addr = addr
        self.version = version
        self.last_seen_s = now_s


class MotiveSim:
    """The simulated Motive. ``start()`` opens the sockets and threads, ``close()`` stops them.

    Parameters
    ----------
    cfg : MotiveSimConfig
    geom : Geometry
        The robot's nominal geometry (for the rigid body's marker layout).
    session : zenoh.Session, optional
        Subscribes ``sim/truth`` and ``sim/control`` under ``prefix`` when given.
    """

    def __init__(self, cfg: MotiveSimConfig, geom: Geometry, session=None, prefix: str = "tse/tse1",
                 log=None, clock=None):
        from tse_fb.clock import NoClock
        self.clock = clock or NoClock()  # sim/truth is stamped on the drive host's clock
        self.cfg = cfg
        self.geom = geom
        self.session = session
        self.prefix = prefix
        self.log = log or logger("motive-sim")
        self.default_version = nn.Version.parse(cfg.natnet_version)
        self.rng = np.random.default_rng(cfg.seed)
        self.b2m = cfg.base2motive
        self._R_bm = self.b2m.R
        self.bias = MarkerBias(cfg.bias)
        # Rigid body layout: pivot at the markers' centroid; body axes = Motive axes at zero plate rotation.
        plate = markers_plate(geom)
        self._centroid_plate = plate.mean(axis=0)
        self._offsets_body = (plate - self._centroid_plate) @ self._R_bm.T
        self._lock = threading.Lock()
        self._truth: collections.deque = collections.deque(maxlen=256)  # (stamp_ns, markers (3,3), R_plate)
        self._truth_rx_s = -math.inf
        self._clients: dict[tuple, _Client] = {}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._subs = []
        self._outage_until_ns = 0
        self.cmd_sock: socket.socket | None = None
        self.data_sock: socket.socket | None = None
        self.t0_ns = 0
        self.frame_number = cfg.first_frame
        self.counts = collections.Counter()
        self.last_frame: nn.FrameOfData | None = None

    # --- lifecycle ---------------------------------------------------------------
    def start(self) -> "MotiveSim":
        c = self.cfg
        self.cmd_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.data_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.cmd_sock.bind((c.host, c.command_port))
            self.data_sock.bind((c.host, c.data_port))
        except OSError as exc:
            self.cmd_sock.close()
            self.data_sock.close()
            raise ConfigError(f"motive_sim: cannot bind UDP {c.host}:{c.command_port}/{c.data_port}: {exc}") from None
        if c.multicast:
            self.data_sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
        self.data_sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self.cmd_sock.settimeout(0.2)
        self.t0_ns = now_ns()
        if self.session is not None:
            from tse_fb.messages import MessageError, decode

            def on_truth(sample):
                try:
                    t = decode(sample.payload.to_bytes(), Truth)
                except MessageError as exc:
                    self.counts["malformed truth"] += 1
                    if self.counts["malformed truth"] <= 5:
                        self.log(f"refused sim/truth: {exc}")
                    return
                self.set_truth(t.markers_base_m, t.pose, self.clock.to_local("drives", t.stamp_ns))

            def on_control(sample):
                try:
                    m = decode(sample.payload.to_bytes(), SimControl)
                except MessageError as exc:
                    self.log(f"refused sim/control: {exc}")
                    return
                if m.mocap_outage_s > 0:
                    self.outage(m.mocap_outage_s)

            self._subs = [self.session.declare_subscriber(f"{self.prefix}/{Truth.key}", on_truth),
                          self.session.declare_subscriber(f"{self.prefix}/{SimControl.key}", on_control)]
        for target, name in ((self._command_loop, "natnet-command"), (self._frame_loop, "natnet-frames")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self.log(f"NatNet {self.default_version.major}.{self.default_version.minor} server on "
                 f"{c.host}:{c.command_port} (data {c.data_port}), {c.rate_hz:g} Hz")
        return self

    def close(self):
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # the session may already be closed
                pass
        self._subs = []
        for s in (self.cmd_sock, self.data_sock):
            if s is not None:
                s.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    @property
    def command_address(self) -> tuple[str, int]:
        return self.cmd_sock.getsockname()

    # --- inputs ----------------------------------------------------------------------
    def set_truth(self, markers_base_m, pose=None, stamp_ns: int | None = None):
        """The plant's true apex markers (base frame, (3, 3) m) at ``stamp_ns`` (host clock)."""
        m = np.asarray(markers_base_m, dtype=float).reshape(3, 3)
        R = matrix_from_euler_xyz(pose[3:6]) if pose is not None else None
        with self._lock:
            stamp = now_ns() if stamp_ns is None else int(stamp_ns)
            if self._truth and stamp <= self._truth[-1][0]:
                self._truth.clear()  # time went backwards: a new plant run
            self._truth.append((stamp, m, R))
            self._truth_rx_s = time.monotonic()

    def outage(self, seconds: float):
        """Send no frames for ``seconds`` from now (frame numbers go on)."""
        self._outage_until_ns = now_ns() + int(seconds * 1e9)
        self.log(f"mocap outage for {seconds:g} s")

    # --- server clock ------------------------------------------------------------------
    def ticks(self, t_ns: int) -> int:
        return int(CLOCK_EPOCH_S * CLOCK_HZ) + (t_ns - self.t0_ns) * CLOCK_HZ // 1_000_000_000

    def server_info(self, version: nn.Version) -> nn.ServerInfo:
        c = self.cfg
        return nn.ServerInfo(c.app_name, nn.Version.parse(c.app_version), version, CLOCK_HZ,
                             self.data_sock.getsockname()[1], c.multicast, c.multicast_group)

    def model_definitions(self) -> nn.ModelDefinitions:
        c = self.cfg
        names = tuple(f"Marker{k}" for k in (1, 2, 3))
        rb = nn.RigidBodyDescription(
            c.rigid_body_name, c.rigid_body_id, -1, (0.0, 0.0, 0.0),
            tuple(nn.RigidBodyMarkerDescription(n, 0, tuple(float(x) for x in o))
                  for n, o in zip(names, self._offsets_body)),
            (0.0, 0.0, 0.0, 1.0))
        return nn.ModelDefinitions((nn.MarkerSetDescription(c.rigid_body_name, names),
                                    nn.MarkerSetDescription("all", tuple(f"{c.rigid_body_name}_{n}" for n in names)),
                                    rb))

    # --- command channel -----------------------------------------------------------------
    def _send_cmd(self, data: bytes, addr):
        try:
            self.cmd_sock.sendto(data, addr)
        except OSError as exc:
            self.counts["send errors"] += 1
            self.log(f"cannot answer {addr}: {exc}")

    def _client_version(self, wanted) -> nn.Version:
        if wanted is not None:
            try:
                return nn.check_version(nn.Version(wanted.major, wanted.minor))
            except nn.NatNetError:
                self.log(f"client asked for NatNet {wanted}, streaming {self.default_version} instead")
        return self.default_version

    def _command_loop(self):
        while not self._stop.is_set():
            try:
                data, addr = self.cmd_sock.recvfrom(65536)
            except socket.timeout:
                self._expire_clients()
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            try:
                self._handle_command(data, addr)
            except nn.NatNetError as exc:
                self.counts["malformed commands"] += 1
                if self.counts["malformed commands"] <= 10:
                    self.log(f"refused a command from {addr}: {exc}")

    def _handle_command(self, data: bytes, addr):
        try:
            pkt = nn.parse_packet(data, requests=True)
        except nn.NatNetError as exc:
            if exc.what == "message id":
                self._send_cmd(nn.pack_unrecognized(), addr)
            raise
        now_s = time.monotonic()
        mid, body = pkt.message_id, pkt.body
        self.counts[nn.MESSAGE_NAMES.get(mid, str(mid))] += 1
        with self._lock:
            client = self._clients.get(addr)
            if client is not None:
                client.last_seen_s = now_s
        if mid == nn.NAT_CONNECT:
            version = self._client_version(body.version)
            with self._lock:
                self._clients[addr] = _Client(addr, version, now_s)
            self._send_cmd(nn.pack_server_info(self.server_info(version)), addr)
            self.log(f"client {addr[0]}:{addr[1]} connected, NatNet {version.major}.{version.minor}")
        elif mid == nn.NAT_REQUEST_MODELDEF:
            version = client.version if client else self.default_version
            self._send_cmd(nn.pack_model_definitions(self.model_definitions(), version), addr)
        elif mid == nn.NAT_ECHOREQUEST:
            self._send_cmd(nn.pack_echo_response(body.client_stamp, self.ticks(now_ns())), addr)
        elif mid == nn.NAT_DISCONNECT:
            with self._lock:
                self._clients.pop(addr, None)
            self.log(f"client {addr[0]}:{addr[1]} disconnected")
        elif mid == nn.NAT_REQUEST_FRAMEOFDATA:
            frame = self.last_frame
            if frame is not None:
                version = client.version if client else self.default_version
                self._send_cmd(nn.pack_frame(frame, version), addr)
        elif mid == nn.NAT_REQUEST:
            self._send_cmd(self._answer_request(body.text, client), addr)
        # NAT_KEEPALIVE: last_seen already refreshed

    def _answer_request(self, text: str, client: _Client | None) -> bytes:
        parts = [p.strip() for p in text.split(",")]
        cmd = parts[0].lower()
        if cmd == "bitstream":
            if len(parts) == 1:
                v = client.version if client else self.default_version
                return nn.pack_response(text=f"Bitstream,{v.major}.{v.minor}")
            try:
                v = nn.check_version(nn.Version.parse(parts[1]))
            except (ValueError, nn.NatNetError):
                return nn.pack_response(code=-1)
            if client is None:
                return nn.pack_response(code=-1)
            client.version = nn.Version(v.major, v.minor)
            self.log(f"client {client.addr[0]}:{client.addr[1]} switched to NatNet {v.major}.{v.minor}")
            return nn.pack_response(code=0)
        if cmd == "framerate":
            return nn.pack_message(nn.NAT_RESPONSE, np.float32(self.cfg.rate_hz).tobytes())
        if cmd in ("timelineplay", "timelinestop", "setplaybackcurrentframe", "livemode"):
            return nn.pack_response(code=0)
        return nn.pack_unrecognized()

    def _expire_clients(self):
        now_s = time.monotonic()
        with self._lock:
            gone = [a for a, c in self._clients.items() if now_s - c.last_seen_s > self.cfg.client_timeout_s]
            for a in gone:
                del self._clients[a]
        for a in gone:
            self.log(f"client {a[0]}:{a[1]} timed out (no keep-alive for {self.cfg.client_timeout_s:g} s)")

    def clients(self) -> list[tuple[tuple, nn.Version]]:
        with self._lock:
            return [(c.addr, c.version) for c in self._clients.values()]

    # --- frames ----------------------------------------------------------------------------
    def _truth_at(self, t_ns: int):
        """True markers (3, 3) and plate rotation at ``t_ns``, interpolated; None if out of view."""
        with self._lock:
            if not self._truth or time.monotonic() - self._truth_rx_s > self.cfg.truth_timeout_s:
                return None
            hist = self._truth   # oldest first; walk back from the newest to the bracket
            n = len(hist)
            newest = hist[n - 1]
            if t_ns >= newest[0]:
                if n >= 2 and t_ns - newest[0] <= EXTRAPOLATE_MAX_NS:
                    a, b = hist[n - 2], newest
                    w = (t_ns - a[0]) / (b[0] - a[0])
                    return a[1] + w * (b[1] - a[1]), b[2]
                return newest[1], newest[2]
            for i in range(n - 2, -1, -1):
                a = hist[i]
                if a[0] <= t_ns:
                    b = hist[i + 1]
                    w = (t_ns - a[0]) / (b[0] - a[0])
                    return a[1] + w * (b[1] - a[1]), (a[2] if w < 0.5 else b[2])
            return hist[0][1], hist[0][2]

    def build_frame(self, t_exp_ns: int) -> nn.FrameOfData:
        """The frame of exposure time ``t_exp_ns`` (host clock), without its transmit stamp."""
        c = self.cfg
        rng = self.rng
        truth = self._truth_at(t_exp_ns)
        rb_id = c.rigid_body_id
        labeled, plate_set, rigid_bodies, unlabeled = [], [], [], []
        if truth is not None:
            markers_b, R_plate = truth
            true_m = self.b2m.apply(markers_b)                     # (3, 3) Motive frame
            if c.bias.enabled:
                true_m = true_m + self.bias(true_m)                # what the cameras' calibration makes of it
            meas = true_m + rng.normal(0.0, c.noise_m, size=(3, 3)) if c.noise_m > 0 else true_m.copy()
            occluded = [(k + 1) in c.occluded_markers or rng.random() < c.occlusion_probability for k in range(3)]
            # the rigid body from the markers Motive saw (pivot = centroid of the body's markers)
            if R_plate is not None:
                R_body = self._R_bm @ R_plate @ self._R_bm.T
            else:
                R_body = matrix_from_point_pairs(self._offsets_body, true_m - true_m.mean(axis=0))
            tracked = sum(not o for o in occluded) == 3
            pivot = meas.mean(axis=0) if tracked else true_m.mean(axis=0)
            model = pivot + self._offsets_body @ R_body.T          # model-filled marker positions
            err = float(np.mean(np.linalg.norm(meas - model, axis=1))) if tracked else 0.0
            rigid_bodies.append(nn.RigidBody(rb_id, _f3(pivot), quat_from_matrix(R_body), err,
                                             nn.RB_TRACKING_VALID if tracked else 0))
            stray = None
            if c.stray_probability > 0 and rng.random() < c.stray_probability:
                k = int(rng.integers(3))
                d = rng.normal(size=3)
                stray = (k, true_m[k] + c.stray_distance_m * d / np.linalg.norm(d))
            for k in range(3):
                mid = (rb_id << 16) | (k + 1)
                pos, params = meas[k], nn.MARKER_PC_SOLVED | nn.MARKER_HAS_MODEL
                if stray is not None and c.stray_kind == "mislabeled" and stray[0] == k:
                    pos = stray[1]                                # Motive took the reflection for this marker
                elif occluded[k]:
                    if c.occlusion_style == "omit":
                        plate_set.append(_f3(model[k]))
                        continue
                    pos, params = model[k], nn.MARKER_OCCLUDED | nn.MARKER_MODEL_SOLVED | nn.MARKER_HAS_MODEL
                resid = float(np.linalg.norm(pos - model[k]))
                labeled.append(nn.LabeledMarker(mid, _f3(pos), c.marker_size_m, params, resid))
                plate_set.append(_f3(pos))
            if stray is not None and c.stray_kind == "unlabeled":
                labeled.append(nn.LabeledMarker(50_000 + int(rng.integers(1000)), _f3(stray[1]), c.marker_size_m,
                                                nn.MARKER_UNLABELED | nn.MARKER_PC_SOLVED, 0.0))
        marker_sets = (nn.MarkerSet(c.rigid_body_name, tuple(plate_set)), nn.MarkerSet("all", tuple(plate_set)))
        mid_ticks = self.ticks(t_exp_ns)
        lat_ticks = int(c.latency_s * CLOCK_HZ)
        return nn.FrameOfData(
            frame_number=self.frame_number, marker_sets=marker_sets, unlabeled_markers=tuple(unlabeled),
            rigid_bodies=tuple(rigid_bodies), labeled_markers=tuple(labeled),
            timestamp=(t_exp_ns - self.t0_ns) / 1e9 + CLOCK_EPOCH_S,
            stamp_camera_mid_exposure=mid_ticks if c.camera_timestamps else 0,
            stamp_data_received=mid_ticks + (lat_ticks * 3) // 4 if c.camera_timestamps else 0,
            stamp_transmit=0, params=0)

    def _destinations(self) -> dict[nn.Version, list]:
        if self.cfg.multicast:
            return {self.default_version: [(self.cfg.multicast_group, self.cfg.data_port)]}
        out: dict[nn.Version, list] = {}
        with self._lock:
            for cl in self._clients.values():
                out.setdefault(cl.version, []).append(cl.addr)
        return out

    def _transmit(self, frame: nn.FrameOfData):
        dests = self._destinations()
        if not dests:
            return
        frame = frame._replace(stamp_transmit=self.ticks(now_ns()))
        for version, addrs in dests.items():
            data = nn.pack_frame(frame, version)
            for a in addrs:
                try:
                    self.data_sock.sendto(data, a)
                    self.counts["frames sent"] += 1
                except OSError as exc:
                    self.counts["send errors"] += 1
                    if self.counts["send errors"] <= 5:
                        self.log(f"cannot send a frame to {a}: {exc}")

    def _frame_loop(self):
        if realtime_priority(self.cfg.realtime_priority, log=self.log):   # this thread only
            self.log(f"frame thread runs SCHED_FIFO priority {self.cfg.realtime_priority}")
        period_ns = int(round(1e9 / self.cfg.rate_hz))
        latency_ns = int(self.cfg.latency_s * 1e9)
        pending: list = []   # (due_ns, seq, frame), a heap
        seq = 0
        next_exp = now_ns() + period_ns
        while not self._stop.is_set():
            now = now_ns()
            if now >= next_exp:
                t_exp = next_exp
                next_exp += period_ns
                frame = self.build_frame(t_exp)
                self.frame_number += 1
                self.last_frame = frame
                self.counts["frames"] += 1
                if t_exp < self._outage_until_ns:
                    self.counts["frames in outage"] += 1
                elif self.cfg.drop_probability > 0 and self.rng.random() < self.cfg.drop_probability:
                    self.counts["frames dropped"] += 1
                else:
                    heapq.heappush(pending, (t_exp + latency_ns, seq, frame))
                    seq += 1
                continue
            while pending and pending[0][0] <= now:
                self._transmit(heapq.heappop(pending)[2])
            wake = min(next_exp, pending[0][0]) if pending else next_exp
            delay = (wake - now_ns()) / 1e9
            if delay > 0:
                time.sleep(min(delay, 0.05))


def true_base2motive(system, sim_cfg: MotiveSimConfig) -> RigidTransform:
    """The simulated Motive's true base -> Motive: ``[motive_sim.base2motive]`` after the
    ``[registration]`` of the plant file ``[drives].plant_file`` names (if it has one)."""
    from .plant import DEFAULT_PLANT_FILE, Registration
    plant_file = system.raw("drives").get("plant_file", "plant_default.toml")  # as DrivesConfig reads it
    path = system.resolve(plant_file) if plant_file else DEFAULT_PLANT_FILE
    if not path.exists():
        return sim_cfg.base2motive  # no plant here (a test feeding sim/truth itself)
    reg = Registration.from_toml(path)
    return sim_cfg.base2motive.compose(reg.transform())


def _f3(v) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


# --- command line -------------------------------------------------------------------------
def add_arguments(parser):
    parser.add_argument("config", help="system config TOML (its [motive_sim] table)")


def main(args) -> int:
    from tse_fb.runtime import SWITCH_INTERVAL_S, freeze_startup_objects
    from tse_fb.sysconfig import SystemConfig
    from tse_fb.transport import open_session

    cfg = SystemConfig(args.config)
    sim_cfg = cfg.section("motive_sim", MotiveSimConfig, required=False)
    sim_cfg = dataclasses.replace(sim_cfg, base2motive=true_base2motive(cfg, sim_cfg))
    geom = cfg.robot()
    zcfg = cfg.zenoh("motive_sim")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    sys.setswitchinterval(SWITCH_INTERVAL_S)  # the frame thread must not wait 5 ms behind the truth callbacks
    session = open_session(zcfg)
    try:
        from tse_fb.clock import clock_for
        clock = clock_for(session, zcfg, "motive_sim")
        sim = MotiveSim(sim_cfg, geom, session, zcfg.prefix, clock=clock).start()
        freeze_startup_objects()
        try:
            while not stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            sim.close()
            clock.close()
    finally:
        session.close()
    return 0


__all__ = ["MotiveSimConfig", "MotiveSim", "CLOCK_HZ", "true_base2motive"]
