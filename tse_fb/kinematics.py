"""Kinematics of the Triple Scissor Extender: apexes, inverse, forward, inverse Jacobian.

SI units throughout. A pose ``p = (x, y, z, roll, pitch, yaw)`` is the top-plate
centre in the base frame with ``R = Rx(roll) @ Ry(pitch) @ Rz(yaw)`` (eq 1,
:func:`tse_fb.frames.matrix_from_euler_xyz`); the
actuator vector is ``q = (sA1, sB1, sA2, sB2, sA3, sB3)`` (eq 2). Every function
takes a batch over leading axes, ``(..., 6)``; a single pose is the batch of
shape ``()``.

Scissor ``i`` (1, 2, 3) points outward along ``theta_i`` = 0, 240, 120 deg. Its
local frame ``O_i-xyz`` has origin ``O_i = d*u_i``, ``y_i = u_i`` (outward),
``x_i = (sin theta_i, -cos theta_i, 0)``, ``z_i = z``; in it the slide joints are
``A = sA (cos30, sin30, 0)``, ``B = sB (-cos30, sin30, 0)`` (eq 9). Each scissor
obeys eq 13 and eq 17 between its slides and the local coordinates of its apex.
A calibrated geometry (:class:`tse_fb.geometry.ScissorErrors`) gives each scissor
its own L, l0, O_i, slide frame (theta_i turned, the slide plane tilted) and apex on
the plate; the kernels read all of these per scissor. The simulated plant's true
robot is such a geometry too (bridges/plant.py), so plant and model share these kernels.

All equations are implemented once, as numba kernels for one pose; the public
functions loop over the batch inside numba. The workspace check (alpha hard
stops from ``w = |AB| = 2 l0 cos(alpha)``, eq 5 and 11; slide travel; a real
solution; finite input) is part of every kernel and raises
:class:`WorkspaceError`. Call :func:`warmup` at a program's start so the first
control cycle does not pay for loading the compiled kernels.

The model has no ball-joint or collision limits, so at large rotations several
poses share one q (other assembly modes). :func:`forward` returns the one its
Newton iteration reaches from ``guess``: from the centre pose that is the pose
the slides came from for every sampled reachable pose with all three angles
below 0.8 rad (the tests check 3000 seeded poses up to 0.5 rad). A controller
should pass its last estimate as ``guess``.
"""
from __future__ import annotations

import math
import threading

import numpy as np
from numba import njit, prange

from .geometry import CENTRE_POSE, Geometry

__all__ = [
    "WorkspaceError", "apexes", "markers", "markers_jacobian", "inverse", "forward",
    "inverse_jacobian", "gear_ratios", "check_q", "check_pose", "reachable", "alphas",
    "warmup", "LIMIT_TOL", "FORWARD_TOL", "FORWARD_MAX_ITER",
]

LIMIT_TOL = 1e-10
"""Slack (m for slides, rad for alpha) allowed at a limit, so a pose exactly at a hard stop passes."""
FORWARD_TOL = 1e-12
"""Forward Newton stops when the last step is below this (m, rad); the error is then far smaller."""
FORWARD_MAX_ITER = 60
INVERSE_MAX_ITER = 40
PARALLEL_MIN_BATCH = 20000
"""Batches at least this large run on all cores (prange); smaller ones serially (no thread start-up)."""
FORWARD_PARALLEL_MIN_BATCH = 256

SQ3 = math.sqrt(3.0)

# Scissor frames (docs/kinematics.md, "Scissor frames"): outward u_i, local x_i, as constants of the kernels.
_TH = np.radians([0.0, 240.0, 120.0])
_UX = np.cos(_TH)
_UY = np.sin(_TH)
_XX = np.sin(_TH)
_XY = -np.cos(_TH)
# Apex i in the plate frame is lt * (_CN[i] * n + _CT[i] * t) (eq 4).
_CN = np.array([1.0, -0.5, -0.5])
_CT = np.array([0.0, -SQ3 / 2.0, SQ3 / 2.0])

# Indices into the parameter vector handed to the kernels: shared limits, marker offsets,
# then one block per scissor (its own L, l0, c, w limits, O_i, frame axes and apex on the plate).
_P_AMIN, _P_AMAX, _P_SMIN, _P_SMAX = range(4)
_P_MARK = 4  # 9 marker offsets (plate frame), row per apex
_P_SC = 13
# the scissor frame's axes in the base frame: rows x_i, u_i (= y_i) and z_i (z unless the slide plane is tilted)
(_S_L, _S_L0, _S_C, _S_WMIN, _S_WMAX, _S_OX, _S_OY, _S_OZ, _S_XX, _S_XY, _S_XZ, _S_UX, _S_UY, _S_UZ,
 _S_ZX, _S_ZY, _S_ZZ, _S_AX, _S_AY, _S_AZ) = range(20)
_NS = 20
_NPRM = _P_SC + 3 * _NS

# numba's fallback 'workqueue' threading layer aborts on concurrent parallel launches: serialise them.
_PARALLEL_LOCK = threading.Lock()

# Failure kinds returned by the kernels (code = 10 * kind + scissor, scissor 1..3 or 0).
OK, NONFINITE, NO_SOLUTION, ALPHA_LOW, ALPHA_HIGH, SA_LOW, SA_HIGH, SB_LOW, SB_HIGH, NO_CONVERGENCE, \
    BELOW_BASE = range(11)


class WorkspaceError(ValueError):
    """A pose or slide vector outside the robot's workspace, or not finite.

    Attributes
    ----------
    scissor : int or None
        1, 2 or 3, or None when the failure is not one scissor's.
    limit : str
        ``"finite"``, ``"solution"``, ``"alpha_min"``, ``"alpha_max"``, ``"slide_min"``,
        ``"slide_max"``, ``"convergence"`` or ``"base"``.
    value : float
        The offending value (SI units: m or rad).
    index : tuple or None
        Index of the first offending pose within the batch, None for a single pose.
    """

    def __init__(self, message, scissor=None, limit="", value=float("nan"), index=None):
        super().__init__(message)
        self.scissor = scissor
        self.limit = limit
        self.value = value
        self.index = index


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------
_PRM_CACHE: dict[int, tuple[Geometry, np.ndarray]] = {}


