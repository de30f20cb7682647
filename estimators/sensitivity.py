"""How far the pose the encoders give moves per stated error of the model's link parameters.

A model that is wrong by ``e`` in a parameter theta reads the slides ``q`` as a pose off by about
``S e``, ``S = d forward(q) / d theta = -J_I^-1 d inverse(p) / d theta`` (J_I the inverse Jacobian, eq 19;
implicit differentiation of ``inverse(forward(q; theta); theta) = q``). ``S`` is small at mid height and large
where the scissors are flat (a scissor's height goes with L sin(alpha), its amplification with cot(alpha)), so
the model error a parameter error makes changes with the pose, fastest near the bottom of the range. The
plausibility band (docs/estimator.md) widens by ``sum_k |S_k(q2) - S_k(q1)| sigma_k``: the most the model error
can change between two poses, to first order, if each of L, l0 and d of each scissor is off by up to its stated
uncertainty ``sigma_k``.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from tse_fb import kinematics


class ParameterSensitivity:
    """``of(p, J)``: sum over L, l0, d of each scissor of ``S_k sigma_k`` (6, 9) at a model pose ``p``."""

    def __init__(self, geom, sigma_L_m: float, sigma_l0_m: float, sigma_d_m: float):
        # the derivative by a small finite step (the stated errors themselves could leave a flat scissor without a
        # solution); alpha stops and slide travel opened fully: this is the model's derivative, not a reach check
        wide = dataclasses.replace(geom, alpha_min=1e-6, alpha_max=0.5 * math.pi - 1e-6,
                                   slide_min=geom.slide_min - 1.0, slide_max=geom.slide_max + 1.0)
        # the kinematics' parameter vectors, kept: the public inverse() rebuilds its call around them each time,
        # twice the cost of the kernel, and this runs on every moving frame
        self._base = kinematics._params(wide).copy()
        self._prm, self._scale = [], []
        th = np.radians([0.0, 240.0, 120.0])  # scissor i points outward along theta_i (docs/kinematics.md)
        for i in range(3):
            for name, sigma in (("L_m", sigma_L_m), ("l0_m", sigma_l0_m), ("d", sigma_d_m)):
                if sigma <= 0.0:
                    continue
                h = 1e-6
                e = wide.scissors
                if name == "d":
                    b = np.array(e.base_offset_m, dtype=float)
                    b[i] += h * np.array([math.cos(th[i]), math.sin(th[i]), 0.0])
                    s = dataclasses.replace(e, base_offset_m=tuple(map(tuple, b.tolist())))
                else:
                    v = list(getattr(e, name))
                    v[i] += h
                    s = dataclasses.replace(e, **{name: tuple(v)})
                self._prm.append(kinematics._params(dataclasses.replace(wide, scissors=s)).copy())
                self._scale.append(sigma / h)
        self.size = len(self._prm)

    def of(self, p: np.ndarray, j_inv: np.ndarray) -> np.ndarray | None:
        """``S sigma`` (6, size) at the model pose ``p`` (6,), ``j_inv = J_I^-1`` there; None if undefined."""
        if not self.size:
            return np.zeros((6, 0))
        P = np.ascontiguousarray(np.asarray(p, dtype=float).reshape(1, 6))
        q0, c0, _ = kinematics._run_inverse(P, self._base)
        if c0[0] != 0:  # no solution: the derivative is not defined there
            return None
        dq = np.empty((6, self.size))
        for k, prm in enumerate(self._prm):
            q, c, _ = kinematics._run_inverse(P, prm)
            if c[0] != 0:
                return None
            dq[:, k] = (q[0] - q0[0]) * self._scale[k]
        return -(j_inv @ dq)


__all__ = ["ParameterSensitivity"]
