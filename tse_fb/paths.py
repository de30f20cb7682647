"""Continuous paths for plan steps: straight lines, circular arcs and helices, splines through waypoints.

A path is sampled densely once (every ``SAMPLE_M`` of arc length) into poses
(N, 6) and their arc length s (N,); it is then travelled at a given speed with
a trapezoidal speed profile (``accel_m_s2`` at each end), so that the pose and
the velocity at any time along it are cheap and exact to the sampling. The
rotation is interpolated along the arc length, linearly in roll-pitch-yaw
(eq 1), from the path's first pose to its last (or through the waypoints'
rotations for a spline).

The controller's reference follows :meth:`Path.pose_at`; the feedback law feeds
the reference's increment forward through the inverse Jacobian (eq 19), which
is the path's velocity times dt.
"""
from __future__ import annotations

import dataclasses

import numpy as np

SAMPLE_M = 2e-4  # dense enough that a chord of a 25 mm circle is 0.2 um off it


@dataclasses.dataclass(frozen=True)
class Path:
    """A sampled path: ``poses`` (N, 6) at arc lengths ``s_m`` (N,), travelled at ``speed_m_s``."""

    kind: str
    poses: np.ndarray
    s_m: np.ndarray
    speed_m_s: float
    accel_m_s2: float

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    @property
    def duration_s(self) -> float:
        """Travel time with the trapezoidal profile (a triangle if the path is too short to reach speed)."""
        v, a, L = self.speed_m_s, self.accel_m_s2, self.length_m
        if L <= v * v / a:
            return 2.0 * float(np.sqrt(L / a))
        return L / v + v / a

    def s_at(self, t: float) -> tuple[float, float]:
        """Arc length (m) and speed (m/s) t seconds after the path's start."""
        v, a, L, T = self.speed_m_s, self.accel_m_s2, self.length_m, self.duration_s
        t = min(max(t, 0.0), T)
        vpk = min(v, float(np.sqrt(a * L)))  # the peak speed (lower on a short path)
        ta = vpk / a
        if t < ta:
            return 0.5 * a * t * t, a * t
        if t > T - ta:
            r = T - t
            return L - 0.5 * a * r * r, a * r
        return 0.5 * a * ta * ta + vpk * (t - ta), vpk

    def pose_at_s(self, s: float | np.ndarray) -> np.ndarray:
        s = np.clip(s, 0.0, self.length_m)
        return np.stack([np.interp(s, self.s_m, self.poses[:, k]) for k in range(6)], axis=-1)

    def pose_at(self, t: float) -> np.ndarray:
        """The reference pose (6,) t seconds after the path's start (the end pose after it)."""
        return self.pose_at_s(self.s_at(t)[0])

    def tangent_at_s(self, s: float) -> np.ndarray:
        """Unit tangent (3,) of the plate centre's path at arc length s."""
        ds = 0.5 * SAMPLE_M
        d = self.pose_at_s(min(s + ds, self.length_m))[:3] - self.pose_at_s(max(s - ds, 0.0))[:3]
        n = np.linalg.norm(d)
        return d / n if n > 0 else np.zeros(3)


def _resample(points: np.ndarray, rpy: np.ndarray, kind: str, speed: float, accel: float) -> Path:
    """A path through dense ``points`` (M, 3) with rotations ``rpy`` (M, 3), by arc length."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = float(s[-1])
    if not L > 0:
        raise ValueError(f"{kind} path has zero length: its plate centre does not move")
    n = max(int(np.ceil(L / SAMPLE_M)), 2) + 1
    su = np.linspace(0.0, L, n)
    poses = np.column_stack([np.interp(su, s, points[:, k]) for k in range(3)]
                            + [np.interp(su, s, rpy[:, k]) for k in range(3)])
    return Path(kind, poses, su, float(speed), float(accel))


def line(start: np.ndarray, end: np.ndarray, speed: float, accel: float) -> Path:
    """A straight line from pose ``start`` to pose ``end`` (6,), rotation interpolated."""
    w = np.linspace(0.0, 1.0, 2)[:, None]
    pts = np.asarray(start)[None, :] * (1 - w) + np.asarray(end)[None, :] * w
    return _resample(pts[:, :3], pts[:, 3:], "line", speed, accel)


def arc(start: np.ndarray, centre: np.ndarray, axis: np.ndarray, sweep_rad: float, rise_m: float,
        speed: float, accel: float) -> Path:
    """A circular arc (a helix with ``rise_m``) from pose ``start`` about ``axis`` through ``centre``.

    The plate centre turns by ``sweep_rad`` (right hand about ``axis``) and rises ``rise_m`` along it;
    the rotation stays the start's."""
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    r0 = np.asarray(start[:3], float) - np.asarray(centre, float)
    r0 = r0 - axis * (r0 @ axis)  # the radius, in the plane normal to the axis
    c = np.asarray(start[:3], float) - r0  # the circle's centre at the start's height along the axis
    radius = float(np.linalg.norm(r0))
    if radius <= 0:
        raise ValueError("arc path: the start lies on the axis through centre_mm (zero radius)")
    m = max(int(np.ceil(abs(sweep_rad) * radius / SAMPLE_M)), 2) + 1
    th = np.linspace(0.0, sweep_rad, m)
    b = np.cross(axis, r0)
    pts = (c[None, :] + np.cos(th)[:, None] * r0[None, :] + np.sin(th)[:, None] * b[None, :]
           + (rise_m * th / sweep_rad)[:, None] * axis[None, :])
    rpy = np.repeat(np.asarray(start[3:], float)[None, :], m, axis=0)
    return _resample(pts, rpy, "arc" if rise_m == 0 else "helix", speed, accel)


def spline(start: np.ndarray, waypoints: np.ndarray, speed: float, accel: float) -> Path:
    """A cubic spline (not-a-knot, by chord length) from pose ``start`` through waypoint poses (K, 6)."""
    from scipy.interpolate import CubicSpline
    pts = np.vstack([np.asarray(start, float)[None, :], np.asarray(waypoints, float)])
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts[:, :3], axis=0), axis=1))])
    if np.any(np.diff(chord) <= 0):
        raise ValueError("spline path: two consecutive waypoints are at the same position")
    if len(pts) < 3:
        return line(pts[0], pts[1], speed, accel)
    cs = CubicSpline(chord, pts, bc_type="not-a-knot" if len(pts) > 3 else "natural")
    u = np.linspace(0.0, chord[-1], max(int(np.ceil(2 * chord[-1] / SAMPLE_M)), 4))
    dense = cs(u)
    return _resample(dense[:, :3], dense[:, 3:], "spline", speed, accel)


__all__ = ["Path", "line", "arc", "spline", "SAMPLE_M"]
