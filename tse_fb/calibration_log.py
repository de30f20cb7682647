"""What a calibration needs from a recorded run: per static pose the markers as Motive saw them,
the encoder slides, and the simulation's truth.

``calibration_samples(RUN_DIR or log.mcap)`` reads the log once. The plan's steps come from
``control/status`` (``step_index``); within each step the static hold is the trailing stretch
where the encoder slides (``drives/state``) stand still, less a settling time. A log without
plan steps (recorded by other means) is cut into holds where every slide stands still. Over
each hold it averages the fully valid ``mocap/markers`` frames, less outlier frames, and maps
them back to Motive's frame with the ``mocap2base`` the bridge applied (recorded in
``mocap/stats``); ``sim/truth``, when the run was simulated, gives the true pose and slides
over the same hold. The one reader of calibration logs: :mod:`tse_fb.calibrate` and
:mod:`tse_fb.mocap_delay` read through it (:func:`read_run_columns` for whole topics).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import msgspec
import numpy as np

from .config import ConfigError
from .frames import RigidTransform
from .log_reader import read_topics
from .summary import step_windows

__all__ = ["CalibrationSamples", "CalibrationLogError", "calibration_samples", "log_path", "read_run_columns"]

FRAME_OUTLIER_SIGMAS = 8.0
"""Frames of a hold farther than this many robust sigmas from its median are left out of its average."""
STILL_STEP_M = 2e-7
"""Without plan steps: slides moving less than this between two drive states stand still (m)."""
OCCLUDED = "poses with too few valid frames (occluded markers)"


class CalibrationLogError(ConfigError):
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
    left_out : dict
        What was left out, counted by reason (poses, frames with an occluded marker, outlier frames).
    source : str
        The log read.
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
    left_out: dict = dataclasses.field(default_factory=dict)
    source: str = ""

    @property
    def n(self) -> int:
        return len(self.step_index)

    @property
    def hold_s(self) -> np.ndarray:
        """Length of each averaged window (s)."""
        return (self.hold_end_ns - self.hold_start_ns) * 1e-9


def log_path(run_dir_or_log) -> Path:
    """The log of a run folder (its log.mcap) or the log itself; missing or empty refused by name."""
    p = Path(run_dir_or_log)
    if p.is_dir():
        p = p / "log.mcap"
    if not p.is_file():
        raise CalibrationLogError(f"no log at {str(p)!r} (give a run folder with log.mcap, or the log)")
    if p.stat().st_size == 0:
        raise CalibrationLogError(f"log {str(p)!r} is empty (0 bytes)")
    return p


def _unreadable(log: Path, exc: Exception) -> CalibrationLogError:
    return CalibrationLogError(f"log {str(log)!r} cannot be read ({type(exc).__name__}: {exc}); a log cut short "
                               f"can be mended with `tse-fb record --recover`")


def _nothing_to_read(log: Path, frames: int, states: int, prefix: str | None) -> CalibrationLogError:
    """The message for a log with no frames or states under ``prefix``: another robot's log named as such."""
    from .log_reader import _guess_prefix, iter_log
    found = None
    try:
        for rec in iter_log(log):
            found = _guess_prefix(rec.topic)
            if found:
                break
    except Exception:  # noqa: BLE001 (the log was read once already; this is only for the message)
        pass
    if found and prefix and found != prefix:
        return CalibrationLogError(f"log {str(log)!r} is of robot prefix {found!r}, not the config's {prefix!r}")
    return CalibrationLogError(f"log {str(log)!r} has {frames} mocap frames and {states} drive states under "
                               f"prefix {prefix or found!r}: nothing to calibrate from")


def read_run_columns(run_dir_or_log, prefix: str | None = None) -> dict:
    """mocap/markers, drives/state and sim/truth of a log as columns (for the delay estimate)."""
    from .log_columns import Field, read_columns
    log = log_path(run_dir_or_log)
    specs = {
        "mocap/markers": (Field("markers_base_m", count=9), Field("valid", "bool", 3), Field("received_ns", "int"),
                          Field("stamp_ns", "int")),
        "drives/state": (Field("q_m", count=6), Field("enabled", "bool"), Field("stamp_ns", "int")),
        "sim/truth": (Field("pose", count=6), Field("stamp_ns", "int")),
    }
    try:
        data = read_columns(log, specs, prefix=prefix)
    except Exception as exc:  # noqa: BLE001 (any reader failure is a bad file to the user)
        raise _unreadable(log, exc) from None
    if len(data["mocap/markers"]) == 0 or len(data["drives/state"]) == 0:
        raise _nothing_to_read(log, len(data["mocap/markers"]), len(data["drives/state"]), prefix)
    return data


