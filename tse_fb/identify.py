"""System identification of the feedback loop, per pose axis, from a run's log.

Per axis, the commanded pose ``c`` to a measured pose ``y`` (the mocap pose for the plant, the
controller's estimate for the feedback path) is fitted as a gain, a dead time and one lag,
``y_k = b + g (1 - a) / (1 - a z^-1) z^-d c_k + n_k``, with the couplings from the other axes and
the noise. An axis that the log does not excite enough is refused with :class:`ExcitationError`.
The model, the method and its reasoning: docs/tuning.md.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numba
import numpy as np
import scipy.linalg
import scipy.ndimage
import scipy.signal

from .config import ConfigError
from .frames import pose_from_markers
from .geometry import Geometry

AXES = ("x", "y", "z", "roll", "pitch", "yaw")
ROTATION = (False, False, False, True, True, True)

MIN_SNR = 10.0
"""An axis needs a commanded motion (peak to peak) of at least this many noise standard deviations."""
MAX_GAIN_SE = 0.02
"""... and a gain whose standard error is at most this fraction of it."""
QUIET_S = 0.3
"""The noise is measured where the command has not moved (beyond 5 % of its steps) for this long (s)."""


def display_unit(axis: int) -> tuple[str, float]:
    """(unit name, scale from SI) for reports: mm for translations, mrad for rotations."""
    return ("mrad", 1e3) if ROTATION[axis] else ("mm", 1e3)


class ExcitationError(ConfigError):
    """The log does not excite an axis enough to identify it (a user error: give a better log)."""

    def __init__(self, axis: str, message: str):
        super().__init__(message)
        self.axis = axis


# --- the loop's signals from a log --------------------------------------------

def _specs():
    from .log_columns import Field
    return {
        "mocap/markers": (Field("markers_base_m", count=9), Field("valid", "bool", 3), Field("latency_s"),
                          Field("received_ns", "int"), Field("stamp_ns", "int")),
        "drives/command": (Field("q_target_m", count=6), Field("publish_ns", "int")),
        "estimate": (Field("pose", count=6), Field("status", "text"), Field("publish_ns", "int")),
        "control/status": (Field("mode", "text", last=True), Field("target_pose", count=6),
                           Field("kp", count=6, last=True), Field("ki", count=6, last=True),
                           Field("step_index", "int"), Field("plan_state", "text"), Field("publish_ns", "int")),
        "sim/truth": (Field("pose", count=6), Field("stamp_ns", "int")),
        "drives/state": (Field("enabled", "bool"), Field("publish_ns", "int")),
    }


_MODES = ("closed-loop", "open-loop")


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
    left_out: int = 0  # frames left out: drives not enabled, or a command no pose satisfies
    note: str = ""     # what was wrong with the log but left it usable (truncated)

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


ANCHOR_TRAVEL_M = 1e-4
"""Longest slide travel between two exact forward-kinematics solutions in :func:`commanded_pose`."""


def commanded_pose(q_cmd: np.ndarray, geom: Geometry, anchor_every: int | None = None) -> np.ndarray:
    """Nominal forward kinematics of commanded slides (N, 6) -> (N, 6) poses, fast for long logs.

    The forward kinematics is solved exactly on every ``anchor_every``-th
    sample (default: as often as keeps the slide travel between exact
    solutions below ANCHOR_TRAVEL_M for 99.9 % of the samples); in between,
    one first-order step from the anchor before it,
    ``c = f(q_a) + J_I(f(q_a))^-1 (q - q_a)`` (eq 19 inverted), whose
    second-order error over 0.1 mm of slide is below 1 um and 10 urad, far
    below the mocap noise. Worked in chunks: bounded memory on long logs.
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
    out = np.empty((n, 6))
    chunk = anchor_every * (1 << 16)
    for lo in range(0, n, chunk):
        q = q_cmd[lo:lo + chunk]
        idx = np.arange(0, len(q), anchor_every)
        anchors = _forward_or_nan(q[idx], geom)
        if anchor_every == 1:
            out[lo:lo + len(q)] = anchors
            continue
        good = np.isfinite(anchors).all(axis=1)
        j_inv = np.full((len(idx), 6, 6), np.nan)
        if good.any():
            j_inv[good] = np.linalg.inv(kinematics.inverse_jacobian(anchors[good], geom))  # dp = J_I^-1 dq
        k = np.arange(len(q)) // anchor_every
        out[lo:lo + len(q)] = anchors[k] + np.einsum("nij,nj->ni", j_inv[k], q - q[idx][k])
    return out


