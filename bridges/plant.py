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
  ball joints) and d (base slide intersections) differ from the model's;
* sag of the structure under the payload, growing with height:
  ``sag = sag_at_ref_m * (payload_kg / sag_ref_payload_kg) * (z / sag_ref_height_m) ** sag_exponent``,
  a drop of the plate in z; and a lateral compliance: the loaded plate falls short
  of an x or y offset from the base centre by a fraction (``lateral_compliance``,
  different in x and y because scissor 1 lies in the x-z plane: stiff in its
  plane, soft out of it).

The true pose is the forward kinematics (:func:`tse_fb.kinematics.forward`,
eq 13 and 17) of the true slides on the perturbed geometry, lowered by the sag;
the true markers are :func:`tse_fb.kinematics.markers` of that pose. The shipped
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
from tse_fb.geometry import CENTRE_POSE, Geometry

log = logging.getLogger(__name__)

Six = tuple[float, float, float, float, float, float]


def _lead_ok(v) -> str | None:
    return None if all(-0.2 < x < 0.2 for x in v) else "must be fractions between -0.2 and 0.2"


def _all_non_negative(v) -> str | None:
    return None if all(x >= 0 for x in v) else "must be >= 0 for every actuator"


def _small_length(v) -> str | None:
    return None if abs(v) < 0.05 else "must be smaller than 0.05 m in magnitude"


def _zero_offsets_ok(v) -> str | None:
    return None if all(abs(x) < 0.01 for x in v) else "must each be smaller than 0.01 m in magnitude"


@dataclasses.dataclass(frozen=True)
class PlantConfig:
    """``[plant]``: how the simulated robot differs from its model (SI units, q order)."""

    L_error_m: float = field(0.0, doc="true minus model total scissor length L (m)", check=_small_length)
    l0_error_m: float = field(0.0, doc="true minus model lowest link l0 (m)", check=_small_length)
    lt_error_m: float = field(0.0, doc="true minus model plate-centre-to-ball-joint lt (m)", check=_small_length)
    d_error_m: float = field(0.0, doc="true minus model base-centre-to-slide-intersection d (m)", check=_small_length)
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
        data = read_toml(path)
        if section not in data:
            raise ConfigError(f"plant file {str(path)!r} has no [{section}] table")
        return from_mapping(cls, data[section], section)

    def true_geometry(self, model: Geometry) -> Geometry:
        """The plant's real geometry: the model's with the link and joint errors added."""
        for name in ("L", "l0", "lt", "d"):
            error = getattr(self, f"{name}_error_m")
            if getattr(model, name) + error <= 0:
                raise ConfigError(f"plant.{name}_error_m = {error!r} makes the perturbed geometry's {name} "
                                  f"= {getattr(model, name) + error:.6g} m, not > 0")
        try:
            return dataclasses.replace(model, L=model.L + self.L_error_m, l0=model.l0 + self.l0_error_m,
                                       lt=model.lt + self.lt_error_m, d=model.d + self.d_error_m)
        except ValueError as exc:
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


DEFAULT_PLANT_FILE = Path(__file__).resolve().parents[1] / "configs" / "plant_default.toml"


class Plant:
    """The simulated TSE: motor-side slide positions in, true pose and markers out.

    Parameters
    ----------
    model : Geometry
        The robot model the controller uses (nominal geometry).
    config : PlantConfig
        The deviations of the real robot from ``model``.
    q_motor0_m : array_like, shape (6,)
        Motor-side (encoder) slide positions at start; the nuts sit in the middle of their backlash.
    """

    def __init__(self, model: Geometry, config: PlantConfig, q_motor0_m):
        self.model = model
        self.config = config
        self.geometry = config.true_geometry(model)
        q0 = np.asarray(q_motor0_m, dtype=float).reshape(6)
        ref = config.lead_reference_m
        self.lead_reference_m = kinematics.inverse(np.asarray(CENTRE_POSE), model) if ref is None else np.asarray(ref)
        self.lead = np.asarray(config.lead_error, dtype=float)
        self.zero_offset = np.asarray(config.zero_offset_m, dtype=float)
        self.half_backlash = 0.5 * np.asarray(config.backlash_m, dtype=float)
        self._nut = q0.copy()  # load side of each backlash dead band, encoder scale
        self.pose = np.asarray(CENTRE_POSE, dtype=float)
        self.failures = 0
        self.last_error = ""
        self.pose = self._solve(self.true_slides(q0), np.asarray(CENTRE_POSE, dtype=float))

    def true_slides(self, nut_m) -> np.ndarray:
        """True slide displacements (m) from the load-side encoder-scale positions (lead and zero errors)."""
        ref = self.lead_reference_m
        return ref + (np.asarray(nut_m) - ref) * (1.0 + self.lead) + self.zero_offset

    def _solve(self, s_true, guess) -> np.ndarray:
        unloaded = kinematics.forward(s_true, self.geometry, guess=guess)
        return self.config.deflect(unloaded)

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
        return self.pose.copy(), s_true, kinematics.markers(self.pose, self.geometry)


__all__ = ["Plant", "PlantConfig", "DEFAULT_PLANT_FILE"]
