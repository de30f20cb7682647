"""Calibration: the robot's geometry and the Motive->base registration from static poses.

:func:`fit` takes :class:`~tse_fb.calibration_log.CalibrationSamples` (per static pose the averaged
encoder slides and the three markers as Motive saw them) and fits, jointly by
robust nonlinear least squares, the registration (6), each scissor's L, l0,
slide intersection, slide yaw and apex (:class:`tse_fb.geometry.ScissorErrors`),
the marker offsets, and per actuator a lead scale and a zero offset. The
model of a pose is ``markers(forward(q_true))`` with ``q_true = q + k (q - q_c) + z``
(eq 13, 17 and 4); the residual is the registered Motive marker minus it, base frame.

Parameters the data cannot determine are found from the SVD of the
column-scaled Jacobian and held at nominal, one at a time (see
:func:`fit`); the base and plate frames' own freedom (a gauge, not a robot
property) is held the same way and then fixed by convention: the base origin
at the mean slide intersection offset, its x axis by the mean slide yaw, the
plate frame on the apex triangle. Every 5th pose is held out as validation.
With a :class:`~tse_fb.mocap_error.MocapError` (``[mocap.error]``) the residuals
are weighed by the mocap's smooth error (generalised least squares).
The derivation and the rules are in docs/calibration.md.
"""
from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import math
from pathlib import Path

import numpy as np

from . import kinematics
from .config import ConfigError
from .frames import RigidTransform, pose_from_markers
from .calibration_log import CalibrationSamples
from .geometry import Actuators, Geometry, ScissorErrors
from .mocap_error import MocapError

MIN_POSES = 12
"""Fewest valid static poses a calibration accepts (fit set; the validation set comes on top)."""
VALIDATION_EVERY = 5
"""Every this many-th pose (1-based 5, 10, ...) is held out of the fit as validation."""
MIN_SINGULAR_RATIO = 1e-4
"""A direction of the column-scaled Jacobian with singular value below this times the largest is undetermined."""
OUTLIER_SIGMAS = 5.0
"""A pose whose largest marker residual exceeds this many robust sigmas is reported as an outlier."""
TR_SOLVER = "exact"
"""least_squares' trust-region solver (a dense SVD per step, run single-threaded: see _one_blas_thread)."""
MAX_NFEV = 60
"""Iterations of each least-squares solve (plain from the nominal, then twice Cauchy), each with a
forward-difference Jacobian over the batch."""
GAUGE_HELD = ("scissor1.base_offset_x", "scissor1.base_offset_y", "scissor1.base_offset_z", "scissor1.slide_yaw",
              "scissor1.apex_x", "scissor1.apex_y", "scissor1.apex_z", "scissor2.apex_y", "scissor2.apex_z",
              "scissor3.apex_z")
"""Held while fitting: they fix the base frame (translation, yaw) and the plate frame (6), which the markers cannot."""
SLIDE_SLACK_M = 0.005
"""The fit's model accepts slides this far beyond the nominal travel (lead and zero errors move them)."""
NOISE_FLOOR_M = 5e-6
"""Smallest per-coordinate noise the robust loss's scale assumes (m): averaged frames are never better."""


class CalibrationError(ConfigError):
    """Input that cannot give a calibration (too few poses, too little excitation, unreadable)."""


# --- the parameter vector ------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Param:
    name: str
    unit: str      # of the value in calibration.json
    scale: float   # SI per unit
    rank: int      # hold preference when undetermined: higher is held first (registration 0: last)
    gauge: str = ""  # "base" / "plate": part of a frame's own freedom, fixed by convention