def _forward_or_nan(q: np.ndarray, geom: Geometry) -> np.ndarray:
    """Forward kinematics of a batch; NaN rows for slides no pose satisfies (a runaway command in a broken
    run), found by halving the batch that raised."""
    from . import kinematics
    try:
        return kinematics.forward(q, geom)
    except kinematics.WorkspaceError:
        if len(q) == 1:
            return np.full((1, 6), np.nan)
        h = len(q) // 2
        return np.concatenate([_forward_or_nan(q[:h], geom), _forward_or_nan(q[h:], geom)])


def _log_prefixes(log_path: Path, limit: int = 2000) -> set[str]:
    """The robot prefixes of the first ``limit`` records' topics (those ending in a known key suffix)."""
    from .log_reader import _guess_prefix, iter_log
    found = set()
    for k, rec in enumerate(iter_log(log_path)):
        g = _guess_prefix(rec.topic)
        if g:
            found.add(g)
        if k >= limit:
            break
    return found


def _check_log_file(log_path: Path, prefix: str | None) -> str:
    """Refuse an empty log, a log of no or another robot; returns a note for a truncated one ('' if whole)."""
    from .log_reader import _MAGIC
    size = log_path.stat().st_size
    if size == 0:
        raise ConfigError(f"log {str(log_path)!r} is empty (0 bytes): the recording never wrote anything")
    with open(log_path, "rb") as f:
        head = f.read(len(_MAGIC))
        f.seek(max(0, size - len(_MAGIC)))
        tail = f.read()
    if head != _MAGIC:
        raise ConfigError(f"log {str(log_path)!r} is not an MCAP log (it does not start with the MCAP magic)")
    try:
        prefixes = _log_prefixes(log_path)
    except Exception as exc:  # a damaged record: say what, not where in the parser
        raise ConfigError(f"log {str(log_path)!r} cannot be read: {exc}") from None
    if not prefixes:
        raise ConfigError(f"log {str(log_path)!r} has no tse-fb robot topics (no <prefix>/mocap/markers, "
                          f"drives/command, ...): not a log of this system")
    if prefix is not None and prefix not in prefixes:
        raise ConfigError(f"log {str(log_path)!r} is of robot prefix {', '.join(sorted(prefixes))!s}, not "
                          f"{prefix!r} (the prefix asked for): tune the log of this robot, or pass --prefix "
                          f"{sorted(prefixes)[0]}")
    if len(prefixes) > 1 and prefix is None:
        raise ConfigError(f"log {str(log_path)!r} holds several robots ({', '.join(sorted(prefixes))}): "
                          f"choose one with --prefix")
    return "" if tail == _MAGIC else "truncated"


