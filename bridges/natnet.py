"""NatNet, OptiTrack Motive's streaming protocol: message ids, parsers and packers.

Covers what a Motive 2.x/3.x server speaks: NatNet 3.0/3.1 (Motive 2.x) and
4.0-4.2 (Motive 3.x). Every datagram starts with a 4-byte header,
``uint16 message id, uint16 payload bytes``, then the payload, little endian.

Parsing (client side):

* :func:`parse_server_info` (``NAT_SERVERINFO``, the reply to ``NAT_CONNECT``);
* :func:`parse_model_definitions` (``NAT_MODELDEF``: marker sets, rigid bodies,
  skeletons, force plates, devices, cameras, assets);
* :func:`parse_frame` (``NAT_FRAMEOFDATA``): marker sets, legacy unlabeled
  markers, rigid bodies (mean error, tracking valid), skeletons, assets (4.1+),
  labeled markers (id, position, size, params, residual), force plates,
  devices, timecode, timestamp, camera mid-exposure / data received /
  transmit stamps (ticks of the server's high-resolution clock), precision
  timestamp (4.1+), frame params, and the trailing end-of-data tag;
* :func:`parse_packet` dispatches on the message id.

A packet that is truncated, oversized, inconsistent (a count that cannot fit,
a 4.1 section size that disagrees with its contents, a header size that
disagrees with the datagram) or garbage raises :class:`NatNetError`, which
names what was being read and the byte offset; nothing else escapes.

Packing (server side, used by the simulated Motive, and by the client for its
requests): :func:`pack_server_info`, :func:`pack_model_definitions`,
:func:`pack_frame`, :func:`pack_connect`, :func:`pack_request`, ... The packers
are exact inverses of the parsers: a real Motive 4.2 frame re-packs to the same
bytes.

Units are Motive's: metres (Motive streams in metres by default), quaternions
(qx, qy, qz, qw), the frame of Motive's calibration (Y up by default).
"""
from __future__ import annotations

import math
import socket
import struct
from typing import NamedTuple

# --- message ids (NatNetTypes.h) -------------------------------------------
NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_DISCONNECTBYTIMEOUT = 11
NAT_ECHOREQUEST = 12
NAT_ECHORESPONSE = 13
NAT_DISCOVERY = 14
NAT_UNRECOGNIZED_REQUEST = 100
NAT_UNRECOGNIZED_REQUEST_ALT = 0x100  # what some servers actually send

MESSAGE_NAMES = {
    NAT_CONNECT: "NAT_CONNECT", NAT_SERVERINFO: "NAT_SERVERINFO", NAT_REQUEST: "NAT_REQUEST",
    NAT_RESPONSE: "NAT_RESPONSE", NAT_REQUEST_MODELDEF: "NAT_REQUEST_MODELDEF", NAT_MODELDEF: "NAT_MODELDEF",
    NAT_REQUEST_FRAMEOFDATA: "NAT_REQUEST_FRAMEOFDATA", NAT_FRAMEOFDATA: "NAT_FRAMEOFDATA",
    NAT_MESSAGESTRING: "NAT_MESSAGESTRING", NAT_DISCONNECT: "NAT_DISCONNECT", NAT_KEEPALIVE: "NAT_KEEPALIVE",
    NAT_DISCONNECTBYTIMEOUT: "NAT_DISCONNECTBYTIMEOUT", NAT_ECHOREQUEST: "NAT_ECHOREQUEST",
    NAT_ECHORESPONSE: "NAT_ECHORESPONSE", NAT_DISCOVERY: "NAT_DISCOVERY",
    NAT_UNRECOGNIZED_REQUEST: "NAT_UNRECOGNIZED_REQUEST", NAT_UNRECOGNIZED_REQUEST_ALT: "NAT_UNRECOGNIZED_REQUEST",
}

# Description data types in NAT_MODELDEF.
DESC_MARKERSET, DESC_RIGIDBODY, DESC_SKELETON, DESC_FORCEPLATE, DESC_DEVICE, DESC_CAMERA, DESC_ASSET = range(7)

# Labeled marker params bits (NatNet SDK sMarker.params).
MARKER_OCCLUDED = 0x01        # not seen this frame; the position is a model fill
MARKER_PC_SOLVED = 0x02       # position from the point cloud
MARKER_MODEL_SOLVED = 0x04    # position from the model (rigid body / skeleton solve)
MARKER_HAS_MODEL = 0x08       # marker belongs to an asset
MARKER_UNLABELED = 0x10       # unlabeled marker
MARKER_ACTIVE = 0x20          # active (LED) marker
RB_TRACKING_VALID = 0x01      # rigid body params: tracked this frame
FRAME_RECORDING = 0x01        # frame params: Motive is recording
FRAME_MODELS_CHANGED = 0x02   # frame params: the tracked model list changed: ask for definitions again

HEADER = struct.Struct("<HH")
MAX_DATAGRAM = 65507          # the largest IPv4 UDP payload
MAX_PAYLOAD = 65535           # the header's uint16 size field
MAX_NAME = 256                # MAX_NAMELENGTH in the SDK, terminator included
MAX_ITEMS = 100_000           # no Motive stream holds more of anything than this
EOD_TAG = b"\x00\x00\x00\x00"  # end-of-data tag after the frame params

SUPPORTED_VERSIONS = ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2))

_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_I16 = struct.Struct("<h")
_U16 = struct.Struct("<H")
_U64 = struct.Struct("<Q")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_VEC3 = struct.Struct("<3f")
_QUAT = struct.Struct("<4f")
_RIGID_BODY = struct.Struct("<i3f4ffh")         # 3.0+: id, pos, rot, mean error, params (38 bytes)
_LABELED_MARKER = struct.Struct("<i3ffhf")      # 3.0+: id, pos, size, params, residual (26 bytes)
_ASSET_RB = struct.Struct("<i3f4ffh")           # id, pos, rot, mean error, params
_ASSET_MARKER = struct.Struct("<i3ffhf")        # id, pos, size, params, residual
_SUFFIX_TIME = struct.Struct("<IId")            # timecode, timecode sub, timestamp (s)
_STAMPS = struct.Struct("<QQQ")                 # mid-exposure, data received, transmit (ticks)
_PREC = struct.Struct("<II")                    # precision timestamp s, fractional s
_SERVER_TAIL = struct.Struct("<QH?4s")          # clock frequency, data port, multicast, group

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class NatNetError(ValueError):
    """A NatNet packet that cannot be decoded: says what was being read and at which byte."""

    def __init__(self, message: str, what: str = "", offset: int | None = None, kind: str = "malformed"):
        where = f" ({what} at byte {offset})" if offset is not None else (f" ({what})" if what else "")
        super().__init__(message + where)
        self.what = what
        self.offset = offset
        self.kind = kind  # "truncated", "oversized", "garbage", "malformed", "unsupported"


