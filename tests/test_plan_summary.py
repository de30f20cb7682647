"""Plans (TOML to absolute targets), the marker rigid fit, and the summary from a synthetic log."""
import math

import numpy as np
import pytest

from tse_fb import messages as m
from tse_fb.config import ConfigError
from tse_fb.geometry import Geometry
from tse_fb.plan import Plan, Step
from tse_fb.frames import markers_plate, pose_from_markers
from tse_fb.summary import step_windows, summarize
from conftest import REPO


def test_paper_plan_targets():
    plan = Plan.from_toml(REPO / "experiments" / "paper_jog.toml")
    t = plan.targets()
    assert len(t) == 25 and t[0]["index"] == 0
    assert np.allclose(t[0]["pose"], (0, 0, 1.17316, 0, 0, 0))
    assert np.allclose(t[1]["desired"][:3], (0.00635, 0, 0))
    assert np.allclose(t[2]["pose"][:3], (0.0127, 0, 1.17316))
    assert np.allclose(t[-1]["pose"], t[0]["pose"])  # the plan returns to the centre
    assert plan.duration_s == pytest.approx(1.5 + 24 * 1.0)


def test_plan_errors(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text('name = "x"\nstart_pose = [0, 0, 1.17316, 0, 0, 0]\n[[steps]]\njog_mm = [1, 2]\n')
    with pytest.raises(ConfigError, match=r"steps\[0\]\.jog_mm must have 3 elements"):
        Plan.from_toml(p)
    p.write_text('name = "x"\nstart_pose = [0, 0, 1.17316, 0, 0, 0]\n')
    with pytest.raises(ConfigError, match="has no"):
        Plan.from_toml(p)
    p.write_text('start_pose = [0, 0, 1.17316, 0, 0, 0]\n[[steps]]\njog_mm = [1, 0, 0]\n')
    with pytest.raises(ConfigError, match="missing key plan p.toml.name"):
        Plan.from_toml(p)
    one = 'name = "x"\nstart_pose = [0, 0, 1.17316, 0, 0, 0]\n[[steps]]\njog_mm = [1, 0, 0]\n'
    p.write_text(one + "[[events]]\nstep = 2\nat_s = 1.0\nmocap_outage_s = 2.0\n")
    with pytest.raises(ConfigError, match=r"\[\[events\]\] number 1: step = 2, but the plan has steps 0 .* to 1"):
        Plan.from_toml(p)
    p.write_text(one + "[[events]]\nstep = 1\nat_s = 1.0\nmocap_outage_s = 2.0\n")
    assert Plan.from_toml(p).events[0].step == 1


def _rot(rpy):
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rx @ ry @ rz


def test_rigid_fit_recovers_plate_centre():
    g = Geometry.reference()
    rng = np.random.default_rng(1)
    model = markers_plate(g)
    X = rng.uniform(-0.05, 0.05, (20, 3)) + (0, 0, 1.1)
    rpy = rng.uniform(-0.1, 0.1, (20, 3))
    markers = np.stack([X[i] + model @ _rot(rpy[i]).T for i in range(20)])
    assert np.allclose(pose_from_markers(markers, g, method="svd")[:, :3], X, atol=1e-12)


def _status(t_ns, idx, state="running", t_plan=0.0):
    return m.ControlStatus(seq=0, stamp_ns=t_ns, mode="closed-loop", target_pose=(0.0,) * 6, error_pose=(0.0,) * 6,
                           kp=(1.0,) * 6, ki=(0.0,) * 6, step_index=idx, plan_state=state, plan_time_s=t_plan)


def test_summary_of_a_synthetic_run():
    """A plate that reaches 90 % of each jog: ratios 0.9, final errors 10 % of the jog, no settling."""
    g = Geometry.reference()
    plan = Plan(name="t", start_pose=(0, 0, 1.17316, 0, 0, 0), start_hold_s=1.0, hold_s=1.0,
                steps=(Step(jog_mm=(6.35, 0, 0)),))
    status, truth = [], []
    dt = 10_000_000
    for k in range(200):
        t = k * dt
        idx = 0 if k < 100 else 1
        status.append(_status(t, idx, t_plan=t * 1e-9))
        x = 0.0 if k < 110 else 0.9 * 0.00635
        truth.append(m.Truth(seq=k, stamp_ns=t, pose=(x, 0, 1.17316, 0, 0, 0), q_true_m=(0.03,) * 6,
                             markers_base_m=((0.0,) * 3,) * 3))
    status.append(_status(200 * dt, 1, "done", 2.0))
    assert step_windows(status) == [(0, 0, 100 * dt), (1, 100 * dt, 200 * dt)]
    cmds = [m.DriveCommand(seq=i, stamp_ns=i, publish_ns=1_000_000 + i * 1000, q_target_m=(0.03,) * 6,
                           source_received_ns=1) for i in range(100)]
    s = summarize({"control/status": status, "sim/truth": truth, "drives/command": cmds}, plan, g, "open-loop")
    assert s["ratio_achieved_over_desired"]["x"] == pytest.approx(0.9)
    assert s["steps"][0]["final_error_truth_m"] == pytest.approx(0.1 * 0.00635)
    assert s["steps"][0]["settle_s"] is None
    assert s["start"]["settle_s"] == 0.0
    assert s["latency_mocap_to_command_s"]["p50"] == pytest.approx((1_000_000 + 49.5 * 1000 - 1) * 1e-9, rel=1e-3)
    assert s["plan_completed"]


def _outage(statuses_after, statuses_during=("coasting",) * 10, event=None):
    """outage_report on a synthetic run: plan starts at t=0, a 1 s outage at 2 s, estimates every 0.1 s."""
    from tse_fb.summary import outage_report
    s0 = 10**18
    status = [m.ControlStatus(seq=k, stamp_ns=s0 + k * 10**8, mode="closed-loop", target_pose=(0.0,) * 6,
                              error_pose=(0.0,) * 6, kp=(1.0,) * 6, ki=(0.0,) * 6, step_index=1, commanding=True,
                              reason="", loop_overruns=0, plan_state="running", plan_time_s=k * 0.1)
              for k in range(70)]
    sts = ["ok"] * 20 + list(statuses_during) + list(statuses_after)
    est = [m.PoseEstimate(seq=k, stamp_ns=s0 + k * 10**8 + 1, pose=(0.0,) * 6, cov_pose=(0.0,) * 36, status=st)
           for k, st in enumerate(sts)]
    (r,) = outage_report([event or {"at_s": 2.0, "mocap_outage_s": 1.0}], status, est, [])
    return r


def test_outage_window_starts_when_the_runner_sent_it():
    """A step-timed outage (sent when the step had settled) is judged from its send, not at_s."""
    s0 = 10**18
    ev = {"at_s": 0.5, "step": 1, "mocap_outage_s": 1.0, "sent_ns": s0 + 2 * 10**9}
    assert _outage(["coasting", "ok"] + ["ok"] * 38, event=ev)["coasted"]
    # the same at_s from the plan's start puts the window at 0.5-1.5 s, where the estimate was ok
    early = {"at_s": 0.5, "mocap_outage_s": 1.0}
    assert not _outage(["coasting", "ok"] + ["ok"] * 38, event=early)["coasted"]
    # a step-timed event that was never sent (the plan ended first) is not reported
    from tse_fb.summary import outage_report
    assert outage_report([{"at_s": 1.0, "step": 3, "mocap_outage_s": 1.0}], [m.ControlStatus(
        seq=0, stamp_ns=s0, mode="closed-loop", target_pose=(0.0,) * 6, error_pose=(0.0,) * 6, kp=(1.0,) * 6,
        ki=(0.0,) * 6, plan_state="running")], [], []) == []


def test_outage_report_coasting_recovery_and_failures():
    r = _outage(["coasting", "ok"] + ["ok"] * 38)
    assert r["coasted"] and r["recovered"] and r["ok_fraction_after"] == 1.0 and not r["stopped_commanding"]
    # a moment of coasting later (a late frame) is not a failure to recover, but it is counted
    r = _outage(["ok"] * 15 + ["coasting"] + ["ok"] * 24)
    assert r["recovered"] and 0.9 < r["ok_fraction_after"] < 1.0
    assert not _outage(["coasting"] * 40)["recovered"]                     # never back
    assert not _outage(["ok"] * 20 + ["unhealthy"] + ["ok"] * 19)["recovered"]  # went unhealthy after
    assert not _outage(["ok"] * 29 + ["coasting"] + ["ok"] * 10)["recovered"]  # not ok at the end of the window
    assert not _outage(["ok"] * 40, statuses_during=("ok",) * 10)["coasted"]
