"""The extended Kalman filter core, on filterpy's :class:`~filterpy.kalman.ExtendedKalmanFilter`.

The process is linear (``F``, ``Q`` given); the measurement is linearised at
the current state with the caller's ``h`` and ``H`` (:class:`estimators.core.Measurement`).
The update is filterpy's (Joseph form). :meth:`EkfCore.innovation` runs that
update tentatively and puts the prior back, keeping the posterior so that
:meth:`EkfCore.update` of the same measurement only installs it: the gate
costs nothing beyond the update it may commit.
"""
from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from .core import FilterpyState, Innovation, Measurement, register


@register("ekf")
class EkfCore(FilterpyState):
    """EKF of an ``dim_x``-state (see :class:`estimators.core.FilterCore`)."""

    def __init__(self, dim_x: int):
        self._kf = ExtendedKalmanFilter(dim_x=dim_x, dim_z=1)  # dim_z: R is given with every update
        self._kf.x = np.zeros(dim_x)  # 1-D state, so K @ y stays 1-D

    def predict(self, F: np.ndarray, Q: np.ndarray) -> None:
        kf = self._kf
        kf.F, kf.Q = F, Q
        kf.predict()

    def _update(self, meas: Measurement) -> None:
        h, H = meas.h, meas.H
        if H is None:
            raise ValueError("the EKF core needs the measurement's Jacobian H at the state")
        if h is None:
            h = meas.hx(self._kf.x)
        self._kf.update(meas.z, HJacobian=lambda _x: H, Hx=lambda _x: h, R=meas.R)

    def innovation(self, meas: Measurement) -> Innovation:
        kf = self._kf
        x0, P0 = kf.x, kf.P  # filterpy rebinds x and P to new arrays, so the prior survives
        self._update(meas)
        inn = Innovation(kf.y, kf.S, kf.SI, (x0, P0, kf.x, kf.P))
        kf.x, kf.P = x0, P0
        return inn

    def update(self, meas: Measurement, innovation: Innovation | None = None) -> Innovation:
        kf = self._kf
        w = None if innovation is None else innovation.work
        if w is not None and w[0] is kf.x and w[1] is kf.P:  # the same state: install its posterior
            kf.x, kf.P = w[2], w[3]
        else:
            self._update(meas)
            innovation = Innovation(kf.y, kf.S, kf.SI)
        kf.P = 0.5 * (kf.P + kf.P.T)
        return innovation
