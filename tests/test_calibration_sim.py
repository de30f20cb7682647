"""Issue 14's simulation and log side: the smooth Motive bias, the plant's registration offset through
the real bridge, absolute-pose plan steps, the calibration plan, and calibration_samples on a real run."""
import dataclasses
import math
import time

import numpy as np
import pytest

from bridges.motive_bias import BiasConfig, MarkerBias
from bridges.motive_sim import MotiveSim, MotiveSimConfig, true_base2motive
from bridges.plant import Registration
from tse_fb import kinematics
from tse_fb.calibration_plan import PlanSpec, generate, margin_geometry
from tse_fb.config import ConfigError
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.plan import Plan, check_reachable
from tse_fb.sysconfig import SystemConfig
from conftest import REPO

GEOM = Geometry.reference()
SIM_TOML = REPO / "configs" / "sim.toml"


# --- the bias -------------------------------------------------------------------------------------

def _points(n, seed=0):
    return np.random.default_rng(seed).uniform([-0.3, 0.2, -0.5], [0.3, 1.8, 0.1], size=(n, 3))


def test_bias_is_off_by_default_and_in_sim_toml():
    assert not BiasConfig().enabled
    cfg = SystemConfig(SIM_TOML).section("motive_sim", MotiveSimConfig)
    assert not cfg.bias.enabled
    assert np.all(MarkerBias(cfg.bias)(_points(10)) == 0.0)


def test_bias_is_seeded_bounded_and_larger_along_the_line_of_sight():
    cfg = BiasConfig(enabled=True, seed=4, line_of_sight=(0.0, -1.0, 0.0))
    P = _points(5000)
    b = MarkerBias(cfg)(P)
    assert np.array_equal(b, MarkerBias(cfg)(P))                          # seeded
    assert not np.allclose(b, MarkerBias(dataclasses.replace(cfg, seed=5))(P))
    along, across = np.abs(b[:, 1]), np.abs(b[:, [0, 2]])                 # Motive y is the line of sight
    assert along.max() <= 3e-4 + 1e-12 and across.max() <= 1e-4 + 1e-12
    assert along.max() > 1.0e-4 and across.max() > 0.3e-4                # it uses its amplitude
    assert np.std(b[:, 1]) > 2.0 * np.std(b[:, [0, 2]])


def test_bias_is_spatially_smooth():
    bias = MarkerBias(BiasConfig(enabled=True, seed=2))
    P = _points(2000, 1)
    d = np.random.default_rng(2).normal(size=P.shape)
    d *= 1e-3 / np.linalg.norm(d, axis=1, keepdims=True)                   # 1 mm away
    change = np.linalg.norm(bias(P + d) - bias(P), axis=1)
    far = np.linalg.norm(bias(P[::-1]) - bias(P), axis=1)
    # a 1 mm step changes the bias by at most the field's gradient: 2 pi / 1 m x 0.3 mm x 1 mm, < 2 um
    assert change.max() < 2.0e-6 and far.mean() > 50 * change.mean()


def test_motive_sim_adds_the_bias_to_its_markers():
    cfg = dataclasses.replace(SystemConfig(SIM_TOML).section("motive_sim", MotiveSimConfig), noise_m=0.0,
                              bias=BiasConfig(enabled=True, seed=3))
    sim = MotiveSim(cfg, GEOM)
    markers_b = kinematics.markers(np.asarray(CENTRE_POSE), GEOM)
    sim.set_truth(markers_b)
    frame = sim.build_frame(time.time_ns())
    got = np.array([m.pos for m in frame.labeled_markers])
    true_m = cfg.base2motive.apply(markers_b)
    assert np.allclose(got, true_m + sim.bias(true_m), atol=1e-6)          # float32 on the wire
    assert np.abs(got - true_m).max() > 1e-5


# --- the registration offset ------------------------------------------------------------------------

