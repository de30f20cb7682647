"""tse-fb tune: identification of known plants, the design's margins, refusals, the gains file into the controller.

The logs are synthetic (tse_fb.simlog): the per-axis loop with a known gain,
delay, lag and noise, written as a real run's MCAP log. The full simulation's
run is the README's proof, not a unit test.
"""
import dataclasses
import math
import subprocess
import sys

import control as ct
import numpy as np
import pytest

from tse_fb import kinematics
from tse_fb.config import ConfigError
from tse_fb.feedback import Gains
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.frames import pose_from_markers
from tse_fb.identify import AXES, AxisModel, ExcitationError, commanded_pose, identify, identify_axis, load_run
from tse_fb.plan import Plan
from tse_fb.simlog import LoopPlant, write_log
from tse_fb.loop_model import loop_tf, margins
from tse_fb.tune import JITTER_FRACTION, design_axis, tune

from conftest import REPO, jog_long_scissors, subprocess_env

IDENTIFY_PLAN = REPO / "experiments" / "identify.toml"
TRUE = LoopPlant(gain=(0.95, 0.96, 1.04, 0.97, 0.93, 1.03), delay_frames=3, pole=0.5)


@pytest.fixture(scope="module")
def closed_log(tmp_path_factory):
    """A closed-loop run of the identification plan at 100 Hz on a known plant."""
    path = tmp_path_factory.mktemp("closed") / "log.mcap"
    write_log(path, Plan.from_toml(IDENTIFY_PLAN), 100.0, "closed-loop", Gains(kp=(6.0,) * 6), TRUE, seed=3)
    return path


@pytest.fixture(scope="module")
def closed_data(closed_log):
    return load_run(closed_log.parent)


def test_identification_recovers_gain_delay_lag_and_noise(closed_data):
    assert closed_data.ts == pytest.approx(0.01, rel=1e-9)
    assert closed_data.mode == "closed-loop"
    ident = identify(closed_data)
    for i, name in enumerate(AXES):
        m = ident.plant[name]
        assert m.gain == pytest.approx(TRUE.gain[i], abs=max(0.005, 3 * m.gain_se)), name
        # dead time plus the lag's mean delay a/(1-a): what a ramp (the rotations' slow reference) can tell
        assert m.delay_frames + m.pole / (1 - m.pole) == pytest.approx(4.0, abs=0.5), name
        if i < 3:  # the translations' faster ramps separate the dead time from the lag
            assert m.delay_frames == TRUE.delay_frames, name
            assert m.pole == pytest.approx(TRUE.pole, abs=0.08), name
        assert m.noise_std == pytest.approx(TRUE.noise[i], rel=0.1), name
        # the fit is all the noise allows: 1 - |noise| / |y - mean y|
        y, noise = closed_data.m[:, i], closed_data.m[:, i] - closed_data.truth[:, i]
        best = 100 * (1 - np.nanstd(noise) / np.nanstd(y))
        assert best - 1.5 < m.fit_percent < best + 1.5, name
        assert m.gain_se < 0.01
    # the log feeds back the mocap pose, so the feedback path is the same plant
    assert ident.feedback["x"].gain == pytest.approx(TRUE.gain[0], abs=0.01)


def test_identification_from_an_open_loop_log(tmp_path):
    plant = dataclasses.replace(TRUE, delay_frames=5, pole=0.2)
    path = tmp_path / "log.mcap"
    write_log(path, Plan.from_toml(IDENTIFY_PLAN), 100.0, "open-loop", Gains(), plant, seed=5)
    data = load_run(path)
    assert data.mode == "open-loop"
    for i in (0, 2, 3):  # x, z, roll
        m = identify_axis(data.c, data.m, data.ts, i)
        assert m.gain == pytest.approx(plant.gain[i], abs=0.01)
        assert m.delay_frames == 5
        assert m.pole == pytest.approx(0.2, abs=0.1)


def test_model_transfer_function_matches_its_simulation():
    m = AxisModel(axis="x", path="plant", ts=0.01, gain=0.9, delay_frames=4, pole=0.6, offset=0.0, noise_std=1e-4,
                  fit_percent=100, gain_se=0, excitation=1, samples=1)
    u = np.r_[np.zeros(5), np.ones(40)]
    resp = ct.forced_response(m.tf(), np.arange(len(u)) * 0.01, u)
    assert np.allclose(resp.outputs, m.simulate(u), atol=1e-12)


