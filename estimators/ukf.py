"""The unscented Kalman filter core, on filterpy's :class:`~filterpy.kalman.UnscentedKalmanFilter`.

Sigma points are van der Merwe's scaled set (``MerweScaledSigmaPoints``,
``2 n + 1`` of them). filterpy's predict and update loop over the sigma points
in Python; here the same unscented transforms (filterpy's
``unscented_transform``, weights and sigma points) take the transition and the
measurement function over all sigma points at once, so ``hx`` must be batched
(states (2n+1, n) to predictions (2n+1, m)).

The innovation is computed from sigma points drawn from the current ``x`` and
``P`` (filterpy's update reuses those of the last predict, which is the same
after a predict but stale after a :meth:`UkfCore.reset`).

Angles: the residuals and means are plain sums, which is consistent here
because no angle is wrapped: the measurements are Cartesian marker coordinates,
and the angles in the state are small model errors about zero, added to the
model pose's angles inside the measurement function.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter, unscented_transform

from .core import FilterpyState, Innovation, Measurement, register

#: Sigma-point scaling. alpha = 1, kappa = 0 gives all weights >= 0 (Wm0 = 0, Wc0 = beta), so the
#: transformed covariances stay positive semi-definite; the points lie sqrt(n) sigma out, still in the
#: region where the marker function is smooth (the TSE's rotations are a few degrees). beta = 2: Gaussian.
ALPHA, BETA, KAPPA = 1.0, 2.0, 0.0


def psd_sqrt(A: np.ndarray) -> np.ndarray:
    """U with ``U' U = A`` (rows are the sigma offsets): Cholesky, or from the eigenvalues (clipped at 0) when
    A is only semi-definite (e.g. gain states with a zero prior)."""
    try:
        return scipy.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (A + A.T))
        return np.sqrt(np.maximum(w, 0.0))[:, None] * V.T


@register("ukf")
class UkfCore(FilterpyState):
    """UKF of an ``dim_x``-state (see :class:`estimators.core.FilterCore`)."""

    def __init__(self, dim_x: int, alpha: float = ALPHA, beta: float = BETA, kappa: float = KAPPA):
        points = MerweScaledSigmaPoints(dim_x, alpha, beta, kappa, sqrt_method=psd_sqrt)
        self._kf = UnscentedKalmanFilter(dim_x=dim_x, dim_z=1, dt=1.0, hx=None, fx=None, points=points)

    def predict(self, F: np.ndarray, Q: np.ndarray) -> None:
        """filterpy's ``UnscentedKalmanFilter.predict`` with ``fx(s) = F s`` over all sigma points at once."""
        kf = self._kf
        sigmas_f = kf.points_fn.sigma_points(kf.x, kf.P) @ F.T
        kf.x, kf.P = unscented_transform(sigmas_f, kf.Wm, kf.Wc, Q)
        kf.P = 0.5 * (kf.P + kf.P.T)

    def innovation(self, meas: Measurement) -> Innovation:
        kf = self._kf
        x, P = kf.x, kf.P
        sigmas = kf.points_fn.sigma_points(x, P)
        sigmas_h = np.atleast_2d(meas.hx(sigmas))
        zp, S = unscented_transform(sigmas_h, kf.Wm, kf.Wc, meas.R)
        Pxz = ((sigmas - x) * kf.Wc[:, None]).T @ (sigmas_h - zp)
        return Innovation(meas.z - zp, S, np.linalg.inv(S), (x, P, Pxz))

    def update(self, meas: Measurement, innovation: Innovation | None = None) -> Innovation:
        kf = self._kf
        w = None if innovation is None else innovation.work
        if w is None or w[0] is not kf.x or w[1] is not kf.P:
            innovation = self.innovation(meas)
        Pxz = innovation.work[2]
        K = Pxz @ innovation.SI
        kf.x = kf.x + K @ innovation.y
        P = kf.P - K @ (innovation.S @ K.T)
        kf.P = 0.5 * (P + P.T)
        return innovation