def parameters() -> list[Param]:
    """Every parameter the fit can free, in vector order (deviations from the nominal, SI)."""
    out = [Param(f"registration.r{a}", "mrad", 1e-3, 0) for a in "xyz"]
    out += [Param(f"registration.t{a}", "mm", 1e-3, 0) for a in "xyz"]
    for i in (1, 2, 3):
        out += [Param(f"scissor{i}.L", "mm", 1e-3, 1), Param(f"scissor{i}.l0", "mm", 1e-3, 2)]
        out += [Param(f"scissor{i}.base_offset_{a}", "mm", 1e-3, 4 if a == "z" else 3, "base") for a in "xyz"]
        out += [Param(f"scissor{i}.slide_yaw", "mrad", 1e-3, 4, "base")]
        out += [Param(f"scissor{i}.apex_{a}", "mm", 1e-3, 5, "plate") for a in "xyz"]
    for i in (1, 2, 3):
        out += [Param(f"marker{i}.{a}", "mm", 1e-3, 2, "plate") for a in "xyz"]
    out += [Param(f"lead_scale.{s}", "1e-3", 1e-3, 1) for s in kinematics._Q_NAMES]
    out += [Param(f"zero_offset.{s}", "mm", 1e-3, 1) for s in kinematics._Q_NAMES]
    return out


_NP = len(parameters())
_REG = slice(0, 6)
_SC = slice(6, 33)      # 9 per scissor: L, l0, base xyz, yaw, apex xyz
_MK = slice(33, 42)
_LEAD = slice(42, 48)
_ZERO = slice(48, 54)


def _rotvec_matrix(r) -> np.ndarray:
    """Rotation matrix of a rotation vector (rad), Rodrigues."""
    th = float(np.linalg.norm(r))
    K = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]], dtype=float)
    if th < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th ** 2 * K @ K


def _matrix_rotvec(R) -> np.ndarray:
    c = max(-1.0, min(1.0, (np.trace(R) - 1) / 2))
    th = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w / 2 if th < 1e-9 else w * th / (2 * math.sin(th))


class Model:
    """The parameter vector x (deviations, SI) -> registration, geometry and predicted markers."""

    def __init__(self, geom: Geometry, mocap2base: RigidTransform, q_centre: np.ndarray):
        self.geom = geom
        # the robot stood at every sample: the fit's model does not refuse a pose for the nominal limits
        self._wide = dataclasses.replace(geom, slide_min=geom.slide_min - SLIDE_SLACK_M,
                                         slide_max=geom.slide_max + SLIDE_SLACK_M,
                                         alpha_min=math.radians(1.0), alpha_max=math.radians(89.0))
        self.m2b = mocap2base
        self.q_c = np.asarray(q_centre, dtype=float)
        e = geom.scissors
        self.x0 = np.zeros(_NP)  # the nominal's own per-scissor values enter as the starting deviations
        sc = np.zeros((3, 9))
        sc[:, 0], sc[:, 1] = e.L_m, e.l0_m
        sc[:, 2:5], sc[:, 5], sc[:, 6:9] = e.base_offset_m, e.slide_yaw_rad, e.apex_offset_plate_m
        self.x0[_SC] = sc.reshape(-1)
        self.x0[_MK] = np.asarray(geom.marker_offsets_plate, float).reshape(-1)

    def registration(self, x) -> RigidTransform:
        R = _rotvec_matrix(x[0:3]) @ self.m2b.R
        t = self.m2b.t + x[3:6]
        return RigidTransform(tuple(map(tuple, R.tolist())), tuple(t.tolist()))

    def geometry(self, x, actuators: bool = False, wide: bool = False) -> Geometry:
        sc = np.asarray(x[_SC], dtype=float).reshape(3, 9).tolist()  # plain floats, as TOML writes them
        col = lambda j: tuple(r[j] for r in sc)  # noqa: E731
        err = ScissorErrors(L_m=col(0), l0_m=col(1), base_offset_m=tuple(tuple(r[2:5]) for r in sc),
                            slide_yaw_rad=col(5), apex_offset_plate_m=tuple(tuple(r[6:9]) for r in sc),
                            slide_pitch_rad=self.geom.scissors.slide_pitch_rad,  # not fitted: held at nominal
                            slide_roll_rad=self.geom.scissors.slide_roll_rad)
        mk = np.asarray(x[_MK], dtype=float).reshape(3, 3).tolist()
        kw = dict(scissors=err, marker_offsets_plate=tuple(map(tuple, mk)))
        if actuators:
            kw["actuators"] = self.actuators(x)
        return dataclasses.replace(self._wide if wide else self.geom, **kw)

    def q_true(self, x, q) -> np.ndarray:
        return q + x[_LEAD] * (q - self.q_c) + x[_ZERO]

    def actuators(self, x) -> Actuators:
        """The drives' mapping that makes the encoder read the calibrated slide: s = (1 + k) s_enc + b."""
        a = self.geom.actuators
        k, b = x[_LEAD], x[_ZERO] - x[_LEAD] * self.q_c
        cpm = np.asarray(a.counts_per_m) / (1 + k)
        zero = np.asarray(a.zero_counts) - np.asarray(a.direction) * cpm * b
        return dataclasses.replace(a, counts_per_m=tuple(cpm.tolist()),
                                   zero_counts=tuple(int(v) for v in np.round(zero)))

    def predict(self, x, q, guess=None) -> tuple[np.ndarray, np.ndarray]:
        """Model markers (n, 3, 3) in the base frame and the poses (n, 6) for the encoder slides q."""
        g = self.geometry(x, wide=True)
        p = kinematics.forward(self.q_true(x, q), g, guess=guess)
        return kinematics.markers(p, g), p

    def observed(self, x, markers_motive) -> np.ndarray:
        reg = self.registration(x)
        return markers_motive @ reg.R.T + reg.t


