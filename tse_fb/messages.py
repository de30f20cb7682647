"""Every message the programs exchange, defined once.

Each type is a ``msgspec.Struct``: typed, SI units, frames in the field names.
On the wire a message is JSON (``encode``/``decode``); its JSON Schema
(``schema``) travels into the MCAP logs so that Foxglove can open them.
:func:`decode` refuses a malformed payload, a wrong length, a NaN or an inf with
a :class:`MessageError` that names the message type, the field and the value.

Times are integer nanoseconds on the host clock (``time.time_ns()``):
``stamp_ns`` is when the thing happened (for mocap, the camera exposure
converted to the receiving host's clock), ``publish_ns`` when it was sent.
Every message has a per-sender sequence number ``seq``.

What a payload may hold is bounded: every text field at most :data:`TEXT_MAX`
characters (a message built here clips longer text; a decoded one is refused
naming the field and the length), every integer within int64 (seq, stamps and
counts not negative), no field the type does not have, no key twice, and no
payload longer than :data:`MAX_PAYLOAD_BYTES`. A refusal names the field and
the value, also for JSON's non-standard ``NaN``/``Infinity`` literals.
"""
from __future__ import annotations

import json
import math
import time
from typing import Annotated, ClassVar

import msgspec

TEXT_MAX = 200
"""Most characters of any text field (reasons, names, labels)."""
MAX_PAYLOAD_BYTES = 65536
"""Longest payload decoded at all: every message fits well within it (a DriveState is ~0.6 kB)."""
INT64_MAX = 2 ** 63 - 1

Text = Annotated[str, msgspec.Meta(max_length=TEXT_MAX)]
Count = Annotated[int, msgspec.Meta(ge=0, le=INT64_MAX)]
"""A sequence number, a stamp (ns) or a count: int64, not negative."""
Index = Annotated[int, msgspec.Meta(ge=-1, le=INT64_MAX)]
"""A sequence number or an index, -1 for none."""

Vec3 = tuple[float, float, float]
Pose = tuple[float, float, float, float, float, float]
"""(x, y, z, roll, pitch, yaw) of the plate centre in the base frame, m and rad, R = Rx Ry Rz."""
Six = tuple[float, float, float, float, float, float]


class MessageError(ValueError):
    """A payload that does not decode to a valid message."""


def clip(text: str, limit: int = TEXT_MAX) -> str:
    """``text`` cut to ``limit`` characters (ending in '...' where cut): what may go into a text field."""
    return text if len(text) <= limit else text[:limit - 3] + "..."


def now_ns() -> int:
    """The host clock used for every stamp (wall clock, so machines can share it via NTP/PTP)."""
    return time.time_ns()


def _total(value) -> float:
    """Sum of every float in a field (nested tuples of floats); NaN or inf if any is."""
    if isinstance(value, float):
        return value
    try:
        return sum(value, 0.0)
    except TypeError:                       # a tuple of tuples (markers, ...) or not numbers at all
        try:
            return sum((sum(row, 0.0) for row in value), 0.0)
        except TypeError:
            return math.nan                 # let the slow path below say what it is


def _check_finite(msg, names):
    # Fast path first (this runs for every message built or decoded inside the control loop): a sum
    # of finite floats is finite unless it overflows, and then the slow scan finds nothing to refuse.
    for name in names:
        if math.isfinite(_total(getattr(msg, name))):
            continue
        value = getattr(msg, name)
        flat = value if isinstance(value, (tuple, list)) else (value,)
        for i, v in enumerate(flat):
            items = v if isinstance(v, (tuple, list)) else (v,)
            for x in items:
                if isinstance(x, float) and not math.isfinite(x):
                    raise MessageError(f"{type(msg).__name__}.{name}[{i}] = {x!r} is not finite")