def _params(geom: Geometry) -> np.ndarray:
    """The geometry as a flat float64 vector for the kernels (cached per Geometry object)."""
    hit = _PRM_CACHE.get(id(geom))
    if hit is not None and hit[0] is geom:
        return hit[1]
    prm = np.zeros(_NPRM)
    prm[_P_AMIN], prm[_P_AMAX] = geom.alpha_min, geom.alpha_max
    prm[_P_SMIN], prm[_P_SMAX] = geom.slide_min, geom.slide_max
    prm[_P_MARK:_P_MARK + 9] = np.asarray(geom.marker_offsets_plate, dtype=float).reshape(9)
    err = geom.scissors
    for i in range(3):
        b = _P_SC + _NS * i
        L, l0 = geom.scissor_L(i), geom.scissor_l0(i)
        prm[b + _S_L], prm[b + _S_L0] = L, l0
        prm[b + _S_C] = (1.0 - (L / l0) ** 2) / 4.0  # eq 17, 24
        # eq 5: w = 2 l0 cos(alpha); the widest base belongs to the smallest alpha.
        prm[b + _S_WMIN] = 2.0 * l0 * math.cos(geom.alpha_max)
        prm[b + _S_WMAX] = 2.0 * l0 * math.cos(geom.alpha_min)
        o = np.array([geom.d * _UX[i], geom.d * _UY[i], 0.0]) + np.asarray(err.base_offset_m[i], dtype=float)
        prm[b + _S_OX:b + _S_OZ + 1] = o
        prm[b + _S_XX:b + _S_ZZ + 1] = _scissor_axes(i, err.slide_yaw_rad[i], err.slide_pitch_rad[i],
                                                     err.slide_roll_rad[i]).reshape(9)
        a = np.array([geom.lt * _CN[i], geom.lt * _CT[i], 0.0]) + np.asarray(err.apex_offset_plate_m[i], dtype=float)
        prm[b + _S_AX:b + _S_AZ + 1] = a  # eq 4 plus the scissor's own deviation
    if len(_PRM_CACHE) > 64:
        _PRM_CACHE.clear()
    _PRM_CACHE[id(geom)] = (geom, prm)
    return prm


