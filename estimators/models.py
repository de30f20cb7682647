"""Process and measurement models of the pose filter (:mod:`estimators.pose_filter`).

State
-----
``x = (delta, G)`` (24,):

* ``delta`` (6,): the model error ``p_true - forward(q)`` of the plate
  pose (x, y, z in m, roll, pitch, yaw in rad, base frame) at the state's time,
  i.e. everything the nominal kinematics (paper eq 4-17, solved forward) gets
  wrong: geometry errors (L, l0, lt, d), lead and zero errors of the
  ballscrews, sag under the payload, compliance. Angles add componentwise,
  which is exact to first order for the small angles the TSE reaches about its
  level pose (|rotation| of a few degrees).
* ``G`` (6, 3), stored row-major as ``x[6:24]``: how the model error changes
  with the model's translation, ``G[i, j] = d delta_i / d f_j`` with
  ``f = forward(q)[:3]`` (m/m for the position rows, rad/m for the rotation
  rows). Those errors are mostly *gain* errors: a lead error scales the slide
  travel, an L error the scissor's amplification, sag grows with height, the
  plate falls short of lateral offsets by a fraction; the cross terms are real
  (z changes during x moves). Over the paper's workspace of +-12.7 mm about the
  centre pose the default simulated plant's model error is this affine
  function of ``f`` to 15-25 um (it varies by 1.2-2.5 mm).

``q`` is the encoders' slide positions, or with a configured nut backlash the
load side of each nut's dead band (:class:`estimators.history.EncoderHistory`).

The pose estimate at an encoder state q, made at a state of time ``t_s`` where
the model pose was ``f_s``, is ``forward(q) + delta + G (forward(q)[:3] - f_s)``.

Process model
-------------
From one instant to the next, with ``df = f(t2) - f(t1)`` the model's
translation in between (m, from the encoders through the forward
kinematics)::

    delta(t2) = delta(t1) + G(t1) df + w_delta
    G(t2)     = G(t1) + w_G

i.e. ``x(t2) = F(df) x(t1) + w`` with ``F = [[I6, kron(I6, df')], [0, I18]]``
(:func:`transition`), exact and linear in the state. The noise ``w ~ N(0,
Q)`` is diagonal and grows with elapsed time ``dt`` (s) and with the slide
path ``ds = sum |dq|`` (m, Euclidean norm over the six slides) between t1 and
t2 (:func:`process_noise`)::

    Q_delta_xyz = (drift_m**2    dt + motion_m**2    ds) I3
    Q_delta_rpy = (drift_rad**2  dt + motion_rad**2  ds) I3
    Q_G_xyz     = (gain_drift**2 dt + gain_motion**2 ds) I9        (per m/m entry)
    Q_G_rpy     = (gain_drift_rad**2 dt + gain_motion_rad**2 ds) I9 (per rad/m entry)

``w_delta`` now only covers what the affine model misses (curvature of the
error over a move, backlash at a reversal, slow drift), so it is far smaller
than a random walk that must follow the whole gain error on its own; ``w_G``
lets G follow a slow change and its variation across the workspace. Variances
add along the path, so the result does not depend on how finely the motion is
sampled. Slide path rather than pose path keeps the drive-state callback free
of kinematics. With the gain noises and the prior of G at zero, the model is
the pure random walk of ``delta`` that an earlier version used.

Measurement model
-----------------
The nine marker coordinates (base frame, m) of a frame captured at ``t_c``,
with the state predicted to ``t_c``::

    z = markers(forward(q(t_c)) + delta) + v,   v ~ N(0, R)
    R = sigma_m**2 I + sigma_t**2 (J v_p)(J v_p)'

The second term is the capture-time uncertainty ``sigma_t``
(``capture_time_sigma_s``): a frame stamped ``e`` seconds off, taken while
the plate moves at ``v_p`` (the model's velocity from the last 5 ms of
encoder history, through the inverse Jacobian, eq 19), is off by
``J v_p e`` along the markers' motion (``J``: the marker Jacobian). Without
it, a stamp error of a few ms makes every move look like a gain error
(80 um at 40 mm/s and 2 ms), G learns it, and the plate settles off by as
much after each jog; with it, moving frames count less along their motion,
and G is learned from the frames before and after a move, which no timing
error touches. (In the closed-loop benchmark a 10 ms error turned 0.43 s
into 0.73 s of settling without it, 0.39 s with 5 ms.)

``markers`` is apexes (eq 4) plus the rotated marker offsets; only the rows of
valid markers enter (3 per marker). Its Jacobian with respect to ``delta`` is
``markers_jacobian`` at ``forward(q(t_c)) + delta`` (the pose offset enters
additively); with respect to G it is zero at the state's own time, so G is
learned through its correlation with delta that the prediction ``F`` builds
during motion. One marker (``X + R r``) constrains translation and rotation
jointly, so the plate centre is known only as well as the rotation is; two
markers leave the rotation about the line through them unseen. The update
needs no special case for either: the Jacobian has only the seen markers'
rows, and the covariance carries what is not observed.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from tse_fb import kinematics

DIM_X = 24  # delta (6) + G (6 x 3)
_D_IDX = np.arange(6)
_G_ROWS = np.repeat(np.arange(6), 3)  # entry (i, 6 + 3 i + j) of F and M multiplies G[i, j] by df[j]
_G_COLS = 6 + np.arange(18)
_G_J = np.tile(np.arange(3), 6)  # ... and j of each


@dataclasses.dataclass(frozen=True, slots=True)
class ProcessNoise:
    """Densities of the process noise (see the module docstring).

    ``drift_*`` per sqrt(s), ``motion_*`` per sqrt(m of slide path);
    ``*_m`` in m (delta position), ``*_rad`` in rad (delta rotation),
    ``gain_*`` in m/m (G position rows), ``gain_*_rad`` in rad/m (G rotation rows).
    """

    drift_m: float
    drift_rad: float
    motion_m: float
    motion_rad: float
    gain_drift: float = 0.0
    gain_drift_rad: float = 0.0
    gain_motion: float = 0.0
    gain_motion_rad: float = 0.0

    @classmethod
    def from_config(cls, cfg) -> "ProcessNoise":
        """From an :class:`~estimators.pose_filter.EstimatorConfig`."""
        return cls(cfg.drift_m_per_sqrt_s, cfg.drift_rad_per_sqrt_s, cfg.motion_m_per_sqrt_m,
                   cfg.motion_rad_per_sqrt_m, cfg.gain_drift_per_sqrt_s, cfg.gain_drift_rad_per_m_per_sqrt_s,
                   cfg.gain_motion_per_sqrt_m, cfg.gain_motion_rad_per_m_per_sqrt_m)

    def variances(self, dt_s: float, path_m: float) -> tuple[float, float, float, float]:
        """The four diagonal values of Q: delta position (m^2), delta rotation (rad^2), G position rows
        ((m/m)^2), G rotation rows ((rad/m)^2), over ``dt_s`` seconds and ``path_m`` metres of slide path
        (both clipped at 0)."""
        dt = max(dt_s, 0.0)
        ds = max(path_m, 0.0)
        return (self.drift_m * self.drift_m * dt + self.motion_m * self.motion_m * ds,
                self.drift_rad * self.drift_rad * dt + self.motion_rad * self.motion_rad * ds,
                self.gain_drift * self.gain_drift * dt + self.gain_motion * self.gain_motion * ds,
                self.gain_drift_rad * self.gain_drift_rad * dt + self.gain_motion_rad * self.gain_motion_rad * ds)


def process_noise(dt_s: float, path_m: float, noise: ProcessNoise) -> np.ndarray:
    """Process noise covariance Q (24, 24) over ``dt_s`` seconds and ``path_m`` metres of slide path."""
    vt, vr, vgt, vgr = noise.variances(dt_s, path_m)
    return np.diag([vt] * 3 + [vr] * 3 + [vgt] * 9 + [vgr] * 9)


def transition(df_m: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """State transition F (24, 24) for a model translation ``df_m`` (3,) m: ``delta += G df``.

    ``out``, if given, is an identity-initialised (24, 24) array whose G block is overwritten.
    """
    F = np.eye(DIM_X) if out is None else out
    F[_G_ROWS, _G_COLS] = np.asarray(df_m, dtype=float)[_G_J]
    return F


def pose_map(u_m: np.ndarray) -> np.ndarray:
    """M (6, 24) with ``pose offset = M x`` at a model translation ``u_m`` (3,) m from the state's:
    ``delta + G u``."""
    M = np.zeros((6, DIM_X))
    M[_D_IDX, _D_IDX] = 1.0
    M[_G_ROWS, _G_COLS] = np.asarray(u_m, dtype=float)[_G_J]
    return M


def marker_rows(valid) -> np.ndarray:
    """Indices (3k,) into the flattened nine coordinates of the ``valid`` markers."""
    return np.array([3 * i + j for i in range(3) if valid[i] for j in range(3)], dtype=np.intp)


def measure(delta: np.ndarray, p_model: np.ndarray, geom, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted marker coordinates and their Jacobian with respect to the state, for the selected rows.

    Parameters
    ----------
    delta : (6,) array
        Model-error part of the state at the capture time (m, rad).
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
    H : (m, 24) array
        d h / d x (m per m, m per rad; zero in the G columns).
    """
    p = p_model + delta
    h = np.asarray(kinematics.markers(p, geom)).reshape(9)[rows]
    H = np.zeros((rows.size, DIM_X))
    H[:, :6] = np.asarray(kinematics.markers_jacobian(p, geom)).reshape(9, 6)[rows]
    return h, H


def predict_markers(x: np.ndarray, p_model: np.ndarray, geom, rows: np.ndarray) -> np.ndarray:
    """Predicted marker coordinates (..., m), base frame (m), of states ``x`` (..., 24) (batched: e.g. a UKF's
    sigma points): the selected ``rows`` of ``markers(p_model + delta)``, as :func:`measure`."""
    x = np.asarray(x, dtype=float)
    m = np.asarray(kinematics.markers(p_model + x[..., :6], geom))
    return m.reshape(x.shape[:-1] + (9,))[..., rows]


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
