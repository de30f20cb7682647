"""The simulated robot: the true plate pose from the six motor positions.

What the drives' encoders say is not what the plate does. Between them the
plant puts what makes a real TSE differ from its model (every size from a
plant TOML, :class:`PlantConfig`):

* backlash in each ballscrew nut (a dead band between motor and slide);
* screw lead error: true slide travel per encoder metre is ``1 + lead_error``,
  counted from ``lead_reference_m``, the slide position at which the robot was
  zeroed (the centre pose's q by default, where ``tse-fb drives --sim`` starts);
* encoder zero offsets: true slide minus encoder slide at that reference;
* link-length and joint-placement errors: the true L, l0 (links), lt (plate
  ball joints) and d (base slide intersections) differ from the reference
  robot's, each one value for all three scissors or one per scissor; and per
  scissor a base placement offset of its slide intersection, a turn of its slide
  lines about z and a tilt of their plane, per marker a placement error on the
  plate. These are exactly the deviations :class:`tse_fb.geometry.ScissorErrors`
  describes: the plant's true robot is one :class:`~tse_fb.geometry.Geometry`
  (:meth:`PlantConfig.true_geometry`), solved by the same kernels as the model
  (:mod:`tse_fb.kinematics`). A slide line turned apart from its partner (the
  angle between a scissor's A and B lines changed) is in neither;
* sag of the structure under the payload, growing with height:
  ``sag = sag_at_ref_m * (payload_kg / sag_ref_payload_kg) * (z / sag_ref_height_m) ** sag_exponent``,
  a drop of the plate in z; and a lateral compliance: the loaded plate falls short
  of an x or y offset from the base centre by a fraction (``lateral_compliance``,
  different in x and y because scissor 1 lies in the x-z plane: stiff in its
  plane, soft out of it).

The plant's geometry is its own reference robot (``robot_file`` in ``[plant]``,
default ``configs/robot_reference.toml``) plus these errors, not the robot the
programs are configured with: pointing the system config's ``robot_file`` at a
calibration changes the model, never the simulated robot. Its encoders count
with that reference robot's ``[robot.actuators]`` (:meth:`Plant.slides_from_counts`).

The true pose is the forward kinematics (:func:`tse_fb.kinematics.forward`,
eq 13 and 17 per scissor) of
the true slides on the perturbed geometry, lowered by the sag; the true
markers are the markers of that pose on that geometry.

An optional ``[registration]`` table (:class:`Registration`) sets the simulated
Motive's true base -> Motive apart from the configured one: the simulated
Motive (``tse-fb motive-sim``, which finds this file through
``[drives].plant_file``) sees the base moved by it first. The shipped
default (``configs/plant_default.toml``) makes open-loop inverse-Jacobian jogs
(eq 19) of 6.35 mm about the centre pose move consistently by the wrong amount,
as the paper's Fig. 11 shows: per-axis achieved/desired ratios of about 0.95
(x), 0.93 (y) and 0.91 (z).
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from tse_fb import kinematics
from tse_fb.config import ConfigError, field, from_mapping, non_negative, positive, read_toml
from tse_fb.frames import RigidTransform, matrix_from_euler_xyz
from tse_fb.geometry import CENTRE_POSE, Geometry, ScissorErrors

log = logging.getLogger(__name__)

Six = tuple[float, float, float, float, float, float]


def _lead_ok(v) -> str | None:
    return None if all(-0.2 < x < 0.2 for x in v) else "must be fractions between -0.2 and 0.2"


def _all_non_negative(v) -> str | None:
    return None if all(x >= 0 for x in v) else "must be >= 0 for every actuator"


Three = tuple[float, float, float]
Vec3x3 = tuple[Three, Three, Three]
_ZERO3x3 = ((0.0,) * 3,) * 3


def _per3(v) -> tuple[float, float, float]:
    """A value for all three scissors, or one per scissor, as three values."""
    return (float(v),) * 3 if isinstance(v, (int, float)) else tuple(float(x) for x in v)


def _small_length(v) -> str | None:
    return None if all(abs(x) < 0.05 for x in _per3(v)) else "must be smaller than 0.05 m in magnitude"


def _small_offsets(v) -> str | None:
    return None if all(abs(x) < 0.05 for row in v for x in row) else "must each be smaller than 0.05 m in magnitude"


def _small_angles(v) -> str | None:
    return None if all(abs(x) < 0.05 for x in _per3(v)) else "must each be smaller than 0.05 rad in magnitude"


def _zero_offsets_ok(v) -> str | None:
    return None if all(abs(x) < 0.01 for x in v) else "must each be smaller than 0.01 m in magnitude"


PER_SCISSOR = "one value for all three scissors or [scissor 1, 2, 3]"
REFERENCE_ROBOT_FILE = Path(__file__).resolve().parents[1] / "configs" / "robot_reference.toml"


@dataclasses.dataclass(frozen=True)
class PlantConfig:
    """``[plant]``: the simulated robot, its reference geometry and its errors (SI units, q order)."""

    robot_file: str = field("", doc="the plant's reference robot TOML ([robot]), relative to the plant file; "
                                    "empty: configs/robot_reference.toml")
    L_error_m: float | Three = field(0.0, doc=f"true minus reference total scissor length L (m), {PER_SCISSOR}",
                                     check=_small_length)
    l0_error_m: float | Three = field(0.0, doc=f"true minus reference lowest link l0 (m), {PER_SCISSOR}",
                                      check=_small_length)
    lt_error_m: float | Three = field(0.0, doc="true minus reference plate-centre-to-ball-joint lt (m), one value "
                                               "or [apex 1, 2, 3]", check=_small_length)
    d_error_m: float | Three = field(0.0, doc="true minus reference base-centre-to-slide-intersection d (m), "
                                              f"{PER_SCISSOR}", check=_small_length)
    base_offset_m: Vec3x3 = field(_ZERO3x3, doc="offset of each scissor's slide intersection O_i, base frame (m), "
                                                "rows scissor 1, 2, 3", check=_small_offsets)
    slide_yaw_error_rad: float | Three = field(0.0, doc="turn of each scissor's slide lines about base z at O_i "
                                                        f"(rad), {PER_SCISSOR}", check=_small_angles)
    slide_pitch_error_rad: float | Three = field(0.0, doc="tilt of each scissor's slide plane about its x_i, outward "
                                                          f"side up (rad), {PER_SCISSOR}", check=_small_angles)
    slide_roll_error_rad: float | Three = field(0.0, doc="tilt of each scissor's slide plane about its outward u_i "
                                                         f"(rad), {PER_SCISSOR}", check=_small_angles)
    marker_offset_error_m: Vec3x3 = field(_ZERO3x3, doc="true minus reference marker offset from its ball "
                                                        "joint, plate frame (m), rows apex 1, 2, 3",
                                          check=_small_offsets)
    lead_error: Six = field((0.0,) * 6, doc="screw lead error per actuator: true/encoder travel - 1", check=_lead_ok)
    lead_reference_m: Six | None = field(
        None, doc="encoder slide position where the lead error is zero (default: the centre pose's q)")
    zero_offset_m: Six = field((0.0,) * 6, doc="true minus encoder slide position at the lead reference (m)",
                               check=_zero_offsets_ok)
    backlash_m: Six = field((0.0,) * 6, doc="dead band between motor and slide per actuator (m)",
                            check=_all_non_negative)
    payload_kg: float = field(11.34, doc="payload on the plate (kg)", check=non_negative)
    sag_at_ref_m: float = field(0.0, doc="drop of the plate at the reference height and payload (m)",
                                check=non_negative)
    sag_ref_height_m: float = field(1.17316, doc="height at which sag_at_ref_m is measured (m)", check=positive)
    sag_ref_payload_kg: float = field(11.34, doc="payload at which sag_at_ref_m is measured (kg)", check=positive)
    sag_exponent: float = field(1.0, doc="sag grows as (z / sag_ref_height_m) ** sag_exponent", check=non_negative)
    lateral_compliance: tuple[float, float] = field(
        (0.0, 0.0), doc="fraction of a lateral (x, y) offset from the base centre the loaded plate falls "
                        "short by, at sag_ref_payload_kg", check=lambda v: None if all(0 <= x < 0.5 for x in v)
        else "must be fractions between 0 and 0.5")

    @classmethod
    def from_toml(cls, path: str | Path, section: str = "plant") -> "PlantConfig":
        """Load ``[plant]``; ``robot_file`` comes back resolved against the plant file's folder."""
        data = read_toml(path)
        if section not in data:
            raise ConfigError(f"plant file {str(path)!r} has no [{section}] table")
        cfg = from_mapping(cls, data[section], section)
        if cfg.robot_file:
            cfg = dataclasses.replace(cfg, robot_file=str((Path(path).parent / cfg.robot_file).resolve()))
        return cfg

    def robot(self) -> Geometry:
        """The plant's reference robot (before its errors)."""
        return Geometry.from_toml(self.robot_file or REFERENCE_ROBOT_FILE)

    def true_geometry(self, model: Geometry) -> Geometry:
        """The plant's real robot: ``model`` with these errors as its :class:`~tse_fb.geometry.ScissorErrors`
        (added to any the model already has) and marker offsets."""
        for name, nominal in (("L", model.L), ("l0", model.l0), ("lt", model.lt), ("d", model.d)):
            for i, e in enumerate(_per3(getattr(self, f"{name}_error_m"))):
                if nominal + e <= 0:
                    raise ConfigError(f"plant.{name}_error_m = {getattr(self, f'{name}_error_m')!r} makes the "
                                      f"perturbed geometry's {name} of scissor {i + 1} = {nominal + e:.6g} m, not > 0")
        e0 = model.scissors
        th = np.radians([0.0, 240.0, 120.0])  # scissor i points outward along theta_i (docs/kinematics.md)
        u = np.stack([np.cos(th), np.sin(th), np.zeros(3)], axis=1)
        apex_dir = np.array([[1.0, 0.0, 0.0], [-0.5, -np.sqrt(3) / 2, 0.0], [-0.5, np.sqrt(3) / 2, 0.0]])  # eq 4
        base = np.asarray(e0.base_offset_m) + np.asarray(_per3(self.d_error_m))[:, None] * u + np.asarray(
            self.base_offset_m)
        apex = np.asarray(e0.apex_offset_plate_m) + np.asarray(_per3(self.lt_error_m))[:, None] * apex_dir

        def plus(a, b):
            return tuple(float(x) for x in np.asarray(a, float) + np.asarray(_per3(b)))
        rows = lambda m: tuple(tuple(float(x) for x in r) for r in m)  # noqa: E731
        try:
            err = ScissorErrors(L_m=plus(e0.L_m, self.L_error_m), l0_m=plus(e0.l0_m, self.l0_error_m),
                                base_offset_m=rows(base), slide_yaw_rad=plus(e0.slide_yaw_rad, self.slide_yaw_error_rad),
                                slide_pitch_rad=plus(e0.slide_pitch_rad, self.slide_pitch_error_rad),
                                slide_roll_rad=plus(e0.slide_roll_rad, self.slide_roll_error_rad),
                                apex_offset_plate_m=rows(apex))
            return dataclasses.replace(model, scissors=err, marker_offsets_plate=rows(
                np.asarray(model.marker_offsets_plate) + np.asarray(self.marker_offset_error_m)))
        except (ValueError, ConfigError) as exc:
            raise ConfigError(f"plant: the perturbed geometry is not valid: {exc}") from None

    def deflect(self, pose) -> np.ndarray:
        """The loaded pose from the unloaded one (6,): sag in z, lateral compliance in x and y."""
        out = np.array(pose, dtype=float)
        load = self.payload_kg / self.sag_ref_payload_kg
        out[0] -= self.lateral_compliance[0] * load * out[0]
        out[1] -= self.lateral_compliance[1] * load * out[1]
        out[2] -= float(self.sag_m(out[2]))
        return out

    def undeflect(self, pose) -> np.ndarray:
        """An unloaded pose that :meth:`deflect` maps close to ``pose`` (a Newton guess)."""
        out = np.array(pose, dtype=float)
        load = self.payload_kg / self.sag_ref_payload_kg
        out[0] /= 1.0 - self.lateral_compliance[0] * load
        out[1] /= 1.0 - self.lateral_compliance[1] * load
        out[2] += float(self.sag_m(out[2]))
        return out

    def sag_m(self, z_m):
        """Downward sag of the plate (m) at height ``z_m`` (m), shape of ``z_m``."""
        z = np.maximum(np.asarray(z_m, dtype=float), 0.0)
        return (self.sag_at_ref_m * (self.payload_kg / self.sag_ref_payload_kg)
                * (z / self.sag_ref_height_m) ** self.sag_exponent)