def load_run(path: str | Path, geom: Geometry | None = None, prefix: str | None = None) -> LoopData:
    """The loop signals of a run folder (``log.mcap`` inside) or of an MCAP file.

    Slots are mocap frames (capture time ``t_ns``). A control cycle (command,
    estimate, status: published together) belongs to the slot of the latest
    frame the mocap bridge had received when it was published, so ``c_k`` is
    the command computed from frame k (closed loop) and the whole physical
    delay, latency included, lies in the identified plant. The geometry
    defaults to the run's ``config.toml`` robot, else the reference robot.
    Raises ConfigError when the log lacks mocap frames or commands.
    """
    from .log_columns import read_columns, text_code

    path = Path(path)
    log_path = path / "log.mcap" if path.is_dir() else path
    if not log_path.exists():
        raise ConfigError(f"no log at {str(log_path)!r}")
    truncated = _check_log_file(log_path, prefix)
    if geom is None:
        geom = _run_geometry(log_path.parent)
    data = read_columns(log_path, _specs(), prefix)
    fr = data["mocap/markers"]
    cut = " (the log is truncated: the recording stopped early)" if truncated else ""
    if len(fr) == 0:
        raise ConfigError(f"log {str(log_path)!r} has no mocap frames: no feedback signal to identify the plant "
                          f"from (a run without the mocap bridge?){cut}")
    if len(fr) < 50:
        raise ConfigError(f"log {str(log_path)!r} has {len(fr)} mocap frames; identification needs a run of some "
                          f"seconds (at least 50 frames){cut}")
    cmds = data["drives/command"]
    if len(cmds) < 2:
        raise ConfigError(f"log {str(log_path)!r} has no drive commands: nothing was commanded, nothing to identify")

    order = np.argsort(fr["stamp_ns"], kind="stable")
    stamps = fr["stamp_ns"][order]
    slot, ts, t0 = _frame_grid(stamps)
    n = int(slot[-1]) + 1
    t_ns = t0 + np.round(np.arange(n) * ts * 1e9).astype(np.int64)

    valid = fr["valid"].all(axis=1)[order]
    m = np.full((n, 6), np.nan)
    m[slot[valid]] = pose_from_markers(fr["markers_base_m"][order[valid]].reshape(-1, 3, 3), geom)

    received = fr["received_ns"][order]
    received = np.where(received > 0, received, stamps + np.round(fr["latency_s"][order] * 1e9).astype(np.int64))
    by_recv = np.argsort(received, kind="stable")
    recv_sorted, recv_slot = received[by_recv], np.maximum.accumulate(slot[by_recv])
    del fr, received, valid, order, stamps

    def cycle_slot(t_pub: np.ndarray) -> np.ndarray:
        j = np.searchsorted(recv_sorted, t_pub, side="right") - 1
        return np.where(j >= 0, recv_slot[np.clip(j, 0, None)], -1)

    ct_ns = _times(cmds)
    o = np.argsort(ct_ns, kind="stable")
    c = _fill2(_per_slot(cycle_slot(ct_ns[o]), commanded_pose(cmds["q_target_m"][o], geom), n))
    if not np.isfinite(c).any():
        raise ConfigError(f"log {str(log_path)!r}: no command was published during the mocap frames")

    h = None
    est = data["estimate"]
    if len(est) > 1:
        et = _times(est)
        o = np.argsort(et, kind="stable")
        pose = est["pose"][o]
        pose[est["status"][o] == text_code("unhealthy")] = np.nan
        es = cycle_slot(et[o])
        h = _per_slot(es, pose, n)
        held = _fill2(h)
        none = ~np.isfinite(_per_slot(es, np.ones((len(es), 1)), n)[:, 0])  # slots without any estimate
        h[none] = held[none]

    # where the drives were not enabled (stopped: watchdog, fault, estop) the command moves nothing: those
    # frames, and the commands that could not be solved, are left out of the identification
    ds = data["drives/state"]
    off = np.zeros(n, bool)
    if len(ds):
        dt_ns = _times(ds)
        o = np.argsort(dt_ns, kind="stable")
        enabled = _hold(t_ns, dt_ns[o], ds["enabled"][o].astype(float)[:, None])[:, 0]
        off = ~(enabled > 0.5)
        off[: int(np.argmax(enabled > 0.5))] = False  # before the drives came up the plate rests anyway
    bad_c = ~np.isfinite(c).all(axis=1) & (np.arange(n) > int(np.argmax(np.isfinite(c).all(axis=1))))
    drop = off | bad_c
    m[drop] = np.nan
    if h is not None:
        h[drop] = np.nan
    left_out = int(drop.sum())

    truth = None
    tr = data["sim/truth"]
    if len(tr) > 1:
        o = np.argsort(tr["stamp_ns"], kind="stable")
        truth = _hold(t_ns, tr["stamp_ns"][o], tr["pose"][o])

    mode, kp, ki, steps, target = "", None, None, [], None
    st = data["control/status"]
    if len(st):
        stt = _times(st)
        o = np.argsort(stt, kind="stable")
        code = int(st["mode"][-1]) if len(st["mode"]) else 0
        mode = next((name for name in _MODES if text_code(name) == code), "")
        kp, ki = st["kp"][-1].astype(float), st["ki"][-1].astype(float)
        sl = cycle_slot(stt[o])
        target = _fill2(_per_slot(sl, st["target_pose"][o], n))
        running = st["plan_state"][o] == text_code("running")
        steps = _step_slots(sl, np.where(running, st["step_index"][o], -1), n)
    note = ""
    if truncated:
        last = max((i for i, _, _ in steps), default=-1)
        note = (f"the log is truncated (the recording stopped early): using the {n * ts:.1f} s it holds, "
                f"plan steps up to {last}" + (", the last one cut short" if steps else ""))
        if steps:
            steps = steps[:-1]  # the step the cut fell in did not finish
    return LoopData(ts=ts, t_ns=t_ns, c=c, m=m, h=h, truth=truth, target=target, mode=mode, kp=kp, ki=ki,
                    steps=steps, source=str(log_path), left_out=left_out, note=note)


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
    pub = topic["publish_ns"]
    return np.where(pub > 0, pub, topic.log_time_ns)