def _scissor_axes(i: int, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Rows x_i, u_i, z_i (3, 3) of scissor i's frame in the base frame.

    theta_i turned by ``yaw`` about z, then the slide plane turned by ``pitch`` about x_i
    (its outward side up) and by ``roll`` about u_i (:class:`tse_fb.geometry.ScissorErrors`).
    """
    if yaw == 0.0 and pitch == 0.0 and roll == 0.0:  # the symmetric robot's axes exactly as before
        return np.array([[_XX[i], _XY[i], 0.0], [_UX[i], _UY[i], 0.0], [0.0, 0.0, 1.0]])
    th = _TH[i] + yaw
    x = np.array([math.sin(th), -math.cos(th), 0.0])
    u = np.array([math.cos(th), math.sin(th), 0.0])
    z = np.array([0.0, 0.0, 1.0])
    cp, sp, cr, sr = math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    u, z = cp * u + sp * z, cp * z - sp * u          # about x (right-handed x, u, z)
    x, z = cr * x - sr * z, cr * z + sr * x          # about the new u
    return np.array([x, u, z])


# ---------------------------------------------------------------------------
# Kernels for one pose
# ---------------------------------------------------------------------------
@njit(cache=True)
def _rot(roll, pitch, yaw, R):
    """eq 1: R = Rx(roll) Ry(pitch) Rz(yaw), written into R (3, 3)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    R[0, 0] = cp * cy
    R[0, 1] = -cp * sy
    R[0, 2] = sp
    R[1, 0] = cr * sy + sr * sp * cy
    R[1, 1] = cr * cy - sr * sp * sy
    R[1, 2] = -sr * cp
    R[2, 0] = sr * sy - cr * sp * cy
    R[2, 1] = sr * cy + cr * sp * sy
    R[2, 2] = cr * cp


@njit(cache=True)
def _rot_derivs(roll, pitch, yaw, dR):
    """Derivatives of eq 1: dR[k] = dR/dTheta_k, Theta = (roll, pitch, yaw); dR (3, 3, 3)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    # d/droll = Rx' Ry Rz
    dR[0, 0, 0] = 0.0
    dR[0, 0, 1] = 0.0
    dR[0, 0, 2] = 0.0
    dR[0, 1, 0] = -sr * sy + cr * sp * cy
    dR[0, 1, 1] = -sr * cy - cr * sp * sy
    dR[0, 1, 2] = -cr * cp
    dR[0, 2, 0] = cr * sy + sr * sp * cy
    dR[0, 2, 1] = cr * cy - sr * sp * sy
    dR[0, 2, 2] = -sr * cp
    # d/dpitch = Rx Ry' Rz
    dR[1, 0, 0] = -sp * cy
    dR[1, 0, 1] = sp * sy
    dR[1, 0, 2] = cp
    dR[1, 1, 0] = sr * cp * cy
    dR[1, 1, 1] = -sr * cp * sy
    dR[1, 1, 2] = sr * sp
    dR[1, 2, 0] = -cr * cp * cy
    dR[1, 2, 1] = cr * cp * sy
    dR[1, 2, 2] = -cr * sp
    # d/dyaw = Rx Ry Rz'
    dR[2, 0, 0] = -cp * sy
    dR[2, 0, 1] = -cp * cy
    dR[2, 0, 2] = 0.0
    dR[2, 1, 0] = cr * cy - sr * sp * sy
    dR[2, 1, 1] = -cr * sy - sr * sp * cy
    dR[2, 1, 2] = 0.0
    dR[2, 2, 0] = sr * cy + cr * sp * sy
    dR[2, 2, 1] = -sr * sy + cr * sp * cy
    dR[2, 2, 2] = 0.0


@njit(cache=True)
def _plate_point(p, R, prm, i, with_marker, out):
    """Base-frame position of apex i (eq 4), plus its marker offset if with_marker; out (3,)."""
    s = _P_SC + _NS * i
    a = prm[s + _S_AX]
    b = prm[s + _S_AY]
    c = prm[s + _S_AZ]
    m0 = m1 = m2 = 0.0
    if with_marker:
        m0 = prm[_P_MARK + 3 * i]
        m1 = prm[_P_MARK + 3 * i + 1]
        m2 = prm[_P_MARK + 3 * i + 2]
    for k in range(3):
        out[k] = p[k] + R[k, 0] * (a + m0) + R[k, 1] * (b + m1) + R[k, 2] * (c + m2)


@njit(cache=True)
def _plate_point_jac(R, dR, prm, i, with_marker, out):
    """d(apex or marker i)/dp, out (3, 6): identity for translation, dR/dTheta P for rotation."""
    s = _P_SC + _NS * i
    P0 = prm[s + _S_AX]
    P1 = prm[s + _S_AY]
    P2 = prm[s + _S_AZ]
    if with_marker:
        P0 += prm[_P_MARK + 3 * i]
        P1 += prm[_P_MARK + 3 * i + 1]
        P2 += prm[_P_MARK + 3 * i + 2]
    for r in range(3):
        for c in range(3):
            out[r, c] = 1.0 if r == c else 0.0
        for k in range(3):
            out[r, 3 + k] = dR[k, r, 0] * P0 + dR[k, r, 1] * P1 + dR[k, r, 2] * P2


@njit(cache=True)
def _to_local(C, prm, i):
    """Apex C (base frame) in scissor i's local frame O_i-xyz."""
    s = _P_SC + _NS * i
    dx = C[0] - prm[s + _S_OX]
    dy = C[1] - prm[s + _S_OY]
    dz = C[2] - prm[s + _S_OZ]
    return (dx * prm[s + _S_XX] + dy * prm[s + _S_XY] + dz * prm[s + _S_XZ],
            dx * prm[s + _S_UX] + dy * prm[s + _S_UY] + dz * prm[s + _S_UZ],
            dx * prm[s + _S_ZX] + dy * prm[s + _S_ZY] + dz * prm[s + _S_ZZ])


@njit(cache=True)
def _constraints(sA, sB, x, y, z, prm, i):
    """eq 13 and eq 17 of scissor i as residuals G1, G2 (m^2), zero on the scissor's solution set."""
    s = _P_SC + _NS * i
    G1 = sA * sA - SQ3 * (sA + sB) * x - sB * sB - (sA - sB) * y
    G2 = (prm[s + _S_L] ** 2 - sA * sA + sA * (SQ3 * x + y)
          + prm[s + _S_C] * (sA * sA + sA * sB + sB * sB) - x * x - y * y - z * z)
    return G1, G2


@njit(cache=True)
def _constraint_partials(sA, sB, x, y, z, prm, i, Gs, GX):
    """Partials of (G1, G2) of eq 13, 17: Gs (2, 2) by (sA, sB), GX (2, 3) by local (x, y, z) (eq 23)."""
    c = prm[_P_SC + _NS * i + _S_C]
    Gs[0, 0] = 2.0 * sA - SQ3 * x - y
    Gs[0, 1] = -2.0 * sB - SQ3 * x + y
    Gs[1, 0] = -2.0 * sA + SQ3 * x + y + c * (2.0 * sA + sB)
    Gs[1, 1] = c * (sA + 2.0 * sB)
    GX[0, 0] = -SQ3 * (sA + sB)
    GX[0, 1] = -(sA - sB)
    GX[0, 2] = 0.0
    GX[1, 0] = SQ3 * sA - 2.0 * x
    GX[1, 1] = sA - 2.0 * y
    GX[1, 2] = -2.0 * z


@njit(cache=True, inline="always")
def _newton_start(y, c0, c):
    """Centre-line root u = 2s of eq 17 (x = 0, sA = sB): (3c - 1) s^2 + y s + c0 = 0, 3c - 1 < 0.

    c0 = L^2 - |C_local|^2. Returns NaN when there is no real root (apex out of reach).
    """
    a = 3.0 * c - 1.0
    disc = y * y - 4.0 * a * c0
    return (-y - math.sqrt(disc)) / a if disc >= 0.0 else math.nan


@njit(cache=True, inline="always")
def _newton_step(u, x, y, c0, c):
    """One Newton step on eq 17 after eliminating v = sA - sB with eq 13.

    eq 13 reads v (u - y) = sqrt(3) x u with u = sA + sB, so v(u) = sqrt(3) x u / (u - y);
    F(u) is eq 17 with sA = (u + v)/2, sB = (u - v)/2. Returns F/F'. Branch-free, so
    three scissors interleave; a bad iterate gives NaN, caught afterwards.
    """
    k3 = SQ3 * x
    iden = 1.0 / (u - y)
    v = k3 * u * iden
    dv = -k3 * y * iden * iden
    sA = 0.5 * (u + v)
    sB = 0.5 * (u - v)
    dsA = 0.5 * (1.0 + dv)
    dsB = 0.5 * (1.0 - dv)
    F = c0 - sA * sA + sA * (k3 + y) + c * (sA * sA + sA * sB + sB * sB)
    dF = (-2.0 * sA + k3 + y) * dsA + c * ((2.0 * sA + sB) * dsA + (sA + 2.0 * sB) * dsB)
    return F / dF


NEWTON_FIXED = 4
"""Newton steps taken in lockstep by all scissors of a block before each finishes on its own."""
NEWTON_TOL = 1e-10
"""A scissor's Newton stops after a step below this (m); quadratic convergence leaves ~1e-19 m."""
INVERSE_BLOCK = 4
"""Poses solved together: 3 x 4 independent Newton iterations overlap in the CPU's pipelines."""


@njit(cache=True, inline="always")
def _scissors_inverse(Lc, m, prm, U, S):
    """Slides of m scissors from their apexes in local coordinates (rows of Lc): eq 13 and 17.

    Fixed branch-free Newton steps for all m at once, then each finishes alone.
    Row j belongs to scissor j % 3. Writes sA, sB into U[j], S[j]; a scissor
    without a real solution gets NaN.
    """
    for j in range(m):
        s = _P_SC + _NS * (j % 3)
        L2 = prm[s + _S_L] * prm[s + _S_L]
        U[j] = _newton_start(Lc[j, 1], L2 - (Lc[j, 0] ** 2 + Lc[j, 1] ** 2 + Lc[j, 2] ** 2), prm[s + _S_C])
    for _ in range(NEWTON_FIXED):
        for j in range(m):
            s = _P_SC + _NS * (j % 3)
            L2 = prm[s + _S_L] * prm[s + _S_L]
            st = _newton_step(U[j], Lc[j, 0], Lc[j, 1], L2 - (Lc[j, 0] ** 2 + Lc[j, 1] ** 2 + Lc[j, 2] ** 2),
                              prm[s + _S_C])
            U[j] -= st
            S[j] = st
    for j in range(m):
        s = _P_SC + _NS * (j % 3)
        c = prm[s + _S_C]
        x, y = Lc[j, 0], Lc[j, 1]
        c0 = prm[s + _S_L] ** 2 - (x * x + y * y + Lc[j, 2] ** 2)
        n = NEWTON_FIXED
        while abs(S[j]) > NEWTON_TOL and n < INVERSE_MAX_ITER:
            S[j] = _newton_step(U[j], x, y, c0, c)
            U[j] -= S[j]
            n += 1
        u = U[j]
        # Only the branch u > y of v(u) is the scissor; NaN or no convergence: no real solution.
        if abs(S[j]) <= NEWTON_TOL and u - y > 0.0:
            v = SQ3 * x * u / (u - y)
            U[j] = 0.5 * (u + v)
            S[j] = 0.5 * (u - v)
        else:
            U[j] = math.nan
            S[j] = math.nan


@njit(cache=True)
def _alpha(sA, sB, prm, i):
    """Scissor i's angle alpha from its slides: w^2 = sA^2 + sA sB + sB^2 (eq 11), w = 2 l0 cos(alpha) (eq 5)."""
    w = math.sqrt(sA * sA + sA * sB + sB * sB)
    ca = w / (2.0 * prm[_P_SC + _NS * i + _S_L0])
    if ca > 1.0:
        return math.nan
    return math.acos(ca)


@njit(cache=True, inline="always")
def _check_slides(sA, sB, prm, i):
    """Workspace check of one scissor's slides: alpha hard stops, then slide travel. Returns (code, value).

    The alpha stops are tested on w (eq 5, 11), which falls as alpha rises; acos only for the message.
    """
    sc = i + 1
    w = math.sqrt(sA * sA + sA * sB + sB * sB)
    s = _P_SC + _NS * i
    if not (prm[s + _S_WMIN] <= w <= prm[s + _S_WMAX]):  # inside: alpha is within its stops
        al = _alpha(sA, sB, prm, i)
        if not (al == al):
            return 10 * NO_SOLUTION + sc, w
        if al < prm[_P_AMIN] - LIMIT_TOL:
            return 10 * ALPHA_LOW + sc, al
        if al > prm[_P_AMAX] + LIMIT_TOL:
            return 10 * ALPHA_HIGH + sc, al
    if sA < prm[_P_SMIN] - LIMIT_TOL:
        return 10 * SA_LOW + sc, sA
    if sA > prm[_P_SMAX] + LIMIT_TOL:
        return 10 * SA_HIGH + sc, sA
    if sB < prm[_P_SMIN] - LIMIT_TOL:
        return 10 * SB_LOW + sc, sB
    if sB > prm[_P_SMAX] + LIMIT_TOL:
        return 10 * SB_HIGH + sc, sB
    return 0, 0.0


@njit(cache=True)
def _nonfinite(v):
    """Index of the first non-finite entry of v (6,), or -1."""
    # x * 0 is 0 for finite x and NaN otherwise: one branch for the common case.
    t = 0.0
    for k in range(6):
        t += v[k] * 0.0
    if t == 0.0:
        return -1
    for k in range(6):
        if not math.isfinite(v[k]):
            return k
    return -1


@njit(cache=True, inline="always")
def _inverse_block(P, n0, nb, prm, Q, codes, vals, R, C, Lc, U, S):
    """q = Q[n] from pose P[n] for n in n0 .. n0+nb-1, with the workspace check into codes, vals.

    Leaves the apexes' local coordinates in Lc (3 nb, 3). Scratch R (3, 3), C (3,),
    U, S (3 nb,).
    """
    for b in range(nb):
        p = P[n0 + b]
        k = _nonfinite(p)
        if k >= 0:
            codes[n0 + b], vals[n0 + b] = 10 * NONFINITE, float(k)
            for i in range(3):  # a harmless apex keeps the block's lockstep finite
                Lc[3 * b + i, 0], Lc[3 * b + i, 1], Lc[3 * b + i, 2] = 0.0, 0.0, 0.0
            continue
        codes[n0 + b], vals[n0 + b] = 0, 0.0
        _rot(p[3], p[4], p[5], R)
        for i in range(3):
            _plate_point(p, R, prm, i, False, C)  # eq 4
            Lc[3 * b + i, 0], Lc[3 * b + i, 1], Lc[3 * b + i, 2] = _to_local(C, prm, i)
    _scissors_inverse(Lc, 3 * nb, prm, U, S)
    for b in range(nb):
        n = n0 + b
        if codes[n] != 0:
            continue
        for i in range(3):
            j = 3 * b + i
            if not (U[j] == U[j]):
                codes[n], vals[n] = 10 * NO_SOLUTION + i + 1, Lc[j, 2]
                break
            code, val = _check_slides(U[j], S[j], prm, i)
            if code != 0:
                codes[n], vals[n] = code, val
                break
            Q[n, 2 * i] = U[j]
            Q[n, 2 * i + 1] = S[j]


@njit(cache=True)
def _inverse_jacobian_pose(P, n, prm, J, Q, codes, vals, R, dR, C, Lc, U, S, Gs, GX, JC):
    """J_I = dq/dp (6, 6) at pose P[n] (eq 19-25) by implicit differentiation of eq 13 and 17."""
    _inverse_block(P, n, 1, prm, Q, codes, vals, R, C, Lc, U, S)
    if codes[n] != 0:
        return
    p = P[n]
    q = Q[n]
    _rot_derivs(p[3], p[4], p[5], dR)
    for i in range(3):
        _constraint_partials(q[2 * i], q[2 * i + 1], Lc[i, 0], Lc[i, 1], Lc[i, 2], prm, i, Gs, GX)
        # Scissor Jacobian in local coordinates, J_S = -Gs^-1 GX (eq 23-25).
        det = Gs[0, 0] * Gs[1, 1] - Gs[0, 1] * Gs[1, 0]
        inv = ((Gs[1, 1] / det, -Gs[0, 1] / det), (-Gs[1, 0] / det, Gs[0, 0] / det))
        _plate_point_jac(R, dR, prm, i, False, JC)  # apex i's block of J_C (eq 20)
        for r in range(2):
            ja = -(inv[r][0] * GX[0, 0] + inv[r][1] * GX[1, 0])
            jb = -(inv[r][0] * GX[0, 1] + inv[r][1] * GX[1, 1])
            jc = -(inv[r][0] * GX[0, 2] + inv[r][1] * GX[1, 2])
            # Local -> base: d(local)/dC has rows x_i, u_i, z_i.
            s = _P_SC + _NS * i
            bx = ja * prm[s + _S_XX] + jb * prm[s + _S_UX] + jc * prm[s + _S_ZX]
            by = ja * prm[s + _S_XY] + jb * prm[s + _S_UY] + jc * prm[s + _S_ZY]
            bz = ja * prm[s + _S_XZ] + jb * prm[s + _S_UZ] + jc * prm[s + _S_ZZ]
            for col in range(6):  # eq 22: J_I = J_S J_C
                J[n, 2 * i + r, col] = bx * JC[0, col] + by * JC[1, col] + bz * JC[2, col]


@njit(cache=True)
def _forward_residual(p, qv, prm, res, R, C):
    """Residuals of eq 13 and 17 for all three scissors at pose p and slides qv; returns their norm."""
    _rot(p[3], p[4], p[5], R)
    s = 0.0
    for i in range(3):
        _plate_point(p, R, prm, i, False, C)
        x, y, z = _to_local(C, prm, i)
        G1, G2 = _constraints(qv[2 * i], qv[2 * i + 1], x, y, z, prm, i)
        res[2 * i] = G1
        res[2 * i + 1] = G2
        s += G1 * G1 + G2 * G2
    return math.sqrt(s)


@njit(cache=True)
def _solve6(A, b, x):
    """Solve A x = b (6x6) by Gaussian elimination with partial pivoting; A and b are overwritten."""
    n = 6
    for k in range(n):
        piv = k
        big = abs(A[k, k])
        for r in range(k + 1, n):
            if abs(A[r, k]) > big:
                big = abs(A[r, k])
                piv = r
        if big == 0.0:
            return False
        if piv != k:
            for c in range(n):
                A[k, c], A[piv, c] = A[piv, c], A[k, c]
            b[k], b[piv] = b[piv], b[k]
        for r in range(k + 1, n):
            f = A[r, k] / A[k, k]
            if f != 0.0:
                for c in range(k, n):
                    A[r, c] -= f * A[k, c]
                b[r] -= f * b[k]
    for k in range(n - 1, -1, -1):
        s = b[k]
        for c in range(k + 1, n):
            s -= A[k, c] * x[c]
        x[k] = s / A[k, k]
    return True


@njit(cache=True)
def _forward_pose(qv, guess, prm, p, scratch6, A, dp, R, dR, C, Gs, GX, JC, ptry):
    """Pose p (6,) from slides qv (6,): damped Newton on the six constraints (eq 13, 17 x 3).

    The Jacobian of the residuals is dG/d(local) d(local)/dC dC/dp, all analytic.
    Returns (code, value): value is the iteration count on success.
    """
    k = _nonfinite(qv)
    if k >= 0:
        return 10 * NONFINITE, float(k)
    for i in range(3):
        code, val = _check_slides(qv[2 * i], qv[2 * i + 1], prm, i)
        if code != 0:
            return code, val
    for j in range(6):
        p[j] = guess[j]
    res = scratch6
    norm = _forward_residual(p, qv, prm, res, R, C)
    for it in range(FORWARD_MAX_ITER):
        _rot_derivs(p[3], p[4], p[5], dR)
        for i in range(3):
            _plate_point(p, R, prm, i, False, C)
            x, y, z = _to_local(C, prm, i)
            _constraint_partials(qv[2 * i], qv[2 * i + 1], x, y, z, prm, i, Gs, GX)
            _plate_point_jac(R, dR, prm, i, False, JC)
            for r in range(2):
                s = _P_SC + _NS * i
                gx = GX[r, 0] * prm[s + _S_XX] + GX[r, 1] * prm[s + _S_UX] + GX[r, 2] * prm[s + _S_ZX]
                gy = GX[r, 0] * prm[s + _S_XY] + GX[r, 1] * prm[s + _S_UY] + GX[r, 2] * prm[s + _S_ZY]
                gz = GX[r, 0] * prm[s + _S_XZ] + GX[r, 1] * prm[s + _S_UZ] + GX[r, 2] * prm[s + _S_ZZ]
                for col in range(6):
                    A[2 * i + r, col] = gx * JC[0, col] + gy * JC[1, col] + gz * JC[2, col]
        for j in range(6):
            res[j] = -res[j]
        if not _solve6(A, res, dp):
            return 10 * NO_CONVERGENCE, float(it)
        step = 1.0
        new = norm
        # Backtracking keeps far starts (collapsed, tilted) from overshooting.
        for _ in range(30):
            for j in range(6):
                ptry[j] = p[j] + step * dp[j]
            new = _forward_residual(ptry, qv, prm, res, R, C)
            if new < norm or step < 1e-6 or new == 0.0:
                break
            step *= 0.5
        big = 0.0
        for j in range(6):
            big = max(big, abs(ptry[j] - p[j]))
            p[j] = ptry[j]
        norm = new
        if not math.isfinite(norm):
            return 10 * NO_CONVERGENCE, float(it)
        if big <= FORWARD_TOL:
            # Converged; the mirror solution below the base (z -> -z in eq 17) is not the robot.
            _rot(p[3], p[4], p[5], R)
            for i in range(3):
                _plate_point(p, R, prm, i, False, C)
                if C[2] <= 0.0:
                    return 10 * BELOW_BASE + i + 1, C[2]
            return 0, float(it + 1)
    return 10 * NO_CONVERGENCE, float(FORWARD_MAX_ITER)


# ---------------------------------------------------------------------------
# Batch kernels (one loop inside numba; serial and parallel variants share the per-pose kernels)
# ---------------------------------------------------------------------------
_CHUNKS = 64  # parallel work items: enough to balance a few cores, few enough to amortise scratch


@njit(cache=True)
def _inverse_range(P, prm, Q, codes, vals, start, stop):
    R = np.empty((3, 3))
    C = np.empty(3)
    Lc = np.empty((3 * INVERSE_BLOCK, 3))
    U = np.empty(3 * INVERSE_BLOCK)
    S = np.empty(3 * INVERSE_BLOCK)
    for n0 in range(start, stop, INVERSE_BLOCK):
        _inverse_block(P, n0, min(INVERSE_BLOCK, stop - n0), prm, Q, codes, vals, R, C, Lc, U, S)


@njit(cache=True)
def _inverse_batch(P, prm, Q, codes, vals):
    _inverse_range(P, prm, Q, codes, vals, 0, P.shape[0])


@njit(cache=True, parallel=True)
def _inverse_batch_par(P, prm, Q, codes, vals):
    N = P.shape[0]
    chunk = (N + _CHUNKS - 1) // _CHUNKS
    for t in prange(_CHUNKS):
        _inverse_range(P, prm, Q, codes, vals, min(N, t * chunk), min(N, (t + 1) * chunk))


@njit(cache=True)
def _jacobian_batch(P, prm, J, codes, vals):
    Q = np.empty((P.shape[0], 6))
    R = np.empty((3, 3))
    dR = np.empty((3, 3, 3))
    C = np.empty(3)
    Lc = np.empty((3, 3))
    U = np.empty(3)
    S = np.empty(3)
    Gs = np.empty((2, 2))
    GX = np.empty((2, 3))
    JC = np.empty((3, 6))
    for n in range(P.shape[0]):
        _inverse_jacobian_pose(P, n, prm, J, Q, codes, vals, R, dR, C, Lc, U, S, Gs, GX, JC)


@njit(cache=True)
def _forward_range(Qb, G, prm, P, codes, vals, start, stop):
    res = np.empty(6)
    A = np.empty((6, 6))
    dp = np.empty(6)
    R = np.empty((3, 3))
    dR = np.empty((3, 3, 3))
    C = np.empty(3)
    Gs = np.empty((2, 2))
    GX = np.empty((2, 3))
    JC = np.empty((3, 6))
    ptry = np.empty(6)
    for n in range(start, stop):
        codes[n], vals[n] = _forward_pose(Qb[n], G[n], prm, P[n], res, A, dp, R, dR, C, Gs, GX, JC, ptry)


@njit(cache=True)
def _forward_batch(Qb, G, prm, P, codes, vals):
    _forward_range(Qb, G, prm, P, codes, vals, 0, Qb.shape[0])


@njit(cache=True, parallel=True)
def _forward_batch_par(Qb, G, prm, P, codes, vals):
    N = Qb.shape[0]
    chunk = (N + _CHUNKS - 1) // _CHUNKS
    for t in prange(_CHUNKS):
        _forward_range(Qb, G, prm, P, codes, vals, min(N, t * chunk), min(N, (t + 1) * chunk))


@njit(cache=True)
def _points_batch(P, prm, with_marker, out):
    R = np.empty((3, 3))
    for n in range(P.shape[0]):
        _rot(P[n, 3], P[n, 4], P[n, 5], R)
        for i in range(3):
            _plate_point(P[n], R, prm, i, with_marker, out[n, i])


@njit(cache=True)
def _points_jac_batch(P, prm, with_marker, out):
    R = np.empty((3, 3))
    dR = np.empty((3, 3, 3))
    for n in range(P.shape[0]):
        _rot(P[n, 3], P[n, 4], P[n, 5], R)
        _rot_derivs(P[n, 3], P[n, 4], P[n, 5], dR)
        for i in range(3):
            _plate_point_jac(R, dR, prm, i, with_marker, out[n, 3 * i:3 * i + 3])


@njit(cache=True)
def _check_q_batch(Qb, prm, codes, vals):
    for n in range(Qb.shape[0]):
        k = _nonfinite(Qb[n])
        if k >= 0:
            codes[n], vals[n] = 10 * NONFINITE, float(k)
            continue
        codes[n], vals[n] = 0, 0.0
        for i in range(3):
            c, v = _check_slides(Qb[n, 2 * i], Qb[n, 2 * i + 1], prm, i)
            if c != 0:
                codes[n], vals[n] = c, v
                break


@njit(cache=True)
def _alpha_batch(Qb, prm, out):
    for n in range(Qb.shape[0]):
        for i in range(3):
            out[n, i] = _alpha(Qb[n, 2 * i], Qb[n, 2 * i + 1], prm, i)


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------
_POSE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")
_Q_NAMES = ("sA1", "sB1", "sA2", "sB2", "sA3", "sB3")


def _flat(a, what: str):
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 6:
        raise ValueError(f"{what} must have shape (..., 6), got {arr.shape}")
    shape = arr.shape[:-1]
    return np.ascontiguousarray(arr.reshape(-1, 6)), shape


def _raise_first(codes, vals, flat, shape, what, geom):
    bad = np.flatnonzero(codes)
    if bad.size == 0:
        return
    n = int(bad[0])
    index = tuple(int(k) for k in np.unravel_index(n, shape)) if shape else None
    where = f" (batch index {index})" if index is not None else ""
    code, val = int(codes[n]), float(vals[n])
    kind, sc = divmod(code, 10)
    names = _POSE_NAMES if what == "pose" else _Q_NAMES
    if kind == NONFINITE:
        k = int(val)
        raise WorkspaceError(f"{what}{where}: {names[k]} = {flat[n, k]} is not finite",
                             None, "finite", float(flat[n, k]), index)
    sct = f"scissor {sc}" if sc else what
    if kind == NO_SOLUTION:
        raise WorkspaceError(f"{what}{where}: {sct} has no real solution of eq 13 and 17 "
                             f"(apex out of reach, local z = {val:.6g} m)", sc, "solution", val, index)
    if kind in (ALPHA_LOW, ALPHA_HIGH):
        lim, lv = ("alpha_min", geom.alpha_min) if kind == ALPHA_LOW else ("alpha_max", geom.alpha_max)
        side = "below its lower" if kind == ALPHA_LOW else "beyond its upper"
        raise WorkspaceError(f"{what}{where}: {sct} alpha = {math.degrees(val):.4f} deg is {side} hard stop "
                             f"{lim} = {math.degrees(lv):.4f} deg", sc, lim, val, index)
    if kind in (SA_LOW, SA_HIGH, SB_LOW, SB_HIGH):
        slide = ("sA" if kind in (SA_LOW, SA_HIGH) else "sB") + str(sc)
        low = kind in (SA_LOW, SB_LOW)
        lim, lv = ("slide_min", geom.slide_min) if low else ("slide_max", geom.slide_max)
        side = "below its lower" if low else "beyond its upper"
        raise WorkspaceError(f"{what}{where}: {sct} slide {slide} = {val * 1e3:.6f} mm is {side} travel limit "
                             f"{lim} = {lv * 1e3:.6f} mm", sc, lim, val, index)
    if kind == BELOW_BASE:
        raise WorkspaceError(f"{what}{where}: the only pose found puts {sct} apex below the base "
                             f"(z = {val:.6g} m)", sc, "base", val, index)
    raise WorkspaceError(f"{what}{where}: no pose satisfies these slides (forward Newton did not "
                         f"converge in {int(val)} iterations)", None, "convergence", val, index)


def apexes(p, geom: Geometry) -> np.ndarray:
    """Apex ball-joint centres C1, C2, C3 in the base frame (eq 4).

    Parameters
    ----------
    p : array_like, shape (..., 6)
        Pose, m and rad.
    geom : Geometry

    Returns
    -------
    C : ndarray, shape (..., 3, 3)
        ``C[..., i, :]`` is apex i+1 (m, base frame).
    """
    P, shape = _flat(p, "pose")
    out = np.empty((P.shape[0], 3, 3))
    _points_batch(P, _params(geom), False, out)
    return out.reshape(shape + (3, 3))


def markers(p, geom: Geometry) -> np.ndarray:
    """Marker positions in the base frame: apex i plus R @ marker_offsets_plate[i].

    Returns
    -------
    M : ndarray, shape (..., 3, 3)
        ``M[..., i, :]`` is marker i+1 (m, base frame).
    """
    P, shape = _flat(p, "pose")
    out = np.empty((P.shape[0], 3, 3))
    _points_batch(P, _params(geom), True, out)
    return out.reshape(shape + (3, 3))


def markers_jacobian(p, geom: Geometry) -> np.ndarray:
    """d markers / dp: the 9x6 Jacobian of the stacked marker positions (eq 20 with marker offsets).

    Returns
    -------
    H : ndarray, shape (..., 9, 6)
        Rows (m1x, m1y, m1z, m2x, ...), columns (x, y, z, roll, pitch, yaw); m/m and m/rad.
    """
    P, shape = _flat(p, "pose")
    out = np.empty((P.shape[0], 9, 6))
    _points_jac_batch(P, _params(geom), True, out)
    return out.reshape(shape + (9, 6))


def _run_inverse(P, prm):
    N = P.shape[0]
    Q = np.empty((N, 6))
    codes = np.empty(N, dtype=np.int64)
    vals = np.empty(N)
    if N >= PARALLEL_MIN_BATCH:
        with _PARALLEL_LOCK:
            _inverse_batch_par(P, prm, Q, codes, vals)
    else:
        _inverse_batch(P, prm, Q, codes, vals)
    return Q, codes, vals


def inverse(p, geom: Geometry) -> np.ndarray:
    """Slide displacements from the pose: eq 4, then eq 13 and 17 solved exactly per scissor.

    Parameters
    ----------
    p : array_like, shape (..., 6)
        Pose (x, y, z, roll, pitch, yaw), m and rad, base frame.
    geom : Geometry

    Returns
    -------
    q : ndarray, shape (..., 6)
        (sA1, sB1, sA2, sB2, sA3, sB3), m.

    Raises
    ------
    WorkspaceError
        If any pose is not finite, has no real solution, or needs an alpha beyond
        the hard stops or a slide beyond its travel (the first offending pose).
    """
    P, shape = _flat(p, "pose")
    Q, codes, vals = _run_inverse(P, _params(geom))
    _raise_first(codes, vals, P, shape, "pose", geom)
    return Q.reshape(shape + (6,))


def reachable(p, geom: Geometry) -> np.ndarray:
    """True where the pose passes the workspace check of :func:`inverse` (no exception).

    Returns
    -------
    ok : ndarray of bool, shape (...)
    """
    P, shape = _flat(p, "pose")
    _, codes, _ = _run_inverse(P, _params(geom))
    return (codes == 0).reshape(shape)


def check_pose(p, geom: Geometry) -> None:
    """Raise :class:`WorkspaceError` unless every pose of the batch is reachable."""
    inverse(p, geom)


def inverse_jacobian(p, geom: Geometry) -> np.ndarray:
    """The inverse Jacobian J_I = dq/dp (eq 19-25), analytic, by implicit differentiation.

    Per scissor, differentiating eq 13 and 17 gives Gs ds + GX dX = 0, so
    J_S = -Gs^-1 GX (eq 23-25); with J_C = dC/dp from eq 1 and 4,
    J_I = J_S J_C (eq 22).

    Parameters
    ----------
    p : array_like, shape (..., 6)
        Pose, m and rad.

    Returns
    -------
    J : ndarray, shape (..., 6, 6)
        Rows q (sA1..sB3), columns (x, y, z, roll, pitch, yaw); m/m and m/rad.

    Raises
    ------
    WorkspaceError
        As :func:`inverse`.
    """
    P, shape = _flat(p, "pose")
    N = P.shape[0]
    J = np.empty((N, 6, 6))
    codes = np.empty(N, dtype=np.int64)
    vals = np.empty(N)
    _jacobian_batch(P, _params(geom), J, codes, vals)
    _raise_first(codes, vals, P, shape, "pose", geom)
    return J.reshape(shape + (6, 6))


def gear_ratios(p, geom: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """Spatial gear ratios (eq 18, 31-32): reciprocals of the singular values of J_t and J_r.

    Returns
    -------
    gamma_t : ndarray, shape (..., 3)
        Translational ratios |dX|/|dq| (m/m), ascending.
    gamma_r : ndarray, shape (..., 3)
        Rotational ratios |dTheta|/|dq| (rad/m), ascending.
    """
    J = inverse_jacobian(p, geom)
    st = np.linalg.svd(J[..., :, :3], compute_uv=False)
    sr = np.linalg.svd(J[..., :, 3:], compute_uv=False)
    # svd sorts singular values descending, so their reciprocals come out ascending.
    return 1.0 / st, 1.0 / sr


def check_q(q, geom: Geometry) -> None:
    """Raise :class:`WorkspaceError` if any slide vector is not finite, outside the slide
    travel, or puts a scissor's alpha beyond its hard stops (eq 5, 11).

    Parameters
    ----------
    q : array_like, shape (..., 6)
        (sA1, sB1, sA2, sB2, sA3, sB3), m.
    """
    Qb, shape = _flat(q, "q")
    N = Qb.shape[0]
    codes = np.empty(N, dtype=np.int64)
    vals = np.empty(N)
    _check_q_batch(Qb, _params(geom), codes, vals)
    _raise_first(codes, vals, Qb, shape, "q", geom)


def alphas(q, geom: Geometry) -> np.ndarray:
    """Scissor angles alpha_i from the slides (eq 5, 11), rad, shape (..., 3); NaN if w > 2 l0."""
    Qb, shape = _flat(q, "q")
    out = np.empty((Qb.shape[0], 3))
    _alpha_batch(Qb, _params(geom), out)
    return out.reshape(shape + (3,))


def forward(q, geom: Geometry, guess=None) -> np.ndarray:
    """Pose from the slides: Newton on the six constraints (eq 13 and 17 for each scissor).

    The analytic Jacobian of the constraints with respect to p is used, with a
    backtracking step, from the centre pose (or ``guess``), to 1e-12 m.

    Parameters
    ----------
    q : array_like, shape (..., 6)
        Slides, m.
    guess : array_like, shape (..., 6) or (6,), optional
        Starting pose(s); default the centre pose (docs/kinematics.md, "Reference geometry").

    Returns
    -------
    p : ndarray, shape (..., 6)
        Pose (x, y, z, roll, pitch, yaw), m and rad.

    Raises
    ------
    WorkspaceError
        If q is not finite, outside slide travel or alpha hard stops, or no pose fits it.
    """
    Qb, shape = _flat(q, "q")
    N = Qb.shape[0]
    if guess is None:
        G = np.broadcast_to(np.asarray(CENTRE_POSE, dtype=np.float64), (N, 6))
    else:
        g = np.asarray(guess, dtype=np.float64)
        if g.shape[-1:] != (6,):
            raise ValueError(f"guess must have shape (..., 6), got {g.shape}")
        if not np.all(np.isfinite(g)):
            raise WorkspaceError("guess is not finite", None, "finite", float("nan"))
        G = np.broadcast_to(g, shape + (6,)).reshape(N, 6)
    G = np.ascontiguousarray(G)
    P = np.empty((N, 6))
    codes = np.empty(N, dtype=np.int64)
    vals = np.empty(N)
    prm = _params(geom)
    if N >= FORWARD_PARALLEL_MIN_BATCH:
        with _PARALLEL_LOCK:
            _forward_batch_par(Qb, G, prm, P, codes, vals)
    else:
        _forward_batch(Qb, G, prm, P, codes, vals)
    _raise_first(codes, vals, Qb, shape, "q", geom)
    return P.reshape(shape + (6,))


def warmup(geom: Geometry | None = None, parallel: bool = False) -> None:
    """Load (or compile, on a fresh checkout) every kernel now, so a control loop's first cycle is fast.

    Kernels are cached on disk (numba ``cache=True``); a fresh checkout compiles them
    once, in about 10-20 s. ``parallel`` also loads the multi-core batch kernels.
    """
    geom = Geometry.reference() if geom is None else geom
    p = np.asarray(CENTRE_POSE)
    q = inverse(p, geom)
    inverse_jacobian(p, geom)
    forward(q, geom)
    check_q(q, geom)
    alphas(q, geom)
    markers(p, geom)
    markers_jacobian(p, geom)
    apexes(p, geom)
    if parallel:
        inverse(np.broadcast_to(p, (PARALLEL_MIN_BATCH, 6)), geom)
        forward(np.broadcast_to(q, (FORWARD_PARALLEL_MIN_BATCH, 6)), geom)
