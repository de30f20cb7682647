"""A systematic, spatially smooth marker bias for the simulated Motive.

A real camera system's error is not white noise: a calibrated OptiTrack volume
is off by a smooth field of about 0.1 mm across a camera's line of sight and
a few tenths of a millimetre along it (worse on smaller set-ups), while its
frame-to-frame noise is only 0.02-0.07 mm. :class:`MarkerBias` is such a
field: each component is a seeded sum of a few plane waves of wavelengths
``wavelength_m`` to twice that, scaled so it stays within ``along_m`` along the
configured ``line_of_sight`` and within ``across_m`` along each of the two
directions across it. It is added to the true marker positions (Motive
frame) before the white noise. ``[motive_sim.bias]`` configures it; it is off
unless ``enabled``.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from tse_fb.config import field, non_negative, positive


def _unit(v) -> str | None:
    return None if np.linalg.norm(v) > 0 else "must be a non-zero direction"


@dataclasses.dataclass(frozen=True)
class BiasConfig:
    """``[motive_sim.bias]``: the smooth marker bias (Motive frame, SI units)."""

    enabled: bool = field(False, doc="add the bias to every marker")
    seed: int = field(1, doc="seed of the bias field (its wave directions, lengths, phases and weights)")
    across_m: float = field(1e-4, doc="largest bias along each direction across the line of sight (m)",
                            check=non_negative)
    along_m: float = field(3e-4, doc="largest bias along the line of sight (m)", check=non_negative)
    line_of_sight: tuple[float, float, float] = field(
        (0.0, -1.0, 0.0), doc="the cameras' viewing direction, Motive frame (default: looking down, Y up)",
        check=_unit)
    wavelength_m: float = field(1.0, doc="shortest wavelength of the field (m); longer is smoother",
                                check=positive)
    terms: int = field(4, doc="plane waves summed per component",
                       check=lambda v: None if 1 <= v <= 64 else "must be within 1 .. 64")


class MarkerBias:
    """The bias field of a :class:`BiasConfig`; call it on Motive-frame points (..., 3) -> bias (..., 3), m."""

    def __init__(self, cfg: BiasConfig):
        self.cfg = cfg
        rng = np.random.default_rng(cfg.seed)
        los = np.asarray(cfg.line_of_sight, dtype=float)
        los = los / np.linalg.norm(los)
        helper = np.eye(3)[int(np.argmin(np.abs(los)))]
        e1 = np.cross(los, helper)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(los, e1)
        self.axes = np.stack([e1, e2, los])                    # rows: across, across, along
        self.amplitude_m = np.array([cfg.across_m, cfg.across_m, cfg.along_m])
        k = cfg.terms
        dirs = rng.normal(size=(3, k, 3))
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        lengths = cfg.wavelength_m * rng.uniform(1.0, 2.0, size=(3, k))
        self.wavevectors = 2.0 * np.pi * dirs / lengths[..., None]   # (component, term, 3), rad/m
        self.phases = rng.uniform(0.0, 2.0 * np.pi, size=(3, k))
        w = rng.uniform(0.5, 1.0, size=(3, k))
        self.weights = w / w.sum(axis=1, keepdims=True)           # |sum| <= 1 per component

    def __call__(self, points_m) -> np.ndarray:
        p = np.asarray(points_m, dtype=float)
        if not self.cfg.enabled:
            return np.zeros_like(p)
        phase = np.einsum("...d,ctd->...ct", p, self.wavevectors) + self.phases
        g = np.sum(self.weights * np.sin(phase), axis=-1)        # (..., 3) in [-1, 1]
        return (g * self.amplitude_m) @ self.axes


__all__ = ["BiasConfig", "MarkerBias"]
