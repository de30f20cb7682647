"""Gains from a run's log: ``tse-fb tune RUN_DIR_OR_LOG [--out DIR] [--phase-margin 60] [--gains-out FILE]``.

From the loop identified per axis (:mod:`tse_fb.identify`) it designs, with python-control, the
feedback law's gains (:mod:`tse_fb.feedback`), its reference model ``M`` (the loop's delay and lag)
and its feed-forward ``F = G^-1``, for a phase margin, limited by the plate jitter the feedback's
errors would cause and by robustness to a doubled plant error, and writes the report. The loop, the
design rules and the report's contents: docs/tuning.md. The loop
being designed (plant, feedback path, loop and reference transfer functions) is
:mod:`tse_fb.loop_model`; the PNG report is :mod:`tse_fb.tune_report`.
"""
from __future__ import annotations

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
from .deadband import DeadBand, _jogs, identify_dead_band
from .identify import (AXES, ROTATION, AxisModel, ExcitationError, Identification, LoopData,
                       display_unit, identify, load_run)
from .jog_sim import JogResult, SimPlant, logged_goal, simulate, variants
from .jog_sim import jog_metrics as plan_jog_metrics
from .loop_model import (AxisDesign, Prediction, doubled_error, fast_margins, frequency_grid, jog_metrics, jog_response,
                         noise_jitter, predict, reference_model, stable)
from .tune_report import plot_tuning

SETTLE_TOL_M = 1e-4      # the summary's "enter and stay within 0.1 mm"
SETTLE_TOL_RAD = 1e-3    # 0.1 mm at the 0.1 m from plate centre to apex
JITTER_FRACTION = 0.2    # plate jitter from the feedback's errors: std at most this fraction of the tolerance
BETAS = (0.0, 0.02, 0.05, 0.08, 0.12, 0.16, 0.2, 0.25)
ROBUST_SETTLE_S = 1.0    # with the plant's gain error doubled a jog must still settle within this (the paper's hold)


# --- the design ------------------------------------------------------------------

def _kp_for_margin(fb: AxisModel, beta: float, pm_target: float, w: np.ndarray) -> float:
    """Largest Kp with Ki = beta Kp^2, a stable loop and phase margin >= pm_target (bisection on log Kp)."""
    def ok(kp):
        ki = beta * kp * kp
        return stable(fb, kp, ki) and fast_margins(fb, kp, ki, w)[0] >= pm_target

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
                s2 = jog_metrics(t2, y2, jog, tol)[1]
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
                over, settle = jog_metrics(t, y, jog, tol)
                if over > 0.8 * max_overshoot:
                    limit = "overshoot"
                    why = f"the jog overshoots {over:.1f} % > {0.8 * max_overshoot:g} % even at Kp {kp:.3g}"
                elif fast_margins(fb, kp, ki, w)[1] < min_gain_margin:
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
        settle2 = jog_metrics(t2, y2, jog, tol)[1]
        key = (round(settle / fb.ts) if settle is not None else math.inf,
               settle2 if settle2 is not None else math.inf, -kp)
        if best is None or key < best[0]:
            best = (key, kp, ki, limit)
    if best is None:
        if not logged:
            raise ConfigError(f"axis {plant.axis}: no gains for the identified loop (gain {fb.gain:.3g}, delay "
                              f"{fb.delay_frames} frames): {why}")
        # the linear model finds nothing within its bounds: its analysis is of the run's gains, and the check
        # through the loop (which judges the logged jogs themselves) decides
        kp, ki = logged[:2]
        ref_delay, ref_lag, ff = tuple(logged[2:5]) if len(logged) >= 5 else (0.0, 0.0, 1.0)
        limit = f"linear model: {why}"
    else:
        _, kp, ki, limit = best
    tuned = predict(plant, fb, kp, ki, jog, speed, tol, duration, ref_delay, ref_lag, ff)
    logged_p = predict(plant, fb, *logged[:2], jog, speed, tol, duration, *logged[2:]) if logged else None
    doubled = predict(doubled_error(plant), doubled_error(fb), kp, ki, jog, speed, tol, duration, ref_delay, ref_lag,
                      ff)
    return AxisDesign(axis=plant.axis, tuned=tuned, logged=logged_p, doubled=doubled, limited_by=limit, jog=jog, tol=tol,
                      speed=speed)


