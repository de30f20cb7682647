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
    u_k = u_(k-1) + g_up max(dp, 0) + g_down min(dp, 0) + sum_j k_j dc_j     k: the identified couplings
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
    coupling: tuple[float, ...] = (0.0,) * 6   # motion of this axis per commanded motion of each other axis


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
        # n SYNCs of delay: n values queued; each update appends the newest and takes the oldest
        self._hist = {i: [self.pose[i]] * int(round(a.extra_delay_s / sync_s)) for i, a in self.axes.items()}
        self.failures = 0
        self.last_error = ""

    def update(self, q_motor_m):
        """Advance to new motor slides; returns (pose (6,), slides (6,), markers (3, 3))."""
        q = np.asarray(q_motor_m, float).reshape(6)
        c = kinematics.forward(q, self.geometry, guess=self._c)
        dc = c - self._c
        self._c = c
        pose = c.copy()
        for i, a in self.axes.items():
            h = 0.5 * a.width
            new = min(max(self._nut[i], c[i] - h), c[i] + h)
            dn = new - self._nut[i]
            self._u[i] += (a.gain_up * dn if dn > 0 else a.gain_down * dn) + float(np.dot(a.coupling, dc))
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
    # a step that takes a second longer than the logged one ends the check's run (the plan fails): no
    # candidate that slow can win, and the simulation need not wait out the default timeout
    steps = tuple(Step(jog_mm=tuple(float(v) for v in (b[:3] - a[:3]) * 1e3),
                       jog_deg=tuple(float(v) for v in np.degrees(b[3:] - a[3:])), hold_s=float(h),
                       timeout_s=float(h) + 1.0)
                  for a, b, h in zip(poses[:-1], poses[1:], holds[1:]))
    # settle_sigmas 0: a step ends on its logged length once the estimate is within the tolerance, as the
    # logged steps did; the check's settle times are the truth's, and waiting for the estimate's certainty
    # (seconds at rest) would outlast every logged step's timeout
    return Plan(name=name, start_pose=tuple(float(v) for v in poses[0]), start_hold_s=float(holds[0]),
                hold_s=1.0, steps=steps, settle_sigmas=0.0)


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


KP_LADDER = (1.0, 1.5, 2.0, 2.5, 3.0)   # candidate Kp, times the current, up to the phase-margin limit
KI_BETA = 0.02                          # the one integral candidate: Ki = KI_BETA Kp^2 at the best Kp
LOOP_OVERSHOOT_FRACTION = 0.8           # overshoot through the loop at most this fraction of the allowed
CORNER_SE = 2.0                         # the plant's corners: gain and dead band this many standard errors off


def _with_axes(base: Gains, cands: dict[str, Candidate], ident: Identification | None = None) -> Gains:
    """``base`` with each candidate's gains on its axis; with ``ident``, the feed-forward matrix tune writes
    (tse_fb.tune.feedforward_matrix: the identified couplings in the rows of these axes)."""
    from tse_fb.tune import feedforward_matrix, model_gain
    kp, ki, rd, rl = list(base.kp), list(base.ki), list(base.ref_delay_s), list(base.ref_lag_s)
    ff = [list(r) for r in base.ff_matrix]
    for name, c in cands.items():
        i = AXES.index(name)
        kp[i], ki[i], rd[i], rl[i], ff[i][i] = c.kp, c.ki, c.ref_delay_s, c.ref_lag_s, c.ff
    F = tuple(tuple(r) for r in ff)
    mg = base.model_gain
    if ident is not None:
        F = feedforward_matrix(ident, base, tuple(cands), {n: c.ff for n, c in cands.items()})
        mg = model_gain(ident, tuple(cands)) or mg   # the estimator's warm start the written gains carry
    return dataclasses.replace(base, kp=tuple(kp), ki=tuple(ki), ref_delay_s=tuple(rd), ref_lag_s=tuple(rl),
                               ff_matrix=F, model_gain=mg)


def _jog_result(run, name) -> JogResult:
    return JogResult(run.axis_settle[name], run.axis_overshoot[name], run.axis_hold[name])


