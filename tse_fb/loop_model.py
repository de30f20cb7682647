"""The modelled feedback loop of one pose axis: transfer functions, margins and predicted responses.

At the mocap frame period ``Ts`` (python-control, ``dt = Ts``), the feedback
law (:mod:`tse_fb.feedback`) commands ``c = F r + C(z) e`` with ``e = M(r) - y_fb``
and::

    C(z) = Ts z / (z - 1) * (K_p + K_i Ts z / (z - 1))

The identified models (:mod:`tse_fb.identify`) give the feedback signal
``y_fb = P_fb(z) c`` and the plate as the cameras see it ``y = P(z) c``::

    loop            L = C P_fb                          (margins, Bode)
    reference       y / r = P (F + C M) / (1 + C P_fb)   (the jog response)
    noise           y / n = -P C / (1 + C P_fb)          (feedback-signal errors into the plate)

:mod:`tse_fb.tune` designs gains with these; :mod:`tse_fb.tune_report` plots them.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .identify import AxisModel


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


def fast_margins(fb: AxisModel, kp: float, ki: float, w: np.ndarray) -> tuple[float, float]:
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


# --- predictions for one law ---------------------------------------------------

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


def jog_metrics(t, y, jog, tol):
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
    over, settle = jog_metrics(t, y, jog, tol)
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


__all__ = ["AxisDesign", "Prediction", "bandwidth_hz", "controller_poly", "doubled_error", "fast_margins", "frequency_grid",
           "jog_metrics", "jog_response", "loop_response", "loop_tf", "margins", "noise_jitter", "predict", "ramp",
           "reference_model", "reference_tf", "settle_time", "stable"]
