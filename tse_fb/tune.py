"""Gains from a run's log: ``tse-fb tune RUN_DIR_OR_LOG [--out DIR] [--phase-margin 60] [--gains-out FILE]``.

From the loop identified per axis (:mod:`tse_fb.identify`) it designs, with python-control, the
feedback law's gains (:mod:`tse_fb.feedback`), its reference model ``M`` (the loop's delay and lag)
and its feed-forward ``F = G^-1``, for a phase margin, limited by the plate jitter the feedback's
errors would cause and by robustness to a doubled plant error, and writes the report. The loop, the
design rules and the report's contents: docs/tuning.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
from pathlib import Path

# The linear algebra here is many small products, for which BLAS threads only add start-up and, on a busy
# machine, spinning; one thread is faster. (Takes effect when this module is the first to load numpy, as under
# `tse-fb tune`.)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from .config import ConfigError
from .feedback import Gains
from .identify import AXES, ROTATION, AxisModel, Identification, LoopData, display_unit, identify, load_run

SETTLE_TOL_M = 1e-4      # the summary's "enter and stay within 0.1 mm"
SETTLE_TOL_RAD = 1e-3    # 0.1 mm at the 0.1 m from plate centre to apex
JITTER_FRACTION = 0.2    # plate jitter from the feedback's errors: std at most this fraction of the tolerance
BETAS = (0.0, 0.02, 0.05, 0.08, 0.12, 0.16, 0.2, 0.25)
ROBUST_SETTLE_S = 1.0    # with the plant's gain error doubled a jog must still settle within this (the paper's hold)


# --- transfer functions ------------------------------------------------------------

def _poly(m: AxisModel) -> tuple[np.ndarray, np.ndarray]:
    return m.poly()


def controller_poly(kp: float, ki: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """C(z) = Ts z/(z-1) (Kp + Ki Ts z/(z-1)) = Ts z ((Kp + Ki Ts) z - Kp) / (z - 1)^2 as (num, den).

    Without an integral term the common factor (z - 1) is cancelled: Ts Kp z / (z - 1).
    """
    if ki == 0:
        return ts * np.array([kp, 0.0]), np.array([1.0, -1.0])
    return ts * np.array([kp + ki * ts, -kp, 0.0]), np.array([1.0, -2.0, 1.0])


def controller_tf(kp: float, ki: float, ts: float):
    import control as ct
    return ct.tf(*controller_poly(kp, ki, ts), ts)


def loop_tf(fb: AxisModel, kp: float, ki: float):
    """Open loop L = C P_fb."""
    import control as ct
    nc, dc = controller_poly(kp, ki, fb.ts)
    npf, dpf = _poly(fb)
    return ct.tf(np.polymul(nc, npf), np.polymul(dc, dpf), fb.ts)


def _closed(plant: AxisModel, fb: AxisModel, kp: float, ki: float, what: str, ref: AxisModel | None = None,
            ff: float = 1.0):
    """y/r or y/n with the controller's poles at z = 1 cancelled by hand (exact, no numerical near-cancellation)."""
    import control as ct
    return ct.tf(*_closed_poly(plant, fb, kp, ki, what, ref, ff), fb.ts)


def reference_tf(plant: AxisModel, fb: AxisModel, kp: float, ki: float, ref: AxisModel | None = None,
                 ff: float = 1.0):
    """Reference (the ramped plan target) to plate pose: P (F + C M) / (1 + C P_fb), M the reference model
    (or 1), F the feed-forward gain."""
    return _closed(plant, fb, kp, ki, "reference", ref, ff)


def noise_tf(plant: AxisModel, fb: AxisModel, kp: float, ki: float):
    """Feedback-signal noise to plate pose: -P C / (1 + C P_fb)."""
    return _closed(plant, fb, kp, ki, "noise")


def stable(fb: AxisModel, kp: float, ki: float) -> bool:
    """Closed-loop poles inside the unit circle (the roots of Dc Dpf + Nc Npf)."""
    nc, dc = controller_poly(kp, ki, fb.ts)
    npf, dpf = _poly(fb)
    char = np.polyadd(np.polymul(dc, dpf), np.polymul(nc, npf))
    return bool(np.all(np.abs(np.roots(char)) < 1.0 - 1e-9))


def frequency_grid(ts: float, n: int = 3000) -> np.ndarray:
    """Frequencies (rad/s) from 1e-3 rad/s to the Nyquist frequency pi/ts, log spaced."""
    return np.logspace(-3, math.log10(math.pi / ts * 0.9999), n)


