"""Rigid transforms between the robot's base frame and Motive's frame.

Motive reports positions in its calibration frame, **Y up** by default (the
ground plane is x-z); the robot's base frame is **z up** (docs/kinematics.md). A
transform ``a2b`` maps a point given in frame a to frame b:
``p_b = R @ p_a + t``. The mocap bridge is configured with ``mocap2base``
(from the lab's calibration); the simulated Motive with its true ``base2motive``.
In simulation the two must be inverses of each other (the default ones are).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from tse_fb.config import field

# Motive's default Y-up frame seen from a z-up base: x stays, base z is Motive y, base y is Motive -z.
BASE2MOTIVE_Y_UP = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))
MOTIVE2BASE_Y_UP = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))

Mat3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def _proper_rotation(R) -> str | None:
    m = np.asarray(R, dtype=float)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        return "must be a finite 3x3 matrix (rows)"
    err = np.abs(m @ m.T - np.eye(3)).max()
    if err > 1e-6:
        return f"must be orthonormal (R R^T differs from I by {err:.2e})"
    if np.linalg.det(m) < 0:
        return "must be a proper rotation (det +1), not a reflection"
    return None


@dataclasses.dataclass(frozen=True)
class RigidTransform:
    """``p_to = rotation @ p_from + translation_m`` (rotation given as rows)."""

    rotation: Mat3 = field(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
                           doc="3x3 rotation matrix, rows; orthonormal, det +1", check=_proper_rotation)
    translation_m: tuple[float, float, float] = field((0.0, 0.0, 0.0), doc="translation (m), in the target frame")

    @property
    def R(self) -> np.ndarray:
        return np.asarray(self.rotation, dtype=float)

    @property
    def t(self) -> np.ndarray:
        return np.asarray(self.translation_m, dtype=float)

    def apply(self, points) -> np.ndarray:
        """Map points ``(..., 3)`` from the source frame to the target frame."""
        p = np.asarray(points, dtype=float)
        return p @ self.R.T + self.t

    def inverse(self) -> "RigidTransform":
        Rt = self.R.T
        return RigidTransform(tuple(map(tuple, Rt.tolist())), tuple((-Rt @ self.t).tolist()))

    def compose(self, first: "RigidTransform") -> "RigidTransform":
        """``self ∘ first``: apply ``first`` and then ``self``."""
        R = self.R @ first.R
        return RigidTransform(tuple(map(tuple, R.tolist())), tuple((self.R @ first.t + self.t).tolist()))

    def fast(self):
        """A plain-Python point mapper (faster than numpy for a handful of points)."""
        (a, b, c), (d, e, f), (g, h, i) = self.rotation
        tx, ty, tz = self.translation_m

        def apply_one(p):
            x, y, z = p
            return (a * x + b * y + c * z + tx, d * x + e * y + f * z + ty, g * x + h * y + i * z + tz)
        return apply_one


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rx(roll) @ Ry(pitch) @ Rz(yaw) (eq 1; the project's pose convention)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rx @ ry @ rz


def quat_from_matrix(R) -> tuple[float, float, float, float]:
    """Unit quaternion (qx, qy, qz, qw) of a rotation matrix, qw >= 0 (NatNet's order)."""
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    q = np.asarray(q)
    q = q / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return tuple(float(x) for x in q)


def matrix_from_quat(q) -> np.ndarray:
    """Rotation matrix of a (qx, qy, qz, qw) quaternion."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