def test_design_without_a_gain_in_bounds_falls_back_to_the_run_gains(closed_data):
    """No Kp keeps the linear jog's overshoot under a bound of -1 %: with the run's gains given, the design
    analyses those (the check through the loop decides); without, it refuses naming the axis."""
    ident = identify(closed_data, ("x",))
    d = design_axis(ident.plant["x"], ident.feedback["x"], pm_target=60.0, speed=0.04, max_overshoot=-1.0,
                    logged=(7.0, 0.5, 0.02, 0.0, 1.05))
    assert (d.tuned.kp, d.tuned.ki, d.tuned.ff_gain) == (7.0, 0.5, 1.05)
    assert d.limited_by.startswith("linear model: the jog overshoots")
    with pytest.raises(ConfigError, match="axis x: no gains for the identified loop"):
        design_axis(ident.plant["x"], ident.feedback["x"], pm_target=60.0, speed=0.04, max_overshoot=-1.0)


def test_design_meets_its_phase_margin_on_the_identified_model(closed_data):
    ident = identify(closed_data, ("x",))
    quiet = dataclasses.replace(ident.feedback["x"], noise_std=1e-6, residual_std=1e-6)  # the margin sets Kp
    d = design_axis(ident.plant["x"], quiet, pm_target=60.0, speed=0.04, max_overshoot=100.0)
    assert d.limited_by == "phase margin"
    # check with python-control directly, independently of the design's own search
    gm, pm, wcg, wcp = ct.margin(loop_tf(quiet, d.tuned.kp, d.tuned.ki))
    assert pm == pytest.approx(60.0, abs=1.0)
    assert gm > 2.0
    assert d.tuned.phase_margin_deg == pytest.approx(pm, abs=0.5)
    assert np.all(np.abs(ct.feedback(loop_tf(quiet, d.tuned.kp, d.tuned.ki), 1).poles()) < 1)
    # a larger margin asks for a smaller gain
    d70 = design_axis(ident.plant["x"], quiet, pm_target=70.0, speed=0.04, max_overshoot=100.0)
    assert d70.tuned.phase_margin_deg >= 69.0 and d70.tuned.kp < d.tuned.kp
    # the doubled gain error stays stable
    assert d.doubled.stable and d.doubled.phase_margin_deg > 45


def test_noise_limits_the_gain(closed_data):
    ident = identify(closed_data, ("y",))
    fb = ident.feedback["y"]
    quiet = design_axis(ident.plant["y"], dataclasses.replace(fb, noise_std=1e-6, residual_std=1e-6),
                        max_overshoot=100.0)
    noisy = design_axis(ident.plant["y"], dataclasses.replace(fb, noise_std=1e-4, residual_std=1e-4),
                        max_overshoot=100.0)
    assert noisy.limited_by == "noise"
    assert noisy.tuned.kp < quiet.tuned.kp
    assert noisy.tuned.jitter <= JITTER_FRACTION * 1e-4 * 1.001


def test_margins_of_a_known_loop():
    """An integrator with a delay: PM = 90 deg - w_c * delay (continuous-time estimate) to within a degree."""
    m = AxisModel(axis="x", path="feedback", ts=0.001, gain=1.0, delay_frames=20, pole=0.0, offset=0.0,
                  noise_std=0.0, fit_percent=100, gain_se=0, excitation=1, samples=1)
    mg = margins(m, 10.0, 0.0)
    assert mg["w_gc"] == pytest.approx(10.0, rel=0.01)
    assert mg["pm_deg"] == pytest.approx(90.0 - math.degrees(10.0 * (0.020 + 0.0005)), abs=1.0)


