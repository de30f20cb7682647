"""Synthetic run logs from a per-axis model of the loop, with known gain, delay, lag and noise.

For the tuner's tests and benchmark: a log with the topics, timing and
message types of a real run (``mocap/markers``, ``drives/state``,
``drives/command``, ``estimate``, ``control/status``, ``sim/truth``), written
with :class:`tse_fb.recorder.McapLog`, whose plant is exactly the model the
identification assumes (:mod:`tse_fb.identify`)::

    true pose    p_k = p_0 + G (lag_delay(c)_k - c_0)     per axis: gain G, delay d frames, lag pole a
    measured     m_k = p_k + noise                        (the logged markers are those of m_k)
    controller   the feedback law of tse_fb.feedback in pose space, fed back m_k (or a smoothed m)

so that identification must recover G, d, a and the noise.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numba
import numpy as np

from . import kinematics
from .feedback import Gains
from .geometry import Geometry
from .messages import (ControlStatus, DriveCommand, DriveState, MarkerFrame, PoseEstimate, Truth, encode)
from .plan import Plan

PREFIX = "tse/tse1"


@dataclasses.dataclass(frozen=True)
class LoopPlant:
    """The per-axis plant of a synthetic log (pose axes x y z roll pitch yaw)."""

    gain: tuple[float, ...] = (0.95, 0.96, 1.04, 0.97, 0.97, 1.02)
    delay_frames: int = 3
    pole: float = 0.5
    noise: tuple[float, ...] = (1.7e-4, 1.7e-4, 1.7e-4, 2.5e-3, 2.5e-3, 1.0e-3)  # pose noise std (m, rad)
    start_error: tuple[float, ...] = (3e-4, -2e-4, 5e-4, 0.0, 0.0, 0.0)  # true minus nominal at the start
    latency_s: float = 0.004          # mocap capture -> bridge receive
    feedback: str = "mocap"           # "mocap": p_hat = m; "smoothed": first-order filter of m (pole feedback_pole)
    feedback_pole: float = 0.0
    backlash: tuple[float, ...] = (0.0,) * 6  # dead band between the command and the lag, pose space (m, rad)


@numba.njit(cache=True)
def _run_loop(goal, ts, kp, ki, ilim, vmax, wmax, closed, gain, d, a, noise, fb_pole, start_err, seed, backlash):
    n = goal.shape[0]
    np.random.seed(seed)
    c = np.empty((n, 6))
    truth = np.empty((n, 6))
    m = np.empty((n, 6))
    h = np.empty((n, 6))
    r = np.empty((n, 6))
    x = goal[0].copy()           # lag state (commanded pose filtered), nominal frame
    c0 = goal[0].copy()
    hist = np.empty((d + 1, 6))  # ring of past commands
    for j in range(d + 1):
        hist[j] = c0
    ref = goal[0].copy()
    cmd = goal[0].copy()
    integ = np.zeros(6)
    hf = goal[0].copy() + start_err
    nut = goal[0].copy()
    for k in range(n):
        # the plant: true pose from the lagged, delayed command
        for i in range(6):
            truth[k, i] = goal[0, i] + start_err[i] + gain[i] * (x[i] - c0[i])
            m[k, i] = truth[k, i] + noise[i] * np.random.randn()
            hf[i] = fb_pole * hf[i] + (1.0 - fb_pole) * m[k, i] if k > 0 else m[k, i]
            h[k, i] = hf[i]
        # the reference: a straight line towards the goal at the reference speeds (ramp_towards)
        lin = 0.0
        rot = 0.0
        for i in range(3):
            lin += (goal[k, i] - ref[i]) ** 2
            rot += (goal[k, i + 3] - ref[i + 3]) ** 2
        lin = np.sqrt(lin)
        rot = np.sqrt(rot)
        frac = 1.0
        if lin > 0:
            frac = min(frac, vmax * ts / lin)
        if rot > 0:
            frac = min(frac, wmax * ts / rot)
        for i in range(6):
            prev = ref[i]
            ref[i] = ref[i] + (goal[k, i] - ref[i]) * frac
            r[k, i] = ref[i]
            if closed:
                e = ref[i] - h[k, i]
                integ[i] = min(max(integ[i] + e * ts, -ilim[i]), ilim[i])
                cmd[i] = cmd[i] + (ref[i] - prev) + ts * (kp[i] * e + ki[i] * integ[i])
            else:
                cmd[i] = ref[i]
            c[k, i] = cmd[i]
        # advance: the command of this cycle enters the plant d frames later through the lag
        for j in range(d, 0, -1):
            hist[j] = hist[j - 1]
        for i in range(6):  # the play: the nut follows the command only at the ends of the dead band
            nut[i] = min(max(nut[i], cmd[i] - 0.5 * backlash[i]), cmd[i] + 0.5 * backlash[i])
        hist[0] = nut
        for i in range(6):
            x[i] = a * x[i] + (1.0 - a) * hist[d - 1, i]
    return c, truth, m, h, r


def plan_goals(plan: Plan, rate_hz: float, repeat: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame goal pose (N, 6) and step index (N,) of a plan (run ``repeat`` times back to back)."""
    ts = 1.0 / rate_hz
    targets = plan.targets()
    dur = targets[-1]["end_s"]
    n1 = int(round(dur / ts))
    t = np.arange(n1) * ts
    goal = np.empty((n1, 6))
    idx = np.empty(n1, np.int64)
    for tg in targets:
        sel = (t >= tg["start_s"]) & (t < tg["end_s"])
        goal[sel] = tg["pose"]
        idx[sel] = tg["index"]
    return np.tile(goal, (repeat, 1)), np.tile(idx, repeat)


