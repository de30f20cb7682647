"""The pose filter: an extended Kalman filter fusing mocap markers with the encoder-predicted pose.

It estimates the model error of the nominal kinematics and how that error changes with the model's
pose (42 states, :mod:`estimators.models`), gates each frame with a leave-one-marker-out
retry, acquires from a pose fit of the first full frame, and reports its health. Feed it drive
states and marker frames (from any threads), then ask for the estimate::

    f = PoseFilter(geom, EstimatorConfig())
    f.on_drive_state(q_m, stamp_ns, q_demand_m)      # encoders (m), each SYNC
    f.on_markers(markers_base_m, valid, stamp_ns)    # (3, 3) base frame, capture time
    est = f.estimate(now_ns)                         # pose, covariance, status

No method raises on bad data: a refusal is returned and counted. The design (state, models, gate,
acquisition, late frames, health) is explained in docs/estimator.md.
"""
from __future__ import annotations

import collections
import dataclasses
import math
import threading

import numpy as np
from scipy.stats import chi2

from tse_fb import kinematics
from tse_fb.config import field, from_mapping, non_negative, positive
from tse_fb.frames import PlateFit, fit_pose
from tse_fb.geometry import CENTRE_POSE
from tse_fb.messages import DriveState, MarkerFrame, PoseEstimate

from . import core as filter_core
from .history import EncoderHistory, HistoryError
from .sensitivity import ParameterSensitivity
from .models import (DIM_X, ProcessNoise, gain_input, marker_rows, measure, pose_map, predict_markers,
                     transition)

_NAN6 = np.full(6, np.nan)
# Noise margins of the jump check, pose-fit differences of two frames: 1 mm is > 10 sigma of a fit's position
# from 0.3 mm markers, 0.02 rad > 5 sigma of its rotation (the markers are 0.1 m from the plate centre).
_JUMP_MARGIN = np.array([1e-3] * 3 + [0.02] * 3)
_ROWS_ALL = tuple(marker_rows(v) for v in
                  [(a, b, c) for a in (False, True) for b in (False, True) for c in (False, True)])


def _probability(v) -> str | None:
    return None if 0.0 < v < 1.0 else "must be strictly between 0 and 1"


def _at_least_2(v) -> str | None:
    return None if v >= 2 else "must be >= 2"


