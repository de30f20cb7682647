"""System identification of the feedback loop, per pose axis, from a run's log.

What is identified
------------------
Per axis ``i`` (x, y, z, roll, pitch, yaw) the controller's loop is, at the
mocap frame period ``Ts``::

    c_k      commanded pose: the commanded slides q_cmd through the nominal forward
             kinematics (eq 19 integrated: c_k - c_{k-1} = J_I^-1 dq_k), base frame
    y_k      a pose the loop measures: the mocap pose (a rigid fit of the three
             apex markers) or the controller's estimate p_hat (what it feeds back)

and the model of ``c -> y`` is a gain, a dead time and one lag::

    y_k = b + g * (1 - a) / (1 - a z^-1) * z^-d * c_k + n_k           (m or rad)

``g`` is the effective gain of a commanded pose change: the model error of the
paper's open-loop jogs (eq 19 moves the plate "consistently the same amount,
but not the desired amount") is ``g != 1``. ``d`` is the loop delay in frames
(drive servo, mocap exposure-to-command latency, processing), counted from the
cycle that computes a command: ``c_k`` is the command in effect between
frames k and k+1, so a real loop has ``d >= 1``. ``a`` is the pole of a lag
(the servo's or the estimator's), ``b`` an offset (the model error at the
start pose) and ``n`` the measurement noise.

Two paths are identified from the same command: the *plant* ``c -> mocap``
(the robot as the cameras see it; its noise is the mocap noise) and the
*feedback* ``c -> p_hat`` (what the controller closes its loop around: the
estimator carries the fast motion on the encoders and corrects the gain error
from the markers). A log without estimates feeds back the mocap pose.

How
---
1. ``d`` and ``a`` by a search (grid, then golden section on ``a``) for the
   smallest residual of ``y = b + g lagdelay(c)`` on the logged levels. On
   levels the mocap noise is white and each command depends only on earlier
   measurements, so the least-squares fit stays consistent in closed loop
   (differenced data would correlate the noise with the command).
2. ``b``, ``g`` and the coupling from the other five commanded axes by least
   squares for that ``d`` and ``a``.
3. The fit: the model is *simulated* from the logged command (not one step
   ahead) and compared with the log, ``fit = 100 (1 - |y - y_sim| / |y - mean y|)``
   (normalised root-mean-square error, as in system identification toolboxes).

An axis whose command does not move enough against the noise is refused with
:class:`ExcitationError` (it names the axis, the motion measured and the
motion needed): a gain fitted to noise would be a guess.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import msgspec
import numpy as np
import scipy.signal

from .config import ConfigError
from .geometry import Geometry
from .summary import marker_model_plate

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
ROTATION = (False, False, False, True, True, True)

MIN_SNR = 10.0
"""An axis needs a commanded motion (peak to peak) of at least this many noise standard deviations."""
MAX_GAIN_SE = 0.02
"""... and a gain whose standard error is at most this fraction of it."""


def display_unit(axis: int) -> tuple[str, float]:
    """(unit name, scale from SI) for reports: mm for translations, mrad for rotations."""
    return ("mrad", 1e3) if ROTATION[axis] else ("mm", 1e3)


class ExcitationError(ConfigError):
    """The log does not excite an axis enough to identify it (a user error: give a better log)."""

    def __init__(self, axis: str, message: str):
        super().__init__(message)
        self.axis = axis


# --- poses from markers ------------------------------------------------------

def pose_from_markers(markers_base: np.ndarray, geom: Geometry) -> np.ndarray:
    """Plate poses from the three apex markers by a rigid fit (Kabsch), base frame.

    Parameters
    ----------
    markers_base : (..., 3, 3) marker positions, rows = markers C1..C3 (m), base frame
    geom : the nominal geometry (marker model: eq 4 apexes plus marker offsets)

    Returns
    -------
    (..., 6) pose (x, y, z, roll, pitch, yaw), m and rad, R = Rx Ry Rz (eq 1).
    """
    markers_base = np.asarray(markers_base, float)
    batch = markers_base.shape[:-2]
    P = markers_base.reshape(-1, 3, 3)
    if len(P) > 1 << 17:  # bounded memory on long logs
        return np.concatenate([pose_from_markers(P[i:i + (1 << 17)], geom)
                               for i in range(0, len(P), 1 << 17)]).reshape(batch + (6,))
    model = marker_model_plate(geom)
    mc = model.mean(axis=0)
    pc = P.mean(axis=1)
    H = np.einsum("ki,nkj->nij", model - mc, P - pc[:, None, :])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    Vt[:, 2, :] *= d[:, None]  # proper rotation (D = diag(1, 1, det)) folded into V
    R = np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)  # plate -> base
    pos = pc - np.einsum("nij,j->ni", R, mc)
    # R = Rx(roll) Ry(pitch) Rz(yaw): R[0,2] = sin(pitch), R[1,2] = -sin(roll)cos(pitch), ...
    pitch = np.arcsin(np.clip(R[:, 0, 2], -1.0, 1.0))
    roll = np.arctan2(-R[:, 1, 2], R[:, 2, 2])
    yaw = np.arctan2(-R[:, 0, 1], R[:, 0, 0])
    return np.concatenate([pos, np.stack([roll, pitch, yaw], axis=1)], axis=1).reshape(batch + (6,))


# --- the loop's signals from a log --------------------------------------------

Six = tuple[float, float, float, float, float, float]
Vec3 = tuple[float, float, float]


class _Frame(msgspec.Struct):
    stamp_ns: int
    markers_base_m: tuple[Vec3, Vec3, Vec3]
    valid: tuple[bool, bool, bool]
    latency_s: float = 0.0
    received_ns: int = 0


class _Command(msgspec.Struct):
    q_target_m: Six
    publish_ns: int = 0


class _Estimate(msgspec.Struct):
    pose: Six
    status: str
    publish_ns: int = 0


class _Status(msgspec.Struct):
    stamp_ns: int
    mode: str
    target_pose: Six
    kp: Six
    ki: Six
    step_index: int = -1
    plan_state: str = ""
    publish_ns: int = 0


class _Truth(msgspec.Struct):
    stamp_ns: int
    pose: Six


@dataclasses.dataclass
class LoopData:
    """A run's loop signals on one uniform grid of mocap frames (index k).

    ``t_ns`` (N,): capture time of frame slot k (host clock, ns). ``c`` (N, 6):
    commanded pose in effect between slots k and k+1 (m, rad, base frame).
    ``m`` (N, 6): mocap pose at capture k (NaN where the frame is missing or
    partial). ``h`` (N, 6) or None: the controller's estimate of cycle k (NaN
    where unhealthy or absent). ``truth`` (N, 6) or None: the simulated plant's
    pose (simulation only). ``target`` (N, 6) or None: the plan target of
    cycle k. ``steps``: plan steps as (step index, first slot, end slot).
    """

    ts: float
    t_ns: np.ndarray
    c: np.ndarray
    m: np.ndarray
    h: np.ndarray | None = None
    truth: np.ndarray | None = None
    target: np.ndarray | None = None
    mode: str = ""
    kp: np.ndarray | None = None
    ki: np.ndarray | None = None
    steps: list[tuple[int, int, int]] = dataclasses.field(default_factory=list)
    source: str = ""

    @property
    def n(self) -> int:
        return len(self.t_ns)

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.ts


def _frame_grid(stamps_ns: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Slot index of each frame on a uniform grid, the period (s) and the stamp of slot 0 (ns)."""
    t = (stamps_ns - stamps_ns[0]).astype(float) * 1e-9
    dt = np.diff(t)
    ts = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 0.01
    t0 = 0.0
    for _ in range(2):  # refit period and origin on the slot numbers: no drift over an hour
        k = np.round((t - t0) / ts)
        if len(np.unique(k)) < 2:
            break
        ts, t0 = (float(v) for v in np.polyfit(k, t, 1))
    slot = np.round((t - t0) / ts).astype(np.int64)
    slot -= slot[0]
    return slot, ts, int(stamps_ns[0])


