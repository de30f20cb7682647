"""The feedback law: the paper's inverse-Jacobian jog (eq 19), corrected by the pose error.

Every control cycle (k, of length dt seconds)::

    e_k     = M(p_ref)_k - p_hat_k                              pose error, base frame (m, rad)
    I_k     = clip(I_{k-1} + e_k dt, -integral_limit, +integral_limit)
    dp_k    = F (p_ref_k - p_ref_{k-1}) + dt (K_p e_k + K_i I_k)  (the issue's law, gains in 1/s, 1/s^2; F 6x6)
    dq_k    = J_I(p_hat_k) dp_k                                 eq 19, J_I recomputed every cycle
    q_cmd_k = q_cmd_{k-1} + clip(dq_k, -v_max dt, +v_max dt)    rate limit per slide

The command is incremental (a jog of the previous command), as in the paper's
scheme, so ``K_p`` acts on position like an integrator: a constant pose error
keeps moving the slides until it is gone. Gains are per second so that the same
file works at 100 Hz and 360 Hz. Anti-windup: the integral is clamped, and it
does not grow in a cycle where the rate limit cut the step.

Open loop is the same law with ``K_p = K_i = 0`` and ``p_hat`` the model's pose
from the encoders: exactly the paper's jogging.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from . import kinematics
from .config import dumps_toml, field, from_mapping, non_negative, positive, read_toml, to_mapping
from .geometry import Geometry

Six = tuple[float, float, float, float, float, float]


def _all_non_negative(v) -> str | None:
    return None if all(x >= 0 for x in v) else "must have no negative entry"


def _all_positive(v) -> str | None:
    return None if all(x > 0 for x in v) else "must have every entry > 0"


def _invertible(m) -> str | None:
    a = np.asarray(m, float)
    if not np.all(np.isfinite(a)):
        return "must be finite"
    return None if np.linalg.cond(a) < 1e6 and np.all(np.diag(a) > 0) else \
        "must be invertible with a positive diagonal (identity: no feed-forward correction)"


@dataclasses.dataclass(frozen=True)
class Gains:
    """``[gains]`` of a gains TOML: the feedback law's gains and limits, per pose axis (x y z roll pitch yaw)."""

    kp: Six = field((10.0,) * 6, doc="proportional gain on the pose error (1/s)", check=_all_non_negative)
    ki: Six = field((0.0,) * 6, doc="integral gain on the pose error (1/s^2)", check=_all_non_negative)
    integral_limit: Six = field((2e-3, 2e-3, 2e-3, 0.01, 0.01, 0.01),
                                doc="anti-windup clamp on the integrated error (m s, rad s)", check=_all_positive)
    max_slide_speed_m_s: float = field(0.015, doc="rate limit on each slide's commanded motion (m/s)", check=positive)
    max_error_m: float = field(0.02, doc="a position error larger than this stops commanding (m)", check=positive)
    max_error_rad: float = field(0.05, doc="a rotation error larger than this stops commanding (rad)", check=positive)
    ref_speed_m_s: float = field(0.04, doc="speed of the reference trajectory between plan targets (m/s)", check=positive)
    ref_rot_speed_rad_s: float = field(0.1, doc="rotation speed of the reference trajectory (rad/s)", check=positive)
    ref_delay_s: Six = field((0.0,) * 6, doc="reference model: the loop's delay, by which the reference is delayed "
                                             "before the error is taken (s); 0: no delay", check=_all_non_negative)
    ref_lag_s: Six = field((0.0,) * 6, doc="reference model: time constant of its first-order lag (s); 0: none",
                           check=_all_non_negative)
    ff_matrix: tuple[Six, Six, Six, Six, Six, Six] = field(
        tuple(tuple(1.0 if i == j else 0.0 for j in range(6)) for i in range(6)),
        doc="feed-forward matrix on the reference increments (rows: commanded axis, columns: reference axis); "
            "G^-1 of the plant's gain matrix cancels the systematic jog error; identity: the paper's jog",
        check=_invertible)
    ff_gain_states: bool = field(
        True, doc="closed loop, on paths: divide the reference's increment by the plate's translation per model "
                  "translation that the estimator has learnt (I + G, its gain states), so the path's velocity "
                  "reaches the plate through the model's Jacobian corrected by the robot's gain error; false "
                  "where ff_matrix already cancels that error (tuned gains)")
    model_gain: tuple[float, ...] = field(
        (), doc="the plate's translation per commanded model translation (3x3, row-major: x y z by x y z) that "
                "tse-fb tune identified; the closed loop starts the estimator's gain states there "
                "(estimator initial_gain = this minus identity), so the first jog along an axis is predicted, "
                "not learnt from the markers; empty: unknown",
        check=lambda v: None if len(v) in (0, 9) and all(math.isfinite(x) and 0.0 < x + (k % 4 != 0) < 2.0
                                                         for k, x in enumerate(v))
        else "must be empty or 9 finite numbers (diagonal in (0, 2), off-diagonal in (-1, 1))")
    note: str = field("", doc="where these gains came from")

    @classmethod
    def from_toml(cls, path: str | Path) -> "Gains":
        data = read_toml(path)
        if "gains" not in data:
            from .config import ConfigError
            raise ConfigError(f"gains file {str(path)!r} has no [gains] table")
        return from_mapping(cls, data["gains"], "gains")

    def to_toml(self, path: str | Path | None = None, header: str = "") -> str:
        text = header + dumps_toml({"gains": to_mapping(self)})
        if path is not None:
            Path(path).write_text(text)
        return text