def simulate(plan: Plan, rate_hz: float = 100.0, mode: str = "closed-loop", gains: Gains | None = None,
             plant: LoopPlant | None = None, repeat: int = 1, seed: int = 0) -> dict:
    """Run the per-axis loop over a plan; returns the signals (N, 6) c, truth, m, h, r, goal and step index."""
    gains = gains or Gains()
    plant = plant or LoopPlant()
    if plant.delay_frames < 1:
        raise ValueError(f"delay_frames = {plant.delay_frames}: a command reaches the plant one frame later at the earliest")
    goal, idx = plan_goals(plan, rate_hz, repeat)
    c, truth, m, h, r = _run_loop(
        goal, 1.0 / rate_hz, np.asarray(gains.kp, float), np.asarray(gains.ki, float),
        np.asarray(gains.integral_limit, float), gains.ref_speed_m_s, gains.ref_rot_speed_rad_s,
        mode == "closed-loop", np.asarray(plant.gain, float), int(plant.delay_frames), float(plant.pole),
        np.asarray(plant.noise, float), float(plant.feedback_pole if plant.feedback == "smoothed" else 0.0),
        np.asarray(plant.start_error, float), int(seed), np.asarray(plant.backlash, float))
    return {"c": c, "truth": truth, "m": m, "h": h, "r": r, "goal": goal, "step_index": idx, "ts": 1.0 / rate_hz}


