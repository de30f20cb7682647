"""The dead band (backlash) and the direction- and size-dependent gain of one pose axis, from a run's log.

A ballscrew nut's backlash is, seen in pose space, a play (a dead band of width ``w``) between the
commanded pose ``c`` and what moves: the nut follows ``c`` only when ``c`` pushes it at one end of the
band. On top of the identified lag and delay (:mod:`tse_fb.identify`) the plant is then::

    p_k = clip(p_(k-1), c_k - w/2, c_k + w/2)                      the play
    y_k = b + lagdelay(g_up P_up + g_down P_down)_k + n_k         P_up/down: p's rises / falls summed

For each ``w`` on a grid the gains are a linear least-squares fit; ``w`` is the one with the least
residual, its standard error from where the residual grows by one noise variance (the profile of the
fit). A reversal either way crosses the same gap, so the dead band is one width per axis; the
direction shows in ``g_up`` and ``g_down``. The gain per jog size comes from each logged jog's
settled displacement. Method and reasoning: docs/tuning.md.
"""
from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np

from .identify import AxisModel, LoopData, _fill, _lag_delay

W_MAX = 4e-4         # widest dead band searched (m; x 10 rad/m for rotations)
W_STEP = 2.5e-6      # its grid step


@numba.njit(cache=True)
def play(c, w):
    """The play operator: ``p_k = clip(p_(k-1), c_k - w/2, c_k + w/2)``, from ``p_0 = c_0``."""
    p = np.empty_like(c)
    h = 0.5 * w
    x = c[0]
    for k in range(c.shape[0]):
        x = min(max(x, c[k] - h), c[k] + h)
        p[k] = x
    return p


@dataclasses.dataclass(frozen=True)
class DeadBand:
    """What :func:`identify_dead_band` found for one axis (m or rad; gains dimensionless)."""

    axis: str
    width: float          # the dead band: motion lost on each reversal
    width_se: float
    gain_up: float        # gain of rising commands
    gain_up_se: float
    gain_down: float      # gain of falling commands
    gain_down_se: float
    reversals: int        # reversals of the logged plan along this axis (beyond the noise)
    by_size: tuple[tuple[float, float, float, int], ...] = ()  # (jog size, gain, se, jogs)
    pole: float = 0.0     # the lag's pole and the delay fitted with the band
    delay_frames: int = 0
    ts: float = 0.01      # frame period (s)

    @property
    def delay_lag_s(self) -> float:
        """The fitted delay plus the lag's time constant (s)."""
        a = self.pole
        return self.delay_frames * self.ts + (0.0 if a <= 0 else -self.ts / math.log(a))

    @property
    def gain(self) -> float:
        return 0.5 * (self.gain_up + self.gain_down)

    def identified(self) -> bool:
        """The dead band is told apart from zero (more than twice its standard error)."""
        return math.isfinite(self.width_se) and self.width > 2 * self.width_se


def _fit(c, y, ok, a, d, w):
    p = play(c, w)
    dp = np.diff(p, prepend=p[0])
    up = _lag_delay(np.cumsum(np.maximum(dp, 0.0)), a, d)
    down = _lag_delay(np.cumsum(np.minimum(dp, 0.0)), a, d)
    X = np.stack([np.ones(ok.sum()), up[ok], down[ok]], axis=1)
    theta, *_ = np.linalg.lstsq(X, y[ok], rcond=None)
    r = y[ok] - X @ theta
    return float(r @ r), theta, X


POLES = tuple(np.round(np.arange(0.0, 0.91, 0.05), 2))   # the lag's pole searched jointly with the band
W_COARSE = 4       # the joint search's width grid: every W_COARSE-th point of the fine one


