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
    # each target settles once the estimate plus three of its sigmas is within the tolerance (settle_sigmas):
    # the start pose ~3.5 s, the jog ~4 s more (the rotation's sigma averages down to 0.15 mrad at rest)
    sim.run(8.0)
    goal1 = goal0 + [0.00635, 0, 0, 0, 0, 0]
    assert sim.c.plan_state == "done"
    assert np.linalg.norm(sim.p_true[:3] - goal1[:3]) < 1e-4
    assert {s.step_index for s in sim.statuses} >= {0, 1}


@pytest.mark.parametrize("at", ["midpoint", "start"])
def test_open_loop_is_the_papers_jog_and_keeps_the_error(at):
    plan = Plan(name="t", start_pose=CENTRE_POSE, start_hold_s=1.0, hold_s=1.0, steps=(Step(jog_mm=(0, 0, 6.35)),))
    c = Controller(NOMINAL, ControlConfig(mode="open-loop", jog_jacobian=at), Gains(), plan)
    sim = LoopSim(c).run(2.5)
    q0 = kinematics.inverse(np.array(CENTRE_POSE), NOMINAL)
    dp = np.array([0, 0, 0.00635, 0, 0, 0])
    dq = kinematics.inverse_jacobian(np.array(CENTRE_POSE) + (0.5 * dp if at == "midpoint" else 0.0), NOMINAL) @ dp
    assert np.allclose(sim.q, q0 + dq, atol=1e-12)  # eq 19, one Jacobian for the whole jog
    assert sim.c.plan_state == "done"
    start = kinematics.forward(q0, TRUE)
    achieved = sim.p_true[2] - start[2]
    assert achieved / 0.00635 - 1 < -0.01  # the longer scissors gear z differently: the jog falls short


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


def test_open_loop_midpoint_jogs_out_and_back_return_and_the_papers_drift():
    """Eq 19 at the jog's start drifts by the Jacobian's change (down in z for x jogs); at its midpoint the
    same jogs out and back end where they started, on the model."""
    c = {}
    for at in ("midpoint", "start"):
        c[at] = Controller(NOMINAL, ControlConfig(mode="open-loop", jog_jacobian=at), Gains(), PLAN)
        c[at].step_index = 0
        c[at]._open_loop_jog(np.array(CENTRE_POSE))
        for k, sign in enumerate((1, 1, -1, -1)):
            c[at].step_index = k + 1
            c[at]._open_loop_jog(c[at].p_des + [0.00635 * sign, 0, 0, 0, 0, 0])
    for at, tol in (("midpoint", 2e-6), ("start", None)):
        end = kinematics.forward(c[at].q_goal, NOMINAL, guess=np.array(CENTRE_POSE))
        err = end[:3] - np.asarray(CENTRE_POSE)[:3]
        if tol:
            assert np.linalg.norm(err) < tol, err
        else:
            assert err[2] < -3e-4, err  # four 6.35 mm x jogs: ~0.17 mm down each


def _approach_run(approach_m, backlash_m=4e-6):
    """Open-loop jogs +z, +z, -z, -z on the model's own robot with backlash in every nut (drives that follow in
    one cycle); returns the true z moves (m)."""
    plan = Plan(name="z", start_pose=CENTRE_POSE, start_hold_s=1.0, hold_s=0.6,
                steps=tuple(Step(jog_mm=(0, 0, 6.35 * s)) for s in (1, 1, -1, -1)))
    c = Controller(NOMINAL, ControlConfig(mode="open-loop", approach_m=approach_m), Gains(), plan)
    from bridges.plant import Plant, PlantConfig
    sim = LoopSim(c)
    plant = Plant(PlantConfig(backlash_m=(backlash_m,) * 6), q_motor0_m=sim.q)
    ends, last = [], None
    for _ in range(400):
        sim.run(0.01)
        sim.p_true = plant.update(sim.q)[0]
        if c.step_index != last and last is not None:
            ends.append(prev_z)
        last, prev_z = c.step_index, sim.p_true[2]
        if c.plan_state == "done":
            break
    ends.append(sim.p_true[2])
    assert c.plan_state == "done"
    return np.diff(ends)


def test_open_loop_approach_takes_up_the_backlash_the_same_way():
    """A reversal moves the plate short by the backlash times z's gearing (0.13 mm for 4 um at the centre
    pose); with every move ending by the same +q approach, every jog moves the same."""
    without = _approach_run(0.0)
    assert abs(without[2] - without[1] * -1) > 5e-5, without      # the reversal falls short
    with_ = _approach_run(2e-5)
    assert np.allclose(np.abs(with_), 0.00635, atol=5e-6), with_


@pytest.mark.parametrize("mode", ["open-loop", "closed-loop"])
def test_the_estimators_fault_stops_the_closed_loop_only(mode):
    """A robot 23 mm from its model (1 % long scissors) with a 5 mm plausibility bound (and no link uncertainty
    stated, which would widen it by the 1 % itself): the filter latches its fault. The closed loop stops for it;
    the open loop, which does not use the mocap, says so and goes on."""
    from estimators.pose_filter import EstimatorConfig
    bound = EstimatorConfig(max_model_error_m=0.005, model_uncertainty_L_m=0.0, model_uncertainty_l0_m=0.0,
                            model_uncertainty_d_m=0.0)
    cfg = ControlConfig(mode=mode, ready_frames=5, estimator=bound)
    c = Controller(NOMINAL, cfg, Gains(), PLAN)
    sim = LoopSim(c).run(3.0)
    assert c.filter.fault, "the filter should latch on a 23 mm model error with a 5 mm bound"
    if mode == "open-loop":
        assert not c.fault and c.plan_state == "done"
        assert any(s.commanding and "does not stop it" in s.reason for s in sim.statuses)
        assert not any(s.fault for s in sim.statuses)
    else:
        assert c.fault and c.plan_state != "done"
        assert not sim.statuses[-1].commanding and sim.statuses[-1].fault