def test_flat_log_is_refused_with_the_axis_and_the_numbers(tmp_path):
    flat = tmp_path / "flat.toml"
    flat.write_text('name = "flat"\nstart_pose = [0.0, 0.0, 1.17316, 0.0, 0.0, 0.0]\nhold_s = 4.0\n'
                    '[[steps]]\njog_mm = [0.0, 0.0, 0.0]\n')
    log = tmp_path / "run" / "log.mcap"
    write_log(log, Plan.from_toml(flat), 100.0, "closed-loop", Gains(), TRUE, seed=1)
    with pytest.raises(ExcitationError, match=r"axis x is not excited enough .* peak to peak, needs >= "):
        identify(load_run(log))
    proc = subprocess.run([sys.executable, "-m", "tse_fb", "tune", str(log.parent), "--out", str(tmp_path / "t")],
                          capture_output=True, text=True, env=subprocess_env(), timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "axis x" in lines[0] and "mm peak to peak" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "t" / "gains.toml").exists()


def test_one_axis_unexcited_names_that_axis(closed_log, tmp_path):
    """The paper's jog excites only translations: tuning all six axes refuses at roll."""
    path = tmp_path / "log.mcap"
    write_log(path, Plan.from_toml(REPO / "experiments" / "short_jog.toml"), 100.0, "closed-loop", Gains(), TRUE)
    with pytest.raises(ExcitationError, match=r"axis roll .* mrad peak to peak"):
        identify(load_run(path))
    ident = identify(load_run(path), ("x", "y", "z"))
    assert set(ident.plant) == {"x", "y", "z"}


def test_gains_file_round_trips_into_the_controller(closed_log, tmp_path):
    from programs.controller import Controller, load
    from tse_fb.sysconfig import SystemConfig

    base = Gains(max_slide_speed_m_s=0.012, ref_speed_m_s=0.035, note="lab")
    base_path = tmp_path / "base.toml"
    base.to_toml(base_path)
    out = tmp_path / "tune"
    result = tune(closed_log.parent, out=out, gains_in=str(base_path), axes=("x", "y", "z"), plot=False)
    gains = Gains.from_toml(out / "gains.toml")
    tuned = result["axes"]
    assert gains.kp[:3] == tuple(round(tuned[a]["check"]["chosen"]["kp"], 3) for a in "xyz")  # the self-checked choice
    assert gains.kp[3:] == base.kp[3:] and gains.ki[3:] == base.ki[3:]  # untuned axes kept
    assert (gains.max_slide_speed_m_s, gains.ref_speed_m_s) == (0.012, 0.035)  # non-gain fields kept
    assert "tse-fb tune" in gains.note
    assert (out / "tune_report.txt").read_text().count("\n") > 5
    # the controller reads it with --gains
    cfg = SystemConfig(REPO / "configs" / "sim.toml")
    geom, ccfg, g2, plan = load(cfg, "closed-loop", None, str(out / "gains.toml"))
    assert g2 == gains
    ctl = Controller(geom, ccfg, g2)
    assert ctl.gains.kp == gains.kp and np.allclose(ctl.law._kp, gains.kp)
    # the identified plant gain (x, y, z with couplings) is written and starts the estimator's gain states
    G = np.asarray(gains.model_gain, float).reshape(3, 3)
    for i, a in enumerate("xyz"):
        assert G[i, i] == pytest.approx(tuned[a]["plant"]["gain"], abs=1e-6)
    assert np.allclose(np.asarray(ctl.filter.config.initial_gain).reshape(3, 3), G - np.eye(3))
    assert np.allclose(ctl.filter.gain[:3, :3], G - np.eye(3))   # before any frame: the prior mean


def test_report_png_is_written(closed_log, tmp_path):
    result = tune(closed_log.parent, out=tmp_path, axes=("x", "roll"))
    png = tmp_path / "tune_report.png"
    assert png.exists() and png.stat().st_size > 20_000
    roll = result["axes"]["roll"]["plant"]
    assert roll["delay_frames"] + roll["pole"] / (1 - roll["pole"]) == pytest.approx(4.0, abs=0.5)


def test_pose_from_markers_inverts_the_marker_model():
    geom = Geometry.reference()
    rng = np.random.default_rng(0)
    p = np.array(CENTRE_POSE) + rng.normal(size=(50, 6)) * [5e-3, 5e-3, 5e-3, 0.05, 0.05, 0.05]
    assert np.allclose(pose_from_markers(kinematics.markers(p, geom), geom), p, atol=1e-12)
    assert pose_from_markers(kinematics.markers(p[0], geom), geom).shape == (6,)


