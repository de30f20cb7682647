"""The closed loop in one process on a simulated clock: the controller, the drives, the plant and mocap.

The real run (``tse-fb experiment run``) puts five OS processes on a shared
machine; its settle times mix the estimator's and the feedback law's behaviour
with scheduling. :func:`run` puts the same pieces in one process, on a
simulated clock, so that a change can be measured on many seeds in seconds
and tested deterministically:

* the :class:`~programs.controller.Controller` itself (filter, feedback law,
  plan), fed messages with explicit ``now`` stamps;
* the drives as the drive process runs them in CSP: a SYNC every ``sync_s``; a
  command reaching the drives plans the next setpoint with the real
  :class:`~bridges.safety.SetpointGenerator`, the SYNC latches it, and the
  motor moves linearly to it over the next period (ideal servo); encoders
  quantised to the robot's counts per metre, published at the SYNC;
* the simulated robot :class:`~bridges.plant.Plant` (default plant TOML:
  lead, L, d, sag, lateral compliance, backlash), updated at each SYNC;
* mocap frames at ``rate_hz`` with a random phase: the true markers
  interpolated between SYNCs, Gaussian noise, arriving ``latency_s`` after the
  exposure, stamped with the exposure time (plus ``stamp_error_s``);
* :func:`tse_fb.summary.summarize` on the messages, as the real run does.
"""
from __future__ import annotations

import heapq
from pathlib import Path

import numpy as np

from bridges.plant import DEFAULT_PLANT_FILE, Plant, PlantConfig
from bridges.safety import SetpointGenerator
from estimators.pose_filter import EstimatorConfig

from tse_fb import kinematics
from tse_fb.config import read_toml
from .controller import ControlConfig, Controller
from tse_fb.feedback import Gains
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.messages import DriveState, Estop, MarkerFrame, Truth
from tse_fb.plan import Plan
from tse_fb.summary import step_windows, summarize

REPO = Path(__file__).resolve().parents[1]

T0_NS = 10**18
CAB = dict(qdot_m_s=(0.0,) * 6, cia402_state=("operation enabled",) * 6, fault_codes=(0,) * 6, enabled=True)