class Version(NamedTuple):
    """A NatNet version; compares like a tuple: ``Version(4, 1) >= (4, 0)``."""

    major: int
    minor: int = 0
    build: int = 0
    revision: int = 0

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.build}.{self.revision}"

    @classmethod
    def parse(cls, text: str) -> "Version":
        """``"4.1"`` or ``"4.1.0.0"`` -> Version; ValueError on anything else."""
        parts = [int(p) for p in str(text).strip().split(".")]
        if not 1 <= len(parts) <= 4 or any(not 0 <= p <= 255 for p in parts):
            raise ValueError(f"not a NatNet version: {text!r}")
        return cls(*parts)


def check_version(version) -> Version:
    """The version as a Version, refusing those this module does not speak."""
    v = Version(*version)
    if (v.major, v.minor) not in SUPPORTED_VERSIONS:
        raise NatNetError(f"NatNet {v.major}.{v.minor} is not supported "
                          f"(supported: {', '.join(f'{a}.{b}' for a, b in SUPPORTED_VERSIONS)})",
                          kind="unsupported")
    return v


# --- records ------------------------------------------------------------------
class ServerInfo(NamedTuple):
    """``NAT_SERVERINFO``: who the server is and how it streams."""

    app_name: str
    app_version: Version
    natnet_version: Version
    clock_frequency_hz: int | None = None   # high-resolution clock ticks per second (NatNet 3+)
    data_port: int | None = None
    multicast: bool | None = None
    multicast_group: str | None = None


class MarkerSet(NamedTuple):
    name: str
    markers: tuple[Vec3, ...]


class RigidBody(NamedTuple):
    id: int
    pos: Vec3
    rot: Quat             # qx, qy, qz, qw
    mean_error: float     # mean marker error (m)
    params: int

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & RB_TRACKING_VALID)


class Skeleton(NamedTuple):
    id: int
    rigid_bodies: tuple[RigidBody, ...]


class AssetMarker(NamedTuple):
    id: int
    pos: Vec3
    size: float
    params: int
    residual: float


class Asset(NamedTuple):
    id: int
    rigid_bodies: tuple[RigidBody, ...]
    markers: tuple[AssetMarker, ...]


class LabeledMarker(NamedTuple):
    """A labeled marker. ``id`` packs the model (asset) id and the member id: ``model << 16 | member``."""

    id: int
    pos: Vec3
    size: float      # diameter (m)
    params: int
    residual: float  # (m); OptiTrack's Python client shows it multiplied by 1000

    @property
    def model_id(self) -> int:
        return (self.id >> 16) & 0xFFFF

    @property
    def member_id(self) -> int:
        return self.id & 0xFFFF

    @property
    def occluded(self) -> bool:
        return bool(self.params & MARKER_OCCLUDED)

    @property
    def unlabeled(self) -> bool:
        return bool(self.params & MARKER_UNLABELED)

    @property
    def model_solved(self) -> bool:
        return bool(self.params & MARKER_MODEL_SOLVED)


class AnalogData(NamedTuple):
    """A force plate or device: per channel, the analog samples of this mocap frame."""

    id: int
    channels: tuple[tuple[float, ...], ...]


class FrameOfData(NamedTuple):
    """``NAT_FRAMEOFDATA``: one mocap frame, every field NatNet 3.0-4.2 carries."""

    frame_number: int
    marker_sets: tuple[MarkerSet, ...] = ()
    unlabeled_markers: tuple[Vec3, ...] = ()   # the legacy "other markers" list
    rigid_bodies: tuple[RigidBody, ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    assets: tuple[Asset, ...] = ()             # NatNet 4.1+
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogData, ...] = ()
    devices: tuple[AnalogData, ...] = ()
    timecode: int = 0
    timecode_sub: int = 0
    timestamp: float = 0.0                     # seconds since Motive started
    stamp_camera_mid_exposure: int = 0         # server clock ticks
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    prec_timestamp_secs: int = 0               # NatNet 4.1+ (PTP time, 0 if none)
    prec_timestamp_frac_secs: int = 0
    params: int = 0
    bytes_consumed: int = 0                    # payload bytes up to the frame params (parse only)
    eod: bool = True                           # the 4-byte end-of-data tag followed

    @property
    def is_recording(self) -> bool:
        return bool(self.params & FRAME_RECORDING)

    @property
    def tracked_models_changed(self) -> bool:
        return bool(self.params & FRAME_MODELS_CHANGED)


class MarkerSetDescription(NamedTuple):
    name: str
    marker_names: tuple[str, ...]


class RigidBodyMarkerDescription(NamedTuple):
    name: str          # NatNet 4.0+ (empty before)
    active_label: int
    offset: Vec3       # marker position relative to the rigid body pivot, body frame (m)


class RigidBodyDescription(NamedTuple):
    name: str
    id: int
    parent_id: int
    offset: Vec3
    markers: tuple[RigidBodyMarkerDescription, ...] = ()
    rot: Quat | None = None   # NatNet 4.2+


class SkeletonDescription(NamedTuple):
    name: str
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...]


class ForcePlateDescription(NamedTuple):
    id: int
    serial_number: str
    width: float
    length: float
    origin: Vec3
    cal_matrix: tuple[float, ...]   # 12x12 row-major
    corners: tuple[float, ...]      # 4x3 row-major
    plate_type: int
    channel_data_type: int
    channel_names: tuple[str, ...]


class DeviceDescription(NamedTuple):
    id: int
    name: str
    serial_number: str
    device_type: int
    channel_data_type: int
    channel_names: tuple[str, ...]


class CameraDescription(NamedTuple):
    name: str
    pos: Vec3
    rot: Quat


class MarkerDescription(NamedTuple):
    name: str
    id: int
    pos: Vec3
    size: float
    params: int