def _reproduction_error(pred: JogResult, meas: JogResult) -> float:
    a, b = pred.counted, meas.counted
    n = min(len(a), len(b))
    return float(np.sqrt(np.mean((a[:n] - b[:n]) ** 2))) if n else math.inf


def _corners(nom: dict[int, AxisPlant], checks: dict[str, AxisCheck], k: float = CORNER_SE):
    """The identified plant varied within ``k`` standard errors of what was identified: slow (gains low, dead
    band wide) and fast (gains high, dead band narrow). The delay is a whole number of frames the fit tells
    apart, so it stays."""
    slow, fast = {}, {}
    for name, c in checks.items():
        i, b = AXES.index(name), c.band
        se_w = b.width_se if math.isfinite(b.width_se) else b.width
        w = nom[i].width
        wide = w + k * se_w if w > 0 else 0.0     # an axis modelled without a band keeps none
        slow[i] = dataclasses.replace(nom[i], gain_up=b.gain_up - k * b.gain_up_se,
                                      gain_down=b.gain_down - k * b.gain_down_se, width=wide)
        fast[i] = dataclasses.replace(nom[i], gain_up=b.gain_up + k * b.gain_up_se,
                                      gain_down=b.gain_down + k * b.gain_down_se, width=max(0.0, w - k * se_w))
    return slow, fast


def _limit(chosen: Candidate, ladder: list[Candidate], tried: list[dict], current_kp: float,
           max_overshoot: float) -> str:
    """What held Kp where it is: a higher candidate overshot or left a jog unsettled, the phase margin capped
    the ladder, or the higher ones were simply no faster."""
    above = [t for t in tried if t["kp"] > chosen.kp * 1.001 and t["ki"] == 0.0]
    if any(not t["settled_all"] or t["nominal_overshoot_percent"] > LOOP_OVERSHOOT_FRACTION * max_overshoot
           for t in above):
        return "overshoot"
    if ladder and ladder[-1].kp < current_kp * KP_LADDER[-1] * 0.999 and chosen.kp >= ladder[-1].kp * 0.999:
        return "phase margin"
    return "no faster above"