@numba.njit(cache=True)
def _assign_rows(out, slot, values):
    for i in range(slot.shape[0]):
        if 0 <= slot[i] < out.shape[0]:
            out[slot[i]] = values[i]


def _per_slot(slot: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n, ...) grid holding, at each slot, the last value assigned to it (NaN where none).

    ``slot`` (k,) and ``values`` (k, ...) in time order: a later value overwrites an earlier one.
    """
    out = np.full((n,) + values.shape[1:], np.nan)
    _assign_rows(out.reshape(n, -1), np.ascontiguousarray(slot, np.int64),
                 np.ascontiguousarray(values, float).reshape(len(values), -1))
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

    ``noise_std``: standard deviation of the residual while the command rests
    (the measurement noise, m or rad), ``fit_percent``:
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
    residual_std: float = 0.0  # the fit's residual over the whole log (noise and model error)
    noise_ar: tuple[float, ...] = ()  # the residual's colour: AR coefficients, n_k = sum a_i n_(k-i) + e_k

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

    def poly(self) -> tuple[np.ndarray, np.ndarray]:
        """(numerator, denominator) in z of ``g (1 - a) z^-d / (1 - a z^-1) = g (1 - a) / (z^(d-1) (z - a))``."""
        den = np.zeros(max(self.delay_frames, 1) + 1)
        den[0], den[1] = 1.0, -self.pole
        num = np.array([self.gain * (1.0 - self.pole)] + ([0.0] if self.delay_frames == 0 else []))
        return num, den

    def tf(self):
        """The model as a python-control discrete transfer function (dt = ts), input c, output y."""
        import control as ct
        return ct.tf(*self.poly(), self.ts)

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


NOISE_AR_ORDER = 8


def noise_model(resid: np.ndarray, use: np.ndarray, order: int = NOISE_AR_ORDER) -> tuple[float, ...]:
    """AR coefficients of the residual over the stretches where ``use`` holds (Yule-Walker on their pooled
    autocorrelation).

    The feedback signal's noise is coloured (a Kalman filter's output is low-passed mocap noise, and it
    wanders with the estimated model error, most after a motion); the loop passes low frequencies, so white
    noise of the same variance would understate the plate jitter it causes. () when there is too little data.
    """
    edges = np.flatnonzero(np.diff(np.r_[0, use.astype(np.int8), 0]))
    r = np.zeros(order + 1)
    count = 0
    for a, b in zip(edges[::2], edges[1::2]):
        if b - a < 4 * order:
            continue
        x = resid[a:b] - resid[a:b].mean()
        for k in range(order + 1):
            r[k] += x[:len(x) - k] @ x[k:]
        count += b - a
    if count < 20 * order or r[0] <= 0:
        return ()
    try:
        coef = scipy.linalg.solve_toeplitz(r[:order], r[1:order + 1])
    except np.linalg.LinAlgError:
        return ()
    if np.any(np.abs(np.roots(np.r_[1.0, -coef])) >= 1.0):  # keep only a stable (stationary) model
        return ()
    return tuple(float(v) for v in coef)


def robust_noise(y: np.ndarray) -> float:
    """White-noise standard deviation of a signal from its second differences (median-based, ignores steps)."""
    y = np.asarray(y, float)
    d2 = y[2:] - 2 * y[1:-1] + y[:-2]
    d2 = d2[np.isfinite(d2)]
    if len(d2) < 3:
        return float("nan")
    if len(d2) > 400_000:  # the medians of a long log from a spread subset
        d2 = d2[:: len(d2) // 200_000]
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


POLE_GRID = (0.0, 0.3, 0.5, 0.65, 0.75, 0.82, 0.87, 0.9, 0.93, 0.95, 0.97, 0.985)


def _search_structure(u: np.ndarray, y: np.ndarray, ok: np.ndarray, max_delay: int,
                      max_rows: int = 25_000, seed: int = 0) -> tuple[int, float]:
    """Delay (1..max_delay) and pole of the lag that best explain y by ``b + g lagdelay(u)`` (least squares).

    The residual of the two-parameter fit is evaluated for every delay at once
    on a grid of poles, then the pole is refined by golden section at the best
    delay. On levels (not differences) the measurement noise is white and a
    command depends only on earlier measurements, so the fit stays consistent
    in closed loop. Long logs are searched on a random subset of rows (the
    regressors are filtered over the whole log first).
    """
    if len(u) > 4 * max_rows:
        # a long log: search on evenly spread segments, each after a warm-up stretch for the lag filter
        # (its memory a^warm_up is below 1e-6 for every pole searched), not over the whole log
        seg, warm = 2000, 3000
        starts = np.linspace(warm, len(u) - seg, max(1, 2 * max_rows // seg)).astype(np.int64)
        pos = np.arange(-warm, seg)
        idx = (starts[:, None] + pos[None, :]).ravel()
        inside = np.tile(pos >= max_delay, len(starts))  # v[r - d] then lies in the warmed part
        u, y, ok = u[idx], y[idx], ok[idx] & inside
    rows = np.flatnonzero(ok)
    rows = rows[rows >= max_delay]
    if len(rows) > max_rows:
        rows = np.sort(np.random.default_rng(seed).choice(rows, max_rows, replace=False))
    coarse = rows[::2] if len(rows) > max_rows // 2 else rows  # every delay at once: half the rows do
    delays = np.arange(1, max_delay + 1)

    def costs(a: float, ds: np.ndarray = delays, rows: np.ndarray = rows) -> np.ndarray:
        """Residual sum of squares for each delay in ``ds`` (pole ``a``) over ``rows``."""
        v = _lag_delay(u, a, 0)
        yr = y[rows] - y[rows].mean()
        X = v[rows[:, None] - ds[None, :]]
        X -= X.mean(axis=0)
        xx = np.einsum("ij,ij->j", X, X)
        xy = X.T @ yr
        return np.where(xx > 0, yr @ yr - xy * xy / np.where(xx > 0, xx, 1.0), yr @ yr)

    best = (np.inf, 1, 0.0)
    for a in POLE_GRID:
        c = costs(a, delays, coarse)
        j = int(np.argmin(c))
        if c[j] < best[0]:
            best = (float(c[j]), int(delays[j]), a)
    _, d, a = best
    cost = float(costs(a, np.array([d]))[0])
    # golden section on the pole at that delay and its neighbours (dead time and lag trade off)
    gr = (math.sqrt(5) - 1) / 2
    near = np.array(sorted({max(1, d - 1), d, min(max_delay, d + 1)}))
    f = lambda aa: costs(aa, near)  # noqa: E731
    lo, hi = max(0.0, a - 0.15), min(0.995, a + 0.15)
    x1, x2 = hi - gr * (hi - lo), lo + gr * (hi - lo)
    f1, f2 = f(x1), f(x2)
    for _ in range(12):
        if f1.min() < f2.min():
            hi, x2, f2 = x2, x1, f1
            x1 = hi - gr * (hi - lo)
            f1 = f(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + gr * (hi - lo)
            f2 = f(x2)
    for aa, fa in ((x1, f1), (x2, f2)):
        j = int(np.argmin(fa))
        if fa[j] < cost:
            cost, d, a = float(fa[j]), int(near[j]), aa
    return int(d), float(a)


class _Prepared:
    """What every axis and path of one identification shares: the filled commands from the first one,
    their spans at rest, and the robust noise of each output axis (computed once)."""

    def __init__(self, c: np.ndarray, ts: float):
        self.start = int(np.argmax(np.isfinite(c).all(axis=1)))
        self.c = np.stack([_fill(c[self.start:, j]) for j in range(6)], axis=1)
        self.ptp = np.ptp(self.c, axis=0)
        self.ts = ts
        self._span: dict[int, np.ndarray] = {}
        self._noise: dict[tuple[int, int], float] = {}

    def span(self, axis: int) -> np.ndarray:
        """Range of the command over the last QUIET_S, per sample."""
        if axis not in self._span:
            u = self.c[:, axis]
            w = max(3, int(round(QUIET_S / self.ts)))
            o = (w - 1) // 2
            self._span[axis] = (scipy.ndimage.maximum_filter1d(u, w, origin=o)
                                - scipy.ndimage.minimum_filter1d(u, w, origin=o))
        return self._span[axis]

    def noise(self, y: np.ndarray, axis: int) -> float:
        key = (id(y), axis)
        if key not in self._noise:
            self._noise[key] = robust_noise((y[:, axis] if y.ndim == 2 else y)[self.start:])
        return self._noise[key]


def identify_axis(c: np.ndarray, y: np.ndarray, ts: float, axis: int, path: str = "plant",
                  max_delay: int | None = None, check: bool = True,
                  couple_from: tuple[bool, ...] | None = None, prep: _Prepared | None = None) -> AxisModel:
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
    prep = prep if prep is not None else _Prepared(np.asarray(c, float), ts)
    y_all = np.asarray(y, float)
    y = (y_all[:, axis] if y_all.ndim == 2 else y_all)[prep.start:]
    c = prep.c
    u = c[:, axis]
    ok = np.isfinite(y)
    unit, scale = display_unit(axis)
    if ok.sum() < 20:
        raise ExcitationError(name, f"axis {name}: only {int(ok.sum())} usable measurements of {path} output")
    max_delay = max_delay or max(3, int(round(0.25 / ts)))
    noise0 = prep.noise(y_all, axis)
    ptp = float(np.ptp(u[ok]))  # the commanded motion where the output was measured (drives enabled)
    need = MIN_SNR * noise0
    usable = f" (in the {ok.sum() * ts:.1f} s of usable frames)" if ok.mean() < 0.95 else ""
    if check and not ptp >= need:
        raise ExcitationError(
            name, f"axis {name} is not excited enough to identify the {path}: commanded motion "
                  f"{ptp * scale:.4g} {unit} peak to peak{usable}, needs >= {need * scale:.4g} {unit} "
                  f"({MIN_SNR:g}x its measurement noise {noise0 * scale:.3g} {unit}); "
                  f"use a log with steps on this axis (experiments/identify.toml) or leave it out (--axes)")

    d, a = _search_structure(u, y, ok, max_delay)

    # levels: y = b + g * lagdelay(c_axis) + sum_other gamma_j * lagdelay(c_j), by the normal equations
    # on regressors centred over the measured rows (no n x k design matrix on long logs)
    okf = ok.astype(float)
    nok = float(okf.sum())
    y0 = np.where(ok, y, 0.0)
    ymean = y0.sum() / nok
    yc = np.where(ok, y - ymean, 0.0)
    regs, cols, means = {}, [], []
    for j in range(6):
        # coupling only from axes that are themselves excited: a barely moving axis' coefficient is noise
        if j != axis and not (couple_from is not None and couple_from[j] and prep.ptp[j] > 0):
            continue
        v = _lag_delay(c[:, j], a, d)
        mu = float(v @ okf / nok)
        regs[j] = len(cols)
        cols.append((v - mu) * okf)
        means.append(mu)
    k = len(cols)
    G = np.empty((k, k))
    for i in range(k):
        for j in range(i, k):
            G[i, j] = G[j, i] = cols[i] @ cols[j]
    rhs = np.array([col @ yc for col in cols])
    try:
        G_inv = np.linalg.inv(G)
        theta = G_inv @ rhs
    except np.linalg.LinAlgError:
        G_inv = None
        theta = np.linalg.lstsq(G, rhs, rcond=None)[0]
    rss = max(float(yc @ yc - theta @ rhs), 0.0)  # residual sum of squares of the fit
    sigma = float(math.sqrt(rss / max(nok - k - 1, 1.0)))
    # the measurement noise: the residual where the command has been at rest for a while (the model error of
    # the transients left out); the fit's overall residual is ``sigma``
    resid = yc.copy()
    for t, col in zip(theta, cols):
        resid -= t * col
    span = prep.span(axis)
    quiet = ok & (span <= 0.05 * np.percentile(span[::7], 99.5))
    noise = float(np.sqrt(np.mean(resid[quiet] ** 2))) if quiet.sum() > 20 else sigma
    noise_ar = noise_model(resid, ok)  # the colour of the whole residual: what the feedback would chase
    g = float(theta[regs[axis]])
    offset = float(ymean - np.asarray(means) @ theta)
    gain_se = float(math.sqrt(max(G_inv[regs[axis], regs[axis]], 0.0)) * sigma) if G_inv is not None else math.inf
    coupling = [0.0] * 6
    for j, col in regs.items():
        if j != axis:
            coupling[j] = float(theta[col])
    # the model is simulated from the command (not predicted one step ahead): the fit of its output
    fit = 100.0 * (1.0 - math.sqrt(rss) / max(math.sqrt(float(yc @ yc)), 1e-300))
    if check and not (abs(g) > 0 and gain_se <= MAX_GAIN_SE * abs(g)):
        raise ExcitationError(
            name, f"axis {name} is not excited enough to identify the {path}: gain {g:.4g} +- {gain_se:.2g} "
                  f"(standard error {100 * gain_se / max(abs(g), 1e-300):.3g} %), needs <= {100 * MAX_GAIN_SE:g} %; "
                  f"commanded motion {ptp * scale:.4g} {unit} peak to peak{usable} against noise "
                  f"{sigma * scale:.3g} {unit}")
    return AxisModel(axis=name, path=path, ts=ts, gain=g, delay_frames=int(d), pole=float(a), offset=offset,
                     noise_std=noise, fit_percent=float(fit), gain_se=gain_se, excitation=ptp,
                     samples=int(ok.sum()), coupling=tuple(coupling), residual_std=sigma, noise_ar=noise_ar)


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
    prep = _Prepared(data.c, data.ts)  # once, for every axis and path
    m, h = data.m, data.h
    excited = tuple(bool(prep.ptp[j] >= MIN_SNR * prep.noise(m, j)) for j in range(6))
    for name in axes:
        if name not in AXES:
            raise ConfigError(f"unknown axis {name!r} (axes are {', '.join(AXES)})")
        i = AXES.index(name)
        plant[name] = identify_axis(data.c, m, data.ts, i, "plant", check=check, couple_from=excited, prep=prep)
        fb[name] = (identify_axis(data.c, h, data.ts, i, "feedback", check=check, couple_from=excited, prep=prep)
                    if use_h
                    else dataclasses.replace(plant[name], path="feedback"))
    return Identification(plant=plant, feedback=fb, ts=data.ts, source=data.source,
                          feedback_signal="estimate" if use_h else "mocap")


__all__ = ["AXES", "AxisModel", "ExcitationError", "Identification", "LoopData", "commanded_pose",
           "identify", "identify_axis", "load_run", "robust_noise"]
