"""The tuning report (PNG): per axis, the Bode plot of the loop and the step responses, predicted against measured.

Columns: (1) Bode plot of the loop ``L = C P_fb`` (python-control's
``bode_plot``) for the tuned and the logged gains; (2) the identified plant
model driven by the logged command against the logged mocap pose, around the
largest commanded step of the axis (how well the model predicts the log);
(3) the jog response: measured in the run (truth in simulation, else mocap;
the mean over the run's jogs of this axis, normalised) against the model's
prediction for the logged gains, and the prediction for the tuned gains, with
the settling band.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .identify import AXES, Identification, LoopData, display_unit
from .loop_model import AxisDesign, jog_response, loop_tf, reference_model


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


def _model_window(data: LoopData, ident: Identification, axis: int, span_s: float = 1.5):
    """(t, measured, predicted) around the largest commanded step of an axis, from the plant model on the log."""
    name = AXES[axis]
    model = ident.plant[name]
    start = int(np.argmax(np.isfinite(data.c).all(axis=1)))
    pred = model.predict(data.c[start:])
    c = data.c[start:, axis]
    y = data.m[start:, axis]
    n = int(round(span_s / data.ts))
    # the window after the largest change of the command over 0.2 s
    w = max(1, int(round(0.2 / data.ts)))
    if len(c) <= n + w:
        k0 = 0
    else:
        jump = np.abs(c[w:] - c[:-w])
        k0 = int(np.argmax(jump[: len(jump) - n])) if len(jump) > n else 0
        k0 = max(0, k0 - int(round(0.2 / data.ts)))
    sl = slice(k0, min(len(c), k0 + n))
    t = np.arange(sl.stop - sl.start) * data.ts
    return t, y[sl], pred[sl], c[sl]


def plot_tuning(data: LoopData, ident: Identification, designs: dict[str, AxisDesign], path: str | Path,
                checks: dict | None = None) -> Path:
    """Write the report PNG; returns its path."""
    import control as ct
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.gridspec import GridSpec

    names = list(designs)
    fig = plt.figure(figsize=(17, 4.2 * len(names)))
    # fixed margins (a constrained layout of 4 panels x 6 axes costs seconds of text measuring)
    gs = GridSpec(2 * len(names), 3, figure=fig, width_ratios=[1.1, 1, 1], left=0.05, right=0.985,
                  top=1 - 0.6 / (4.2 * len(names)), bottom=0.45 / (4.2 * len(names)), wspace=0.22,
                  hspace=0.55)
    w_lim = [0.05, math.pi / data.ts]
    for row, name in enumerate(names):
        i = AXES.index(name)
        d = designs[name]
        unit, scale = display_unit(i)
        fb = ident.feedback[name]
        plant = ident.plant[name]

        # (1) Bode
        ax_m = fig.add_subplot(gs[2 * row, 0])
        ax_p = fig.add_subplot(gs[2 * row + 1, 0], sharex=ax_m)
        systems, labels = [loop_tf(fb, d.tuned.kp, d.tuned.ki)], [f"tuned Kp {d.tuned.kp:.3g} Ki {d.tuned.ki:.3g}"]
        if d.logged is not None and (d.logged.kp > 0 or d.logged.ki > 0):
            systems.append(loop_tf(fb, d.logged.kp, d.logged.ki))
            labels.append(f"logged Kp {d.logged.kp:.3g} Ki {d.logged.ki:.3g}")
        ct.bode_plot(systems, ax=np.array([[ax_m], [ax_p]]), label=labels, dB=True, omega_limits=w_lim,
                     display_margins=False, title="")
        ax_m.set_title(f"{name}: loop C P_fb, PM {d.tuned.phase_margin_deg:.1f} deg, GM {d.tuned.gain_margin:.2f}, "
                       f"crossover {d.tuned.crossover_hz:.2f} Hz", fontsize=9)
        ax_m.axhline(0, color="k", lw=0.6)
        ax_p.axhline(-180, color="k", lw=0.6)
        ax_m.legend(fontsize=7, loc="lower left")
        ax_p.set_ylim(max(ax_p.get_ylim()[0], -720), ax_p.get_ylim()[1])

        # (2) the plant model on the logged command
        ax = fig.add_subplot(gs[2 * row:2 * row + 2, 1])
        t, y, pred, c = _model_window(data, ident, i)
        ref = np.nanmean(y[: max(1, int(0.1 / data.ts))]) if np.isfinite(y).any() else 0.0
        ax.plot(t, (c - c[0]) * scale, color="0.6", lw=1, label="commanded pose")
        ax.plot(t, (y - ref) * scale, ".", ms=2, color="C0", label="measured (mocap)")
        ax.plot(t, (pred - ref) * scale, color="C3", lw=1.2, label="model on the logged command")
        ax.set_title(f"{name}: plant gain {plant.gain:.4f}, delay {plant.delay_frames} frames, lag "
                     f"{plant.lag_s * 1e3:.1f} ms, fit {plant.fit_percent:.1f} %", fontsize=9)
        ax.set_xlabel("time in window (s)")
        ax.set_ylabel(f"{name} ({unit}, from window start)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)

        # (3) jog responses
        ax = fig.add_subplot(gs[2 * row:2 * row + 2, 2])
        speed_jog = d.jog
        tm, segs, src = measured_jogs(data, i)
        if segs:  # the most common jog size only: a longer jog ramps longer
            sizes = np.round(np.abs([j for j, _ in segs]), 6)
            vals, counts = np.unique(sizes, return_counts=True)
            common = vals[np.argmax(counts)]
            segs = [(j, y) for j, y in segs if abs(abs(j) - common) <= 0.05 * common]
            norm = np.array([s / j for j, s in segs])
            for s in norm[:12]:
                ax.plot(tm, s, color="C0", lw=0.4, alpha=0.35)
            ax.plot(tm, np.nanmean(norm, axis=0), color="C0", lw=1.6,
                    label=f"measured ({src}, mean of {len(segs)} jogs)")
            speed_jog = float(np.median([abs(j) for j, _ in segs])) * np.sign(d.jog)
        chk = (checks or {}).get(name)
        if chk is not None and chk.measured.settle_s:
            _worst_jog(ax, data, i, chk, tm)
        speed = d.speed
        if d.logged is not None:
            tl, yl = jog_response(plant, fb, d.logged.kp, d.logged.ki, speed_jog, speed, 1.0,
                                  ref=reference_model(fb.ts, d.logged.ref_delay_s, d.logged.ref_lag_s),
                                  ff=d.logged.ff_gain)
            ax.plot(tl, yl / speed_jog, color="C1", lw=1.2, ls="--", label="linear model, logged gains")
        tt, yt = jog_response(plant, fb, d.tuned.kp, d.tuned.ki, speed_jog, speed, 1.0,
                              ref=reference_model(fb.ts, d.tuned.ref_delay_s, d.tuned.ref_lag_s),
                              ff=d.tuned.ff_gain)
        ax.plot(tt, yt / speed_jog, color="C2", lw=1.6, label="linear model, tuned gains")
        band = d.tol / abs(speed_jog)
        ax.axhspan(1 - band, 1 + band, color="C2", alpha=0.12, label=f"+-{d.tol * scale:.2g} {unit}")
        ax.set_ylim(-0.1, 1.3)
        if chk is not None and chk.measured.settle_s:  # the self-check's figures: the logged jogs themselves
            ax.set_title(f"{name}: worst jog {chk.measured.worst_s:.3f} s logged, {chk.chosen.worst_s:.3f} s "
                         f"predicted with the {'current (kept)' if chk.kept_current else 'new'} gains", fontsize=9)
        else:
            ax.set_title(f"{name}: jog of {speed_jog * scale:.3g} {unit}, settle predicted "
                         f"{_s(d.tuned.settle_s)} tuned / {_s(d.logged.settle_s if d.logged else None)} logged",
                         fontsize=9)
        ax.set_xlabel("time since the step (s)")
        ax.set_ylabel("response / jog")
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3)
    fig.suptitle(f"tse-fb tune: {data.source} ({data.rate_hz:.0f} Hz, {data.mode or 'mode ?'}, "
                 f"feedback {ident.feedback_signal})", fontsize=11)
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _worst_jog(ax, data: LoopData, i: int, chk, tm) -> None:
    """The logged jog that settled last (measured), and the same jog simulated with the new gains."""
    from .deadband import _jogs
    jogs = _jogs(data, i)
    k = chk.measured.worst_index
    jog, k0, k1 = jogs[k]
    n = min(len(tm), k1 - k0)
    y = data.truth if data.truth is not None else data.m
    base = np.nanmean(y[max(0, k0 - 5):k0, i])
    ax.plot(tm[:n], (y[k0:k0 + n, i] - base) / jog, color="C3", lw=1.4,
            label=f"worst logged jog (#{k + 1}), settle {_s(chk.measured.settle_s[k])}")
    if chk.chosen.nominal is not None:
        ax.text(0.02, 0.97, f"worst jog predicted with the chosen gains: {chk.chosen.worst_s:.3f} s", fontsize=7,
                transform=ax.transAxes, va="top")


def _s(v) -> str:
    return "never" if v is None else f"{v:.3f} s"


__all__ = ["plot_tuning"]
