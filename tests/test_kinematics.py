"""TSE kinematics against the checked values of docs/kinematics.md, eq 24, and an independent model."""
import math

import numpy as np
import pytest
from scipy.optimize import fsolve
from scipy.spatial.transform import Rotation

from tse_fb import kinematics as kin
from tse_fb.frames import matrix_from_euler_xyz
from tse_fb.geometry import CENTRE_POSE, Geometry

GEOM = Geometry.reference()


def sample_poses(n, seed, geom=GEOM):
    """Seeded random reachable poses in the operating workspace (tilts and yaw within 0.5 rad)."""
    rng = np.random.default_rng(seed)
    out = []
    while sum(len(o) for o in out) < n:
        m = 4 * n
        p = np.column_stack([rng.uniform(-0.12, 0.12, m), rng.uniform(-0.12, 0.12, m),
                             rng.uniform(0.3, 1.62, m), rng.uniform(-0.5, 0.5, (m, 3))])
        out.append(p[kin.reachable(p, geom)])
    return np.concatenate(out)[:n]


# --- an independent model: the geometric form of docs/kinematics.md, solved with scipy ----------------
def oracle_inverse(p, geom=GEOM):
    """q from p without any code of tse_fb.kinematics: scipy rotations, plate-frame apex angles,
    base-frame slide directions, and (C - D).(B - A) = 0, |C - D|^2 = L^2 (1 - (w / 2 l0)^2)."""
    R = Rotation.from_euler("XYZ", p[3:]).as_matrix()  # intrinsic x-y-z = Rx Ry Rz
    q = np.empty(6)
    for i, deg in enumerate((0.0, 240.0, 120.0)):
        th = math.radians(deg)
        C = p[:3] + R @ (geom.lt * np.array([math.cos(th), math.sin(th), 0.0]))
        u = np.array([math.cos(th), math.sin(th), 0.0])
        xl = np.array([math.sin(th), -math.cos(th), 0.0])
        O = geom.d * u
        a_dir = math.cos(math.pi / 6) * xl + math.sin(math.pi / 6) * u
        b_dir = -math.cos(math.pi / 6) * xl + math.sin(math.pi / 6) * u

        def eqs(s):
            A = O + s[0] * a_dir
            B = O + s[1] * b_dir
            D = 0.5 * (A + B)
            w = np.linalg.norm(B - A)
            return [np.dot(C - D, B - A), np.dot(C - D, C - D) - geom.L ** 2 * (1 - (w / (2 * geom.l0)) ** 2)]

        s, info, ier, msg = fsolve(eqs, [0.03, 0.03], xtol=1e-15, full_output=True)
        assert ier == 1 or np.max(np.abs(info["fvec"])) < 1e-13, msg
        q[2 * i:2 * i + 2] = s
    return q


