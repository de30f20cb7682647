"""A ring buffer of stamped encoder states, read back at any past instant.

Mocap frames arrive tens of milliseconds after their capture; the filter needs
the slide positions q of that past instant. :class:`EncoderHistory` keeps the
last ``capacity`` drive states with their host-clock stamps, interpolates q
linearly between the two samples that bracket a query time, and also keeps the
cumulative slide path ``sum |dq|`` (m), which drives the motion part of the
process noise (see :mod:`estimators.models`). Given each ballscrew nut's
backlash, it keeps the load side of the nut instead of the encoder reading
(a play operator: after a reversal the encoder moves through the dead band
before the slide follows), so that the model pose is that of the slides.
The owner may also store the model pose forward(q) of each sample as it
arrives (:meth:`set_newest_pose`), so that a late mocap frame reads the model
pose and its rate at its capture time by interpolation, without solving the
forward kinematics inside the control loop.

A frame can arrive before the drive state that brackets its capture time (its
exposure plus latency ends before the next SYNC's state). Past the newest
sample, q is extrapolated along the position demand the drives latched at
that SYNC (CSP: each drive interpolates linearly to it over one period), when
the state carries it, and along the last segment otherwise. The last segment
is the motion of the period before: at the start or end of a move it is off by
a whole period's motion, and a filter that fuses frames against it learns that
as model error (measured in loopsim: tuned gains settled in 0.37 s instead of
0.17 s when the frames fell in that part of the SYNC period).

Storage is a doubled array: sample k is written at ``k % N`` and ``k % N + N``,
so the newest ``n`` samples are always one contiguous, time-sorted slice and a
lookup is one ``searchsorted`` with no copies.
"""
from __future__ import annotations

import math

import numpy as np


class HistoryError(ValueError):
    """A query time the history cannot answer (before the oldest or too far after the newest sample)."""