@dataclasses.dataclass(frozen=True)
class Registration:
    """``[registration]`` of a plant file: how the simulated Motive's true base -> Motive differs from
    ``[motive_sim.base2motive]``. Motive sees a base point p as ``base2motive(R p + t)``."""

    rotation_deg: Three = field((0.0, 0.0, 0.0), doc="rotation of the base, x-y-z Euler angles as eq 1 (deg)")
    translation_m: Three = field((0.0, 0.0, 0.0), doc="shift of the base, base frame (m)")

    @classmethod
    def from_toml(cls, path: str | Path) -> "Registration":
        """The file's ``[registration]``, or no offset when it has none."""
        data = read_toml(path)
        return from_mapping(cls, data["registration"], "registration") if "registration" in data else cls()

    def transform(self) -> RigidTransform:
        R = matrix_from_euler_xyz(np.radians(self.rotation_deg))
        return RigidTransform(tuple(map(tuple, R.tolist())), tuple(float(x) for x in self.translation_m))


DEFAULT_PLANT_FILE = Path(__file__).resolve().parents[1] / "configs" / "plant_default.toml"


class Plant:
    """The simulated TSE: motor-side slide positions in, true pose and markers out.

    Parameters
    ----------
    config : PlantConfig
        The plant's reference robot (``config.robot()``) and its deviations from it.
    q_motor0_m : array_like, shape (6,), optional
        Motor-side (encoder) slide positions at start, default the reference robot's centre-pose q;
        the nuts sit in the middle of their backlash.
    """

    def __init__(self, config: PlantConfig, q_motor0_m=None):
        self.config = config
        self.robot = config.robot()
        self.actuators = a = self.robot.actuators
        self._zero_counts = np.asarray(a.zero_counts, float)
        self._m_per_count = np.asarray(a.direction, float) / np.asarray(a.counts_per_m, float)
        centre_q = kinematics.inverse(np.asarray(CENTRE_POSE), self.robot)
        self.geometry: Geometry = config.true_geometry(self.robot)  # solved by the model's own kernels
        q0 = centre_q if q_motor0_m is None else np.asarray(q_motor0_m, dtype=float).reshape(6)
        self.q_motor0_m = q0
        ref = config.lead_reference_m
        self.lead_reference_m = centre_q if ref is None else np.asarray(ref)
        self.lead = np.asarray(config.lead_error, dtype=float)
        self.zero_offset = np.asarray(config.zero_offset_m, dtype=float)
        self.half_backlash = 0.5 * np.asarray(config.backlash_m, dtype=float)
        self._nut = q0.copy()  # load side of each backlash dead band, encoder scale
        self.pose = np.asarray(CENTRE_POSE, dtype=float)
        self.failures = 0
        self.last_error = ""
        self.pose = self._solve(self.true_slides(q0), np.asarray(CENTRE_POSE, dtype=float))

    def slides_from_counts(self, counts) -> np.ndarray:
        """Encoder-scale slide positions (m, (..., 6)) from motor encoder counts, by the plant robot's actuators."""
        return (np.asarray(counts, dtype=float) - self._zero_counts) * self._m_per_count

    def counts_from_slides(self, q_m) -> np.ndarray:
        """Motor encoder counts (int64) of encoder-scale slide positions (m), the inverse of slides_from_counts."""
        return np.rint(self._zero_counts + np.asarray(q_m, float) / self._m_per_count).astype(np.int64)

    def true_slides(self, nut_m) -> np.ndarray:
        """True slide displacements (m) from the load-side encoder-scale positions (lead and zero errors)."""
        ref = self.lead_reference_m
        return ref + (np.asarray(nut_m) - ref) * (1.0 + self.lead) + self.zero_offset

    def _solve(self, s_true, guess) -> np.ndarray:
        unloaded = kinematics.forward(s_true, self.geometry, guess=guess)
        return self.config.deflect(unloaded)

    def markers(self, pose) -> np.ndarray:
        """The true markers (..., 3, 3), base frame (m), of true poses (..., 6)."""
        return kinematics.markers(pose, self.geometry)

    def update(self, q_motor_m):
        """Advance to new motor-side slide positions; returns (pose (6,), q_true (6,), markers (3, 3)).

        A slide vector the true robot cannot take (outside its workspace) keeps the
        last pose and counts a failure in ``failures``/``last_error``.
        """
        m = np.asarray(q_motor_m, dtype=float).reshape(6)
        # backlash: the nut moves only when the motor pushes it at one end of the dead band
        self._nut = np.clip(self._nut, m - self.half_backlash, m + self.half_backlash)
        s_true = self.true_slides(self._nut)
        guess = self.config.undeflect(self.pose)
        try:
            self.pose = self._solve(s_true, guess)
        except kinematics.WorkspaceError as exc:
            self.failures += 1
            self.last_error = str(exc)
            if self.failures <= 10:
                log.warning("plant: true slides outside the true workspace, pose held: %s", exc)
        return self.pose.copy(), s_true, self.markers(self.pose)


__all__ = ["Plant", "PlantConfig", "Registration", "DEFAULT_PLANT_FILE", "REFERENCE_ROBOT_FILE"]