def loop_verify(run_path: Path, data: LoopData, ident: Identification, checks: dict[str, AxisCheck], base: Gains,
                current_gains: Gains, max_overshoot: float = 10.0, pm_target: float = 60.0) -> dict[str, AxisCheck]:
    """Gains chosen through the real loop (programs.loopsim: the Controller's PoseFilter and feedback law, the
    drives' SYNC pipeline, mocap) on the identified plant and the logged jog sequence.

    1. The model is checked against the log: the current gains through the loop on the plant with and without
       the identified dead band, with and without the delay the joint fit finds beyond loopsim's own pipeline;
       each axis keeps the variant that reproduces its measured jogs best.
    2. Candidates per axis: the feed-forward the inverse of the gain identified beside the dead band, the
       reference model the feedback path's delay and lag, Kp on KP_LADDER (to the phase-margin limit), Ki 0;
       and Ki = KI_BETA Kp^2 at the best Kp (integral action against what the dead band leaves).
    3. The best candidate by mean settle that settles every jog with overshoot <= LOOP_OVERSHOOT_FRACTION of
       ``max_overshoot`` is run on the plant's two corners (gain and dead band CORNER_SE standard errors off);
       it is taken only if, over the three, every jog settles, the worst jog is no slower than the current
       gains' measured worst and the mean is below the current gains' predicted and measured means. Otherwise
       the next candidate; none left: the axis keeps the current gains and says why.
    """
    from tse_fb.loop_model import frequency_grid
    from tse_fb.tune import _kp_for_margin
    plan = plan_from_log(data)
    noise = marker_noise(data)
    est = run_estimator(run_path)
    tol = {AXES.index(n): (SETTLE_TOL_RAD if ROTATION[AXES.index(n)] else SETTLE_TOL_M) for n in checks}

    def go(gains, axes_plant, seed=0):
        return run_loop(plan, data.rate_hz, gains, axes_plant, noise, tol, seed=seed, estimator=est)

    # 1. which model reproduces the log
    options = {}
    for name, c in checks.items():
        b, pm = c.band, ident.plant[name]
        extra = max(0.0, b.delay_lag_s - PIPELINE_S) if b.delay_lag_s else max(0.0, pm.delay_s + pm.lag_s - PIPELINE_S)
        w = b.width if math.isfinite(b.width_se) else 0.0
        k = tuple(float(v) for v in pm.coupling)
        options[name] = [AxisPlant(b.gain_up, b.gain_down, wv, xv, k) for wv, xv in ((w, extra), (0.0, extra),
                                                                                     (w, 0.0), (0.0, 0.0))]
    repro = [go(current_gains, {AXES.index(n): opts[v] for n, opts in options.items()}) for v in range(4)]
    nom, model, current_pred = {}, {}, {}
    for name, c in checks.items():
        errs = [_reproduction_error(_jog_result(r, name), c.measured) for r in repro]
        v = int(np.argmin(errs))
        nom[AXES.index(name)] = options[name][v]
        current_pred[name] = _jog_result(repro[v], name)
        model[name] = {"dead_band_used": options[name][v].width > 0, "dead_band_m": options[name][v].width,
                       "extra_delay_s": options[name][v].extra_delay_s, "reproduction_rms_s": errs[v],
                       "reproduction_rms_s_by_variant": errs}
    slow, fast = _corners(nom, checks)

    # 2. the candidates, and each through the loop on the nominal plant
    ladder: dict[str, list[Candidate]] = {}
    w_grid = {}
    for name, c in checks.items():
        fb = ident.feedback[name]
        w_grid[name] = w_grid.get(name) or frequency_grid(fb.ts, 1500)
        kp_max = _kp_for_margin(fb, 0.0, pm_target, w_grid[name])
        ff = 1.0 / c.band.gain if c.band.gain > 0 else c.current.ff
        kps = sorted({min(c.current.kp * m, kp_max) for m in KP_LADDER if kp_max > 0})
        ladder[name] = [Candidate(float(kp), 0.0, float(ff), fb.delay_frames * fb.ts, fb.lag_s) for kp in kps]
    levels = max(len(v) for v in ladder.values())
    tried: dict[str, list] = {n: [] for n in checks}
    scored: dict[str, list] = {n: [] for n in checks}

    def score(name, cand, res: JogResult):
        whole = len(res.settle_s) == len(checks[name].measured.settle_s)   # a failed run leaves jogs out
        ok = whole and res.settled == len(res.settle_s) and res.max_overshoot <= LOOP_OVERSHOOT_FRACTION * max_overshoot
        tried[name].append({"kp": cand.kp, "ki": cand.ki, "ff": cand.ff, "ref_delay_s": cand.ref_delay_s,
                            "nominal_worst_s": res.worst_s, "nominal_mean_s": res.mean_s,
                            "nominal_overshoot_percent": res.max_overshoot, "settled_all": whole and res.settled == len(res.settle_s)})
        if ok:
            scored[name].append((res.mean_s, res.worst_s, cand))

    for lv in range(levels):
        trial = {n: ld[min(lv, len(ld) - 1)] for n, ld in ladder.items() if lv < len(ld)}
        run = go(_with_axes(base, {**{n: ladder[n][-1] for n in checks if n not in trial}, **trial}, ident), nom)
        for name, cand in trial.items():
            score(name, cand, _jog_result(run, name))
    best_kp = {n: (min(sc, key=lambda t: (t[0], t[1]))[2] if sc else None) for n, sc in scored.items()}
    integral = {n: dataclasses.replace(c, ki=KI_BETA * c.kp * c.kp) for n, c in best_kp.items() if c is not None}
    if integral:
        run = go(_with_axes(base, {**{n: (best_kp[n] or checks[n].current) for n in checks}, **integral}, ident), nom)
        for name, cand in integral.items():
            score(name, cand, _jog_result(run, name))

    # 3. the best on the corners; the next if it fails there
    out = dict(checks)
    order = {n: [t[2] for t in sorted(sc, key=lambda t: (t[0], t[1]))] for n, sc in scored.items()}
    verdict: dict[str, dict] = {}
    accepted: set[str] = set()   # the fast check's choice counts for nothing here: only what passes this check
    pending = {n for n in checks if order[n]}
    for _ in range(2):
        if not pending:
            break
        trial = {n: order[n][0] for n in pending}
        gains = _with_axes(base, {**{n: out[n].chosen if n in accepted else out[n].current
                                     for n in checks if n not in trial}, **trial}, ident)
        runs = [go(gains, nom), go(gains, slow, 1), go(gains, fast, 2)]
        for name in list(pending):
            cand, c = trial[name], out[name]
            res = [_jog_result(r, name) for r in runs]
            worst = max(r.worst_s for r in res)
            mean = float(np.mean([r.mean_s for r in res]))
            over = max(r.max_overshoot for r in res)
            ok_all = all(r.settled == len(r.settle_s) == len(c.measured.settle_s) for r in res)
            verdict[name] = {"kp": cand.kp, "ki": cand.ki, "ff": cand.ff, "predicted_worst_s": worst,
                             "predicted_mean_s": mean, "predicted_overshoot_percent": over, "settled_all": ok_all}
            if (ok_all and worst <= c.measured.worst_s and mean < min(c.measured.mean_s, current_pred[name].mean_s)
                    and over <= LOOP_OVERSHOOT_FRACTION * max_overshoot):
                limit = _limit(cand, ladder[name], tried[name], c.current.kp, max_overshoot)
                out[name] = dataclasses.replace(c, kept_current=False, why_kept="", limited_by=limit,
                                                chosen=dataclasses.replace(cand, nominal=res[0], worst_s=worst,
                                                                           mean_s=mean, overshoot=over,
                                                                           settled_all=ok_all))
                pending.discard(name)
                accepted.add(name)
            else:
                order[name] = order[name][1:]
                if not order[name]:
                    pending.discard(name)
    for name, c in checks.items():
        if name in accepted:
            continue
        v = verdict.get(name)
        cur = current_pred[name]
        if v is None:
            why = (f"through the loop no candidate settles every logged jog with overshoot <= "
                   f"{LOOP_OVERSHOOT_FRACTION * max_overshoot:g} %")
        else:
            why = (f"through the loop the best candidate (Kp {v['kp']:.3g}, Ki {v['ki']:.3g}) predicts worst "
                   f"{v['predicted_worst_s']:.3f} s, mean {v['predicted_mean_s']:.3f} s, overshoot "
                   f"{v['predicted_overshoot_percent']:.1f} %{'' if v['settled_all'] else ', not every jog settled'} "
                   f"over the plant and its corners: not better than the current gains (measured worst "
                   f"{c.measured.worst_s:.3f} s, mean {c.measured.mean_s:.3f} s; predicted mean {cur.mean_s:.3f} s)")
        out[name] = dataclasses.replace(c, chosen=dataclasses.replace(c.current, nominal=cur, worst_s=cur.worst_s,
                                                                       mean_s=cur.mean_s, overshoot=cur.max_overshoot,
                                                                       settled_all=cur.settled == len(cur.settle_s)),
                                        kept_current=True, why_kept=why, limited_by="-")
    # the chosen gains on the plant and its corners (other noise seeds): each step's worst of the three
    final = _with_axes(base, {n: out[n].chosen for n in checks}, ident)
    final_runs = [go(final, nom), go(final, slow, 1), go(final, fast, 2)]
    final_run = final_runs[0]
    step_worst = [None if any(r.step_settle[k] is None for r in final_runs) else max(r.step_settle[k] for r in final_runs)
                  for k in range(min(len(r.step_settle) for r in final_runs))]
    for name in checks:
        cur = current_pred[name]
        out[name] = dataclasses.replace(out[name], loop={
            **model[name], "current_predicted_settle_s": list(cur.settle_s),
            "current_predicted_worst_s": cur.worst_s, "current_predicted_mean_s": cur.mean_s,
            "tried": tried[name], "verdict": verdict.get(name), "marker_noise_m": noise,
            "run_predicted_step_settle_s": step_worst, "run_predicted_nominal_step_settle_s": list(final_run.step_settle),
            "final_predicted_settle_s": list(_jog_result(final_run, name).settle_s)})
    return out


__all__ = ["AxisPlant", "IdentifiedPlant", "LoopRun", "PIPELINE_S", "loop_verify", "marker_noise", "plan_from_log",
           "run_loop"]
