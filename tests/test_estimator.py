"""The pose filter against the truth in simulation: error, consistency, late, partial and bad frames, outages.

The realistic robot (``TRUE_GEOM``, ``ENC``) has L +0.5 %, l0 -0.2 %, lead errors
of +1 % and -0.5 % on two slides and zero offsets of 0.1 and -0.05 mm, so the
nominal model ``forward(q_encoder)`` misses the true pose by ~3 mm in z and
tens of mrad in tilt. It runs the paper's six 6.35 mm jogs about the centre
pose; markers are the true geometry's, with 0.3 mm noise, 20 ms late.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

from estimators import sim
from estimators.history import EncoderHistory, HistoryError
from estimators.models import ProcessNoise, pose_map, process_noise, transition
from estimators.pose_filter import EstimatorConfig, PoseFilter
from tse_fb import kinematics
from tse_fb.config import ConfigError
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.messages import DriveState, MarkerFrame, PoseEstimate, decode, encode

GEOM = Geometry.reference()
TRUE_GEOM = dataclasses.replace(GEOM, L=GEOM.L * 1.005, l0=GEOM.l0 * 0.998)
ENC = sim.EncoderErrors(lead_scale=(1.01, 1, 1, 1, 0.995, 1), zero_m=(0, 1e-4, 0, 0, -5e-5, 0))
JOGS = sim.paper_jogs()  # +x -x +y -y +z -z, 0.6 s apart from t = 0.5 s
DURATION_S = 4.5
CONVERGED_S = 1.0  # after this the filter has settled (first jog done)
KINDS = ("ekf", "ukf")  # filter cores (estimators.core); the key tests run on both


def trajectory(t_s):
    return sim.jog_trajectory(t_s, JOGS)


def realistic(seed=1, **kw):
    return sim.geometry_error_scenario(GEOM, TRUE_GEOM, ENC, trajectory, DURATION_S, np.random.default_rng(seed), **kw)


def since_start(rep):
    return (rep.now_ns - rep.now_ns[0]) * 1e-9


def make(kind="ekf", **kw):
    return PoseFilter(GEOM, EstimatorConfig(kind=kind, **kw))


@pytest.fixture(scope="module", params=KINDS)
def run1(request):
    sc = realistic(1)
    f = make(request.param)
    return sc, f, sim.replay(f, sc)


# ---------------------------------------------------------------- accuracy and consistency
def test_tracks_truth_well_below_marker_noise(run1):
    sc, f, rep = run1
    model_err = np.abs(rep.model_pose - rep.pose_true)
    assert model_err[:, 2].max() > 2e-3 and model_err[:, 3:5].max() > 0.01  # the model alone is mm / 10 mrad off
    late = since_start(rep) > CONVERGED_S
    err = rep.error[late]
    rms = np.sqrt((err[:, :3] ** 2).mean(axis=0))
    assert np.all(rms < 0.1e-3), f"position RMS error {rms * 1e3} mm (marker noise 0.3 mm)"
    assert np.abs(err[:, :3]).max() < 0.4e-3
    assert np.sqrt((err[:, 3:] ** 2).mean()) < 1.5e-3  # rad; tilt from 0.1 m marker spacing
    c = f.counters
    assert c.frames_fused == sc.capture_ns.size and c.frames_rejected == 0 and c.refused == 0
    assert set(rep.status[1:]) == {"ok"}


def test_realistic_nis_in_bounds_and_nees_not_overconfident(run1):
    _, _, rep = run1
    late = since_start(rep) > CONVERGED_S
    k = int(late.sum())
    nis = np.array([r.nis for r in rep.results])[late]
    lo, hi = chi2.ppf([0.025, 0.975], 9 * k) / k
    assert lo < nis.mean() < hi, (nis.mean(), lo, hi)
    # The real model error is deterministic, the filter's process noise a conservative random walk:
    # the estimate may be better than its covariance says, never worse.
    nees = rep.nees()[late]
    assert nees.mean() < chi2.ppf(0.975, 6 * k) / k, nees.mean()


def test_consistency_monte_carlo_on_the_filters_own_model():
    """NEES and NIS averaged over 40 runs, at every frame, inside the two-sided 95 % chi-square interval.

    40 runs, not 20: with the gain states the filter remembers for seconds, so a run's errors are correlated
    over much of the 3.3 s scenario and 20 runs give too few independent stretches for a per-frame fraction
    (one set of 20 fails at 0.875, seven others pass); the interval per frame is the narrower for it.
    """
    # The scenario draws the model error from the prior (10 mm, 0.05 rad per axis): wider than the physical
    # plausibility bounds of the robot, which are not what this test is about.
    cfg = EstimatorConfig(max_model_error_m=1.0, max_model_error_rad=1.0)
    runs = 40
    nees, nis = [], []
    traj = lambda t: sim.jog_trajectory(t, JOGS, step_s=0.5, ramp_s=0.25, start_s=0.3)  # noqa: E731
    for r in range(runs):
        sc = sim.random_walk_scenario(GEOM, cfg, traj, 3.3, np.random.default_rng(100 + r))
        rep = sim.replay(PoseFilter(GEOM, cfg), sc)
        nees.append(rep.nees())
        nis.append([x.nis for x in rep.results])
    nees, nis = np.mean(nees, axis=0), np.mean(nis, axis=0)  # average over runs, per frame
    lo6, hi6 = chi2.ppf([0.025, 0.975], 6 * runs) / runs
    lo9, hi9 = chi2.ppf([0.025, 0.975], 9 * runs) / runs
    inside_nees = np.mean((nees > lo6) & (nees < hi6))
    inside_nis = np.mean((nis > lo9) & (nis < hi9))
    assert inside_nees > 0.9 and inside_nis > 0.9, (inside_nees, inside_nis)
    assert abs(nees.mean() - 6) < 0.6 and abs(nis.mean() - 9) < 0.6, (nees.mean(), nis.mean())


# ---------------------------------------------------------------- the gain-error states
RANDOM_WALK = EstimatorConfig(  # the filter without gain states, with the motion noise it then needed
    motion_m_per_sqrt_m=1e-2, motion_rad_per_sqrt_m=5e-2, initial_sigma_gain=0.0, initial_sigma_gain_rad_per_m=0.0,
    gain_drift_per_sqrt_s=0.0, gain_drift_rad_per_m_per_sqrt_s=0.0, gain_motion_per_sqrt_m=0.0,
    gain_motion_rad_per_m_per_sqrt_m=0.0)


def true_gain_error(pose):
    """d (p_true - forward(q_enc)) / d forward(q_enc)[:3] (6, 3) of the realistic robot, by central differences."""
    def delta_and_model(p):
        f = kinematics.forward(ENC.read(kinematics.inverse(p, TRUE_GEOM)), GEOM)
        return p - f, f
    D, Fm = np.zeros((6, 3)), np.zeros((6, 3))
    for j in range(3):
        h = np.zeros(6)
        h[j] = 1e-4
        (d1, f1), (d0, f0) = delta_and_model(pose + h), delta_and_model(pose - h)
        D[:, j], Fm[:, j] = (d1 - d0) / 2e-4, (f1 - f0) / 2e-4
    return D @ np.linalg.inv(Fm[:3])


def test_gain_error_learned_from_one_jog_per_axis(run1):
    """After +-x, +-y, +-z the 18 entries of G's translation columns match the robot's true gain error, within
    3 sigma."""
    _, f, _ = run1
    G_true = true_gain_error(np.array(CENTRE_POSE))
    assert np.abs(G_true[2]).max() > 0.01  # z moves by 1-2 % of a y or z jog more than the model says
    x, P = f.state
    sig = np.sqrt(np.diag(P)[6:]).reshape(6, 6)[:, :3]
    assert np.all(np.abs(f.gain[:, :3] - G_true) < 3 * sig), (f.gain[:, :3] - G_true) / sig
    # Learnt from priors of 0.1 m/m and 0.5 rad/m. The model's pose turns by a few mrad during these jogs, so G's
    # rotation columns share what the translation jogs tell (0.014 m/m and 0.105 rad/m with them, gain_lever_m 0.5;
    # 0.007 and 0.087 without, for the same estimate), and G's random walk per slide path is wider than it was
    # (gain_motion_per_sqrt_m 0.1, for the whole workspace): 0.015 m/m and 0.18 rad/m.
    assert sig[:3].max() < 0.1 / 5 and sig[3:].max() < 0.5 / 2.5


def test_gain_states_track_a_repeated_jog_better_than_a_random_walk(run1):
    """The return jogs (-x, -y, -z) follow a move along an axis already seen: G predicts them."""
    sc, f, rep = run1
    rep_rw = sim.replay(PoseFilter(GEOM, dataclasses.replace(RANDOM_WALK, kind=f.config.kind)), sc)
    t = since_start(rep)
    ret = np.zeros(t.size, bool)
    for k in (1, 3, 5):  # jog k and its hold
        ret |= (t >= 0.5 + k * 0.6) & (t < 0.5 + (k + 1) * 0.6)
    rms = math.sqrt((np.linalg.norm(rep.error[ret, :3], axis=1) ** 2).mean())
    rms_rw = math.sqrt((np.linalg.norm(rep_rw.error[ret, :3], axis=1) ** 2).mean())
    assert rms < 60e-6 and rms < 0.6 * rms_rw, (rms, rms_rw)


def test_backlash_model_removes_the_reversal_error():
    """8 um of nut backlash (a 0.27 mm z step at each reversal): with backlash_m the filter predicts it."""
    enc = dataclasses.replace(ENC, backlash_m=(8e-6,) * 6)
    sc = sim.geometry_error_scenario(GEOM, TRUE_GEOM, enc, trajectory, DURATION_S, np.random.default_rng(1))
    rms = {}
    for b in (0.0, 8e-6):
        rep = sim.replay(PoseFilter(GEOM, EstimatorConfig(backlash_m=(b,) * 6)), sc)
        late = since_start(rep) > CONVERGED_S
        rms[b] = math.sqrt((np.linalg.norm(rep.error[late, :3], axis=1) ** 2).mean())
    assert rms[8e-6] < 70e-6 and rms[8e-6] < 0.75 * rms[0.0], rms


def test_initial_gain_is_the_prior_of_the_gain_states_and_survives_a_reset():
    """A known gain error (tse-fb tune's model_gain - I) is G's prior mean, at initial_sigma_gain_known."""
    g = (0.05, -0.01, 0.0, 0.02, 0.06, 0.0, 0.01, 0.0, 0.11)
    f = make(initial_gain=g, initial_sigma_gain_known=0.004)
    assert np.allclose(f.gain[:3, :3], np.reshape(g, (3, 3))) and not f.gain[3:].any() and not f.gain[:3, 3:].any()
    _, P = f.state
    assert P[6, 6] == pytest.approx(0.004 ** 2) and P[6 + 6 * 2 + 2, 6 + 6 * 2 + 2] == pytest.approx(0.004 ** 2)
    assert P[6 + 3, 6 + 3] == pytest.approx(EstimatorConfig().initial_sigma_gain ** 2)   # a rotation column: unknown
    assert not make().gain.any()   # default: unknown, zero
    x, P = f.state
    x[0] = np.nan
    f._core.reset(x, P)
    assert not f._check_finite("a test")   # a non-finite state resets to the prior, the known gain included
    assert np.allclose(f.gain[:3, :3], np.reshape(g, (3, 3)))
    with pytest.raises(ConfigError, match="initial_gain"):
        EstimatorConfig.from_mapping({"initial_gain": [0.0] * 8}, "e")


# ---------------------------------------------------------------- late frames
def test_late_frames_fused_at_capture_time_beat_ignoring_the_delay(run1):
    sc, f, rep = run1
    rep_naive = sim.replay(make(f.config.kind), sc, stamp_offset_ns=sc.arrival_ns - sc.capture_ns)
    t = since_start(rep)
    speed = np.linalg.norm(np.gradient(rep.pose_true[:, :3], t, axis=0), axis=1)
    moving = (t > CONVERGED_S) & (speed > 5e-3)  # m/s; jogs peak at ~33 mm/s
    assert moving.sum() > 50
    rms = math.sqrt((np.linalg.norm(rep.error[moving, :3], axis=1) ** 2).mean())
    rms_naive = math.sqrt((np.linalg.norm(rep_naive.error[moving, :3], axis=1) ** 2).mean())
    assert rms < 0.12e-3 and rms < 0.4 * rms_naive, (rms, rms_naive)


@pytest.mark.parametrize("latency_s, enc_rate_hz, mocap_rate_hz", [
    (0.045, 200.0, 100.0),  # 45 ms late, capture times between encoder samples: interpolated
    (0.003, 100.0, 360.0),  # 3 ms late, encoders slower than mocap: capture after the newest sample, extrapolated
])
def test_latency_and_rates(latency_s, enc_rate_hz, mocap_rate_hz):
    sc = realistic(3, latency_s=latency_s, enc_rate_hz=enc_rate_hz, mocap_rate_hz=mocap_rate_hz)
    f = PoseFilter(GEOM)
    rep = sim.replay(f, sc)
    late = since_start(rep) > CONVERGED_S
    assert np.sqrt((np.linalg.norm(rep.error[late, :3], axis=1) ** 2).mean()) < 0.1e-3
    assert f.counters.frames_fused == sc.capture_ns.size and f.counters.refused == 0


# ---------------------------------------------------------------- partial frames
@pytest.mark.parametrize("kind", KINDS)
def test_frames_with_one_or_two_markers_missing(kind):
    sc = realistic(4)
    rng = np.random.default_rng(5)
    u = rng.random(sc.valid.shape[0])
    for j in range(sc.valid.shape[0]):
        if u[j] < 0.25:
            sc.valid[j, rng.integers(3)] = False  # one missing
        elif u[j] < 0.4:
            sc.valid[j] = False
            sc.valid[j, rng.integers(3)] = True  # only one seen
            sc.markers_base_m[j][~sc.valid[j]] = np.nan  # what is not valid may hold anything
    f = make(kind)
    rep = sim.replay(f, sc)
    partial = 0
    assert "initialised" in rep.results[0].reason
    for r, v in zip(rep.results[1:], sc.valid[1:]):
        assert r.fused and r.dof == 3 * sum(r.used) and all(v[i] or not r.used[i] for i in range(3))
        partial += r.used != tuple(v)
    assert partial <= 3  # the 0.999 gate may drop a good marker now and then (2 here, of ~300 full frames)
    assert sum(r.dof == 3 for r in rep.results) > 50 and sum(r.dof == 6 for r in rep.results) > 80
    late = since_start(rep) > CONVERGED_S
    assert np.all(np.sqrt((rep.error[late, :3] ** 2).mean(axis=0)) < 0.12e-3)
    assert f.counters.refused == 0


@pytest.mark.parametrize("kind", KINDS)
def test_single_marker_keeps_translation_and_lets_rotation_grow(kind):
    """Only marker 1 for the last 3 s: only 3 of 6 directions observed; the covariance says so, honestly."""
    sc = realistic(6)
    t = (sc.capture_ns - sc.capture_ns[0]) * 1e-9
    only1 = t > 1.5
    sc.valid[only1, 1:] = False
    f = make(kind)
    rep = sim.replay(f, sc)
    ts = since_start(rep)
    assert all(r.dof == 3 for r, o in zip(rep.results, only1) if o)
    sig = np.sqrt(np.diagonal(rep.cov, axis1=1, axis2=2))
    i0 = np.searchsorted(ts, 1.5)
    # Tilt no longer pinned by three markers: it grows as the plate moves away from where three markers saw it
    # (the gain error's tilt columns of y and z were never learned), and back at the centre it is still
    # more than twice what three markers give there.
    assert sig[i0:, 3:5].max(axis=0).min() > 2 * sig[i0, 3:5].max()
    sig3 = np.sqrt(np.diagonal(sim.replay(make(kind), realistic(6)).cov, axis1=1, axis2=2))
    assert sig[-1, 3:5].min() > 2 * sig3[-1, 3:5].max()
    # The estimate stays within its (grown) uncertainty, and the marker's own position stays right.
    z = np.abs(rep.error) / sig
    assert np.mean(z[i0:] < 3) > 0.97
    m_est = kinematics.markers(rep.pose[i0:], GEOM)[:, 0]
    m_true = kinematics.markers(rep.pose_true[i0:], TRUE_GEOM)[:, 0]
    assert np.sqrt(((m_est - m_true) ** 2).sum(-1).mean()) < 0.25e-3


@pytest.mark.parametrize("kind", KINDS)
def test_acquires_a_large_model_error_from_the_first_full_frame(kind):
    """Leads 10 % long: the model is 93 mm low. The first frame's pose fit sets the state; it then tracks."""
    enc = sim.EncoderErrors(lead_scale=(1.1,) * 6)
    sc = sim.geometry_error_scenario(GEOM, GEOM, enc, trajectory, DURATION_S, np.random.default_rng(11))
    # A model error this large is beyond the default plausibility bound (25 mm): this robot's config says so.
    f = PoseFilter(GEOM, EstimatorConfig(kind=kind, max_model_error_m=0.15))
    rep = sim.replay(f, sc)
    assert np.abs(rep.model_pose - rep.pose_true)[:, 2].max() > 0.09
    assert "initialised" in rep.results[0].reason and f.counters.initialisations == 1
    assert f.counters.frames_fused == sc.capture_ns.size
    t = since_start(rep)
    hold_end = np.zeros(t.size, bool)
    for k in range(len(JOGS)):
        te = 0.5 + (k + 1) * 0.6  # end of jog k's hold
        hold_end |= (t > te - 0.1) & (t < te)
    assert np.linalg.norm(rep.error[hold_end, :3], axis=1).max() < 0.1e-3
    assert 0.8 < f.mean_nis < 1.3


def test_marker_triangle_mismatch_is_flagged():
    """The real plate 1 % (1 mm) larger than the model: frames fit badly; the NIS watch says unhealthy."""
    sc = sim.geometry_error_scenario(GEOM, dataclasses.replace(GEOM, lt=GEOM.lt * 1.01), sim.EncoderErrors(),
                                     trajectory, 2.5, np.random.default_rng(12))
    f = PoseFilter(GEOM)
    rep = sim.replay(f, sc)
    assert f.mean_nis > 3 and rep.status[-1] == "unhealthy" and "mean NIS/dof" in f.status_reason
    # 5 % (5 mm): no frame fits at all, and the reason gives the measured and the model's triangle.
    sc = sim.geometry_error_scenario(GEOM, dataclasses.replace(GEOM, lt=GEOM.lt * 1.05), sim.EncoderErrors(),
                                     trajectory, 1.0, np.random.default_rng(13))
    f = PoseFilter(GEOM)
    rep = sim.replay(f, sc)
    assert f.counters.frames_fused == 0 and set(rep.status) == {"unhealthy"}
    assert "do not fit the plate model" in f.status_reason and "model 173.21" in f.status_reason
    assert "measured 181." in f.status_reason  # sqrt(3) * 105 mm, noisy


# ---------------------------------------------------------------- outliers
@pytest.mark.parametrize("kind", KINDS)
def test_swapped_and_stray_markers_rejected_and_counted(kind):
    sc = realistic(7)
    j_swap, j_stray, j_stray2, j_swap2 = 150, 200, 250, 300
    sc.markers_base_m[j_swap] = sc.markers_base_m[j_swap][[1, 0, 2]]  # Motive swapped labels 1 and 2
    sc.markers_base_m[j_stray, 2] += (0.0, 5e-3, 0.0)  # a reflection 5 mm off, taken for marker 3
    sc.valid[j_stray2, 0] = False
    sc.markers_base_m[j_stray2, 1] += (4e-3, 0.0, -3e-3)  # two markers seen, one of them stray
    sc.valid[j_swap2, 2] = False
    sc.markers_base_m[j_swap2] = sc.markers_base_m[j_swap2][[1, 0, 2]]  # two markers seen, swapped
    f = make(kind)
    rep = sim.replay(f, sc)
    r = rep.results
    # Swapped labels put the plate 215 deg from the encoder pose: physically impossible, refused before the gate.
    assert not r[j_swap].fused and "implausible" in r[j_swap].reason and "deg from the encoder pose" in r[j_swap].reason
    assert r[j_stray].fused and r[j_stray].used == (True, True, False) and r[j_stray].rejected == (False, False, True)
    assert "marker 3" in r[j_stray].reason
    assert r[j_stray2].fused and r[j_stray2].used == (False, False, True) and r[j_stray2].rejected[1]
    assert not r[j_swap2].fused and "from where the encoders put them" in r[j_swap2].reason
    c = f.counters
    assert (c.frames_implausible, c.frames_rejected, c.markers_rejected, c.frames_partial) == (2, 0, 2, 2)
    assert c.frames_fused == sc.capture_ns.size - 2 and not f.fault
    # The bad frames did not pull the estimate.
    late = since_start(rep) > CONVERGED_S
    assert np.abs(rep.error[late, :3]).max() < 0.4e-3
    msg = f.to_message(1, int(sc.enc_ns[-1]))
    assert (msg.frames_rejected, msg.markers_rejected) == (0, 2)


def test_leave_one_out_can_be_switched_off():
    sc = realistic(7)
    sc.markers_base_m[200, 2] += (0.0, 5e-3, 0.0)
    f = PoseFilter(GEOM, EstimatorConfig(leave_one_out=False))
    rep = sim.replay(f, sc)
    assert not rep.results[200].fused and f.counters.frames_rejected == 1 and f.counters.markers_rejected == 0


@pytest.mark.parametrize("kind", KINDS)
def test_reacquires_after_persistent_disagreement(kind):
    """The mocap frame jumps 8 mm for good (recalibrated): rejected for a while, then the filter resets and follows."""
    sc = realistic(8)
    t = (sc.capture_ns - sc.capture_ns[0]) * 1e-9
    jump = t > 2.0
    sc.markers_base_m[jump] += np.array([0.0, 0.0, 8e-3])
    f = make(kind)
    rep = sim.replay(f, sc)
    fused = np.array([r.fused for r in rep.results])
    assert not fused[jump][:20].any()  # rejected at first ...
    assert f.counters.resets == 1  # ... until reset_after_s (1 s) of nothing but rejections
    assert fused[t > 3.2].all()
    err = rep.error[t > 3.5]
    assert np.abs(err[:, 2] - 8e-3).max() < 0.3e-3  # now follows the (shifted) mocap frame


# ---------------------------------------------------------------- outage
@pytest.mark.parametrize("kind", KINDS)
def test_mocap_outage_coasts_then_recovers(kind):
    """2 s without frames during the jogs: coasting, covariance growing, honest error; ok again after."""
    sc = realistic(9)
    t_cap = (sc.capture_ns - sc.enc_ns[0]) * 1e-9
    a_s, b_s = 1.9, 3.9  # outage, covers the -y, +z and -z jogs
    sc = sc.drop((t_cap >= a_s) & (t_cap < b_s))
    f = make(kind)
    trace = []  # (t, status, sigma_xyz max, error norm) at every encoder sample

    def each(i, now):
        est = f.estimate(now)
        sig = math.sqrt(max(est.cov_pose[k, k] for k in range(3)))
        trace.append(((now - sc.enc_ns[0]) * 1e-9, est.status, sig, np.linalg.norm(est.pose[:3] - sc.pose_true[i, :3])))

    sim.replay(f, sc, each_sample=each)
    t = np.array([x[0] for x in trace])
    status = np.array([x[1] for x in trace])
    sig = np.array([x[2] for x in trace])
    err = np.array([x[3] for x in trace])
    latency = 0.02
    out = (t > a_s + 0.1 + 0.01) & (t < b_s + latency)
    assert set(status[out]) == {"coasting"}
    assert set(status[(t > 1.0) & (t < a_s)]) == {"ok"}
    settled = sig[(t > 1.0) & (t < a_s)].min()
    assert np.all(np.diff(sig[out]) >= 0) and sig[out][-1] > 2 * sig[out][0] > 5 * settled  # grows, more with motion
    assert np.all(err[out] < 3 * sig[out]) and err[out].max() < 1e-3  # coasting on the encoders, honestly
    after = t > b_s + latency + 0.3
    assert set(status[after]) == {"ok"}
    assert err[after].max() < 0.3e-3 and np.sqrt((err[after] ** 2).mean()) < 0.12e-3


def test_status_unhealthy_on_long_outage_or_large_covariance_and_back():
    sc = realistic(10)
    t_cap = (sc.capture_ns - sc.enc_ns[0]) * 1e-9
    sc = sc.drop((t_cap >= 1.2) & (t_cap < 3.0))
    cfg = EstimatorConfig(coast_after_s=0.1, unhealthy_after_s=1.0)
    f = PoseFilter(GEOM, cfg)
    trace = []
    sim.replay(f, sc, each_sample=lambda i, now: trace.append(((now - sc.enc_ns[0]) * 1e-9, f.estimate(now))))
    t = np.array([x[0] for x in trace])
    st = [x[1].status for x in trace]
    assert st[np.searchsorted(t, 1.8)] == "coasting"
    e = trace[np.searchsorted(t, 2.5)][1]
    assert e.status == "unhealthy" and "no mocap frame fused for" in e.reason
    assert st[np.searchsorted(t, 3.5)] == "ok"
    # A covariance bound below what one jog's travel adds: unhealthy while coasting through a jog.
    f2 = PoseFilter(GEOM, dataclasses.replace(cfg, unhealthy_after_s=10.0, max_position_sigma_m=0.25e-3))
    reasons = []
    sim.replay(f2, sc, each_sample=lambda i, now: reasons.append(f2.estimate(now).reason))
    assert any("position sigma" in r for r in reasons)


def test_unhealthy_before_first_frame_and_when_encoders_stop():
    f = PoseFilter(GEOM)
    assert f.estimate(0).status == "unhealthy" and f.to_message(0, 0) is None
    q = kinematics.inverse(np.array(CENTRE_POSE), GEOM)
    t0 = 10**18
    f.on_drive_state(q, t0)
    e = f.estimate(t0)
    assert e.status == "unhealthy" and e.reason == "no mocap frame fused yet"
    assert np.allclose(e.pose, CENTRE_POSE, atol=1e-9)
    m = kinematics.markers(np.array(CENTRE_POSE), GEOM)
    f.on_drive_state(q, t0 + 10**7)
    assert f.on_markers(m, (True, True, True), t0).fused  # captured with the first encoder state: fine
    assert f.estimate(t0 + 2 * 10**7).status == "ok"
    e = f.estimate(t0 + 10**9)  # 1 s without any encoder state
    assert e.status == "unhealthy" and "encoder state" in e.reason
    assert f.status == "unhealthy" and f.status_reason == e.reason


# ---------------------------------------------------------------- bad input
def test_bad_input_is_refused_counted_and_never_raises():
    f = PoseFilter(GEOM)
    q = kinematics.inverse(np.array(CENTRE_POSE), GEOM)
    m = kinematics.markers(np.array(CENTRE_POSE), GEOM)
    t0 = 10**18
    ok3 = (True, True, True)
    r = f.on_markers(m, ok3, t0)
    assert not r.fused and "no drive state" in r.reason
    assert not f.on_drive_state(np.r_[q[:5], np.nan], t0)
    assert "q_m[5] = nan" in f.last_refusal
    assert not f.on_drive_state(q[:4], t0) and "6 numbers" in f.last_refusal
    assert f.on_drive_state(q, t0)
    assert not f.on_drive_state(q, t0)  # same stamp again
    assert f.on_drive_state(q, t0 + 10**7)
    bad = m.copy()
    bad[1, 2] = np.inf
    r = f.on_markers(bad, ok3, t0 + 5 * 10**6)
    assert not r.fused and "marker 2 coordinate 2 = inf" in r.reason
    r = f.on_markers(bad, (True, False, True), t0 + 5 * 10**6)  # the bad marker is flagged invalid: fine
    assert r.fused and r.used == (True, False, True)
    assert "out of order" in f.on_markers(m, ok3, t0 + 4 * 10**6).reason
    assert "no valid marker" in f.on_markers(m, (False,) * 3, t0 + 6 * 10**6).reason
    assert "older than the oldest" in f.on_markers(m, ok3, t0 - 10**6).reason
    assert "after the newest" in f.on_markers(m, ok3, t0 + 10**9).reason
    assert "3x3" in f.on_markers(m[:2], ok3, t0 + 7 * 10**6).reason
    assert "valid must have 3" in f.on_markers(m, (True, True), t0 + 7 * 10**6).reason
    refusals = dict(f.counters.refusals)
    assert refusals["no encoder state"] == 1 and refusals["non-finite drive state"] == 1
    assert refusals["non-finite marker"] == 1 and refusals["out of order"] == 1
    assert refusals["capture time outside encoder history"] == 2 and refusals["bad frame"] == 2
    assert f.counters.frames_fused == 1


def test_kinematics_failure_is_a_refusal():
    f = PoseFilter(GEOM, EstimatorConfig(slide_margin_m=1.0))  # by default 0.5 m out is refused as out of travel
    q = kinematics.inverse(np.array(CENTRE_POSE), GEOM)
    t0 = 10**18
    f.on_drive_state(q, t0)
    f.on_drive_state(q + 0.5, t0 + 10**7)  # slides 0.5 m out: far outside the workspace
    r = f.on_markers(kinematics.markers(np.array(CENTRE_POSE), GEOM), (True,) * 3, t0 + 9 * 10**6)
    assert not r.fused and "forward kinematics" in r.reason
    e = f.estimate(t0 + 10**7)
    assert e.status == "unhealthy" and "forward kinematics failed" in e.reason


# ---------------------------------------------------------------- messages, config, parts
def test_message_round_trip_and_feed():
    f = PoseFilter(GEOM)
    p = np.array(CENTRE_POSE) + (1e-3, -2e-3, 3e-3, 0, 0, 0)
    q = kinematics.inverse(np.array(CENTRE_POSE), GEOM)
    t0 = 10**18
    cab = dict(qdot_m_s=(0.0,) * 6, cia402_state=("operation enabled",) * 6, fault_codes=(0,) * 6, enabled=True)
    for k in range(30):
        assert f.feed(DriveState(seq=k, stamp_ns=t0 + k * 10**7, q_m=tuple(q), **cab))
    for k in range(1, 25):
        m = kinematics.markers(p, GEOM)
        frame = MarkerFrame(seq=k, stamp_ns=t0 + k * 10**7 + 3, frame_number=k,
                            markers_base_m=tuple(map(tuple, m.tolist())), valid=(True, True, True))
        assert f.feed(frame).fused
    msg = f.to_message(7, t0 + 29 * 10**7)
    back = decode(encode(msg), PoseEstimate)
    assert back == msg and msg.status == "ok" and msg.reason == "" and msg.nis_dof == 9
    assert msg.frames_fused == 24 and msg.source_stamp_ns == t0 + 24 * 10**7 + 3
    assert np.allclose(msg.pose, p, atol=2e-5)  # noiseless markers, 24 frames
    cov = np.array(msg.cov_pose).reshape(6, 6)
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    pose, cov2, status = f.estimate(t0 + 29 * 10**7)  # the tuple form the controller uses
    assert status == "ok" and np.allclose(cov2, cov)
    with pytest.raises(TypeError):
        f.feed("not a message")


def test_config_checked_on_load():
    cfg = EstimatorConfig.from_mapping({"marker_sigma_m": 0.5e-3, "gate_probability": 0.99})
    assert cfg.marker_sigma_m == 0.5e-3 and cfg.coast_after_s == EstimatorConfig().coast_after_s
    with pytest.raises(ConfigError, match=r"estimator\.marker_sigma_m = -1 must be > 0"):
        EstimatorConfig.from_mapping({"marker_sigma_m": -1})
    with pytest.raises(ConfigError, match=r"estimator\.gate_probability = 1\.5"):
        EstimatorConfig.from_mapping({"gate_probability": 1.5})
    with pytest.raises(ConfigError, match="unknown key estimator.marker_sigma"):
        EstimatorConfig.from_mapping({"marker_sigma": 1e-3})
    with pytest.raises(ConfigError, match="unhealthy_after_s"):
        EstimatorConfig.from_mapping({"coast_after_s": 5.0})


def test_process_noise_adds_along_the_path():
    noise = ProcessNoise.from_config(EstimatorConfig())
    q1 = process_noise(0.5, 1e-3, noise)
    q2 = process_noise(0.25, 0.4e-3, noise) + process_noise(0.25, 0.6e-3, noise)
    assert q1.shape == (42, 42) and np.allclose(q1, q2) and np.allclose(q1, np.diag(np.diag(q1)))
    assert np.all(np.diag(q1) > 0)
    assert np.all(process_noise(-1.0, -1.0, noise) == 0)


def test_transition_moves_delta_by_gain_times_translation():
    """x(t2) = F(df) x(t1): delta += G df, G unchanged; two steps compose to one over the sum."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=42)
    df1, df2 = rng.normal(size=6) * 1e-3, rng.normal(size=6) * 1e-3
    y = transition(df1) @ x
    G = x[6:].reshape(6, 6)
    assert np.allclose(y[:6], x[:6] + G @ df1) and np.all(y[6:] == x[6:])
    assert np.allclose(transition(df2) @ transition(df1), transition(df1 + df2))
    assert np.allclose(pose_map(df1) @ x, y[:6])


def test_encoder_history_interpolates_extrapolates_and_wraps():
    h = EncoderHistory(capacity=8, max_extrapolation_ns=5_000_000)
    with pytest.raises(HistoryError, match="no encoder state"):
        h.at(0)
    for k in range(20):  # wraps around the 8 slots twice
        h.append(np.full(6, 1e-3 * k), 10**9 + k * 10**6)
    assert len(h) == 8 and h.oldest_stamp_ns == 10**9 + 12 * 10**6
    q, path = h.at(10**9 + 15 * 10**6 + 250_000)
    assert np.allclose(q, 15.25e-3) and math.isclose(path, 15.25e-3 * math.sqrt(6))
    q, _ = h.at(10**9 + 19 * 10**6 + 2_000_000)  # 2 ms past the newest: along the last segment
    assert np.allclose(q, 21e-3)
    assert np.allclose(h.at(10**9 + 12 * 10**6)[0], 12e-3)
    with pytest.raises(HistoryError, match="older than the oldest"):
        h.at(10**9 + 11 * 10**6)
    with pytest.raises(HistoryError, match="after the newest"):
        h.at(10**9 + 19 * 10**6 + 6_000_000)


def test_encoder_history_interpolates_stored_model_poses_and_their_rate():
    h = EncoderHistory(capacity=8, max_extrapolation_ns=5_000_000)
    rate = np.array([0.01, -0.02, 0.03, 1e-3, -2e-3, 3e-3])  # per second
    for k in range(12):
        h.append(np.full(6, 1e-3 * k), 10**9 + k * 10**7)
        if k != 5:
            h.set_newest_pose(np.array(CENTRE_POSE) + rate * 0.01 * k)
    t = 10**9 + 8 * 10**7 + 2_500_000          # a quarter into the segment 8 -> 9
    q, path, pose, v = h.at(t, with_pose=True)
    assert np.allclose(q, 8.25e-3) and np.allclose(pose, np.array(CENTRE_POSE) + rate * 0.0825)
    assert np.allclose(v, rate)
    _, _, pose, v = h.at(10**9 + 11 * 10**7, with_pose=True)   # at the newest sample
    assert np.allclose(pose, np.array(CENTRE_POSE) + rate * 0.11) and np.allclose(v, rate)
    _, _, pose, v = h.at(10**9 + 11 * 10**7 + 3_000_000, with_pose=True)   # past it: along the last segment
    assert np.allclose(pose, np.array(CENTRE_POSE) + rate * 0.113)
    # a sample without a pose (its forward kinematics failed): no interpolation across it
    assert h.at(10**9 + 5 * 10**7 + 10**6, with_pose=True)[2:] == (None, None)
    assert h.at(10**9 + 4 * 10**7 + 10**6, with_pose=True)[2:] == (None, None)
    assert h.at(10**9 + 6 * 10**7 + 10**6, with_pose=True)[2] is not None


def test_encoder_history_extrapolates_toward_the_latched_demand():
    """Past the newest state, the slides move to the demand latched with it over one period (CSP),
    whatever the last segment did: here they stood still and now start to move."""
    h = EncoderHistory(capacity=8, max_extrapolation_ns=50_000_000)
    q0, d = np.zeros(6), np.full(6, 1e-4)
    h.append(q0, 10**9)
    h.append(q0, 10**9 + 10**7, d)
    h.set_newest_pose(np.zeros(6), np.ones(6))
    q, path, pose, v = h.at(10**9 + 10**7 + 4 * 10**6, with_pose=True)   # 0.4 of the period on
    assert np.allclose(q, 0.4 * d) and math.isclose(path, 0.4 * 1e-4 * math.sqrt(6))
    assert np.allclose(pose, 0.4) and np.allclose(v, 100.0)
    assert h.demand_reached(10**9 + 10**7 + 9 * 10**6) is None            # the next SYNC has not come
    pose, path, stamp = h.demand_reached(10**9 + 2 * 10**7 + 3 * 10**5)
    assert np.allclose(pose, 1.0) and stamp == 10**9 + 2 * 10**7 and math.isclose(path, 1e-4 * math.sqrt(6))
    h.append(d, 10**9 + 2 * 10**7)                                       # no demand given: last segment
    assert np.allclose(h.at(10**9 + 2 * 10**7 + 5 * 10**6)[0], 1.5 * d)
    assert h.demand_reached(10**9 + 4 * 10**7) is None


def test_estimate_is_of_the_sync_that_passed_before_its_state_arrived():
    q0 = kinematics.inverse(np.array(CENTRE_POSE), GEOM)
    p1 = np.array(CENTRE_POSE) + (2e-4, -1e-4, 3e-4, 0, 0, 0)
    q1 = kinematics.inverse(p1, GEOM)
    f = PoseFilter(GEOM)
    t0 = 10**18
    f.on_drive_state(q0, t0, q0)
    f.on_drive_state(q0, t0 + 10**7, q1)      # latched: the slides reach q1 at t0 + 20 ms
    before = f.estimate(t0 + 10**7 + 9 * 10**6)
    after = f.estimate(t0 + 2 * 10**7 + 2 * 10**5)
    assert before.stamp_ns == t0 + 10**7 and np.allclose(before.pose - f.delta, CENTRE_POSE, atol=1e-12)
    assert after.stamp_ns == t0 + 2 * 10**7
    assert np.allclose(after.pose - before.pose, p1 - np.array(CENTRE_POSE), atol=1e-9)
    assert not f.on_drive_state(q0, t0 + 3 * 10**7, np.r_[q1[:5], np.nan])
    assert "q_demand_m[5]" in f.last_refusal


def test_fused_frame_uses_the_stored_model_pose_as_forward_would():
    """The model pose read from the history at the capture time equals forward(q) there to the
    interpolation's second-order error (q is not linear in the pose), far below the marker noise."""
    q0 = kinematics.inverse(np.array(CENTRE_POSE), GEOM)
    p1 = np.array(CENTRE_POSE) + (2e-4, -1e-4, 3e-4, 0, 0, 0)   # 10 ms at ~40 mm/s, a jog's speed
    q1 = kinematics.inverse(p1, GEOM)
    f = PoseFilter(GEOM)
    t0 = 10**18
    f.on_drive_state(q0, t0)
    f.on_drive_state(q1, t0 + 10**7)
    _, _, pose, v = f._history.at(t0 + 4 * 10**6, with_pose=True)
    exact = kinematics.forward(q0 + 0.4 * (q1 - q0), GEOM)
    assert np.abs(pose - exact)[:3].max() < 2e-7 and np.abs(pose - exact)[3:].max() < 1e-6   # seen 7e-8 m, 4e-7 rad
    assert np.allclose(v[:3], (p1[:3] - np.array(CENTRE_POSE)[:3]) / 0.01, rtol=1e-6)


def test_encoder_history_keeps_the_load_side_of_the_backlash():
    """Play operator: after a reversal the encoder crosses the dead band before the slide follows."""
    h = EncoderHistory(capacity=16, max_extrapolation_ns=0, backlash_m=[4e-6] * 6)
    qs = [0.0, 10e-6, 8e-6, 5e-6, 2e-6, 6e-6]  # out 10 um, back 8 um, out again
    for k, x in enumerate(qs):
        h.append(np.full(6, x), 10**9 + k * 10**6)
    load = [h.at(10**9 + k * 10**6)[0][0] for k in range(len(qs))]
    assert np.allclose(load, [0.0, 8e-6, 8e-6, 7e-6, 4e-6, 4e-6])  # starts mid-band; lags 2 um each way
    assert math.isclose(h.newest()[2], (8e-6 + 4e-6) * math.sqrt(6))  # the path is the slides' own


@pytest.mark.parametrize("name", ["sim.toml", "lab.toml"])
def test_system_configs_carry_the_estimator_table(name):
    from pathlib import Path

    from tse_fb.config import read_toml

    table = read_toml(Path(__file__).resolve().parents[1] / "configs" / name)["control"]["estimator"]
    expected = EstimatorConfig()
    if name == "sim.toml":  # the simulation knows its robot's nut dead band, as a lab would after a reversal test
        from bridges.plant import DEFAULT_PLANT_FILE, PlantConfig
        expected = dataclasses.replace(expected, backlash_m=PlantConfig.from_toml(DEFAULT_PLANT_FILE).backlash_m)
        assert any(expected.backlash_m)
    assert EstimatorConfig.from_mapping(table, "control.estimator") == expected