class AssetDescription(NamedTuple):
    name: str
    asset_type: int
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...]
    markers: tuple[MarkerDescription, ...]


Description = (MarkerSetDescription | RigidBodyDescription | SkeletonDescription | ForcePlateDescription
               | DeviceDescription | CameraDescription | AssetDescription)


class ModelDefinitions(NamedTuple):
    """``NAT_MODELDEF``: the descriptions, in the order the server sent them."""

    items: tuple = ()

    def of(self, cls) -> tuple:
        return tuple(d for d in self.items if isinstance(d, cls))

    @property
    def marker_sets(self) -> tuple[MarkerSetDescription, ...]:
        return self.of(MarkerSetDescription)

    @property
    def rigid_bodies(self) -> tuple[RigidBodyDescription, ...]:
        return self.of(RigidBodyDescription)

    def rigid_body(self, name: str) -> RigidBodyDescription | None:
        return next((r for r in self.rigid_bodies if r.name == name), None)


class Connect(NamedTuple):
    """``NAT_CONNECT`` from a client; ``version`` is the NatNet version it asks for, if it says."""

    version: Version | None


class Request(NamedTuple):
    """A client's request without a body of interest (keep-alive, model def, disconnect) or a command string."""

    message_id: int
    text: str = ""


class Response(NamedTuple):
    """``NAT_RESPONSE``: an int32 result code or a string."""

    code: int | None = None
    text: str | None = None


class MessageString(NamedTuple):
    text: str


class EchoRequest(NamedTuple):
    client_stamp: int


class EchoResponse(NamedTuple):
    client_stamp: int         # the request's stamp, echoed
    server_received: int      # server clock ticks when the request arrived


class Unrecognized(NamedTuple):
    message_id: int


class Packet(NamedTuple):
    message_id: int
    body: object


# --- reading ---------------------------------------------------------------------
class _Reader:
    """Bounds-checked little-endian reads over one payload; every failure is a NatNetError."""

    __slots__ = ("data", "pos", "end", "base")

    def __init__(self, data, base: int = 0):
        self.data = data if isinstance(data, bytes) else bytes(data)
        self.pos = 0
        self.end = len(data)
        self.base = base  # offset of the payload in the datagram, for error messages

    def fail(self, message: str, what: str, kind: str = "malformed") -> NatNetError:
        return NatNetError(message, what, self.base + self.pos, kind)

    def need(self, n: int, what: str):
        if self.pos + n > self.end:
            raise self.fail(f"truncated: {what} needs {n} bytes, {self.end - self.pos} left", what, "truncated")

    def unpack(self, st: struct.Struct, what: str):
        p = self.pos
        if p + st.size > self.end:
            raise self.fail(f"truncated: {what} needs {st.size} bytes, {self.end - p} left", what, "truncated")
        self.pos = p + st.size
        return st.unpack_from(self.data, p)

    def i32(self, what: str) -> int:
        return self.unpack(_I32, what)[0]

    def count(self, what: str, item_min_bytes: int) -> int:
        """An int32 count, refused if negative or if that many items cannot fit in what is left."""
        n = self.i32(what)
        if n < 0:
            self.pos -= 4
            raise self.fail(f"{what} = {n} is negative", what, "garbage")
        if n > MAX_ITEMS:
            self.pos -= 4
            raise self.fail(f"{what} = {n} is more than {MAX_ITEMS}", what, "oversized")
        if n * item_min_bytes > self.end - self.pos:
            self.pos -= 4
            raise self.fail(f"truncated: {what} = {n} needs at least {n * item_min_bytes} bytes, "
                            f"only {self.end - self.pos - 4} left", what, "truncated")
        return n

    def cstr(self, what: str) -> str:
        """A NUL-terminated UTF-8 string of at most MAX_NAME bytes (terminator included)."""
        p = self.pos
        stop = self.data.find(b"\x00", p, min(self.end, p + MAX_NAME))
        if stop < 0:
            if self.end - p < MAX_NAME:
                raise self.fail(f"truncated: {what} has no terminating NUL", what, "truncated")
            raise self.fail(f"{what} is longer than {MAX_NAME - 1} bytes", what, "oversized")
        try:
            text = self.data[p:stop].decode("utf-8")
        except UnicodeDecodeError:
            raise self.fail(f"{what} is not UTF-8: {bytes(self.data[p:stop])[:40]!r}", what, "garbage") from None
        self.pos = stop + 1
        return text

    def fixed_str(self, n: int, what: str) -> str:
        self.need(n, what)
        raw = bytes(self.data[self.pos:self.pos + n]).split(b"\x00", 1)[0]
        self.pos += n
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            self.pos -= n
            raise self.fail(f"{what} is not UTF-8: {raw[:40]!r}", what, "garbage") from None

    def array(self, st: struct.Struct, n: int, what: str) -> list:
        size = st.size * n
        p = self.pos
        if p + size > self.end:
            raise self.fail(f"truncated: {n} x {what} need {size} bytes, {self.end - p} left", what, "truncated")
        self.pos = p + size
        if n == 0:
            return []
        return list(st.iter_unpack(self.data[p:p + size]))

    def section_size(self, v: Version, what: str) -> int | None:
        """The byte-count field that NatNet 4.1+ puts after each section's count."""
        if v >= (4, 1):
            size = self.i32(f"{what} byte count")
            if size < 0 or size > self.end - self.pos:
                self.pos -= 4
                if size < 0:
                    raise self.fail(f"{what} byte count {size} is negative", what, "garbage")
                raise self.fail(f"truncated: {what} byte count {size} does not fit in the "
                                f"{self.end - self.pos - 4} bytes left", what, "truncated")
            return size
        return None

    def check_section(self, size: int | None, start: int, what: str):
        if size is not None and self.pos - start != size:
            got = self.pos - start
            self.pos = start
            raise self.fail(f"{what}: the section's byte count says {size}, its contents took {got}", what)