def loop_response(fb: AxisModel, kp: float, ki: float, w: np.ndarray | None = None):
    """(magnitude, phase in deg, w) of L on the unit circle, phase continuous from its low-frequency value."""
    w = frequency_grid(fb.ts) if w is None else w
    resp = loop_tf(fb, kp, ki).frequency_response(w)
    h = np.asarray(resp.complex).ravel()
    phase = np.degrees(np.unwrap(np.angle(h)))
    phase -= 360.0 * math.ceil(phase[0] / 360.0)  # low-frequency phase in (-360, 0]: -90 per integrator
    return np.abs(h), phase, w


def margins(fb: AxisModel, kp: float, ki: float) -> dict:
    """Gain margin (ratio, upper: the gain increase to instability), phase margin (deg), crossovers (rad/s).

    python-control's ``stability_margins`` on the loop's frequency response
    (a long dead time makes the polynomial method inaccurate). A loop with an
    integral term has a phase near -180 deg at low frequency; the "lower" gain
    margin found there (a gain *decrease* to instability) is left out.
    """
    import control as ct
    if kp <= 0 and ki <= 0:
        return {"gm": math.inf, "pm_deg": math.inf, "w_gc": 0.0, "w_pc": math.nan}
    mag, phase, w = loop_response(fb, kp, ki)
    gm, pm, _, wpc, wgc, _ = ct.stability_margins((mag, phase, w), returnall=True)
    gm, pm, wpc, wgc = (np.atleast_1d(np.asarray(v, float)) for v in (gm, pm, wpc, wgc))
    ok = np.isfinite(pm) & (wgc > 0)
    w_gc = float(np.max(wgc[ok])) if ok.any() else 0.0
    pm_deg = float(np.min(pm[ok])) if ok.any() else math.inf
    up = np.isfinite(gm) & (gm > 1.0) & (wpc > w_gc)
    return {"gm": float(np.min(gm[up])) if up.any() else math.inf, "pm_deg": pm_deg, "w_gc": w_gc,
            "w_pc": float(np.min(wpc[up])) if up.any() else math.nan}


def bandwidth_hz(plant: AxisModel, fb: AxisModel, kp: float, ki: float) -> float:
    """-3 dB bandwidth of the feedback loop L/(1+L) (Hz)."""
    import control as ct
    if kp <= 0 and ki <= 0:
        return 0.0
    T = ct.feedback(loop_tf(fb, kp, ki), 1)
    w = np.logspace(-2, math.log10(math.pi / fb.ts), 600)
    mag = np.abs(T(np.exp(1j * w * fb.ts)))
    below = np.flatnonzero(mag < 1 / math.sqrt(2))
    return float(w[below[0]] / (2 * math.pi)) if len(below) else float(w[-1] / (2 * math.pi))


def _closed_poly(plant: AxisModel, fb: AxisModel, kp: float, ki: float, what: str, ref: AxisModel | None = None,
                 ff: float = 1.0):
    nc, dc = controller_poly(kp, ki, fb.ts)
    npo, dpo = _poly(plant)
    npf, dpf = _poly(fb)
    nm, dm = _poly(ref) if ref is not None else (np.ones(1), np.ones(1))
    char = np.polyadd(np.polymul(dc, dpf), np.polymul(nc, npf))
    num = np.polymul(npo, dpf)
    if what == "reference":  # P (F Dc Dm + Nc Nm) Dpf / (Dp Dm (Dc Dpf + Nc Npf))
        lead = np.polyadd(ff * np.polymul(dc, dm), np.polymul(nc, nm))
        return np.polymul(num, lead), np.polymul(np.polymul(dpo, dm), char)
    return -np.polymul(num, nc), np.polymul(dpo, char)


def _filter(num: np.ndarray, den: np.ndarray, u: np.ndarray) -> np.ndarray:
    """y = num/den (in z, causal) applied to u from rest: scipy's lfilter on z^-1 coefficients."""
    import scipy.signal
    pad = len(den) - len(num)
    b = np.r_[np.zeros(pad), num] / den[0]
    return scipy.signal.lfilter(b, den / den[0], u)


def _fast_margins(fb: AxisModel, kp: float, ki: float, w: np.ndarray) -> tuple[float, float]:
    """(phase margin deg, upper gain margin) straight from L(e^jwT) on a grid: the search's inner loop."""
    nc, dc = controller_poly(kp, ki, fb.ts)
    npf, dpf = _poly(fb)
    zz = np.exp(1j * w * fb.ts)
    h = np.polyval(np.polymul(nc, npf), zz) / np.polyval(np.polymul(dc, dpf), zz)
    mag = np.abs(h)
    phase = np.degrees(np.unwrap(np.angle(h)))
    phase -= 360.0 * math.ceil(phase[0] / 360.0)
    cross = np.flatnonzero((mag[:-1] >= 1) & (mag[1:] < 1))
    if not len(cross):
        return math.inf, math.inf
    i = cross[-1]
    f = (mag[i] - 1) / (mag[i] - mag[i + 1])
    pm = 180.0 + phase[i] + f * (phase[i + 1] - phase[i])
    k = (phase + 180.0) / 360.0
    pc = np.flatnonzero((np.floor(k[:-1]) != np.floor(k[1:])) & (np.arange(len(w) - 1) > i))
    gm = 1.0 / mag[pc[0]] if len(pc) else math.inf
    return float(pm), float(gm)


