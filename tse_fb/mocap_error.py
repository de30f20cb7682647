"""The mocap's systematic error as the calibration's measurement model (``[mocap.error]``).

A calibrated camera volume is not off by white noise alone: its error is a spatially smooth field,
larger along the cameras' line of sight than across it (OptiTrack Prime: about 0.12 mm across and
0.74 mm along, against 0.02-0.07 mm of noise). Least squares that treats each marker as independent
lets the robot's geometry and the registration absorb such a field, and amplifies it: the
registration's z translation trades off against the scissor lengths, and the difference of the bias
between low and high poses moves it by several times the bias (docs/calibration.md). With this model
the fit weighs the residuals by their covariance (generalised least squares): two markers closer
than a wavelength share most of their bias, so their difference is trusted more than their absolute
values. The field's statistics are what a lab states about its system (its accuracy across and
along the line of sight, the line of sight from the cameras' placement, the shortest wavelength
over which the error changes), never a measured field.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .config import field, non_negative


def _unit(v) -> str | None:
    return None if np.linalg.norm(v) > 0 else "must be a non-zero direction"


@dataclasses.dataclass(frozen=True)
class MocapError:
    """``[mocap.error]``: the mocap's smooth systematic error (Motive frame, SI units)."""

    enabled: bool = field(False, doc="fit the calibration with this error model (off: every marker "
                                     "coordinate independent, equal weight)")
    line_of_sight: tuple[float, float, float] = field(
        (0.0, -1.0, 0.0), doc="the cameras' main viewing direction, Motive frame (e.g. looking down, Y up: "
                              "[0, -1, 0]; from the cameras' positions in Motive)", check=_unit)
    across_m: float = field(1e-4, doc="standard deviation of the error across the line of sight (m)",
                            check=non_negative)
    along_m: float = field(3e-4, doc="standard deviation of the error along the line of sight (m)",
                           check=non_negative)
    wavelength_m: float = field(1.0, doc="shortest wavelength over which the error changes (m); the model "
                                         "takes wavelengths from this to twice it (0: uncorrelated)",
                                check=non_negative)

    def covariance(self, markers_motive, R_m2b) -> np.ndarray:
        """(9 n, 9 n) covariance of the base-frame residuals of markers (n, 3, 3), Motive frame (m).

        Per marker the anisotropic covariance turned into the base frame; between two markers a
        distance d apart the correlation of a field of plane waves in random directions with
        wavelengths ``wavelength_m`` to twice it: the mean of sin(k d) / (k d) over them.
        """
        los = np.asarray(self.line_of_sight, float)
        los = los / np.linalg.norm(los)
        P = np.outer(los, los)
        S = self.across_m ** 2 * (np.eye(3) - P) + self.along_m ** 2 * P
        R = np.asarray(R_m2b, float)
        S = R @ S @ R.T
        x = np.asarray(markers_motive, float).reshape(-1, 3)
        if self.wavelength_m <= 0:
            rho = np.eye(len(x))
        else:
            d = np.sqrt(np.sum((x[:, None, :] - x[None, :, :]) ** 2, axis=-1))
            lam = self.wavelength_m * np.linspace(1.0, 2.0, 9)
            rho = np.mean([np.sinc(2.0 * d / lv) for lv in lam], axis=0)   # np.sinc(u) = sin(pi u) / (pi u)
        return np.kron(rho, S)


__all__ = ["MocapError"]
