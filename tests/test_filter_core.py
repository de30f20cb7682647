"""The filter cores (estimators.core, ekf, ukf): the Kalman answer, the gate's dry run, snapshot, the registry,
and the pose filter on the UKF core against the EKF one."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from estimators import core, sim
from estimators.ekf import EkfCore
from estimators.pose_filter import EstimatorConfig, PoseFilter
from estimators.ukf import UkfCore
from tse_fb.config import ConfigError
from tse_fb.geometry import Geometry

KINDS = ("ekf", "ukf")


def toy(seed=0, n=4, m=3):
    """A random linear Gaussian problem: prior, F, Q, H, R, z (seeded)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    P0 = A @ A.T + n * np.eye(n)
    x0 = rng.normal(size=n)
    F = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, n))
    Q = 0.1 * (B @ B.T)
    H = rng.normal(size=(m, n))
    C = rng.normal(size=(m, m))
    R = C @ C.T + np.eye(m)
    z = rng.normal(size=m)
    return x0, P0, F, Q, H, R, z


def linear(H, R, z, x):
    return core.Measurement(z, R, lambda s: s @ H.T, H @ x, H)


def kalman(x0, P0, F, Q, H, R, z):
    """The textbook Kalman predict and update, written out."""
    x = F @ x0
    P = F @ P0 @ F.T + Q
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    y = z - H @ x
    return x + K @ y, (np.eye(x.size) - K @ H) @ P, y, S


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_linear_problem_gives_the_kalman_answer(kind, seed):
    x0, P0, F, Q, H, R, z = toy(seed)
    kf = core.make(kind, P0, x0)
    assert kf.kind == kind
    kf.predict(F, Q)
    inn = kf.update(linear(H, R, z, kf.x))
    x, P, y, S = kalman(x0, P0, F, Q, H, R, z)
    # The UKF's unscented transform of a linear function is exact: the same answer up to rounding.
    assert np.allclose(inn.y, y, rtol=1e-10, atol=1e-12) and np.allclose(inn.S, S, rtol=1e-10, atol=1e-12)
    assert np.allclose(kf.x, x, rtol=1e-10, atol=1e-12) and np.allclose(kf.P, P, rtol=1e-10, atol=1e-12)
    assert np.array_equal(kf.P, kf.P.T)
    assert np.isclose(inn.nis, y @ np.linalg.solve(S, y))


@pytest.mark.parametrize("kind", KINDS)
def test_innovation_leaves_the_state_alone_and_update_reuses_it(kind):
    x0, P0, F, Q, H, R, z = toy(3)
    kf = core.make(kind, P0, x0)
    kf.predict(F, Q)
    x_pred, P_pred = kf.x.copy(), kf.P.copy()
    meas = linear(H, R, z, kf.x)
    inn = kf.innovation(meas)
    assert np.array_equal(kf.x, x_pred) and np.array_equal(kf.P, P_pred)  # the gate can still refuse
    _, _, y, S = kalman(x0, P0, F, Q, H, R, z)
    assert np.allclose(inn.y, y, rtol=1e-10) and np.allclose(inn.S, S, rtol=1e-10)
    assert np.allclose(inn.SI, np.linalg.inv(S), rtol=1e-9)
    # Fusing the computed innovation gives what fusing from scratch gives (exactly: the same arithmetic).
    other = core.make(kind, P_pred, x_pred)
    kf.update(meas, inn)
    other.update(linear(H, R, z, other.x))
    assert np.array_equal(kf.x, other.x) and np.array_equal(kf.P, other.P)


@pytest.mark.parametrize("kind", KINDS)
def test_a_stale_innovation_is_not_reused(kind):
    """An innovation computed before a predict is of another state: update recomputes it."""
    x0, P0, F, Q, H, R, z = toy(4)
    kf = core.make(kind, P0, x0)
    stale = kf.innovation(linear(H, R, z, kf.x))
    kf.predict(F, Q)
    kf.update(linear(H, R, z, kf.x), stale)
    x, P, _, _ = kalman(x0, P0, F, Q, H, R, z)
    assert np.allclose(kf.x, x, rtol=1e-10) and np.allclose(kf.P, P, rtol=1e-10)


@pytest.mark.parametrize("kind", KINDS)
def test_subset_update_is_the_kalman_answer_of_those_rows(kind):
    x0, P0, F, Q, H, R, z = toy(5, m=6)
    rows = np.array([0, 1, 2, 4])
    kf = core.make(kind, P0, x0)
    kf.predict(F, Q)
    kf.update(linear(H, R, z, kf.x).subset(rows))
    x, P, _, _ = kalman(x0, P0, F, Q, H[rows], R[np.ix_(rows, rows)], z[rows])
    assert np.allclose(kf.x, x, rtol=1e-10) and np.allclose(kf.P, P, rtol=1e-10)