def test_registration_offset_moves_the_true_base2motive(tmp_path):
    plant = tmp_path / "plant.toml"
    plant.write_text("[plant]\n[registration]\nrotation_deg = [0.3, 0.0, 0.5]\ntranslation_m = [0.002, -0.001, 0.0015]\n")
    system = SystemConfig(tmp_path / "c.toml", {"drives": {"plant_file": str(plant)}})
    sim_cfg = SystemConfig(SIM_TOML).section("motive_sim", MotiveSimConfig)
    b2m = true_base2motive(system, sim_cfg)
    p = np.array([0.1, -0.2, 1.1])
    R = Registration.from_toml(plant).transform()
    assert np.allclose(b2m.apply(p), sim_cfg.base2motive.apply(R.apply(p)))
    assert np.linalg.norm(b2m.apply(p) - sim_cfg.base2motive.apply(p)) > 0.002
    # the shipped configs leave it where [motive_sim.base2motive] says
    assert true_base2motive(SystemConfig(SIM_TOML), sim_cfg) == sim_cfg.base2motive


def test_registration_offset_changes_the_markers_the_bridge_publishes(tmp_path):
    """Through the simulated Motive and the real bridge: the published base-frame markers are the truth
    moved by the registration offset (the bridge's mocap2base stays as configured)."""
    from tests.test_mocap_bridge import Rig, configs, markers_at
    offset = Registration(rotation_deg=(0.0, 0.0, 0.5), translation_m=(0.002, -0.001, 0.0015))
    results = {}
    for name, reg in (("plain", Registration()), ("offset", offset)):
        sim_cfg, mocap_cfg = configs(noise_m=0.0)
        sim_cfg = dataclasses.replace(sim_cfg, base2motive=sim_cfg.base2motive.compose(reg.transform()))
        rig = Rig(sim_cfg, mocap_cfg)
        try:
            frames = rig.plant.fed(rig.wait_frames(60))
            results[name] = np.array([np.array(f.markers_base_m) - reg.transform().apply(
                markers_at(_pose_at(f.stamp_ns, rig.plant.t0))) for f in frames])
            results[name + "_raw"] = np.array([np.array(f.markers_base_m) - markers_at(_pose_at(f.stamp_ns, rig.plant.t0))
                                               for f in frames])
        finally:
            rig.close()
    # each matches its own true registration to the capture-time error of a moving plate (< 1 mm at 0.2 m/s)
    assert np.median(np.abs(results["plain"])) < 2e-4 and np.median(np.abs(results["offset"])) < 2e-4
    # and the offset moved the published markers by millimetres
    assert np.median(np.linalg.norm(results["offset_raw"], axis=2)) > 2e-3


def _pose_at(t_ns, t0):
    from tests.test_mocap_bridge import pose_at
    return pose_at(t_ns, t0)


# --- plans with absolute poses -----------------------------------------------------------------------

def _write(tmp_path, steps: str) -> Plan:
    p = tmp_path / "p.toml"
    p.write_text('name = "abs"\nstart_pose = [0, 0, 1.17316, 0, 0, 0]\n' + steps)
    return Plan.from_toml(p)


def test_absolute_pose_steps_load_beside_jogs(tmp_path):
    plan = _write(tmp_path, "[[steps]]\njog_mm = [5, 0, 0]\n"
                            "[[steps]]\nposition_mm = [10, -20, 1100]\nrpy_deg = [1, -2, 3]\nhold_s = 4.0\n"
                            "[[steps]]\njog_mm = [0, 0, 5]\n"
                            "[[steps]]\nposition_mm = [0, 0, 1000]\n")
    t = plan.targets()
    assert [x["absolute"] for x in t] == [True, False, True, False, True]
    assert np.allclose(t[2]["pose"], [0.01, -0.02, 1.1, *np.radians([1, -2, 3])])
    assert np.allclose(t[2]["desired"], t[2]["pose"] - t[1]["pose"])
    assert np.allclose(t[3]["pose"], t[2]["pose"] + [0, 0, 0.005, 0, 0, 0])   # a jog from the absolute pose
    assert np.allclose(t[4]["pose"], [0, 0, 1.0, 0, 0, 0])                       # rpy_deg defaults to zero
    assert t[2]["end_s"] - t[2]["start_s"] == 4.0
    check_reachable(plan, GEOM)


