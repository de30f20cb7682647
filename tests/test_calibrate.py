"""Calibration (tse_fb.calibration, tse_fb.calibrate, tse_fb.mocap_delay) on synthetic data of a known robot.

The truth: the reference robot with per-scissor errors (L, l0, slide intersections, slide yaw, apex
placement), marker offsets, lead and zero errors, seen by a Motive whose registration is off from the
configured one by degrees and millimetres. Samples are generated through the kinematics; logs are
written as the recorder writes them.
"""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tse_fb import calibration as cb
from tse_fb.calibration_log import CalibrationSamples
from tse_fb import kinematics
from tse_fb.cli import main as cli_main
from tse_fb.config import dumps_toml, read_toml
from tse_fb.frames import RigidTransform
from tse_fb.geometry import Geometry, ScissorErrors
from tse_fb.messages import DriveState, MarkerFrame, encode
from tse_fb.mocap_delay import estimate_delay
from tse_fb.mocap_error import MocapError
from tse_fb.sysconfig import SystemConfig

GEOM = Geometry.reference()
M2B = RigidTransform(((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0)), (-0.4, -0.25, 0.0))  # configs/sim.toml
NOISE_FRAME_M = 5e-5  # per coordinate and frame: OptiTrack Prime noise is 0.02-0.07 mm (issue 14)
FRAMES = 100


def _truth_x(seed=3):
    """A true parameter vector (deviations, SI) in the fit's parameter order."""
    rng = np.random.default_rng(seed)
    x = np.zeros(len(cb.parameters()))
    x[0:3] = np.radians([0.3, -0.2, 0.5])
    x[3:6] = [0.002, -0.001, 0.0015]
    sc = np.zeros((3, 9))
    sc[:, 0] = [-0.012, -0.016, -0.015]
    sc[:, 1] = [0.0005, 0.0007, 0.0006]
    sc[:, 2:5] = rng.normal(0, 0.002, (3, 3))
    sc[:, 5] = rng.normal(0, 0.003, 3)
    sc[:, 6:9] = rng.normal(0, 0.001, (3, 3))
    x[cb._SC] = sc.reshape(-1)
    x[cb._MK] = (np.asarray(GEOM.marker_offsets_plate) + rng.normal(0, 0.001, (3, 3))).reshape(-1)
    x[cb._LEAD] = [-0.03, -0.025, -0.035, -0.03, -0.02, -0.04]
    x[cb._ZERO] = rng.normal(0, 3e-5, 6)
    return x


def _poses(n, seed=1, z=(0.35, 1.6), tilt=0.12, xy=0.15):
    rng = np.random.default_rng(seed)
    g_true = cb.Model(GEOM, M2B, np.zeros(6)).geometry(_truth_x(), wide=False)
    out = []
    while len(out) < n:
        p = np.array([*rng.uniform(-xy, xy, 2), rng.uniform(*z) if np.ndim(z) else z, *rng.uniform(-tilt, tilt, 3)])
        if kinematics.reachable(p, GEOM) and kinematics.reachable(p, g_true):
            out.append(p)
    return np.array(out)


def _samples(P, x_true=None, noise=NOISE_FRAME_M, seed=2):
    """Samples of poses P on the true robot; returns (samples, x_true in the fitter's q_c)."""
    x_true = _truth_x() if x_true is None else x_true
    rng = np.random.default_rng(seed)
    model0 = cb.Model(GEOM, M2B, np.zeros(6))
    g_true = model0.geometry(x_true)
    q_true = kinematics.inverse(P, g_true)
    k, z = x_true[cb._LEAD], x_true[cb._ZERO]
    qc = q_true.mean(axis=0)
    q_enc = (q_true - z + k * qc) / (1 + k)  # q_true = q + k (q - qc) + z
    reg = model0.registration(x_true)
    motive = (kinematics.markers(P, g_true) - reg.t) @ reg.R
    motive = motive + rng.normal(0, noise / np.sqrt(FRAMES), motive.shape)
    n = len(P)
    S = CalibrationSamples(markers_motive_m=motive, markers_base_m=motive @ M2B.R.T + M2B.t,
                           marker_std_m=np.full((n, 3, 3), noise), frame_counts=np.full(n, FRAMES), q_m=q_enc,
                           q_std_m=np.zeros((n, 6)), truth_pose=P, truth_q_m=q_true, step_index=np.arange(n),
                           hold_start_ns=np.zeros(n, int), hold_end_ns=np.ones(n, int), mocap2base=M2B,
                           source="synthetic")
    qc_fit = q_enc.mean(axis=0)
    xt = x_true.copy()
    xt[cb._ZERO] = z + k * (qc_fit - qc)  # the same robot written with the fitter's reference slides
    return S, xt