def write_log(path: str | Path, plan: Plan, rate_hz: float = 100.0, mode: str = "closed-loop",
              gains: Gains | None = None, plant: LoopPlant | None = None, repeat: int = 1, seed: int = 0,
              geom: Geometry | None = None, t0_ns: int = 1_700_000_000_000_000_000, progress=None,
              drives_stop_s: float | None = None) -> dict:
    """Simulate and write the run's MCAP log (as the recorder would); returns the simulated signals.

    ``drives_stop_s``: the drives stop (quick stop, ``enabled`` false) that long after the start: the plate
    stays where it was while the commands run on, as in a run whose drive watchdog tripped.
    """
    from .recorder import McapLog

    geom = geom or Geometry.reference()
    gains = gains or Gains()
    plant = plant or LoopPlant()
    sim = simulate(plan, rate_hz, mode, gains, plant, repeat, seed)
    n = len(sim["c"])
    stop_k = n if drives_stop_s is None else int(round(drives_stop_s * rate_hz))
    if stop_k < n:
        rng = np.random.default_rng(seed + 1)
        sim["truth"][stop_k:] = sim["truth"][stop_k - 1]
        sim["m"][stop_k:] = sim["truth"][stop_k:] + rng.normal(size=(n - stop_k, 6)) * np.asarray(plant.noise)
        sim["h"][stop_k:] = sim["m"][stop_k:]
    ts_ns = 1e9 / rate_hz
    q_cmd = kinematics.inverse(sim["c"], geom)
    q_meas = np.concatenate([q_cmd[:1], q_cmd[:-1]])  # the drives reach last cycle's command
    markers = kinematics.markers(sim["m"], geom)
    markers_true = kinematics.markers(sim["truth"], geom)
    lat = int(plant.latency_s * 1e9)
    kp, ki = tuple(float(v) for v in gains.kp), tuple(float(v) for v in gains.ki)
    if mode != "closed-loop":
        kp, ki = (0.0,) * 6, (0.0,) * 6
    per_plan = len(sim["step_index"]) // repeat
    log = McapLog(path, PREFIX, {"source": "tse_fb.simlog", "plan": plan.name, "mode": mode})
    zero6, cov0 = (0.0,) * 6, (0.0,) * 36
    states = ("operation enabled",) * 6
    try:
        for k in range(n):
            t = t0_ns + int(round(k * ts_ns))
            recv = t + lat
            pub = recv + 300_000
            idx = int(sim["step_index"][k])
            done = (k % per_plan) == per_plan - 1 and k == n - 1
            log.write(f"{PREFIX}/sim/truth", encode(Truth(
                seq=k, stamp_ns=t, publish_ns=t, pose=tuple(sim["truth"][k].tolist()), q_true_m=tuple(q_meas[k].tolist()),
                markers_base_m=tuple(map(tuple, markers_true[k].tolist())))), t)
            log.write(f"{PREFIX}/mocap/markers", encode(MarkerFrame(
                seq=k, stamp_ns=t, publish_ns=recv, frame_number=k, markers_base_m=tuple(map(tuple, markers[k].tolist())),
                valid=(True, True, True), latency_s=plant.latency_s, source="simlog", received_ns=recv)), recv)
            log.write(f"{PREFIX}/drives/command", encode(DriveCommand(
                seq=k, stamp_ns=pub, publish_ns=pub, q_target_m=tuple(q_cmd[k].tolist()), sender="simlog",
                source_stamp_ns=t, source_received_ns=recv)), pub)
            log.write(f"{PREFIX}/estimate", encode(PoseEstimate(
                seq=k, stamp_ns=pub, publish_ns=pub, pose=tuple(sim["h"][k].tolist()), cov_pose=cov0, status="ok",
                frames_fused=k + 1, source_stamp_ns=t)), pub)
            goal = sim["goal"][k]
            log.write(f"{PREFIX}/control/status", encode(ControlStatus(
                seq=k, stamp_ns=pub, publish_ns=pub, mode=mode, target_pose=tuple(goal.tolist()),
                error_pose=tuple((goal - sim["h"][k]).tolist()), kp=kp, ki=ki, step_index=idx, commanding=True,
                plan_state="done" if done else "running", plan_time_s=(k % per_plan) / rate_hz)), pub)
            log.write(f"{PREFIX}/drives/state", encode(DriveState(
                seq=k, stamp_ns=pub + 200_000, publish_ns=pub + 200_000, q_m=tuple(q_meas[min(k, stop_k)].tolist()),
                qdot_m_s=zero6, cia402_state=states, fault_codes=(0,) * 6, enabled=k < stop_k,
                stop_reason="" if k < stop_k else "watchdog: no command for 0.15 s")), pub + 200_000)
            if progress is not None and k % 10000 == 0:
                progress(k, n)
    finally:
        log.close()
    return sim


__all__ = ["LoopPlant", "plan_goals", "simulate", "write_log"]