@pytest.mark.parametrize("steps, message", [
    ("[[steps]]\njog_mm = [1, 0, 0]\n[[steps]]\nposition_mm = [0, 0, 1000]\njog_mm = [1, 0, 0]\n",
     r"step 2 .*position_mm = \[0.0, 0.0, 1000.0\] is an absolute pose, but the step also jogs"),
    ("[[steps]]\nrpy_deg = [1, 0, 0]\n", r"step 1 .*rpy_deg = \[1.0, 0.0, 0.0\] needs position_mm"),
    ("[[steps]]\nposition_mm = [0, 1000]\n", r"steps\[0\]\.position_mm must have 3 elements"),
    ("[[steps]]\nposition_mm = [0, 0, 'high']\n", r"steps\[0\]\.position_mm\[2\] must be a number, got 'high'"),
])
def test_bad_absolute_steps_are_refused_naming_step_and_value(tmp_path, steps, message):
    with pytest.raises(ConfigError, match=message):
        _write(tmp_path, steps)


def test_unreachable_absolute_pose_is_refused_before_anything_moves(tmp_path):
    plan = _write(tmp_path, "[[steps]]\njog_mm = [1, 0, 0]\n[[steps]]\nposition_mm = [0, 0, 2000]\n")
    with pytest.raises(ConfigError, match=r"step 2 .*unreachable"):
        check_reachable(plan, GEOM)


def test_open_loop_goes_to_the_models_inverse_of_an_absolute_pose(tmp_path):
    from programs.controller import ControlConfig, Controller
    from tse_fb.feedback import Gains
    plan = _write(tmp_path, "[[steps]]\njog_mm = [5, 0, 0]\n[[steps]]\nposition_mm = [0, 0, 800]\n")
    ctl = Controller(GEOM, ControlConfig(mode="open-loop"), Gains(), plan)
    for tgt in ctl.targets:
        ctl.step_index = tgt["index"]
        ctl._open_loop_jog(tgt["pose"], tgt["absolute"])
    # a 373 mm move by one inverse-Jacobian step would miss by centimetres; the exact inverse does not
    assert np.allclose(ctl.q_goal, kinematics.inverse(np.array([0, 0, 0.8, 0, 0, 0]), GEOM), atol=1e-12)


# --- the calibration plan ----------------------------------------------------------------------------

def test_calibration_plan_loads_and_every_pose_is_reachable_with_margin():
    plan = Plan.from_toml(REPO / "experiments" / "calibrate.toml")
    check_reachable(plan, GEOM)
    P = np.array([t["pose"] for t in plan.targets()[1:]])
    assert 60 <= len(P) <= 150 and all(s.absolute for s in plan.steps)
    kinematics.check_pose(P, margin_geometry(GEOM, 0.001, math.radians(1.0)))
    assert P[:, 2].min() <= 0.45 and P[:, 2].max() >= 1.5                     # low to high
    assert np.all(np.degrees(np.abs(P[:, 3:])).max(axis=0) > 3.0)              # roll, pitch, yaw used
    high = P[P[:, 2] > 1.2]
    assert np.hypot(high[:, 0], high[:, 1]).max() > 0.08                       # out toward the x-y limits
    assert plan.duration_s < 8 * 60
    # each hold covers the slowest slide's travel at the open-loop ramp speed, plus still time
    Q = kinematics.inverse(np.vstack([plan.start_pose, P]), GEOM)
    travel = np.abs(np.diff(Q, axis=0)).max(axis=1) / 0.015
    holds = np.array([s.hold_s for s in plan.steps])
    assert np.all(holds >= travel + 1.5)


