"""Process and measurement models of the pose filter (:mod:`estimators.pose_filter`).

State
-----
``delta`` (6,): the model error ``p_true - forward(q_encoder)`` of the plate
pose (x, y, z in m, roll, pitch, yaw in rad, base frame), i.e. everything the
nominal kinematics (paper eq 4-17, solved forward) gets wrong: geometry errors
(L, l0, lt, d), lead and zero errors of the ballscrews, sag under the payload.
The pose estimate is ``forward(q_now) + delta``. Angles add componentwise,
which is exact to first order for the small angles the TSE reaches about its
level pose (|rotation| of a few degrees).

Process model
-------------
A random walk, ``delta(t2) = delta(t1) + w``, ``w ~ N(0, Q)``, with Q diagonal
and growing with elapsed time and with slide travel (the model error depends
on the configuration, so it changes when the robot moves and hardly when it
stands still)::

    Q_xyz = (drift_m**2   * dt + motion_m**2   * ds) * I3
    Q_rpy = (drift_rad**2 * dt + motion_rad**2 * ds) * I3

with ``dt`` the elapsed time (s) and ``ds`` the slide path ``sum |dq|`` (m,
Euclidean norm over the six slides) between t1 and t2. Variances add along the
path, so the result does not depend on how finely the motion is sampled. Slide
path rather than pose path keeps the drive-state callback free of kinematics;
the slide-to-plate amplification (about 14 vertically, 2.7 laterally at the
centre pose, KINEMATICS.md) is folded into ``motion_m``.

Measurement model
-----------------
The nine marker coordinates (base frame, m) of a frame captured at ``t_c``::

    z = markers(forward(q(t_c)) + delta) + v,   v ~ N(0, sigma_m**2 * I)

``markers`` is apexes (eq 4) plus the rotated marker offsets; only the rows of
valid markers enter (3 per marker). Its Jacobian with respect to ``delta`` is
``markers_jacobian`` at ``forward(q(t_c)) + delta`` (the pose offset enters
additively). One marker (``X + R r``) constrains translation and rotation
jointly, so the plate centre is known only as well as the rotation is; two
markers leave the rotation about the line through them unseen. The update
needs no special case for either: the Jacobian has only the seen markers'
rows, and the covariance carries what is not observed.
"""
from __future__ import annotations

import numpy as np

from tse_fb import kinematics


def process_noise(dt_s: float, path_m: float, drift_m: float, drift_rad: float,
                  motion_m: float, motion_rad: float) -> np.ndarray:
    """Process noise covariance Q (6, 6) of ``delta`` over ``dt_s`` seconds and ``path_m`` metres of slide travel.

    Parameters
    ----------
    dt_s : float
        Elapsed time (s), clipped at 0.
    path_m : float
        Slide path ``sum |dq|`` (m), clipped at 0.
    drift_m, drift_rad : float
        Random-walk density in time: m / sqrt(s) (x, y, z) and rad / sqrt(s) (roll, pitch, yaw).
    motion_m, motion_rad : float
        Random-walk density in slide travel: m / sqrt(m) and rad / sqrt(m).
    """
    vt, vr = process_variances(dt_s, path_m, drift_m, drift_rad, motion_m, motion_rad)
    return np.diag([vt, vt, vt, vr, vr, vr])


def process_variances(dt_s: float, path_m: float, drift_m: float, drift_rad: float,
                      motion_m: float, motion_rad: float) -> tuple[float, float]:
    """The two diagonal entries (translation m^2, rotation rad^2) of :func:`process_noise`."""
    dt_s = max(dt_s, 0.0)
    path_m = max(path_m, 0.0)
    return (drift_m * drift_m * dt_s + motion_m * motion_m * path_m,
            drift_rad * drift_rad * dt_s + motion_rad * motion_rad * path_m)


def marker_rows(valid) -> np.ndarray:
    """Indices (3k,) into the flattened nine coordinates of the ``valid`` markers."""
    return np.array([3 * i + j for i in range(3) if valid[i] for j in range(3)], dtype=np.intp)


def measure(delta: np.ndarray, p_model: np.ndarray, geom, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted marker coordinates and their Jacobian for the selected rows.

    Parameters
    ----------
    delta : (6,) array
        Model-error state (m, rad).
    p_model : (6,) array
        ``forward(q(t_c))`` with the nominal geometry (m, rad, base frame).
    geom : Geometry
        Nominal geometry (also gives the plate-frame marker offsets).
    rows : (m,) int array
        Rows of the nine coordinates to keep (:func:`marker_rows`).

    Returns
    -------
    h : (m,) array
        Predicted coordinates, base frame (m).
    H : (m, 6) array
        d h / d delta (m per m, m per rad).
    """
    p = p_model + delta
    h = np.asarray(kinematics.markers(p, geom)).reshape(9)[rows]
    H = np.asarray(kinematics.markers_jacobian(p, geom)).reshape(9, 6)[rows]
    return h, H


def fit_pose(z: np.ndarray, p_start: np.ndarray, geom, iterations: int = 10,
             tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray, float]:
    """The pose whose three markers best match ``z`` in least squares (Gauss-Newton).

    Parameters
    ----------
    z : (9,) array
        The three markers' coordinates, base frame (m).
    p_start : (6,) array
        Starting pose (m, rad), e.g. the model's pose.

    Returns
    -------
    p : (6,) array
        Fitted pose (m, rad, base frame).
    info_inv : (6, 6) array
        ``(J' J)^-1`` at the fit; times the marker variance it is the pose's covariance.
    ss : float
        Residual sum of squares (m^2); with 9 coordinates and 6 unknowns it has 3 degrees of freedom.
    """
    p = np.array(p_start, dtype=float)
    for _ in range(iterations):
        r = z - np.asarray(kinematics.markers(p, geom)).reshape(9)
        J = np.asarray(kinematics.markers_jacobian(p, geom)).reshape(9, 6)
        dp = np.linalg.solve(J.T @ J, J.T @ r)
        p += dp
        if np.abs(dp).max() < tol:
            break
    r = z - np.asarray(kinematics.markers(p, geom)).reshape(9)
    J = np.asarray(kinematics.markers_jacobian(p, geom)).reshape(9, 6)
    return p, np.linalg.inv(J.T @ J), float(r @ r)
