"""The tuner's self-check through the real loop: candidate gains, the real controller, the identified plant.

``tse-fb tune`` (programs/tune.py) passes :func:`loop_verify` to :func:`tse_fb.tune.tune`: the check needs
the controller and the estimator, which tse_fb/ (the bottom layer) does not import.

:func:`programs.loopsim.run` runs the :class:`~programs.controller.Controller` (PoseFilter and feedback
law), the drives' SYNC pipeline and mocap on a simulated clock. Here its robot is the plant identified
from the log (:class:`IdentifiedPlant`), its plan the log's own jog sequence (:func:`plan_from_log`),
its marker noise the log's (:func:`marker_noise`). What the estimator does after a jog (it lags the
plate and corrects it at its own pace) is then in the prediction, not assumed away.

Per pose axis of the plant, on the pose the slides command through the nominal geometry ``c``::

    p_k = clip(p_(k-1), c_k - w/2, c_k + w/2)          the dead band w (tse_fb.deadband)
    u_k = u_(k-1) + g_up max(dp, 0) + g_down min(dp, 0)
    y   = u delayed by what the identified plant has beyond loopsim's own pipeline (PIPELINE_S)

The identified delay and lag already hold the drives' SYNC pipeline (command, latch, move over a
period), which loopsim simulates itself; only the rest is added here.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from estimators.pose_filter import EstimatorConfig

from tse_fb import kinematics
from tse_fb.config import ConfigError, read_toml
from tse_fb.feedback import Gains
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.identify import AXES, ROTATION, Identification, LoopData, robust_noise
from tse_fb.jog_sim import JogResult
from tse_fb.plan import Plan, Step
from tse_fb.tune import SETTLE_TOL_M, SETTLE_TOL_RAD, AxisCheck, Candidate

from . import loopsim

# delay + lag the plant path identifies on a simulated run whose robot has no dynamics (the drives' SYNC
# pipeline alone): 0.020-0.028 s on plant_default, plant_doubled_error and plant_backlash at 100 Hz
PIPELINE_S = 0.024


@dataclasses.dataclass(frozen=True)
class AxisPlant:
    """One pose axis of the identified plant (m or rad; gains dimensionless; extra delay in s)."""

    gain_up: float = 1.0
    gain_down: float = 1.0
    width: float = 0.0
    extra_delay_s: float = 0.0


class IdentifiedPlant:
    """Loopsim's robot from the identified per-axis models: motor slides in, pose and markers out.

    Parameters
    ----------
    geom : Geometry
        The controller's (nominal) geometry: the slides' commanded pose is its forward kinematics.
    axes : dict
        Axis index -> :class:`AxisPlant`; the other axes follow the commanded pose exactly.
    q_motor0_m : array_like, shape (6,)
        Slides at start (the nuts in the middle of the dead band).
    sync_s : float
        loopsim's SYNC period (one :meth:`update` per SYNC).
    """

    def __init__(self, geom: Geometry, axes: dict[int, AxisPlant], q_motor0_m, sync_s: float = 0.01):
        self.geometry = geom
        self.axes = dict(axes)
        self.pose = kinematics.forward(np.asarray(q_motor0_m, float), geom, guess=np.asarray(CENTRE_POSE, float))
        self._c = self.pose.copy()
        self._nut = self.pose.copy()
        self._u = self.pose.copy()
        self._hist = {i: [self.pose[i]] * (1 + int(round(a.extra_delay_s / sync_s))) for i, a in self.axes.items()}
        self.failures = 0
        self.last_error = ""

    def update(self, q_motor_m):
        """Advance to new motor slides; returns (pose (6,), slides (6,), markers (3, 3))."""
        q = np.asarray(q_motor_m, float).reshape(6)
        c = kinematics.forward(q, self.geometry, guess=self._c)
        self._c = c
        pose = c.copy()
        for i, a in self.axes.items():
            h = 0.5 * a.width
            new = min(max(self._nut[i], c[i] - h), c[i] + h)
            dn = new - self._nut[i]
            self._u[i] += a.gain_up * dn if dn > 0 else a.gain_down * dn
            self._nut[i] = new
            hist = self._hist[i]
            hist.append(self._u[i])
            pose[i] = hist.pop(0)
        self.pose = pose
        return pose.copy(), q, kinematics.markers(pose, self.geometry)


def plan_from_log(data: LoopData, name: str = "logged") -> Plan:
    """The log's own jog sequence as a plan: its start pose and hold, then each step's target change and length."""
    if data.target is None or not data.steps:
        raise ValueError("the log has no plan targets to replay")
    tgt = np.where(np.isfinite(data.target), data.target, np.nan)
    poses, holds = [], []
    for index, k0, k1 in data.steps:
        row = tgt[min(k0 + 2, data.n - 1)]
        if not np.all(np.isfinite(row)):
            continue
        poses.append(row)
        holds.append(max((k1 - k0) * data.ts, data.ts))
    steps = tuple(Step(jog_mm=tuple(float(v) for v in (b[:3] - a[:3]) * 1e3),
                       jog_deg=tuple(float(v) for v in np.degrees(b[3:] - a[3:])), hold_s=float(h))
                  for a, b, h in zip(poses[:-1], poses[1:], holds[1:]))
    return Plan(name=name, start_pose=tuple(float(v) for v in poses[0]), start_hold_s=float(holds[0]),
                hold_s=1.0, steps=steps)


def marker_noise(data: LoopData) -> float:
    """Marker noise (m per coordinate) from the log: the translations' mocap pose noise times sqrt(3)
    (a translation is about the mean of three markers)."""
    sig = [robust_noise(data.m[:, i]) for i in range(3)]
    sig = [s for s in sig if math.isfinite(s) and s > 0]
    return float(np.median(sig) * math.sqrt(3.0)) if sig else 3e-4


@dataclasses.dataclass(frozen=True)
class LoopRun:
    """One loopsim run: per tuned axis the jogs' settle (s, None: not settled) and overshoot (% of the jog),
    the run's own per-step settle (all translations, as the run summary measures it)."""

    axis_settle: dict[str, tuple[float | None, ...]]
    axis_overshoot: dict[str, tuple[float, ...]]
    axis_hold: dict[str, tuple[float, ...]]
    step_settle: tuple[float | None, ...]
    step_hold: tuple[float, ...]