def _rot_err_deg(R1, R2):
    return float(np.degrees(np.linalg.norm(cb._matrix_rotvec(R1 @ R2.T))))


# --- per-scissor kinematics -------------------------------------------------------------------------------

def _errored_geometry():
    return cb.Model(GEOM, M2B, np.zeros(6)).geometry(_truth_x())


def test_per_scissor_geometry_round_trips_and_jacobian():
    g = _errored_geometry()
    P = _poses(40, seed=5)
    q = kinematics.inverse(P, g)
    assert np.abs(kinematics.forward(q, g, guess=P) - P).max() < 1e-9
    # the analytic inverse Jacobian against central differences on the per-scissor geometry
    J = kinematics.inverse_jacobian(P[:5], g)
    h = 1e-7
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        fd = (kinematics.inverse(P[:5] + e, g) - kinematics.inverse(P[:5] - e, g)) / (2 * h)
        assert np.abs(fd - J[:, :, k]).max() < 1e-6
    # the deviations change the slides: the kernels do read them
    assert np.abs(kinematics.inverse(P, GEOM) - q).max() > 1e-3


def test_per_scissor_geometry_toml(tmp_path):
    g = _errored_geometry()
    g.to_toml(tmp_path / "robot.toml")
    assert Geometry.from_toml(tmp_path / "robot.toml") == g
    assert "scissors" not in GEOM.to_toml()  # the symmetric robot's file is as before
    assert Geometry.from_toml("configs/robot_reference.toml").scissors == ScissorErrors()
    with pytest.raises(Exception, match="slide_yaw_rad"):
        Geometry.from_mapping({**GEOM.to_mapping(), "scissors": {"slide_yaw_rad": [0.5, 0.0, 0.0]}})


# --- the fit ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def fitted():
    S, xt = _samples(_poses(150))
    t0 = time.perf_counter()
    cal = cb.fit(S, GEOM)
    return S, xt, cal, time.perf_counter() - t0


def test_fit_recovers_registration_and_geometry(fitted):
    S, xt, cal, seconds = fitted
    truth = cb._regauge(cal.model, xt)  # the true robot in the fit's conventional frames
    reg_true = cal.model.registration(truth)
    assert _rot_err_deg(cal.registration.R, reg_true.R) < 0.02
    assert np.linalg.norm(cal.registration.t - reg_true.t) < 1e-4
    free = cal.free & ~np.isnan(cal.sigma)
    z = np.abs(cal.x - truth)[free] / cal.sigma[free]
    assert z.max() < 4.0, [cb.parameters()[k].name for k in np.flatnonzero(free)[z >= 4]]
    assert np.mean(z < 2) > 0.85
    # the geometry moved from nominal to the truth: the nominal residual is mm, the fit's the noise
    per_marker = np.sqrt(3) * NOISE_FRAME_M / np.sqrt(FRAMES)
    assert cal.before_rms_m > 50 * per_marker
    assert cal.val_rms_m < 1.5 * per_marker and cal.fit_rms_m < 1.5 * per_marker
    assert len(cal.val_idx) == 30 and not cal.outliers
    assert set(cal.held) == set(cb.GAUGE_HELD)
    assert seconds < 30


def test_poses_at_one_height_hold_what_they_cannot_determine():
    S, _ = _samples(_poses(60, seed=7, z=1.0))
    cal = cb.fit(S, GEOM)
    named = {k: v for k, v in cal.held.items() if v != "gauge"}
    assert named and all("undetermined" in v for v in named.values())
    prm = [p.name for p in cb.parameters()]
    for name in named:  # held at nominal: nothing undetermined is written
        k = prm.index(name)
        assert not cal.free[k] and np.isnan(cal.sigma[k])
    assert np.isfinite(cal.condition) and cal.condition < 1 / cb.MIN_SINGULAR_RATIO