# --- the fit ---------------------------------------------------------------------------------------

@contextlib.contextmanager
def _one_blas_thread():
    """OpenBLAS on one thread (this thread) for the duration: the fit's matrices are small (~1000 x 50),
    and on a loaded machine BLAS threads waiting for cores made each SVD 50x slower (0.45 s, measured)."""
    libs = []
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "openblas" in line.split()[-1] and ".so" in line}
        for path in paths:
            try:
                fn = ctypes.CDLL(path).openblas_set_num_threads_local
            except (OSError, AttributeError):
                continue
            fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
            libs.append((fn, fn(1)))
    except OSError:
        pass
    try:
        yield
    finally:
        for fn, old in libs:
            fn(old)


@dataclasses.dataclass
class Calibration:
    """What :func:`fit` found; SI values, deviations from the nominal in ``x``."""

    model: Model
    x: np.ndarray
    sigma: np.ndarray                 # per parameter (NaN where held)
    free: np.ndarray                  # bool per parameter
    held: dict[str, str]              # name -> why
    gauge_held: list[str]
    condition: float
    fit_rms_m: float
    fit_max_m: float
    val_rms_m: float
    val_max_m: float
    before_rms_m: float
    residual_fit: np.ndarray          # (n_fit, 3, 3) after
    residual_val: np.ndarray          # (n_val, 3, 3) after
    residual_before: np.ndarray       # (n, 3, 3) nominal model, shipped registration
    fit_idx: np.ndarray
    val_idx: np.ndarray
    outliers: list[int]               # pose indices (of the samples) down-weighted as outliers
    noise_m: float
    nfev: int
    mocap_error: MocapError | None = None  # the measurement model's smooth error (None: white noise only)

    @property
    def registration(self) -> RigidTransform:
        return self.model.registration(self.x)

    @property
    def geometry(self) -> Geometry:
        return self.model.geometry(self.x, actuators=True)


def _residuals(model, x, S_idx, samples, guess):
    try:
        pred, _ = model.predict(x, samples.q_m[S_idx], guess=guess[S_idx])
    except (kinematics.WorkspaceError, ValueError):
        return None
    return (model.observed(x, samples.markers_motive_m[S_idx]) - pred).reshape(len(S_idx), 9)