def oracle_jacobian(p, h=1e-6):
    J = np.empty((6, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        J[:, j] = (oracle_inverse(p + e) - oracle_inverse(p - e)) / (2 * h)
    return J


# --- checked values -------------------------------------------------------------------------------
CHECKED = [  # docs/kinematics.md, "Checked values": z (m), s (mm), sorted translational gear ratios
    (0.32385, 45.733947, (2.124, 2.124, 71.014)),
    (0.9144, 38.704286, (2.389, 2.389, 21.292)),
    (1.17316, 32.553077, (2.714, 2.714, 13.964)),
    (1.5, 18.745203, (4.214, 4.214, 6.300)),
    (1.61925, 7.124165, (2.234, 9.311, 9.311)),
]


@pytest.mark.parametrize("z, s_mm, ratios", CHECKED)
def test_checked_centre_line_values(z, s_mm, ratios):
    p = [0, 0, z, 0, 0, 0]
    q = kin.inverse(p, GEOM)
    np.testing.assert_allclose(q * 1e3, s_mm, atol=5e-7)
    gt, gr = kin.gear_ratios(p, GEOM)
    np.testing.assert_allclose(gt, ratios, atol=5e-4)
    assert np.all(np.diff(gt) >= 0) and np.all(np.diff(gr) >= 0)


@pytest.mark.parametrize("z", [0.5, 0.9144, 1.17316, 1.5])
def test_eq24_centre_line_jacobian(z):
    """eq 24 closed form of J_S at the centre line, with y_c = lt - d (the paper's lt - Δγ)."""
    J = kin.inverse_jacobian([0, 0, z, 0, 0, 0], GEOM)
    s = kin.inverse([0, 0, z, 0, 0, 0], GEOM)[0]
    yc = GEOM.lt - GEOM.d
    c = GEOM.c
    k1 = math.sqrt(3) * s / (2 * s - yc)
    den = 6 * c * s - 2 * s + yc
    expected = np.array([[k1, (2 * yc - s) / den, 2 * z / den],
                         [-k1, (2 * yc - s) / den, 2 * z / den]])
    for i, deg in enumerate((0.0, 240.0, 120.0)):
        th = math.radians(deg)
        M = np.array([[math.sin(th), -math.cos(th), 0], [math.cos(th), math.sin(th), 0], [0, 0, 1]])
        local = J[2 * i:2 * i + 2, :3] @ M.T  # base-frame rows -> local (x_i, y_i, z)
        np.testing.assert_allclose(local, expected, rtol=1e-11, atol=1e-13)


# --- independent oracle -----------------------------------------------------------------------------
def test_inverse_and_jacobian_match_independent_model():
    P = sample_poses(12, seed=7)
    for p in P:
        np.testing.assert_allclose(kin.inverse(p, GEOM), oracle_inverse(p), atol=1e-9, rtol=0)
        J = kin.inverse_jacobian(p, GEOM)
        Jo = oracle_jacobian(p)
        assert np.max(np.abs(J - Jo)) <= 1e-6 * np.max(np.abs(Jo))


def test_jacobian_matches_finite_differences():
    P = sample_poses(50, seed=3)
    h = 1e-6
    J = kin.inverse_jacobian(P, GEOM)
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        fd = (kin.inverse(P + e, GEOM) - kin.inverse(P - e, GEOM)) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], fd, atol=1e-7 * np.abs(J).max())


def test_rotation_and_apexes():
    P = sample_poses(20, seed=11)
    np.testing.assert_allclose(matrix_from_euler_xyz(P[:, 3:]), Rotation.from_euler("XYZ", P[:, 3:]).as_matrix(), atol=1e-15)
    C = kin.apexes([0, 0, 1.0, 0, 0, 0], GEOM)
    for i, deg in enumerate((0, 240, 120)):  # eq 4 at zero rotation
        th = math.radians(deg)
        np.testing.assert_allclose(C[i], [GEOM.lt * math.cos(th), GEOM.lt * math.sin(th), 1.0], atol=1e-15)
    # Sides of the plate triangle are sqrt(3) lt in any pose.
    C = kin.apexes(P, GEOM)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        np.testing.assert_allclose(np.linalg.norm(C[:, a] - C[:, b], axis=-1), math.sqrt(3) * GEOM.lt)


def test_markers_and_their_jacobian():
    geom = Geometry(**{**GEOM.__dict__, "marker_offsets_plate": ((0.01, 0.0, 0.012), (0.0, -0.02, 0.01),
                                                                 (0.005, 0.005, 0.02))})
    P = sample_poses(10, seed=5, geom=geom)
    R = matrix_from_euler_xyz(P[..., 3:])
    off = np.asarray(geom.marker_offsets_plate)
    expected = kin.apexes(P, geom) + np.einsum("nij,kj->nki", R, off)
    np.testing.assert_allclose(kin.markers(P, geom), expected, atol=1e-15)
    H = kin.markers_jacobian(P, geom)
    h = 1e-6
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        fd = (kin.markers(P + e, geom) - kin.markers(P - e, geom)).reshape(-1, 9) / (2 * h)
        np.testing.assert_allclose(H[:, :, j], fd, atol=1e-9)


# --- round trips and batches --------------------------------------------------------------------
def test_forward_inverse_round_trip():
    P = sample_poses(3000, seed=2024)
    Q = kin.inverse(P, GEOM)
    F = kin.forward(Q, GEOM)
    assert np.max(np.abs(F - P)) < 1e-9
    np.testing.assert_allclose(kin.inverse(F, GEOM), Q, atol=1e-12, rtol=0)


