"""tse_fb.frames: rotations against scipy, round trips, batch equals single, the pose from three markers.

The expected values come from independent formulas: scipy's rotations and its
least-squares solver, and the kinematics' own marker model.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from tse_fb import frames, kinematics
from tse_fb.frames import (BASE2MOTIVE_Y_UP, MOTIVE2BASE_Y_UP, RigidTransform, euler_xyz_from_matrix, fit_pose,
                           markers_plate, matrix_from_euler_xyz, matrix_from_point_pairs, matrix_from_quat,
                           pose_from_markers, quat_from_matrix)
from tse_fb.geometry import CENTRE_POSE, Geometry

GEOM = Geometry.reference()
OFFSET_GEOM = Geometry(**{**GEOM.__dict__, "marker_offsets_plate": ((0.01, 0.0, 0.012), (0.0, -0.02, 0.01),
                                                                    (0.005, 0.005, 0.02))})


def _angles(n, seed, bound=math.pi):
    rng = np.random.default_rng(seed)
    e = rng.uniform(-bound, bound, (n, 3))
    e[:, 1] = rng.uniform(-0.49 * math.pi, 0.49 * math.pi, n)
    return e


def _poses(n, seed, geom=GEOM):
    rng = np.random.default_rng(seed)
    return np.asarray(CENTRE_POSE) + rng.normal(0.0, [0.01, 0.01, 0.01, 0.05, 0.05, 0.05], (n, 6))


def _noisy_markers(P, seed, geom=GEOM, sigma=2e-4):
    return kinematics.markers(P, geom) + np.random.default_rng(seed).normal(0.0, sigma, P.shape[:-1] + (3, 3))


def _least_squares_pose(markers, geom, p0):
    """Independent least-squares fit: scipy's solver on the kinematics' marker model."""
    sol = least_squares(lambda p: (kinematics.markers(p, geom) - markers).ravel(), p0, xtol=1e-15, ftol=1e-15,
                        gtol=1e-15)
    return sol.x


# --- rotations -------------------------------------------------------------------------------

def test_matrix_from_euler_xyz_is_eq_1_as_scipy_writes_it():
    e = _angles(200, 1)
    expected = Rotation.from_euler("XYZ", e).as_matrix()  # intrinsic x-y'-z'' = Rx Ry Rz
    np.testing.assert_allclose(matrix_from_euler_xyz(e), expected, atol=1e-15)
    # and the product the kinematics doc writes out, for one
    r, p, y = e[0]
    Rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    Ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    Rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(matrix_from_euler_xyz(e[0]), Rx @ Ry @ Rz, atol=1e-15)


def test_the_kinematics_uses_the_same_rotation():
    P = _poses(50, 2)
    for geom in (GEOM, OFFSET_GEOM):
        expected = P[:, None, :3] + markers_plate(geom) @ np.swapaxes(matrix_from_euler_xyz(P[:, 3:]), -1, -2)
        np.testing.assert_allclose(kinematics.markers(P, geom), expected, atol=1e-15)


def test_rotations_batch_equals_single_and_keep_the_batch_shape():
    e = _angles(24, 3).reshape(2, 3, 4, 3)
    R = matrix_from_euler_xyz(e)
    assert R.shape == (2, 3, 4, 3, 3)
    single = np.array([matrix_from_euler_xyz(x) for x in e.reshape(-1, 3)]).reshape(R.shape)
    np.testing.assert_array_equal(R, single)
    back = euler_xyz_from_matrix(R)
    assert back.shape == (2, 3, 4, 3)
    np.testing.assert_array_equal(back[1, 2, 3], euler_xyz_from_matrix(R[1, 2, 3]))


def test_euler_round_trip():
    e = _angles(500, 4)
    np.testing.assert_allclose(euler_xyz_from_matrix(matrix_from_euler_xyz(e)), e, atol=1e-12)
    np.testing.assert_allclose(euler_xyz_from_matrix(Rotation.from_euler("XYZ", e).as_matrix()), e, atol=1e-12)
    # gimbal lock (pitch = +-90 deg): the angles are not unique, the rotation is
    e = np.array([[0.3, math.pi / 2, -0.2], [0.3, -math.pi / 2, 0.5]])
    R = matrix_from_euler_xyz(e)
    np.testing.assert_allclose(matrix_from_euler_xyz(euler_xyz_from_matrix(R)), R, atol=1e-7)


def test_quaternion_round_trip_against_scipy_and_in_every_branch():
    R = list(Rotation.from_euler("XYZ", _angles(300, 5)).as_matrix())
    # trace <= 0 with each diagonal entry the largest: the 180 deg turns about x, y, z
    R += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for m in R:
        q = np.array(quat_from_matrix(m))
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        ref = Rotation.from_matrix(m).as_quat()  # scipy's order is (x, y, z, w) too
        assert min(np.abs(q - ref).max(), np.abs(q + ref).max()) < 1e-12
        np.testing.assert_allclose(matrix_from_quat(q), m, atol=1e-12)
    np.testing.assert_allclose(matrix_from_quat((0, 0, 0, 2.0)), np.eye(3))  # normalised first


def test_matrix_from_point_pairs_recovers_a_rotation_and_never_a_reflection():
    rng = np.random.default_rng(6)
    R_true = Rotation.from_euler("XYZ", _angles(10, 7)).as_matrix()
    a = rng.normal(size=(10, 5, 3))
    a -= a.mean(axis=-2, keepdims=True)
    b = a @ np.swapaxes(R_true, -1, -2)
    np.testing.assert_allclose(matrix_from_point_pairs(a, b), R_true, atol=1e-12)
    noisy = b + rng.normal(0, 0.05, b.shape)
    noisy -= noisy.mean(axis=-2, keepdims=True)
    for k in range(10):
        ref, _ = Rotation.align_vectors(noisy[k], a[k])  # scipy's Kabsch: minimises sum |b - R a|^2
        np.testing.assert_allclose(matrix_from_point_pairs(a[k], noisy[k]), ref.as_matrix(), atol=1e-10)
    mirrored = a[0] * np.array([1.0, 1.0, -1.0])
    assert np.linalg.det(matrix_from_point_pairs(a[0], mirrored)) == pytest.approx(1.0)


def test_bad_shapes_are_refused_by_name():
    with pytest.raises(ValueError, match=r"euler angles must have shape \(\.\.\., 3\), got \(4,\)"):
        matrix_from_euler_xyz(np.zeros(4))
    with pytest.raises(ValueError, match=r"R must have shape \(\.\.\., 3, 3\), got \(3, 4\)"):
        euler_xyz_from_matrix(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"markers_base must have shape \(\.\.\., 3, 3\), got \(9,\)"):
        pose_from_markers(np.zeros(9), GEOM)
    with pytest.raises(ValueError, match="method = 'qr' is not one of triangle, svd"):
        pose_from_markers(np.zeros((3, 3)), GEOM, method="qr")


# --- rigid transforms --------------------------------------------------------------------------

def test_rigid_transform_inverse_compose_and_fast():
    R = matrix_from_euler_xyz([0.2, -0.4, 1.1])
    a2b = RigidTransform(tuple(map(tuple, R.tolist())), (0.1, -0.2, 0.3))
    pts = np.random.default_rng(8).normal(size=(7, 3))
    np.testing.assert_allclose(a2b.apply(pts), pts @ R.T + [0.1, -0.2, 0.3], atol=1e-15)
    np.testing.assert_allclose(a2b.inverse().apply(a2b.apply(pts)), pts, atol=1e-14)
    ident = a2b.compose(a2b.inverse())
    np.testing.assert_allclose(ident.R, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(ident.t, 0.0, atol=1e-15)
    fast = a2b.fast()
    np.testing.assert_allclose([fast(p) for p in pts], a2b.apply(pts), atol=1e-15)
    np.testing.assert_array_equal(RigidTransform(BASE2MOTIVE_Y_UP).inverse().R, np.asarray(MOTIVE2BASE_Y_UP))
    assert RigidTransform(MOTIVE2BASE_Y_UP).apply([0.0, 1.0, 0.0]).tolist() == [0.0, 0.0, 1.0]  # Motive y is base z


# --- the pose from three markers -------------------------------------------------------------------

def test_markers_plate_is_eq_4_at_zero_pose():
    for geom in (GEOM, OFFSET_GEOM):
        X = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        np.testing.assert_allclose(markers_plate(geom) + X[:3], kinematics.markers(X, geom), atol=1e-15)


@pytest.mark.parametrize("method", frames.POSE_FROM_MARKERS_METHODS)
@pytest.mark.parametrize("geom", [GEOM, OFFSET_GEOM], ids=["apexes", "offsets"])
def test_pose_from_markers_inverts_the_marker_model(method, geom):
    P = _poses(300, 9, geom)
    np.testing.assert_allclose(pose_from_markers(kinematics.markers(P, geom), geom, method=method), P, atol=1e-12)


@pytest.mark.parametrize("method", frames.POSE_FROM_MARKERS_METHODS)
def test_pose_from_markers_batch_equals_single(method):
    P = _poses(24, 10).reshape(4, 6, 6)
    M = _noisy_markers(P, 11)
    out = pose_from_markers(M, GEOM, method=method)
    assert out.shape == (4, 6, 6)
    single = np.array([pose_from_markers(m, GEOM, method=method) for m in M.reshape(-1, 3, 3)]).reshape(out.shape)
    np.testing.assert_allclose(out, single, atol=1e-15)
    assert pose_from_markers(M[0, 0], GEOM, method=method).shape == (6,)
    assert pose_from_markers(np.empty((0, 3, 3)), GEOM, method=method).shape == (0, 6)


def test_the_three_fits_find_the_least_squares_pose_of_noisy_markers():
    """Where identify (triangle), the run summary (svd) and the filter's acquisition (Gauss-Newton) met before."""
    P = _poses(40, 12, OFFSET_GEOM)
    M = _noisy_markers(P, 13, OFFSET_GEOM, sigma=5e-4)
    expected = np.array([_least_squares_pose(M[k], OFFSET_GEOM, P[k]) for k in range(len(P))])
    triangle = pose_from_markers(M, OFFSET_GEOM, method="triangle")
    svd = pose_from_markers(M, OFFSET_GEOM, method="svd")
    gauss_newton, _, _ = fit_pose(M, P + 2e-3, OFFSET_GEOM)
    for got in (triangle, svd, gauss_newton):
        np.testing.assert_allclose(got, expected, atol=1e-10)
    np.testing.assert_allclose(triangle, svd, atol=1e-13)
    np.testing.assert_allclose(gauss_newton, triangle, atol=1e-10)