def _at_least_1(v) -> str | None:
    return None if v >= 1 else "must be >= 1"


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """Filter core, noises, gate and health limits of :class:`PoseFilter` (TOML table ``[control.estimator]``)."""

    kind: str = field(
        "ekf", doc="filter core: \"ekf\" (extended, estimators.ekf) or \"ukf\" (unscented, estimators.ukf)",
        check=filter_core.check_kind)
    marker_sigma_m: float = field(
        0.3e-3, doc="standard deviation of each marker coordinate from mocap, base frame (m)", check=positive)
    drift_m_per_sqrt_s: float = field(
        2e-6, doc="random-walk density of the position model error in time (m/sqrt(s)); it sets how long the filter "
                  "averages the marker noise at rest (the estimate's sigma about (drift^2 sigma_m^2 / rate)^(1/4)); "
                  "a standing robot's error drifts thermally by about a micrometre a minute, 2e-6 allows 15 um in a "
                  "minute and 120 um in an hour (1e-6 adapted too slowly after a jog whose frames were stamped "
                  "10 ms off)", check=non_negative)
    drift_rad_per_sqrt_s: float = field(
        1e-5, doc="random-walk density of the rotation model error in time (rad/sqrt(s)); 1e-5 allows 0.08 mrad in a "
                  "minute (a micrometre a minute across the 0.1 m plate is 0.01 mrad)", check=non_negative)
    motion_m_per_sqrt_m: float = field(
        6e-4, doc="random-walk density of the position model error per slide travel, beyond what the gain "
                  "error G predicts (m/sqrt(m of sum|dq|))", check=non_negative)
    motion_rad_per_sqrt_m: float = field(
        3e-2, doc="random-walk density of the rotation model error per slide travel, beyond G (rad/sqrt(m))",
        check=non_negative)
    gain_drift_per_sqrt_s: float = field(
        1e-3, doc="random walk of each position gain-error entry d delta_xyz / d f in time (1/sqrt(s))",
        check=non_negative)
    gain_drift_rad_per_m_per_sqrt_s: float = field(
        5e-3, doc="random walk of each rotation gain-error entry d delta_rpy / d f in time (rad/m/sqrt(s))",
        check=non_negative)
    motion_deadband_m: float = field(
        2e-5, doc="the slide path that drives the motion noises counts a slide's motion only beyond a band of this "
                  "width about where it was last counted (m): the closed loop dithers each slide by 10-30 um about its "
                  "set point at rest (30-70 um of path a second), which revisits the same positions, and counted as "
                  "travel it held the estimate's rotation sigma near 0.3 mrad", check=non_negative)
    gain_motion_per_sqrt_m: float = field(
        0.1, doc="random walk of each position gain-error entry per slide travel (1/sqrt(m)); across the workspace "
                 "the simulated plants' gain errors change by up to 0.3 over 0.3 m of slide path", check=non_negative)
    gain_motion_rad_per_m_per_sqrt_m: float = field(
        0.15, doc="random walk of each rotation gain-error entry per slide travel (rad/m/sqrt(m))",
        check=non_negative)
    initial_sigma_m: float = field(
        1e-2, doc="prior standard deviation of the position model error before any frame (m)", check=positive)
    initial_sigma_rad: float = field(
        5e-2, doc="prior standard deviation of the rotation model error before any frame (rad)", check=positive)
    initial_sigma_gain: float = field(
        0.1, doc="prior standard deviation of each position gain-error entry d delta_xyz / d f (m/m); "
                 "0 with zero gain noises: no gain states (a pure random walk of delta)", check=non_negative)
    initial_gain: tuple[float, float, float, float, float, float, float, float, float] = field(
        (0.0,) * 9, doc="prior mean of the position-by-position block of G (m/m, row-major: x y z rows by x y z "
                        "columns): the model's gain error where it is known before any frame, e.g. from tse-fb "
                        "tune's identification (its gains file's model_gain minus identity); zeros: unknown",
        check=lambda v: None if len(v) == 9 and all(math.isfinite(x) and abs(x) < 1.0 for x in v)
        else "must be 9 finite values in (-1, 1)")
    initial_sigma_gain_known: float = field(
        0.01, doc="prior standard deviation of those entries when initial_gain is given (m/m): the identified "
                  "gain holds where it was identified; the simulated plants' gain errors change by about 0.01 "
                  "over a 13 mm jog sequence", check=positive)
    initial_sigma_gain_rad_per_m: float = field(
        0.5, doc="prior standard deviation of each rotation gain-error entry d delta_rpy / d f (rad/m)",
        check=non_negative)
    gain_lever_m: float = field(
        0.5, doc="the gain errors' columns for the model's rotation take it times this length (m), so they share the "
                 "priors and noises of the translation columns: 0.5 rad/m x 0.5 m is a prior of 0.25 rad of rotation "
                 "error per rad of tilt (the simulated plants: up to 0.2 and 0.3); 0: no rotation columns",
        check=non_negative)
    gate_probability: float = field(
        0.999, doc="chi-square probability of the NIS gate; a frame (or subset) above it is rejected",
        check=_probability)
    leave_one_out: bool = field(
        True, doc="when a frame fails the gate, try it without each marker and fuse the best passing subset")
    coast_after_s: float = field(
        0.1, doc="status 'coasting' when the last fused frame was captured longer ago than this (s)",
        check=positive)
    unhealthy_after_s: float = field(
        3.0, doc="status 'unhealthy' when the last fused frame was captured longer ago than this (s)",
        check=positive)
    max_position_sigma_m: float = field(
        2e-3, doc="status 'unhealthy' when the largest position standard deviation exceeds this (m)",
        check=positive)
    drive_timeout_s: float = field(
        0.5, doc="status 'unhealthy' when the newest encoder state is older than this (s)", check=positive)
    capture_time_sigma_s: float = field(
        5e-3, doc="uncertainty of each frame's capture time against the encoder clock (s): a frame taken while the "
                 "plate moves at v counts with an extra variance of (v sigma)^2 along the markers' motion",
        check=non_negative)
    backlash_m: tuple[float, float, float, float, float, float] = field(
        (0.0,) * 6, doc="dead band of each slide's ballscrew nut (m, q order; measure it by a reversal test): the "
                        "model pose is computed from the load side (a play operator on the encoders); zeros: encoders "
                        "as read. Overstating it does more harm than leaving it at 0",
        check=lambda v: None if len(v) == 6 and all(0 <= x < 1e-3 for x in v) else "must be 6 values in [0, 1 mm)")
    history_length: int = field(
        4096, doc="encoder states kept to look up a frame's capture time (samples)", check=_at_least_2)
    max_extrapolation_s: float = field(
        0.05, doc="how far past the newest encoder state a capture time may lie (extrapolated) (s)",
        check=non_negative)
    reset_after_s: float = field(
        1.0, doc="reset the covariance to its prior when every frame for this long was rejected (s)",
        check=positive)
    reset_after_frames: int = field(
        10, doc="... and at least this many consecutive frames were rejected", check=_at_least_1)
    nis_window_frames: int = field(
        100, doc="frames in the moving average of NIS/dof that watches the model's consistency", check=_at_least_1)
    max_mean_nis: float = field(
        3.0, doc="status 'unhealthy' when that average exceeds this (1 when consistent; each frame counts "
                 "at most 10)", check=positive)
    max_marker_abs_m: float = field(
        5.0, doc="workspace box: a marker coordinate beyond +-this (base frame) is refused (m)", check=positive)
    slide_margin_m: float = field(
        0.01, doc="a slide (or its demand) outside [slide_min - this, slide_max + this] is refused (m)",
        check=non_negative)
    max_stamp_ahead_s: float = field(
        1.0, doc="a drive-state or capture stamp later than the receiver's clock by more than this is refused (s)",
        check=positive)
    max_stamp_behind_s: float = field(
        1.0, doc="... or earlier than the receiver's clock by more than this (s)", check=positive)
    max_model_error_m: float = field(
        0.025, doc="plausibility: the model error (mocap pose minus the encoder pose forward(q)) allowed at zero_pose, "
                   "before any frame has confirmed it (m, each axis), beside the model error the model_uncertainty_* "
                   "of the links make there; away from zero_pose it widens with the slide travel "
                   "(model_error_per_travel)", check=positive)
    max_model_error_rad: float = field(
        0.1, doc="... and of rotation (rad, each axis)", check=positive)
    zero_pose: tuple[float, float, float, float, float, float] = field(
        CENTRE_POSE, doc="the pose at which the drives were zeroed ([drives] zero_pose; m, rad): where the nominal "
                         "model is right to within max_model_error_m/_rad",
        check=lambda v: None if len(v) == 6 else "must be 6 numbers")
    model_error_per_travel: float = field(
        0.5, doc="plausibility: the model error may change by at most this fraction of the pose change the slide "
                 "travel can make (|J| |dq|, J the Jacobian of eq 19, each axis), since it was last confirmed; a lead "
                 "error e gives e; the faster change of a link error's near the bottom of the range is the "
                 "model_uncertainty_* term's", check=non_negative)
    model_uncertainty_L_m: float = field(
        0.0165, doc="plausibility: the stated uncertainty of each scissor's L in the model (m; 1 % of the reference "
                    "robot's): the band of allowed model errors also widens by how much the model error such a "
                    "parameter error makes changes with the slide travel (large where the scissors are flat); 0 off",
        check=non_negative)
    model_uncertainty_l0_m: float = field(
        0.0004, doc="... of each scissor's l0 (m; 1 %)", check=non_negative)
    model_uncertainty_d_m: float = field(
        0.003, doc="... of each scissor's slide intersection distance d (m; 1 %)", check=non_negative)
    confirm_tolerance_m: float = field(
        0.01, doc="plausibility: a fused full frame confirms the model error to within this (m, each axis): the "
                  "band of allowed model errors shrinks to the frame's plus and minus this, and then only widens "
                  "with slide travel; a forged stream cannot drag the estimate farther while the plate stands",
        check=positive)
    confirm_tolerance_rad: float = field(
        0.03, doc="... and of rotation (rad, each axis; 12 sigma of a pose fit's rotation from 0.3 mm markers)",
        check=positive)
    max_model_change_m: float = field(
        0.01, doc="plausibility, once a frame is fused: a frame whose plate lies farther than this from the "
                  "encoder pose plus the model error the filter has learnt is refused (m)", check=positive)
    max_model_change_rad: float = field(
        0.03, doc="... or is rotated from it by more than this (rad)", check=positive)
    max_side_error_m: float = field(
        3e-3, doc="plausibility: a frame whose marker triangle's sides differ from the model's (lt, marker offsets) "
                  "by more than this is refused (m); 1.7 mm is a 1 % error of lt = 0.1 m", check=positive)
    jump_speed_factor: float = field(
        1.5, doc="plausibility: a pose jump between frames beyond this times what the slides' speed limit "
                 "(robot max_speed_m_s) allows through the Jacobian, plus the noise margins, is refused",
        check=positive)
    fault_window_s: float = field(
        0.5, doc="a fault is latched when fault_after_frames implausible frames arrive within this (s)",
        check=positive)
    fault_after_frames: int = field(
        10, doc="... this many implausible frames (a sustained mocap/encoder disagreement); only release_fault() "
                "clears it", check=_at_least_1)

    def __post_init__(self):
        problem = filter_core.check_kind(self.kind)
        if problem:
            raise ValueError(f"kind = {self.kind!r} {problem}")
        if not self.unhealthy_after_s > self.coast_after_s:
            raise ValueError(f"unhealthy_after_s ({self.unhealthy_after_s}) must be > coast_after_s "
                             f"({self.coast_after_s})")

    @classmethod
    def from_mapping(cls, table: dict, where: str = "estimator") -> "EstimatorConfig":
        """Build from a TOML table, refusing unknown keys and bad values (ConfigError names the field)."""
        return from_mapping(cls, table, where)


@dataclasses.dataclass(frozen=True, slots=True)
class FuseResult:
    """What :meth:`PoseFilter.on_markers` did with one frame.

    ``fused``: the state was updated. ``used[i]``: marker i entered the update.
    ``rejected[i]``: marker i was valid but left out by the gate. ``nis`` and
    ``dof``: the NIS of the fused subset and its dimension (of the full valid
    set if the frame was rejected; 0 if refused). ``reason``: empty when all
    valid markers were fused, else why not.
    """

    fused: bool
    used: tuple[bool, bool, bool]
    rejected: tuple[bool, bool, bool]
    nis: float
    dof: int
    reason: str


@dataclasses.dataclass(frozen=True, slots=True)
class Estimate:
    """The pose estimate at a given time (:meth:`PoseFilter.estimate`).

    ``pose`` (6,): plate pose, base frame (m, rad); NaN before any encoder
    state. ``cov_pose`` (6, 6): its covariance (m^2, rad^2). ``status``: "ok",
    "coasting" or "unhealthy"; ``reason`` says why when not "ok".
    ``stamp_ns``: the encoder stamp the pose refers to. ``source_stamp_ns``:
    capture time of the last fused mocap frame (0 if none).
    """

    pose: np.ndarray
    cov_pose: np.ndarray
    status: str
    reason: str
    stamp_ns: int
    source_stamp_ns: int

    def __iter__(self):  # ``pose, cov, status = f.estimate(now)``
        return iter((self.pose, self.cov_pose, self.status))


