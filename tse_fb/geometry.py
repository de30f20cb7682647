"""The robot's geometry: an immutable, typed record, loaded from and written to TOML.

Lengths in metres, angles in radians inside the code. The TOML file carries the
two hard-stop angles in degrees (``alpha_min_deg``), the only edge unit here.
Symbols follow the paper: L (eq 7), l0 (lowest link), lt (eq 4), and d, the
distance from the base centre to each scissor's slide intersection O_i (the
paper's Δγ of eq 24; see docs/kinematics.md, "Scissor frames"). These are
shared by the three scissors; a measured (calibrated) robot adds each
scissor's own deviations in ``[robot.scissors]`` (:class:`ScissorErrors`),
all zero for the symmetric robot, so a file without that table loads as before.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from .config import ConfigError, dumps_toml, field, from_mapping, positive, read_toml, to_mapping

# Reference values (docs/kinematics.md, "Reference geometry").
_L = 1.651
_PLATE_MARKERS = ((0.0, 0.0, 0.012),) * 3


def _six_nonzero(v) -> str | None:
    return None if all(x != 0 for x in v) else "must have no zero entry"


def _direction(v) -> str | None:
    return None if all(x in (-1, 1) for x in v) else "must be +1 or -1 for each actuator"


@dataclasses.dataclass(frozen=True)
class Actuators:
    """How the six slides map to drive encoder counts, in q order (sA1, sB1, ..., sB3)."""

    node_ids: tuple[int, int, int, int, int, int] = field(
        (1, 2, 3, 4, 5, 6), doc="CANopen node id of each actuator's drive")
    counts_per_m: tuple[float, float, float, float, float, float] = field(
        (1.6e6,) * 6, doc="encoder counts per metre of slide (5 mm lead, 8000 counts/rev)", check=_six_nonzero)
    zero_counts: tuple[int, int, int, int, int, int] = field(
        (0,) * 6, doc="encoder count at slide displacement s = 0")
    direction: tuple[int, int, int, int, int, int] = field(
        (1,) * 6, doc="+1 if counts grow with s, -1 if the drive counts the other way", check=_direction)
    max_speed_m_s: float = field(0.02, doc="slide speed limit enforced by the drive process", check=positive)


Vec3 = tuple[float, float, float]
Three = tuple[float, float, float]


def _small_lengths(v) -> str | None:
    flat = [x for row in v for x in (row if isinstance(row, tuple) else (row,))]
    return None if all(abs(x) < 0.05 for x in flat) else "must each be smaller than 0.05 m in magnitude"


def _small_angles(v) -> str | None:
    return None if all(abs(x) < 0.1 for x in v) else "must each be smaller than 0.1 rad in magnitude"


@dataclasses.dataclass(frozen=True)
class ScissorErrors:
    """Each scissor's deviation from the shared, symmetric geometry (SI units, scissor 1, 2, 3).

    What a calibration measures: the true values of scissor i are ``L + L_m[i]``,
    ``l0 + l0_m[i]``, its slide intersection ``O_i = d u_i + base_offset_m[i]``
    (base frame), its slide lines turned by ``slide_yaw_rad[i]`` about z about O_i, their
    plane tilted by ``slide_pitch_rad[i]`` about the scissor's x_i (outward side up) and by
    ``slide_roll_rad[i]`` about its outward u_i, and its apex ball joint at the eq 4 point plus
    ``apex_offset_plate_m[i]`` (plate frame).
    """

    L_m: Three = field((0.0,) * 3, doc="total scissor length L of each scissor minus the shared L (m)",
                       check=_small_lengths)
    l0_m: Three = field((0.0,) * 3, doc="lowest link l0 of each scissor minus the shared l0 (m)",
                        check=_small_lengths)
    base_offset_m: tuple[Vec3, Vec3, Vec3] = field(
        ((0.0, 0.0, 0.0),) * 3, doc="slide intersection O_i minus its nominal d u_i, base frame (m)",
        check=_small_lengths)
    slide_yaw_rad: Three = field((0.0,) * 3, doc="slide lines of each scissor turned about z at O_i (rad)",
                                 check=_small_angles)
    slide_pitch_rad: Three = field((0.0,) * 3, doc="slide plane of each scissor tilted about its x_i, outward "
                                                   "side up (rad)", check=_small_angles)
    slide_roll_rad: Three = field((0.0,) * 3, doc="slide plane of each scissor tilted about its outward u_i (rad)",
                                  check=_small_angles)
    apex_offset_plate_m: tuple[Vec3, Vec3, Vec3] = field(
        ((0.0, 0.0, 0.0),) * 3, doc="apex ball joint minus its eq 4 position, plate frame (m)",
        check=_small_lengths)

    @property
    def zero(self) -> bool:
        """True for the symmetric robot (every deviation zero)."""
        return self == ScissorErrors()


@dataclasses.dataclass(frozen=True)
class Geometry:
    """The Triple Scissor Extender's kinematic parameters and limits (SI units)."""

    L: float = field(doc="total scissor length, eq 7 (m)", check=positive)
    l0: float = field(doc="lowest link length, eq 5 (m)", check=positive)
    lt: float = field(doc="top-plate centre to each apex ball joint, eq 4 (m)", check=positive)
    d: float = field(doc="base centre to each scissor's slide intersection O_i (m)", check=positive)
    alpha_min: float = field(doc="lower hard stop of the scissor angle alpha (rad)")
    alpha_max: float = field(doc="upper hard stop of alpha, below the singular pi/2 (rad)")
    slide_min: float = field(doc="smallest slide displacement s (m)")
    slide_max: float = field(doc="largest slide displacement s (m)")
    payload_kg: float = field(11.34, doc="design payload on the plate (kg)")
    marker_offsets_plate: tuple[tuple[float, float, float], tuple[float, float, float],
                                tuple[float, float, float]] = field(
        _PLATE_MARKERS, doc="offset of each apex marker from its ball joint, plate frame (m)")
    actuators: Actuators = field(default_factory=Actuators, doc="drive and encoder mapping")
    scissors: ScissorErrors = field(default_factory=ScissorErrors,
                                    doc="each scissor's deviation from the shared values (a calibration's result)")

    def __post_init__(self):
        if not 0 < self.alpha_min < self.alpha_max < math.pi / 2:
            raise ValueError(f"alpha limits must satisfy 0 < alpha_min < alpha_max < 90 deg, got "
                             f"{math.degrees(self.alpha_min):.3f} .. {math.degrees(self.alpha_max):.3f} deg")
        if not self.slide_min < self.slide_max:
            raise ValueError(f"slide_min must be < slide_max, got {self.slide_min} .. {self.slide_max}")
        for i in range(3):
            L, l0 = self.scissor_L(i), self.scissor_l0(i)
            if not 0 < l0 < L:
                which = "" if self.scissors.zero else f" for scissor {i + 1}"
                raise ValueError(f"l0 must be < L{which}, got l0 = {l0}, L = {L}")

    def scissor_L(self, i: int) -> float:
        """Scissor i's (0, 1, 2) total length L (m)."""
        return self.L + self.scissors.L_m[i]

    def scissor_l0(self, i: int) -> float:
        """Scissor i's (0, 1, 2) lowest link l0 (m)."""
        return self.l0 + self.scissors.l0_m[i]

    @property
    def c(self) -> float:
        """The paper's constant c of eq 17 and 24: (1 - (L/l0)^2) / 4."""
        return (1.0 - (self.L / self.l0) ** 2) / 4.0

    @classmethod
    def reference(cls) -> "Geometry":
        """The reference robot of docs/kinematics.md (inferred from the paper's figures)."""
        return cls(L=_L, l0=0.0247 * _L, lt=0.100, d=0.300,
                   alpha_min=math.radians(13.5), alpha_max=math.radians(81.5),
                   slide_min=0.004, slide_max=0.0475)

    # --- TOML ---------------------------------------------------------------
    @classmethod
    def from_mapping(cls, table: dict, where: str = "robot") -> "Geometry":
        table = dict(table)
        for name in ("alpha_min", "alpha_max"):
            if name in table:
                raise ConfigError(f"{where}.{name} = {table[name]!r}: give {name}_deg in degrees")
            key = f"{name}_deg"
            if key not in table:
                raise ConfigError(f"missing key {where}.{key} (hard stop of alpha, degrees)")
            deg = table.pop(key)
            if isinstance(deg, bool) or not isinstance(deg, (int, float)) or not math.isfinite(deg):
                raise ConfigError(f"{where}.{key} must be a finite number, got {deg!r}")
            table[name] = math.radians(deg)
        return from_mapping(cls, table, where)

    @classmethod
    def from_toml(cls, path: str | Path, section: str = "robot") -> "Geometry":
        """Load ``[robot]`` (or ``section``) of a TOML file."""
        data = read_toml(path)
        if section not in data:
            raise ConfigError(f"config file {str(path)!r} has no [{section}] table")
        return cls.from_mapping(data[section], section)

    def to_mapping(self) -> dict:
        table = to_mapping(self)
        if self.scissors.zero:  # the symmetric robot's file stays as it was
            del table["scissors"]
        table["alpha_min_deg"] = math.degrees(table.pop("alpha_min"))
        table["alpha_max_deg"] = math.degrees(table.pop("alpha_max"))
        return table

    def to_toml(self, path: str | Path | None = None, section: str = "robot") -> str:
        """Write the geometry as a ``[robot]`` table; returns the text."""
        text = dumps_toml({section: self.to_mapping()})
        if path is not None:
            Path(path).write_text(text)
        return text


CENTRE_POSE = (0.0, 0.0, 1.17316, 0.0, 0.0, 0.0)
"""The paper's central pose of the jog experiment (m, rad)."""
