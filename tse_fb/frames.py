"""Rotations, rigid transforms and the plate pose from its three markers: the project's one frames module.

Conventions (docs/kinematics.md):

* The pose ``p = (x, y, z, roll, pitch, yaw)`` has ``R = Rx(roll) @ Ry(pitch) @ Rz(yaw)``
  (eq 1): intrinsic x-y'-z'' Euler angles, pytransform3d's
  ``active_matrix_from_intrinsic_euler_xyz``, scipy's ``Rotation.from_euler("XYZ")``.
  Its columns are the plate axes n, t, b in the base frame.
* Quaternions are ``(qx, qy, qz, qw)``, NatNet's order (pytransform3d's is w first).
* A transform ``a2b`` maps a point given in frame a to frame b: ``p_b = R @ p_a + t``.
* Names say what they turn into what, pytransform3d's way: ``matrix_from_euler_xyz``,
  ``euler_xyz_from_matrix``, ``quat_from_matrix``, ``matrix_from_quat``, ``pose_from_markers``.

Motive reports positions in its calibration frame, **Y up** by default (the
ground plane is x-z); the robot's base frame is **z up**. The mocap bridge is
configured with ``mocap2base`` (from the lab's calibration); the simulated
Motive with its true ``base2motive``. In simulation the two must be inverses of
each other (the default ones are).

Functions take batches over leading axes (a single pose is the batch of shape
``()``), except the per-body quaternion helpers the simulated Motive calls one
at a time.
"""
from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np

from . import kinematics
from .config import field
from .geometry import Geometry

# Motive's default Y-up frame seen from a z-up base: x stays, base z is Motive y, base y is Motive -z.
BASE2MOTIVE_Y_UP = ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0))
MOTIVE2BASE_Y_UP = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))

Mat3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]

POSE_FROM_MARKERS_METHODS = ("triangle", "svd")


# --- rotations -----------------------------------------------------------------------------

def matrix_from_euler_xyz(e) -> np.ndarray:
    """R = Rx(e0) @ Ry(e1) @ Rz(e2) (eq 1 with e = (roll, pitch, yaw)).

    Parameters
    ----------
    e : array_like, shape (..., 3)
        Intrinsic x-y'-z'' Euler angles (rad).

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
    """
    e = np.asarray(e, dtype=float)
    if e.ndim == 0 or e.shape[-1] != 3:
        raise ValueError(f"euler angles must have shape (..., 3), got {e.shape}")
    if e.ndim == 1:  # one rotation, as the simulated Motive asks per truth sample: scalar math is 5x faster
        cr, cp, cy = math.cos(e[0]), math.cos(e[1]), math.cos(e[2])
        sr, sp, sy = math.sin(e[0]), math.sin(e[1]), math.sin(e[2])
        return np.array([[cp * cy, -cp * sy, sp],
                         [cr * sy + sr * sp * cy, cr * cy - sr * sp * sy, -sr * cp],
                         [sr * sy - cr * sp * cy, sr * cy + cr * sp * sy, cr * cp]])
    cr, cp, cy = np.cos(e[..., 0]), np.cos(e[..., 1]), np.cos(e[..., 2])
    sr, sp, sy = np.sin(e[..., 0]), np.sin(e[..., 1]), np.sin(e[..., 2])
    R = np.empty(e.shape[:-1] + (3, 3))
    R[..., 0, 0] = cp * cy
    R[..., 0, 1] = -cp * sy
    R[..., 0, 2] = sp
    R[..., 1, 0] = cr * sy + sr * sp * cy
    R[..., 1, 1] = cr * cy - sr * sp * sy
    R[..., 1, 2] = -sr * cp
    R[..., 2, 0] = sr * sy - cr * sp * cy
    R[..., 2, 1] = sr * cy + cr * sp * sy
    R[..., 2, 2] = cr * cp
    return R


def euler_xyz_from_matrix(R) -> np.ndarray:
    """The intrinsic x-y'-z'' Euler angles (roll, pitch, yaw) of R = Rx Ry Rz (eq 1).

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)
        Rotation matrices.

    Returns
    -------
    e : ndarray, shape (..., 3)
        rad; pitch in [-pi/2, pi/2], roll and yaw in (-pi, pi].
    """
    R = _matrices(R, "R")
    out = np.empty(R.shape[:-2] + (3,))
    out[..., 0] = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    out[..., 1] = np.arcsin(np.clip(R[..., 0, 2], -1.0, 1.0))
    out[..., 2] = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    return out