def split_header(data, allow_request_nul: bool = False) -> tuple[int, bytes]:
    """The message id and the payload of a datagram, refusing a size that disagrees with it."""
    n = len(data)
    if n > MAX_DATAGRAM:
        raise NatNetError(f"datagram of {n} bytes is larger than any UDP payload ({MAX_DATAGRAM})",
                          "datagram", 0, "oversized")
    if n < 4:
        raise NatNetError(f"truncated: datagram of {n} bytes has no 4-byte header", "header", 0, "truncated")
    message_id, size = HEADER.unpack_from(data, 0)
    payload = bytes(data[4:])
    if size != n - 4:
        # OptiTrack's own clients send empty requests as a 0-byte size followed by one NUL.
        if allow_request_nul and n - 4 == size + 1 and data[n - 1] == 0:
            payload = payload[:size]
        elif size > n - 4:
            raise NatNetError(f"truncated: header says {size} payload bytes, datagram has {n - 4}",
                              "header", 2, "truncated")
        else:
            raise NatNetError(f"header says {size} payload bytes but the datagram carries {n - 4}",
                              "header", 2, "oversized")
    return message_id, payload


def _read_rigid_body(r: _Reader, what: str) -> RigidBody:
    i, x, y, z, qx, qy, qz, qw, err, params = r.unpack(_RIGID_BODY, what)
    return RigidBody(i, (x, y, z), (qx, qy, qz, qw), err, params)


def _read_analog(r: _Reader, n: int, what: str) -> tuple[AnalogData, ...]:
    out = []
    for k in range(n):
        dev_id = r.i32(f"{what}[{k}] id")
        nch = r.count(f"{what}[{k}] channel count", 4)
        channels = []
        for c in range(nch):
            nf = r.count(f"{what}[{k}] channel {c} frame count", 4)
            channels.append(tuple(v[0] for v in r.array(_F32, nf, f"{what}[{k}] channel {c} samples")))
        out.append(AnalogData(dev_id, tuple(channels)))
    return tuple(out)


def parse_frame(payload, version, base: int = 4) -> FrameOfData:
    """Decode a ``NAT_FRAMEOFDATA`` payload (without the 4-byte header).

    Parameters
    ----------
    payload : bytes-like
        The datagram after the header.
    version : Version or tuple
        The NatNet version the server streams (from its server info).
    base : int
        Offset of the payload in the datagram, for error messages.
    """
    v = check_version(version)
    r = _Reader(payload, base)
    frame_number = r.i32("frame number")

    n = r.count("marker set count", 5)
    size = r.section_size(v, "marker sets")
    start = r.pos
    marker_sets = []
    for k in range(n):
        name = r.cstr(f"marker set {k} name")
        m = r.count(f"marker set {name!r} marker count", 12)
        marker_sets.append(MarkerSet(name, tuple(r.array(_VEC3, m, f"marker set {name!r} markers"))))
    r.check_section(size, start, "marker sets")

    n = r.count("unlabeled marker count", 12)
    size = r.section_size(v, "unlabeled markers")
    start = r.pos
    unlabeled = tuple(r.array(_VEC3, n, "unlabeled markers"))
    r.check_section(size, start, "unlabeled markers")

    n = r.count("rigid body count", _RIGID_BODY.size)
    size = r.section_size(v, "rigid bodies")
    start = r.pos
    rigid_bodies = tuple(RigidBody(i, (x, y, z), (qx, qy, qz, qw), e, p)
                         for i, x, y, z, qx, qy, qz, qw, e, p in r.array(_RIGID_BODY, n, "rigid bodies"))
    r.check_section(size, start, "rigid bodies")

    n = r.count("skeleton count", 8)
    size = r.section_size(v, "skeletons")
    start = r.pos
    skeletons = []
    for k in range(n):
        sid = r.i32(f"skeleton {k} id")
        nb = r.count(f"skeleton {sid} bone count", _RIGID_BODY.size)
        skeletons.append(Skeleton(sid, tuple(_read_rigid_body(r, f"skeleton {sid} bone {b}") for b in range(nb))))
    r.check_section(size, start, "skeletons")

    assets = []
    if v >= (4, 1):
        n = r.count("asset count", 12)
        size = r.section_size(v, "assets")
        start = r.pos
        for k in range(n):
            aid = r.i32(f"asset {k} id")
            nb = r.count(f"asset {aid} rigid body count", _ASSET_RB.size)
            rbs = tuple(RigidBody(i, (x, y, z), (qx, qy, qz, qw), e, p)
                        for i, x, y, z, qx, qy, qz, qw, e, p in r.array(_ASSET_RB, nb, f"asset {aid} rigid bodies"))
            nm = r.count(f"asset {aid} marker count", _ASSET_MARKER.size)
            ms = tuple(AssetMarker(i, (x, y, z), s, p, res)
                       for i, x, y, z, s, p, res in r.array(_ASSET_MARKER, nm, f"asset {aid} markers"))
            assets.append(Asset(aid, rbs, ms))
        r.check_section(size, start, "assets")

    n = r.count("labeled marker count", _LABELED_MARKER.size)
    size = r.section_size(v, "labeled markers")
    start = r.pos
    labeled = tuple(LabeledMarker(i, (x, y, z), s, p, res)
                    for i, x, y, z, s, p, res in r.array(_LABELED_MARKER, n, "labeled markers"))
    r.check_section(size, start, "labeled markers")

    n = r.count("force plate count", 8)
    size = r.section_size(v, "force plates")
    start = r.pos
    force_plates = _read_analog(r, n, "force plate")
    r.check_section(size, start, "force plates")

    n = r.count("device count", 8)
    size = r.section_size(v, "devices")
    start = r.pos
    devices = _read_analog(r, n, "device")
    r.check_section(size, start, "devices")

    suffix_at = r.pos
    timecode, timecode_sub, timestamp = r.unpack(_SUFFIX_TIME, "timecode and timestamp")
    mid, received, transmit = r.unpack(_STAMPS, "camera mid-exposure / data received / transmit stamps")
    prec_s = prec_frac = 0
    if v >= (4, 1):
        prec_s, prec_frac = r.unpack(_PREC, "precision timestamp")
    params = r.unpack(_I16, "frame params")[0]
    consumed = r.pos
    left = r.end - r.pos
    if left == 4:
        eod = True
    elif left == 0:
        eod = False
    elif left < 4:
        raise r.fail(f"truncated: end-of-data tag has {left} of its 4 bytes", "end-of-data tag", "truncated")
    else:
        raise r.fail(f"{left} unexpected bytes after the frame params (expected 0 or a 4-byte end-of-data tag)",
                     "end of frame", "oversized")
    if not math.isfinite(timestamp):
        r.pos = suffix_at + 8
        raise r.fail(f"frame timestamp {timestamp!r} is not finite", "timestamp", "garbage")
    return FrameOfData(frame_number, tuple(marker_sets), unlabeled, rigid_bodies, tuple(skeletons),
                       tuple(assets), labeled, force_plates, devices, timecode, timecode_sub, timestamp,
                       mid, received, transmit, prec_s, prec_frac, params, consumed, eod)