def test_outlier_poses_are_down_weighted_and_reported():
    S, xt = _samples(_poses(100, seed=9))
    bad = [3, 17, 41]
    S.markers_motive_m[bad, 1] += 0.002  # a stray reflection averaged into three poses
    cal = cb.fit(S, GEOM)
    assert set(bad) <= set(cal.outliers)
    reg_true = cal.model.registration(cb._regauge(cal.model, xt))
    assert _rot_err_deg(cal.registration.R, reg_true.R) < 0.02
    assert np.linalg.norm(cal.registration.t - reg_true.t) < 2e-4


def test_too_few_and_too_alike_poses_are_refused():
    S, _ = _samples(_poses(10))
    with pytest.raises(cb.CalibrationError, match="at least 12"):
        cb.fit(S, GEOM)
    P = np.repeat(_poses(1), 30, axis=0)
    S, _ = _samples(P)
    with pytest.raises(cb.CalibrationError, match="do not determine the registration"):
        cb.fit(S, GEOM)


# --- logs and the command ---------------------------------------------------------------------------------

PREFIX = "tse/tse1"


# --- the mocap's smooth error as the measurement model ---------------------------------------------------

def _biased(S, seed):
    """S with the simulated Motive's smooth bias field (bridges.motive_bias, its default bounds) on its markers."""
    from bridges.motive_bias import BiasConfig, MarkerBias
    m = S.markers_motive_m + MarkerBias(BiasConfig(enabled=True, seed=seed))(S.markers_motive_m)
    return dataclasses.replace(S, markers_motive_m=m, markers_base_m=m @ M2B.R.T + M2B.t)


@pytest.fixture(scope="module")
def wide_poses():
    return _samples(_poses(120, seed=21))


@pytest.mark.parametrize("seed", [2, 5])
def test_mocap_error_model_keeps_a_smooth_bias_out_of_the_registration(wide_poses, seed):
    S0, xt = wide_poses
    S = _biased(S0, seed)
    err = {}
    for name, me in (("plain", None), ("model", MocapError(enabled=True))):
        cal = cb.fit(S, GEOM, mocap_error=me)
        reg_true = cal.model.registration(cb._regauge(cal.model, xt))
        err[name] = cal.registration.t - reg_true.t
        sig = cal.sigma[3:6]
    # the plain fit carries the 0.3 mm bias into the registration amplified (the z translation trades off
    # against the scissor lengths); the model keeps it within the 0.1 mm, and its sigmas cover it
    assert np.linalg.norm(err["plain"]) > 3e-4
    assert np.linalg.norm(err["model"]) < 1e-4 and np.linalg.norm(err["model"]) < np.linalg.norm(err["plain"]) / 4
    assert np.all(np.abs(err["model"]) < 3 * sig), (err["model"], sig)
    assert cal.mocap_error == MocapError(enabled=True)
    assert cb.summary(cal)["measurement_model"]["along_m"] == 3e-4


def test_mocap_error_model_without_a_bias_still_recovers_the_registration(wide_poses):
    S, xt = wide_poses
    cal = cb.fit(S, GEOM, mocap_error=MocapError(enabled=True))
    reg_true = cal.model.registration(cb._regauge(cal.model, xt))
    assert np.linalg.norm(cal.registration.t - reg_true.t) < 1e-4
    assert _rot_err_deg(cal.registration.R, reg_true.R) < 0.02
    # off (the default) is the plain fit
    assert cb.fit(S, GEOM, mocap_error=MocapError()).mocap_error is None


