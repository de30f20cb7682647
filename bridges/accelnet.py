"""The Copley Accelnet: what the paper's drives add to CiA 402 (EDS, units, vendor objects).

The master and the simulated drive both take these from here, so that they
agree on the drive they talk about. Another drive model means another EDS
(``[drives].eds_file``) and, if its units differ, ``velocity_unit_counts_s`` /
``accel_unit_counts_s2`` in ``[drives]``.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

EDS_PATH = Path(str(resources.files("bridges") / "data" / "copley-accelnet.eds"))
"""Copley's EDS for the Accelnet family (COPLEYAMP.EDS rev 6), with only ``[Comments] Lines=0``
corrected so that ``canopen`` loads it."""

VELOCITY_UNIT = 0.1   # counts/s per unit of 0x6069/0x606C/0x6081/0x2103
ACCEL_UNIT = 10.0     # counts/s^2 per unit of 0x6083/0x6084/0x6085/0x2100
TRACKING_ERROR_DISTANCE = 0x2120  # following error that faults the drive (counts); 0x6065 only warns
VELOCITY_LIMIT = 0x2103           # velocity loop limit
ACCEL_LIMIT = 0x2100              # velocity loop acceleration limit
DECEL_LIMIT = 0x2101              # velocity loop deceleration limit

__all__ = ["EDS_PATH", "VELOCITY_UNIT", "ACCEL_UNIT", "TRACKING_ERROR_DISTANCE", "VELOCITY_LIMIT",
           "ACCEL_LIMIT", "DECEL_LIMIT"]