def test_calibration_plan_generator_is_reproducible(tmp_path):
    from tse_fb.calibration_plan import main
    out = tmp_path / "c.toml"
    assert main(["--n", "120", "--seed", "1", "--out", str(out)]) == 0
    shipped = (REPO / "experiments" / "calibrate.toml").read_text()
    strip = lambda s: [ln for ln in s.splitlines() if not ln.startswith("# Made by")]
    assert strip(out.read_text()) == strip(shipped)
    P = generate(PlanSpec(n=70, seed=2), GEOM)
    assert P.shape == (70, 6) and not np.allclose(P, generate(PlanSpec(n=70, seed=3), GEOM))


# --- calibration_samples on a real run -----------------------------------------------------------------

STATIC_PLAN = """name = "static"
start_pose = [0.0, 0.0, 1.17316, 0.0, 0.0, 0.0]
start_hold_s = 2.5
[[steps]]
position_mm = [20.0, 0.0, 1160.0]
rpy_deg = [1.0, 0.0, 0.0]
hold_s = 2.5
[[steps]]
position_mm = [0.0, -25.0, 1190.0]
rpy_deg = [0.0, -1.0, 1.5]
hold_s = 2.5
[[steps]]
position_mm = [-15.0, 10.0, 1150.0]
hold_s = 2.5
"""


@pytest.fixture(scope="module")
def static_run(tmp_path_factory):
    from programs.experiment import run_experiment
    d = tmp_path_factory.mktemp("static")
    (d / "static.toml").write_text(STATIC_PLAN)
    summary = run_experiment(d / "static.toml", "open-loop", out=d / "run", progress=False)
    return summary, d / "run"


def test_calibration_samples_of_a_static_run(static_run):
    from tse_fb.calibration_log import calibration_samples
    from tse_fb.log_reader import read_log
    summary, run = static_run
    assert summary["failure"] is None, summary["failure"]
    s = calibration_samples(run)
    assert s.n == 4 and list(s.step_index) == [0, 1, 2, 3] and not s.skipped
    assert s.markers_motive_m.shape == s.markers_base_m.shape == s.marker_std_m.shape == (4, 3, 3)
    assert s.q_m.shape == s.truth_pose.shape == s.truth_q_m.shape == (4, 6)
    assert np.all(s.frame_counts >= 80) and np.all(s.hold_s > 0.8)        # ~1 s+ of 100 Hz frames per pose
    # the bridge's transform is the configured one
    sys_cfg = SystemConfig(run / "config.toml")
    from bridges.mocap_bridge import load_config
    assert s.mocap2base == load_config(sys_cfg).mocap2base
    # Motive-frame markers map back through mocap2base to the base-frame markers logged in the window
    log = read_log(run / "log.mcap")
    for k in range(s.n):
        inside = [f.markers_base_m for f in log["mocap/markers"]
                  if s.hold_start_ns[k] <= f.stamp_ns <= s.hold_end_ns[k] and all(f.valid)]
        assert len(inside) == s.frame_counts[k]
        assert np.allclose(s.mocap2base.apply(s.markers_motive_m[k]), np.mean(inside, axis=0), atol=1e-12)
        truth = [t.markers_base_m for t in log["sim/truth"] if s.hold_start_ns[k] <= t.stamp_ns <= s.hold_end_ns[k]]
        true_motive = sys_cfg.section("motive_sim", MotiveSimConfig).base2motive.apply(np.mean(truth, axis=0))
        # what Motive saw is the truth in Motive's frame, to the white noise averaged over the hold
        assert np.abs(s.markers_motive_m[k] - true_motive).max() < 5 * 0.0003 / np.sqrt(s.frame_counts[k])
    # open loop stood at the model's slides of each target (every pose was reached) ...
    targets = Plan.from_toml(run.parent / "static.toml").targets()
    q_goal = kinematics.inverse(np.array([t["pose"] for t in targets]), GEOM)
    assert np.abs(s.q_m - q_goal).max() < 2e-6 and np.all(s.q_std_m < 1e-6)
    # ... and the truth there is the default plant's, millimetres from the model's pose
    miss = np.abs(s.truth_pose[:, :3] - np.array([t["pose"][:3] for t in targets])).max()
    assert 2e-4 < miss < 0.01, miss