@pytest.mark.parametrize("kind", KINDS)
def test_snapshot_restore_round_trip(kind):
    x0, P0, F, Q, H, R, z = toy(6)
    kf = core.make(kind, P0, x0)
    kf.predict(F, Q)
    x1, P1 = kf.x.copy(), kf.P.copy()
    snap = kf.snapshot()
    kf.update(linear(H, R, z, kf.x))
    assert not np.allclose(kf.x, x1)
    kf.restore(snap)
    assert np.array_equal(kf.x, x1) and np.array_equal(kf.P, P1)
    kf.predict(F, Q)  # the snapshot is a copy: later steps do not change it
    kf.restore(snap)
    assert np.array_equal(kf.x, x1) and np.array_equal(kf.P, P1)
    kf.reset(x0, P0)
    assert np.array_equal(kf.x, x0) and np.array_equal(kf.P, P0) and kf.x is not x0


def test_ekf_core_is_filterpys_update_bit_for_bit():
    x0, P0, F, Q, H, R, z = toy(7)
    ref = ExtendedKalmanFilter(dim_x=4, dim_z=3)
    ref.x, ref.P, ref.F, ref.Q = x0.copy(), P0.copy(), F, Q
    ref.predict()
    ref.update(z, HJacobian=lambda _x: H, Hx=lambda x: H @ x, R=R)
    kf = core.make("ekf", P0, x0)
    kf.predict(F, Q)
    inn = kf.update(linear(H, R, z, kf.x))
    assert np.array_equal(kf.x, ref.x) and np.array_equal(kf.P, 0.5 * (ref.P + ref.P.T))
    assert np.array_equal(inn.y, ref.y) and np.array_equal(inn.S, ref.S)


def test_ukf_core_is_filterpys_ukf_on_a_nonlinear_measurement():
    """Range and bearing of a 2-D point (nonlinear): the batched sigma-point transforms are filterpy's loops."""
    x0 = np.array([2.0, 1.0, 0.1, -0.2])
    P0 = np.diag([0.3, 0.2, 0.05, 0.05])
    F = np.eye(4)
    F[0, 2] = F[1, 3] = 0.5
    Q = np.diag([1e-3, 1e-3, 1e-2, 1e-2])
    R = np.diag([0.01, 0.001])

    def hx(s):
        s = np.asarray(s)
        return np.stack([np.hypot(s[..., 0], s[..., 1]), np.arctan2(s[..., 1], s[..., 0])], axis=-1)

    z = np.array([2.5, 0.45])
    ref = UnscentedKalmanFilter(4, 2, 1.0, hx=hx, fx=lambda s, dt: F @ s,
                                points=MerweScaledSigmaPoints(4, 1.0, 2.0, 0.0))
    ref.x, ref.P, ref.Q = x0.copy(), P0.copy(), Q
    ref.predict()
    ref.update(z, R=R)
    kf = UkfCore(4)
    kf.reset(x0, P0)
    kf.predict(F, Q)
    inn = kf.update(core.Measurement(z, R, hx))
    assert np.allclose(inn.y, ref.y, rtol=1e-12, atol=1e-14) and np.allclose(inn.S, ref.S, rtol=1e-12)
    assert np.allclose(kf.x, ref.x, rtol=1e-12) and np.allclose(kf.P, ref.P, rtol=1e-10, atol=1e-14)
    # ... and not the EKF's answer: the bearing's curvature over P0 is visible.
    ekf = core.make("ekf", P0, x0)
    ekf.predict(F, Q)
    xp = ekf.x
    r2 = xp[0] ** 2 + xp[1] ** 2
    H = np.array([[xp[0] / np.sqrt(r2), xp[1] / np.sqrt(r2), 0, 0], [-xp[1] / r2, xp[0] / r2, 0, 0]])
    ekf.update(core.Measurement(z, R, hx, hx(xp), H))
    assert np.abs(ekf.x - kf.x).max() > 1e-3


