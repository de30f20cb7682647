"""Simulated truth for testing and tuning the pose filter: encoders, late noisy markers, a known pose.

Two kinds of scenario, both on the host clock in ns:

* :func:`geometry_error_scenario`: the realistic one. The robot's true
  geometry differs from the nominal one (e.g. L +0.5 %) and its encoders have
  lead and zero errors, so ``forward(q_encoder)`` with the nominal geometry
  misses the true pose by millimetres, in a configuration-dependent way. The
  markers are the true geometry's markers at the true pose, plus noise.
* :func:`random_walk_scenario`: the filter's own model, exactly: the true pose
  is ``forward(q) + delta`` with ``delta`` moving by the gain error ``G`` times
  the model's translation, both random walks with the filter's process noise
  and prior (:mod:`estimators.models`). Used to check consistency (NEES, NIS).

:func:`replay` feeds a scenario to a :class:`~estimators.pose_filter.PoseFilter`
in arrival order (a frame arrives ``latency_s`` after its capture) and records
the estimate after every delivered frame, with the truth at the same instant.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from tse_fb import kinematics
from tse_fb.geometry import CENTRE_POSE

from .models import ProcessNoise


def jog_trajectory(t_s: np.ndarray, jogs: np.ndarray, centre=CENTRE_POSE, step_s: float = 0.6,
                   ramp_s: float = 0.3, start_s: float = 0.5) -> np.ndarray:
    """A staircase of jogs about ``centre``: poses (N, 6) at times ``t_s`` (N,).

    Jog k (``jogs[k]``, (6,) m and rad) starts at ``start_s + k * step_s`` and
    ramps in over ``ramp_s`` with a raised-cosine profile, then holds.
    """
    t_s = np.asarray(t_s, float)
    jogs = np.asarray(jogs, float).reshape(-1, 6)
    pose = np.broadcast_to(np.asarray(centre, float), t_s.shape + (6,)).copy()
    for k, jog in enumerate(jogs):
        u = np.clip((t_s - start_s - k * step_s) / ramp_s, 0.0, 1.0)
        pose += (0.5 - 0.5 * np.cos(np.pi * u))[..., None] * jog
    return pose


def paper_jogs(jog_m: float = 6.35e-3) -> np.ndarray:
    """Jogs of the paper's experiment: +x, -x, +y, -y, +z, -z (6, 6)."""
    out = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            j = np.zeros(6)
            j[axis] = sign * jog_m
            out.append(j)
    return np.array(out)


@dataclasses.dataclass(frozen=True)
class EncoderErrors:
    """What the encoders get wrong: ``q_true = lead_scale * q_nut + zero_m`` (per slide, m), where ``q_nut`` is
    the encoder reading through each nut's dead band ``backlash_m`` (the slide follows the motor only when
    pushed at one end of it)."""

    lead_scale: tuple[float, ...] = (1.0,) * 6
    zero_m: tuple[float, ...] = (0.0,) * 6
    backlash_m: tuple[float, ...] = (0.0,) * 6

    def read(self, q_true: np.ndarray) -> np.ndarray:
        """Encoder readings (..., 6) m for true slide positions (..., 6) m; with a backlash, (N, 6) in time order.

        With a backlash the motor leads the slide by half the band in the direction of the last motion, and
        crosses the band in one sample where the slide reverses.
        """
        q_nut = (np.asarray(q_true) - np.asarray(self.zero_m)) / np.asarray(self.lead_scale)
        half = 0.5 * np.asarray(self.backlash_m, dtype=float)
        if not half.any():
            return q_nut
        side = np.zeros(q_nut.shape)  # +1: the motor pushes from below (last motion up), -1 from above
        d = np.diff(q_nut, axis=0)
        for k in range(1, q_nut.shape[0]):
            side[k] = np.where(d[k - 1] > 0, 1.0, np.where(d[k - 1] < 0, -1.0, side[k - 1]))
        side[0] = side[1] if q_nut.shape[0] > 1 else 0.0
        return q_nut + side * half