def ramp(jog: float, speed: float, ts: float, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """The controller's reference for a jog: a ramp at ``speed`` to ``jog`` then held (ramp_towards, per axis)."""
    t = np.arange(int(round(duration / ts)) + 1) * ts
    r = np.minimum(np.abs(jog), speed * t) * np.sign(jog)
    r[0] = 0.0
    return t, r


def jog_response(plant: AxisModel, fb: AxisModel, kp: float, ki: float, jog: float, speed: float,
                 duration: float = 1.5, fast: bool = False, ref: AxisModel | None = None,
                 ff: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Predicted plate response (relative to the start) to a jog: python-control's forced_response
    (``fast``: the same difference equation through scipy's lfilter, for the search)."""
    t, r = ramp(jog, speed, plant.ts, duration)
    if fast:
        return t, _filter(*_closed_poly(plant, fb, kp, ki, "reference", ref, ff), r)
    import control as ct
    resp = ct.forced_response(reference_tf(plant, fb, kp, ki, ref, ff), t, r)
    return t, np.asarray(resp.outputs, float)


def settle_time(t: np.ndarray, y: np.ndarray, goal: float, tol: float) -> float | None:
    """Time to enter and stay within ``tol`` of ``goal``; None if it never stays."""
    inside = np.abs(y - goal) <= tol
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return float(t[0] if len(outside) == 0 else t[min(outside[-1] + 1, len(t) - 1)])


def noise_jitter(plant: AxisModel, fb: AxisModel, kp: float, ki: float, n: int | None = None) -> float:
    """Standard deviation of the plate motion the feedback signal's errors cause (m or rad).

    The errors are the feedback model's whole residual (``fb.residual_std``: the estimate's noise and its
    wander after motions, which the feedback would chase; ``fb.noise_std`` if unknown) with the colour of
    its AR model (``fb.noise_ar``; white without one): the H2 norm of the noise path -P C / (1 + C P_fb)
    times the residual's own shaping filter.
    """
    if kp <= 0 and ki <= 0:
        return 0.0
    n = n or int(round(4.0 / fb.ts))
    imp = np.zeros(n)
    imp[0] = 1.0
    h = _filter(*_closed_poly(plant, fb, kp, ki, "noise"), imp)
    if fb.noise_ar:
        import scipy.signal
        a = np.r_[1.0, -np.asarray(fb.noise_ar)]
        shape = scipy.signal.lfilter([1.0], a, imp)
        gain = math.sqrt(float(shape @ shape))  # so that the shaped noise has the measured std
        h = scipy.signal.lfilter([1.0], a, h) / gain
    return float((fb.residual_std or fb.noise_std) * math.sqrt(np.sum(h * h)))


# --- the design ------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Prediction:
    """What the models predict for one pair of gains on one axis."""

    kp: float
    ki: float
    stable: bool
    gain_margin: float
    phase_margin_deg: float
    crossover_hz: float
    bandwidth_hz: float
    overshoot_percent: float
    settle_s: float | None
    jitter: float           # plate std from feedback noise (m or rad)
    step_settle_s: float | None = None   # python-control step_info of the unit step (2 %)
    step_overshoot_percent: float | None = None
    ref_delay_s: float = 0.0             # the reference model (tse_fb.feedback): delay and lag time constant
    ref_lag_s: float = 0.0
    ff_gain: float = 1.0                 # the feed-forward gain (tse_fb.feedback)


def _jog_metrics(t, y, jog, tol):
    over = max(0.0, float(np.max(np.sign(jog) * y) - abs(jog))) / abs(jog) * 100.0
    return over, settle_time(t, y, jog, tol)


def reference_model(ts: float, delay_s: float, lag_s: float) -> AxisModel | None:
    """The feedback law's reference model (ref_delay_s, ref_lag_s) as a unit-gain model at sample time ts."""
    if delay_s <= 0 and lag_s <= 0:
        return None
    return AxisModel(axis="x", path="reference", ts=ts, gain=1.0, delay_frames=int(round(delay_s / ts)),
                     pole=math.exp(-ts / lag_s) if lag_s > 0 else 0.0, offset=0.0, noise_std=0.0, fit_percent=100.0,
                     gain_se=0.0, excitation=0.0, samples=0)


def predict(plant: AxisModel, fb: AxisModel, kp: float, ki: float, jog: float, speed: float, tol: float,
            duration: float = 1.5, ref_delay_s: float = 0.0, ref_lag_s: float = 0.0, ff: float = 1.0) -> Prediction:
    """Margins (python-control), bandwidth, the predicted jog and unit step, and the noise jitter for one law."""
    import control as ct
    ref = reference_model(fb.ts, ref_delay_s, ref_lag_s)
    extra = {"ref_delay_s": float(ref_delay_s), "ref_lag_s": float(ref_lag_s), "ff_gain": float(ff)}
    ok = stable(fb, kp, ki)
    if not ok:
        return Prediction(kp=float(kp), ki=float(ki), stable=False, gain_margin=0.0, phase_margin_deg=-math.inf,
                          crossover_hz=math.nan, bandwidth_hz=math.nan, overshoot_percent=math.inf, settle_s=None,
                          jitter=math.inf, **extra)
    mg = margins(fb, kp, ki)
    t, y = jog_response(plant, fb, kp, ki, jog, speed, duration, ref=ref, ff=ff)
    over, settle = _jog_metrics(t, y, jog, tol)
    step_s = step_o = None
    if kp > 0 or ki > 0:
        info = ct.step_info(reference_tf(plant, fb, kp, ki, ref, ff), T=np.arange(int(duration / fb.ts)) * fb.ts)
        step_s, step_o = float(info["SettlingTime"]), float(info["Overshoot"])
    return Prediction(
        kp=float(kp), ki=float(ki), stable=True, gain_margin=float(mg["gm"]), phase_margin_deg=float(mg["pm_deg"]),
        crossover_hz=float(mg["w_gc"]) / (2 * math.pi), bandwidth_hz=bandwidth_hz(plant, fb, kp, ki),
        overshoot_percent=over, settle_s=settle, jitter=noise_jitter(plant, fb, kp, ki),
        step_settle_s=step_s, step_overshoot_percent=step_o, **extra)


def doubled_error(m: AxisModel) -> AxisModel:
    """The model with its gain error doubled: g -> 1 + 2 (g - 1)."""
    return m.with_gain(1.0 + 2.0 * (m.gain - 1.0))


@dataclasses.dataclass(frozen=True)
class AxisDesign:
    axis: str
    tuned: Prediction
    logged: Prediction | None
    doubled: Prediction
    limited_by: str
    jog: float     # the jog the prediction is for (m or rad)
    tol: float     # settling tolerance (m or rad)
    speed: float   # reference speed of the ramp (m/s or rad/s)


def _kp_for_margin(fb: AxisModel, beta: float, pm_target: float, w: np.ndarray) -> float:
    """Largest Kp with Ki = beta Kp^2, a stable loop and phase margin >= pm_target (bisection on log Kp)."""
    def ok(kp):
        ki = beta * kp * kp
        return stable(fb, kp, ki) and _fast_margins(fb, kp, ki, w)[0] >= pm_target

    lo, hi = 1e-3, 0.5 / fb.ts
    if not ok(lo):
        return 0.0
    if ok(hi):
        return hi
    while hi / lo > 1.002:
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def design_axis(plant: AxisModel, fb: AxisModel, pm_target: float = 60.0, speed: float = 0.04, jog: float = 6.35e-3,
                tol: float = SETTLE_TOL_M, max_overshoot: float = 10.0, logged: tuple[float, ...] | None = None,
                min_gain_margin: float = 2.0, use_reference_model: bool = True,
                use_feedforward: bool = True) -> AxisDesign:
    """Kp, Ki (and the reference model) for one axis: the fastest predicted jog at the stated phase margin.

    The reference model is the identified feedback path's own delay and lag
    (``use_reference_model``; else none), the feed-forward gain the inverse of
    its identified gain (``use_feedforward``; else 1). Each candidate is also held to:
    plate jitter from noise <= JITTER_FRACTION of ``tol``, jog overshoot <= 0.8
    ``max_overshoot`` (room for model error) and gain margin >=
    ``min_gain_margin``; ``limited_by`` says which bound set Kp. Of the candidates
    (one per Ki/Kp^2 ratio) the fastest predicted jog wins; a tie (to a frame) goes
    to the one that settles soonest with the plant's gain error doubled. ``logged``:
    (kp, ki[, ref_delay_s, ref_lag_s[, ff_gain]]) of the run, predicted for comparison.
    """
    duration = max(1.5, 3 * abs(jog) / speed)
    ref_delay, ref_lag = (fb.delay_frames * fb.ts, fb.lag_s) if use_reference_model else (0.0, 0.0)
    ref = reference_model(fb.ts, ref_delay, ref_lag)
    ff = 1.0 / fb.gain if use_feedforward and fb.gain > 0 else 1.0
    w = frequency_grid(fb.ts, 1500)
    best = None
    why = f"no gain reaches a {pm_target:g} deg phase margin"
    for beta in BETAS:
        kp = _kp_for_margin(fb, beta, pm_target, w)
        if kp <= 0:
            continue
        limit = "phase margin"
        noise_cap = JITTER_FRACTION * tol

        def jitter_at(k):
            return noise_jitter(plant, fb, k, beta * k * k) if stable(fb, k, beta * k * k) else math.inf

        if jitter_at(kp) > noise_cap:  # the largest Kp the noise allows: bisection (jitter grows with Kp)
            limit = "noise"
            lo, hi = kp * 1e-4, kp
            if jitter_at(lo) > noise_cap:
                why = (f"the feedback's errors ({fb.residual_std or fb.noise_std:.3g}) move the plate by more than "
                       f"{JITTER_FRACTION:g} of the tolerance {tol:.3g} even at Kp {lo:.3g}")
                continue
            while hi / lo > 1.01:
                mid = math.sqrt(lo * hi)
                lo, hi = (mid, hi) if jitter_at(mid) <= noise_cap else (lo, mid)
            kp_pm, kp = kp, lo

            def robust_at(k):  # the jog still settles within ROBUST_SETTLE_S with the gain error doubled
                if not stable(fb, k, beta * k * k):
                    return False
                t2, y2 = jog_response(doubled_error(plant), doubled_error(fb), k, beta * k * k, jog, speed,
                                      duration, fast=True, ref=ref, ff=ff)
                s2 = _jog_metrics(t2, y2, jog, tol)[1]
                return s2 is not None and s2 <= ROBUST_SETTLE_S

            if not robust_at(kp) and robust_at(kp_pm):
                # the noise would leave the loop too slow for a changed plant: take the smallest gain that copes
                lo, hi = kp, kp_pm
                while hi / lo > 1.01:
                    mid = math.sqrt(lo * hi)
                    lo, hi = (lo, mid) if robust_at(mid) else (mid, hi)
                kp, limit = hi, "robustness"
        found = False
        while kp > 1e-3:  # back off for overshoot and gain margin
            ki = beta * kp * kp
            if stable(fb, kp, ki):
                t, y = jog_response(plant, fb, kp, ki, jog, speed, duration, fast=True, ref=ref, ff=ff)
                over, settle = _jog_metrics(t, y, jog, tol)
                if over > 0.8 * max_overshoot:
                    limit = "overshoot"
                    why = f"the jog overshoots {over:.1f} % > {0.8 * max_overshoot:g} % even at Kp {kp:.3g}"
                elif _fast_margins(fb, kp, ki, w)[1] < min_gain_margin:
                    limit = "gain margin"
                else:
                    found = True
                    break
            kp *= 0.95
        if not found:
            continue
        # fastest nominal jog (to within a frame); among equals, the one that copes best with the gain
        # error doubled (the feed-forward then mis-scales the jog and the feedback must make it up)
        t2, y2 = jog_response(doubled_error(plant), doubled_error(fb), kp, ki, jog, speed, duration, fast=True,
                              ref=ref, ff=ff)
        settle2 = _jog_metrics(t2, y2, jog, tol)[1]
        key = (round((settle if settle is not None else math.inf) / fb.ts),
               settle2 if settle2 is not None else math.inf, -kp)
        if best is None or key < best[0]:
            best = (key, kp, ki, limit)
    if best is None:
        raise ConfigError(f"axis {plant.axis}: no gains for the identified loop (gain {fb.gain:.3g}, delay "
                          f"{fb.delay_frames} frames): {why}")
    _, kp, ki, limit = best
    tuned = predict(plant, fb, kp, ki, jog, speed, tol, duration, ref_delay, ref_lag, ff)
    logged_p = predict(plant, fb, *logged[:2], jog, speed, tol, duration, *logged[2:]) if logged else None
    doubled = predict(doubled_error(plant), doubled_error(fb), kp, ki, jog, speed, tol, duration, ref_delay, ref_lag,
                      ff)
    return AxisDesign(axis=plant.axis, tuned=tuned, logged=logged_p, doubled=doubled, limited_by=limit, jog=jog, tol=tol,
                      speed=speed)


# --- measured responses from the log -----------------------------------------------

def measured_jogs(data: LoopData, axis: int, window_s: float = 1.0, min_jog: float = 1e-4):
    """The logged responses to plan steps that moved this axis: (t (n,), [(jog, y - y_start) (n,)], source name).

    Uses the simulation's truth when the log has it, else the mocap pose.
    """
    if data.target is None or not data.steps:
        return None, [], ""
    y = data.truth if data.truth is not None else data.m
    name = "truth" if data.truth is not None else "mocap"
    n = int(round(window_s / data.ts))
    out = []
    for _, k0, k1 in data.steps:
        if k0 < 2 or k0 + n > data.n:
            continue
        before = data.target[k0 - 2, axis]
        after = data.target[min(k0 + 2, data.n - 1), axis]
        others = np.delete(data.target[min(k0 + 2, data.n - 1)] - data.target[k0 - 2], axis)
        jog = after - before
        if not (abs(jog) >= min_jog) or np.any(np.abs(others) > 0.05 * abs(jog)):
            continue
        seg = y[k0:k0 + n, axis]
        base = np.nanmean(y[max(0, k0 - int(0.05 / data.ts)):k0, axis])
        out.append((float(jog), seg - base))
    return np.arange(n) * data.ts, out, name


# --- the run -------------------------------------------------------------------------

def _input_gains(path: Path, gains_file: str | None) -> Gains:
    if gains_file:
        return Gains.from_toml(gains_file)
    run_dir = path if path.is_dir() else path.parent
    cfg = run_dir / "config.toml"
    if cfg.exists():
        from .config import read_toml
        g = read_toml(cfg).get("control", {}).get("gains_file")
        if g and Path(g).exists():
            return Gains.from_toml(g)
    return Gains()


def tune(run: str | Path, out: str | Path | None = None, phase_margin: float = 60.0, gains_out: str | Path | None = None,
         gains_in: str | None = None, axes: tuple[str, ...] = AXES, jog_m: float = 6.35e-3,
         jog_rad: float = math.radians(1.0), plot: bool = True, data: LoopData | None = None,
         reference_model: bool = True, feedforward: bool = True) -> dict:
    """Identify, design, and write gains TOML, text report and PNG. Returns the result as a dict.

    ``gains_in``: the gains whose non-gain fields (limits, speeds) the output
    keeps, and whose untuned axes it keeps (default: the run's gains file, else
    the built-in defaults). ``reference_model``: design the law with the
    identified delay as its reference model (tse_fb.feedback), else without;
    ``feedforward``: set the feed-forward gain to the inverse of the
    identified gain, else keep the input's.
    """
    import time
    clock = [time.perf_counter()]
    timings = {}

    def lap(name):
        clock.append(time.perf_counter())
        timings[name] = round(clock[-1] - clock[-2], 3)

    run = Path(run)
    out = Path(out) if out else (run if run.is_dir() else run.parent) / "tune"
    base = _input_gains(run, gains_in)
    data = data if data is not None else load_run(run)
    lap("read_log")
    ident = identify(data, axes)
    lap("identify")
    logged = None
    if data.kp is not None and data.mode == "closed-loop":
        logged = (data.kp, data.ki)
    designs = {}
    for name in axes:
        i = AXES.index(name)
        rot = ROTATION[i]
        speed = base.ref_rot_speed_rad_s if rot else base.ref_speed_m_s
        run_gains = (float(logged[0][i]), float(logged[1][i])) if logged is not None else (base.kp[i], base.ki[i])
        designs[name] = design_axis(
            ident.plant[name], ident.feedback[name], phase_margin, speed, jog_rad if rot else jog_m,
            SETTLE_TOL_RAD if rot else SETTLE_TOL_M,
            logged=run_gains + (base.ref_delay_s[i], base.ref_lag_s[i], float(base.ff_matrix[i][i])),
            use_reference_model=reference_model, use_feedforward=feedforward)
    lap("design")
    kp, ki = list(base.kp), list(base.ki)
    ref_delay, ref_lag = list(base.ref_delay_s), list(base.ref_lag_s)
    for name, d in designs.items():
        i = AXES.index(name)
        kp[i], ki[i] = round(d.tuned.kp, 3), round(d.tuned.ki, 3)
        ref_delay[i], ref_lag[i] = round(d.tuned.ref_delay_s, 6), round(d.tuned.ref_lag_s, 6)
    ff = feedforward_matrix(ident, base, axes) if feedforward else base.ff_matrix
    note = (f"tse-fb tune {data.source}: {', '.join(axes)} for {phase_margin:g} deg phase margin at "
            f"{data.rate_hz:.0f} Hz" + ("; others kept from the input gains" if len(axes) < 6 else ""))
    gains = dataclasses.replace(base, kp=tuple(kp), ki=tuple(ki), ref_delay_s=tuple(ref_delay),
                                ref_lag_s=tuple(ref_lag), ff_matrix=ff, note=note)
    table = report_table(ident, designs, data)
    out.mkdir(parents=True, exist_ok=True)
    gains_path = Path(gains_out) if gains_out else out / "gains.toml"
    gains_path.parent.mkdir(parents=True, exist_ok=True)
    gains.to_toml(gains_path, header="".join(f"# {line}\n" for line in table.splitlines()) + "\n")
    (out / "tune_report.txt").write_text(table + "\n")
    result = {
        "source": data.source, "rate_hz": data.rate_hz, "mode": data.mode, "feedback_signal": ident.feedback_signal,
        "phase_margin_target_deg": phase_margin, "gains_file": str(gains_path),
        "axes": {name: _axis_json(ident, designs[name]) for name in axes},
    }
    if plot:
        from .tune_report import plot_tuning
        plot_tuning(data, ident, designs, out / "tune_report.png")
        result["report_png"] = str(out / "tune_report.png")
        lap("report")
    result["timings_s"] = timings
    (out / "tune.json").write_text(json.dumps(result, indent=2, default=_json_default))
    result["table"] = table
    return result


def feedforward_matrix(ident: Identification, base: Gains, axes: tuple[str, ...]) -> tuple:
    """F = G^-1: G, the gain matrix of the feedback path (row i: how axis i moves per commanded axis j),
    has the identified gain and couplings in the rows of the tuned axes and, in the others, the rows the
    input gains' F implied (G = F_in^-1)."""
    G = np.linalg.inv(np.asarray(base.ff_matrix, float))
    for name in axes:
        i = AXES.index(name)
        m = ident.feedback[name]
        G[i] = m.coupling
        G[i, i] = m.gain
    F = np.linalg.inv(G)
    F[np.abs(F) < 1e-9] = 0.0
    return tuple(tuple(round(float(v), 6) for v in row) for row in F)


def feedback_error_after_jogs(data: LoopData, axis: int, window_s: float = 0.5, smooth_s: float = 0.05) -> float | None:
    """RMS of (estimate - mocap), smoothed over ``smooth_s`` to quiet the mocap noise, in the ``window_s`` after
    each plan step, about its median over the log (m or rad); None without estimates or steps.

    What the feedback signal gets wrong right after a motion, as the mocap sees it: the loop drives the
    estimate, so the plate cannot settle closer than this, whatever the gains.
    """
    if data.h is None or not data.steps:
        return None
    d = data.h[:, axis] - data.m[:, axis]
    ok = np.isfinite(d)
    if ok.sum() < 10:
        return None
    k = max(1, int(round(smooth_s / data.ts)))
    kernel = np.ones(k) / k
    filled = np.where(ok, d, 0.0)
    smooth = np.convolve(filled, kernel, "same") / np.maximum(np.convolve(ok.astype(float), kernel, "same"), 1e-9)
    smooth[~ok] = np.nan
    base = np.nanmedian(smooth)
    n = int(round(window_s / data.ts))
    rows = np.concatenate([np.arange(k0, min(k0 + n, data.n)) for _, k0, _ in data.steps])
    v = smooth[rows] - base
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v * v))) if len(v) else None