@dataclasses.dataclass
class Counters:
    """What the filter has done since it started (all counts)."""

    drive_states: int = 0
    frames_received: int = 0
    frames_fused: int = 0
    frames_partial: int = 0  # fused with fewer markers than were valid (leave-one-out)
    frames_rejected: int = 0  # failed the gate as a whole
    frames_implausible: int = 0  # refused as physically impossible (triangle, encoder pose, jump)
    faults: int = 0  # faults latched (sustained implausible frames)
    markers_rejected: int = 0  # left out of otherwise fused frames
    resets: int = 0
    initialisations: int = 0  # states taken from a full frame's pose fit (start, and after each reset)
    refusals: dict[str, int] = dataclasses.field(default_factory=dict)  # category -> count

    @property
    def refused(self) -> int:
        return sum(self.refusals.values())


class PoseFilter:
    """Kalman filter of the plate pose from encoders, kinematics and mocap markers.

    The aid source around a filter core (:mod:`estimators.core`, kind ``config.kind``): it decides
    what to fuse, gates it, acquires and resets, and reports health; the core predicts and updates.

    Parameters
    ----------
    geom : tse_fb.geometry.Geometry
        The nominal geometry the kinematics use.
    config : EstimatorConfig
        Noises, gate and health limits.
    """

    def __init__(self, geom, config: EstimatorConfig | None = None):
        # The model's forward kinematics without its alpha hard stops (halfway to 0 and to 90 deg), its slide travel
        # widened by slide_margin_m: those are the real robot's limits, checked on commands; an uncalibrated model
        # reads the encoders of a real scissor inside its stops as beyond them near the bottom of the range (7 deg
        # off at 0.4 m on the doubled plant), and a lead error puts the encoders' travel off the model's.
        m = config.slide_margin_m if config is not None else EstimatorConfig().slide_margin_m
        self.geom = dataclasses.replace(geom, alpha_min=0.5 * geom.alpha_min,
                                        alpha_max=0.5 * (geom.alpha_max + 0.5 * math.pi),
                                        slide_min=geom.slide_min - m, slide_max=geom.slide_max + m)
        self._plate_fit = PlateFit(geom)
        self._disagreement = ""  # why the frame being fused disagrees with the learnt model error ("" if not)
        self.config = cfg = config if config is not None else EstimatorConfig()
        self.counters = Counters()
        self.last_refusal = ""
        self._lock = threading.Lock()
        self._history = EncoderHistory(cfg.history_length, int(round(cfg.max_extrapolation_s * 1e9)),
                                      cfg.backlash_m, cfg.motion_deadband_m)
        self._P0 = np.diag([cfg.initial_sigma_m ** 2] * 3 + [cfg.initial_sigma_rad ** 2] * 3
                           + [cfg.initial_sigma_gain ** 2] * 18 + [cfg.initial_sigma_gain_rad_per_m ** 2] * 18)
        # the prior of G's position block: known (initial_gain, e.g. from tse-fb tune) or zero and wide
        self._x0 = np.zeros(DIM_X)
        if any(cfg.initial_gain):
            for k, g in enumerate(cfg.initial_gain):
                j = 6 + 6 * (k // 3) + k % 3  # G[i, j] sits at x[6 + 6 i + j]
                self._x0[j] = g
                self._P0[j, j] = cfg.initial_sigma_gain_known ** 2
        self._core = filter_core.make(cfg.kind, self._P0, self._x0)
        self._Q = np.zeros((DIM_X, DIM_X))  # process noise and transition, rewritten in place each frame
        self._F = np.eye(DIM_X)
        self._var_marker = cfg.marker_sigma_m ** 2
        self._R = {m: np.eye(m) * self._var_marker for m in (3, 6, 9)}
        self._ALL = np.arange(9)
        # _LOO[k][j]: rows of a k-marker innovation without its j-th marker.
        self._LOO = {k: [np.array([r for r in range(3 * k) if r // 3 != j]) for j in range(k)] for k in (2, 3)}
        self._gate = {m: float(chi2.ppf(cfg.gate_probability, m)) for m in (3, 6, 9)}
        self._noise = ProcessNoise.from_config(cfg)
        self._t_fix_ns: int | None = None  # time the state refers to
        self._path_fix = 0.0  # cumulative slide path at that time (m)
        self._f_fix: np.ndarray | None = None  # forward(q) at that time (m, rad); None before the first frame
        self._t_frame_ns: int | None = None  # capture time of the last frame considered (fused or rejected)
        self._last_fused_ns: int | None = None  # capture time of the last fused frame
        self._last_nis = 0.0
        self._last_dof = 0
        self._consecutive_rejected = 0
        self._acquiring = True  # no frame fused yet (or reset): initialise from a full frame's pose fit
        self._acquire_problem = ""  # why the last acquisition fit failed
        self._mean_nis = 1.0  # moving average of NIS/dof (1 for a consistent filter)
        self._envelope: np.ndarray | None = None  # largest pose covariance reported since the last fused frame
        self._envelope_key = -1  # frames_fused when it was started
        self._p_guess: np.ndarray | None = None  # last forward solution, Newton's start
        self._model_key = -1  # history.count the cached forward pose belongs to
        self._model_pose: np.ndarray | None = None
        self._model_error = ""
        self._status = ("unhealthy", "no estimate computed yet")  # of the last estimate() call
        self._last_plausible: tuple[int, np.ndarray] | None = None  # (capture time, pose fit) of a full frame
        self._implausible_ns: collections.deque[int] = collections.deque()  # capture times in fault_window_s
        self._fault = ""  # latched: why (empty when none); only release_fault() clears it
        self._last_implausible = ""  # why the latest implausible frame was
        self._reset_reason = ""  # why the state was last reset to acquisition by a non-finite step
        self._slide_lo = self.geom.slide_min
        self._slide_hi = self.geom.slide_max
        # The band of model errors the slide travel allows (docs/estimator.md, plausibility): per axis lo..hi,
        # and the slides and model pose where it was last widened. It starts at zero_pose.
        self._band_prior = np.array([cfg.max_model_error_m] * 3 + [cfg.max_model_error_rad] * 3)
        self._band_tol = np.array([cfg.confirm_tolerance_m] * 3 + [cfg.confirm_tolerance_rad] * 3)
        try:
            self._q_zero = np.asarray(kinematics.inverse(np.asarray(cfg.zero_pose, dtype=float), geom), dtype=float)
        except ValueError as exc:
            raise ValueError(f"estimator zero_pose = {list(cfg.zero_pose)} is not reachable: {exc}") from None
        self._frame_d: np.ndarray | None = None  # this frame's pose fit minus the encoder pose (full frames)
        self._sensitivity = ParameterSensitivity(geom, cfg.model_uncertainty_L_m, cfg.model_uncertainty_l0_m,
                                                 cfg.model_uncertainty_d_m)
        # The drives are zeroed by their slides, not by the plate: at zero_pose the stated link uncertainties alone
        # may put the plate sum_k |S_k| sigma_k from forward(q) (24 mm of z at the centre pose for 1 % each), on top
        # of max_model_error_m. Translation only: the tilt terms take each scissor's errors as independent, far more
        # than a robot's three scissors differ, and max_model_error_rad stays the rotation's bound.
        self._j_pose = None
        self._s_zero = self._band_sensitivity(np.asarray(cfg.zero_pose, dtype=float))  # every reset starts here
        if self._s_zero is not None:
            self._band_prior[:3] += np.abs(self._s_zero[:3]).sum(axis=1)
        self._reset_band()
        self._inputs = 0  # inputs taken (drive states and frames): an estimate is cached per (now, inputs)
        self._last_estimate: tuple[int, int, Estimate] | None = None

    # ------------------------------------------------------------------ inputs
    def _refuse(self, category: str, detail: str) -> None:
        self.counters.refusals[category] = self.counters.refusals.get(category, 0) + 1
        self.last_refusal = f"{category}: {detail}"

    def on_drive_state(self, q_m, stamp_ns: int, q_demand_m=None, now_ns: int | None = None) -> bool:
        """Record the slides' encoder positions ``q_m`` (6,) m at host time ``stamp_ns``.

        ``q_demand_m`` (6,) m, optional: the position demand the drives latched at that instant,
        where they will be one period later (CSP). A mocap frame captured after ``stamp_ns`` that
        arrives before the next state is then fused against the slides' motion toward it.

        ``now_ns``: the receiver's clock; given, a stamp outside ``[now - max_stamp_behind_s,
        now + max_stamp_ahead_s]`` is refused.

        Returns False (and counts the reason) for a non-finite, mis-shaped or out-of-travel q or
        demand, a stamp out of range or of the clock window, or a stamp not newer than the previous one.
        """
        with self._lock:
            try:
                q = np.asarray(q_m, dtype=float).reshape(6)
                stamp = int(stamp_ns)
                demand = None if q_demand_m is None or len(q_demand_m) == 0 else (
                    np.asarray(q_demand_m, dtype=float).reshape(6))
            except (TypeError, ValueError, OverflowError) as exc:
                self._refuse("bad drive state", f"q_m (and q_demand_m) must be 6 numbers and stamp_ns an "
                                                f"integer ({exc})")
                return False
            problem = self._stamp_problem("drive state", stamp, now_ns)
            if problem:
                self._refuse(*problem)
                return False
            for name, v in (("q_m", q), ("q_demand_m", demand)):
                if v is not None and not np.isfinite(v).all():
                    bad = int(np.flatnonzero(~np.isfinite(v))[0])
                    self._refuse("non-finite drive state", f"{name}[{bad}] = {float(v[bad])!r}")
                    return False
                if v is not None and not ((v >= self._slide_lo) & (v <= self._slide_hi)).all():
                    bad = int(np.flatnonzero((v < self._slide_lo) | (v > self._slide_hi))[0])
                    self._refuse("drive state out of travel", f"{name}[{bad}] = {float(v[bad])!r} m outside "
                                                              f"[{self._slide_lo!r}, {self._slide_hi!r}] m")
                    return False
            if self._history.count and stamp <= self._history.newest_stamp_ns:
                self._refuse("stale drive state", f"stamp_ns {stamp} is not after the previous "
                                                  f"{self._history.newest_stamp_ns}")
                return False
            self._history.append(q, stamp, demand)
            self.counters.drive_states += 1
            self._inputs += 1
            # The model pose of this sample, now rather than when a mocap frame needs it: the
            # frame's fuse then interpolates it (and its rate) instead of solving forward kinematics.
            p = self._model_now()
            self._history.set_newest_pose(p if not self._model_error else _NAN6, self._demand_pose(p))
            if self._t_fix_ns is None:
                self._t_fix_ns = stamp
                self._path_fix = 0.0
            return True

    def on_markers(self, markers_base_m, valid, stamp_ns: int, now_ns: int | None = None) -> FuseResult:
        """Fuse one mocap frame captured at ``stamp_ns`` (host clock).

        A frame is refused when a value is out of bounds (workspace box, stamp outside the window of
        ``now_ns`` when given) or when it is physically impossible (:meth:`_implausible`);
        ``fault_after_frames`` impossible frames within ``fault_window_s`` latch a fault
        (:attr:`fault`) that only :meth:`release_fault` clears.

        Parameters
        ----------
        markers_base_m : (3, 3) array_like
            Apex markers 1..3, base frame (m); rows where ``valid`` is false are ignored.
        valid : (3,) bools
            Which markers Motive saw.
        stamp_ns : int
            Capture time (mid-exposure) on the host clock (ns).
        """
        with self._lock:
            self.counters.frames_received += 1
            self._inputs += 1
            try:
                return self._on_markers(markers_base_m, valid, stamp_ns, now_ns)
            except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
                # A kinematics or linear-algebra failure must not escape into the control loop.
                self._refuse("update failed", f"{type(exc).__name__}: {exc}")
                return FuseResult(False, (False,) * 3, (False,) * 3, 0.0, 0, self.last_refusal)

    def feed(self, msg):
        """Feed a :class:`~tse_fb.messages.DriveState` or :class:`~tse_fb.messages.MarkerFrame` message."""
        if isinstance(msg, MarkerFrame):
            return self.on_markers(msg.markers_base_m, msg.valid, msg.stamp_ns)
        if isinstance(msg, DriveState):
            return self.on_drive_state(msg.q_m, msg.stamp_ns, msg.q_demand_m)
        raise TypeError(f"PoseFilter.feed takes DriveState or MarkerFrame, got {type(msg).__name__}")

    def _demand_pose(self, p: np.ndarray) -> np.ndarray | None:
        """forward() of the newest sample's demand, from its own pose (one or two Newton steps);
        None without a demand, or where either solution fails."""
        d = self._history.newest_demand
        if d is None or self._model_error:
            return None
        q, _, _ = self._history.newest()
        if np.array_equal(d, q):
            return p
        try:
            pd = np.asarray(kinematics.forward(d, self.geom, guess=p), dtype=float)
        except ValueError:  # WorkspaceError included: extrapolate along the last segment instead
            return None
        return pd if np.isfinite(pd).all() else None

    def _refused(self, category: str, detail: str) -> FuseResult:
        self._refuse(category, detail)
        return FuseResult(False, (False,) * 3, (False,) * 3, 0.0, 0, self.last_refusal)

    def _stamp_problem(self, what: str, stamp: int, now_ns) -> tuple[str, str] | None:
        """(category, detail) if ``stamp`` is no int64 time or lies outside the window of ``now_ns``."""
        if not 0 <= stamp < 2 ** 63:
            return f"{what} stamp out of range", f"stamp_ns = {stamp} is not in [0, 2^63)"
        if now_ns is None:
            return None
        ahead_s = (stamp - int(now_ns)) * 1e-9
        cfg = self.config
        if not -cfg.max_stamp_behind_s <= ahead_s <= cfg.max_stamp_ahead_s:
            return (f"{what} stamp outside the clock window",
                    f"stamp_ns = {stamp} is {ahead_s:+.3f} s from the receiver's clock (allowed "
                    f"-{cfg.max_stamp_behind_s} .. +{cfg.max_stamp_ahead_s} s)")
        return None

    def _implausible(self, z: np.ndarray, ok, rows: np.ndarray, p_model: np.ndarray, q_c: np.ndarray,
                     stamp: int) -> str:
        """Why the frame is physically impossible, or "" (docs/estimator.md, plausibility).

        Checked in order: the triangle of the valid markers against the model's (``max_side_error_m``);
        the plate against the encoder pose ``p_model`` plus the band of model errors the slide travel since
        the last confirmation allows (:meth:`_widen_band`; a pose fit of a full frame, each marker of a
        partial one); the pose fit's jump from the last plausible full frame against what the slides' speed limit
        allows in the time, through the inverse of the inverse Jacobian (eq 19), plus noise margins.
        """
        cfg = self.config
        idx = [i for i in range(3) if ok[i]]
        zm = np.zeros((3, 3))
        zm[idx] = z.reshape(-1, 3)
        mm = np.asarray(kinematics.markers(p_model, self.geom), dtype=float)
        pairs = [(i, j) for i, j in ((0, 1), (1, 2), (2, 0)) if ok[i] and ok[j]]
        first, second = [i for i, _ in pairs], [j for _, j in pairs]
        meas = np.sqrt(((zm[first] - zm[second]) ** 2).sum(axis=1))  # side lengths, one array op
        model = np.sqrt(((mm[first] - mm[second]) ** 2).sum(axis=1))
        sides_off = int((np.abs(meas - model) > cfg.max_side_error_m).sum())
        if len(pairs) == 3 and sides_off == 3:  # one stray marker spoils two sides: that is the gate's to drop
            return (f"the markers do not fit the plate model: sides 1-2, 2-3, 3-1 measured "
                    f"{', '.join(f'{v * 1e3:.2f}' for v in meas)} mm, model "
                    f"{', '.join(f'{v * 1e3:.2f}' for v in model)} mm (tolerance max_side_error_m "
                    f"{cfg.max_side_error_m * 1e3:.2f} mm; check lt, marker_offsets_plate, marker labels)")
        abs_j = self._abs_jacobian(p_model)
        self._widen_band(q_c, p_model, abs_j)
        lo, hi = self._band_lo, self._band_hi
        if rows.size < 9 or sides_off:
            # No pose fit (partial frame, or one marker off the triangle): each marker against where the encoders
            # and the middle of the band put it. One marker off is a stray for the gate's leave-one-out; all but
            # one off is not the plate.
            half = 0.5 * (hi - lo)
            mc = np.asarray(kinematics.markers(p_model + 0.5 * (lo + hi), self.geom), dtype=float)
            off = []
            for i in idx:
                lever = float(np.linalg.norm(mc[i] - p_model[:3]))
                bound = float(np.linalg.norm(half[:3])) + lever * float(np.linalg.norm(half[3:]))
                dist = float(np.linalg.norm(zm[i] - mc[i]))
                if dist > bound:
                    off.append(f"marker {i + 1} {dist * 1e3:.2f} mm (allowed {bound * 1e3:.2f} mm)")
            if len(off) >= min(2, len(idx)):
                return (f"{', '.join(off)} from where the encoders put them, with the model errors the slide travel "
                        f"allows (confirm_tolerance_m/_rad, model_error_per_travel)")
            return ""
        p_fit = self._plate_fit(zm)  # the least-squares pose of the three markers (closed form)
        if not np.isfinite(p_fit).all():
            return "the markers give no pose (pose fit failed)"
        d = p_fit - p_model
        out = np.maximum(lo - d, d - hi)  # > 0 outside the band
        if (out > 0.0).any():
            k = int(np.argmax(out / self._band_tol))
            pos, rot = float(np.linalg.norm(d[:3])), float(np.linalg.norm(d[3:]))
            unit, scale = ("mm", 1e3) if k < 3 else ("deg", math.degrees(1.0))
            return (f"the plate is {pos * 1e3:.2f} mm and {math.degrees(rot):.3f} deg from the encoder pose, "
                    f"{'x y z roll pitch yaw'.split()[k]} error {d[k] * scale:.2f} {unit} outside the "
                    f"{lo[k] * scale:.2f} .. {hi[k] * scale:.2f} {unit} the slide travel allows since it was "
                    f"confirmed (confirm_tolerance_m/_rad, model_error_per_travel {cfg.model_error_per_travel:g})")
        self._frame_d = d
        if not self._acquiring:
            d = p_fit - (p_model + pose_map(self._motion(p_model)) @ self._core.x)
            pos, rot = float(np.linalg.norm(d[:3])), float(np.linalg.norm(d[3:]))
            if pos > cfg.max_model_change_m or rot > cfg.max_model_change_rad:
                # Possible (inside the model-error bounds above) but not what the filter has learnt: refused like
                # a gate rejection, so that a filter that lags a model error changing over a long move resets and
                # reacquires (within the bounds above) instead of latching a fault.
                self._disagreement = (
                    f"the plate is {pos * 1e3:.2f} mm and {math.degrees(rot):.3f} deg from the encoder pose plus "
                    f"the learnt model error (bounds max_model_change_m {cfg.max_model_change_m * 1e3:.2f} mm, "
                    f"max_model_change_rad {math.degrees(cfg.max_model_change_rad):.3f} deg)")
        last = self._last_plausible
        if last is not None and stamp > last[0]:
            dt = (stamp - last[0]) * 1e-9 + 2.0 * cfg.capture_time_sigma_s
            speed = abs_j.sum(axis=1) * (self.geom.actuators.max_speed_m_s * cfg.jump_speed_factor)
            bound = speed * dt + _JUMP_MARGIN
            jump = np.abs(p_fit - last[1])
            if (jump > bound).any():
                k = int(np.argmax(jump / bound))
                unit, scale = ("mm", 1e3) if k < 3 else ("deg", math.degrees(1.0))
                return (f"the pose jumped {jump[k] * scale:.2f} {unit} in {(stamp - last[0]) * 1e-6:.1f} ms along "
                        f"{'x y z roll pitch yaw'.split()[k]}; the slides can move it at most {bound[k] * scale:.2f} "
                        f"{unit} (slide speed limit through the Jacobian, plus noise margins)")
        self._last_plausible = (stamp, p_fit)
        return ""

    def _abs_jacobian(self, p_model: np.ndarray) -> np.ndarray:
        """|J| (6, 6), J = J_I^-1 (eq 19) at the encoder pose: row k times |dq| is the most pose coordinate k can
        change for slide moves dq (solved every frame: near the bottom of the range the gear ratios change fast).
        Keeps J and the pose for :meth:`_band_sensitivity`."""
        J_I = np.asarray(kinematics.inverse_jacobian(p_model, self.geom), dtype=float)
        self._j_inv = np.linalg.inv(J_I)
        self._j_pose = p_model
        return np.abs(self._j_inv)

    def _band_sensitivity(self, p_model: np.ndarray) -> np.ndarray | None:
        """S sigma (6, n) at the model pose: the model error the stated parameter uncertainties make there."""
        if self._j_pose is not p_model:
            self._abs_jacobian(p_model)
        return self._sensitivity.of(p_model, self._j_inv)

    def _reset_band(self) -> None:
        """The band before any confirmation: max_model_error_m/_rad (plus, in translation, the model error the
        stated link uncertainties make there) about zero at zero_pose."""
        self._band_lo, self._band_hi = -self._band_prior.copy(), self._band_prior.copy()
        self._band_q = self._q_zero.copy()
        self._band_pose = np.asarray(self.config.zero_pose, dtype=float)
        self._band_s = self._s_zero

    def _widen_band(self, q: np.ndarray, p_model: np.ndarray, abs_j: np.ndarray) -> None:
        """Widen the band for the slide travel dq since it was last widened: by model_error_per_travel x |J| |dq|
        (a gain error of the model), plus by how much the model error the stated parameter uncertainties make
        changed, sum_k |S_k(now) - S_k(then)| sigma_k (estimators/sensitivity.py: it grows fast where the
        scissors flatten, where a linear-in-travel bound fell short).

        Frames come every few ms, so dq is small and |J| at the frame's pose serves. Over a long way (the first
        frame, far from zero_pose; after an outage during a move) |J| and S are integrated along the straight
        slide path, in steps of 2 mm of the slide that moved most: near the bottom of the range the gear ratios
        change fast.
        """
        frac = self.config.model_error_per_travel
        dq = np.abs(q - self._band_q)
        if dq.max() > 0.0:
            n = int(min(200, math.ceil(dq.max() / 2e-3)))
            s_now = self._band_sensitivity(p_model)
            inc = frac * (abs_j @ dq)
            if s_now is not None and self._band_s is not None:
                inc = inc + np.abs(s_now - self._band_s).sum(axis=1)
            if n > 1:
                total, guess, s_prev = np.zeros(6), self._band_pose, self._band_s
                try:
                    for k in range(n):
                        qk = self._band_q + ((k + 1.0) / n) * (q - self._band_q)
                        guess = (p_model if k == n - 1 else
                                 np.asarray(kinematics.forward(qk, self.geom, guess=guess), dtype=float))
                        total += frac * (self._abs_jacobian(guess) @ (dq / n))
                        s_k = s_now if k == n - 1 else self._band_sensitivity(guess)
                        if s_k is not None and s_prev is not None:
                            total += np.abs(s_k - s_prev).sum(axis=1)
                        s_prev = s_k
                    inc = np.maximum(inc, total)
                except (ValueError, np.linalg.LinAlgError):  # a path through a singularity: the ends' only
                    pass
            self._band_lo = self._band_lo - inc
            self._band_hi = self._band_hi + inc
            self._band_s = s_now
        self._band_q = q.copy()
        self._band_pose = p_model

    def _confirm_band(self) -> None:
        """A fused full frame confirms the model error: the band shrinks to within confirm_tolerance of it.

        Intersected with the band as it was (never re-centred): while the slides stand the band only shrinks, so
        frames that creep away from the genuine ones leave it after confirm_tolerance at most."""
        d, self._frame_d = self._frame_d, None
        if d is None:
            return
        self._band_lo = np.maximum(self._band_lo, d - self._band_tol)
        self._band_hi = np.maximum(self._band_lo, np.minimum(self._band_hi, d + self._band_tol))

    @property
    def model_error_band(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (6,) m, rad: the model errors (pose fit minus forward(q)) a frame may show and be plausible."""
        with self._lock:
            return self._band_lo.copy(), self._band_hi.copy()

    def _implausible_frame(self, stamp: int, problem: str) -> FuseResult:
        """Refuse a physically impossible frame; latch a fault when they keep coming."""
        cfg = self.config
        self.counters.frames_implausible += 1
        self._refuse("implausible frame", problem)
        self._last_implausible = problem
        times = self._implausible_ns
        times.append(stamp)
        newest = max(times)
        while times and times[0] < newest - int(cfg.fault_window_s * 1e9):
            times.popleft()
        if not self._fault and len(times) >= cfg.fault_after_frames:
            self._fault = (f"{len(times)} physically impossible mocap frames within {cfg.fault_window_s} s, "
                           f"the last: {problem}")
            self.counters.faults += 1
        return FuseResult(False, (False,) * 3, (False,) * 3, 0.0, 0, f"implausible frame refused: {problem}")

    def _check_finite(self, stage: str) -> bool:
        """True if the state is finite after ``stage``; else reset to acquisition, with the reason kept."""
        x, P = self._core.x, self._core.P
        if np.isfinite(x).all() and np.isfinite(P).all():
            return True
        self._reset_reason = (f"filter state not finite after {stage} (x {int((~np.isfinite(x)).sum())}, "
                              f"P {int((~np.isfinite(P)).sum())} non-finite entries): reset to acquisition")
        self._refuse("non-finite state", self._reset_reason)
        self._core.reset(self._x0.copy(), self._P0)
        self._acquiring = True
        self.counters.resets += 1
        return False

    @property
    def fault(self) -> str:
        """The latched fault (why mocap and encoders disagree beyond the model's bounds), "" when none."""
        return self._fault

    def release_fault(self) -> str:
        """The operator's release: clear a latched fault; returns the fault that was cleared ("" if none)."""
        with self._lock:
            was, self._fault = self._fault, ""
            self._implausible_ns.clear()
            if was:
                self._reset_band()  # the operator vouches for the data: the band starts again from zero_pose
            self._inputs += 1
            return was

    def _on_markers(self, markers_base_m, valid, stamp_ns, now_ns=None) -> FuseResult:
        cfg = self.config
        try:
            m = np.asarray(markers_base_m, dtype=float).reshape(9)
            ok = tuple(bool(v) for v in valid)
            stamp = int(stamp_ns)
        except (TypeError, ValueError, OverflowError) as exc:
            return self._refused("bad frame", f"markers_base_m must be 3x3 numbers, valid 3 bools ({exc})")
        if len(ok) != 3:
            return self._refused("bad frame", f"valid must have 3 entries, got {len(ok)}")
        rows = _ROWS_ALL[4 * ok[0] + 2 * ok[1] + ok[2]]
        if rows.size == 0:
            return self._refused("no valid marker", "frame has no valid marker")
        z = m[rows]
        if not np.isfinite(z).all():
            i = int(rows[np.flatnonzero(~np.isfinite(z))[0]])
            return self._refused("non-finite marker", f"marker {i // 3 + 1} coordinate {i % 3} = {float(m[i])!r}")
        if (np.abs(z) > cfg.max_marker_abs_m).any():
            i = int(rows[np.flatnonzero(np.abs(z) > cfg.max_marker_abs_m)[0]])
            return self._refused("marker out of workspace", f"marker {i // 3 + 1} coordinate {i % 3} = "
                                                            f"{float(m[i])!r} m beyond +-{cfg.max_marker_abs_m} m")
        problem = self._stamp_problem("frame", stamp, now_ns)
        if problem:
            return self._refused(*problem)
        if self._history.count == 0:
            return self._refused("no encoder state", "no drive state received yet")
        try:
            q_c, path_c, p_model, v_model = self._history.at(stamp, with_pose=True)
        except HistoryError as exc:
            return self._refused("capture time outside encoder history", str(exc))
        self._check_finite("the last step")  # (a core changed from outside, e.g. restored)
        if p_model is not None:
            self._disagreement = ""
            self._frame_d = None
            problem = self._implausible(z, ok, rows, p_model, q_c, stamp)
            if problem:
                return self._implausible_frame(stamp, problem)
            if self._disagreement:
                return self._reject(stamp, ok, float("nan"), rows.size, self._disagreement)
        if self._t_frame_ns is not None and stamp <= self._t_frame_ns:
            return self._refused("out of order", f"capture time {stamp} is not after the previous frame's "
                                                 f"{self._t_frame_ns} ({(self._t_frame_ns - stamp) / 1e6:.3f} ms "
                                                 f"earlier)")
        if p_model is None:  # a bracketing sample has no model pose (its forward failed): solve here
            try:
                p_model = np.asarray(kinematics.forward(q_c, self.geom, guess=self._p_guess), dtype=float)
            except ValueError as exc:  # WorkspaceError included
                return self._refused("forward kinematics", str(exc))
            if not np.isfinite(p_model).all():
                return self._refused("forward kinematics", f"non-finite pose {p_model.tolist()}")
            self._p_guess = p_model
            v_model = None

        # Predict from the state's time to the capture time: delta moves by G times the model's translation.
        kf = self._core
        self._set_q((stamp - self._t_fix_ns) * 1e-9, path_c - self._path_fix, self._Q)
        transition(self._motion(p_model), self._F)
        kf.predict(self._F, self._Q)
        self._check_finite("predict")
        self._t_fix_ns = stamp
        self._path_fix = path_c
        self._f_fix = p_model
        self._t_frame_ns = stamp

        if self._acquiring and rows.size == 9:
            res = self._initialise(z, p_model, stamp)
            if res is not None:
                return res

        # The innovation nu of every valid marker and its covariance S give the gate.
        h, H = measure(kf.x[:6], p_model, self.geom, rows)
        R = self._R[rows.size]
        if cfg.capture_time_sigma_s > 0.0:
            mv = self._marker_velocity(stamp, q_c, p_model, H, v_model)
            if mv is not None:
                R = R + (cfg.capture_time_sigma_s ** 2) * np.outer(mv, mv)
        geom = self.geom
        meas = filter_core.Measurement(z, R, lambda x: predict_markers(x, p_model, geom, rows), h, H)
        inn = kf.innovation(meas)  # the state is not changed until the gate passes
        nu, S = inn.y, inn.S
        nis = nis_full = inn.nis
        use = self._ALL
        dropped = -1
        if nis > self._gate[rows.size]:
            k = rows.size // 3
            best = None
            if cfg.leave_one_out and k >= 2:
                for j in range(k):
                    sub = self._LOO[k][j]
                    nis_j = float(nu[sub] @ np.linalg.solve(S[np.ix_(sub, sub)], nu[sub]))
                    if best is None or nis_j < best[0]:
                        best = (nis_j, j, sub)
            if best is None or best[0] > self._gate[best[2].size]:
                return self._reject(stamp, ok, nis, rows.size)
            nis, dropped, use = best
            kf.update(meas.subset(use))
        else:
            use = use[:rows.size]
            kf.update(meas, inn)
        if not self._check_finite("update"):
            return FuseResult(False, (False,) * 3, (False,) * 3, nis, int(use.size), self._reset_reason)

        valid_idx = [i for i in range(3) if ok[i]]
        used = list(ok)
        rejected = [False] * 3
        reason = ""
        if dropped >= 0:
            bad = valid_idx[dropped]
            used[bad] = False
            rejected[bad] = True
            self.counters.frames_partial += 1
            self.counters.markers_rejected += 1
            reason = f"marker {bad + 1} rejected by the gate (NIS {nis_full:.1f} with it)"
        self._accept(stamp, nis, int(use.size), nis_full, rows.size)
        if dropped < 0:
            self._confirm_band()
        return FuseResult(True, tuple(used), tuple(rejected), nis, int(use.size), reason)

    def _initialise(self, z: np.ndarray, p_model: np.ndarray, stamp: int) -> FuseResult | None:
        """Acquisition: take the state from a least-squares pose fit of one full frame, if the fit is good.

        The fit's covariance ``sigma^2 (J'J)^-1`` is the exact posterior of a
        flat prior, so the frame is not also fused as an update. None if the
        three markers do not fit a plate (residual above the 3-dof gate).
        """
        p_fit, info_inv, ss = fit_pose(z.reshape(3, 3), p_model + self._core.x[:6], self.geom)
        nis = float(ss / self._var_marker)  # a numpy scalar would not encode in PoseEstimate
        if not (np.isfinite(p_fit).all() and nis <= self._gate[3]):
            # Say what does not fit: the measured triangle against the model's (lt, marker offsets).
            zm = z.reshape(3, 3)
            mm = np.asarray(kinematics.markers(p_model, self.geom))
            side = lambda m: [float(np.linalg.norm(m[i] - m[(i + 1) % 3])) * 1e3 for i in range(3)]  # noqa: E731
            self._acquire_problem = (
                f"the three markers do not fit the plate model (pose-fit residual NIS {nis:.1f} > "
                f"{self._gate[3]:.1f}, 3 dof): sides 1-2, 2-3, 3-1 measured "
                f"{', '.join(f'{v:.2f}' for v in side(zm))} mm, model {', '.join(f'{v:.2f}' for v in side(mm))} mm "
                f"(check lt, marker_offsets_plate, marker_sigma_m, marker labels)")
            return None
        self._acquire_problem = ""
        # delta from the fit; G keeps its value (zero at the start) and its prior, uncorrelated with delta.
        x = self._core.x.copy()
        x[:6] = p_fit - p_model
        P = self._P0.copy()
        P[:6, :6] = 0.5 * (info_inv + info_inv.T) * self._var_marker
        self._core.reset(x, P)
        self._acquiring = False
        self._accept(stamp, nis, 3)
        self._confirm_band()
        self.counters.initialisations += 1
        return FuseResult(True, (True,) * 3, (False,) * 3, nis, 3,
                          f"state initialised from this frame's pose fit (residual NIS {nis:.1f}, 3 dof)")

    def _marker_velocity(self, stamp: int, q_c: np.ndarray, p_model: np.ndarray, H: np.ndarray,
                         v_model: np.ndarray | None = None):
        """Velocity (m/s) of the selected marker coordinates at the capture time, from the encoders: the
        model pose's rate over the bracketing encoder samples (``v_model``) through the marker Jacobian;
        without it, the slides' velocity over the last 5 ms through the inverse Jacobian (eq 19)."""
        if v_model is not None:
            return H[:, :6] @ v_model if v_model.any() else None
        h_ns = 5_000_000
        try:
            q_b, _ = self._history.at(stamp - h_ns)
        except HistoryError:
            return None
        v_q = (q_c - q_b) * (1e9 / h_ns)
        if not v_q.any():
            return None
        v_p = np.linalg.solve(np.asarray(kinematics.inverse_jacobian(p_model, self.geom)), v_q)
        return H[:, :6] @ v_p

    def _set_q(self, dt_s: float, path_m: float, Q: np.ndarray) -> None:
        """Write the (diagonal) process noise of ``dt_s`` seconds and ``path_m`` of slide path into Q."""
        vt, vr, vgt, vgr = self._noise.variances(dt_s, path_m)
        d = Q.reshape(-1)[::DIM_X + 1]  # a view of the diagonal
        d[0:3] = vt
        d[3:6] = vr
        d[6:24] = vgt
        d[24:42] = vgr

    def _offset(self, p_model: np.ndarray, dt_s: float, path_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Model error (6,) at an encoder state whose forward pose is ``p_model``, ``dt_s`` and ``path_m``
        after the state's time, and its covariance (6, 6): ``delta + G u`` with u the model's translation
        since the state's time, ``M P M' + Q_delta``."""
        x = self._core.x
        M = pose_map(self._motion(p_model))
        cov = M @ self._core.P @ M.T
        vt, vr, _, _ = self._noise.variances(dt_s, path_m)
        cov[0, 0] += vt; cov[1, 1] += vt; cov[2, 2] += vt  # noqa: E702
        cov[3, 3] += vr; cov[4, 4] += vr; cov[5, 5] += vr  # noqa: E702
        return M @ x, cov

    def _motion(self, p_model: np.ndarray) -> np.ndarray:
        """What G multiplies from the state's time to a model pose ``p_model`` (:func:`models.gain_input`)."""
        if self._f_fix is None:
            return np.zeros(6)
        return gain_input(p_model - self._f_fix, self.config.gain_lever_m)

    def _hold_envelope(self, cov: np.ndarray) -> np.ndarray:
        """The covariance to report: never less (in any direction) than one reported since the last fused frame.

        The model's covariance of the pose can shrink without a measurement, on the way back towards a pose
        where the error was measured (there G is better known than the error itself). Coasting must never look
        more certain than it did, so between fused frames the reported covariance is the upper envelope
        ``E + max(cov - E, 0)`` (eigenvalues clipped), which is >= both in the Loewner order.
        """
        if self._envelope_key != self.counters.frames_fused or self._envelope is None:
            self._envelope_key = self.counters.frames_fused
        elif not np.array_equal(cov, self._envelope):  # (estimate and to_message at the same instant: equal)
            w, V = np.linalg.eigh(cov - self._envelope)
            if w[0] < 0.0:
                cov = self._envelope + (V * np.maximum(w, 0.0)) @ V.T
        self._envelope = cov
        return cov

    def _watch_nis(self, nis: float, dof: int) -> None:
        # Exponential moving average of NIS/dof over every gated frame, each capped so one outlier counts little.
        self._mean_nis += (min(nis / dof, 10.0) - self._mean_nis) / self.config.nis_window_frames

    def _accept(self, stamp: int, nis: float, dof: int, nis_full: float | None = None, dof_full: int = 0) -> None:
        self._watch_nis(nis if nis_full is None else nis_full, dof if nis_full is None else dof_full)
        self.counters.frames_fused += 1
        self._last_fused_ns = stamp
        self._last_nis = nis
        self._last_dof = dof
        self._consecutive_rejected = 0
        self._acquiring = False
        self._reset_reason = ""

    def _reject(self, stamp: int, ok, nis: float, dof: int, why: str = "") -> FuseResult:
        """A frame the filter does not fuse: by the gate (``nis``), or ``why`` it disagrees with what it learnt."""
        cfg = self.config
        self.counters.frames_rejected += 1
        self._consecutive_rejected += 1
        if why:
            reason = f"frame rejected: {why}"
        else:
            self._watch_nis(nis, dof)
            reason = f"frame rejected by the gate: NIS {nis:.1f} > {self._gate[dof]:.1f} ({dof} dof)"
        since = (stamp - (self._last_fused_ns if self._last_fused_ns is not None else self._history.oldest_stamp_ns))
        if self._consecutive_rejected >= cfg.reset_after_frames and since * 1e-9 >= cfg.reset_after_s:
            # Every frame for a while disagrees: stop trusting the estimate, widen to the prior, reacquire.
            self._core.reset(self._core.x, self._P0)
            self._acquiring = True
            self.counters.resets += 1
            self._consecutive_rejected = 0
            reason += "; filter reset to reacquire from the next good frame"
        return FuseResult(False, (False,) * 3, tuple(ok), nis, dof, reason)

    # ------------------------------------------------------------------ outputs
    def _model_now(self) -> np.ndarray | None:
        """forward(q) of the newest encoder state, cached per sample."""
        if self._history.count != self._model_key:
            q, _, _ = self._history.newest()
            self._model_key = self._history.count
            try:
                p = np.asarray(kinematics.forward(q, self.geom, guess=self._p_guess), dtype=float)
                if not np.isfinite(p).all():
                    raise ValueError(f"non-finite pose {p.tolist()}")
                self._model_pose = p
                self._p_guess = p
                self._model_error = ""
            except ValueError as exc:
                self._model_error = (f"forward kinematics failed at the newest encoder state: {exc} (the model has no "
                                     f"pose for these slides: it does not describe the robot here; calibrate, "
                                     f"docs/calibration.md)")
        return self._model_pose

    def estimate(self, now_ns: int) -> Estimate:
        """Pose, covariance and status at host time ``now_ns``.

        The pose is ``forward(q_newest) + delta + G u`` (u: the model's
        translation since the last frame's capture time); its covariance is
        the state's carried to ``now_ns`` (``M P M'`` plus the noise of the
        elapsed time and slide travel), held at its envelope since the last
        fused frame. A second call at the same ``now_ns`` with no input in
        between returns the same values without computing them again.
        """
        with self._lock:
            try:
                now = int(now_ns)
            except (TypeError, ValueError, OverflowError):
                self._status = ("unhealthy", f"estimate asked for at a bad time now_ns = {now_ns!r}")
                return Estimate(np.full(6, np.nan), np.full((6, 6), np.nan), *self._status, 0,
                                self._last_fused_ns or 0)
            last = self._last_estimate
            if last is not None and last[0] == now and last[1] == self._inputs:
                est = last[2]  # e.g. to_message right after estimate at the same instant
                self._status = (est.status, est.reason)
            else:
                est = self._estimate(now)
                self._last_estimate = (now, self._inputs, est)
            # Copies, not read-only views: a read-only array is a new type to the numba kinematics,
            # and compiling for it takes seconds inside the control loop.
            return Estimate(est.pose.copy(), est.cov_pose.copy(), est.status, est.reason, est.stamp_ns,
                            est.source_stamp_ns)

    def _estimate(self, now: int) -> Estimate:
        cfg = self.config
        src = self._last_fused_ns or 0
        if self._history.count == 0:
            self._status = ("unhealthy", "no encoder state received yet")
            return Estimate(np.full(6, np.nan), np.full((6, 6), np.nan), *self._status, 0, src)
        p_model = self._model_now()
        _, t_new, path_new = self._history.newest()
        if p_model is None:
            self._status = ("unhealthy", self._model_error)
            return Estimate(np.full(6, np.nan), np.full((6, 6), np.nan), *self._status, t_new, src)
        t_pose = t_new
        reached = self._history.demand_reached(now)  # None after a failed forward (no demand pose then)
        if reached is not None:
            # The SYNC after the newest state has passed but its state is still on its way: the slides
            # stand at the demand latched with the newest one. The pose is of that SYNC, so that the
            # loop's delay does not grow by a period when a frame arrives just before the state.
            p_model, path_new, t_pose = reached
        offset, cov = self._offset(p_model, (max(now, t_new) - self._t_fix_ns) * 1e-9, path_new - self._path_fix)
        cov = self._hold_envelope(cov)
        pose = p_model + offset
        sigma_pos = math.sqrt(max(cov[0, 0], cov[1, 1], cov[2, 2]))
        status, reason = "ok", ""
        if self._model_error:
            status, reason = "unhealthy", self._model_error
        elif not (np.isfinite(pose).all() and np.isfinite(cov).all()):
            status, reason = "unhealthy", "estimate not finite"
        elif self._fault:
            status, reason = "unhealthy", f"fault latched: {self._fault}; the latest: {self._last_implausible}"
        elif self._reset_reason:
            status, reason = "unhealthy", f"{self._reset_reason}; no frame fused since"
        elif (now - t_new) * 1e-9 > cfg.drive_timeout_s:
            status, reason = "unhealthy", f"newest encoder state is {(now - t_new) * 1e-9:.3f} s old"
        elif self._last_fused_ns is None:
            status, reason = "unhealthy", "no mocap frame fused yet"
            if self._acquire_problem:
                reason += f": {self._acquire_problem}"
        else:
            age = (now - self._last_fused_ns) * 1e-9
            if age > cfg.unhealthy_after_s:
                status, reason = "unhealthy", f"no mocap frame fused for {age:.3f} s"
            elif self._mean_nis > cfg.max_mean_nis:
                status, reason = "unhealthy", (
                    f"mean NIS/dof {self._mean_nis:.2f} over the last ~{cfg.nis_window_frames} frames > "
                    f"{cfg.max_mean_nis:.2f}: the markers disagree with the model more than marker_sigma_m "
                    f"allows (check lt, marker_offsets_plate, marker_sigma_m, the mocap calibration)")
            elif sigma_pos > cfg.max_position_sigma_m:
                status, reason = "unhealthy", (f"position sigma {sigma_pos * 1e3:.3f} mm > "
                                               f"{cfg.max_position_sigma_m * 1e3:.3f} mm")
            elif age > cfg.coast_after_s:
                status, reason = "coasting", f"no mocap frame fused for {age:.3f} s, on encoders"
        self._status = (status, reason)
        return Estimate(pose, cov, status, reason, t_pose, src)

    def to_message(self, seq: int, now_ns: int) -> PoseEstimate | None:
        """The ``estimate`` message at ``now_ns``; None before the first encoder state (no pose to give).

        ``stamp_ns`` is the encoder stamp the pose refers to and
        ``source_stamp_ns`` the capture time of the last fused frame.
        """
        est = self.estimate(now_ns)
        if not np.isfinite(est.pose).all():
            return None
        c = self.counters
        return PoseEstimate(seq=int(seq), stamp_ns=est.stamp_ns, pose=tuple(est.pose.tolist()),
                            cov_pose=tuple(est.cov_pose.ravel().tolist()), status=est.status,
                            nis=float(self._last_nis), frames_fused=c.frames_fused, frames_rejected=c.frames_rejected,
                            source_stamp_ns=est.source_stamp_ns, reason=est.reason, nis_dof=int(self._last_dof),
                            markers_rejected=c.markers_rejected)

    # ------------------------------------------------------------------ introspection
    @property
    def delta(self) -> np.ndarray:
        """The model error (6,) m, rad at the newest encoder state: the state's delta carried along by G.

        ``estimate(now).pose - delta`` is ``forward(q_newest)``. NaN when that forward kinematics failed.
        """
        with self._lock:
            if self._history.count == 0:
                return self._core.x[:6].copy()
            p_model = self._model_now()
            if p_model is None:
                return np.full(6, np.nan)
            return self._offset(p_model, 0.0, 0.0)[0]

    @property
    def gain(self) -> np.ndarray:
        """The gain-error state G (6, 6): d delta / d forward(q), rows x y z (m/m) and r p y (rad/m), columns the
        model's x y z and its roll, pitch, yaw times gain_lever_m (:func:`models.gain_input`)."""
        with self._lock:
            return self._core.x[6:].reshape(6, 6).copy()

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(x (42,), P (42, 42)) copies: delta at the last frame's capture time, then G row-major."""
        with self._lock:
            return self._core.x.copy(), self._core.P.copy()

    @property
    def frames_fused(self) -> int:
        return self.counters.frames_fused

    @property
    def frames_rejected(self) -> int:
        return self.counters.frames_rejected

    @property
    def status(self) -> str:
        """Status of the last :meth:`estimate` call."""
        return self._status[0]

    @property
    def status_reason(self) -> str:
        """Why the last :meth:`estimate` was not "ok" (empty when it was)."""
        return self._status[1]

    @property
    def mean_nis(self) -> float:
        """Moving average of NIS/dof over about ``nis_window_frames`` frames (1 when consistent)."""
        return self._mean_nis

    @property
    def last_nis(self) -> tuple[float, int]:
        """(NIS, dof) of the last fused frame."""
        return self._last_nis, self._last_dof

    @property
    def history(self) -> EncoderHistory:
        return self._history