def quat_from_matrix(R) -> tuple[float, float, float, float]:
    """Unit quaternion (qx, qy, qz, qw) of one rotation matrix (3, 3), qw >= 0 (NatNet's order)."""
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
    """Rotation matrix (3, 3) of one (qx, qy, qz, qw) quaternion (normalised first)."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_from_point_pairs(points_from, points_to) -> np.ndarray:
    """The rotation R minimising sum_i |R a_i - b_i|^2 over centred point sets (Kabsch, by SVD).

    Parameters
    ----------
    points_from, points_to : array_like, shape (..., n, 3)
        Corresponding points a_i and b_i, each set already centred on its centroid.

    Returns
    -------
    R : ndarray, shape (..., 3, 3)
        A proper rotation (det +1), also when the best orthogonal fit is a reflection.
    """
    a = np.asarray(points_from, dtype=float)
    b = np.asarray(points_to, dtype=float)
    H = np.swapaxes(a, -1, -2) @ b
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    Ut = np.swapaxes(U, -1, -2)
    d = np.ones(H.shape[:-2] + (3,))
    d[..., 2] = np.sign(np.linalg.det(V @ Ut))
    return (V * d[..., None, :]) @ Ut


def _matrices(R, what: str) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"{what} must have shape (..., 3, 3), got {R.shape}")
    return R


# --- rigid transforms ----------------------------------------------------------------------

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


# --- the plate pose from its three markers ---------------------------------------------------

def markers_plate(geom: Geometry) -> np.ndarray:
    """The three apex markers in the plate frame (3, 3), m: eq 4 at zero pose plus the marker offsets
    (and each apex's own deviation, ``geom.scissors.apex_offset_plate_m``)."""
    s3 = math.sqrt(3.0) / 2.0
    lt = geom.lt
    apex = np.array([[lt, 0.0, 0.0], [-0.5 * lt, -s3 * lt, 0.0], [-0.5 * lt, s3 * lt, 0.0]])
    if not geom.scissors.zero:
        apex = apex + np.asarray(geom.scissors.apex_offset_plate_m, dtype=float)
    return apex + np.asarray(geom.marker_offsets_plate, dtype=float)


def pose_from_markers(markers_base, geom: Geometry, method: str = "triangle") -> np.ndarray:
    """Plate poses from the three apex markers by a least-squares rigid fit of :func:`markers_plate`.

    Both methods find the rotation and translation minimising the summed squared
    marker distances (Kabsch). ``"triangle"`` solves it in closed form for three
    points (the model's normal onto the measured one, then the 2-D Procrustes
    angle about it; numba, no allocation per frame): exact whenever the measured
    triangle keeps the model's orientation, as any real frame does. ``"svd"``
    is the general SVD solution, which also returns the best proper rotation
    for a mirrored triangle.

    Parameters
    ----------
    markers_base : array_like, shape (..., 3, 3)
        Marker positions, rows = markers C1..C3 (m), base frame.
    geom : Geometry
        The nominal geometry (its ``lt`` and marker offsets).
    method : {"triangle", "svd"}

    Returns
    -------
    p : ndarray, shape (..., 6)
        Poses (x, y, z, roll, pitch, yaw), m and rad, base frame, R = Rx Ry Rz (eq 1).
    """
    P = _matrices(markers_base, "markers_base")
    batch = P.shape[:-2]
    model = markers_plate(geom)
    mc = model.mean(axis=0)
    if method == "triangle":
        flat = np.ascontiguousarray(P.reshape(-1, 3, 3))
        A = np.concatenate([model - mc, mc[None]])  # rows 0-2: centred model, row 3: its centroid
        out = np.empty((len(flat), 6))
        if len(flat) >= _PARALLEL_MIN_BATCH:
            _fit_triangles_par(flat, A, out)
        elif len(flat):
            _fit_triangles(flat, A, out, 0, len(flat))  # a few poses: no thread start-up (ms on a busy machine)
        return out.reshape(batch + (6,))
    if method == "svd":
        pc = P.mean(axis=-2)
        R = matrix_from_point_pairs(model - mc, P - pc[..., None, :])
        out = np.empty(batch + (6,))
        out[..., :3] = pc - R @ mc  # the plate centre is the model origin
        out[..., 3:] = euler_xyz_from_matrix(R)
        return out
    raise ValueError(f"pose_from_markers: method = {method!r} is not one of {', '.join(POSE_FROM_MARKERS_METHODS)}")


def fit_pose(markers_base, p_start, geom: Geometry, iterations: int = 10,
             tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The poses whose markers (:func:`tse_fb.kinematics.markers`) best match the measured ones, by Gauss-Newton.

    The same least-squares problem as :func:`pose_from_markers`, solved
    iteratively from a start, and with the fit's information matrix: what the
    pose filter's acquisition needs.

    Parameters
    ----------
    markers_base : array_like, shape (..., 3, 3)
        Marker positions, rows = markers C1..C3 (m), base frame.
    p_start : array_like, shape (..., 6)
        Starting poses (m, rad), e.g. the model's pose; broadcast against the markers' batch.
    geom : Geometry
    iterations, tol
        At most ``iterations`` steps per pose; a pose stops once its step is below ``tol`` (m, rad).

    Returns
    -------
    p : ndarray, shape (..., 6)
        Fitted poses (m, rad, base frame).
    info_inv : ndarray, shape (..., 6, 6)
        ``(J' J)^-1`` at the fit; times the marker variance it is the pose's covariance.
    ss : ndarray, shape (...)
        Residual sum of squares (m^2); with 9 coordinates and 6 unknowns it has 3 degrees of freedom.
    """
    z = _matrices(markers_base, "markers_base")
    batch = z.shape[:-2]
    Z = z.reshape(-1, 9)
    p = np.array(np.broadcast_to(np.asarray(p_start, dtype=float), batch + (6,))).reshape(-1, 6)
    active = np.arange(len(p))
    for _ in range(iterations):
        if not active.size:
            break
        r, J = _residual_jacobian(Z[active], p[active], geom)
        Jt = np.swapaxes(J, -1, -2)
        dp = np.linalg.solve(Jt @ J, Jt @ r[..., None])[..., 0]
        p[active] += dp
        active = active[~(np.abs(dp).max(axis=-1) < tol)]
    r, J = _residual_jacobian(Z, p, geom)
    info_inv = np.linalg.inv(np.swapaxes(J, -1, -2) @ J)
    ss = np.einsum("ni,ni->n", r, r)
    return p.reshape(batch + (6,)), info_inv.reshape(batch + (6, 6)), ss.reshape(batch)[()]


def _residual_jacobian(Z, p, geom):
    """Marker residuals (n, 9) and their Jacobian d(markers)/dp (n, 9, 6) at poses p (n, 6)."""
    r = Z - kinematics.markers(p, geom).reshape(-1, 9)
    J = kinematics.markers_jacobian(p, geom).reshape(-1, 9, 6)
    return r, J


@numba.njit(cache=True)
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@numba.njit(cache=True)
def _fit_triangles(P, A, out, start, stop):
    """Rigid fit of a model triangle A (rows 0-2 centred, plate frame; row 3 its centroid) onto each P[k]: poses.

    Three points are coplanar, so the least-squares rotation (Kabsch) takes the
    model's normal onto the measured one and then turns about it by the 2-D
    Procrustes angle (exact when the measured triangle keeps the model's
    orientation, as any real frame does). Written out in scalars: no
    allocation per frame.
    """
    x0, y0, z0 = _cross(A[1, 0] - A[0, 0], A[1, 1] - A[0, 1], A[1, 2] - A[0, 2],
                        A[2, 0] - A[0, 0], A[2, 1] - A[0, 1], A[2, 2] - A[0, 2])
    nn = np.sqrt(x0 * x0 + y0 * y0 + z0 * z0)
    na0, na1, na2 = x0 / nn, y0 / nn, z0 / nn
    for k in range(start, stop):
        c0 = (P[k, 0, 0] + P[k, 1, 0] + P[k, 2, 0]) / 3.0
        c1 = (P[k, 0, 1] + P[k, 1, 1] + P[k, 2, 1]) / 3.0
        c2 = (P[k, 0, 2] + P[k, 1, 2] + P[k, 2, 2]) / 3.0
        B = np.empty((3, 3))
        for i in range(3):
            B[i, 0] = P[k, i, 0] - c0
            B[i, 1] = P[k, i, 1] - c1
            B[i, 2] = P[k, i, 2] - c2
        x, y, z = _cross(B[1, 0] - B[0, 0], B[1, 1] - B[0, 1], B[1, 2] - B[0, 2],
                         B[2, 0] - B[0, 0], B[2, 1] - B[0, 1], B[2, 2] - B[0, 2])
        nn = np.sqrt(x * x + y * y + z * z)
        nb0, nb1, nb2 = x / nn, y / nn, z / nn
        # R1 = I + [v]x + [v]x^2 / (1 + cos): the shortest rotation taking na to nb (Rodrigues)
        v0, v1, v2 = _cross(na0, na1, na2, nb0, nb1, nb2)
        f = 1.0 / (1.0 + na0 * nb0 + na1 * nb1 + na2 * nb2)
        R1 = np.empty((3, 3))
        R1[0, 0] = 1.0 - f * (v1 * v1 + v2 * v2)
        R1[1, 1] = 1.0 - f * (v0 * v0 + v2 * v2)
        R1[2, 2] = 1.0 - f * (v0 * v0 + v1 * v1)
        R1[0, 1] = -v2 + f * v0 * v1
        R1[1, 0] = v2 + f * v0 * v1
        R1[0, 2] = v1 + f * v0 * v2
        R1[2, 0] = -v1 + f * v0 * v2
        R1[1, 2] = -v0 + f * v1 * v2
        R1[2, 1] = v0 + f * v1 * v2
        # the angle about nb that best aligns R1 A with B
        sn = 0.0
        cs = 0.0
        for i in range(3):
            a0 = R1[0, 0] * A[i, 0] + R1[0, 1] * A[i, 1] + R1[0, 2] * A[i, 2]
            a1 = R1[1, 0] * A[i, 0] + R1[1, 1] * A[i, 1] + R1[1, 2] * A[i, 2]
            a2 = R1[2, 0] * A[i, 0] + R1[2, 1] * A[i, 1] + R1[2, 2] * A[i, 2]
            w0, w1, w2 = _cross(a0, a1, a2, B[i, 0], B[i, 1], B[i, 2])
            sn += nb0 * w0 + nb1 * w1 + nb2 * w2
            cs += a0 * B[i, 0] + a1 * B[i, 1] + a2 * B[i, 2]
        th = np.arctan2(sn, cs)
        st, ct = np.sin(th), np.cos(th)
        # R2 = cos I + sin [n]x + (1 - cos) n n^T; R = R2 R1
        n = (nb0, nb1, nb2)
        R2 = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                R2[i, j] = (1.0 - ct) * n[i] * n[j] + (ct if i == j else 0.0)
        R2[0, 1] -= st * nb2
        R2[1, 0] += st * nb2
        R2[0, 2] += st * nb1
        R2[2, 0] -= st * nb1
        R2[1, 2] -= st * nb0
        R2[2, 1] += st * nb0
        R = R2 @ R1
        # euler_xyz_from_matrix, in scalars (R = Rx Ry Rz, eq 1)
        out[k, 3] = np.arctan2(-R[1, 2], R[2, 2])                 # roll
        out[k, 4] = np.arcsin(min(1.0, max(-1.0, R[0, 2])))       # pitch
        out[k, 5] = np.arctan2(-R[0, 1], R[0, 0])                 # yaw
        # the plate centre is the model origin: marker centroid = R (model centroid) + centre
        out[k, 0] = c0 - (R[0, 0] * A[3, 0] + R[0, 1] * A[3, 1] + R[0, 2] * A[3, 2])
        out[k, 1] = c1 - (R[1, 0] * A[3, 0] + R[1, 1] * A[3, 1] + R[1, 2] * A[3, 2])
        out[k, 2] = c2 - (R[2, 0] * A[3, 0] + R[2, 1] * A[3, 1] + R[2, 2] * A[3, 2])


_PARALLEL_MIN_BATCH = 4096
_CHUNKS = 64


@numba.njit(parallel=True, cache=True)
def _fit_triangles_par(P, A, out):
    """:func:`_fit_triangles` of a large batch, in chunks on all cores."""
    n = P.shape[0]
    chunk = (n + _CHUNKS - 1) // _CHUNKS
    for t in numba.prange(_CHUNKS):
        _fit_triangles(P, A, out, min(n, t * chunk), min(n, (t + 1) * chunk))


class PlateFit:
    """:func:`pose_from_markers` (``"triangle"``) of one frame for one geometry, the model triangle computed
    once: the per-frame fit of a filter, without the batch set-up (a few us instead of ~100).

    ``PlateFit(geom)(markers_base)`` with markers (3, 3) (m, base frame) returns the pose (6,).
    """

    def __init__(self, geom: Geometry):
        model = markers_plate(geom)
        mc = model.mean(axis=0)
        self._A = np.concatenate([model - mc, mc[None]])
        self._out = np.empty((1, 6))

    def __call__(self, markers_base) -> np.ndarray:
        P = np.ascontiguousarray(markers_base, dtype=float).reshape(1, 3, 3)
        _fit_triangles(P, self._A, self._out, 0, 1)
        return self._out[0].copy()


__all__ = ["BASE2MOTIVE_Y_UP", "MOTIVE2BASE_Y_UP", "Mat3", "POSE_FROM_MARKERS_METHODS", "PlateFit", "RigidTransform",
           "euler_xyz_from_matrix", "fit_pose", "markers_plate", "matrix_from_euler_xyz", "matrix_from_point_pairs",
           "matrix_from_quat", "pose_from_markers", "quat_from_matrix"]