class LeanFrame(NamedTuple):
    """What a marker client needs of a frame: labeled markers as raw tuples
    ``(id, x, y, z, size, params, residual)``, the stamps and the params."""

    frame_number: int
    labeled_markers: tuple
    stamp_camera_mid_exposure: int
    stamp_transmit: int
    params: int


_SECTION = struct.Struct("<ii")
_LEAN_SUFFIX = struct.Struct("<IIdQQQIIh")   # timecode, sub, timestamp, 3 stamps, precision time, params


def parse_frame_lean(payload, version) -> LeanFrame:
    """The per-frame fast path: for NatNet 4.1+ the byte counts let every section but the labeled
    markers be checked and skipped; before 4.1 this is :func:`parse_frame`. Refuses exactly what
    ``parse_frame`` refuses for inconsistent sizes; inside skipped sections it checks only that they fit."""
    v = Version(*version)
    if v < (4, 1):
        f = parse_frame(payload, v)
        return LeanFrame(f.frame_number, tuple((m.id, *m.pos, m.size, m.params, m.residual)
                                               for m in f.labeled_markers),
                         f.stamp_camera_mid_exposure, f.stamp_transmit, f.params)
    check_version(v)
    data = payload if isinstance(payload, bytes) else bytes(payload)
    end = len(data)
    if end < 4:
        raise NatNetError(f"truncated: frame number needs 4 bytes, {end} left", "frame number", 4, "truncated")
    (frame_number,) = _I32.unpack_from(data, 0)
    pos = 4
    labeled = ()
    for what in ("marker sets", "unlabeled markers", "rigid bodies", "skeletons", "assets", "labeled markers",
                 "force plates", "devices"):
        if pos + 8 > end:
            raise NatNetError(f"truncated: {what} count and byte count need 8 bytes, {end - pos} left", what,
                              4 + pos, "truncated")
        n, size = _SECTION.unpack_from(data, pos)
        if n < 0 or size < 0 or n > MAX_ITEMS:
            raise NatNetError(f"{what}: count {n} / byte count {size} out of range", what, 4 + pos,
                              "garbage" if n < 0 or size < 0 else "oversized")
        pos += 8
        if pos + size > end:
            raise NatNetError(f"truncated: {what} byte count {size} does not fit in the {end - pos} bytes left",
                              what, 4 + pos - 8, "truncated")
        if what == "labeled markers":
            if size != n * _LABELED_MARKER.size:
                raise NatNetError(f"labeled markers: the section's byte count says {size}, {n} markers take "
                                  f"{n * _LABELED_MARKER.size}", what, 4 + pos - 8)
            labeled = tuple(_LABELED_MARKER.iter_unpack(data[pos:pos + size])) if n else ()
        pos += size
    left = end - pos - _LEAN_SUFFIX.size
    if left < 0:
        raise NatNetError(f"truncated: the frame suffix needs {_LEAN_SUFFIX.size} bytes, {end - pos} left",
                          "frame suffix", 4 + pos, "truncated")
    if left not in (0, 4):
        kind = "truncated" if left < 4 else "oversized"
        raise NatNetError(f"{'truncated: ' if left < 4 else ''}{left} bytes after the frame params "
                          f"(expected 0 or a 4-byte end-of-data tag)", "end of frame", 4 + end - left, kind)
    _tc, _sub, timestamp, mid, _rx, transmit, _ps, _pf, params = _LEAN_SUFFIX.unpack_from(data, pos)
    if not math.isfinite(timestamp):
        raise NatNetError(f"frame timestamp {timestamp!r} is not finite", "timestamp", 4 + pos + 8, "garbage")
    return LeanFrame(frame_number, labeled, mid, transmit, params)


def parse_server_info(payload, base: int = 4) -> ServerInfo:
    """Decode a ``NAT_SERVERINFO`` payload. The connection fields exist from NatNet 3.0 on."""
    r = _Reader(payload, base)
    name = r.fixed_str(MAX_NAME, "server application name")
    app_version = Version(*r.unpack(struct.Struct("4B"), "server application version"))
    natnet_version = Version(*r.unpack(struct.Struct("4B"), "server NatNet version"))
    if natnet_version.major >= 3 or natnet_version.major == 0:
        freq, port, multicast, group = r.unpack(_SERVER_TAIL, "clock frequency / data port / multicast")
        if r.pos != r.end:
            raise r.fail(f"{r.end - r.pos} unexpected bytes after the server info", "server info end", "oversized")
        return ServerInfo(name, app_version, natnet_version, freq, port, multicast, socket.inet_ntoa(group))
    if r.pos != r.end:
        raise r.fail(f"{r.end - r.pos} unexpected bytes after the server info", "server info end", "oversized")
    return ServerInfo(name, app_version, natnet_version)


def _read_rb_description(r: _Reader, v: Version, what: str) -> RigidBodyDescription:
    name = r.cstr(f"{what} name")
    rid = r.i32(f"{what} {name!r} id")
    parent = r.i32(f"{what} {name!r} parent id")
    offset = r.unpack(_VEC3, f"{what} {name!r} offset")
    rot = r.unpack(_QUAT, f"{what} {name!r} orientation") if v >= (4, 2) else None
    n = r.count(f"{what} {name!r} marker count", 16)
    offsets = r.array(_VEC3, n, f"{what} {name!r} marker offsets")
    labels = [x[0] for x in r.array(_I32, n, f"{what} {name!r} marker active labels")]
    names = [r.cstr(f"{what} {name!r} marker {k} name") for k in range(n)] if v >= (4, 0) else [""] * n
    markers = tuple(RigidBodyMarkerDescription(nm, lb, tuple(of)) for nm, lb, of in zip(names, labels, offsets))
    return RigidBodyDescription(name, rid, parent, tuple(offset), markers, tuple(rot) if rot else None)