def run_loop(plan: Plan, rate_hz: float, gains, axes: dict[int, AxisPlant], noise_m: float, tol: dict[int, float],
             seed: int = 0, estimator=None) -> LoopRun:
    """The plan through loopsim with ``gains`` on the identified plant; per-axis and per-step settle."""
    geom = Geometry.reference()
    q0 = kinematics.inverse(np.asarray(CENTRE_POSE), geom)
    plant = IdentifiedPlant(geom, axes, q0)
    s = loopsim.run(plan, rate_hz, seed, estimator=estimator, gains=gains, noise_m=noise_m, plant=plant, trace=True)
    tr = s["trace"]
    t, y = np.asarray(tr["truth_t_s"]), np.asarray(tr["truth"])
    targets = {x["index"]: x for x in plan.targets()}
    settle, over, hold = {AXES[i]: [] for i in axes}, {AXES[i]: [] for i in axes}, {AXES[i]: [] for i in axes}
    for idx, t0, t1 in tr["windows"]:
        if idx == 0 or idx not in targets:
            continue
        tg = targets[idx]
        sel = (t >= t0) & (t <= t1)
        if not sel.any():
            continue
        for i in axes:
            jog = tg["desired"][i]
            if abs(jog) <= 1e-4:
                continue
            seg = y[sel, i] - tg["pose"][i]
            inside = np.abs(seg) <= tol[i]
            out = np.flatnonzero(~inside)
            settle[AXES[i]].append(None if not inside[-1] else
                                   0.0 if len(out) == 0 else float(t[sel][out[-1] + 1] - t0))
            over[AXES[i]].append(max(0.0, float(np.max(np.sign(jog) * seg))) / abs(jog) * 100.0)
            hold[AXES[i]].append(float(t1 - t0))
    steps = s["steps"]
    return LoopRun({k: tuple(v) for k, v in settle.items()}, {k: tuple(v) for k, v in over.items()},
                   {k: tuple(v) for k, v in hold.items()}, tuple(st["settle_s"] for st in steps),
                   tuple(st["duration_s"] for st in steps))