def run(plan: Plan, rate_hz: float, seed: int, estimator: EstimatorConfig | None = None, gains: Gains | None = None,
        noise_m: float = 0.3e-3, latency_s: float = 0.005, sync_s: float = 0.01, state_delay_s: float = 0.0005,
        command_delay_s: float = 0.0003, lead_s: float = 0.5, trace: bool = False,
        plant=None, stamp_error_s: float = 0.0, phase_s: float | None = None,
        demand: bool = True, forge: tuple[float, float, float, tuple[float, float, float]] | None = None,
        release_at_s: float | None = None, keep_log: bool = False, max_s: float | None = None,
        outage: tuple[float, float] | None = None) -> dict:
    """One closed-loop run; returns the summary (and, with ``trace``, time series under ``"trace"``).

    ``stamp_error_s`` is added to every frame's capture stamp (a mis-calibrated mocap latency: positive means
    the frames are stamped later than they were exposed). ``phase_s``: the first exposure's time after a
    SYNC (default: drawn from the seed). ``demand``: the drive states carry the latched position demand
    (``DriveState.q_demand_m``), as the drive process's do in CSP. ``plant``: a PlantConfig (default
    configs/plant_default.toml), or a plant model started at the centre pose with ``update(q_motor)`` ->
    (pose, slides, markers), as the tune self-check's identified plant.

    ``forge = (start_s, duration_s, rate_hz, offset_base_m)``: a stranger's well-formed frames besides the
    genuine ones, the true markers shifted by ``offset_base_m`` (3,), from ``start_s`` after the start on.
    ``release_at_s``: the operator's estop release then. ``keep_log``: the messages under ``"log"`` and the
    controller under ``"controller"``. ``max_s``: stop the simulation then at the latest (s).
    ``outage = (start_s, duration_s)``: no genuine frame is exposed then (s after the start)."""
    geom = Geometry.reference()
    rng = np.random.default_rng(seed)
    est_cfg = estimator if estimator is not None else EstimatorConfig.from_mapping(
        read_toml(REPO / "configs" / "sim.toml")["control"]["estimator"], "control.estimator")
    ctl = Controller(geom, ControlConfig(estimator=est_cfg), gains or Gains(), plan)
    q0 = kinematics.inverse(np.asarray(CENTRE_POSE), geom)
    if not hasattr(plant, "update"):  # a PlantConfig (or None): the simulated robot; else a ready plant model
        plant = Plant(plant if plant is not None else PlantConfig.from_toml(DEFAULT_PLANT_FILE), q0)
    gen = SetpointGenerator(q0, sync_s, geom.actuators.max_speed_m_s, 1.0)
    cpm = np.asarray(geom.actuators.counts_per_m, float)
    T = int(round(sync_s * 1e9))
    g = ctl.gains
    # the plan waits for each target: run until it is done or failed (and 1 s more), at most its timeouts
    duration_ns = int((plan.max_duration_s(g.ref_speed_m_s, g.ref_rot_speed_rad_s) + lead_s + 1.0) * 1e9)
    if max_s is not None:
        duration_ns = min(duration_ns, int(max_s * 1e9))
    end_ns = None

    log = {k: [] for k in ("control/status", "sim/truth", "mocap/markers", "drives/command", "estimate")}
    tr = {k: [] for k in ("t", "est", "truth_at_est", "status")}
    events = []  # (time, order, kind, payload)
    seq = [0]

    def push(t, kind, payload=None):
        seq[0] += 1
        heapq.heappush(events, (int(t), seq[0], kind, payload))

    s_prev, s_now = q0.copy(), q0.copy()  # setpoints latched at the last two SYNCs: motion s_prev -> s_now
    target = None
    truth_hist = []  # (t, markers (3,3)) at SYNCs
    phase = int(rng.uniform(0, 1e9 / rate_hz))  # drawn either way: the noise after it stays the seed's
    if phase_s is not None:
        phase = int(round(phase_s * 1e9))
    period = 1e9 / rate_hz
    k = 0
    while True:
        t = T0_NS + phase + int(round(k * period))
        if t > T0_NS + duration_ns:
            break
        push(t, "exposure")
        k += 1
    for i in range(duration_ns // T + 1):
        push(T0_NS + i * T, "sync", i)
    if forge is not None:
        f_start, f_dur, f_rate, f_off = forge
        for j in range(int(f_dur * f_rate)):
            push(T0_NS + int((f_start + j / f_rate) * 1e9), "exposure", ("forged", np.asarray(f_off, float)))
    if release_at_s is not None:
        push(T0_NS + int(release_at_s * 1e9), "release")

    def outputs(res, now):
        if res is None:
            return
        cmd, est, stat = res
        if cmd is not None:
            log["drives/command"].append(cmd)
            push(now + int(command_delay_s * 1e9), "command", np.asarray(cmd.q_target_m))
        if est is not None:
            log["estimate"].append(est)
            if trace:
                tr["t"].append(est.stamp_ns)
                tr["est"].append(est.pose)
                tr["status"].append(est.status)
        log["control/status"].append(stat)

    def add_truth(t, seq, q_motor):
        pose, q_true, markers = plant.update(q_motor)
        log["sim/truth"].append(Truth(seq=seq, stamp_ns=t, pose=tuple(pose.tolist()), q_true_m=tuple(q_true.tolist()),
                                      markers_base_m=tuple(map(tuple, markers.tolist()))))
        truth_hist.append((t, markers, pose))

    add_truth(T0_NS, -1, q0)
    frame_no = 0
    while events:
        t, _, kind, payload = heapq.heappop(events)
        # a latched fault with no release to come ends the run too (the real runner stops then)
        faulted = ctl.fault and (release_at_s is None or t > T0_NS + release_at_s * 1e9)
        if end_ns is None and (ctl.plan_state in ("done", "failed") or faulted):
            end_ns = t + int(1e9)
        if end_ns is not None and t > end_ns:
            break
        if kind == "sync":
            gen.commit()
            s_prev, s_now = s_now, gen.q.copy()
            q_motor = s_prev  # where the motor is at this SYNC (it now heads for s_now)
            # the truth of the next SYNC is known now, as in the drive process (its simulated axes are
            # integrated one period ahead): a frame need not wait for the SYNC after its exposure
            add_truth(t + T, payload, s_now)
            q_enc = np.round(q_motor * cpm) / cpm
            msg = DriveState(seq=payload, stamp_ns=t, q_m=tuple(q_enc.tolist()),
                             q_demand_m=tuple(s_now.tolist()) if demand else (), **CAB)
            push(t + int(state_delay_s * 1e9), "state", msg)
            gen.plan(target if target is not None else gen.q)
        elif kind == "state":
            outputs(ctl.on_drive_state(payload, t), t)
        elif kind == "command":
            target = payload
            gen.plan(target)
        elif kind == "release":
            ctl.on_estop(Estop(seq=1, stamp_ns=t, sender="operator", reason="release", release=True))
        elif kind == "exposure":
            forged = payload[1] if isinstance(payload, tuple) else None
            if isinstance(payload, tuple):
                payload = payload[2] if len(payload) > 2 else None
            t_exp = t if payload is None else payload
            if not truth_hist or t_exp > truth_hist[-1][0]:
                # the truth of this instant exists after the next SYNC: build the frame then
                push((t_exp - T0_NS) // T * T + T + T0_NS + 1, "exposure",
                     t_exp if forged is None else ("forged", forged, t_exp))
                continue
            j = len(truth_hist) - 1
            while truth_hist[j][0] > t_exp:
                j -= 1
            (ta, ma, _), (tb, mb, _) = truth_hist[j], truth_hist[min(j + 1, len(truth_hist) - 1)]
            w = 0.0 if tb == ta else (t_exp - ta) / (tb - ta)
            m_true = ma + w * (mb - ma)
            if forged is not None:  # a stranger's frame: no noise draw, so the genuine frames stay the seed's
                msg = MarkerFrame(seq=0, stamp_ns=t_exp, frame_number=0, valid=(True, True, True),
                                  markers_base_m=tuple(map(tuple, (m_true + forged).tolist())), received_ns=t)
                push(t, "frame", msg)
                continue
            meas = m_true + rng.normal(0.0, noise_m, (3, 3))
            if outage is not None and 0.0 <= (t_exp - T0_NS) * 1e-9 - outage[0] < outage[1]:
                continue  # the noise is drawn either way: the frames after the outage stay the seed's
            frame_no += 1
            arrive = t_exp + int(latency_s * 1e9)
            msg = MarkerFrame(seq=frame_no, stamp_ns=t_exp + int(round(stamp_error_s * 1e9)), frame_number=frame_no,
                              markers_base_m=tuple(map(tuple, meas.tolist())), valid=(True, True, True),
                              received_ns=arrive)
            log["mocap/markers"].append(msg)
            push(max(arrive, t), "frame", msg)
        elif kind == "frame":
            outputs(ctl.on_markers(payload, t), t)
    summary = summarize(log, plan, geom, "closed-loop")
    if keep_log:
        summary["log"], summary["controller"] = log, ctl
    if trace:
        tt = np.array([x[0] for x in truth_hist])
        tp = np.array([x[2] for x in truth_hist])
        te = np.array(tr["t"])
        summary["trace"] = {"t_s": (te - T0_NS) * 1e-9, "est": np.array(tr["est"]), "status": tr["status"],
                            "truth_t_s": (tt - T0_NS) * 1e-9, "truth": tp,
                            "windows": [(i, (a - T0_NS) * 1e-9, (b - T0_NS) * 1e-9)
                                        for i, a, b in step_windows(log["control/status"])]}
    return summary


__all__ = ["run"]
