"""The controller's logic without transport: plan stepping, open- and closed-loop jogs on a
plant with a model error, refusals (unreachable target, bad frames), and stopping when
the estimate is unhealthy."""
import dataclasses

import msgspec
import numpy as np
import pytest

from tse_fb import kinematics
from tse_fb import messages as m
from programs.controller import ControlConfig, Controller, load
from tse_fb.feedback import Gains
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.plan import Plan, Step
from tse_fb.sysconfig import SystemConfig
from conftest import REPO

NOMINAL = Geometry.reference()
TRUE = dataclasses.replace(NOMINAL, L=NOMINAL.L * 1.01, l0=NOMINAL.l0 * 1.01)  # scissors 1 % long
DT_NS = 10_000_000
PLAN = Plan(name="t", start_pose=CENTRE_POSE, start_hold_s=1.0, hold_s=1.0, steps=(Step(jog_mm=(6.35, 0, 0)),))


class LoopSim:
    """Drives that follow the command in one cycle, a robot with longer scissors, and noisy markers."""

    def __init__(self, controller, seed=0, noise_m=3e-4):
        self.c = controller
        self.q = kinematics.inverse(np.array(CENTRE_POSE), NOMINAL)
        self.t = 1_000_000_000_000
        self.rng = np.random.default_rng(seed)
        self.noise = noise_m
        self.p_true = kinematics.forward(self.q, TRUE)
        self.mocap = True
        self.statuses = []

    def state(self):
        return m.DriveState(seq=0, stamp_ns=self.t, q_m=tuple(self.q), qdot_m_s=(0.0,) * 6,
                            cia402_state=("OPERATION ENABLED",) * 6, fault_codes=(0,) * 6, enabled=True)

    def frame(self):
        mk = kinematics.markers(self.p_true, TRUE) + self.rng.normal(0, self.noise, (3, 3))
        return m.MarkerFrame(seq=0, stamp_ns=self.t, frame_number=0, markers_base_m=tuple(map(tuple, mk)),
                             valid=(True, True, True), received_ns=self.t)

    def run(self, seconds):
        for _ in range(int(seconds * 1e9 / DT_NS)):
            self.t += DT_NS
            results = [self.c.on_drive_state(self.state(), now=self.t)]
            if self.mocap:
                results.append(self.c.on_markers(self.frame(), now=self.t + 1000))
            for r in results:
                if r is None:
                    continue
                cmd, est, stat = r
                self.statuses.append(stat)
                if cmd is not None:
                    self.q = np.asarray(cmd.q_target_m)
            self.p_true = kinematics.forward(self.q, TRUE, guess=self.p_true)
        return self


def _controller(mode, plan=PLAN, gains=Gains()):
    cfg = ControlConfig(mode=mode)
    return Controller(NOMINAL, cfg, gains, plan)


def test_closed_loop_reaches_the_target_despite_the_model_error():
    sim = LoopSim(_controller("closed-loop")).run(1.0)
    assert sim.c.plan_state == "running" and sim.c.step_index == 0
    goal0 = np.array(CENTRE_POSE)
    assert np.linalg.norm(sim.p_true[:3] - goal0[:3]) < 1e-4  # at the start pose though the model is 1 % off
    sim.run(1.5)
    goal1 = goal0 + [0.00635, 0, 0, 0, 0, 0]
    assert sim.c.plan_state == "done"
    assert np.linalg.norm(sim.p_true[:3] - goal1[:3]) < 1e-4
    assert {s.step_index for s in sim.statuses} >= {0, 1}


def test_open_loop_is_the_papers_jog_and_keeps_the_error():
    c = _controller("open-loop")
    sim = LoopSim(c).run(2.5)
    q0 = kinematics.inverse(np.array(CENTRE_POSE), NOMINAL)
    dq = kinematics.inverse_jacobian(np.array(CENTRE_POSE), NOMINAL) @ np.array([0.00635, 0, 0, 0, 0, 0])
    assert np.allclose(sim.q, q0 + dq, atol=1e-12)  # eq 19, one Jacobian for the whole jog
    start = kinematics.forward(q0, TRUE)
    achieved = sim.p_true[0] - start[0]
    assert abs(achieved / 0.00635 - 1) > 0.005  # the longer scissors make the jog miss