@dataclasses.dataclass
class Scenario:
    """Encoder samples and mocap frames with the truth behind them (stamps in ns, SI units)."""

    enc_ns: np.ndarray  # (N,) encoder stamps
    q_enc_m: np.ndarray  # (N, 6) encoder readings
    pose_true: np.ndarray  # (N, 6) true pose at the encoder stamps
    capture_ns: np.ndarray  # (M,) frame capture times
    arrival_ns: np.ndarray  # (M,) when the frame reaches the filter
    markers_base_m: np.ndarray  # (M, 3, 3) measured markers (noise added)
    valid: np.ndarray  # (M, 3) bool
    pose_true_capture: np.ndarray  # (M, 6) true pose at the capture times

    def drop(self, mask: np.ndarray) -> "Scenario":
        """The scenario without the frames where ``mask`` (M,) is true (a mocap outage)."""
        keep = ~np.asarray(mask, bool)
        return dataclasses.replace(self, capture_ns=self.capture_ns[keep], arrival_ns=self.arrival_ns[keep],
                                   markers_base_m=self.markers_base_m[keep], valid=self.valid[keep],
                                   pose_true_capture=self.pose_true_capture[keep])


def _grid(duration_s, rate_hz, t0_ns, phase_s=0.0):
    n = int(round(duration_s * rate_hz))
    return t0_ns + np.round((phase_s + np.arange(n) / rate_hz) * 1e9).astype(np.int64)


def geometry_error_scenario(nominal, true_geom, encoder_errors: EncoderErrors, trajectory, duration_s: float,
                            rng: np.random.Generator, enc_rate_hz: float = 500.0, mocap_rate_hz: float = 100.0,
                            latency_s: float = 0.02, marker_sigma_m: float = 0.3e-3, t0_ns: int = 10**18,
                            mocap_phase_s: float = 0.00037) -> Scenario:
    """A robot whose true geometry and encoders differ from the nominal model.

    ``trajectory(t_s) -> (N, 6)`` gives the true pose; the slides are the true
    geometry's inverse kinematics of it, read through ``encoder_errors``. Frames
    are captured at ``mocap_rate_hz`` (offset by ``mocap_phase_s`` from the
    encoder grid, so capture times fall between encoder samples) and arrive
    ``latency_s`` later. ``nominal`` is unused here but kept for symmetry.
    """
    enc_ns = _grid(duration_s, enc_rate_hz, t0_ns)
    pose_true = trajectory((enc_ns - t0_ns) * 1e-9)
    q_enc = encoder_errors.read(kinematics.inverse(pose_true, true_geom))
    cap_ns = _grid(duration_s - 2 * latency_s, mocap_rate_hz, t0_ns, mocap_phase_s + 1.0 / enc_rate_hz)
    pose_cap = trajectory((cap_ns - t0_ns) * 1e-9)
    markers = np.asarray(kinematics.markers(pose_cap, true_geom))
    markers = markers + rng.normal(0.0, marker_sigma_m, markers.shape)
    return Scenario(enc_ns, q_enc, pose_true, cap_ns, cap_ns + int(round(latency_s * 1e9)), markers,
                    np.ones((cap_ns.size, 3), bool), pose_cap)