def _read_description(r: _Reader, v: Version, kind: int, k: int):
    what = f"description {k}"
    if kind == DESC_MARKERSET:
        name = r.cstr(f"{what} marker set name")
        n = r.count(f"{what} marker set {name!r} marker count", 1)
        return MarkerSetDescription(name, tuple(r.cstr(f"{what} marker set {name!r} marker {j} name")
                                                for j in range(n)))
    if kind == DESC_RIGIDBODY:
        return _read_rb_description(r, v, f"{what} rigid body")
    if kind == DESC_SKELETON:
        name = r.cstr(f"{what} skeleton name")
        sid = r.i32(f"{what} skeleton {name!r} id")
        n = r.count(f"{what} skeleton {name!r} bone count", 25)
        return SkeletonDescription(name, sid, tuple(_read_rb_description(r, v, f"{what} skeleton {name!r} bone {b}")
                                                    for b in range(n)))
    if kind == DESC_FORCEPLATE:
        fid = r.i32(f"{what} force plate id")
        serial = r.cstr(f"{what} force plate serial")
        width, length = r.unpack(struct.Struct("<2f"), f"{what} force plate size")
        origin = r.unpack(_VEC3, f"{what} force plate origin")
        cal = r.unpack(struct.Struct("<144f"), f"{what} force plate calibration matrix")
        corners = r.unpack(struct.Struct("<12f"), f"{what} force plate corners")
        ptype = r.i32(f"{what} force plate type")
        ctype = r.i32(f"{what} force plate channel data type")
        n = r.count(f"{what} force plate channel count", 1)
        names = tuple(r.cstr(f"{what} force plate channel {j} name") for j in range(n))
        return ForcePlateDescription(fid, serial, width, length, tuple(origin), tuple(cal), tuple(corners),
                                     ptype, ctype, names)
    if kind == DESC_DEVICE:
        did = r.i32(f"{what} device id")
        name = r.cstr(f"{what} device name")
        serial = r.cstr(f"{what} device serial")
        dtype = r.i32(f"{what} device type")
        ctype = r.i32(f"{what} device channel data type")
        n = r.count(f"{what} device channel count", 1)
        names = tuple(r.cstr(f"{what} device channel {j} name") for j in range(n))
        return DeviceDescription(did, name, serial, dtype, ctype, names)
    if kind == DESC_CAMERA:
        name = r.cstr(f"{what} camera name")
        pos = r.unpack(_VEC3, f"{what} camera position")
        rot = r.unpack(_QUAT, f"{what} camera orientation")
        return CameraDescription(name, tuple(pos), tuple(rot))
    if kind == DESC_ASSET:
        name = r.cstr(f"{what} asset name")
        atype = r.i32(f"{what} asset {name!r} type")
        aid = r.i32(f"{what} asset {name!r} id")
        nb = r.count(f"{what} asset {name!r} rigid body count", 25)
        rbs = tuple(_read_rb_description(r, v, f"{what} asset {name!r} rigid body {b}") for b in range(nb))
        nm = r.count(f"{what} asset {name!r} marker count", 23)
        markers = []
        for j in range(nm):
            mname = r.cstr(f"{what} asset {name!r} marker {j} name")
            mid, x, y, z, size, params = r.unpack(struct.Struct("<i3ffh"), f"{what} asset {name!r} marker {mname!r}")
            markers.append(MarkerDescription(mname, mid, (x, y, z), size, params))
        return AssetDescription(name, atype, aid, rbs, tuple(markers))
    return None


def parse_model_definitions(payload, version, base: int = 4) -> ModelDefinitions:
    """Decode a ``NAT_MODELDEF`` payload. An unknown description type is skipped in 4.1+
    (its byte count says how far) and refused before."""
    v = check_version(version)
    r = _Reader(payload, base)
    n = r.count("description count", 4)
    items = []
    for k in range(n):
        kind = r.i32(f"description {k} type")
        size = r.section_size(v, f"description {k}")
        start = r.pos
        if kind not in range(7):
            if size is None:
                r.pos -= 4
                raise r.fail(f"description {k} has unknown type {kind}", f"description {k} type", "garbage")
            r.pos += size
            continue
        items.append(_read_description(r, v, kind, k))
        r.check_section(size, start, f"description {k}")
    if r.pos != r.end:
        raise r.fail(f"{r.end - r.pos} unexpected bytes after {n} descriptions", "model definitions end", "oversized")
    return ModelDefinitions(tuple(items))


def parse_connect(payload) -> Connect:
    """A client's ``NAT_CONNECT``: "Ping", padding, and (SDK 4) the wanted version at bytes 265-268."""
    version = None
    if len(payload) >= 269:
        raw = tuple(payload[265:269])
        if any(raw):
            version = Version(*raw)
    return Connect(version)


def _cstr_payload(payload, what: str) -> str:
    raw = bytes(payload).split(b"\x00", 1)[0]
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise NatNetError(f"{what} is not UTF-8: {raw[:40]!r}", what, 4, "garbage") from None


def parse_packet(data, version=None, *, requests: bool = False) -> Packet:
    """Decode any NatNet datagram (header included).

    ``version`` is the stream's NatNet version, needed for frames and model
    definitions. ``requests=True`` (server side) accepts client requests,
    including OptiTrack's habit of a NUL after a zero-length request.
    """
    message_id, payload = split_header(data, allow_request_nul=requests)
    if message_id == NAT_FRAMEOFDATA:
        if version is None:
            raise NatNetError("a frame of data arrived before the server info said which NatNet version",
                              "frame", 0, "unsupported")
        return Packet(message_id, parse_frame(payload, version))
    if message_id == NAT_SERVERINFO:
        return Packet(message_id, parse_server_info(payload))
    if message_id == NAT_MODELDEF:
        if version is None:
            raise NatNetError("model definitions arrived before the server info said which NatNet version",
                              "model definitions", 0, "unsupported")
        return Packet(message_id, parse_model_definitions(payload, version))
    if message_id == NAT_RESPONSE:
        if len(payload) == 4:
            return Packet(message_id, Response(code=_I32.unpack_from(payload)[0]))
        return Packet(message_id, Response(text=_cstr_payload(payload, "response")))
    if message_id == NAT_MESSAGESTRING:
        return Packet(message_id, MessageString(_cstr_payload(payload, "message string")))
    if message_id == NAT_ECHORESPONSE:
        if len(payload) != 16:
            raise NatNetError(f"echo response has {len(payload)} bytes, expected 16", "echo response", 4,
                              "truncated" if len(payload) < 16 else "oversized")
        return Packet(message_id, EchoResponse(*struct.unpack_from("<QQ", payload)))
    if message_id in (NAT_UNRECOGNIZED_REQUEST, NAT_UNRECOGNIZED_REQUEST_ALT):
        return Packet(message_id, Unrecognized(message_id))
    if requests:
        if message_id == NAT_CONNECT:
            return Packet(message_id, parse_connect(payload))
        if message_id == NAT_ECHOREQUEST:
            if len(payload) < 8:
                raise NatNetError(f"echo request has {len(payload)} bytes, expected 8", "echo request", 4, "truncated")
            return Packet(message_id, EchoRequest(_U64.unpack_from(payload)[0]))
        if message_id == NAT_REQUEST:
            return Packet(message_id, Request(message_id, _cstr_payload(payload, "request")))
        if message_id in (NAT_REQUEST_MODELDEF, NAT_REQUEST_FRAMEOFDATA, NAT_KEEPALIVE, NAT_DISCONNECT):
            return Packet(message_id, Request(message_id))
    raise NatNetError(f"unknown message id {message_id}", "message id", 0, "garbage")


