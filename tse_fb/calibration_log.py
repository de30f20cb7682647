"""What a calibration needs from a recorded run: per static pose the markers as Motive saw them,
the encoder slides, and the simulation's truth.

``calibration_samples(RUN_DIR or log.mcap)`` reads the log once. The plan's steps come from
``control/status`` (``step_index``); within each step the static hold is the trailing stretch
where the encoder slides (``drives/state``) stand still, less a settling time. Over each hold
it averages the fully valid ``mocap/markers`` frames and maps them back to Motive's frame with
the ``mocap2base`` the bridge applied (recorded in ``mocap/stats``); ``sim/truth``, when the
run was simulated, gives the true pose and slides over the same hold.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import msgspec
import numpy as np

from .frames import RigidTransform
from .log_reader import read_topics
from .summary import step_windows

__all__ = ["CalibrationSamples", "CalibrationLogError", "calibration_samples"]


class CalibrationLogError(ValueError):
    """The log cannot give calibration samples (says what is missing)."""


class _Frame(msgspec.Struct):
    stamp_ns: int
    markers_base_m: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    valid: tuple[bool, bool, bool]


class _State(msgspec.Struct):
    stamp_ns: int
    q_m: tuple[float, ...]
    qdot_m_s: tuple[float, ...]


class _Truth(msgspec.Struct):
    stamp_ns: int
    pose: tuple[float, ...]
    q_true_m: tuple[float, ...]


class _Status(msgspec.Struct):
    stamp_ns: int
    step_index: int = -1
    plan_state: str = ""


class _Stats(msgspec.Struct):
    mocap2base: dict | None = None


@dataclasses.dataclass(frozen=True)
class CalibrationSamples:
    """Per static pose (n of them, in plan order), SI units.

    Attributes
    ----------
    markers_motive_m : ndarray (n, 3, 3)
        Mean apex markers 1-3 as Motive reported them (Motive frame, m).
    markers_base_m : ndarray (n, 3, 3)
        The same as logged: ``mocap2base`` applied (base frame, m).
    marker_std_m : ndarray (n, 3, 3)
        Standard deviation of each marker coordinate over the hold (Motive frame, m).
    frame_counts : ndarray (n,) int
        Fully valid frames averaged per pose.
    q_m : ndarray (n, 6)
        Mean encoder slides (drives/state ``q_m``), q order, m; ``q_std_m`` their std.
    truth_pose, truth_q_m : ndarray (n, 6) or None
        Mean true pose (m, rad) and true slides (m) from ``sim/truth``; None for a real robot.
    step_index : ndarray (n,) int
        The plan step of each pose (0 = start pose).
    hold_start_ns, hold_end_ns : ndarray (n,) int
        The averaged window per pose (host clock, capture time for frames).
    mocap2base : RigidTransform
        The Motive -> base transform the bridge applied (``p_base = R p_motive + t``).
    skipped : tuple of (step_index, reason)
        Steps that gave no sample.
    """

    markers_motive_m: np.ndarray
    markers_base_m: np.ndarray
    marker_std_m: np.ndarray
    frame_counts: np.ndarray
    q_m: np.ndarray
    q_std_m: np.ndarray
    truth_pose: np.ndarray | None
    truth_q_m: np.ndarray | None
    step_index: np.ndarray
    hold_start_ns: np.ndarray
    hold_end_ns: np.ndarray
    mocap2base: RigidTransform
    skipped: tuple = ()

    @property
    def n(self) -> int:
        return len(self.step_index)

    @property
    def hold_s(self) -> np.ndarray:
        """Length of each averaged window (s)."""
        return (self.hold_end_ns - self.hold_start_ns) * 1e-9


def _log_path(run_dir_or_log) -> Path:
    p = Path(run_dir_or_log)
    if p.is_dir():
        p = p / "log.mcap"
    if not p.is_file():
        raise CalibrationLogError(f"no log at {str(p)!r} (give a run folder with log.mcap, or the log)")
    return p


def _registration(stats: list[_Stats]) -> RigidTransform:
    seen = [s.mocap2base for s in stats if s.mocap2base]
    if not seen:
        raise CalibrationLogError("the log has no mocap/stats with the bridge's mocap2base: the Motive-frame "
                                  "markers cannot be recovered (pass mocap2base=)")
    first = seen[0]
    if any(s["rotation"] != first["rotation"] or s["translation_m"] != first["translation_m"] for s in seen):
        raise CalibrationLogError("the bridge's mocap2base changed during the run")
    if not any(s.get("applied", True) for s in seen):
        raise CalibrationLogError("the bridge's source gave base-frame markers (mocap2base not applied)")
    return RigidTransform(tuple(map(tuple, first["rotation"])), tuple(first["translation_m"]))


def calibration_samples(run_dir_or_log, *, mocap2base: RigidTransform | None = None, still_tol_m: float = 1e-5,
                        settle_s: float = 0.3, min_hold_s: float = 0.4, min_frames: int = 20,
                        prefix: str | None = None) -> CalibrationSamples:
    """The static poses of a run (see the module doc).

    Parameters
    ----------
    run_dir_or_log : path
        A run folder (its ``log.mcap``) or a log.
    mocap2base : RigidTransform, optional
        Overrides the one recorded in the log.
    still_tol_m : float
        A slide within this of its value at the step's end counts as standing still (m).
    settle_s : float
        Left out after the slides stop, for the structure to settle (s).
    min_hold_s, min_frames
        A step with a shorter still window or fewer valid frames gives no sample (``skipped``).

    Raises
    ------
    CalibrationLogError
        No log, no plan steps, no encoder or marker data, or no recorded ``mocap2base``.
    """
    path = _log_path(run_dir_or_log)
    data = read_topics(path, {"mocap/markers": _Frame, "drives/state": _State, "sim/truth": _Truth,
                              "control/status": _Status, "mocap/stats": _Stats}, prefix=prefix)
    m2b = mocap2base or _registration(data["mocap/stats"].items)
    windows = step_windows(data["control/status"].items)
    if not windows:
        raise CalibrationLogError(f"{path}: no plan steps in control/status (not a plan run?)")
    states = data["drives/state"].items
    frames = [f for f in data["mocap/markers"].items if all(f.valid)]
    if not states:
        raise CalibrationLogError(f"{path}: no drives/state (encoder readings)")
    if not frames:
        raise CalibrationLogError(f"{path}: no mocap/markers frame with all three markers valid")
    t_q = np.array([s.stamp_ns for s in states])
    Q = np.array([s.q_m for s in states])
    t_m = np.array([f.stamp_ns for f in frames])
    M = np.array([f.markers_base_m for f in frames])
    truth = data["sim/truth"].items
    t_t = np.array([t.stamp_ns for t in truth]) if truth else None
    T = np.array([t.pose for t in truth]) if truth else None
    TQ = np.array([t.q_true_m for t in truth]) if truth else None
    settle_ns, guard_ns = int(settle_s * 1e9), 50_000_000
    rows, skipped = [], []
    for idx, start, end in windows:
        sel = np.flatnonzero((t_q >= start) & (t_q <= end))
        if len(sel) < 2:
            skipped.append((idx, "no encoder states"))
            continue
        q_end = Q[sel[-1]]
        moving = np.any(np.abs(Q[sel] - q_end) > still_tol_m, axis=1)
        last_move = sel[np.flatnonzero(moving)[-1]] if moving.any() else sel[0] - 1
        h0 = (t_q[last_move + 1] if last_move >= sel[0] else t_q[sel[0]]) + settle_ns
        h1 = end - guard_ns
        if (h1 - h0) * 1e-9 < min_hold_s:
            skipped.append((idx, f"still for {(h1 - h0) * 1e-9 + settle_s:.2f} s only"))
            continue
        fm = (t_m >= h0) & (t_m <= h1)
        if fm.sum() < min_frames:
            skipped.append((idx, f"{int(fm.sum())} valid frames"))
            continue
        qm = (t_q >= h0) & (t_q <= h1)
        mot = m2b.inverse().apply(M[fm])
        row = dict(idx=idx, h0=h0, h1=h1, base=M[fm].mean(axis=0), motive=mot.mean(axis=0), std=mot.std(axis=0),
                   count=int(fm.sum()), q=Q[qm].mean(axis=0), q_std=Q[qm].std(axis=0))
        if truth:
            tm = (t_t >= h0) & (t_t <= h1)
            row["truth"], row["truth_q"] = T[tm].mean(axis=0), TQ[tm].mean(axis=0)
        rows.append(row)
    if not rows:
        raise CalibrationLogError(f"{path}: no static hold found in {len(windows)} steps: {skipped[:3]}")

    def stack(k):
        return np.array([r[k] for r in rows])
    return CalibrationSamples(
        markers_motive_m=stack("motive"), markers_base_m=stack("base"), marker_std_m=stack("std"),
        frame_counts=stack("count"), q_m=stack("q"), q_std_m=stack("q_std"),
        truth_pose=stack("truth") if truth else None, truth_q_m=stack("truth_q") if truth else None,
        step_index=stack("idx"), hold_start_ns=stack("h0"), hold_end_ns=stack("h1"), mocap2base=m2b,
        skipped=tuple(skipped))