OPEN_LOOP_GAINS = dataclasses.replace(Gains(), kp=(0.0,) * 6, ki=(0.0,) * 6)


class FeedbackLaw:
    """The corrected jog law above, with its state (last reference, integral, last command)."""

    def __init__(self, geom: Geometry, gains: Gains):
        self.geom = geom
        self.gains = gains
        self._kp = np.asarray(gains.kp, float)
        self._ki = np.asarray(gains.ki, float)
        self._ilim = np.asarray(gains.integral_limit, float)
        self.integral = np.zeros(6)
        self.p_ref_prev: np.ndarray | None = None
        self.q_cmd: np.ndarray | None = None
        self.rate_limited = 0
        self._ff = np.asarray(gains.ff_matrix, float)
        self._delay = np.asarray(gains.ref_delay_s, float)
        self._lag = np.asarray(gains.ref_lag_s, float)
        self._model = bool(self._delay.any() or self._lag.any())
        self._delay_max = float(self._delay.max())
        self._has_lag = (self._lag > 0).astype(float)
        self._lag_safe = np.where(self._lag > 0, self._lag, 1.0)
        self._t = 0.0
        self._hist_t: list[float] = []
        self._hist_r: list[np.ndarray] = []
        self._m = np.zeros(6)

    def reset(self, q_now: np.ndarray, p_ref: np.ndarray) -> None:
        """Start from the slides' present position and the present reference."""
        self.q_cmd = np.array(q_now, float)
        self.p_ref_prev = np.array(p_ref, float)
        self.integral[:] = 0.0
        self._t = 0.0
        self._hist_t, self._hist_r = [0.0], [self.p_ref_prev.copy()]
        self._m = self.p_ref_prev.copy()

    def _reference_model(self, p_ref: np.ndarray, dt: float) -> np.ndarray:
        """M(p_ref) now: the reference ``ref_delay_s`` ago (interpolated in time), through the lag."""
        self._t += dt
        self._hist_t.append(self._t)
        self._hist_r.append(p_ref)
        oldest = self._t - self._delay_max - 2.0 * dt
        drop = 0
        while drop + 2 < len(self._hist_t) and self._hist_t[drop + 1] <= oldest:
            drop += 1
        if drop:
            del self._hist_t[:drop], self._hist_r[:drop]
        ts = np.asarray(self._hist_t)
        want = self._t - self._delay  # (6,) the time each axis looks back to
        j = np.clip(np.searchsorted(ts, want, side="right") - 1, 0, len(ts) - 1)
        j1 = np.minimum(j + 1, len(ts) - 1)
        r0 = np.array([self._hist_r[k][i] for i, k in enumerate(j)])
        r1 = np.array([self._hist_r[k][i] for i, k in enumerate(j1)])
        span = ts[j1] - ts[j]
        w = np.where(span > 0, np.clip((want - ts[j]) / np.where(span > 0, span, 1.0), 0.0, 1.0), 0.0)
        delayed = r0 + w * (r1 - r0)
        a = np.exp(-dt / self._lag_safe) * self._has_lag
        self._m = a * self._m + (1.0 - a) * delayed
        return self._m

    def step(self, p_ref: np.ndarray, p_hat: np.ndarray, dt: float,
             plant_gain: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One cycle: returns (q_cmd, e). Raises kinematics.WorkspaceError if p_hat has no Jacobian.

        ``plant_gain`` (6, 6): the plate's motion per motion of the model's pose (``I + d delta / d f`` from the
        estimator's gain states); the reference's increment is divided by it, so the plate, not the model, moves
        by it (the feedback term is left to the loop: along axes the reference has not moved G is unlearnt)."""
        p_ref = np.asarray(p_ref, float)
        target = self._reference_model(p_ref, dt) if self._model else p_ref
        e = target - np.asarray(p_hat, float)
        integral = np.clip(self.integral + e * dt, -self._ilim, self._ilim)
        ff = self._ff @ (p_ref - self.p_ref_prev)
        if plant_gain is not None:
            ff = np.linalg.solve(plant_gain, ff)
        dp = ff + dt * (self._kp * e + self._ki * integral)
        dq = kinematics.inverse_jacobian(p_hat, self.geom) @ dp  # eq 19
        step_max = self.gains.max_slide_speed_m_s * dt
        limited = np.abs(dq) > step_max
        if limited.any():
            # Scale the whole step (keeps its direction in pose space) and freeze the integral.
            dq = dq * (step_max / np.max(np.abs(dq)))
            self.rate_limited += 1
        else:
            self.integral = integral
        self.q_cmd = self.q_cmd + dq
        self.p_ref_prev = p_ref
        return self.q_cmd.copy(), e


def ramp_towards(p_now: np.ndarray, p_goal: np.ndarray, dt: float, gains: Gains) -> np.ndarray:
    """The reference one cycle along a straight line from ``p_now`` to ``p_goal`` at the reference speeds."""
    d = np.asarray(p_goal, float) - np.asarray(p_now, float)
    lin, rot = np.linalg.norm(d[:3]), np.linalg.norm(d[3:])
    frac = 1.0
    if lin > 0:
        frac = min(frac, gains.ref_speed_m_s * dt / lin)
    if rot > 0:
        frac = min(frac, gains.ref_rot_speed_rad_s * dt / rot)
    return p_now + d * frac


__all__ = ["Gains", "OPEN_LOOP_GAINS", "FeedbackLaw", "ramp_towards", "non_negative"]
