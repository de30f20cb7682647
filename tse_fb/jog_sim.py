"""The identified plant of one axis under the feedback law, on the logged plan: the tuner's self-check.

Per frame, as the controller (:mod:`tse_fb.feedback`) and the plant (:mod:`tse_fb.deadband`) do::

    reference   r_k  ramped towards the logged plan target at the reference speed
    law         c_k = c_(k-1) + F (r_k - r_(k-1)) + Ts (Kp e_k + Ki I_k),  e_k = M(r)_k - h_k
    plant       y = lagdelay(g_up P_up + g_down P_down) of the play of c (dead band w)
    feedback    h_k = y_k + n_k, n white with the feedback signal's noise

:func:`jog_metrics` then gives each logged jog's settling time (enter and stay within the tolerance
until the step ends, as the run summary measures it) and overshoot along the jog.
"""
from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np

from .deadband import DeadBand
from .identify import AxisModel, LoopData, _fill


@dataclasses.dataclass(frozen=True)
class SimPlant:
    """The identified plant of one axis: gains per direction, dead band, delay, lag, feedback noise."""

    gain_up: float
    gain_down: float
    width: float
    delay_frames: int
    pole: float
    noise: float

    @classmethod
    def from_models(cls, plant: AxisModel, fb: AxisModel, band: DeadBand | None) -> "SimPlant":
        if band is None:
            return cls(plant.gain, plant.gain, 0.0, plant.delay_frames, plant.pole, fb.noise_std)
        width = band.width if math.isfinite(band.width_se) else 0.0
        return cls(band.gain_up, band.gain_down, width, plant.delay_frames, plant.pole, fb.noise_std)


def variants(p: SimPlant, band: DeadBand | None, k: float = 2.0) -> list[SimPlant]:
    """The plant and its corners within ``k`` standard errors: gains both up and both down (by the larger of
    k standard errors and the scatter of the logged jogs' own gains), dead band wider and narrower (not
    below zero), one frame more delay."""
    out = [p]
    if band is not None and math.isfinite(band.width_se):
        scatter = max([e * math.sqrt(n) for _, _, e, n in band.by_size if math.isfinite(e)] or [0.0])
        for s in (1.0, -1.0):
            out.append(dataclasses.replace(p, gain_up=p.gain_up + s * max(k * band.gain_up_se, scatter),
                                           gain_down=p.gain_down + s * max(k * band.gain_down_se, scatter)))
        out.append(dataclasses.replace(p, width=p.width + k * band.width_se))
        out.append(dataclasses.replace(p, width=max(0.0, p.width - k * band.width_se)))
    out.append(dataclasses.replace(p, delay_frames=p.delay_frames + 1))
    return out


@numba.njit(cache=True)
def _loop(goal, ts, speed, kp, ki, ilim, ff, ref_d, ref_a, g_up, g_down, w, d, a, noise, seed):
    n = goal.shape[0]
    np.random.seed(seed)
    y = np.empty(n)
    hist_c = np.full(d + 1, goal[0])
    hist_r = np.full(ref_d + 1, goal[0])
    x = goal[0]
    u = goal[0]
    nut = goal[0]
    ref = goal[0]
    m = goal[0]
    cmd = goal[0]
    integ = 0.0
    h = 0.5 * w
    for k in range(n):
        y[k] = x
        fb = x + noise * np.random.randn()
        prev = ref
        step = goal[k] - ref
        lim = speed * ts
        ref = ref + max(-lim, min(lim, step))
        for j in range(ref_d, 0, -1):
            hist_r[j] = hist_r[j - 1]
        hist_r[0] = ref
        m = ref_a * m + (1.0 - ref_a) * hist_r[ref_d]
        e = m - fb
        integ = min(max(integ + e * ts, -ilim), ilim)
        cmd = cmd + ff * (ref - prev) + ts * (kp * e + ki * integ)
        for j in range(d, 0, -1):
            hist_c[j] = hist_c[j - 1]
        hist_c[0] = cmd
        # the command of this cycle reaches the nut d frames later, through the play, then the lag
        c = hist_c[d - 1] if d >= 1 else cmd
        new = min(max(nut, c - h), c + h)
        dn = new - nut
        nut = new
        u = u + (g_up * dn if dn > 0 else g_down * dn)
        x = a * x + (1.0 - a) * u
    return y


def simulate(goal: np.ndarray, ts: float, p: SimPlant, kp: float, ki: float, ff: float, ref_delay_s: float,
             ref_lag_s: float, speed: float, ilim: float, seed: int = 0) -> np.ndarray:
    """The plate pose (N,) of this axis over the plan target ``goal`` (N,), from rest at goal[0]."""
    ref_d = int(round(ref_delay_s / ts))
    ref_a = math.exp(-ts / ref_lag_s) if ref_lag_s > 0 else 0.0
    return _loop(np.ascontiguousarray(goal, float), ts, speed, kp, ki, ilim, ff, ref_d, ref_a, p.gain_up,
                 p.gain_down, p.width, max(int(p.delay_frames), 1), p.pole, p.noise, seed)


@dataclasses.dataclass(frozen=True)
class JogResult:
    """Settling (s; None: not settled before the step ended) and overshoot (% of the jog) of each jog."""

    settle_s: tuple[float | None, ...]
    overshoot_percent: tuple[float, ...]
    hold_s: tuple[float, ...]      # each step's length: an unsettled jog counts as this

    @property
    def settled(self) -> int:
        return sum(s is not None for s in self.settle_s)

    @property
    def counted(self) -> np.ndarray:
        return np.array([h if s is None else s for s, h in zip(self.settle_s, self.hold_s)])

    @property
    def mean_s(self) -> float:
        return float(self.counted.mean()) if len(self.hold_s) else math.nan

    @property
    def worst_s(self) -> float:
        return float(self.counted.max()) if len(self.hold_s) else math.nan

    @property
    def worst_index(self) -> int:
        return int(np.argmax(self.counted)) if len(self.hold_s) else -1

    @property
    def max_overshoot(self) -> float:
        return float(max(self.overshoot_percent)) if self.overshoot_percent else 0.0


def jog_metrics(y: np.ndarray, goal: np.ndarray, jogs: list[tuple[float, int, int]], ts: float, tol: float,
                smooth: int = 1) -> JogResult:
    """Per jog (jog, first slot, end slot) of ``goal``: settling into ``tol`` and overshoot of ``y``.

    ``smooth``: a moving mean over that many frames first (for the noisy mocap pose of a real log).
    """
    y = _fill(np.asarray(y, float))
    if smooth > 1:
        y = np.convolve(y, np.ones(smooth) / smooth, "same")
    settle, over, hold = [], [], []
    for jog, k0, k1 in jogs:
        g = goal[min(k0 + 2, len(goal) - 1)]
        seg = y[k0:k1] - g
        inside = np.abs(seg) <= tol
        if not inside[-1]:
            settle.append(None)
        else:
            out = np.flatnonzero(~inside)
            settle.append(0.0 if len(out) == 0 else float((out[-1] + 1) * ts))
        over.append(max(0.0, float(np.max(np.sign(jog) * seg))) / abs(jog) * 100.0)
        hold.append((k1 - k0) * ts)
    return JogResult(tuple(settle), tuple(over), tuple(hold))


def logged_goal(data: LoopData, axis: int) -> np.ndarray:
    """The plan target of ``axis`` per frame (held before the first)."""
    return _fill(data.target[:, axis])


__all__ = ["JogResult", "SimPlant", "jog_metrics", "logged_goal", "simulate", "variants"]