def test_mocap_error_covariance_is_anisotropic_and_smooth():
    me = MocapError(enabled=True, line_of_sight=(0.0, -1.0, 0.0), across_m=1e-4, along_m=3e-4, wavelength_m=1.0)
    pts = np.array([[[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [2.0, 0.0, 0.0]]])
    C = me.covariance(pts, M2B.R)
    assert np.all(np.linalg.eigvalsh(C + 1e-14 * np.eye(9)) > -1e-15)
    # Motive's -Y is the base's -z (M2B): the variance along base z is the along one
    assert np.allclose(np.diag(C[:3, :3]), [1e-8, 1e-8, 9e-8])
    assert C[2, 5] > 0.99 * C[2, 2] and abs(C[2, 8]) < 0.2 * C[2, 2]   # 10 mm apart share it, 2 m apart not


def _write_run(run, P, latency_s=0.008, fixed_delay_s=0.003, prefix=PREFIX, occlude_pose=None, hold_s=1.0,
               move_s=0.5, rate_hz=100.0, seed=4, glitch_every=None):
    """A calibration run's log (static poses P joined by smooth moves) and its config.toml.

    ``occlude_pose``: a pose index (or "all") whose frames lack marker 2; ``glitch_every``: every so many-th
    frame has marker 1 5 mm off (a stray reflection for one frame)."""
    from tse_fb.recorder import McapLog
    rng = np.random.default_rng(seed)
    run.mkdir(parents=True, exist_ok=True)
    x_true = _truth_x()
    model0 = cb.Model(GEOM, M2B, np.zeros(6))
    g_true = model0.geometry(x_true, wide=True)  # the moves between poses may pass beyond the nominal travel
    reg = model0.registration(x_true)
    k, zoff = x_true[cb._LEAD], x_true[cb._ZERO]
    seg = hold_s + move_s
    T = seg * len(P)
    ts = 1.0 / rate_hz

    def pose(t):
        i = np.clip((t // seg).astype(int), 0, len(P) - 1)
        u = np.clip((t - i * seg - hold_s) / move_s, 0, 1)
        s = u * u * (3 - 2 * u)
        j = np.minimum(i + 1, len(P) - 1)
        return P[i] + s[:, None] * (P[j] - P[i]), i, u > 0

    t_q = np.arange(0, T, ts)
    p_q, _, _ = pose(t_q)
    q_true = kinematics.inverse(p_q, g_true)
    q_enc = q_true - zoff - k * q_true  # an encoder with lead and zero errors (first order is enough here)
    t_e = np.arange(0, T, ts) + 0.0037  # exposures, out of phase with the SYNC
    p_e, i_e, _ = pose(t_e)
    mk = kinematics.markers(p_e, g_true)
    motive = (mk - reg.t) @ reg.R + rng.normal(0, NOISE_FRAME_M, mk.shape)
    base_cfg = motive @ M2B.R.T + M2B.t  # the bridge registers with the configured transform
    t0 = 1_700_000_000_000_000_000
    log = McapLog(run / "log.mcap", prefix, {"source": "test_calibrate"})
    try:
        events = [(int(t0 + t * 1e9), "q", n) for n, t in enumerate(t_q)]
        events += [(int(t0 + (t + latency_s) * 1e9), "m", n) for n, t in enumerate(t_e)]
        for t_ns, kind, n in sorted(events):
            if kind == "q":
                log.write(f"{prefix}/drives/state", encode(DriveState(
                    seq=n, stamp_ns=t_ns, publish_ns=t_ns + 200_000, q_m=tuple(q_enc[n].tolist()), qdot_m_s=(0.0,) * 6,
                    cia402_state=("operation enabled",) * 6, fault_codes=(0,) * 6, enabled=True)), t_ns + 200_000)
            else:
                valid = (True, True, True)
                if occlude_pose is not None and (occlude_pose == "all" or i_e[n] == occlude_pose):
                    valid = (True, False, True)
                if glitch_every and n % glitch_every == 0:
                    base_cfg[n, 0] += 0.005
                log.write(f"{prefix}/mocap/markers", encode(MarkerFrame(
                    seq=n, stamp_ns=t_ns - int(fixed_delay_s * 1e9), publish_ns=t_ns + 100_000, frame_number=n,
                    markers_base_m=tuple(map(tuple, base_cfg[n].tolist())), valid=valid,
                    latency_s=fixed_delay_s, source="mocap", received_ns=t_ns)), t_ns + 100_000)
    finally:
        log.close()
    cfg = read_toml("configs/sim.toml")
    cfg["robot_file"] = str(Path("configs/robot_reference.toml").resolve())
    cfg["drives"]["plant_file"] = str(Path("configs/plant_default.toml").resolve())
    cfg["zenoh"]["prefix"] = PREFIX
    cfg["mocap"]["natnet"]["fixed_delay_s"] = fixed_delay_s
    (run / "config.toml").write_text(dumps_toml(cfg))
    return model0.registration(cb._regauge(model0, x_true))  # the true registration in the fit's frames


def _cli(*args, capsys=None):
    code = cli_main(["calibrate", *map(str, args)])
    out = capsys.readouterr() if capsys else None
    return code, out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("calrun")
    reg = _write_run(run, _poses(60, seed=11))
    return run, reg


def test_calibrate_command_writes_files_that_load_back(run_dir, capsys):
    run, reg_true = run_dir
    code, out = _cli(run, capsys=capsys)
    assert code == 0, out.err
    d = run / "calibration"
    cal = json.loads((d / "calibration.json").read_text())
    g = Geometry.from_toml(d / "robot.toml")
    sc = SystemConfig(d / "config.toml")
    assert sc.robot() == g and not g.scissors.zero
    assert sc.data["drives"] == {**read_toml(run / "config.toml")["drives"]}
    m2b = RigidTransform(**{k: tuple(map(tuple, v)) if k == "rotation" else tuple(v)
                            for k, v in read_toml(d / "mocap2base.toml")["mocap"]["mocap2base"].items()})
    assert sc.data["mocap"]["mocap2base"] == read_toml(d / "mocap2base.toml")["mocap"]["mocap2base"]
    assert _rot_err_deg(m2b.R, reg_true.R) < 0.02
    assert np.linalg.norm(m2b.t - reg_true.t) < 2e-4
    assert cal["residual_mm"]["validation_rms"] < 0.05 < cal["residual_mm"]["before_rms"]
    assert cal["poses"]["fit"] + cal["poses"]["validation"] == 60
    assert abs(cal["delay"]["config_value_s"] - 0.008) < 5e-4 and cal["delay"]["config_key"].endswith("fixed_delay_s")
    assert (d / "report.png").stat().st_size > 10_000
    assert "fixed_delay_s = 0.008" in out.out


def test_calibrate_takes_the_mocap_error_model_from_the_config(tmp_path, run_dir, capsys):
    run, reg_true = run_dir
    cfg = read_toml(run / "config.toml")
    cfg["mocap"]["error"] = {"enabled": True, "line_of_sight": [0.0, 0.0, 0.0]}
    (tmp_path / "bad.toml").write_text(dumps_toml(cfg))
    code, out = _cli(run, "--config", tmp_path / "bad.toml", "--out", tmp_path / "bad", capsys=capsys)
    assert code == 2 and "mocap.error.line_of_sight" in out.err and "Traceback" not in out.err
    assert not (tmp_path / "bad").exists()
    cfg["mocap"]["error"]["line_of_sight"] = [0.0, -1.0, 0.0]
    (tmp_path / "good.toml").write_text(dumps_toml(cfg))
    code, out = _cli(run, "--config", tmp_path / "good.toml", "--out", tmp_path / "good", capsys=capsys)
    assert code == 0, out.err
    cal = json.loads((tmp_path / "good" / "calibration.json").read_text())
    assert cal["measurement_model"]["enabled"] is True and cal["measurement_model"]["along_m"] == 3e-4
    m2b = read_toml(tmp_path / "good" / "mocap2base.toml")["mocap"]["mocap2base"]
    assert _rot_err_deg(np.asarray(m2b["rotation"]), reg_true.R) < 0.02
    # this log has no bias: the model costs precision (60 poses), which its sigmas state
    sig = {p["name"]: p["sigma"] for p in cal["parameters"]}
    dt = (np.asarray(m2b["translation_m"]) - reg_true.t) * 1e3
    assert all(abs(dt[i]) < 3 * sig[f"registration.t{a}"] for i, a in enumerate("xyz")), (dt, sig)


def test_delay_only(run_dir, capsys):
    run, _ = run_dir
    code, out = _cli(run / "log.mcap", "--config", run / "config.toml", "--delay-only", capsys=capsys)
    assert code == 0
    assert "+5.0" in out.out and "mocap.natnet.fixed_delay_s = 0.00" in out.out


def test_delay_estimate_is_sub_sample():
    rng = np.random.default_rng(0)
    t = np.arange(0, 20, 0.01)
    P = np.zeros((len(t), 6))
    P[:, 2] = 1.17316
    P[:, 0] = 0.02 * np.sin(2 * np.pi * 0.3 * t)
    P[:, 1] = 0.015 * np.sin(2 * np.pi * 0.17 * t + 1)
    q = kinematics.inverse(P, GEOM)
    for tau in (0.0, 0.0063, -0.0124):
        tm = t[50:-50] + 0.0041
        Pm = P[50:-50].copy()
        Pm[:, 0] = 0.02 * np.sin(2 * np.pi * 0.3 * (tm - tau))
        Pm[:, 1] = 0.015 * np.sin(2 * np.pi * 0.17 * (tm - tau) + 1)
        mk = kinematics.markers(Pm, GEOM) + rng.normal(0, 3e-4, (len(tm), 3, 3))
        est = estimate_delay((tm * 1e9).astype(np.int64), mk, (t * 1e9).astype(np.int64), q, GEOM)
        assert abs(est.tau_s - tau) < 5e-4


def test_occluded_pose_is_dropped_and_counted(tmp_path, capsys):
    run = tmp_path / "occ"
    _write_run(run, _poses(25, seed=13), occlude_pose=4)
    code, out = _cli(run, capsys=capsys)
    assert code == 0, out.err
    cal = json.loads((run / "calibration" / "calibration.json").read_text())
    assert cal["left_out"]["poses with too few valid frames (occluded markers)"] == 1
    assert cal["poses"]["fit"] + cal["poses"]["validation"] == 24
    assert "occluded" in out.out


def test_bad_inputs_exit_2_with_a_message(tmp_path, run_dir, capsys):
    run, _ = run_dir
    cfg = run / "config.toml"
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    code, out = _cli(empty, "--config", cfg, capsys=capsys)
    assert code == 2 and "empty (0 bytes)" in out.err
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((run / "log.mcap").read_bytes()[:5000])
    code, out = _cli(cut, "--config", cfg, capsys=capsys)
    assert code == 2 and "cut.mcap" in out.err and "Traceback" not in out.err
    other = tmp_path / "other"
    _write_run(other, _poses(14, seed=3), prefix="tse/other")
    code, out = _cli(other, capsys=capsys)
    assert code == 2 and "'tse/other'" in out.err and "'tse/tse1'" in out.err
    few = tmp_path / "few"
    _write_run(few, _poses(8, seed=3))
    code, out = _cli(few, capsys=capsys)
    assert code == 2 and "at least 12" in out.err and not (few / "calibration").exists()
    code, out = _cli(tmp_path / "nothing", capsys=capsys)
    assert code == 2 and "config" in out.err


def test_too_little_excitation_exits_2_naming_the_registration_and_writes_nothing(tmp_path, capsys):
    run = tmp_path / "alike"
    P = np.repeat(_poses(1, seed=3), 16, axis=0)
    P[:, 0] += np.arange(16) * 5e-4  # one height, one orientation: only half-millimetre steps in x
    _write_run(run, P)
    code, out = _cli(run, capsys=capsys)
    assert code == 2 and "do not determine the registration" in out.err and "registration." in out.err
    assert "Traceback" not in out.err and not (run / "calibration").exists()


def test_every_pose_occluded_exits_2_saying_so(tmp_path, capsys):
    run = tmp_path / "occ_all"
    _write_run(run, _poses(14, seed=3), occlude_pose="all")
    code, out = _cli(run, capsys=capsys)
    assert code == 2 and "all three markers valid" in out.err and "Traceback" not in out.err
    assert not (run / "calibration").exists()


def test_outlier_frames_are_left_out_and_reported(tmp_path, capsys):
    run = tmp_path / "glitch"
    reg_true = _write_run(run, _poses(25, seed=13), glitch_every=17)
    code, out = _cli(run, capsys=capsys)
    assert code == 0, out.err
    cal = json.loads((run / "calibration" / "calibration.json").read_text())
    n_glitch = cal["left_out"]["outlier frames"]
    assert n_glitch >= 50, cal["left_out"]   # every 17th of the ~65 averaged frames per pose
    assert "outlier frames" in out.out
    m2b = read_toml(run / "calibration" / "mocap2base.toml")["mocap"]["mocap2base"]
    assert np.linalg.norm(np.asarray(m2b["translation_m"]) - reg_true.t) < 2e-4  # the 5 mm glitches did not pull


def test_command_runs_as_a_program(run_dir):
    run, _ = run_dir
    r = subprocess.run([sys.executable, "-m", "tse_fb", "calibrate", str(run), "--delay-only"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "fixed_delay_s" in r.stdout
