"""The mocap delay from a log: the shift that aligns the mocap's plate motion with the encoders'.

The bridge stamps a frame with its capture time, ``stamp_ns = received_ns -
delay``, where the delay is ``fixed_delay_s`` for cameras without exposure
stamps (or ``capture_time = "fixed"``) and the camera's own latency plus
``transit_s`` otherwise (bridges/natnet_client.py). If that delay is wrong,
the frame shows where the plate was ``tau`` before its stamp:
``m(t) = plate(t - tau)``. :func:`estimate_delay` finds ``tau`` by fitting the
plate positions from the markers to the forward kinematics of the logged
encoder slides (drives/state, stamped at the SYNC that sampled them), spline
interpolated at ``t - tau``, with a free 3-D affine map between them (so an
uncalibrated registration or geometry does not bias the shift): a grid search,
then a bounded scalar minimisation of the continuous cost. The value to put in
the config is the delay that was used plus ``tau``.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from . import kinematics
from .config import ConfigError
from .frames import pose_from_markers
from .geometry import Geometry

SEARCH_S = 0.05
"""Shifts searched, +- this (s)."""
MIN_MOTION_M = 0.002
"""The plate must move at least this far (peak to peak on some axis) for a delay to be seen."""


@dataclasses.dataclass(frozen=True)
class DelayEstimate:
    """``tau_s``: frames show the plate ``tau_s`` before their stamps (add it to the delay used)."""

    tau_s: float
    used_delay_s: float          # received - stamp the bridge applied (median over the frames)
    fixed_stamps: bool           # every frame stamped with one constant delay (fixed_delay_s), not camera stamps
    frames: int
    rms_m: float                 # residual of the aligned fit

    @property
    def key(self) -> str:
        return "mocap.natnet.fixed_delay_s" if self.fixed_stamps else "mocap.natnet.transit_s"

    @property
    def value_s(self) -> float:
        """The corrected config value: for fixed stamps the whole delay; for camera stamps the transit change."""
        return self.used_delay_s + self.tau_s if self.fixed_stamps else self.tau_s

    def text(self) -> str:
        if self.fixed_stamps:
            return (f"mocap delay: frames are {self.tau_s * 1e3:+.2f} ms older than stamped (stamped with "
                    f"{self.used_delay_s * 1e3:.2f} ms): set {self.key} = {self.value_s:.5f}")
        return (f"mocap delay: camera-stamped frames are {self.tau_s * 1e3:+.2f} ms older than stamped: a stamp "
                f"offset; add it to {self.key} (with echo_count = 0) or check the clocks")


def estimate_delay(t_mocap_ns, markers_base, t_q_ns, q, geom: Geometry, received_ns=None) -> DelayEstimate:
    """The shift tau (s) with m(t) = A plate_q(t - tau) + b, from valid frames and encoder samples.

    Parameters
    ----------
    t_mocap_ns : (n,) frame stamps; markers_base : (n, 3, 3) valid frames' markers (m, base frame).
    t_q_ns : (k,) encoder sample stamps; q : (k, 6) slides (m).
    received_ns : (n,) arrival times, for the delay the bridge applied.
    """
    from scipy.interpolate import CubicSpline
    from scipy.optimize import minimize_scalar

    t_m = (np.asarray(t_mocap_ns, np.int64) - int(t_q_ns[0])) * 1e-9
    t_q = (np.asarray(t_q_ns, np.int64) - int(t_q_ns[0])) * 1e-9
    order = np.argsort(t_q, kind="stable")
    t_q, q = t_q[order], np.asarray(q, float)[order]
    keep = np.concatenate([[True], np.diff(t_q) > 0])
    t_q, q = t_q[keep], q[keep]
    if len(t_q) < 10 or len(t_m) < 10:
        raise ConfigError(f"the log has {len(t_q)} encoder samples and {len(t_m)} valid mocap frames: too few "
                          f"for a delay estimate")
    wide = dataclasses.replace(geom, slide_min=geom.slide_min - 0.005, slide_max=geom.slide_max + 0.005)
    try:
        X_q = kinematics.forward(q, wide)[:, :3]
    except kinematics.WorkspaceError as exc:
        raise ConfigError(f"the logged slides are not of this robot ({exc})") from None
    X_m = pose_from_markers(markers_base, geom)[:, :3]
    inside = (t_m > t_q[0] + SEARCH_S) & (t_m < t_q[-1] - SEARCH_S)
    t_m, X_m = t_m[inside], X_m[inside]
    if len(X_m) == 0 or np.ptp(X_m, axis=0).max() < MIN_MOTION_M:
        raise ConfigError(f"the plate moves less than {MIN_MOTION_M * 1e3:.1f} mm while mocap and encoders both "
                          f"log: no motion to align, no delay estimate (use a jog or closed-loop run)")
    spline = CubicSpline(t_q, X_q, axis=0)
    A1 = np.column_stack([np.ones(len(t_m)), np.zeros((len(t_m), 3))])

    def cost(tau):
        A1[:, 1:] = spline(t_m - tau)
        coef, *_ = np.linalg.lstsq(A1, X_m, rcond=None)
        return float(np.sum((X_m - A1 @ coef) ** 2))

    grid = np.arange(-SEARCH_S, SEARCH_S + 1e-12, 0.001)
    c = np.array([cost(t) for t in grid])
    k = int(np.argmin(c))
    lo, hi = grid[max(0, k - 1)], grid[min(len(grid) - 1, k + 1)]
    res = minimize_scalar(cost, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    tau = float(res.x)
    used, fixed = 0.0, False
    if received_ns is not None:
        d = (np.asarray(received_ns, np.int64) - np.asarray(t_mocap_ns, np.int64))[inside] * 1e-9
        used = float(np.median(d))
        fixed = bool(np.ptp(d) < 2e-6)
    return DelayEstimate(tau_s=tau, used_delay_s=used, fixed_stamps=fixed, frames=int(len(t_m)),
                         rms_m=float(np.sqrt(res.fun / max(1, X_m.size))))


def delay_from_log(path: str | Path, geom: Geometry, prefix: str | None = None) -> DelayEstimate:
    """:func:`estimate_delay` on a run's ``mocap/markers`` and ``drives/state``."""
    from .calibration_log import read_run_columns
    data = read_run_columns(path, prefix)
    fr, ds = data["mocap/markers"], data["drives/state"]
    valid = fr["valid"].astype(bool).all(axis=1)
    return estimate_delay(fr["stamp_ns"][valid], fr["markers_base_m"][valid].reshape(-1, 3, 3), ds["stamp_ns"],
                          ds["q_m"], geom, received_ns=fr["received_ns"][valid])
