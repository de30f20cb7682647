"""The live source: a NatNet client for Motive 3.x (NatNet 4.x) and Motive 2.x (NatNet 3.x).

Handshake (unicast): ``NAT_CONNECT`` (with the wanted NatNet version, as SDK 4
clients send it) -> ``NAT_SERVERINFO`` (stream version, clock frequency, data
port, multicast), then ``NAT_REQUEST_MODELDEF`` -> ``NAT_MODELDEF``, and a few
``NAT_ECHOREQUEST`` round trips whose shortest half-RTT is the transit latency.
In unicast Motive streams to the address the client connected from, so one
socket carries commands and frames; the client sends ``NAT_KEEPALIVE`` every
``keepalive_s``. In multicast (only if configured) frames arrive on a second
socket joined to the group on ``data_port``. With no frame for ``reconnect_s``
the client connects again (Motive restarted, or was started late).

Apex markers: the three labeled markers with ids ``marker_ids``, or, by rigid
body membership, ``rigid_body_id << 16 | member`` for the members
``apex_members`` of the rigid body (``rigid_body_id``, or the one named
``rigid_body_name`` in the model definitions). A marker is valid if it is in the
frame, finite, and not occluded (an occluded marker's position is Motive's model
fill, not a measurement; ``accept_occluded`` takes it anyway).

Capture time on this host's clock: with camera stamps (Ethernet cameras),
``arrival - (transmit - mid_exposure) / clock_frequency - transit``; without
them (USB cameras such as the Flex 3 send zeros), ``arrival - fixed_delay_s``.
Arrival is the kernel's receive timestamp (SO_TIMESTAMPNS) where available.
Frames are read by :func:`bridges.natnet.parse_frame_lean` (NatNet 4.1+ skips
the sections it does not need by their byte counts, ~5x faster than a full
parse). Datagrams are taken only from Motive's two sockets, as NatNet uses them: frames from
its data port (``data_port``, or the one its server info names), everything else from its
command port; any other source (address, port) is refused as "wrong source". Every refused
datagram is counted by kind, never raised.

Backpressure: when several frames wait in the socket (the bridge fell behind, or a burst), the
newest is taken and the older ones are counted as "stale backlog", never published late; the
kernel's receive-buffer drop count (SO_RXQ_OVFL, Linux) is read from each datagram as
``kernel_drops``.

A unicast config against a multicast Motive gets no frames: the client says so once, naming
``[mocap.natnet] multicast = true``, when the server info says Motive streams multicast, or
after ``HINT_AFTER_RECONNECTS`` connections without a frame.
"""
from __future__ import annotations

import dataclasses
import math
import select
import socket
import struct
import sys
import time
from typing import Literal

from tse_fb.config import ConfigError, field, ipv4, non_negative, positive

from . import natnet as nn
from .mocap_source import MocapSource, SourceFrame, register

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_TIMESPEC = struct.Struct("qq")
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40 if sys.platform.startswith("linux") else None)
_U32 = struct.Struct("I")
_ZERO = (0.0, 0.0, 0.0)
HINT_AFTER_RECONNECTS = 3     # connections without a frame before the multicast hint
DRAIN_MAX = 256               # datagrams read behind a frame before the newest is published (a flood
                              # must not hold the frame back forever)
MAX_SYSTEM_LATENCY_S = 1.0    # exposure -> transmit by Motive's stamps beyond this: the frame is dropped
WRONG_SOURCES_KEPT = 16       # distinct wrong (address, port) sources listed in server_info


def _version_or_empty(v: str) -> str | None:
    return None if v == "" else nn.version_field_check(v)


def _marker_ids(v) -> str | None:
    if len(v) not in (0, 3):
        return "must be empty or list three labeled-marker ids (apex 1, 2, 3)"
    if any(i <= 0 for i in v) or len(set(v)) != len(v):
        return "must be three different positive ids"
    return None


def _members(v) -> str | None:
    return None if all(1 <= m <= 0xFFFF for m in v) and len(set(v)) == 3 else "must be three different member ids >= 1"