def test_fit_pose_returns_the_fits_information_and_residual():
    P = _poses(8, 14, OFFSET_GEOM)
    M = _noisy_markers(P, 15, OFFSET_GEOM)
    p, info_inv, ss = fit_pose(M, P, OFFSET_GEOM)
    assert p.shape == (8, 6) and info_inv.shape == (8, 6, 6) and ss.shape == (8,)
    for k in range(8):
        r = (M[k] - kinematics.markers(p[k], OFFSET_GEOM)).ravel()
        J = kinematics.markers_jacobian(p[k], OFFSET_GEOM).reshape(9, 6)
        assert ss[k] == pytest.approx(r @ r, rel=1e-12)
        np.testing.assert_allclose(info_inv[k], np.linalg.inv(J.T @ J), rtol=1e-9)
        np.testing.assert_allclose(J.T @ r, 0.0, atol=1e-13)  # the normal equations hold at the fit (|J| |r| ~ 1e-4)
        # batch equals single, with a float residual for a single frame as the filter reads it
        p1, i1, s1 = fit_pose(M[k], P[k], OFFSET_GEOM)
        np.testing.assert_allclose(p1, p[k], atol=1e-15)
        np.testing.assert_allclose(i1, info_inv[k], rtol=1e-12)
        assert isinstance(s1, float) and s1 == pytest.approx(ss[k], rel=1e-12)
    # one start pose broadcast over a batch
    p2, _, _ = fit_pose(M, np.asarray(CENTRE_POSE), OFFSET_GEOM)
    np.testing.assert_allclose(p2, p, atol=1e-12)


def test_fit_pose_of_missing_markers_is_not_finite():
    M = kinematics.markers(np.asarray(CENTRE_POSE), GEOM).copy()
    M[1] = np.nan
    p, _, ss = fit_pose(M, np.asarray(CENTRE_POSE), GEOM)
    assert not np.isfinite(p).all() and not np.isfinite(ss)