def identify_dead_band(data: LoopData, model: AxisModel, y: np.ndarray | None = None) -> DeadBand:
    """The dead band and the gains per direction and jog size of ``model``'s axis, with its lag and delay.

    The dead band and the lag trade off (a play delays the motion after a reversal as a lag does), so they
    are fitted jointly: the width, the pole (POLES) and the delay (the identified one +- 1 frame) with the
    least residual, the width then refined on the fine grid at that structure. ``y``: the measured pose of
    the axis (default the mocap pose).
    """
    i = model.index
    start = int(np.argmax(np.isfinite(data.c).all(axis=1)))
    c = _fill(data.c[start:, i])
    y = (data.m[:, i] if y is None else y)[start:]
    ok = np.isfinite(y)
    rot = 10.0 if i >= 3 else 1.0  # rad per m: 0.1 m from plate centre to apex
    grid = np.arange(0.0, W_MAX * rot + 1e-12, W_STEP * rot)
    coarse = grid[::W_COARSE]
    delays = [d for d in (model.delay_frames - 1, model.delay_frames, model.delay_frames + 1) if d >= 0]
    # the profile over the structures: per coarse width the least residual over (pole, delay)
    table = np.array([[[_fit(c, y, ok, a, d, w)[0] for w in coarse] for a in POLES] for d in delays])
    di, ai, _ = np.unravel_index(int(np.argmin(table)), table.shape)
    d, a = delays[di], float(POLES[ai])
    profile = table.min(axis=(0, 1))
    rss = np.array([_fit(c, y, ok, a, d, w)[0] for w in grid])
    j = int(np.argmin(rss))
    n = int(ok.sum())
    # the residual is coloured (closed loop, model error): fewer independent samples than frames. Its
    # integrated autocorrelation time tau = 1 + 2 sum rho_k (summed while rho_k > 0, Geyer's initial positive
    # sequence) gives n_eff = n / tau; the variance per independent sample grows alike
    _, theta_j, X_j = _fit(c, y, ok, a, d, float(grid[j]))
    r = y[ok] - X_j @ theta_j
    r = r - r.mean()
    tau = _autocorrelation_time(r)
    sigma2 = rss[j] / max(n - 5, 1) * tau
    width = float(grid[j])
    if 0 < j < len(grid) - 1:  # a parabola through the minimum and its neighbours
        y0, y1, y2 = rss[j - 1], rss[j], rss[j + 1]
        den = y0 - 2 * y1 + y2
        if den > 0:
            width = float(grid[j] + 0.5 * (grid[1] - grid[0]) * (y0 - y2) / den)
    # the widths whose residual, with the lag and delay refitted, lies within one noise variance of the best
    inside = np.concatenate([grid[rss <= rss[j] + sigma2], coarse[profile <= rss[j] + sigma2]])
    width_se = max(0.5 * float(inside.max() - inside.min()), 0.5 * float(grid[1] - grid[0]))
    if j == len(grid) - 1:  # the best width at the search's edge: not a dead band the log can tell
        width_se = math.inf
    _, theta, X = _fit(c, y, ok, a, d, max(width, 0.0))
    cov = np.linalg.pinv(X.T @ X) * sigma2
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    # reversals of the plan along this axis: sign changes of the jogs between plan targets
    jogs = _jogs(data, i)
    signs = [np.sign(j) for j, *_ in jogs]
    reversals = int(sum(1 for s0, s1 in zip(signs[:-1], signs[1:]) if s0 != s1))
    return DeadBand(axis=model.axis, width=max(width, 0.0), width_se=width_se, gain_up=float(theta[1]),
                    gain_up_se=float(se[1]), gain_down=float(theta[2]), gain_down_se=float(se[2]),
                    reversals=reversals, by_size=_gain_by_size(data, i, jogs, max(width, 0.0)),
                    pole=a, delay_frames=int(d), ts=data.ts)


def _autocorrelation_time(r: np.ndarray, max_lag: int = 400) -> float:
    """Integrated autocorrelation time of ``r`` (frames): 1 + 2 sum of its autocorrelations while positive."""
    n = len(r)
    if n < 8:
        return 1.0
    f = np.fft.rfft(r, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[: min(max_lag, n - 1)]
    acf = acf / max(acf[0], 1e-300)
    neg = np.flatnonzero(acf[1:] <= 0)
    stop = (neg[0] + 1) if len(neg) else len(acf)
    return float(max(1.0, 1.0 + 2.0 * acf[1:stop].sum()))


def _jogs(data: LoopData, i: int, min_jog: float = 1e-4) -> list[tuple[float, int, int]]:
    """(jog, first slot, end slot) of the plan steps that move axis i by more than ``min_jog``."""
    out = []
    if data.target is None:
        return out
    for index, k0, k1 in data.steps:
        if index == 0 or k0 < 2:  # step 0: the move to the start pose and its hold, not a jog
            continue
        jog = float(data.target[min(k0 + 2, data.n - 1), i] - data.target[k0 - 2, i])
        if abs(jog) > min_jog and np.isfinite(jog):
            out.append((jog, k0, k1))
    return out


def _gain_by_size(data, i, jogs, width, settled_frac: float = 0.4):
    """Per jog size (to 0.1 mm or 1 mrad): the mean of each jog's settled displacement over its play-corrected
    command change (the last ``settled_frac`` of each step), its standard error and the number of jogs."""
    groups: dict[float, list[float]] = {}
    p = play(_fill(data.c[:, i]), width)
    for jog, k0, k1 in jogs:
        tail = max(3, int((k1 - k0) * settled_frac))
        prev = [k for j, _, k in jogs if k <= k0]
        if not prev:
            continue
        kp_ = prev[-1]
        y0 = np.nanmean(data.m[kp_ - tail:kp_, i])
        y1 = np.nanmean(data.m[k1 - tail:k1, i])
        dp = np.mean(p[k1 - tail:k1]) - np.mean(p[kp_ - tail:kp_])
        if abs(dp) > 0 and np.isfinite(y1 - y0):
            groups.setdefault(round(abs(jog), 4), []).append(float((y1 - y0) / dp))
    out = []
    for size, g in sorted(groups.items()):
        g = np.asarray(g)
        se = float(g.std(ddof=1) / math.sqrt(len(g))) if len(g) > 1 else math.inf
        out.append((size, float(g.mean()), se, len(g)))
    return tuple(out)


__all__ = ["DeadBand", "identify_dead_band", "play"]