def _still_windows(t_q: np.ndarray, Q: np.ndarray) -> list[tuple[int, int, int]]:
    """(index, start_ns, end_ns) of each stretch where every slide stands still (logs without plan steps)."""
    still = np.concatenate([[False], np.abs(np.diff(Q, axis=0)).max(axis=1) < STILL_STEP_M])
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]])))
    return [(k, int(t_q[max(a - 1, 0)]), int(t_q[b - 1])) for k, (a, b) in enumerate(zip(edges[::2], edges[1::2]))]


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
                        prefix: str | None = None,
                        unrecorded_mocap2base: RigidTransform | None = None) -> CalibrationSamples:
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
    unrecorded_mocap2base : RigidTransform, optional
        Used when the log records none (a log from before the bridge recorded it: the config's).

    Raises
    ------
    CalibrationLogError
        No log, no plan steps, no encoder or marker data, or no recorded ``mocap2base``.
    """
    path = log_path(run_dir_or_log)
    try:
        data = read_topics(path, {"mocap/markers": _Frame, "drives/state": _State, "sim/truth": _Truth,
                                  "control/status": _Status, "mocap/stats": _Stats}, prefix=prefix)
    except Exception as exc:  # noqa: BLE001 (any reader failure is a bad file to the user)
        raise _unreadable(path, exc) from None
    states = data["drives/state"].items
    all_frames = data["mocap/markers"].items
    if not states or not all_frames:
        raise _nothing_to_read(path, len(all_frames), len(states), prefix)
    stats = data["mocap/stats"].items
    if mocap2base is not None:
        m2b = mocap2base
    elif unrecorded_mocap2base is not None and not any(s.mocap2base for s in stats):
        m2b = unrecorded_mocap2base
    else:
        m2b = _registration(stats)
    frames = [f for f in all_frames if all(f.valid)]
    if not frames:
        raise CalibrationLogError(f"{path}: no mocap/markers frame with all three markers valid")
    t_q = np.array([s.stamp_ns for s in states])
    Q = np.array([s.q_m for s in states])
    windows = step_windows(data["control/status"].items) or _still_windows(t_q, Q)
    t_m = np.array([f.stamp_ns for f in frames])
    M = np.array([f.markers_base_m for f in frames])
    t_bad = np.array([f.stamp_ns for f in all_frames if not all(f.valid)], dtype=np.int64)
    truth = data["sim/truth"].items
    t_t = np.array([t.stamp_ns for t in truth]) if truth else None
    T = np.array([t.pose for t in truth]) if truth else None
    TQ = np.array([t.q_true_m for t in truth]) if truth else None
    settle_ns, guard_ns = int(settle_s * 1e9), 50_000_000
    rows, skipped = [], []
    left = {OCCLUDED: 0, "frames with an occluded marker": 0, "outlier frames": 0, "steps without a static hold": 0}
    for idx, start, end in windows:
        sel = np.flatnonzero((t_q >= start) & (t_q <= end))
        if len(sel) < 2:
            skipped.append((idx, "no encoder states"))
            left["steps without a static hold"] += 1
            continue
        q_end = Q[sel[-1]]
        moving = np.any(np.abs(Q[sel] - q_end) > still_tol_m, axis=1)
        last_move = sel[np.flatnonzero(moving)[-1]] if moving.any() else sel[0] - 1
        h0 = (t_q[last_move + 1] if last_move >= sel[0] else t_q[sel[0]]) + settle_ns
        h1 = end - guard_ns
        if (h1 - h0) * 1e-9 < min_hold_s:
            skipped.append((idx, f"still for {(h1 - h0) * 1e-9 + settle_s:.2f} s only"))
            left["steps without a static hold"] += 1
            continue
        left["frames with an occluded marker"] += int(((t_bad >= h0) & (t_bad <= h1)).sum())
        fm = np.flatnonzero((t_m >= h0) & (t_m <= h1))
        if len(fm) >= min_frames:  # a frame far from the hold's median is a glitch, not the pose
            med = np.median(M[fm], axis=0)
            dev = np.abs(M[fm] - med).max(axis=(1, 2))
            mad = max(1e-6, 1.4826 * float(np.median(np.abs(M[fm] - med))))
            good = dev <= FRAME_OUTLIER_SIGMAS * mad
            left["outlier frames"] += int((~good).sum())
            fm = fm[good]
        if len(fm) < min_frames:
            skipped.append((idx, f"{len(fm)} valid frames"))
            left[OCCLUDED] += 1
            continue
        qm = (t_q >= h0) & (t_q <= h1)
        mot = m2b.inverse().apply(M[fm])
        row = dict(idx=idx, h0=h0, h1=h1, base=M[fm].mean(axis=0), motive=mot.mean(axis=0), std=mot.std(axis=0),
                   count=len(fm), q=Q[qm].mean(axis=0), q_std=Q[qm].std(axis=0))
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
        skipped=tuple(skipped), left_out={k: v for k, v in left.items() if v}, source=str(path))
