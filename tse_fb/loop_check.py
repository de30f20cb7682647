"""The tuner's self-check through the real loop: candidate gains, the real controller, the identified plant.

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

from . import kinematics
from .geometry import CENTRE_POSE, Geometry
from .identify import AXES, LoopData, robust_noise
from .plan import Plan, Step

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
    from programs import loopsim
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
    from estimators.pose_filter import EstimatorConfig
    from .config import ConfigError, read_toml
    try:
        est = read_toml(cfg).get("control", {}).get("estimator")
        return EstimatorConfig.from_mapping(est, "control.estimator") if est else None
    except ConfigError:
        return None


__all__ = ["AxisPlant", "IdentifiedPlant", "LoopRun", "PIPELINE_S", "marker_noise", "plan_from_log", "run_loop"]