def test_forward_from_guess_and_to_1e12():
    P = sample_poses(400, seed=4)
    far = np.abs(P - np.array(CENTRE_POSE)).max(axis=1)
    p = P[np.argmax(far)]  # the sample pose farthest from the centre start
    q = kin.inverse(p, GEOM)
    np.testing.assert_allclose(kin.forward(q, GEOM), p, atol=1e-12, rtol=0)
    np.testing.assert_allclose(kin.forward(q, GEOM, guess=p + 0.01), p, atol=1e-12, rtol=0)


def test_batch_equals_single():
    P = sample_poses(20, seed=9).reshape(4, 5, 6)
    Q = kin.inverse(P, GEOM)
    J = kin.inverse_jacobian(P, GEOM)
    F = kin.forward(Q, GEOM)
    assert Q.shape == (4, 5, 6) and J.shape == (4, 5, 6, 6) and F.shape == (4, 5, 6)
    assert kin.apexes(P, GEOM).shape == (4, 5, 3, 3) and kin.markers_jacobian(P, GEOM).shape == (4, 5, 9, 6)
    gt, gr = kin.gear_ratios(P, GEOM)
    assert gt.shape == (4, 5, 3) and gr.shape == (4, 5, 3)
    for a in range(4):
        for b in range(5):
            np.testing.assert_array_equal(Q[a, b], kin.inverse(P[a, b], GEOM))
            np.testing.assert_array_equal(J[a, b], kin.inverse_jacobian(P[a, b], GEOM))
            np.testing.assert_array_equal(F[a, b], kin.forward(Q[a, b], GEOM))
            np.testing.assert_array_equal(kin.markers(P[a, b], GEOM), kin.markers(P, GEOM)[a, b])
    assert kin.inverse(P[0, 0], GEOM).shape == (6,)


def test_parallel_batch_equals_serial():
    P = sample_poses(kin.PARALLEL_MIN_BATCH + 10, seed=1)
    Q = kin.inverse(P, GEOM)
    np.testing.assert_array_equal(Q[:100], kin.inverse(P[:100], GEOM))
    np.testing.assert_array_equal(Q[-100:], kin.inverse(P[-100:], GEOM))
    F = kin.forward(Q[:kin.FORWARD_PARALLEL_MIN_BATCH + 10], GEOM)  # parallel forward path
    np.testing.assert_array_equal(F[:10], kin.forward(Q[:10], GEOM))


# --- workspace check ------------------------------------------------------------------------------
def centre_line_z(s, geom=GEOM):
    """Height of the centre-line pose whose six slides equal s (eq 17 with x = 0, sA = sB = s)."""
    y = geom.lt - geom.d
    return math.sqrt(geom.L ** 2 - s * s + s * y + 3 * geom.c * s * s - y * y)


@pytest.mark.parametrize("limit", ["alpha_min", "alpha_max"])
def test_alpha_hard_stops(limit):
    alpha = getattr(GEOM, limit)
    s = 2 * GEOM.l0 * math.cos(alpha) / math.sqrt(3)  # eq 5, 11 with sA = sB
    z = centre_line_z(s)
    q = kin.inverse([0, 0, z, 0, 0, 0], GEOM)  # at the stop: accepted
    np.testing.assert_allclose(kin.alphas(q, GEOM), alpha, atol=1e-12)
    beyond = z + (1e-6 if limit == "alpha_max" else -1e-6)
    with pytest.raises(kin.WorkspaceError) as err:
        kin.inverse([0, 0, beyond, 0, 0, 0], GEOM)
    e = err.value
    assert e.limit == limit and e.scissor == 1 and isinstance(e, ValueError)
    assert (e.value > alpha) if limit == "alpha_max" else (e.value < alpha)
    assert "scissor 1" in str(e) and limit in str(e) and f"{math.degrees(e.value):.4f}" in str(e)
    with pytest.raises(kin.WorkspaceError, match=limit):
        kin.check_q(np.full(6, s + (-1e-6 if limit == "alpha_max" else 1e-6)), GEOM)