def test_commanded_pose_is_the_forward_kinematics():
    geom = Geometry.reference()
    t = np.arange(2000) * 0.01
    p = np.array(CENTRE_POSE) + np.stack([0.006 * np.sin(t), 0.004 * np.cos(0.7 * t), 0.003 * np.sin(0.3 * t),
                                          0.02 * np.sin(t), 0.01 * np.sin(0.5 * t), 0.03 * np.cos(t)], axis=1)
    q = kinematics.inverse(p, geom)
    assert np.abs(commanded_pose(q, geom, 1) - p).max() < 1e-12  # exact everywhere
    # default: exact solutions every 0.1 mm of slide travel, first-order steps between (< 1 um, 10 urad)
    err = np.abs(commanded_pose(q, geom) - p).max(axis=0)
    assert np.all(err[:3] < 1e-6) and np.all(err[3:] < 1e-5)
    assert np.abs(commanded_pose(q, geom, 8) - p).max() < 5e-5  # forced sparse: the second order shows


def test_bad_arguments_are_one_line_errors(closed_log, tmp_path):
    for extra, text in ((["--axes", "x,w"], "unknown axis 'w'"), (["--phase-margin", "95"], "phase-margin")):
        proc = subprocess.run([sys.executable, "-m", "tse_fb", "tune", str(closed_log), "--out", str(tmp_path), *extra],
                              capture_output=True, text=True, env=subprocess_env(), timeout=60)
        assert proc.returncode == 2 and text in proc.stderr and "Traceback" not in proc.stderr
    with pytest.raises(ConfigError, match="no log at"):
        load_run(tmp_path / "nothing")


def _jog_through_the_law(gains, delay_cycles=3, steps=120, dt=0.01):
    """The real FeedbackLaw on a robot whose scissors are 2 % longer than its model, seeing the pose late:
    the x error to the goal after each cycle."""
    poses, goal, _ = jog_long_scissors(gains, delay_cycles, steps, dt)
    return poses[:, 0] - goal[0]


def test_reference_model_takes_the_loop_delay_out_of_the_error():
    """With the plain error the gain integrates delay x speed during the ramp and overshoots; with the
    reference model (the loop's own delay) the same gain overshoots only by the plant's own gain error
    (the longer scissors move the plate ~6 % too far), and settles sooner."""
    base = Gains(kp=(25.0,) * 6, max_slide_speed_m_s=0.05)
    plain = _jog_through_the_law(base)
    model = _jog_through_the_law(dataclasses.replace(base, ref_delay_s=(0.03,) * 6))
    assert plain.max() > 0.2 * 0.00635
    assert model.max() < 0.07 * 0.00635 and model.max() < 0.3 * plain.max()
    for err in (plain, model):
        assert abs(err[-1]) < 2e-6

    def settle(err):
        outside = np.flatnonzero(np.abs(err) > 1e-4)
        return outside[-1] + 1

    assert settle(model) < settle(plain)
    # off by default: zero delay and lag are the plain law, step for step
    assert np.array_equal(_jog_through_the_law(dataclasses.replace(base, ref_delay_s=(0.0,) * 6)), plain)


def test_frames_after_the_drives_stopped_are_left_out(tmp_path):
    """A run whose drives quick-stopped half way: the plate stops, the commands run on. The frames after the
    stop are left out, and the part before still gives the plant."""
    path = tmp_path / "log.mcap"
    write_log(path, Plan.from_toml(REPO / "experiments" / "short_jog.toml"), 100.0, "closed-loop", Gains(), TRUE,
              seed=2, drives_stop_s=5.4)
    data = load_run(path)
    assert data.left_out == pytest.approx(data.n - 540, abs=5)
    m = identify(data, ("x", "y")).plant
    assert m["x"].gain == pytest.approx(TRUE.gain[0], abs=0.01)
    assert m["y"].gain == pytest.approx(TRUE.gain[1], abs=0.01)
    # z was jogged only after the stop: nothing to identify it from, and the refusal says so
    with pytest.raises(ExcitationError, match=r"axis z .* usable frames"):
        identify(data, ("z",))