def _jacobian(fun, x, free, r0, scale):
    """Forward differences over the free parameters, each step a tenth of its unit (scale)."""
    J = np.empty((r0.size, int(free.sum())))
    for j, k in enumerate(np.flatnonzero(free)):
        h = 1e-3 * scale[k]
        xp = x.copy()
        xp[k] += h
        J[:, j] = (fun(xp) - r0) / h
    return J


def _choose_hold(v, names, prm, free_idx):
    """The parameter to hold along a weak direction v (unit vector over the free parameters)."""
    a = np.abs(v)
    cand = np.flatnonzero(a >= 0.2 * a.max())
    best = max(cand, key=lambda j: (prm[free_idx[j]].rank, a[j]))
    return free_idx[best]


def fit(samples: CalibrationSamples, geom: Geometry, free: dict[str, bool] | None = None,
        validation_every: int = VALIDATION_EVERY, mocap_error: MocapError | None = None) -> Calibration:
    """Calibrate from static poses (see the module doc). Raises CalibrationError on input that cannot.

    ``free`` frees (True) or holds (False) parameters by name prefix (``{"lead_scale": False}``).
    """
    with _one_blas_thread():
        return _fit(samples, geom, free, validation_every, mocap_error)


def _fit(samples, geom, free, validation_every, mocap_error=None):
    from scipy.optimize import least_squares

    n = samples.n
    idx = np.arange(n)
    val_idx = idx[(idx + 1) % validation_every == 0] if validation_every else idx[:0]
    fit_idx = np.setdiff1d(idx, val_idx)
    if len(fit_idx) < MIN_POSES:
        raise CalibrationError(f"{samples.source or 'samples'}: {n} valid static poses ({len(fit_idx)} to fit after "
                               f"every {validation_every}th is held out); a calibration needs at least {MIN_POSES} "
                               f"to fit" + _dropped_text(samples))
    prm = parameters()
    names = [p.name for p in prm]
    scale = np.array([p.scale for p in prm])
    model = Model(geom, samples.mocap2base, np.mean(samples.q_m, axis=0))
    x = model.x0.copy()
    isfree = np.ones(_NP, bool)
    for name, on in (free or {}).items():
        isfree[[k for k, nm in enumerate(names) if nm.startswith(name)]] = on

    # a start pose per sample from its markers (registered with the shipped transform)
    try:
        guess = pose_from_markers(model.observed(x, samples.markers_motive_m), geom)
        _, guess = model.predict(x, samples.q_m, guess=guess)
    except kinematics.WorkspaceError as exc:
        raise CalibrationError(f"{samples.source or 'samples'}: the encoder slides of a pose are outside the model's "
                               f"workspace: {exc}") from None
    before = _residuals(model, x, idx, samples, guess).reshape(n, 3, 3)

    noise = max(NOISE_FLOOR_M, float(np.median(samples.marker_std_m / np.sqrt(samples.frame_counts[:, None, None]))))

    # the measurement model: white noise per coordinate, plus (mocap_error) the mocap's smooth bias, whose
    # correlation over the poses the fit then weighs (generalised least squares: residuals whitened by the
    # Cholesky factor of their covariance, scaled back to the noise so the robust loss keeps its meaning)
    whiten = None
    if mocap_error is not None and mocap_error.enabled:
        C = mocap_error.covariance(samples.markers_motive_m[fit_idx], samples.mocap2base.R)
        C[np.diag_indices_from(C)] += noise ** 2
        whiten = np.linalg.cholesky(C / noise ** 2)

    whitening = [whiten is not None]

    def fun_all(xf, rows):
        r = _residuals(model, xf, rows, samples, guess)
        r = np.full(9 * len(rows), 1.0) if r is None else r.reshape(-1)
        if whitening[0] and rows is fit_idx:
            from scipy.linalg import solve_triangular
            r = solve_triangular(whiten, r, lower=True, check_finite=False)
        return r

    held: dict[str, str] = {names[k]: "not freed by the caller" for k in np.flatnonzero(~isfree)}
    for nm in GAUGE_HELD:  # the frames' own freedom: exact symmetries of the cost, fixed by convention later
        if isfree[names.index(nm)]:
            isfree[names.index(nm)] = False
            held[nm] = "gauge"

    def solve(x, isfree):
        fi = np.flatnonzero(isfree)

        def fun(z):
            xf = x.copy()
            xf[fi] = z * scale[fi]
            return fun_all(xf, fit_idx)

        def jac(z):
            xf = x.copy()
            xf[fi] = z * scale[fi]
            return _jacobian(lambda w: fun_all(w, fit_idx), xf, isfree, fun_all(xf, fit_idx), scale) * scale[fi]

        # plain least squares from the nominal (far from the solution every residual is large; unweighted, which
        # converges from there), then twice a loss that stops listening to outliers (Cauchy), scaled by the
        # residuals' robust sigma, never below the noise, in the measurement model's weighting
        whitening[0] = False
        res = least_squares(fun, x[fi] / scale[fi], jac=jac, method="trf", tr_solver=TR_SOLVER,
                            xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=MAX_NFEV)
        evals = res.nfev
        whitening[0] = whiten is not None
        if whitening[0]:
            res = least_squares(fun, res.x, jac=jac, method="trf", tr_solver=TR_SOLVER,
                                xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=MAX_NFEV)
            evals += res.nfev
        for _ in range(2):
            f_scale = 3.0 * max(noise, 1.4826 * float(np.median(np.abs(res.fun))))
            res = least_squares(fun, res.x, jac=jac, loss="cauchy", f_scale=f_scale, method="trf",
                                tr_solver=TR_SOLVER, xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=MAX_NFEV)
            evals += res.nfev
        out = x.copy()
        out[fi] = res.x * scale[fi]
        return out, res.jac / scale[fi], int(evals)

    # fit, then the SVD of the column-scaled Jacobian at the solution (where the residuals are small, so an
    # exact symmetry shows as a zero singular value); hold one parameter per weak direction and fit again
    nfev = 0
    condition = math.inf
    while isfree.any() and not any(nm.startswith("registration.") for nm in held):
        # a held registration parameter ends it (refused below): the poses do not span the workspace
        x, J, k_ev = solve(x, isfree)
        nfev += k_ev
        fi = np.flatnonzero(isfree)
        norms = np.linalg.norm(J, axis=0)
        if (norms <= 1e-12 * norms.max()).any():
            k = fi[np.flatnonzero(norms <= 1e-12 * norms.max())[0]]
            isfree[k] = False
            held[names[k]] = "no effect on any marker"
            continue
        _, s, vt = np.linalg.svd(J / norms, full_matrices=False)
        condition = float(s[0] / s[-1])
        weak = s < MIN_SINGULAR_RATIO * s[0]
        if not weak.any():
            break
        for row, sv in zip(vt[weak][::-1], s[weak][::-1]):
            k = _choose_hold(row, names, prm, fi)
            if not isfree[k]:
                continue
            isfree[k] = False
            partners = [names[fi[j]] for j in np.argsort(-np.abs(row))[:4] if fi[j] != k]
            held[names[k]] = (f"undetermined (singular value {sv / s[0]:.1e} of the largest), traded off against "
                              + ", ".join(partners))
        x[~isfree] = model.x0[~isfree]
    gauge_held = [nm for nm, why in held.items() if why == "gauge"]
    reg_held = [nm for nm in held if nm.startswith("registration.")]
    if reg_held:
        raise CalibrationError(f"{samples.source or 'samples'}: the poses do not determine the registration: "
                               f"{', '.join(reg_held)} ({held[reg_held[0]]}); spread the poses over the workspace "
                               f"(heights, x-y offsets, roll, pitch and yaw)" + _dropped_text(samples))
    fi = np.flatnonzero(isfree)
    x_solved = x
    x = _regauge(model, x)

    r_fit = _residuals(model, x, fit_idx, samples, guess)
    r_val = _residuals(model, x, val_idx, samples, guess) if len(val_idx) else np.zeros((0, 9))
    if r_fit is None or r_val is None:
        raise CalibrationError(f"{samples.source or 'samples'}: the fitted geometry puts a pose outside the "
                               f"workspace; the samples are not of this robot?")
    # outliers: poses whose largest coordinate residual is far beyond the robust sigma
    sig = max(noise, 1.4826 * float(np.median(np.abs(r_fit))))
    out_fit = np.flatnonzero(np.abs(r_fit).max(axis=1) > OUTLIER_SIGMAS * sig)
    inl = np.setdiff1d(np.arange(len(fit_idx)), out_fit)
    # sigmas from the inliers' residual variance and (J'J)^-1, in the gauge the fit held
    if whiten is None:
        Jn = J[np.repeat(inl * 9, 9) + np.tile(np.arange(9), len(inl))]
        dof = max(1, Jn.shape[0] - len(fi))
        s2 = float(np.sum(r_fit[inl] ** 2)) / dof
    else:  # whitened rows mix the poses: all of them, the variance of the whitened residual
        Jn = J
        dof = max(1, Jn.shape[0] - len(fi))
        s2 = float(np.sum(fun_all(x_solved, fit_idx) ** 2)) / dof
    cov = s2 * np.linalg.pinv(Jn.T @ Jn)
    sigma = np.full(_NP, np.nan)
    sigma[fi] = np.sqrt(np.clip(np.diag(cov), 0, None))
    del x_solved
    flat = lambda a: np.linalg.norm(a.reshape(-1, 3), axis=1)  # noqa: E731 (per-marker distance)
    return Calibration(
        model=model, x=x, sigma=sigma, free=isfree, held=held, gauge_held=gauge_held, condition=condition,
        fit_rms_m=float(np.sqrt(np.mean(flat(r_fit[inl]) ** 2))), fit_max_m=float(flat(r_fit).max()),
        val_rms_m=float(np.sqrt(np.mean(flat(r_val) ** 2))) if len(val_idx) else float("nan"),
        val_max_m=float(flat(r_val).max()) if len(val_idx) else float("nan"),
        before_rms_m=float(np.sqrt(np.mean(flat(before) ** 2))),
        residual_fit=r_fit.reshape(-1, 3, 3), residual_val=r_val.reshape(-1, 3, 3), residual_before=before,
        fit_idx=fit_idx, val_idx=val_idx, outliers=[int(fit_idx[k]) for k in out_fit], noise_m=noise,
        nfev=nfev, mocap_error=mocap_error if whiten is not None else None)


