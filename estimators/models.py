"""Process and measurement models of the pose filter (:mod:`estimators.pose_filter`).

The state is ``x = (delta, G)`` (42,): ``delta`` (6,) the model error ``p_true - forward(q)``
(m and rad, base frame), ``G`` (6, 6), row-major in ``x[6:42]``, its derivative with respect to the
model's pose ``forward(q)``, the rotation scaled by a lever length (:func:`gain_input`). The process ``x(t2) = F(df) x(t1) + w`` is linear
(:func:`transition`), its noise grows with elapsed time and slide path (:func:`process_noise`); the
measurement is the valid markers' coordinates through ``kinematics.markers`` (:func:`measure`; the
pose filter adds a capture-time term along their motion to its noise); :func:`fit_pose` fits a pose to three markers for
acquisition. The equations and their reasoning: docs/estimator.md.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from tse_fb import kinematics

DIM_X = 42  # delta (6) + G (6 x 6)
_D_IDX = np.arange(6)
_G_ROWS = np.repeat(np.arange(6), 6)  # entry (i, 6 + 6 i + j) of F and M multiplies G[i, j] by df[j]
_G_COLS = 6 + np.arange(36)
_G_J = np.tile(np.arange(6), 6)  # ... and j of each
_G_POS = slice(6, 24)  # G's position rows in x (m/m)
_G_ROT = slice(24, 42)  # G's rotation rows (rad/m)


def gain_input(dp: np.ndarray, lever_m: float) -> np.ndarray:
    """What G multiplies (6,): a change ``dp`` (6,) of the model pose, its rotation (rad) times ``lever_m`` (m),
    so that every column of G is per metre and shares the priors and noises of its row."""
    u = np.array(dp[:6], dtype=float)
    u[3:] *= lever_m
    return u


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
    """Process noise covariance Q (42, 42) over ``dt_s`` seconds and ``path_m`` metres of slide path."""
    vt, vr, vgt, vgr = noise.variances(dt_s, path_m)
    return np.diag([vt] * 3 + [vr] * 3 + [vgt] * 18 + [vgr] * 18)


def transition(df_m: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """State transition F (42, 42) for a model motion ``df_m`` (6,) (:func:`gain_input`): ``delta += G df``.

    ``out``, if given, is an identity-initialised (42, 42) array whose G block is overwritten.
    """
    F = np.eye(DIM_X) if out is None else out
    F[_G_ROWS, _G_COLS] = np.asarray(df_m, dtype=float)[_G_J]
    return F


def pose_map(u_m: np.ndarray) -> np.ndarray:
    """M (6, 42) with ``pose offset = M x`` at a model motion ``u_m`` (6,) (:func:`gain_input`) from the
    state's: ``delta + G u``."""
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
    H : (m, 42) array
        d h / d x (m per m, m per rad; zero in the G columns).
    """
    p = p_model + delta
    h = np.asarray(kinematics.markers(p, geom)).reshape(9)[rows]
    H = np.zeros((rows.size, DIM_X))
    H[:, :6] = np.asarray(kinematics.markers_jacobian(p, geom)).reshape(9, 6)[rows]
    return h, H


def predict_markers(x: np.ndarray, p_model: np.ndarray, geom, rows: np.ndarray) -> np.ndarray:
    """Predicted marker coordinates (..., m), base frame (m), of states ``x`` (..., 42) (batched: e.g. a UKF's
    sigma points): the selected ``rows`` of ``markers(p_model + delta)``, as :func:`measure`."""
    x = np.asarray(x, dtype=float)
    m = np.asarray(kinematics.markers(p_model + x[..., :6], geom))
    return m.reshape(x.shape[:-1] + (9,))[..., rows]