@pytest.mark.parametrize("which, limit", [(0, "slide_max"), (3, "slide_min"), (4, "slide_max")])
def test_slide_travel_limits(which, limit):
    # Start where the slides are mid-travel for this limit's side: centre pose, or higher up.
    q = kin.inverse([0, 0, 1.17316 if limit == "slide_max" else 1.5, 0, 0, 0], GEOM)
    # The partner slide holds the scissor's width w (eq 11), hence alpha and the apex height.
    w2 = 3 * q[which] ** 2
    s = getattr(GEOM, limit)
    q[which] = s
    q[which ^ 1] = (-s + math.sqrt(4 * w2 - 3 * s * s)) / 2
    kin.check_q(q, GEOM)
    p = kin.forward(q, GEOM)
    np.testing.assert_allclose(kin.inverse(p, GEOM), q, atol=1e-12)  # at the limit: accepted
    # Just beyond: along the Jacobian direction that moves only this slide outward.
    sign = 1.0 if limit == "slide_max" else -1.0
    dp = np.linalg.solve(kin.inverse_jacobian(p, GEOM), sign * 1e-6 * np.eye(6)[which])
    with pytest.raises(kin.WorkspaceError) as err:
        kin.inverse(p + dp, GEOM)
    name = ("sA" if which % 2 == 0 else "sB") + str(which // 2 + 1)
    assert err.value.limit == limit and err.value.scissor == which // 2 + 1
    assert name in str(err.value)
    qb = q.copy()
    qb[which] += sign * 1e-6
    with pytest.raises(kin.WorkspaceError, match=name):
        kin.check_q(qb, GEOM)
    with pytest.raises(kin.WorkspaceError, match=limit):
        kin.forward(qb, GEOM)


def test_unreachable_pose_has_no_real_solution():
    with pytest.raises(kin.WorkspaceError) as err:
        kin.inverse([0, 0, 2.0, 0, 0, 0], GEOM)
    assert err.value.limit == "solution" and err.value.scissor == 1


def test_inconsistent_slides_have_no_pose():
    q = kin.inverse([0, 0, 0.4, 0, 0, 0], GEOM)
    q[2:4] = kin.inverse([0, 0, 1.6, 0, 0, 0], GEOM)[2:4]  # scissor 2 near full extension
    kin.check_q(q, GEOM)
    with pytest.raises(kin.WorkspaceError) as err:
        kin.forward(q, GEOM)
    assert err.value.limit in ("convergence", "base")


def test_nan_and_inf_refused_with_batch_index():
    with pytest.raises(kin.WorkspaceError, match="roll = nan"):
        kin.inverse([0, 0, 1, math.nan, 0, 0], GEOM)
    with pytest.raises(kin.WorkspaceError, match="finite"):
        kin.inverse_jacobian([0, math.inf, 1, 0, 0, 0], GEOM)
    q = np.tile(kin.inverse(CENTRE_POSE, GEOM), (3, 4, 1))
    q[2, 1, 5] = math.nan
    with pytest.raises(kin.WorkspaceError) as err:
        kin.forward(q, GEOM)
    assert err.value.index == (2, 1) and "(2, 1)" in str(err.value) and "sB3" in str(err.value)
    with pytest.raises(kin.WorkspaceError):
        kin.check_q(q, GEOM)
    P = np.tile(np.array(CENTRE_POSE), (5, 1))
    P[3, 2] = 2.0
    with pytest.raises(kin.WorkspaceError) as err:
        kin.inverse(P, GEOM)
    assert err.value.index == (3,)
    np.testing.assert_array_equal(kin.reachable(P, GEOM), [True, True, True, False, True])


def test_bad_shape_refused():
    with pytest.raises(ValueError, match="shape"):
        kin.inverse([0, 0, 1], GEOM)


def test_warmup_and_empty_batch():
    kin.warmup(GEOM)
    assert kin.inverse(np.zeros((0, 6)), GEOM).shape == (0, 6)
    assert kin.forward(np.zeros((0, 6)), GEOM).shape == (0, 6)