class EncoderHistory:
    """The last ``capacity`` encoder states (q in m, stamps in ns, host clock), load side of the backlash.

    Parameters
    ----------
    capacity : int
        Number of samples kept (at 1 kHz drive state, 4096 is about 4 s).
    max_extrapolation_ns : int
        How far past the newest sample :meth:`at` extrapolates (linearly from
        the last two samples) before it refuses.
    backlash_m : (6,) array_like, optional
        Dead band of each slide's nut (m, encoder scale); None or zeros: q kept as read.
    path_deadband_m : float
        The slide path counts a slide's motion only once it leaves a band of this width about where it
        was last counted (a play operator per slide): the closed loop's micrometre dither about a set point
        revisits the same positions and is no travel (m; 0: every change counts).
    """

    def __init__(self, capacity: int, max_extrapolation_ns: int, backlash_m=None, path_deadband_m: float = 0.0):
        if capacity < 2:
            raise ValueError(f"history capacity must be >= 2, got {capacity}")
        self.capacity = int(capacity)
        self.max_extrapolation_ns = int(max_extrapolation_ns)
        self._half_band = 0.5 * np.asarray(backlash_m if backlash_m is not None else np.zeros(6), dtype=float)
        self._play = bool(np.any(self._half_band > 0))
        self._nut: np.ndarray | None = None  # load side of each dead band (encoder scale), None before any sample
        self._half_path_band = 0.5 * float(path_deadband_m)
        self._path_at: np.ndarray | None = None  # where each slide's path was last counted (play operator)
        self._stamps = np.zeros(2 * self.capacity, np.int64)
        self._q = np.zeros((2 * self.capacity, 6))
        self._path = np.zeros(2 * self.capacity)
        self._pose = np.full((2 * self.capacity, 6), np.nan)  # forward(q) per sample, NaN where not stored
        self._demand: np.ndarray | None = None       # newest sample's demand, load side; None: none given
        self._demand_path = 0.0                      # cumulative slide path once the demand is reached
        self._demand_pose: np.ndarray | None = None  # forward(demand) of the newest sample, None: not stored
        self.count = 0  # samples ever appended (the newest is number count - 1)

    def __len__(self) -> int:
        return min(self.count, self.capacity)

    @property
    def newest_stamp_ns(self) -> int:
        return int(self._stamps[self._end - 1]) if self.count else -1

    @property
    def oldest_stamp_ns(self) -> int:
        return int(self._stamps[self._end - len(self)]) if self.count else -1

    @property
    def _end(self) -> int:
        # One past the newest sample in the upper copy.
        return (self.count - 1) % self.capacity + self.capacity + 1 if self.count else self.capacity

    def newest(self) -> tuple[np.ndarray, int, float]:
        """(q (6,) m, stamp ns, cumulative slide path m) of the newest sample. A view: do not modify."""
        i = self._end - 1
        return self._q[i], int(self._stamps[i]), float(self._path[i])

    def append(self, q_m: np.ndarray, stamp_ns: int, demand_m: np.ndarray | None = None) -> None:
        """Add a sample; the caller has checked that q (and the demand) are finite and the stamp is newer.

        ``demand_m`` is the position demand the drives latched with this sample: where they will be
        one period later (None: unknown, e.g. profile position mode).
        With a backlash, what is kept is the load side of each nut's dead band (the play operator:
        the nut follows the encoder only when pushed at one end of the band; it starts in the middle).
        """
        if self._play:
            self._nut = q_m.copy() if self._nut is None else np.clip(self._nut, q_m - self._half_band,
                                                                     q_m + self._half_band)
            q_m = self._nut
            if demand_m is not None:  # where the nut will be once the encoder reaches the demand
                demand_m = np.clip(self._nut, demand_m - self._half_band, demand_m + self._half_band)
        self._demand_pose = None
        if self.count:
            i = self._end - 1
            if self._half_path_band > 0.0:
                moved = np.clip(self._path_at, q_m - self._half_path_band, q_m + self._half_path_band)
                dq = moved - self._path_at
                self._path_at = moved
            else:
                dq = q_m - self._q[i]
            path = self._path[i] + math.sqrt(float(dq @ dq))
        else:
            path = 0.0
            self._path_at = np.array(q_m, dtype=float)
        if demand_m is None:
            self._demand = None
        else:
            self._demand = np.array(demand_m, dtype=float)
            step = self._demand - q_m
            if self._half_path_band > 0.0:  # what the path will count once there
                step = np.clip(self._path_at, self._demand - self._half_path_band,
                               self._demand + self._half_path_band) - self._path_at
            self._demand_path = float(path) + math.sqrt(float(step @ step))  # the path once there
        k = self.count % self.capacity
        for j in (k, k + self.capacity):
            self._stamps[j] = stamp_ns
            self._q[j] = q_m
            self._path[j] = path
            self._pose[j] = np.nan
        self.count += 1

    def set_newest_pose(self, pose: np.ndarray, demand_pose: np.ndarray | None = None) -> None:
        """Store the model pose forward(q) of the newest sample (NaN: none, e.g. forward failed), and
        forward(demand) of its demand (None: not known)."""
        k = (self.count - 1) % self.capacity
        self._pose[k] = pose
        self._pose[k + self.capacity] = pose
        self._demand_pose = demand_pose

    @property
    def newest_demand(self) -> np.ndarray | None:
        """The newest sample's position demand (load side of the nuts), or None. A view: do not modify."""
        return self._demand

    def at(self, stamp_ns: int, with_pose: bool = False):
        """q (6,) m and cumulative slide path (m) at ``stamp_ns``, interpolated.

        With ``with_pose``, also the stored model pose at ``stamp_ns`` and its rate
        (per second) over the bracketing samples: ``(q, path, pose, pose_rate)``,
        the last two None where a bracketing sample has no pose stored.

        Raises
        ------
        HistoryError
            If the history is empty, the time is before the oldest sample, or
            more than ``max_extrapolation_ns`` after the newest.
        """
        n = len(self)
        if n == 0:
            raise HistoryError("no encoder state received yet")
        end = self._end
        start = end - n
        t_new = int(self._stamps[end - 1])
        if stamp_ns >= t_new:
            late = stamp_ns - t_new
            if late > self.max_extrapolation_ns:
                raise HistoryError(f"capture time is {late / 1e6:.1f} ms after the newest encoder state "
                                   f"(limit {self.max_extrapolation_ns / 1e6:.1f} ms)")
            if self._demand is not None and n >= 2 and late > 0:
                return self._toward_demand(late, end, with_pose)
            if n == 1 or late == 0:
                q, path = self._q[end - 1].copy(), float(self._path[end - 1])
                if not with_pose:
                    return q, path
                pose = self._pose[end - 1]
                if np.isnan(pose[0]):
                    return q, path, None, None
                if n == 1:
                    return q, path, pose.copy(), np.zeros(6)
                prev = self._pose[end - 2]
                if np.isnan(prev[0]):
                    return q, path, None, None
                return q, path, pose.copy(), (pose - prev) * (1e9 / (t_new - int(self._stamps[end - 2])))
            i0 = end - 2  # extrapolate along the last segment
        else:
            t_old = int(self._stamps[start])
            if stamp_ns < t_old:
                raise HistoryError(f"capture time is {(t_old - stamp_ns) / 1e6:.1f} ms older than the oldest "
                                   f"encoder state kept ({n} samples)")
            # stamps[start:end] is sorted; i0 is the last sample at or before stamp_ns.
            i0 = start + int(np.searchsorted(self._stamps[start:end], stamp_ns, side="right")) - 1
        t0 = int(self._stamps[i0])
        span = int(self._stamps[i0 + 1]) - t0
        return _blend((stamp_ns - t0) / span, span, self._q[i0], self._q[i0 + 1], self._path[i0],
                      self._path[i0 + 1], self._pose[i0], self._pose[i0 + 1], with_pose)

    def demand_reached(self, now_ns: int) -> tuple[np.ndarray, float, int] | None:
        """(model pose, cumulative path, stamp) at the SYNC after the newest sample, once ``now_ns``
        is past it: the drives then stand at the newest sample's demand. None before that instant,
        or without a demand and its pose."""
        if self._demand_pose is None or self.count < 2:
            return None
        i = self._end - 1
        t_next = 2 * int(self._stamps[i]) - int(self._stamps[i - 1])
        if now_ns < t_next:
            return None
        return self._demand_pose, self._demand_path, t_next

    def _toward_demand(self, late_ns: int, end: int, with_pose: bool):
        # The drives move from the newest sample to its demand over one period (the last sample
        # spacing), linearly as CSP interpolates; past one period, on at the same rate.
        i = end - 1
        span = int(self._stamps[i]) - int(self._stamps[i - 1])
        return _blend(late_ns / span, span, self._q[i], self._demand, self._path[i], self._demand_path,
                      self._pose[i], self._demand_pose, with_pose)


def _blend(w: float, span_ns: int, q_a, q_b, path_a, path_b, pose_a, pose_b, with_pose: bool):
    """q, path (and pose, pose rate) the fraction ``w`` of the way from sample a to b, ``span_ns``
    apart; the pose pair is None where either pose is unknown (NaN or None)."""
    q = q_a + w * (q_b - q_a)
    path = float(path_a + w * (path_b - path_a))
    if not with_pose:
        return q, path
    if pose_b is None or np.isnan(pose_a[0]) or np.isnan(pose_b[0]):
        return q, path, None, None
    d = pose_b - pose_a
    return q, path, pose_a + w * d, d * (1e9 / span_ns)