# --- packing ---------------------------------------------------------------------
def pack_message(message_id: int, payload: bytes = b"") -> bytes:
    """Header + payload; refuses a payload the uint16 size field cannot describe."""
    if len(payload) > MAX_PAYLOAD or len(payload) + 4 > MAX_DATAGRAM:
        raise NatNetError(f"payload of {len(payload)} bytes does not fit one NatNet datagram",
                          MESSAGE_NAMES.get(message_id, str(message_id)), None, "oversized")
    return HEADER.pack(message_id, len(payload)) + payload


def _cstr(text: str, what: str) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) >= MAX_NAME or b"\x00" in raw:
        raise NatNetError(f"{what} {text!r} must be under {MAX_NAME} bytes without NUL", what, None, "oversized")
    return raw + b"\x00"


def _section(v: Version, count: int, body: bytes) -> bytes:
    if v >= (4, 1):
        return _I32.pack(count) + _I32.pack(len(body)) + body
    return _I32.pack(count) + body


def _pack_rb(rb: RigidBody) -> bytes:
    return _RIGID_BODY.pack(rb.id, *rb.pos, *rb.rot, rb.mean_error, rb.params)


def _pack_analog(items) -> bytes:
    out = bytearray()
    for d in items:
        out += _I32.pack(d.id) + _I32.pack(len(d.channels))
        for ch in d.channels:
            out += _I32.pack(len(ch)) + struct.pack(f"<{len(ch)}f", *ch)
    return bytes(out)


def pack_frame(frame: FrameOfData, version, eod: bool = True) -> bytes:
    """A ``NAT_FRAMEOFDATA`` datagram for the given NatNet version (header included)."""
    v = check_version(version)
    out = bytearray(_I32.pack(frame.frame_number))
    body = bytearray()
    for ms in frame.marker_sets:
        body += _cstr(ms.name, "marker set name") + _I32.pack(len(ms.markers))
        for m in ms.markers:
            body += _VEC3.pack(*m)
    out += _section(v, len(frame.marker_sets), bytes(body))
    out += _section(v, len(frame.unlabeled_markers), b"".join(_VEC3.pack(*m) for m in frame.unlabeled_markers))
    out += _section(v, len(frame.rigid_bodies), b"".join(_pack_rb(rb) for rb in frame.rigid_bodies))
    body = bytearray()
    for sk in frame.skeletons:
        body += _I32.pack(sk.id) + _I32.pack(len(sk.rigid_bodies)) + b"".join(_pack_rb(b) for b in sk.rigid_bodies)
    out += _section(v, len(frame.skeletons), bytes(body))
    if v >= (4, 1):
        body = bytearray()
        for a in frame.assets:
            body += _I32.pack(a.id) + _I32.pack(len(a.rigid_bodies))
            body += b"".join(_ASSET_RB.pack(b.id, *b.pos, *b.rot, b.mean_error, b.params) for b in a.rigid_bodies)
            body += _I32.pack(len(a.markers))
            body += b"".join(_ASSET_MARKER.pack(m.id, *m.pos, m.size, m.params, m.residual) for m in a.markers)
        out += _section(v, len(frame.assets), bytes(body))
    out += _section(v, len(frame.labeled_markers),
                    b"".join(_LABELED_MARKER.pack(m.id, *m.pos, m.size, m.params, m.residual)
                             for m in frame.labeled_markers))
    out += _section(v, len(frame.force_plates), _pack_analog(frame.force_plates))
    out += _section(v, len(frame.devices), _pack_analog(frame.devices))
    out += _SUFFIX_TIME.pack(frame.timecode, frame.timecode_sub, frame.timestamp)
    out += _STAMPS.pack(frame.stamp_camera_mid_exposure, frame.stamp_data_received, frame.stamp_transmit)
    if v >= (4, 1):
        out += _PREC.pack(frame.prec_timestamp_secs, frame.prec_timestamp_frac_secs)
    out += _I16.pack(frame.params)
    if eod:
        out += EOD_TAG
    return pack_message(NAT_FRAMEOFDATA, bytes(out))


def pack_server_info(info: ServerInfo) -> bytes:
    """A ``NAT_SERVERINFO`` datagram (the reply to ``NAT_CONNECT``)."""
    name = info.app_name.encode("utf-8")[:MAX_NAME - 1]
    out = name + b"\x00" * (MAX_NAME - len(name))
    out += bytes(Version(*info.app_version)) + bytes(Version(*info.natnet_version))
    if info.natnet_version[0] >= 3:
        out += _SERVER_TAIL.pack(int(info.clock_frequency_hz or 0), int(info.data_port or 0),
                                 bool(info.multicast), socket.inet_aton(info.multicast_group or "0.0.0.0"))
    return pack_message(NAT_SERVERINFO, out)