def random_walk_scenario(geom, config, trajectory, duration_s: float, rng: np.random.Generator,
                         enc_rate_hz: float = 500.0, mocap_every: int = 5, latency_samples: int = 10,
                         t0_ns: int = 10**18) -> Scenario:
    """The filter's own model: true pose = forward(q) + delta, with delta and G following its process model.

    The commanded trajectory gives q through the nominal inverse kinematics (so
    forward(q) is that trajectory exactly); delta and the gain error G start
    from the prior N(0, P0); per encoder sample delta moves by ``G df`` (df the
    trajectory's translation) plus noise of covariance Q(dt, |dq|), and G by its
    own noise. Frames are captured on every ``mocap_every``-th encoder sample
    and arrive ``latency_samples`` samples later.
    """
    enc_ns = _grid(duration_s, enc_rate_hz, t0_ns)
    p_model = trajectory((enc_ns - t0_ns) * 1e-9)
    q = kinematics.inverse(p_model, geom)
    dpath = np.r_[0.0, np.linalg.norm(np.diff(q, axis=0), axis=1)]
    dt = np.r_[0.0, np.diff(enc_ns) * 1e-9]
    df = np.r_[np.zeros((1, 6)), np.diff(p_model, axis=0)]
    df[:, 3:] *= config.gain_lever_m  # what G multiplies (models.gain_input)
    noise = ProcessNoise.from_config(config)
    var = np.array([noise.variances(a, b) for a, b in zip(dt, dpath)])  # (N, 4)
    sig = np.sqrt(np.repeat(var, [3, 3, 18, 18], axis=1))  # (N, 42)
    steps = rng.normal(size=sig.shape) * sig
    prior = np.repeat([config.initial_sigma_m, config.initial_sigma_rad, config.initial_sigma_gain,
                       config.initial_sigma_gain_rad_per_m], [3, 3, 18, 18])
    x = rng.normal(size=42) * prior
    delta = np.empty((enc_ns.size, 6))
    for k in range(enc_ns.size):
        if k:
            x[:6] += x[6:].reshape(6, 6) @ df[k]  # G of the previous sample times this sample's motion
            x += steps[k]
        delta[k] = x[:6]
    pose_true = p_model + delta
    idx = np.arange(0, enc_ns.size - latency_samples, mocap_every)
    markers = np.asarray(kinematics.markers(pose_true[idx], geom))
    markers = markers + rng.normal(0.0, config.marker_sigma_m, markers.shape)
    arrival_idx = idx + latency_samples
    return Scenario(enc_ns, q, pose_true, enc_ns[idx], enc_ns[arrival_idx], markers,
                    np.ones((idx.size, 3), bool), pose_true[idx])


@dataclasses.dataclass
class Replay:
    """What :func:`replay` recorded, one row per delivered frame."""

    now_ns: np.ndarray  # (K,) when the estimate was taken
    pose: np.ndarray  # (K, 6) estimate
    cov: np.ndarray  # (K, 6, 6)
    pose_true: np.ndarray  # (K, 6) truth at the estimate's encoder stamp
    status: list  # (K,) str
    results: list  # (K,) FuseResult
    model_pose: np.ndarray  # (K, 6) forward(q) alone (the open-loop model)

    @property
    def error(self) -> np.ndarray:
        """Estimate minus truth (K, 6)."""
        return self.pose - self.pose_true

    def nees(self) -> np.ndarray:
        """Normalised estimation error squared (K,) (6 dof)."""
        e = self.error
        return np.einsum("ki,ki->k", e, np.linalg.solve(self.cov, e[..., None])[..., 0])


def replay(filt, sc: Scenario, stamp_offset_ns: np.ndarray | int = 0, each_sample=None) -> Replay:
    """Feed ``sc`` to ``filt`` in arrival order; estimate after every delivered frame.

    ``stamp_offset_ns`` is added to the capture stamps handed to the filter
    (e.g. ``arrival - capture`` to simulate ignoring the delay). ``each_sample(i,
    t_ns)``, if given, is called after encoder sample i is fed.
    """
    stamps = sc.capture_ns + stamp_offset_ns
    rows = {k: [] for k in ("now", "pose", "cov", "true", "status", "res", "model")}
    j = 0
    m = sc.capture_ns.size
    n = sc.enc_ns.size
    for i in range(n):
        filt.on_drive_state(sc.q_enc_m[i], int(sc.enc_ns[i]))
        if each_sample is not None:
            each_sample(i, int(sc.enc_ns[i]))
        t_next = sc.enc_ns[i + 1] if i + 1 < n else np.iinfo(np.int64).max
        while j < m and sc.arrival_ns[j] < t_next:
            now = int(max(sc.arrival_ns[j], sc.enc_ns[i]))
            res = filt.on_markers(sc.markers_base_m[j], sc.valid[j], int(stamps[j]))
            est = filt.estimate(now)
            rows["now"].append(now)
            rows["pose"].append(est.pose)
            rows["cov"].append(est.cov_pose)
            rows["true"].append(sc.pose_true[i])
            rows["status"].append(est.status)
            rows["res"].append(res)
            rows["model"].append(est.pose - filt.delta)
            j += 1
    return Replay(np.array(rows["now"]), np.array(rows["pose"]), np.array(rows["cov"]), np.array(rows["true"]),
                  rows["status"], rows["res"], np.array(rows["model"]))