class Message(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """Base of every message: sequence number and the two stamps."""

    seq: Count
    stamp_ns: Count
    publish_ns: Count = 0
    key: ClassVar[str] = ""
    finite_fields: ClassVar[tuple[str, ...]] = ()
    text_fields: ClassVar[tuple[str, ...]] = ()  # every Text field (set below, once the types exist)

    def __post_init__(self):
        _check_finite(self, self.finite_fields)
        for name in self.text_fields:  # built here: clipped (decoded ones were refused at TEXT_MAX already)
            if len(getattr(self, name)) > TEXT_MAX:
                msgspec.structs.force_setattr(self, name, clip(getattr(self, name)))


class MarkerFrame(Message, frozen=True):
    """``mocap/markers``: the three apex markers in the base frame (m).

    ``markers_base_m[i]`` is apex marker i+1 (C1, C2, C3 of eq 4 plus the
    marker offset); its value is meaningless where ``valid[i]`` is false.
    ``stamp_ns`` is the capture (mid-exposure) time on the bridge's clock.
    """

    key: ClassVar[str] = "mocap/markers"
    finite_fields: ClassVar[tuple[str, ...]] = ("markers_base_m",)
    frame_number: Count
    markers_base_m: tuple[Vec3, Vec3, Vec3]
    valid: tuple[bool, bool, bool]
    latency_s: float = 0.0
    missing_frames: Count = 0
    source: Text = ""
    received_ns: Count = 0  # when the bridge received the frame (UDP arrival), host clock


class DriveState(Message, frozen=True):
    """``drives/state``: what the six drives report, in q order (sA1, sB1, ..., sB3)."""

    key: ClassVar[str] = "drives/state"
    finite_fields: ClassVar[tuple[str, ...]] = ("q_m", "qdot_m_s", "q_demand_m")
    q_m: Six
    qdot_m_s: Six
    cia402_state: tuple[Text, Text, Text, Text, Text, Text]
    fault_codes: tuple[Count, Count, Count, Count, Count, Count]
    enabled: bool
    stop_reason: Text = ""
    last_command_seq: Index = -1
    refused_commands: Count = 0
    clamped_commands: Count = 0
    last_refusal: Text = ""  # why the last refused command (or malformed payload) was refused
    # the position demand the drives latched at this SYNC: where they will be at the next one (CSP,
    # linear interpolation in between); empty where a drive plans its own motion (profile position)
    q_demand_m: tuple[float, ...] = ()
    # the controller the drives obey (bridges.safety.Claimed): its claim_id ('' while nobody holds a live
    # lease), who it is, and how many commands of other claimants were refused
    claim_id: Text = ""
    claimed_by: Text = ""
    claim_refusals: Count = 0

    def __post_init__(self):
        super().__post_init__()
        if len(self.q_demand_m) not in (0, 6):
            raise MessageError(f"DriveState.q_demand_m has {len(self.q_demand_m)} values; 6 (or none) expected")


class DriveCommand(Message, frozen=True):
    """``drives/command``: target slide positions (m) for the six actuators.

    ``claim_id`` names the controller: chosen at random when it starts, it claims
    the drives with its first obeyed command and holds them while its commands
    renew the lease (``[drives] lease_s``); the drive process refuses every other
    claim meanwhile, and orders the claimant's commands by ``seq``.
    ``release = true`` gives the drives up (its ``q_target_m`` is not followed).
    ``source_stamp_ns`` is the capture time of the mocap frame (or drive state)
    the command was computed from, and ``source_received_ns`` when the mocap
    bridge received that frame, so that latency can be traced end to end.
    """

    key: ClassVar[str] = "drives/command"
    finite_fields: ClassVar[tuple[str, ...]] = ("q_target_m",)
    q_target_m: Six
    sender: Text = ""
    source_stamp_ns: Count = 0
    source_received_ns: Count = 0  # MarkerFrame.received_ns of the frame behind it (0: none)
    claim_id: Text = ""  # the claimant's session id (random, one per controller run); '' is refused
    release: bool = False  # true: the claimant gives the drives up (at shutdown)


class PoseEstimate(Message, frozen=True):
    """``estimate``: the filter's plate pose, its covariance and innovation statistics."""

    key: ClassVar[str] = "estimate"
    finite_fields: ClassVar[tuple[str, ...]] = ("pose", "cov_pose", "nis")
    pose: Pose
    cov_pose: tuple[float, ...]  # 6x6 row-major covariance of pose (m^2, rad^2)
    status: Text  # "ok", "coasting" (no recent mocap), "unhealthy"
    nis: float = 0.0  # normalised innovation squared of the last fused frame
    frames_fused: Count = 0
    frames_rejected: Count = 0
    source_stamp_ns: Count = 0
    reason: Text = ""  # why the status is not "ok" (empty when it is)
    nis_dof: Count = 0  # degrees of freedom of nis: 3, 6 or 9 marker coordinates (3 for an initialising pose fit)
    markers_rejected: Count = 0  # single markers left out of otherwise fused frames by the gate


class ControlStatus(Message, frozen=True):
    """``control/status``: mode, target, error, gains and plan step of the controller."""

    key: ClassVar[str] = "control/status"
    finite_fields: ClassVar[tuple[str, ...]] = ("target_pose", "error_pose", "kp", "ki")
    mode: Text
    target_pose: Pose
    error_pose: Pose
    kp: Six
    ki: Six
    step_index: Index = -1
    commanding: bool = False
    reason: Text = ""
    loop_overruns: Count = 0
    plan_state: Text = ""  # "waiting" (for drives/estimate), "running", "done", or "" without a plan
    plan_time_s: float = 0.0  # seconds since the plan started
    step_settled_s: float = -1.0  # plan seconds since the present step's target settled; -1 while it has not
    fault: Text = ""  # latched fault (mocap and encoders disagree beyond the model's bounds); estop release clears it


class Estop(Message, frozen=True):
    """``estop``: stop now. Anyone may send it; the drive process obeys."""

    key: ClassVar[str] = "estop"
    sender: Text = ""
    reason: Text = ""
    release: bool = False  # true: the operator's reset of a latched estop or drive fault (resets faults)


class Target(Message, frozen=True):
    """``target``: a pose for the controller to go to (m, rad, base frame)."""

    key: ClassVar[str] = "target"
    finite_fields: ClassVar[tuple[str, ...]] = ("pose",)
    pose: Pose
    sender: Text = ""


class Truth(Message, frozen=True):
    """``sim/truth``: the simulated plant's true plate pose and slides (simulation only)."""

    key: ClassVar[str] = "sim/truth"
    finite_fields: ClassVar[tuple[str, ...]] = ("pose", "q_true_m", "markers_base_m")
    pose: Pose
    q_true_m: Six
    markers_base_m: tuple[Vec3, Vec3, Vec3]  # true apex marker positions (plant's true geometry)


class SimControl(Message, frozen=True):
    """``sim/control``: instructions to the simulation (never obeyed by real hardware)."""

    key: ClassVar[str] = "sim/control"
    finite_fields: ClassVar[tuple[str, ...]] = ("mocap_outage_s",)
    mocap_outage_s: float = 0.0  # the simulated Motive sends no frames for this long from now
    sender: Text = ""


class ClockStatus(Message, frozen=True):
    """``clock/status``: one program's clock offsets to the others (tse_fb.clock): remote minus own clock."""

    key: ClassVar[str] = "clock/status"
    finite_fields: ClassVar[tuple[str, ...]] = ("offset_s", "uncertainty_s")
    role: Text = ""
    peers: tuple[Text, ...] = ()
    offset_s: tuple[float, ...] = ()       # peer's clock minus this program's clock (s)
    uncertainty_s: tuple[float, ...] = ()  # half the shortest echo round trip (s)


MESSAGE_TYPES: dict[str, type[Message]] = {
    t.key: t for t in (MarkerFrame, DriveState, DriveCommand, PoseEstimate, ControlStatus, Estop, Target, Truth,
                       SimControl, ClockStatus)
}
"""Key suffix (under the robot prefix) -> message type."""
for _t in MESSAGE_TYPES.values():
    _t.text_fields = tuple(f.name for f in msgspec.structs.fields(_t) if f.type == Text)
del _t

_encoder = msgspec.json.Encoder()
_decoders = {t: msgspec.json.Decoder(t) for t in MESSAGE_TYPES.values()}


def encode(msg: Message) -> bytes:
    """The JSON bytes of a message. Refuses a non-finite field (JSON has no NaN)."""
    _check_finite(msg, msg.finite_fields)
    return _encoder.encode(msg)


def decode(data: bytes | bytearray | memoryview, cls: type[Message]) -> Message:
    """Decode and validate a payload as ``cls``; a bad one raises MessageError naming the field and value.

    Beyond msgspec's checks, a key given twice is refused: a payload that is exactly what
    :func:`encode` makes of the decoded message has none (every program sends such), so only
    other payloads are parsed a second time to look (see :func:`_explain`).
    """
    data = bytes(data)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"{cls.__name__}: payload of {len(data)} bytes, more than MAX_PAYLOAD_BYTES "
                           f"{MAX_PAYLOAD_BYTES}; payload starts {data[:40]!r}")
    try:
        msg = _decoders[cls].decode(data)
    except MessageError:
        raise
    except msgspec.ValidationError as exc:
        raise MessageError(f"{cls.__name__}: {exc}{_explain(data, cls, str(exc))}") from None
    except msgspec.DecodeError as exc:
        explained = _explain(data, cls, "")
        if explained:
            raise MessageError(f"{cls.__name__}: {explained[2:]}") from None
        raise MessageError(f"{cls.__name__}: not valid JSON ({exc}); payload starts {data[:40]!r}") from None
    if data != _encoder.encode(msg):  # not our encoder's bytes: look for a key given twice
        twice = _explain(data, cls, "")
        if twice:
            raise MessageError(f"{cls.__name__}: {twice[2:]}")
    return msg