@dataclasses.dataclass(frozen=True)
class NatNetConfig:
    """``[mocap.natnet]``: how to reach Motive, and which of its markers are the apexes."""

    server: str = field("127.0.0.1", doc="Motive's IPv4 address", check=ipv4)
    local: str = field("127.0.0.1", doc="this host's address on the mocap network (bind and multicast interface)",
                       check=ipv4)
    command_port: int = field(1510, doc="Motive's command port (Motive's default 1510)")
    data_port: int = field(1511, doc="Motive's data port, used in multicast mode (Motive's default 1511)")
    multicast: bool = field(False, doc="receive frames from multicast_group:data_port (only if Motive streams "
                                       "multicast; never in tests)")
    multicast_group: str = field("239.255.42.99", doc="Motive's multicast group", check=ipv4)
    natnet_version: str = field("", doc="NatNet version to ask for, e.g. '3.1' or '4.1' ('' takes what the "
                                        "server streams)", check=_version_or_empty)
    capture_time: Literal["auto", "fixed"] = field(
        "auto", doc="'auto': from the camera stamps when present, else fixed_delay_s; 'fixed': always fixed_delay_s")
    fixed_delay_s: float = field(0.0, doc="exposure -> arrival here (s) when cameras give no stamps (USB cameras "
                                          "such as the Flex 3); measure it in the lab", check=non_negative)
    transit_s: float = field(0.0, doc="network transit Motive -> here (s) when the echo measurement is off or "
                                      "unanswered", check=non_negative)
    echo_count: int = field(16, doc="echo round trips at connect to measure the transit (0: use transit_s)",
                            check=non_negative)
    connect_timeout_s: float = field(1.0, doc="resend NAT_CONNECT after this long without a server info",
                                     check=positive)
    keepalive_s: float = field(1.0, doc="unicast keep-alive period (s)", check=positive)
    reconnect_s: float = field(3.0, doc="no frame for this long: connect again", check=positive)
    recv_buffer_bytes: int = field(4 << 20, doc="UDP receive buffer (absorbs bursts at 360 Hz)", check=positive)
    marker_ids: tuple[int, ...] = field((), doc="labeled-marker ids of apex 1, 2, 3 (model << 16 | member); "
                                                "empty: use the rigid body below", check=_marker_ids)
    rigid_body_name: str = field("plate", doc="Motive rigid body holding the three apex markers (looked up in "
                                              "the model definitions when rigid_body_id = 0)")
    rigid_body_id: int = field(0, doc="its streaming id (0: look it up by rigid_body_name)",
                               check=lambda v: None if 0 <= v <= 0x7FFF else "must be within 0 .. 32767")
    apex_members: tuple[int, int, int] = field((1, 2, 3), doc="the rigid body's member (marker) number of apex "
                                                              "1, 2, 3, as Motive numbers them from 1",
                                               check=_members)
    accept_occluded: bool = field(False, doc="report occluded (model-filled) markers as valid")

    def __post_init__(self):
        for name in ("command_port", "data_port"):
            p = getattr(self, name)
            if not 0 < p <= 65535:
                raise ValueError(f"{name} = {p} is not a UDP port")