def _dropped_text(samples) -> str:
    if not samples.left_out:
        return ""
    return " (left out before: " + ", ".join(f"{v} {k}" for k, v in samples.left_out.items()) + ")"


def _regauge(model: Model, x: np.ndarray) -> np.ndarray:
    """The same robot in the conventional frames (see the module doc): a change of gauge, not of fit.

    Base: origin at the mean slide-intersection offset, x axis turned by the mean slide yaw
    (so both deviations average to zero); the registration follows. Plate: origin at the apex
    triangle's centroid, z along its normal, x towards apex 1's nominal direction.
    """
    x = x.copy()
    sc = x[_SC].reshape(3, 9)
    g = model.geom
    th = kinematics._TH
    # --- base
    c = sc[:, 2:5].mean(axis=0)
    psi = float(sc[:, 5].mean())
    Rz = np.array([[math.cos(-psi), -math.sin(-psi), 0], [math.sin(-psi), math.cos(-psi), 0], [0, 0, 1]])
    O = np.stack([g.d * np.cos(th), g.d * np.sin(th), np.zeros(3)], axis=1) + sc[:, 2:5]
    O_new = (O - c) @ Rz.T
    sc[:, 2:5] = O_new - np.stack([g.d * np.cos(th), g.d * np.sin(th), np.zeros(3)], axis=1)
    sc[:, 5] -= psi
    reg = model.registration(x)
    R_new = Rz @ reg.R
    t_new = Rz @ (reg.t - c)
    x[0:3] = _matrix_rotvec(R_new @ model.m2b.R.T)
    x[3:6] = t_new - model.m2b.t
    # --- plate
    s3 = math.sqrt(3) / 2
    nom = g.lt * np.array([[1.0, 0, 0], [-0.5, -s3, 0], [-0.5, s3, 0]])
    A = nom + sc[:, 6:9]
    M = x[_MK].reshape(3, 3)
    cen = A.mean(axis=0)
    nrm = np.cross(A[2] - A[0], A[1] - A[0])  # +z for the nominal triangle
    nrm /= np.linalg.norm(nrm)
    # x axis: the in-plane rotation that best maps the nominal triangle onto the apexes (2-D Procrustes)
    e1 = np.array([1.0, 0, 0]) - nrm[0] * nrm
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nrm, e1)
    P = np.stack([(A - cen) @ e1, (A - cen) @ e2], axis=1)
    ang = math.atan2(np.sum(nom[:, 0] * P[:, 1] - nom[:, 1] * P[:, 0]), np.sum(nom[:, 0] * P[:, 0] + nom[:, 1] * P[:, 1]))
    ex = math.cos(ang) * e1 + math.sin(ang) * e2
    Rp = np.stack([ex, np.cross(nrm, ex), nrm], axis=1)  # columns: new plate axes in the old plate frame
    sc[:, 6:9] = (A - cen) @ Rp - nom
    x[_MK] = (M @ Rp).reshape(-1)
    x[_SC] = sc.reshape(-1)
    return x