def _hold(t_query: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Values of samples (t, v) held from each sample's time on; NaN before the first."""
    i = np.searchsorted(t, t_query, side="right") - 1
    out = v[np.clip(i, 0, len(v) - 1)].astype(float)
    out[i < 0] = np.nan
    return out


ANCHOR_TRAVEL_M = 5e-5
"""Longest slide travel between two exact forward-kinematics solutions in :func:`commanded_pose`."""


def commanded_pose(q_cmd: np.ndarray, geom: Geometry, anchor_every: int | None = None) -> np.ndarray:
    """Nominal forward kinematics of commanded slides (N, 6) -> (N, 6) poses, fast for long logs.

    The forward kinematics is solved exactly on every ``anchor_every``-th
    sample (default: as often as keeps the slide travel between exact
    solutions below ANCHOR_TRAVEL_M for 99.9 % of the samples); in between,
    one first-order step from the anchor before it,
    ``c = f(q_a) + J_I(f(q_a))^-1 (q - q_a)`` (eq 19 inverted), whose
    second-order error over 50 um of slide is below 0.1 um and 1 urad.
    """
    from . import kinematics

    q_cmd = np.asarray(q_cmd, float)
    n = len(q_cmd)
    if n == 0:
        return np.empty((0, 6))
    if anchor_every is None:
        step = np.abs(np.diff(q_cmd, axis=0)).max(axis=1) if n > 1 else np.zeros(1)
        fast = float(np.percentile(step, 99.9)) if len(step) else 0.0
        anchor_every = int(np.clip(ANCHOR_TRAVEL_M // fast if fast > 0 else 16, 1, 16))
    idx = np.arange(0, n, anchor_every)
    anchors = kinematics.forward(q_cmd[idx], geom)
    if anchor_every == 1:
        return anchors
    j_inv = np.linalg.inv(kinematics.inverse_jacobian(anchors, geom))  # dp = J_I^-1 dq
    out = np.empty((n, 6))
    chunk = 1 << 18
    for lo in range(0, n, chunk):
        k = np.arange(lo, min(n, lo + chunk)) // anchor_every
        dq = q_cmd[lo:lo + chunk] - q_cmd[idx[k]]
        out[lo:lo + chunk] = anchors[k] + np.einsum("nij,nj->ni", j_inv[k], dq)
    return out


def load_run(path: str | Path, geom: Geometry | None = None) -> LoopData:
    """The loop signals of a run folder (``log.mcap`` inside) or of an MCAP file.

    Slots are mocap frames (capture time ``t_ns``). A control cycle (command,
    estimate, status: published together) belongs to the slot of the latest
    frame the mocap bridge had received when it was published, so ``c_k`` is
    the command computed from frame k (closed loop) and the whole physical
    delay, latency included, lies in the identified plant. The geometry
    defaults to the run's ``config.toml`` robot, else the reference robot.
    Raises ConfigError when the log lacks mocap frames or commands.
    """
    from .recorder import read_topics

    path = Path(path)
    log_path = path / "log.mcap" if path.is_dir() else path
    if not log_path.exists():
        raise ConfigError(f"no log at {str(log_path)!r}")
    if geom is None:
        geom = _run_geometry(log_path.parent)
    data = read_topics(log_path, {"mocap/markers": _Frame, "drives/command": _Command, "estimate": _Estimate,
                                  "control/status": _Status, "sim/truth": _Truth})
    frames = data["mocap/markers"]
    if len(frames.items) < 50:
        raise ConfigError(f"log {str(log_path)!r} has {len(frames.items)} mocap frames; identification needs a run "
                          f"of some seconds (at least 50 frames)")
    cmds = data["drives/command"]
    if len(cmds.items) < 2:
        raise ConfigError(f"log {str(log_path)!r} has no drive commands: nothing was commanded, nothing to identify")

    fr = frames.items
    stamps = np.fromiter((f.stamp_ns for f in fr), np.int64, len(fr))
    order = np.argsort(stamps, kind="stable")
    stamps = stamps[order]
    slot, ts, t0 = _frame_grid(stamps)
    n = int(slot[-1]) + 1
    t_ns = t0 + np.round(np.arange(n) * ts * 1e9).astype(np.int64)

    valid = np.array([f.valid for f in fr], bool)[order].all(axis=1)
    markers = np.array([f.markers_base_m for f in fr], float)[order]
    m = np.full((n, 6), np.nan)
    m[slot[valid]] = pose_from_markers(markers[valid], geom)

    received = np.fromiter((f.received_ns for f in fr), np.int64, len(fr))[order]
    latency = np.fromiter((f.latency_s for f in fr), float, len(fr))[order]
    received = np.where(received > 0, received, stamps + np.round(latency * 1e9).astype(np.int64))
    by_recv = np.argsort(received, kind="stable")
    recv_sorted, recv_slot = received[by_recv], np.maximum.accumulate(slot[by_recv])

    def cycle_slot(t_pub: np.ndarray) -> np.ndarray:
        j = np.searchsorted(recv_sorted, t_pub, side="right") - 1
        return np.where(j >= 0, recv_slot[np.clip(j, 0, None)], -1)

    ct_ns = _times(cmds)
    o = np.argsort(ct_ns, kind="stable")
    q = np.array([c.q_target_m for c in cmds.items], float)[o]
    c = _fill2(_per_slot(cycle_slot(ct_ns[o]), commanded_pose(q, geom), n))
    if not np.isfinite(c).any():
        raise ConfigError(f"log {str(log_path)!r}: no command was published during the mocap frames")

    h = None
    est = data["estimate"]
    if len(est.items) > 1:
        et = _times(est)
        o = np.argsort(et, kind="stable")
        pose = np.array([e.pose for e in est.items], float)[o]
        pose[np.array([e.status == "unhealthy" for e in est.items], bool)[o]] = np.nan
        es = cycle_slot(et[o])
        h = _per_slot(es, pose, n)
        held = _fill2(h)
        none = ~np.isfinite(_per_slot(es, np.ones((len(es), 1)), n)[:, 0])  # slots without any estimate
        h[none] = held[none]

    truth = None
    tr = data["sim/truth"]
    if len(tr.items) > 1:
        tt = np.fromiter((x.stamp_ns for x in tr.items), np.int64, len(tr.items))
        o = np.argsort(tt, kind="stable")
        truth = _hold(t_ns, tt[o], np.array([x.pose for x in tr.items], float)[o])

    mode, kp, ki, steps, target = "", None, None, [], None
    st = data["control/status"]
    if st.items:
        stt = _times(st)
        o = np.argsort(stt, kind="stable")
        items = [st.items[i] for i in o]
        stt = stt[o]
        running = [s for s in items if s.plan_state in ("running", "done")] or items
        mode = running[-1].mode
        kp = np.asarray(running[-1].kp, float)
        ki = np.asarray(running[-1].ki, float)
        sl = cycle_slot(stt)
        target = _fill2(_per_slot(sl, np.array([s.target_pose for s in items], float), n))
        idx = np.array([s.step_index if s.plan_state == "running" else -1 for s in items])
        steps = _step_slots(sl, idx, n)
    return LoopData(ts=ts, t_ns=t_ns, c=c, m=m, h=h, truth=truth, target=target, mode=mode, kp=kp, ki=ki,
                    steps=steps, source=str(log_path))


def _fill2(x: np.ndarray) -> np.ndarray:
    """Forward-fill NaN rows of (N, k) (rows before the first value stay NaN)."""
    ok = np.isfinite(x).all(axis=1)
    if not ok.any():
        return x
    idx = np.where(ok, np.arange(len(x)), -1)
    np.maximum.accumulate(idx, out=idx)
    out = x[np.clip(idx, 0, None)]
    out[idx < 0] = np.nan
    return out


def _times(topic) -> np.ndarray:
    """When each message was published (its publish_ns, else the recorder's receive time), ns."""
    pub = np.fromiter((getattr(x, "publish_ns", 0) for x in topic.items), np.int64, len(topic.items))
    return np.where(pub > 0, pub, topic.log_time_ns)


def _per_slot(slot: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n, ...) grid holding, at each slot, the last value assigned to it, held over slots without one."""
    out = np.full((n,) + values.shape[1:], np.nan)
    last = len(slot) - 1 - np.unique(slot[::-1], return_index=True)[1]
    keep = slot[last] >= 0
    out[slot[last][keep]] = values[last][keep]
    return out


def _step_slots(slots: np.ndarray, step_index: np.ndarray, n: int) -> list[tuple[int, int, int]]:
    """(step index, first slot, end slot) of each plan step, from the slots of control/status messages."""
    out = []
    change = np.flatnonzero(np.diff(step_index) != 0) + 1
    bounds = np.concatenate([[0], change, [len(step_index)]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if step_index[a] < 0 or slots[a] < 0:
            continue
        k0, k1 = int(slots[a]), int(min(slots[b - 1] + 1, n))
        if k1 > k0:
            out.append((int(step_index[a]), k0, k1))
    return out


def _run_geometry(run_dir: Path) -> Geometry:
    cfg = run_dir / "config.toml"
    if cfg.exists():
        from .sysconfig import SystemConfig
        try:
            return SystemConfig(cfg).robot()
        except ConfigError:
            pass
    return Geometry.reference()


# --- the model and its fit ------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class AxisModel:
    """``y = offset + gain (1 - pole) / (1 - pole z^-1) z^-delay c + noise`` for one axis (see the module doc).

    ``noise_std``: standard deviation of the residual (m or rad), ``fit_percent``:
    NRMSE fit of the simulated model to the log, ``gain_se``: standard error
    of the gain, ``excitation``: peak-to-peak commanded motion (m or rad),
    ``coupling`` (6,): gains from the other commanded axes (0 at this axis).
    """

    axis: str
    path: str            # "plant" (c -> mocap) or "feedback" (c -> estimate)
    ts: float            # sample time (s)
    gain: float
    delay_frames: int
    pole: float
    offset: float
    noise_std: float
    fit_percent: float
    gain_se: float
    excitation: float
    samples: int
    coupling: tuple[float, ...] = (0.0,) * 6

    @property
    def index(self) -> int:
        return AXES.index(self.axis)

    @property
    def lag_s(self) -> float:
        """Time constant of the lag (s); 0 without one."""
        return 0.0 if self.pole <= 0 else -self.ts / math.log(self.pole)

    @property
    def delay_s(self) -> float:
        return self.delay_frames * self.ts

    def with_gain(self, gain: float) -> "AxisModel":
        return dataclasses.replace(self, gain=float(gain))

    def tf(self):
        """The model as a python-control discrete transfer function (dt = ts), input c, output y."""
        import control as ct
        # g (1 - a) z^-d / (1 - a z^-1) = g (1 - a) / (z^(d-1) (z - a))
        den = np.polymul([1.0, -self.pole], np.r_[1.0, np.zeros(max(self.delay_frames - 1, 0))])
        num = [self.gain * (1.0 - self.pole)]
        if self.delay_frames == 0:
            num = [self.gain * (1.0 - self.pole), 0.0]
        return ct.tf(num, den, self.ts)

    def simulate(self, c: np.ndarray) -> np.ndarray:
        """The model's response (without offset) to a command sequence c (N,) of this axis."""
        return self.gain * _lag_delay(np.asarray(c, float), self.pole, self.delay_frames)

    def predict(self, c: np.ndarray) -> np.ndarray:
        """The model's output for the commanded pose c (N, 6): offset, this axis and the coupling terms."""
        c = np.asarray(c, float)
        y = self.offset + self.simulate(_fill(c[:, self.index]))
        for j, k in enumerate(self.coupling):
            if k != 0.0 and j != self.index:
                y = y + k * _lag_delay(_fill(c[:, j]), self.pole, self.delay_frames)
        return y


def _lag_delay(u: np.ndarray, a: float, d: int) -> np.ndarray:
    """(1 - a) / (1 - a z^-1) z^-d u, started from rest at u[0] (u before the start held at u[0])."""
    if a > 0:
        v, _ = scipy.signal.lfilter([1.0 - a], [1.0, -a], u, zi=[a * u[0]])
    else:
        v = u.copy()
    if d > 0:
        v = np.concatenate([np.full(d, v[0]), v[:-d]])
    return v


def _fill(x: np.ndarray) -> np.ndarray:
    """NaNs replaced by the previous finite value (the first finite before them)."""
    x = np.asarray(x, float)
    ok = np.isfinite(x)
    if ok.all():
        return x
    if not ok.any():
        return np.zeros_like(x)
    idx = np.where(ok, np.arange(len(x)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = x[idx]
    out[: np.argmax(ok)] = x[np.argmax(ok)]
    return out


def robust_noise(y: np.ndarray) -> float:
    """White-noise standard deviation of a signal from its second differences (median-based, ignores steps)."""
    y = y[np.isfinite(y)]
    if len(y) < 5:
        return float("nan")
    d2 = y[2:] - 2 * y[1:-1] + y[:-2]
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def _search_structure(u: np.ndarray, y: np.ndarray, ok: np.ndarray, max_delay: int,
                      max_rows: int = 200_000, seed: int = 0) -> tuple[int, float]:
    """Delay (1..max_delay) and pole of the lag that best explain y by ``b + g lagdelay(u)`` (least squares).

    The residual of the two-parameter fit is searched over a grid of delays and
    poles, then the pole is refined by golden section. On levels (not
    differences) the measurement noise is white and a command depends only on
    earlier measurements, so the fit is consistent in closed loop too. Long
    logs are searched on a random subset of rows (the regressors are filtered
    over the whole log first).
    """
    rows = np.flatnonzero(ok)
    rows = rows[rows >= max_delay]
    if len(rows) > max_rows:
        rows = np.sort(np.random.default_rng(seed).choice(rows, max_rows, replace=False))
    yr = y[rows] - y[rows].mean()
    yy = yr @ yr

    def costs(a: float) -> np.ndarray:
        v = _lag_delay(u, a, 0)
        out = np.empty(max_delay + 1)
        out[0] = np.inf
        for d in range(1, max_delay + 1):
            x = v[rows - d]
            x = x - x.mean()
            xx = x @ x
            out[d] = yy - (x @ yr) ** 2 / xx if xx > 0 else yy
        return out

    best = (np.inf, 1, 0.0)
    for a in (0.0, 0.3, 0.5, 0.65, 0.75, 0.82, 0.87, 0.9, 0.93, 0.95, 0.97):
        cst = costs(a)
        d = int(np.argmin(cst))
        if cst[d] < best[0]:
            best = (float(cst[d]), d, a)
    _, d, a = best
    # golden section on the pole for the best delay and its neighbours
    gr = (math.sqrt(5) - 1) / 2
    for dd in sorted({max(1, d - 1), d, min(max_delay, d + 1)}):
        lo, hi = max(0.0, a - 0.2), min(0.995, a + 0.2)
        f = lambda aa: costs(aa)[dd]  # noqa: E731
        x1, x2 = hi - gr * (hi - lo), lo + gr * (hi - lo)
        f1, f2 = f(x1), f(x2)
        for _ in range(18):
            if f1 < f2:
                hi, x2, f2 = x2, x1, f1
                x1 = hi - gr * (hi - lo)
                f1 = f(x1)
            else:
                lo, x1, f1 = x1, x2, f2
                x2 = lo + gr * (hi - lo)
                f2 = f(x2)
        aa, fa = (x1, f1) if f1 < f2 else (x2, f2)
        f0 = f(0.0)
        if f0 <= fa:
            aa, fa = 0.0, f0
        if fa < best[0]:
            best = (fa, dd, aa)
    return int(best[1]), float(best[2])


def identify_axis(c: np.ndarray, y: np.ndarray, ts: float, axis: int, path: str = "plant",
                  max_delay: int | None = None, check: bool = True,
                  couple_from: tuple[bool, ...] | None = None) -> AxisModel:
    """Identify one axis' model ``c -> y`` (see the module doc).

    Parameters
    ----------
    c : (N, 6) commanded pose on the frame grid (m, rad); NaN before the first command
    y : (N, 6) or (N,) measured pose (NaN where missing)
    ts : frame period (s)
    axis : 0..5
    max_delay : longest delay searched (frames); default 0.25 s
    check : refuse a badly excited axis (ExcitationError)
    couple_from : (6,) other axes whose commands enter as coupling regressors (default: none)
    """
    name = AXES[axis]
    c = np.asarray(c, float)
    y = np.asarray(y, float)
    y = y[:, axis] if y.ndim == 2 else y
    start = int(np.argmax(np.isfinite(c).all(axis=1)))
    c, y = c[start:], y[start:]
    u = _fill(c[:, axis])
    ok = np.isfinite(y)
    unit, scale = display_unit(axis)
    if ok.sum() < 20:
        raise ExcitationError(name, f"axis {name}: only {int(ok.sum())} usable measurements of {path} output")
    max_delay = max_delay or max(3, int(round(0.25 / ts)))
    noise0 = robust_noise(y)
    ptp = float(np.ptp(u))
    need = MIN_SNR * noise0
    if check and not ptp >= need:
        raise ExcitationError(
            name, f"axis {name} is not excited enough to identify the {path}: commanded motion "
                  f"{ptp * scale:.4g} {unit} peak to peak, needs >= {need * scale:.4g} {unit} "
                  f"({MIN_SNR:g}x its measurement noise {noise0 * scale:.3g} {unit}); "
                  f"use a log with steps on this axis (experiments/identify.toml) or leave it out (--axes)")

    d, a = _search_structure(u, y, ok, max_delay)

    # levels: y = b + g * lagdelay(c_axis) + sum_other gamma_j * lagdelay(c_j)
    cols = [np.ones_like(u)]
    regs = {}
    for j in range(6):
        uj = _fill(c[:, j])
        # coupling only from axes that are themselves excited: a barely moving axis' coefficient is noise
        if j != axis and not (couple_from is not None and couple_from[j] and np.ptp(uj) > 0):
            continue
        regs[j] = len(cols)
        cols.append(_lag_delay(uj, a, d))
    X = np.stack(cols, axis=1)[ok]
    Xc = X - np.r_[0.0, X[:, 1:].mean(axis=0)]  # centred: better conditioned normal equations
    theta, *_ = np.linalg.lstsq(Xc, y[ok], rcond=None)
    resid = y[ok] - Xc @ theta
    dof = max(len(resid) - X.shape[1], 1)
    sigma = float(math.sqrt(resid @ resid / dof))
    g = float(theta[regs[axis]])
    offset = float(theta[0] - X[:, 1:].mean(axis=0) @ theta[1:])
    try:
        cov = np.linalg.inv(Xc.T @ Xc) * sigma**2
        gain_se = float(math.sqrt(max(cov[regs[axis], regs[axis]], 0.0)))
    except np.linalg.LinAlgError:
        gain_se = float("inf")
    coupling = [0.0] * 6
    for j, col in regs.items():
        if j != axis:
            coupling[j] = float(theta[col])
    sim = offset + X[:, 1:] @ theta[1:]
    fit = 100.0 * (1.0 - np.linalg.norm(y[ok] - sim) / max(np.linalg.norm(y[ok] - y[ok].mean()), 1e-300))
    if check and not (abs(g) > 0 and gain_se <= MAX_GAIN_SE * abs(g)):
        raise ExcitationError(
            name, f"axis {name} is not excited enough to identify the {path}: gain {g:.4g} +- {gain_se:.2g} "
                  f"(standard error {100 * gain_se / max(abs(g), 1e-300):.3g} %), needs <= {100 * MAX_GAIN_SE:g} %; "
                  f"commanded motion {ptp * scale:.4g} {unit} peak to peak against noise {sigma * scale:.3g} {unit}")
    return AxisModel(axis=name, path=path, ts=ts, gain=g, delay_frames=int(d), pole=float(a), offset=offset,
                     noise_std=sigma, fit_percent=float(fit), gain_se=gain_se, excitation=ptp,
                     samples=int(ok.sum()), coupling=tuple(coupling))


@dataclasses.dataclass
class Identification:
    """Both paths of each identified axis, and where they came from."""

    plant: dict[str, AxisModel]
    feedback: dict[str, AxisModel]
    ts: float
    source: str
    feedback_signal: str  # "estimate" or "mocap"


def identify(data: LoopData, axes: tuple[str, ...] = AXES, check: bool = True) -> Identification:
    """Identify plant (c -> mocap) and feedback (c -> estimate, or mocap) models for ``axes``.

    Raises ExcitationError for the first axis the log does not excite enough.
    """
    plant, fb = {}, {}
    use_h = data.h is not None and np.isfinite(data.h).any()
    start = int(np.argmax(np.isfinite(data.c).all(axis=1)))
    excited = tuple(bool(np.ptp(_fill(data.c[start:, j])) >= MIN_SNR * robust_noise(data.m[start:, j]))
                    for j in range(6))
    for name in axes:
        if name not in AXES:
            raise ConfigError(f"unknown axis {name!r} (axes are {', '.join(AXES)})")
        i = AXES.index(name)
        plant[name] = identify_axis(data.c, data.m, data.ts, i, "plant", check=check, couple_from=excited)
        fb[name] = (identify_axis(data.c, data.h, data.ts, i, "feedback", check=check, couple_from=excited) if use_h
                    else dataclasses.replace(plant[name], path="feedback"))
    return Identification(plant=plant, feedback=fb, ts=data.ts, source=data.source,
                          feedback_signal="estimate" if use_h else "mocap")


__all__ = ["AXES", "AxisModel", "ExcitationError", "Identification", "LoopData", "commanded_pose",
           "identify", "identify_axis", "load_run", "pose_from_markers", "robust_noise"]