@register
class NatNetSource(MocapSource):
    """Frames from a live Motive (or the simulated one) over NatNet/UDP."""

    kind = "natnet"
    config_class = NatNetConfig
    malformed_kinds = frozenset({"truncated", "oversized", "garbage", "malformed", "unsupported",
                                 "before server info"})

    def __init__(self, cfg: NatNetConfig, log):
        super().__init__(log)
        self.cfg = cfg
        self.wanted = nn.Version.parse(cfg.natnet_version) if cfg.natnet_version else None
        self.info: nn.ServerInfo | None = None
        self.version: nn.Version | None = None
        self.defs: nn.ModelDefinitions | None = None
        self.apex_ids: tuple[int, int, int] | None = None
        self._apex_index: dict[int, int] = {}
        self.transit_s = cfg.transit_s
        self.transit_measured = False
        self._rtts: list[int] = []
        self._echo_sent = 0
        self.cmd_sock: socket.socket | None = None
        self.data_sock: socket.socket | None = None
        self._server = (cfg.server, cfg.command_port)
        self._models_changed = False
        self._bitstream_asked = False
        self.wrong_sources: dict[str, int] = {}      # "address:port" -> datagrams refused (the first few sources)
        self._hinted = False
        self.kernel_drops = 0                        # datagrams the kernel dropped for a full receive buffer
        if cfg.marker_ids:
            self._set_apex_ids(tuple(cfg.marker_ids))
        elif cfg.rigid_body_id > 0:
            self._set_apex_ids(tuple((cfg.rigid_body_id << 16) | m for m in cfg.apex_members))

    @classmethod
    def from_config(cls, cfg: NatNetConfig, base_dir, log) -> "NatNetSource":
        return cls(cfg, log)

    # --- sockets ----------------------------------------------------------------------
    def _socket(self, bind) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.cfg.recv_buffer_bytes)
        for opt in (SO_TIMESTAMPNS, SO_RXQ_OVFL):
            if opt is not None:
                try:
                    s.setsockopt(socket.SOL_SOCKET, opt, 1)
                except OSError:
                    pass
        if self.cfg.multicast and bind[1]:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(bind)
        except OSError as exc:
            s.close()
            raise ConfigError(f"mocap.natnet: cannot bind UDP {bind[0]}:{bind[1]}: {exc}") from None
        return s

    def open(self):
        c = self.cfg
        self.cmd_sock = self._socket((c.local, 0))
        if c.multicast:
            self.data_sock = self._socket(("", c.data_port))
            mreq = socket.inet_aton(c.multicast_group) + socket.inet_aton(c.local)
            self.data_sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        self._connect()

    def close(self):
        if self.cmd_sock is not None:
            try:
                if self.info is not None:
                    self.cmd_sock.sendto(nn.pack_empty(nn.NAT_DISCONNECT), self._server)
            except OSError:
                pass
            self.cmd_sock.close()
        if self.data_sock is not None:
            self.data_sock.close()

    @property
    def local_address(self) -> tuple[str, int]:
        return self.cmd_sock.getsockname()

    def _send(self, data: bytes):
        try:
            self.cmd_sock.sendto(data, self._server)
        except OSError as exc:
            self.refuse("send errors", f"cannot send to {self._server}: {exc}")

    def _connect(self):
        self._last_connect_s = time.monotonic()
        self._send(nn.pack_connect(self.wanted or (4, 1, 0, 0)))

    # --- apex ids -------------------------------------------------------------------------
    def _set_apex_ids(self, ids):
        self.apex_ids = tuple(ids)
        self._apex_index = {i: k for k, i in enumerate(ids)}

    def _resolve(self):
        if self.cfg.marker_ids or self.cfg.rigid_body_id > 0 or self.defs is None:
            return
        rb = self.defs.rigid_body(self.cfg.rigid_body_name)
        if rb is None:
            names = [r.name for r in self.defs.rigid_bodies]
            self.refuse("no such rigid body", f"Motive has no rigid body {self.cfg.rigid_body_name!r} "
                                              f"(it has {names}); apex markers unknown")
            return
        if len(rb.markers) and max(self.cfg.apex_members) > len(rb.markers):
            self.refuse("apex members", f"rigid body {rb.name!r} has {len(rb.markers)} markers, "
                                        f"apex_members = {list(self.cfg.apex_members)}")
        ids = tuple((rb.id << 16) | m for m in self.cfg.apex_members)
        if ids != self.apex_ids:
            self.log(f"apex markers: rigid body {rb.name!r} (id {rb.id}) members {list(self.cfg.apex_members)} "
                     f"-> labeled marker ids {list(ids)}")
            self._set_apex_ids(ids)

    # --- the loop ---------------------------------------------------------------------------
    def run(self, emit, stop):
        c = self.cfg
        socks = [s for s in (self.cmd_sock, self.data_sock) if s is not None]
        anc = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_U32.size)
        for s in socks:
            s.settimeout(0.05)
        now = time.monotonic()
        last_keepalive = last_defs_req = last_echo = now
        self._last_frame_s = now
        while not stop.is_set():
            if len(socks) == 1:
                sock = socks[0]
            else:
                ready, _, _ = select.select(socks, [], [], 0.05)
                sock = ready[0] if ready else None
            data = None
            if sock is not None:
                try:
                    data, ancdata, flags, addr = sock.recvmsg(65536, anc)
                except (socket.timeout, BlockingIOError):
                    data = None
                except OSError as exc:
                    if stop.is_set():
                        return
                    self.refuse("socket errors", str(exc))
                    time.sleep(0.05)
            if data is not None and self._is_frame(data):
                data, ancdata, flags, addr = self._newest_frame(sock, anc, (data, ancdata, flags, addr), emit)
            if data is not None:
                self._take(data, ancdata, flags, addr, emit)
            # housekeeping, cheap enough to check every wake-up
            now = time.monotonic()
            if self.info is None:
                if now - self._last_connect_s > c.connect_timeout_s:
                    self.counts["connect retries"] += 1
                    if self.counts["connect retries"] in (1, 10) or self.counts["connect retries"] % 100 == 0:
                        self.log(f"no answer from Motive at {c.server}:{c.command_port}, connecting again")
                    self._connect()
                continue
            if not c.multicast and now - last_keepalive >= c.keepalive_s:
                self._send(nn.pack_empty(nn.NAT_KEEPALIVE))
                last_keepalive = now
            if self._echo_sent < c.echo_count and now - last_echo >= 0.01:
                self._send(nn.pack_echo_request(time.time_ns()))
                self._echo_sent += 1
                last_echo = now
            need_defs = self.defs is None or self._models_changed
            if need_defs and now - last_defs_req >= 1.0:
                self._send(nn.pack_empty(nn.NAT_REQUEST_MODELDEF))
                last_defs_req = now
                self._models_changed = False
            if now - self._last_frame_s > c.reconnect_s and now - self._last_connect_s > c.reconnect_s:
                self.counts["reconnects"] += 1
                self.log(f"no frame for {now - self._last_frame_s:.1f} s, connecting again")
                self._reconnects_without_frame += 1
                if self._reconnects_without_frame >= HINT_AFTER_RECONNECTS:
                    self._hint_multicast(f"{self._reconnects_without_frame} connections without a frame")
                self._connect()

    _reconnects_without_frame = 0

    def _data_port(self) -> int:
        """Motive's data port: the one its server info names, else the configured one."""
        return self.info.data_port if self.info is not None and self.info.data_port else self.cfg.data_port

    def _hint_multicast(self, why: str):
        if self._hinted or self.cfg.multicast:
            return
        self._hinted = True
        group = self.info.multicast_group if self.info is not None and self.info.multicast else None
        where = f" to {group}:{self._data_port()}" if group else ""
        self.log(f"{why}: Motive may stream multicast{where}, which a unicast client never receives; "
                 f"if so, set [mocap.natnet] multicast = true (and multicast_group, data_port)")

    def _wrong_source(self, data: bytes, addr, expected: str):
        key = f"{addr[0]}:{addr[1]}"
        if key in self.wrong_sources or len(self.wrong_sources) < WRONG_SOURCES_KEPT:
            self.wrong_sources[key] = self.wrong_sources.get(key, 0) + 1
        self.refuse("wrong source", f"{len(data)} bytes from {key}, not Motive's {expected}")

    @staticmethod
    def _is_frame(data: bytes) -> bool:
        return len(data) >= 4 and data[0] == nn.NAT_FRAMEOFDATA and data[1] == 0

    def _take(self, data, ancdata, flags, addr, emit):
        received_ns = None
        for level, kind, cdata in ancdata:
            if level != socket.SOL_SOCKET:
                continue
            if kind == SO_TIMESTAMPNS and len(cdata) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(cdata)
                received_ns = sec * 1_000_000_000 + nsec
            elif kind == SO_RXQ_OVFL and len(cdata) >= _U32.size:
                drops = _U32.unpack_from(cdata)[0]      # the socket's cumulative count
                if drops > self.kernel_drops:
                    if self.kernel_drops == 0 or drops // 1000 > self.kernel_drops // 1000:
                        self.log(f"the kernel dropped {drops} datagrams so far (receive buffer full: the "
                                 f"bridge cannot keep up)")
                    self.kernel_drops = drops
        if received_ns is None:
            received_ns = time.time_ns()
        if flags & socket.MSG_TRUNC:
            self.refuse("oversized", f"datagram from {addr} larger than 64 KiB, truncated by the kernel")
        else:
            self._handle(data, addr, received_ns, emit)

    def _newest_frame(self, sock, anc, first, emit):
        """Drain what waits in ``sock`` after the frame ``first``: other messages are handled, of the
        frames only the newest is kept; the older ones are counted as "stale backlog"."""
        newest = first
        motive = (self.cfg.server, self._data_port())  # only Motive's own frames are a backlog; others are refused
        for _ in range(DRAIN_MAX):
            # only what already waits: a timeout socket would wait for the next datagram, MSG_DONTWAIT or not
            if not select.select([sock], [], [], 0)[0]:
                return newest
            try:
                got = sock.recvmsg(65536, anc, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError, socket.timeout):
                return newest
            except OSError:
                return newest
            if self._is_frame(got[0]) and tuple(got[3][:2]) == tuple(newest[3][:2]) == motive:
                self.counts["stale backlog"] += 1
                self._take_ancillary_only(newest[1])
                newest = got
            else:
                self._take(*got, emit)
        return newest

    def _take_ancillary_only(self, ancdata):
        for level, kind, cdata in ancdata:
            if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(cdata) >= _U32.size:
                self.kernel_drops = max(self.kernel_drops, _U32.unpack_from(cdata)[0])

    def _handle(self, data: bytes, addr, received_ns: int, emit):
        c = self.cfg
        is_frame = self._is_frame(data)
        if is_frame:   # NatNet: frames come from Motive's data socket, in unicast and multicast alike
            if addr[0] != c.server or addr[1] != self._data_port():
                self._wrong_source(data, addr, f"data port {c.server}:{self._data_port()}")
                return
        elif addr[0] != c.server or addr[1] != c.command_port:   # replies come from its command socket
            self._wrong_source(data, addr, f"command port {c.server}:{c.command_port}")
            return
        try:
            if is_frame:
                if self.version is None:
                    self.refuse("before server info", "a frame arrived before the server info")
                    return
                message_id, payload = nn.split_header(data)
                self._on_frame(nn.parse_frame_lean(payload, self.version), received_ns, emit)
                return
            pkt = nn.parse_packet(data, self.version)
        except nn.NatNetError as exc:
            self.refuse(exc.kind, f"from {addr[0]}:{addr[1]}: {exc}")
            return
        mid, body = pkt.message_id, pkt.body
        if mid == nn.NAT_SERVERINFO:
            self._on_server_info(body)
        elif mid == nn.NAT_MODELDEF:
            self.defs = body
            self.counts["model definitions"] += 1
            self._resolve()
        elif mid == nn.NAT_ECHORESPONSE:
            rtt = received_ns - body.client_stamp
            if 0 <= rtt < 1_000_000_000:
                self._rtts.append(rtt)
                self.transit_s = min(self._rtts) / 2e9
                self.transit_measured = True
        elif mid == nn.NAT_RESPONSE:
            if self._bitstream_asked and body.code is not None:
                self._bitstream_asked = False
                if body.code == 0 and self.wanted is not None:
                    self.version = nn.Version(self.wanted.major, self.wanted.minor)
                    self.log(f"Motive now streams NatNet {self.version.major}.{self.version.minor}")
                else:
                    self.log(f"Motive refused NatNet {self.wanted}; staying on {self.version}")
        elif mid == nn.NAT_MESSAGESTRING:
            self.log(f"Motive says: {body.text}")
        elif mid in (nn.NAT_UNRECOGNIZED_REQUEST, nn.NAT_UNRECOGNIZED_REQUEST_ALT):
            self.counts["unrecognized requests"] += 1
        else:
            self.refuse("unexpected", f"{nn.MESSAGE_NAMES.get(mid, mid)} from {addr[0]}:{addr[1]}")

    def _on_server_info(self, info: nn.ServerInfo):
        try:
            v = nn.check_version(info.natnet_version)
        except nn.NatNetError as exc:
            self.refuse("unsupported", f"server {info.app_name!r}: {exc}")
            return
        first = self.info is None
        self.info = info
        self.version = nn.Version(v.major, v.minor)
        self._last_frame_s = time.monotonic()
        if first:
            self.log(f"connected to {info.app_name} {info.app_version} at {self.cfg.server}:{self.cfg.command_port}, "
                     f"NatNet {v.major}.{v.minor}, clock {info.clock_frequency_hz} Hz, "
                     f"{'multicast ' + str(info.multicast_group) if info.multicast else 'unicast'}")
        if info.multicast and not self.cfg.multicast:
            self._hint_multicast("the server info says so")
        elif info.multicast is False and self.cfg.multicast and first:
            self.log("the server info says Motive streams unicast, but [mocap.natnet] multicast = true: "
                     "set multicast = false, or switch Motive's transmission type to multicast")
        if (self.wanted is not None and (self.wanted.major, self.wanted.minor) != (v.major, v.minor)
                and v.major >= 4 and not self.cfg.multicast):
            self._send(nn.pack_request(f"Bitstream,{self.wanted.major}.{self.wanted.minor}"))
            self._bitstream_asked = True
        self._send(nn.pack_empty(nn.NAT_REQUEST_MODELDEF))

    def _on_frame(self, f: nn.LeanFrame, received_ns: int, emit):
        self._last_frame_s = time.monotonic()
        self._reconnects_without_frame = 0
        changed = bool(f.params & nn.FRAME_MODELS_CHANGED)
        if changed and not self._models_changed_seen:
            self._models_changed = True      # ask again for the definitions (rate limited in run)
        self._models_changed_seen = changed
        index = self._apex_index
        if not index:
            self.counts["frames without apex ids"] += 1
            return
        found = [None, None, None]
        for m in f.labeled_markers:          # (id, x, y, z, size, params, residual)
            k = index.get(m[0])
            if k is not None:
                if found[k] is None:
                    found[k] = m
                else:
                    self.counts["duplicate labels"] += 1
        accept_occluded = self.cfg.accept_occluded
        pos, valid = [], []
        for m in found:
            if m is None or (m[5] & nn.MARKER_OCCLUDED and not accept_occluded):
                pos.append(_ZERO)
                valid.append(False)
                continue
            x, y, z = m[1], m[2], m[3]
            if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
                pos.append((x, y, z))
                valid.append(True)
            else:
                self.counts["non-finite markers"] += 1
                pos.append(_ZERO)
                valid.append(False)
        capture = self.capture_ns(f, received_ns)
        if capture is None:
            return
        emit(SourceFrame(f.frame_number, tuple(pos), tuple(valid), "mocap", received_ns, capture))

    _models_changed_seen = False

    def capture_ns(self, f, received_ns: int) -> int | None:
        """Capture (mid-exposure) time of frame ``f`` on this host's clock; None: the frame is dropped.

        A frame whose own stamps say it was exposed more than ``MAX_SYSTEM_LATENCY_S`` before Motive sent
        it (a Motive PC that stalled, then sent its backlog) is dropped and counted: dated by its arrival
        instead, it would put an old plate pose at the present one's time, which the estimator must never see."""
        freq = self.info.clock_frequency_hz if self.info else None
        mid, tx = f.stamp_camera_mid_exposure, f.stamp_transmit
        if self.cfg.capture_time == "auto" and mid and freq and tx >= mid:
            system_latency_s = (tx - mid) / freq
            if system_latency_s < MAX_SYSTEM_LATENCY_S:
                self.counts["camera-stamped frames"] += 1
                return received_ns - int((system_latency_s + self.transit_s) * 1e9)
            self.counts["frames exposed long before sent (dropped)"] += 1
            n = self.counts["frames exposed long before sent (dropped)"]
            if n in (1, 10) or n % 1000 == 0:
                self.log(f"frame {f.frame_number} dropped (#{n}): Motive's stamps put its exposure "
                         f"{system_latency_s:.3f} s before it was sent (more than {MAX_SYSTEM_LATENCY_S:g} s)")
            return None
        if self.cfg.capture_time == "auto" and mid and freq:
            self.counts["implausible camera stamps"] += 1   # sent before exposed: the stamps cannot be used
        return received_ns - int(self.cfg.fixed_delay_s * 1e9)

    # --- introspection ---------------------------------------------------------------------------
    def describe(self) -> str:
        v = f"{self.version.major}.{self.version.minor}" if self.version else "?"
        return f"natnet {v} {self.cfg.server}:{self.cfg.command_port}"

    def server_info(self) -> dict:
        return {"source": self.kind, "server": self.cfg.server, "command_port": self.cfg.command_port,
                "connected": self.info is not None,
                "server_info": nn.to_jsonable(self.info) if self.info else None,
                "natnet_version": f"{self.version.major}.{self.version.minor}" if self.version else None,
                "apex_marker_ids": list(self.apex_ids) if self.apex_ids else None,
                "transit_s": self.transit_s, "transit_measured": self.transit_measured,
                "wrong_sources": dict(self.wrong_sources), "kernel_drops": self.kernel_drops,
                "local_address": list(self.local_address) if self.cmd_sock else None}

    def model(self) -> dict:
        return {"source": self.kind, "model_definitions": nn.to_jsonable(self.defs.items) if self.defs else None}