def run_estimator(run: Path):
    """The run's estimator settings (its config.toml), else loopsim's default (None)."""
    run_dir = run if run.is_dir() else run.parent
    cfg = run_dir / "config.toml"
    if not cfg.exists():
        return None
    try:
        est = read_toml(cfg).get("control", {}).get("estimator")
        return EstimatorConfig.from_mapping(est, "control.estimator") if est else None
    except ConfigError:
        return None


LOOP_RANKS = 2          # candidates per axis tried through the real loop, best of the fast check first
LOOP_OVERSHOOT_FRACTION = 0.8   # overshoot through the real loop at most this fraction of the allowed


def _with_axes(base: Gains, cands: dict[str, Candidate]) -> Gains:
    kp, ki, rd, rl = list(base.kp), list(base.ki), list(base.ref_delay_s), list(base.ref_lag_s)
    ff = [list(r) for r in base.ff_matrix]
    for name, c in cands.items():
        i = AXES.index(name)
        kp[i], ki[i], rd[i], rl[i], ff[i][i] = c.kp, c.ki, c.ref_delay_s, c.ref_lag_s, c.ff
    return dataclasses.replace(base, kp=tuple(kp), ki=tuple(ki), ref_delay_s=tuple(rd), ref_lag_s=tuple(rl),
                               ff_matrix=tuple(tuple(r) for r in ff))


def _loop_plants(ident: Identification, checks: dict[str, AxisCheck], k: float = 2.0):
    """The identified plant for loopsim (nominal; the dead band left out of the axes whose logged jogs it does
    not reproduce, see loop_verify) and its two corners within ``k`` standard errors: slow (gains low, dead
    band wide, a frame more delay) and fast (gains high, dead band narrow)."""
    nom, slow, fast = {}, {}, {}
    for name, c in checks.items():
        i, b, pm = AXES.index(name), c.band, ident.plant[name]
        w = b.width if math.isfinite(b.width_se) else 0.0
        se_w = b.width_se if math.isfinite(b.width_se) else 0.0
        scatter = max([e * math.sqrt(n) for _, _, e, n in b.by_size if math.isfinite(e)] or [0.0])
        du, dd = max(k * b.gain_up_se, scatter), max(k * b.gain_down_se, scatter)
        extra = max(0.0, pm.delay_s + pm.lag_s - PIPELINE_S)
        nom[i] = AxisPlant(b.gain_up, b.gain_down, w, extra)
        slow[i] = AxisPlant(b.gain_up - du, b.gain_down - dd, w + k * se_w, extra + pm.ts)
        fast[i] = AxisPlant(b.gain_up + du, b.gain_down + dd, max(0.0, w - k * se_w), extra)
    return nom, slow, fast


def _jog_result(run, name) -> JogResult:
    return JogResult(run.axis_settle[name], run.axis_overshoot[name], run.axis_hold[name])


