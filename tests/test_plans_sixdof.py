"""Plans as a user writes them (issue 11), in the one-process loop (programs.loopsim): the plan waits for
each target, an unhealthy estimate pauses it (never a step skipped), paths follow their reference, the
summary has rotation figures and says when a run did not complete as planned; bad plans are refused."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from programs.loopsim import run
from tse_fb.config import ConfigError
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.plan import Plan, Step, check_reachable

C = np.asarray(CENTRE_POSE, float)
Z_MM = C[2] * 1e3
GEOM = Geometry.reference()


def plan(*steps, **kw):
    kw.setdefault("start_pose", tuple(C))
    kw.setdefault("start_hold_s", 0.5)
    kw.setdefault("hold_s", 0.5)
    return Plan(name="t", steps=tuple(steps), **kw)


def windows(s):
    return {i: b - a for i, a, b in s["trace"]["windows"]}


def test_the_plan_waits_for_the_start_pose_and_each_target():
    """A 100 mm move to the start takes 2.5 s at the reference speed; start_hold_s is 0.5 s."""
    p = plan(Step(jog_mm=(0.0, 0.0, 5.0)), Step(position_mm=(0.0, 0.0, Z_MM - 20.0), hold_s=0.2),
             start_pose=tuple(C - [0, 0, 0.1, 0, 0, 0]))
    s = run(p, 100.0, 1, trace=True)
    w = windows(s)
    assert w[0] >= 2.5 and w[2] >= 0.5 + 0.3, w
    assert s["start"]["final_error_truth_m"] < 1e-4
    assert s["ratio_achieved_over_desired"]["z"] == pytest.approx(1.0, abs=0.02)
    assert s["plan_completed"] and not s["not_as_planned"]


def test_a_step_not_settled_in_its_timeout_fails_the_run():
    s = run(plan(Step(jog_mm=(0.0, 0.0, -100.0), timeout_s=1.0), Step(jog_mm=(1.0, 0, 0))), 100.0, 1)
    assert not s["plan_completed"] and not s["plan_reached_end"]
    assert "step 1 not settled within its timeout 1.0 s" in s["not_as_planned"]
    assert [x["index"] for x in s["steps"]] == [1]


def test_an_unhealthy_estimate_pauses_the_plan_and_the_same_step_goes_on():
    """5 s without frames (unhealthy after 3 s, in step 3): the plan's clock stops; no step is skipped,
    the run goes on when frames agree again, and says it did not complete as planned."""
    p = plan(*(Step(jog_mm=(5.0, 0.0, 0.0), hold_s=2.0) for _ in range(4)))
    s = run(p, 100.0, 1, trace=True, outage=(1.8, 5.0), keep_log=True)
    status = s["log"]["control/status"]
    assert [x["index"] for x in s["steps"]] == [1, 2, 3, 4]
    assert s["plan_reached_end"] and not s["plan_completed"]
    assert len(s["pauses"]) == 1 and "unhealthy" in s["pauses"][0]["reason"]
    assert 1.0 < s["pauses"][0]["duration_s"] < 3.0
    assert "paused 1 time" in s["not_as_planned"]
    # never commanding while paused, and the step index never jumps
    assert not any(x.commanding for x in status if x.plan_state == "paused")
    idx = [x.step_index for x in status if x.plan_state in ("running", "paused")]
    assert all(b - a in (0, 1) for a, b in zip(idx, idx[1:]))
    # the plan clock stood still while paused
    pt = [x.plan_time_s for x in status if x.plan_state == "paused"]
    assert max(pt) - min(pt) < 1e-9
    assert max(x["final_error_truth_m"] for x in s["steps"]) < 1e-4


def test_a_pause_longer_than_max_pause_s_fails_the_run():
    p = plan(*(Step(jog_mm=(5.0, 0.0, 0.0), hold_s=2.0) for _ in range(3)), max_pause_s=1.0)
    s = run(p, 100.0, 1, outage=(1.8, 8.0))
    assert not s["plan_completed"] and not s["plan_reached_end"]
    assert "max_pause_s 1 s" in s["not_as_planned"]


def test_paths_follow_their_reference_and_report_tracking_and_rotation():
    p = plan(Step(path="arc", centre_mm=(-10.0, 0.0, Z_MM), sweep_deg=360.0, speed_mm_s=10.0),
             Step(path="spline", waypoints_mm=((5.0, 5.0, Z_MM - 10.0), (0.0, 10.0, Z_MM - 5.0)),
                  waypoints_rpy_deg=((0.0, 0.5, 0.0), (0.0, 0.0, 0.0)), speed_mm_s=10.0),
             Step(jog_deg=(1.0, 0.0, 0.0)))
    s = run(p, 100.0, 2)
    arc_, spl, rot = s["steps"]
    assert arc_["kind"] == "arc" and spl["kind"] == "spline" and rot["kind"] == "jog"
    assert arc_["duration_s"] >= 2 * np.pi * 0.01 / 0.01  # travelled at 10 mm/s, not jumped to its end
    for st in (arc_, spl):
        tr = st["tracking"]
        assert tr["rms_m"] < 0.15e-3 and tr["max_m"] < 0.4e-3, tr
        assert tr["along_rms_m"] > 0 and tr["across_rms_m"] > 0
    assert rot["desired_rad"] == pytest.approx([np.radians(1.0), 0, 0])
    # reported against the truth; on the default plant the rotation ends ~1 mrad off the truth (the
    # estimate settles; its rotation is biased by the plant's geometry errors), so no settle bound here
    assert 0 < rot["final_error_truth_rad"] < 3e-3 and "settle_rot_s" in rot
    assert len(rot["final_error_truth_axes"]) == 6
    r = s["ratio_achieved_over_desired"]
    assert r["roll"] == pytest.approx(1.0, abs=0.1) and s["ratio_steps"]["roll"] == 1
    assert r["x"] is None and r["yaw"] is None  # no point step moved them
    assert s["path_tracking_truth_m"]["rms"] < 0.15e-3


@pytest.mark.parametrize("step, match", [
    (Step(position_mm=(0.0, 0.0, 1700.0)), r"step 1 move at [0-9.]+ s of 13.17 s along it: pose .* unreachable"),
    (Step(jog_mm=(0.0, 0.0, 900.0)), r"step 1 move at [0-9.]+ s of [0-9.]+ s along it: .* alpha .* hard stop"),
    (Step(path="arc", centre_mm=(0.0, 0.0, 1600.0), axis=(1.0, 0.0, 0.0), sweep_deg=90.0, speed_mm_s=5.0),
     r"step 1 path \(arc\) at [0-9.]+ s of [0-9.]+ s along it: .* unreachable"),
    (Step(path="line", jog_mm=(100.0, 0.0, 0.0), speed_mm_s=100.0),
     r"step 1 path \(line\) at .*slide \d would move at [0-9.]+ mm/s, above the slides' limit 15.00 mm/s"),
])
def test_bad_plans_are_refused_naming_the_step_time_and_limit(step, match):
    with pytest.raises(ConfigError, match=match):
        check_reachable(plan(step), GEOM)


def test_an_unreachable_start_names_step_0():
    with pytest.raises(ConfigError, match=r"step 0 target: pose \(0.00, 0.00, 1700.00\) mm.* unreachable"):
        check_reachable(plan(Step(jog_mm=(1.0, 0, 0)), start_pose=(0, 0, 1.7, 0, 0, 0)), GEOM)


def test_a_bad_plan_is_exit_2_before_anything_starts(tmp_path):
    from tse_fb.cli import main
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "fast"\nstart_pose = [0, 0, 1.17316, 0, 0, 0]\n[[steps]]\npath = "line"\n'
                   'jog_mm = [100, 0, 0]\nspeed_mm_s = 100\n')
    assert main(["experiment", "run", str(bad), "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("text, match", [
    ('path = "arc"\nsweep_deg = 90\nspeed_mm_s = 5', "needs centre_mm"),
    ('path = "line"\njog_mm = [1, 0, 0]', "needs speed_mm_s"),
    ('jog_mm = [1, 0, 0]\nspeed_mm_s = 5', "needs a path"),
    ('path = "spline"\nspeed_mm_s = 5', "needs waypoints_mm"),
    ('path = "circle"\nspeed_mm_s = 5', "path must be one of"),
])
def test_path_steps_are_checked(tmp_path, text, match):
    f = tmp_path / "p.toml"
    f.write_text(f'name = "p"\nstart_pose = [0, 0, 1.17316, 0, 0, 0]\n[[steps]]\n{text}\n')
    with pytest.raises(ConfigError, match=match):
        Plan.from_toml(f)


def test_iso9283_figures_follow_the_standards_definitions():
    from tse_fb.iso9283 import cube_poses, path_figures, pose_figures
    P = cube_poses((0.0, 0.0, 1.35), 0.16)
    assert np.allclose(P[0, :3], (0, 0, 1.35)) and np.allclose(P[1, :3] - P[0, :3], [-0.064, -0.064, -0.064])
    rng = np.random.default_rng(0)
    att = P[None] + np.array([1e-4, 0, 0, 1e-3, 0, 0]) + rng.normal(0, 1e-5, (30, 5, 6))
    f = pose_figures(P, att)
    assert f["AP_max_m"] == pytest.approx(1e-4, abs=1e-5) and f["AP_rad"][0][0] == pytest.approx(1e-3, abs=1e-5)
    l = np.linalg.norm(att[:, 0, :3] - att[:, 0, :3].mean(0), axis=1)
    assert f["RP_m"][0] == pytest.approx(l.mean() + 3 * l.std(ddof=1))
    line = np.linspace([0, 0, 1.0], [0.1, 0, 1.0], 50)
    g = path_figures(line, line[None] + np.array([[[0, 2e-4, 0]], [[0, 4e-4, 0]]]))
    assert g["AT_m"] == pytest.approx(3e-4) and g["RT_m"] == pytest.approx(1e-4 + 3 * 0.0)


def test_the_report_draws_translation_and_rotation(tmp_path):
    from tse_fb.report import plot_run
    p = plan(Step(path="line", jog_mm=(5.0, 0.0, 0.0), speed_mm_s=10.0), Step(jog_deg=(0.0, 0.5, 0.0)))
    s = run(p, 100.0, 1, keep_log=True)
    out = plot_run(s["log"], p, GEOM, "t", tmp_path / "report.png")
    assert out.stat().st_size > 20_000


def test_the_iso9283_figures_get_a_report_page_of_their_own(tmp_path):
    from tse_fb.iso9283 import path_figures, pose_figures
    from tse_fb.report import plot_iso9283
    rng = np.random.default_rng(0)
    cmd = np.zeros((5, 6))
    poses = pose_figures(cmd, cmd[None] + rng.normal(0, [1e-5] * 3 + [1e-4] * 3, (30, 5, 6)))
    poses["labels"] = ["P1", "P2", "P3", "P4", "P5"]
    line = np.zeros((20, 3))
    figures = {"poses": poses, "path_line": path_figures(line, line[None] + rng.normal(0, 1e-5, (3, 20, 3)))}
    out = plot_iso9283(figures, "iso9283", tmp_path / "iso9283.png")
    assert out.stat().st_size > 20_000
    assert plot_iso9283({"path_line": figures["path_line"]}, "no poses", tmp_path / "b.png").stat().st_size > 5_000


def test_a_target_is_reached_when_the_estimate_and_its_uncertainty_are_within_the_tolerance():
    p = plan()  # 0.1 mm, 0.5 mrad, 3 sigmas
    cov = np.diag([1e-10] * 3 + [1e-8] * 3)  # 10 um, 0.1 mrad
    assert p.within_tolerance([0, 0, 0.05e-3, 0.15e-3, 0, 0], cov)           # 0.05 + 0.03; 0.15 + 0.3
    assert not p.within_tolerance([0, 0, 0, 0.25e-3, 0, 0], cov)             # 0.25 + 0.3 mrad > 0.5
    assert not p.within_tolerance([0.08e-3, 0, 0, 0, 0, 0], cov)             # 0.08 + 0.03 mm > 0.1
    assert p.within_tolerance([0, 0, 0, 0.45e-3, 0, 0])                      # no covariance: the estimate alone
    big = np.diag([1e-10] * 3 + [0.04e-6, 1e-8, 1e-8])                       # 0.2 mrad about x: the largest
    assert not p.within_tolerance([0, 0, 0, 0, 0, 0], big)
    assert dataclasses.replace(p, settle_sigmas=2.0).within_tolerance([0, 0, 0, 0.05e-3, 0, 0], big)


def test_each_step_ends_with_the_plate_surely_within_its_tolerance():
    """Offsets and a tilt at 0.7 m, the kind of step that ended 0.5-0.7 mrad off while a step settled on an
    estimate within 0.5 mrad whose sigma was at most half of it: every step now ends with the estimate's
    error plus three sigmas within the tolerance, and the plate within it."""
    z = 700.0
    p = plan(Step(position_mm=(-16.4, 0.0, z)), Step(position_mm=(0.0, -14.6, z)),
             Step(position_mm=(0.0, 0.0, z), rpy_deg=(5.0, 0.0, 0.0)), Step(position_mm=(0.0, 0.0, z)),
             start_pose=(0.0, 0.0, z * 1e-3, 0.0, 0.0, 0.0), start_hold_s=0.5, hold_s=0.3)
    s = run(p, 100.0, 1, keep_log=True)
    assert s["plan_completed"], s["not_as_planned"]
    est = s["log"]["estimate"]
    te = np.array([m.stamp_ns for m in est])
    targets = {t["index"]: np.asarray(t["pose"]) for t in p.targets()}
    from tse_fb.summary import step_windows
    for idx, _, end in step_windows(s["log"]["control/status"]):
        if idx == 0:
            continue
        m = est[int(np.searchsorted(te, end, side="right")) - 1]
        cov = np.asarray(m.cov_pose).reshape(6, 6)
        e = targets[idx] - np.asarray(m.pose)
        assert np.linalg.norm(e[3:]) + 3 * np.sqrt(np.linalg.eigvalsh(cov[3:, 3:])[-1]) <= 0.5e-3 + 0.05e-3, idx
    for st in s["steps"]:
        assert st["final_error_truth_m"] < 0.1e-3 and st["final_error_truth_rad"] < 0.5e-3, st


def test_a_path_is_fed_forward_through_the_learnt_gain_error():
    """The 50 mm circle at 10 mm/s on the doubled-error robot: through the model's Jacobian alone the plate
    falls behind by the robot's gain error over the feedback gain (0.14 mm RMS); through the estimator's
    learnt gain (I + G) it follows within 0.1 mm."""
    from bridges.plant import PlantConfig
    from programs.loopsim import REPO
    from tse_fb.feedback import Gains
    z = C[2]
    p = plan(Step(path="arc", centre_mm=(0.0, 0.0, z * 1e3), sweep_deg=360.0, speed_mm_s=10.0),
             start_pose=(0.025, 0.0, z, 0.0, 0.0, 0.0), hold_s=0.3)
    plant = PlantConfig.from_toml(REPO / "configs" / "plant_doubled_error.toml")
    rms = {on: run(p, 100.0, 1, plant=plant, gains=dataclasses.replace(Gains(), ff_gain_states=on))
           ["path_tracking_truth_m"]["rms"] for on in (True, False)}
    assert rms[True] < 0.1e-3 < rms[False] and rms[True] < 0.7 * rms[False], rms
