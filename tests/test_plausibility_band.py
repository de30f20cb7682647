"""The band of plausible model errors (docs/estimator.md, plausibility): it widens with slide travel, so a long
move on a robot whose model error grows with travel stays plausible, and shrinks to a fused frame's, so that a
forged stream cannot drag the estimate away while the plate stands."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bridges.plant import DEFAULT_PLANT_FILE, Plant, PlantConfig
from estimators.pose_filter import EstimatorConfig, PoseFilter
from tse_fb import kinematics
from tse_fb.geometry import CENTRE_POSE, Geometry

GEOM = Geometry.reference()
REPO = Path(__file__).resolve().parents[1]
T0 = 10**18
DT = 10_000_000  # 100 Hz, frames and drive states alike


def feed(f, q, markers, t, rng, noise=0.3e-3):
    f.on_drive_state(q, t)
    return f.on_markers(np.asarray(markers) + rng.normal(0.0, noise, (3, 3)), (True, True, True), t + DT // 2)


def test_a_forged_stream_creeping_away_while_the_plate_stands_is_stopped_at_the_confirm_tolerance():
    """Genuine frames for 2 s, then only a stranger's, 1 mm/s further away each second (slow enough for the
    filter's resets to re-lock onto it one step at a time, were the band re-centred on each fused frame). The
    plate stands: the band shrank to the genuine frames' within confirm_tolerance_m and does not widen, so the
    estimate stays within it and a fault latches once the stream leaves it."""
    cfg = EstimatorConfig()
    f = PoseFilter(GEOM, cfg)
    rng = np.random.default_rng(4)
    q = kinematics.inverse(np.asarray(CENTRE_POSE), GEOM)
    true = np.asarray(CENTRE_POSE) + np.array([2e-3, -1e-3, 4e-3, 0.0, 0.0, 0.0])  # a model error of a few mm
    m_true = np.asarray(kinematics.markers(true, GEOM))
    t = T0
    for _ in range(200):
        feed(f, q, m_true, t, rng)
        t += DT
    assert f.estimate(t).status == "ok"
    lo, hi = f.model_error_band
    tol = np.array([cfg.confirm_tolerance_m] * 3 + [cfg.confirm_tolerance_rad] * 3)
    err = true - np.asarray(CENTRE_POSE)
    assert np.all(hi - lo <= 2 * tol + 1e-12) and np.all((lo < err) & (err < hi)), (lo, hi)
    worst, latched_at = 0.0, None
    for k in range(3000):  # 30 s: the stream reaches 30 mm
        off = np.array([1e-3 * k * DT * 1e-9, 0.0, 0.0])
        feed(f, q, m_true + off, t, rng)
        t += DT
        worst = max(worst, abs(f.estimate(t).pose[0] - true[0]))
        if f.fault and latched_at is None:
            latched_at = off[0]
    # confirm_tolerance_m is 10 mm: an absolute bound of 25 mm (max_model_error_m) let it drag 25 mm
    assert latched_at is not None and latched_at < 12e-3, latched_at
    assert worst < 11e-3, worst
    assert "encoder pose" in f.fault


def test_a_long_move_whose_model_error_grows_with_travel_stays_plausible():
    """The default simulated robot from the centre pose down to 0.6 m over 15 s: its model error grows from
    0.3 mm to 38 mm with the travel (an absolute 25 mm bound refused it and latched a fault). Every frame is
    plausible, no fault, the estimate healthy; at the end a frame 20 mm off the plate is still refused."""
    f = PoseFilter(GEOM, EstimatorConfig())
    plant = Plant(PlantConfig.from_toml(DEFAULT_PLANT_FILE), kinematics.inverse(np.asarray(CENTRE_POSE), GEOM))
    rng = np.random.default_rng(5)
    a, b = np.asarray(CENTRE_POSE), np.array([0.0, 0.0, 0.6, 0.0, 0.0, 0.0])
    qa, qb = kinematics.inverse(a, GEOM), kinematics.inverse(b, GEOM)
    t = T0
    n = 1500
    for k in range(n + 300):
        q = qa + min(k / n, 1.0) * (qb - qa)
        pose, _, markers = plant.update(q)
        feed(f, q, markers, t, rng)
        t += DT
    err = np.linalg.norm(pose[:3] - kinematics.forward(q, GEOM)[:3])
    assert err > 0.03, err  # the travel the test is about
    c = f.counters
    assert c.frames_implausible == 0 and c.faults == 0, f.last_refusal
    est = f.estimate(t)
    assert est.status == "ok", est.reason
    assert np.linalg.norm(est.pose[:3] - pose[:3]) < 0.2e-3
    res = feed(f, q, markers + np.array([0.02, 0.0, 0.0]), t, rng)
    assert not res.fused and "implausible" in res.reason


def test_the_parameter_sensitivity_is_the_pose_change_a_link_error_makes():
    """S sigma of estimators/sensitivity.py against forward kinematics solved with scissor 2's l0 and scissor 1's
    L actually off (by a hundredth of the stated uncertainty, where first order holds), at a low pose where the
    scissors are flat and at the centre: in z it is 2.6 times larger at the bottom."""
    import dataclasses
    from estimators.sensitivity import ParameterSensitivity
    sens = ParameterSensitivity(GEOM, 0.0165, 0.0004, 0.003)
    assert sens.size == 9
    size = {}
    for z in (0.45, CENTRE_POSE[2]):
        p = np.array([0.0, 0.0, z, 0.0, 0.0, 0.0])
        S = sens.of(p, np.linalg.inv(kinematics.inverse_jacobian(p, GEOM)))
        q = kinematics.inverse(p, GEOM)
        e = GEOM.scissors
        for col, name, i, sigma in ((0, "L_m", 0, 0.0165), (4, "l0_m", 1, 0.0004)):
            v = list(getattr(e, name))
            v[i] += 0.01 * sigma
            g = dataclasses.replace(GEOM, scissors=dataclasses.replace(e, **{name: tuple(v)}))
            moved = (kinematics.forward(q, g, guess=p) - p) / 0.01
            # first order: the rest is the second-order coupling of the tilt (under 0.1 % of the column)
            assert np.abs(S[:, col] - moved).max() <= 0.01 * np.abs(moved).max(), (z, name, S[:, col], moved)
        size[z] = np.abs(S[2]).sum()
    assert size[0.45] > 2 * size[CENTRE_POSE[2]], size  # 61 mm against 24 mm of z


def _descend(cfg, plant_file, z_end, seconds=12.0, outage=None):
    """Genuine frames of a simulated robot while its encoders run from the centre pose's straight to where the
    robot stands at z_end (open loop); no frames in ``outage = (first, last)`` (frame numbers)."""
    f = PoseFilter(GEOM, cfg)
    pc = PlantConfig.from_toml(plant_file)
    plant = Plant(pc, kinematics.inverse(np.asarray(CENTRE_POSE), GEOM))
    rng = np.random.default_rng(6)
    qa = kinematics.inverse(np.asarray(CENTRE_POSE), GEOM)
    s_true = kinematics.inverse(pc.undeflect(np.array([0.0, 0.0, z_end, 0.0, 0.0, 0.0])), pc.true_geometry(pc.robot()))
    ref = plant.lead_reference_m  # the encoders of those true slides (Plant.true_slides inverted)
    qb = ref + (s_true - plant.zero_offset - ref) / (1.0 + plant.lead)
    n, t = int(seconds / (DT * 1e-9)), T0
    for k in range(n + 100):
        q = qa + min(k / n, 1.0) * (qb - qa)
        pose, _, markers = plant.update(q)
        if outage is not None and outage[0] <= k <= outage[1]:
            f.on_drive_state(q, t)
        else:
            feed(f, q, markers, t, rng)
        t += DT
    return f, q, pose, markers, t, rng


def test_the_doubled_plants_descent_stays_plausible_where_the_model_error_outgrows_the_linear_bound():
    """The doubled robot's encoders from the centre pose down to where it stands at 0.51 m (the nominal model
    reads 0.17 m there: a model error of 340 mm): near the bottom that error grows faster than
    model_error_per_travel (0.5) of the pose change |J| |dq| the slide travel can make. With the link-parameter term every frame
    is plausible and the estimate follows the plate; without it (uncertainties 0) a fault latches on the way.
    A 4 s outage on the way (frames 700-1100: the slides move 4.6 mm, the model error grows 130 mm) takes the
    band's stepwise widening along the slide path of the gap, both terms. At the end a frame 60 mm off the
    plate is still refused."""
    doubled = REPO / "configs" / "plant_doubled_error.toml"
    f, q, pose, markers, t, rng = _descend(EstimatorConfig(), doubled, 0.51, outage=(700, 1100))
    assert pose[2] - kinematics.forward(q, f.geom)[2] > 0.2  # the model error the test is about (no alpha stops)
    assert f.counters.frames_implausible == 0 and not f.fault, f.last_refusal
    est = f.estimate(t)
    assert est.status == "ok", est.reason
    assert np.linalg.norm(np.asarray(est.pose[:3]) - pose[:3]) < 1e-3
    res = feed(f, q, markers + np.array([0.0, 0.0, 0.06]), t, rng)
    assert not res.fused and "implausible" in res.reason, res.reason
    off = EstimatorConfig(model_uncertainty_L_m=0.0, model_uncertainty_l0_m=0.0, model_uncertainty_d_m=0.0)
    f0, *_ = _descend(off, doubled, 0.51)
    assert f0.fault and "outside the" in f0.fault, f0.fault


def test_standing_still_the_parameter_term_adds_nothing():
    """At rest the band only shrinks, with the link-parameter term as without it: the band after 2 s of genuine
    frames at the centre pose is the same for both."""
    bands = []
    for cfg in (EstimatorConfig(), EstimatorConfig(model_uncertainty_L_m=0.0, model_uncertainty_l0_m=0.0,
                                                   model_uncertainty_d_m=0.0)):
        f = PoseFilter(GEOM, cfg)
        rng = np.random.default_rng(4)
        q = kinematics.inverse(np.asarray(CENTRE_POSE), GEOM)
        m = np.asarray(kinematics.markers(np.asarray(CENTRE_POSE) + np.array([2e-3, 0, 1e-3, 0, 0, 0]), GEOM))
        t = T0
        for _ in range(200):
            feed(f, q, m, t, rng)
            t += DT
        bands.append(np.concatenate(f.model_error_band))
    assert np.array_equal(bands[0], bands[1])



def test_a_robot_whose_link_errors_add_up_at_the_zero_pose_starts_without_a_fault():
    """The drives are zeroed by their slides: a robot 20 mm short in L and 1 mm short in l0 (errors of the doubled
    plant's size, signs that add) stands 40 mm below forward(q) at the zero pose, beyond max_model_error_m (25 mm).
    Its first frames are plausible with the link-uncertainty term, a fault latches without it, and a frame 80 mm
    off is refused with it."""
    import dataclasses
    plant_cfg = dataclasses.replace(PlantConfig.from_toml(DEFAULT_PLANT_FILE), L_error_m=-0.020, l0_error_m=-0.001)
    q = kinematics.inverse(np.asarray(CENTRE_POSE), GEOM)
    plant = Plant(plant_cfg, q)
    pose, _, markers = plant.update(q)
    assert pose[2] - CENTRE_POSE[2] < -0.035  # the error the test is about
    for cfg, plausible in ((EstimatorConfig(), True),
                           (EstimatorConfig(model_uncertainty_L_m=0.0, model_uncertainty_l0_m=0.0,
                                            model_uncertainty_d_m=0.0), False)):
        f = PoseFilter(GEOM, cfg)
        rng = np.random.default_rng(5)
        t = T0
        for _ in range(100):
            feed(f, q, markers, t, rng)
            t += DT
        assert (f.counters.frames_implausible == 0 and not f.fault) == plausible, (f.fault, f.last_refusal)
    f = PoseFilter(GEOM, EstimatorConfig())
    res = feed(f, q, np.asarray(markers) + np.array([0.0, 0.0, -0.08]), T0, np.random.default_rng(5))
    assert not res.fused and "implausible" in res.reason, res.reason