# --- the design that checks itself ------------------------------------------------

SIM_OVERSHOOT_FRACTION = 0.6   # simulated overshoot at most this fraction of the allowed (room for model error)
KP_STEPS = 14                  # candidate Kp per (Ki ratio, feed-forward), geometric up to the phase-margin limit
CHECK_BETAS = (0.0, 0.05, 0.12, 0.2)


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One law for an axis and what the identified plant (and its variants) do under it on the logged jogs."""

    kp: float
    ki: float
    ff: float
    ref_delay_s: float
    ref_lag_s: float
    nominal: JogResult | None = None
    worst_s: float = math.inf        # slowest jog over the plant's variants (unsettled: the step's hold)
    mean_s: float = math.inf         # mean settle over the variants (unsettled counted at the hold)
    overshoot: float = math.inf      # largest overshoot over the variants (% of the jog)
    settled_all: bool = False        # every jog settled in every variant


@dataclasses.dataclass(frozen=True)
class AxisCheck:
    """The self-check of one axis: the dead band, the current gains measured and simulated, the choice."""

    axis: str
    band: DeadBand
    current: Candidate
    measured: JogResult               # the logged jogs with the run's gains
    chosen: Candidate
    kept_current: bool
    limited_by: str
    why_kept: str = ""
    ranked: tuple = ()                # the candidates that passed the fast check, best first
    loop: dict | None = None          # the check through the real loop (programs.tune_check)

    def as_json(self) -> dict:
        def cand(c: Candidate):
            return {"kp": c.kp, "ki": c.ki, "ff": c.ff, "ref_delay_s": c.ref_delay_s, "ref_lag_s": c.ref_lag_s,
                    "predicted_worst_s": _finite(c.worst_s), "predicted_mean_s": _finite(c.mean_s),
                    "predicted_overshoot_percent": _finite(c.overshoot), "settled_all": c.settled_all,
                    "nominal_settle_s": list(c.nominal.settle_s) if c.nominal else None}
        b = self.band
        return {"dead_band": b.width, "dead_band_se": _finite(b.width_se), "gain_up": b.gain_up,
                "gain_up_se": b.gain_up_se, "gain_down": b.gain_down, "gain_down_se": b.gain_down_se,
                "gain_by_jog_size": [list(v) for v in b.by_size], "reversals": b.reversals,
                "current": cand(self.current), "chosen": cand(self.chosen), "kept_current": self.kept_current,
                "limited_by": self.limited_by, "why_kept": self.why_kept,
                "measured_settle_s": list(self.measured.settle_s), "measured_worst_s": self.measured.worst_s,
                "measured_mean_s": self.measured.mean_s, "measured_overshoot_percent": self.measured.max_overshoot,
                "loop": self.loop}


def excited_axes(data: LoopData) -> tuple[tuple[str, ...], dict[str, str]]:
    """The axes the log excites enough to identify (:func:`tse_fb.identify.identify`'s own checks), and
    why the others were left. Raises ExcitationError naming every axis when none is."""
    chosen, left = [], {}
    for name in AXES:
        try:
            identify(data, (name,))
            chosen.append(name)
        except ExcitationError as exc:
            left[name] = str(exc)
    if not chosen:
        raise ExcitationError("all", "no axis is excited enough to tune: " + "; ".join(
            left.values()) + ". Use a log with jogs (experiments/paper_jog.toml, "
            "experiments/identify.toml)")
    return tuple(chosen), left


def _evaluate(c: Candidate, goal, jogs, ts, plants, speed, ilim, tol) -> Candidate:
    results = []
    for s, p in enumerate(plants):
        y = simulate(goal, ts, p, c.kp, c.ki, c.ff, c.ref_delay_s, c.ref_lag_s, speed, ilim, seed=s)
        results.append(plan_jog_metrics(y, goal, jogs, ts, tol))
    return dataclasses.replace(
        c, nominal=results[0], worst_s=max(r.worst_s for r in results),
        mean_s=float(np.mean([r.mean_s for r in results])), overshoot=max(r.max_overshoot for r in results),
        settled_all=all(r.settled == len(jogs) for r in results))


def check_axis(data: LoopData, ident: Identification, name: str, design: AxisDesign, base: Gains,
               logged: tuple | None, pm_target: float, feedforward: bool = True,
               max_overshoot: float = 10.0) -> AxisCheck:
    """Choose the axis' gains by simulating the identified plant (with its dead band, and varied within
    its uncertainty) on the logged jogs; never slower in the worst jog than the run's gains measured.

    Candidates: Ki = beta Kp^2 for beta in CHECK_BETAS, Kp up to the phase-margin limit, the feed-forward
    the inverse of the gain identified beside the dead band (or the input's), the reference model the
    feedback path's delay and lag. The one with the least mean settle over the variants wins among those
    that settle every jog in every variant with overshoot <= SIM_OVERSHOOT_FRACTION of ``max_overshoot``.
    """
    i = AXES.index(name)
    plant, fb = ident.plant[name], ident.feedback[name]
    rot = ROTATION[i]
    tol = SETTLE_TOL_RAD if rot else SETTLE_TOL_M
    speed = base.ref_rot_speed_rad_s if rot else base.ref_speed_m_s
    ilim = base.integral_limit[i]
    band = identify_dead_band(data, plant)
    jogs = _jogs(data, i)
    goal = logged_goal(data, i)
    sim = SimPlant.from_models(plant, fb, band)
    plants = variants(sim, band)
    y_meas = data.truth[:, i] if data.truth is not None else data.m[:, i]
    measured = plan_jog_metrics(y_meas, goal, jogs, data.ts, tol, smooth=1 if data.truth is not None else 5)
    run_kp, run_ki = ((float(logged[0][i]), float(logged[1][i])) if logged is not None else (base.kp[i], base.ki[i]))
    current = _evaluate(Candidate(run_kp, run_ki, float(base.ff_matrix[i][i]), base.ref_delay_s[i], base.ref_lag_s[i]),
                        goal, jogs, data.ts, plants, speed, ilim, tol)
    ref_delay, ref_lag = fb.delay_frames * fb.ts, fb.lag_s
    ffs = [float(base.ff_matrix[i][i])]
    if feedforward and band.gain > 0:
        ffs.insert(0, 1.0 / band.gain)
    w = frequency_grid(fb.ts, 1500)
    best, fail_after, oks, allc = None, {}, [], []
    for beta in CHECK_BETAS:
        kp_max = _kp_for_margin(fb, beta, pm_target, w)
        if kp_max <= 0:
            continue
        for ff in ffs:
            prev_ok = None
            for kp in np.geomspace(min(2.0, kp_max), kp_max, KP_STEPS):
                ki = beta * kp * kp
                if fast_margins(fb, kp, ki, w)[1] < 2.0:
                    why = "gain margin"
                else:
                    c = _evaluate(Candidate(float(kp), float(ki), ff, ref_delay, ref_lag), goal, jogs, data.ts,
                                  plants, speed, ilim, tol)
                    why = ("overshoot" if c.overshoot > SIM_OVERSHOOT_FRACTION * max_overshoot
                           else "" if c.settled_all else "dead band+noise")
                if why != "gain margin":  # the real loop judges these too (the fast check's plant is simpler)
                    allc.append(((why != "", round(c.mean_s / data.ts), c.worst_s, -kp), c))
                if why:
                    if prev_ok is not None:
                        fail_after.setdefault(id(prev_ok), why)
                    continue
                prev_ok = c
                fail_after[id(c)] = "phase margin" if kp >= kp_max * 0.999 else ""
                key = (round(c.mean_s / data.ts), c.worst_s, -kp)
                oks.append((key, c))
                if best is None or key < best[0]:
                    best = (key, c)
    limit = (fail_after.get(id(best[1])) or "no faster above") if best else "-"
    bar = measured.worst_s if jogs else current.worst_s
    ranked = tuple(c for _, c in sorted(allc, key=lambda kc: kc[0]))
    if best is None:
        return AxisCheck(name, band, current, measured, current, True, "-",
                         "no candidate settles every logged jog in every variant of the plant", ranked=ranked)
    chosen = best[1]
    if chosen.worst_s > bar or chosen.mean_s >= current.mean_s:
        return AxisCheck(name, band, current, measured, current, True, limit, ranked=ranked, why_kept=
                         f"the best candidate's predicted worst jog {chosen.worst_s:.3f} s (mean {chosen.mean_s:.3f} s) "
                         f"is no better than the current gains' (measured worst {bar:.3f} s, predicted mean "
                         f"{current.mean_s:.3f} s)")
    return AxisCheck(name, band, current, measured, chosen, False, limit, ranked=ranked)


# --- plain output ---------------------------------------------------------------------

def plain_table(data: LoopData, ident: Identification, checks: dict[str, AxisCheck], skipped: dict[str, str],
                gains_path: Path) -> str:
    """Per axis: old and new gains, predicted and logged settle and overshoot, what limited the gain; the
    axes left and why; the command to use the gains."""
    lines = [f"tse-fb tune: {data.source}",
             f"{data.n * data.ts:.1f} s at {data.rate_hz:.0f} Hz, {data.mode or 'mode ?'}, feedback: "
             f"{ident.feedback_signal}" + (f"; {data.note}" if getattr(data, "note", "") else ""), ""]
    hdr = ["axis", "Kp old>new", "Ki old>new", "ff old>new", "worst s logged/pred", "mean s logged/pred",
           "over % logged/pred", "limit"]
    rows = []
    for name, c in checks.items():
        o, n = c.current, c.chosen
        rows.append([name, f"{o.kp:.3g}>{n.kp:.3g}", f"{o.ki:.3g}>{n.ki:.3g}", f"{o.ff:.3f}>{n.ff:.3f}",
                     f"{c.measured.worst_s:.2f}/{n.worst_s:.2f}", f"{c.measured.mean_s:.2f}/{n.mean_s:.2f}",
                     f"{c.measured.max_overshoot:.1f}/{n.overshoot:.1f}",
                     "kept (see below)" if c.kept_current else c.limited_by])
    w = [max(len(h), *(len(r[j]) for r in rows)) for j, h in enumerate(hdr)]
    lines.append("  ".join(h.ljust(w[j]) for j, h in enumerate(hdr)))
    lines += ["  ".join(v.ljust(w[j]) for j, v in enumerate(r)) for r in rows]
    lines.append("")
    for name, c in checks.items():
        b = c.band
        unit, scale = display_unit(AXES.index(name))
        se = f"{b.width_se * scale * 1e3:.0f}" if math.isfinite(b.width_se) else "?"
        size = ", ".join(f"{s * scale:.3g} {unit}: {g:.4f}" + (f" +- {e:.4f}" if math.isfinite(e) else "") + f" ({k})"
                         for s, g, e, k in b.by_size)
        lines.append(f"{name}: dead band {b.width * scale * 1e3:.0f} +- {se} u{unit[1:] if unit == 'mm' else 'rad'}"
                     f"{'' if b.identified() else ' (not told from zero)'} over {b.reversals} reversals; "
                     f"gain up {b.gain_up:.4f} +- {b.gain_up_se:.4f}, down {b.gain_down:.4f} +- {b.gain_down_se:.4f}"
                     + (f"; by jog size {size}" if size else ""))
        if c.kept_current:
            lines.append(f"   {name} keeps the current gains: {c.why_kept}")
    for name, why in skipped.items():
        lines.append(f"{name}: not tuned, {why}")
    lines += ["", "worst/mean: settle into the tolerance of the logged jogs (unsettled counted at the hold); logged: "
                  "measured with the run's gains; pred: the identified plant (dead band, gain per direction, delay, "
                  "noise) simulated with the new gains, worst over the plant varied within 2 standard errors.",
              "", f"use the gains:  tse-fb experiment run PLAN --gains {gains_path}   (or [control] gains_file = "
                  f"\"{gains_path}\" in the config)"]
    return "\n".join(lines)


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
         gains_in: str | None = None, axes: tuple[str, ...] | None = None, jog_m: float = 6.35e-3,
         jog_rad: float = math.radians(1.0), plot: bool = True, data: LoopData | None = None,
         reference_model: bool = True, feedforward: bool = True, prefix: str | None = None,
         verify=None) -> dict:
    """Identify, design, and write gains TOML, text report and PNG. Returns the result as a dict.

    ``gains_in``: the gains whose non-gain fields (limits, speeds) the output
    keeps, and whose untuned axes it keeps (default: the run's gains file, else
    the built-in defaults). ``reference_model``: design the law with the
    identified delay as its reference model (tse_fb.feedback), else without;
    ``feedforward``: set the feed-forward gain to the inverse of the
    identified gain, else keep the input's. ``verify``: the check through the real loop,
    ``verify(run, data, ident, checks, base, current_gains, pm_target=phase_margin) -> checks`` (programs.tune_check.loop_verify, which
    ``tse-fb tune`` passes); without it only the fast check (tse_fb.jog_sim) chooses.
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
    data = data if data is not None else load_run(run, prefix=prefix)
    lap("read_log")
    skipped: dict[str, str] = {}
    if axes is None:
        axes, skipped = excited_axes(data)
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
    checks = {name: check_axis(data, ident, name, designs[name], base, logged, phase_margin, feedforward)
              for name in axes}
    lap("self_check")
    current_gains = base if logged is None else dataclasses.replace(
        base, kp=tuple(float(v) for v in logged[0]), ki=tuple(float(v) for v in logged[1]))
    if verify is not None and data.target is not None and data.steps:
        checks = verify(run, data, ident, checks, base, current_gains, pm_target=phase_margin)
    lap("loop_check")
    # the report's loop analysis (margins, Bode, the predicted jog) for the gains chosen, not the linear design's
    for name, chk in checks.items():
        d, c = designs[name], chk.chosen
        duration = max(1.5, 3 * abs(d.jog) / d.speed)
        tuned = predict(ident.plant[name], ident.feedback[name], c.kp, c.ki, d.jog, d.speed, d.tol, duration,
                        c.ref_delay_s, c.ref_lag_s, c.ff)
        doubled = predict(doubled_error(ident.plant[name]), doubled_error(ident.feedback[name]), c.kp, c.ki, d.jog,
                          d.speed, d.tol, duration, c.ref_delay_s, c.ref_lag_s, c.ff)
        designs[name] = dataclasses.replace(d, tuned=tuned, doubled=doubled,
                                            limited_by="kept" if chk.kept_current else chk.limited_by)
    kp, ki = list(base.kp), list(base.ki)
    ref_delay, ref_lag = list(base.ref_delay_s), list(base.ref_lag_s)
    ff_gain = {}
    for name, chk in checks.items():
        i = AXES.index(name)
        c = chk.chosen
        kp[i], ki[i] = round(c.kp, 3), round(c.ki, 3)
        ref_delay[i], ref_lag[i] = round(c.ref_delay_s, 6), round(c.ref_lag_s, 6)
        ff_gain[name] = c.ff
    # every tuned axis' row of F holds the identified couplings (an axis that keeps its gains keeps its own
    # feed-forward gain, but other axes' jogs must not disturb it); the loop check ran this F
    ff = feedforward_matrix(ident, base, axes, ff_gain)
    note = (f"tse-fb tune {data.source}: {', '.join(axes)} for {phase_margin:g} deg phase margin at "
            f"{data.rate_hz:.0f} Hz" + ("; others kept from the input gains" if len(axes) < 6 else "")
            + "".join(f"; {k} kept the current gains" for k, c in checks.items() if c.kept_current))
    gains = dataclasses.replace(base, kp=tuple(kp), ki=tuple(ki), ref_delay_s=tuple(ref_delay),
                                ref_lag_s=tuple(ref_lag), ff_matrix=ff, ff_gain_states=False,
                                model_gain=model_gain(ident, axes), note=note)
    out.mkdir(parents=True, exist_ok=True)
    gains_path = Path(gains_out) if gains_out else out / "gains.toml"
    table = plain_table(data, ident, checks, skipped, gains_path)
    details = report_table(ident, designs, data)
    gains_path.parent.mkdir(parents=True, exist_ok=True)
    gains.to_toml(gains_path, header="".join(f"# {line}\n" for line in table.splitlines()) + "\n")
    (out / "tune_report.txt").write_text(table + "\n\n" + details + "\n")
    result = {
        "source": data.source, "rate_hz": data.rate_hz, "mode": data.mode, "feedback_signal": ident.feedback_signal,
        "phase_margin_target_deg": phase_margin, "gains_file": str(gains_path),
        "axes": {name: dict(_axis_json(ident, designs[name]), check=checks[name].as_json()) for name in axes},
        "skipped_axes": skipped,
    }
    if plot:
        plot_tuning(data, ident, designs, out / "tune_report.png", checks)
        result["report_png"] = str(out / "tune_report.png")
        lap("report")
    result["timings_s"] = timings
    (out / "tune.json").write_text(json.dumps(result, indent=2, default=_json_default))
    result["table"] = table
    return result


def feedforward_matrix(ident: Identification, base: Gains, axes: tuple[str, ...],
                       ff_gain: dict[str, float] | None = None) -> tuple:
    """F = G^-1: G, the gain matrix of the feedback path (row i: how axis i moves per commanded axis j),
    has the identified gain and couplings in the rows of the tuned axes and, in the others, the rows the
    input gains' F implied (G = F_in^-1)."""
    G = np.linalg.inv(np.asarray(base.ff_matrix, float))
    for name in axes:
        i = AXES.index(name)
        m = ident.feedback[name]
        G[i] = m.coupling
        G[i, i] = m.gain if ff_gain is None else 1.0 / ff_gain[name]
    F = np.linalg.inv(G)
    F[np.abs(F) < 1e-9] = 0.0
    return tuple(tuple(round(float(v), 6) for v in row) for row in F)


def model_gain(ident: Identification, axes) -> tuple:
    """The plant's identified translation gain matrix (3x3 row-major; row i: how axis i of the plate moves per
    commanded model motion of x, y, z: the gain on the diagonal, the couplings beside it), for the gains file's
    ``model_gain`` (the estimator's gain states start there); () unless x, y and z were all identified."""
    if not all(a in axes for a in AXES[:3]):
        return ()
    G = np.zeros((3, 3))
    for i, name in enumerate(AXES[:3]):
        m = ident.plant[name]
        G[i] = np.asarray(m.coupling, float)[:3]
        G[i, i] = m.gain
    return tuple(round(float(v), 6) for v in G.ravel())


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


__all__ = ["design_axis", "tune"]