def _pack_rb_description(d: RigidBodyDescription, v: Version) -> bytes:
    out = _cstr(d.name, "rigid body name") + _I32.pack(d.id) + _I32.pack(d.parent_id) + _VEC3.pack(*d.offset)
    if v >= (4, 2):
        out += _QUAT.pack(*(d.rot if d.rot is not None else (0.0, 0.0, 0.0, 1.0)))
    out += _I32.pack(len(d.markers))
    out += b"".join(_VEC3.pack(*m.offset) for m in d.markers)
    out += b"".join(_I32.pack(m.active_label) for m in d.markers)
    if v >= (4, 0):
        out += b"".join(_cstr(m.name, "rigid body marker name") for m in d.markers)
    return out


def _pack_description(d, v: Version) -> tuple[int, bytes]:
    if isinstance(d, MarkerSetDescription):
        return DESC_MARKERSET, (_cstr(d.name, "marker set name") + _I32.pack(len(d.marker_names))
                                + b"".join(_cstr(n, "marker name") for n in d.marker_names))
    if isinstance(d, RigidBodyDescription):
        return DESC_RIGIDBODY, _pack_rb_description(d, v)
    if isinstance(d, SkeletonDescription):
        return DESC_SKELETON, (_cstr(d.name, "skeleton name") + _I32.pack(d.id) + _I32.pack(len(d.rigid_bodies))
                               + b"".join(_pack_rb_description(b, v) for b in d.rigid_bodies))
    if isinstance(d, ForcePlateDescription):
        return DESC_FORCEPLATE, (_I32.pack(d.id) + _cstr(d.serial_number, "serial") + struct.pack("<2f", d.width, d.length)
                                 + _VEC3.pack(*d.origin) + struct.pack("<144f", *d.cal_matrix)
                                 + struct.pack("<12f", *d.corners) + _I32.pack(d.plate_type)
                                 + _I32.pack(d.channel_data_type) + _I32.pack(len(d.channel_names))
                                 + b"".join(_cstr(n, "channel name") for n in d.channel_names))
    if isinstance(d, DeviceDescription):
        return DESC_DEVICE, (_I32.pack(d.id) + _cstr(d.name, "device name") + _cstr(d.serial_number, "serial")
                             + _I32.pack(d.device_type) + _I32.pack(d.channel_data_type)
                             + _I32.pack(len(d.channel_names)) + b"".join(_cstr(n, "channel name")
                                                                          for n in d.channel_names))
    if isinstance(d, CameraDescription):
        return DESC_CAMERA, _cstr(d.name, "camera name") + _VEC3.pack(*d.pos) + _QUAT.pack(*d.rot)
    if isinstance(d, AssetDescription):
        out = (_cstr(d.name, "asset name") + _I32.pack(d.asset_type) + _I32.pack(d.id)
               + _I32.pack(len(d.rigid_bodies)) + b"".join(_pack_rb_description(b, v) for b in d.rigid_bodies)
               + _I32.pack(len(d.markers)))
        out += b"".join(_cstr(m.name, "marker name") + struct.pack("<i3ffh", m.id, *m.pos, m.size, m.params)
                        for m in d.markers)
        return DESC_ASSET, out
    raise TypeError(f"not a NatNet description: {d!r}")


def pack_model_definitions(defs: ModelDefinitions, version) -> bytes:
    """A ``NAT_MODELDEF`` datagram for the given NatNet version."""
    v = check_version(version)
    out = bytearray(_I32.pack(len(defs.items)))
    for d in defs.items:
        kind, body = _pack_description(d, v)
        out += _I32.pack(kind)
        if v >= (4, 1):
            out += _I32.pack(len(body))
        out += body
    return pack_message(NAT_MODELDEF, bytes(out))


def pack_connect(version=(4, 1, 0, 0)) -> bytes:
    """``NAT_CONNECT`` as NatNet SDK 4 clients send it: "Ping", padding, and the wanted version."""
    body = bytearray(270)
    body[0:4] = b"Ping"
    if version is not None:
        body[265:269] = bytes(Version(*version))
    return pack_message(NAT_CONNECT, bytes(body) + b"\x00")


def pack_request(text: str) -> bytes:
    """``NAT_REQUEST`` carrying a command string (e.g. ``"Bitstream,3.1"``)."""
    return pack_message(NAT_REQUEST, _cstr(text, "request"))


def pack_empty(message_id: int) -> bytes:
    """A request without payload: NAT_REQUEST_MODELDEF, NAT_KEEPALIVE, NAT_DISCONNECT, ..."""
    return pack_message(message_id)


def pack_echo_request(client_stamp: int) -> bytes:
    return pack_message(NAT_ECHOREQUEST, _U64.pack(client_stamp))


def pack_echo_response(client_stamp: int, server_received: int) -> bytes:
    return pack_message(NAT_ECHORESPONSE, struct.pack("<QQ", client_stamp, server_received))


def pack_response(code: int | None = None, text: str | None = None) -> bytes:
    if text is not None:
        return pack_message(NAT_RESPONSE, _cstr(text, "response"))
    return pack_message(NAT_RESPONSE, _I32.pack(int(code or 0)))


def pack_unrecognized() -> bytes:
    return pack_message(NAT_UNRECOGNIZED_REQUEST)


def read_capture(path) -> list[bytes]:
    """Datagrams from a capture file of ``[uint32 little-endian length][payload]`` records."""
    with open(path, "rb") as f:
        data = f.read()
    out, pos = [], 0
    while pos < len(data):
        if pos + 4 > len(data):
            raise NatNetError(f"capture {str(path)!r} ends inside a length field", "capture", pos, "truncated")
        (n,) = _U32.unpack_from(data, pos)
        if pos + 4 + n > len(data):
            raise NatNetError(f"capture {str(path)!r}: record of {n} bytes runs past the end", "capture", pos,
                              "truncated")
        out.append(data[pos + 4:pos + 4 + n])
        pos += 4 + n
    return out


def to_jsonable(obj):
    """A parsed record as plain JSON-ready data (dicts, lists), for zenoh queryables and logs."""
    if isinstance(obj, Version):
        return str(obj)
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        d = {k: to_jsonable(v) for k, v in obj._asdict().items()}
        d["type"] = type(obj).__name__
        return d
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(x) for x in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def version_field_check(v: str) -> str | None:
    """Config check: a NatNet version this module speaks, e.g. '4.1'."""
    try:
        check_version(Version.parse(v))
    except (ValueError, NatNetError) as exc:
        return f"is not a supported NatNet version ({exc})"
    return None