def _json_default(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    raise TypeError(type(v))


def _finite(v):
    if v is None:
        return None
    return float(v) if math.isfinite(v) else None


def _axis_json(ident: Identification, d: AxisDesign) -> dict:
    def model(m: AxisModel):
        return {"gain": m.gain, "gain_se": m.gain_se, "delay_frames": m.delay_frames, "delay_s": m.delay_s,
                "lag_s": m.lag_s, "pole": m.pole, "noise_std": m.noise_std, "fit_percent": m.fit_percent,
                "excitation_ptp": m.excitation, "samples": m.samples, "coupling": list(m.coupling)}

    def pred(p: Prediction | None):
        if p is None:
            return None
        return {k: (_finite(v) if isinstance(v, float) else v) for k, v in dataclasses.asdict(p).items()}

    return {"plant": model(ident.plant[d.axis]), "feedback": model(ident.feedback[d.axis]),
            "tuned": pred(d.tuned), "logged": pred(d.logged), "doubled_gain_error": pred(d.doubled),
            "limited_by": d.limited_by, "jog": d.jog, "settle_tolerance": d.tol}


def _f(v, fmt="{:.3g}", none="-"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return fmt.format(v)


def report_table(ident: Identification, designs: dict[str, AxisDesign], data: LoopData) -> str:
    """The identification and design as a text table (one row per axis)."""
    lines = [f"tse-fb tune: {data.source}",
             f"{data.n} frames at {data.rate_hz:.1f} Hz ({data.n * data.ts:.1f} s), mode {data.mode or '?'}, "
             f"feedback signal: {ident.feedback_signal}"]
    if data.left_out:
        lines.append(f"left out: {data.left_out} frames ({data.left_out * data.ts:.1f} s) where the drives were not "
                     f"enabled or a command had no pose")
    lines.append("")
    hdr = ["axis", "gain", "delay", "lag ms", "noise", "fit %", "fb gain", "fb delay", "fb fit %",
           "Kp 1/s", "Ki 1/s2", "ref ms", "ff", "PM deg", "GM", "BW Hz", "over %", "settle s", "logged settle s",
           "2x err PM/settle", "limit"]
    rows = []
    for name, d in designs.items():
        i = AXES.index(name)
        unit, scale = display_unit(i)
        p, fb, t = ident.plant[name], ident.feedback[name], d.tuned
        rows.append([
            name, f"{p.gain:.4f}", f"{p.delay_frames}", f"{p.lag_s * 1e3:.1f}", f"{p.noise_std * scale:.3f} {unit}",
            f"{p.fit_percent:.1f}", f"{fb.gain:.4f}", f"{fb.delay_frames}", f"{fb.fit_percent:.1f}",
            f"{t.kp:.2f}", f"{t.ki:.2f}", f"{t.ref_delay_s * 1e3:.0f}+{t.ref_lag_s * 1e3:.1f}", f"{t.ff_gain:.4f}",
            _f(t.phase_margin_deg, "{:.1f}"), _f(t.gain_margin, "{:.2f}"),
            _f(t.bandwidth_hz, "{:.2f}"), _f(t.overshoot_percent, "{:.1f}"), _f(t.settle_s, "{:.3f}", "never"),
            _f(d.logged.settle_s if d.logged else None, "{:.3f}", "never"),
            (f"{d.doubled.phase_margin_deg:.1f}/{_f(d.doubled.settle_s, '{:.2f}', 'never')}" if d.doubled.stable
             else "UNSTABLE"), d.limited_by])
    w = [max(len(h), *(len(r[j]) for r in rows)) for j, h in enumerate(hdr)]
    lines.append("  ".join(h.rjust(w[j]) for j, h in enumerate(hdr)))
    for r in rows:
        lines.append("  ".join(c.rjust(w[j]) for j, c in enumerate(r)))
    errs = []
    for name in designs:
        i = AXES.index(name)
        e = feedback_error_after_jogs(data, i)
        if e is not None:
            unit, scale = display_unit(i)
            errs.append(f"{name} {e * scale:.3f} {unit}")
    if errs:
        lines += ["", "feedback signal minus mocap (smoothed 50 ms) in the 0.5 s after each step, RMS: " + ", ".join(errs),
                  "(the loop drives the estimate: the plate settles no closer than this, whatever the gains)"]
    lines += ["", "gain/delay/lag/noise/fit: plant, commanded pose -> mocap pose; fb: commanded pose -> feedback signal.",
              "delay in frames; ref: the law's reference model, delay + lag time constant (ms); ff: its "
              "feed-forward gain on the axis (the diagonal of F = G^-1, couplings in the gains file).",
              "settle: predicted jog (6.35 mm or 1 deg, ramped reference) into 0.1 mm (1 mrad).",
              "logged settle: the same prediction for the gains the run used; 2x err: phase margin and settle "
              "with the plant's gain error doubled (the feed-forward left as tuned)."]
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="run folder (with log.mcap) or an MCAP log")
    p.add_argument("--out", help="report folder (default RUN/tune)")
    p.add_argument("--phase-margin", type=float, default=60.0, help="phase margin to design for (deg, default 60)")
    p.add_argument("--gains-out", help="gains TOML to write (default OUT/gains.toml)")
    p.add_argument("--gains", help="gains TOML whose limits and speeds to keep (default: the run's, else built-in)")
    p.add_argument("--axes", default=",".join(AXES), help="axes to tune, comma separated (default all six)")
    p.add_argument("--no-reference-model", dest="reference_model", action="store_false",
                   help="design the plain law (error against the undelayed reference)")
    p.add_argument("--no-feedforward", dest="feedforward", action="store_false",
                   help="keep the input's feed-forward matrix (default: the inverse of the identified gains)")
    p.add_argument("--no-plot", dest="plot", action="store_false", help="skip the PNG report")


def main(args: argparse.Namespace) -> int:
    axes = tuple(a.strip() for a in args.axes.split(",") if a.strip())
    bad = [a for a in axes if a not in AXES]
    if bad:
        raise ConfigError(f"--axes: unknown axis {bad[0]!r} (axes are {', '.join(AXES)})")
    if not 0 < args.phase_margin < 90:
        raise ConfigError(f"--phase-margin = {args.phase_margin} must be between 0 and 90 degrees")
    result = tune(args.run, args.out, args.phase_margin, args.gains_out, args.gains, axes, plot=args.plot,
                  reference_model=args.reference_model, feedforward=args.feedforward)
    print(result["table"])
    print(f"gains: {result['gains_file']}")
    if "report_png" in result:
        print(f"report: {result['report_png']}")
    return 0


__all__ = ["AxisDesign", "Prediction", "design_axis", "loop_tf", "margins", "predict", "reference_tf", "tune"]