def test_ukf_core_takes_a_semi_definite_covariance():
    """States with zero variance (a pure random walk without gain states) stay put; Cholesky alone would fail."""
    x0, P0, F, Q, H, R, z = toy(8)
    P0[2, :] = P0[:, 2] = 0.0
    F, Q = np.eye(4), np.diag([1e-2, 1e-2, 0.0, 1e-2])
    kf = core.make("ukf", P0, x0)
    kf.predict(F, Q)
    kf.update(linear(H, R, z, kf.x))
    x, P, _, _ = kalman(x0, P0, F, Q, H, R, z)
    assert kf.x[2] == pytest.approx(x0[2], abs=1e-12) and np.allclose(kf.x, x, rtol=1e-9, atol=1e-12)
    assert np.allclose(kf.P, P, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------- registry and config
def test_registry_knows_both_kinds_and_refuses_others_by_name():
    assert set(core.kinds()) >= {"ekf", "ukf"}
    assert isinstance(core.make("ekf", np.eye(2)), EkfCore) and isinstance(core.make("ukf", np.eye(2)), UkfCore)
    with pytest.raises(ValueError, match="'kf'.*known: ekf, ukf"):
        core.make("kf", np.eye(2))
    with pytest.raises(ValueError, match="kind = 'UKF'"):
        EstimatorConfig(kind="UKF")
    with pytest.raises(ConfigError, match=r"control\.estimator\.kind = 'particle'.*known: ekf, ukf"):
        EstimatorConfig.from_mapping({"kind": "particle"}, "control.estimator")
    assert EstimatorConfig.from_mapping({"kind": "ukf"}).kind == "ukf" and EstimatorConfig().kind == "ekf"


def test_a_new_core_is_one_registered_class():
    """A core registered from this file (no edit elsewhere) is chosen by its kind and drives the pose filter."""

    @core.register("test-ekf")
    class CountingEkf(EkfCore):
        updates = 0

        def update(self, meas, innovation=None):
            CountingEkf.updates += 1
            return super().update(meas, innovation)

    try:
        geom = Geometry.reference()
        sc = sim.geometry_error_scenario(geom, dataclasses.replace(geom, L=geom.L * 1.005), sim.EncoderErrors(),
                                         lambda t: sim.jog_trajectory(t, sim.paper_jogs()), 1.5,
                                         np.random.default_rng(2))
        f = PoseFilter(geom, EstimatorConfig(kind="test-ekf"))
        rep = sim.replay(f, sc)
        ref = sim.replay(PoseFilter(geom), sc)
        assert CountingEkf.updates == f.counters.frames_fused - f.counters.initialisations > 50
        assert np.array_equal(rep.pose, ref.pose)
    finally:
        core._REGISTRY.pop("test-ekf")


# ---------------------------------------------------------------- the pose filter on both cores
def test_pose_filter_on_the_ukf_tracks_the_truth_as_the_ekf_does():
    """Same scenario, both cores. The markers are nonlinear only through the plate's rotation: over the filter's
    uncertainty once acquired (below 1e-2 rad) the second-order term the EKF drops and the UKF keeps is
    lt * theta**2 / 2 < 5 um (lt ~ 0.1 m), so the two estimates may differ by that much at most, a sixtieth of
    the 0.3 mm marker noise; their errors against the truth then agree to within it."""
    geom = Geometry.reference()
    true_geom = dataclasses.replace(geom, L=geom.L * 1.005, l0=geom.l0 * 0.998)
    enc = sim.EncoderErrors(lead_scale=(1.01, 1, 1, 1, 0.995, 1), zero_m=(0, 1e-4, 0, 0, -5e-5, 0))
    sc = sim.geometry_error_scenario(geom, true_geom, enc, lambda t: sim.jog_trajectory(t, sim.paper_jogs()),
                                     4.5, np.random.default_rng(21))
    sc.markers_base_m[5::40, 2] += (0.0, 5e-3, 0.0)  # a stray marker now and then: the leave-one-out path
    reps, filters = {}, {}
    for kind in KINDS:
        filters[kind] = PoseFilter(geom, EstimatorConfig(kind=kind))
        reps[kind] = sim.replay(filters[kind], sc)
    ekf, ukf = reps["ekf"], reps["ukf"]
    assert np.abs(ukf.pose[1:, :3] - ekf.pose[1:, :3]).max() < 5e-6
    assert np.abs(ukf.pose[1:, 3:] - ekf.pose[1:, 3:]).max() < 5e-5  # rad: 5 um over the 0.1 m plate
    late = (ekf.now_ns - ekf.now_ns[0]) * 1e-9 > 1.0
    rms = {k: np.sqrt((r.error[late, :3] ** 2).mean(axis=0)) for k, r in reps.items()}
    assert np.all(rms["ukf"] < 0.1e-3) and np.all(np.abs(rms["ukf"] - rms["ekf"]) < 5e-6), rms
    ce, cu = filters["ekf"].counters, filters["ukf"].counters
    assert (cu.frames_fused, cu.frames_partial, cu.frames_rejected) == (ce.frames_fused, ce.frames_partial,
                                                                        ce.frames_rejected)
    assert cu.markers_rejected > 5