def test_unreachable_target_is_refused_and_nothing_moves():
    c = _controller("closed-loop", plan=None)
    sim = LoopSim(c).run(0.5)
    q_before = sim.q.copy()
    c.on_target(m.Target(seq=5, stamp_ns=sim.t, pose=(0.0, 0.0, 2.5, 0.0, 0.0, 0.0)))
    assert c.refusals.counts == {"unreachable target": 1} or c.refusals.counts.get("unreachable target") == 1
    assert "target [0.0, 0.0, 2.5" in c.refusals.last and "scissor" in c.refusals.last
    sim.run(0.3)
    assert np.allclose(sim.q, q_before, atol=2e-5)  # only the feedback's micrometre corrections
    c.on_target(m.Target(seq=6, stamp_ns=sim.t, pose=(0.002, 0.0, 1.17316, 0.0, 0.0, 0.0)))
    sim.run(1.0)
    assert abs(sim.p_true[0] - 0.002) < 1e-4


def test_stops_commanding_when_the_estimate_turns_unhealthy():
    c = _controller("closed-loop", plan=None)
    sim = LoopSim(c).run(0.5)
    sim.mocap = False
    sim.run(0.5)
    assert sim.statuses[-1].commanding  # coasting on the encoders still commands
    sim.run(3.0)  # past unhealthy_after_s
    last = sim.statuses[-1]
    assert not last.commanding
    assert "estimate unhealthy" in last.reason


def test_bad_frames_are_counted_not_fused():
    c = _controller("closed-loop", plan=None)
    sim = LoopSim(c).run(0.5)
    fused = c.filter.frames_fused
    bad = m.MarkerFrame(seq=0, stamp_ns=sim.t, frame_number=0,
                        markers_base_m=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
                        valid=(True, True, True), received_ns=sim.t)
    c.on_markers(bad, now=sim.t + 1000)
    assert c.filter.frames_fused == fused
    counted = c.filter.counters
    assert counted.frames_rejected + counted.refused >= 1, counted


def test_load_reads_gains_and_plan_and_refuses_an_unreachable_plan(tmp_path):
    cfg = SystemConfig(REPO / "configs" / "sim.toml")
    gains = tmp_path / "g.toml"
    Gains(kp=(20.0,) * 6).to_toml(gains)
    geom, ccfg, g, plan = load(cfg, "open-loop", str(REPO / "experiments" / "short_jog.toml"), str(gains))
    assert ccfg.mode == "open-loop" and g.kp == (20.0,) * 6 and plan.name == "short_jog"
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "far"\nstart_pose = [0, 0, 1.17316, 0, 0, 0]\n[[steps]]\njog_mm = [0, 0, 900]\n')
    from tse_fb.config import ConfigError
    with pytest.raises(ConfigError, match=r"plan 'far' step 1 (target|move at [0-9.]+ s of [0-9.]+ s along it): .* is unreachable"):
        load(cfg, None, str(bad), None)


def test_stopped_drives_are_held_not_wound_up():
    """A watchdog stop on a busy machine: the controller holds the measured slides instead of
    integrating the error into drives that do not follow."""
    c = _controller("closed-loop", plan=None)
    sim = LoopSim(c).run(0.5)
    c.on_target(m.Target(seq=1, stamp_ns=sim.t, pose=(0.004, 0.0, 1.17316, 0.0, 0.0, 0.0)))
    q_stuck = sim.q.copy()
    for _ in range(50):  # drives report a stop and do not move
        sim.t += DT_NS
        st = msgspec.structs.replace(sim.state(), enabled=False, stop_reason="watchdog: no command for 0.1 s")
        results = [c.on_drive_state(st, now=sim.t), c.on_markers(sim.frame(), now=sim.t + 1000)]
        for cmd, _, stat in filter(None, results):
            assert np.allclose(cmd.q_target_m, q_stuck)
            assert "drives stopped (watchdog" in stat.reason
    sim.run(1.0)  # drives resume: a smooth approach, no jump
    assert abs(sim.p_true[0] - 0.004) < 1e-4