def summary(cal: Calibration, truth: dict | None = None) -> dict:
    """calibration.json's content: parameters with sigmas, residuals, what was held and why."""
    prm = parameters()
    rows = []
    for k, p in enumerate(prm):
        rows.append({"name": p.name, "unit": p.unit, "value": cal.x[k] / p.scale,
                     "sigma": None if math.isnan(cal.sigma[k]) else cal.sigma[k] / p.scale,
                     "free": bool(cal.free[k])})
    reg = cal.registration
    return {
        "poses": {"fit": len(cal.fit_idx), "validation": len(cal.val_idx), "outliers": cal.outliers},
        "residual_mm": {"before_rms": cal.before_rms_m * 1e3, "fit_rms": cal.fit_rms_m * 1e3,
                        "fit_max": cal.fit_max_m * 1e3, "validation_rms": cal.val_rms_m * 1e3,
                        "validation_max": cal.val_max_m * 1e3, "noise_per_coordinate": cal.noise_m * 1e3},
        "condition_number": cal.condition,
        "held": cal.held,
        "gauge": {"held": cal.gauge_held,
                  "why": "the base and plate frames' own freedom; fixed by convention afterwards (base origin at "
                         "the mean slide intersection, x by the mean slide yaw; plate frame on the apex triangle)"},
        "mocap2base": {"rotation": reg.R.tolist(), "translation_m": reg.t.tolist()},
        "parameters": rows,
        "function_evaluations": cal.nfev,
        "measurement_model": ({"white_noise_m": cal.noise_m, **dataclasses.asdict(cal.mocap_error)}
                              if cal.mocap_error else {"white_noise_m": cal.noise_m}),
    }


def write_geometry(cal: Calibration, path: str | Path) -> Geometry:
    """robot.toml of the calibrated robot, loaded back to check it."""
    g = cal.geometry
    g.to_toml(path)
    back = Geometry.from_toml(path)
    if back != g:
        raise CalibrationError(f"{str(path)!r} does not load back as the calibrated geometry")
    return back
