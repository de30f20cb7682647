"""A TSE whose three scissors differ: each its own L, l0, slide lines, apex and marker.

:class:`~tse_fb.geometry.Geometry` and :mod:`tse_fb.kinematics` model three
identical scissors at 0, 240 and 120 deg. A built robot is not that symmetric.
:class:`ScissorGeometry` holds per scissor i the slide-line origin ``O_i``
(base frame), the unit directions ``a_i``, ``b_i`` of its A and B slide lines,
``L_i`` and ``l0_i``; per apex its ball joint in the plate frame; per marker
its offset from the ball joint. The constraints are the paper's eq 13 and 17
written without the scissor's local frame, with ``A = O + sA a``,
``B = O + sB b`` and ``w = |A - B|``::

    |C - A|^2 - |C - B|^2 = 0                       (eq 13: C equidistant from A and B)
    L^2 + c w^2 - |C - A|^2 = 0,  c = (1 - (L/l0)^2) / 4   (eq 17)

For the nominal geometry (:meth:`ScissorGeometry.from_geometry`) they are eq 13
and 17 of :mod:`tse_fb.kinematics` exactly, so :func:`forward` returns the pose
:func:`tse_fb.kinematics.forward` does. Plain numpy: the simulated plant and
calibration call it, not the control loop.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .frames import matrix_from_euler_xyz
from .geometry import CENTRE_POSE, Geometry
from .kinematics import WorkspaceError

__all__ = ["ScissorGeometry", "constraints", "apexes", "markers", "forward"]

_THETA = np.radians([0.0, 240.0, 120.0])   # scissor i points outward along theta_i (docs/kinematics.md)
_C30, _S30 = math.cos(math.radians(30.0)), 0.5


@dataclasses.dataclass(frozen=True)
class ScissorGeometry:
    """Per-scissor geometry (SI units, base frame unless stated); row i is scissor / apex i+1.

    Attributes
    ----------
    origin_m : ndarray, shape (3, 3)
        Slide-line intersection ``O_i`` of each scissor (m).
    dir_a, dir_b : ndarray, shape (3, 3)
        Unit direction of each scissor's A and B slide line.
    L_m, l0_m : ndarray, shape (3,)
        Total scissor length (eq 7) and lowest link (eq 5) per scissor (m).
    apex_plate_m : ndarray, shape (3, 3)
        Ball joint of apex i in the plate frame (m) (eq 4 for the nominal plate).
    marker_offsets_plate : ndarray, shape (3, 3)
        Offset of marker i from its ball joint, plate frame (m).
    """

    origin_m: np.ndarray
    dir_a: np.ndarray
    dir_b: np.ndarray
    L_m: np.ndarray
    l0_m: np.ndarray
    apex_plate_m: np.ndarray
    marker_offsets_plate: np.ndarray

    @classmethod
    def from_geometry(cls, geom: Geometry) -> "ScissorGeometry":
        """The symmetric robot of ``geom`` (docs/kinematics.md, "Scissor frames")."""
        u = np.stack([np.cos(_THETA), np.sin(_THETA), np.zeros(3)], axis=1)      # outward y_i
        x = np.stack([np.sin(_THETA), -np.cos(_THETA), np.zeros(3)], axis=1)     # local x_i
        s3 = math.sqrt(3.0) / 2.0
        apex = geom.lt * np.array([[1.0, 0.0, 0.0], [-0.5, -s3, 0.0], [-0.5, s3, 0.0]])
        return cls(origin_m=geom.d * u, dir_a=_C30 * x + _S30 * u, dir_b=-_C30 * x + _S30 * u,
                   L_m=np.full(3, geom.L), l0_m=np.full(3, geom.l0), apex_plate_m=apex,
                   marker_offsets_plate=np.asarray(geom.marker_offsets_plate, dtype=float).copy())


def _plate_points(p, offsets_plate):
    """Plate points (..., 3, 3) at poses p (..., 6): p[:3] + R(p[3:]) @ offsets_plate[i] (eq 1, 4)."""
    p = np.asarray(p, dtype=float)
    R = matrix_from_euler_xyz(p[..., 3:6])
    return p[..., None, :3] + np.einsum("...jk,ik->...ij", R, offsets_plate)


def apexes(p, sg: ScissorGeometry) -> np.ndarray:
    """Apex ball joints (..., 3, 3), base frame (m), at poses p (..., 6)."""
    return _plate_points(p, sg.apex_plate_m)


def markers(p, sg: ScissorGeometry) -> np.ndarray:
    """Markers (..., 3, 3), base frame (m): each apex plus R @ its marker offset."""
    return _plate_points(p, sg.apex_plate_m + sg.marker_offsets_plate)


def constraints(p, q, sg: ScissorGeometry) -> np.ndarray:
    """Residuals of eq 13 and 17 per scissor (..., 6), m^2, in q order (G1, G2 of scissor 1, ...)."""
    q = np.asarray(q, dtype=float)
    C = apexes(p, sg)                                            # (..., 3, 3)
    sA, sB = q[..., 0::2, None], q[..., 1::2, None]              # (..., 3, 1)
    A = sg.origin_m + sA * sg.dir_a
    B = sg.origin_m + sB * sg.dir_b
    ca2 = np.sum((C - A) ** 2, axis=-1)
    cb2 = np.sum((C - B) ** 2, axis=-1)
    w2 = np.sum((A - B) ** 2, axis=-1)
    c = (1.0 - (sg.L_m / sg.l0_m) ** 2) / 4.0
    out = np.empty(np.broadcast_shapes(ca2.shape) + (2,))
    out[..., 0] = ca2 - cb2                                      # eq 13
    out[..., 1] = sg.L_m ** 2 + c * w2 - ca2                     # eq 17
    return out.reshape(out.shape[:-2] + (6,))


FORWARD_TOL = 1e-12
"""Newton stops when the last step is below this (m, rad)."""
_FD_STEP = 1e-7


def forward(q, sg: ScissorGeometry, guess=None, max_iter: int = 40) -> np.ndarray:
    """The pose (6,) from one slide vector q (6,): Newton on the six constraints (eq 13, 17 x 3).

    The Jacobian is taken by forward differences (one batch of seven residuals per step).

    Raises
    ------
    WorkspaceError
        If q is not finite or Newton does not converge (no pose fits these slides).
    """
    q = np.asarray(q, dtype=float).reshape(6)
    if not np.all(np.isfinite(q)):
        raise WorkspaceError(f"q = {q.tolist()} is not finite", None, "finite")
    p = np.array(CENTRE_POSE if guess is None else guess, dtype=float).reshape(6)
    probe = np.eye(6) * _FD_STEP
    for it in range(max_iter):
        r = constraints(np.vstack([p, p + probe]), q, sg)        # (7, 6)
        J = (r[1:] - r[0]).T / _FD_STEP                          # dG/dp (6, 6)
        try:
            dp = np.linalg.solve(J, -r[0])
        except np.linalg.LinAlgError:
            break
        p = p + dp
        if not np.all(np.isfinite(p)):
            break
        if np.max(np.abs(dp)) <= FORWARD_TOL or (it > 2 and np.max(np.abs(dp)) <= 1e-10):
            return p
    raise WorkspaceError(f"no pose satisfies slides {np.round(q * 1e3, 6).tolist()} mm on this per-scissor "
                         f"geometry (Newton did not converge in {max_iter} iterations)", None, "convergence")
