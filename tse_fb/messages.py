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
"""
from __future__ import annotations

import json
import math
import time
from typing import ClassVar

import msgspec

Vec3 = tuple[float, float, float]
Pose = tuple[float, float, float, float, float, float]
"""(x, y, z, roll, pitch, yaw) of the plate centre in the base frame, m and rad, R = Rx Ry Rz."""
Six = tuple[float, float, float, float, float, float]


class MessageError(ValueError):
    """A payload that does not decode to a valid message."""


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


class Message(msgspec.Struct, kw_only=True, frozen=True):
    """Base of every message: sequence number and the two stamps."""

    seq: int
    stamp_ns: int
    publish_ns: int = 0
    key: ClassVar[str] = ""
    finite_fields: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self):
        _check_finite(self, self.finite_fields)


class MarkerFrame(Message, frozen=True):
    """``mocap/markers``: the three apex markers in the base frame (m).

    ``markers_base_m[i]`` is apex marker i+1 (C1, C2, C3 of eq 4 plus the
    marker offset); its value is meaningless where ``valid[i]`` is false.
    ``stamp_ns`` is the capture (mid-exposure) time on the bridge's clock.
    """

    key: ClassVar[str] = "mocap/markers"
    finite_fields: ClassVar[tuple[str, ...]] = ("markers_base_m",)
    frame_number: int
    markers_base_m: tuple[Vec3, Vec3, Vec3]
    valid: tuple[bool, bool, bool]
    latency_s: float = 0.0
    missing_frames: int = 0
    source: str = ""
    received_ns: int = 0  # when the bridge received the frame (UDP arrival), host clock


class DriveState(Message, frozen=True):
    """``drives/state``: what the six drives report, in q order (sA1, sB1, ..., sB3)."""

    key: ClassVar[str] = "drives/state"
    finite_fields: ClassVar[tuple[str, ...]] = ("q_m", "qdot_m_s", "q_demand_m")
    q_m: Six
    qdot_m_s: Six
    cia402_state: tuple[str, str, str, str, str, str]
    fault_codes: tuple[int, int, int, int, int, int]
    enabled: bool
    stop_reason: str = ""
    last_command_seq: int = -1
    refused_commands: int = 0
    clamped_commands: int = 0
    last_refusal: str = ""  # why the last refused command (or malformed payload) was refused
    # the position demand the drives latched at this SYNC: where they will be at the next one (CSP,
    # linear interpolation in between); empty where a drive plans its own motion (profile position)
    q_demand_m: tuple[float, ...] = ()

    def __post_init__(self):
        super().__post_init__()
        if len(self.q_demand_m) not in (0, 6):
            raise MessageError(f"DriveState.q_demand_m has {len(self.q_demand_m)} values; 6 (or none) expected")


class DriveCommand(Message, frozen=True):
    """``drives/command``: target slide positions (m) for the six actuators.

    ``source_stamp_ns`` is the capture time of the mocap frame (or drive state)
    the command was computed from, and ``source_received_ns`` when the mocap
    bridge received that frame, so that latency can be traced end to end.
    """

    key: ClassVar[str] = "drives/command"
    finite_fields: ClassVar[tuple[str, ...]] = ("q_target_m",)
    q_target_m: Six
    sender: str = ""
    source_stamp_ns: int = 0
    source_received_ns: int = 0  # MarkerFrame.received_ns of the frame behind it (0: none)


class PoseEstimate(Message, frozen=True):
    """``estimate``: the filter's plate pose, its covariance and innovation statistics."""

    key: ClassVar[str] = "estimate"
    finite_fields: ClassVar[tuple[str, ...]] = ("pose", "cov_pose", "nis")
    pose: Pose
    cov_pose: tuple[float, ...]  # 6x6 row-major covariance of pose (m^2, rad^2)
    status: str  # "ok", "coasting" (no recent mocap), "unhealthy"
    nis: float = 0.0  # normalised innovation squared of the last fused frame
    frames_fused: int = 0
    frames_rejected: int = 0
    source_stamp_ns: int = 0
    reason: str = ""  # why the status is not "ok" (empty when it is)
    nis_dof: int = 0  # degrees of freedom of nis: 3, 6 or 9 marker coordinates (3 for an initialising pose fit)
    markers_rejected: int = 0  # single markers left out of otherwise fused frames by the gate


class ControlStatus(Message, frozen=True):
    """``control/status``: mode, target, error, gains and plan step of the controller."""

    key: ClassVar[str] = "control/status"
    finite_fields: ClassVar[tuple[str, ...]] = ("target_pose", "error_pose", "kp", "ki")
    mode: str
    target_pose: Pose
    error_pose: Pose
    kp: Six
    ki: Six
    step_index: int = -1
    commanding: bool = False
    reason: str = ""
    loop_overruns: int = 0
    plan_state: str = ""  # "waiting" (for drives/estimate), "running", "done", or "" without a plan
    plan_time_s: float = 0.0  # seconds since the plan started
    fault: str = ""  # latched fault (mocap and encoders disagree beyond the model's bounds); estop release clears it


class Estop(Message, frozen=True):
    """``estop``: stop now. Anyone may send it; the drive process obeys."""

    key: ClassVar[str] = "estop"
    sender: str = ""
    reason: str = ""
    release: bool = False  # true: the operator's reset of a latched estop or drive fault (resets faults)


class Target(Message, frozen=True):
    """``target``: a pose for the controller to go to (m, rad, base frame)."""

    key: ClassVar[str] = "target"
    finite_fields: ClassVar[tuple[str, ...]] = ("pose",)
    pose: Pose
    sender: str = ""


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
    sender: str = ""


MESSAGE_TYPES: dict[str, type[Message]] = {
    t.key: t for t in (MarkerFrame, DriveState, DriveCommand, PoseEstimate, ControlStatus, Estop, Target, Truth,
                       SimControl)
}
"""Key suffix (under the robot prefix) -> message type."""

_encoder = msgspec.json.Encoder()
_decoders = {t: msgspec.json.Decoder(t) for t in MESSAGE_TYPES.values()}


def encode(msg: Message) -> bytes:
    """The JSON bytes of a message. Refuses a non-finite field (JSON has no NaN)."""
    _check_finite(msg, msg.finite_fields)
    return _encoder.encode(msg)


def decode(data: bytes | bytearray | memoryview, cls: type[Message]) -> Message:
    """Decode and validate a payload as ``cls``; a bad one raises MessageError."""
    try:
        return _decoders[cls].decode(bytes(data))
    except MessageError:
        raise
    except msgspec.ValidationError as exc:
        raise MessageError(f"{cls.__name__}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise MessageError(f"{cls.__name__}: not valid JSON ({exc}); payload starts {bytes(data)[:40]!r}") from None


def schema(cls: type[Message]) -> dict:
    """The JSON Schema of a message type (what the MCAP log stores beside the data)."""
    return msgspec.json.schema(cls)


def schema_bytes(cls: type[Message]) -> bytes:
    return json.dumps(schema(cls)).encode()