def loop_verify(run_path: Path, data: LoopData, ident: Identification, checks: dict[str, AxisCheck], base: Gains,
                current_gains: Gains, max_overshoot: float = 10.0) -> dict[str, AxisCheck]:
    """The fast check's best candidates through the real loop (programs.loopsim: the Controller's PoseFilter and
    feedback law, the drives' SYNC pipeline, mocap) on the identified plant and the logged jog sequence, on the
    plant and its two corners; an axis takes the first candidate whose predicted worst jog over the three is no
    slower than the current gains' measured worst jog, that settles every jog in each and overshoots at most
    LOOP_OVERSHOOT_FRACTION of ``max_overshoot``; else it keeps the current gains and says so.

    The model is first checked against the log itself: the current gains through the loop, with the identified
    dead band and without it; an axis keeps the dead band only if it reproduces the measured jogs better.
    """
    plan = plan_from_log(data)
    noise = marker_noise(data)
    est = run_estimator(run_path)
    tol = {AXES.index(n): (SETTLE_TOL_RAD if ROTATION[AXES.index(n)] else SETTLE_TOL_M) for n in checks}
    nom, slow, fast = _loop_plants(ident, checks)

    def go(gains, axes_plant, seed=0):
        return run_loop(plan, data.rate_hz, gains, axes_plant, noise, tol, seed=seed, estimator=est)

    # which model reproduces the log: the current gains through the loop with and without the dead band
    no_band = {i: dataclasses.replace(a, width=0.0) for i, a in nom.items()}
    with_b, without_b = go(current_gains, nom), go(current_gains, no_band)
    band_used = {}
    for name, c in checks.items():
        meas = c.measured.counted
        err = []
        for r in (with_b, without_b):
            pred = _jog_result(r, name).counted
            n = min(len(pred), len(meas))
            err.append(float(np.sqrt(np.mean((pred[:n] - meas[:n]) ** 2))) if n else math.inf)
        band_used[name] = err[0] <= err[1]
        if not band_used[name]:
            i = AXES.index(name)
            nom[i], fast[i] = no_band[i], dataclasses.replace(fast[i], width=0.0)
            slow[i] = dataclasses.replace(slow[i], width=max(0.0, c.band.width_se if math.isfinite(c.band.width_se)
                                                             else 0.0) * 2.0)
    model_err = {name: (with_b if band_used[name] else without_b) for name in checks}
    out = dict(checks)
    pending = {n: c for n, c in checks.items() if c.ranked}
    tried: dict[str, list] = {n: [] for n in checks}
    final_run = None
    for rank in range(LOOP_RANKS):
        trial = {n: c.ranked[min(rank, len(c.ranked) - 1)] for n, c in pending.items()}
        if not trial:
            break
        gains = _with_axes(base, {**{n: out[n].current for n in checks if n not in trial}, **trial})
        runs = [go(gains, nom), go(gains, slow, 1), go(gains, fast, 2)]
        for name, cand in trial.items():
            res = [_jog_result(r, name) for r in runs]
            worst = max(r.worst_s for r in res)
            mean = float(np.mean([r.mean_s for r in res]))
            over = max(r.max_overshoot for r in res)
            ok_all = all(r.settled == len(r.settle_s) for r in res)
            c = out[name]
            tried[name].append({"kp": cand.kp, "ki": cand.ki, "ff": cand.ff, "predicted_worst_s": worst,
                                "predicted_mean_s": mean, "predicted_overshoot_percent": over, "settled_all": ok_all})
            if (ok_all and worst <= c.measured.worst_s and mean < c.measured.mean_s
                    and over <= LOOP_OVERSHOOT_FRACTION * max_overshoot):
                out[name] = dataclasses.replace(c, kept_current=False, why_kept="", chosen=dataclasses.replace(
                    cand, nominal=res[0], worst_s=worst, mean_s=mean, overshoot=over, settled_all=ok_all))
                del pending[name]
                final_run = runs[0]
        if not pending:
            break
    for name, c in pending.items():
        t = tried[name][-1]
        out[name] = dataclasses.replace(c, chosen=c.current, kept_current=True, why_kept=(
            f"through the real loop the best candidates' predicted worst jog is {t['predicted_worst_s']:.3f} s, mean "
            f"{t['predicted_mean_s']:.3f} s, overshoot {t['predicted_overshoot_percent']:.1f} %"
            f"{'' if t['settled_all'] else ', not every jog settled'}: not better than the current gains' measured "
            f"worst {c.measured.worst_s:.3f} s, mean {c.measured.mean_s:.3f} s"))
    final = _with_axes(base, {n: out[n].chosen for n in checks})
    if pending or final_run is None:
        final_run = go(final, nom)
    for name in checks:
        pred_cur = _jog_result(model_err[name], name)
        out[name] = dataclasses.replace(out[name], loop={
            "dead_band_used": band_used[name], "current_predicted_settle_s": list(pred_cur.settle_s),
            "current_predicted_worst_s": pred_cur.worst_s, "current_predicted_mean_s": pred_cur.mean_s,
            "tried": tried[name], "marker_noise_m": noise,
            "run_predicted_step_settle_s": list(final_run.step_settle)})
    return out



__all__ = ["AxisPlant", "IdentifiedPlant", "LoopRun", "PIPELINE_S", "loop_verify", "marker_noise", "plan_from_log",
           "run_loop"]