class _Twice(ValueError):
    pass


def _pairs(pairs):
    seen = set()
    for k, _ in pairs:
        if k in seen:
            raise _Twice(k)
        seen.add(k)
    return dict(pairs)


def _explain(data: bytes, cls: type[Message], error: str) -> str:
    """What a refused (or not canonical) payload holds that msgspec does not name: a key twice, a
    NaN/Infinity literal (by field), the length of a text or the value of a number out of range; ''
    if nothing. Python's json parses it (slow, so only off the common path)."""
    try:
        obj = json.loads(data, object_pairs_hook=_pairs)
    except _Twice as exc:
        return f"; key {str(exc)!r} given twice"
    except (ValueError, RecursionError):
        return ""
    if not isinstance(obj, dict):
        return ""
    for name, value in obj.items():  # NaN and Infinity are JSON only to Python: name the field
        flat = value if isinstance(value, list) else [value]
        for i, v in enumerate(flat):
            for x in (v if isinstance(v, list) else [v]):
                if isinstance(x, float) and not math.isfinite(x):
                    where = f"{name}[{i}]" if isinstance(value, list) else name
                    return f"; {where} = {x!r} is not finite"
    field = error.rpartition("at `$.")[2].rstrip("`").split("[")[0] if "at `$." in error else ""
    value = obj.get(field)
    if isinstance(value, str):
        return f" ({cls.__name__}.{field} has {len(value)} characters)"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        text = repr(value)
        return f" ({cls.__name__}.{field} = {text if len(text) <= 40 else text[:20] + '...e' + str(len(text) - 1)})"
    return ""


def schema(cls: type[Message]) -> dict:
    """The JSON Schema of a message type (what the MCAP log stores beside the data)."""
    return msgspec.json.schema(cls)


def schema_bytes(cls: type[Message]) -> bytes:
    return json.dumps(schema(cls)).encode()
