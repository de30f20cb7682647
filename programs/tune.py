"""``tse-fb tune RUN_DIR_OR_LOG [--axes x,y,z] [--out DIR] [--prefix P]``: gains from a run's log.

The identification and design are :func:`tse_fb.tune.tune`; this entry point adds the check through the
real loop (:func:`programs.tune_check.loop_verify`), which needs the controller and the estimator.
"""
from __future__ import annotations

import os

# many small products: one BLAS thread is faster (set before numpy loads, as under `tse-fb tune`)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
from pathlib import Path  # noqa: E402

from tse_fb.config import ConfigError  # noqa: E402
from tse_fb.identify import AXES  # noqa: E402
from tse_fb.tune import tune  # noqa: E402

from .tune_check import loop_verify  # noqa: E402


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="run folder (with log.mcap) or an MCAP log")
    p.add_argument("--out", help="report folder (default RUN/tune)")
    p.add_argument("--phase-margin", type=float, default=60.0, help="phase margin to design for (deg, default 60)")
    p.add_argument("--gains-out", help="gains TOML to write (default OUT/gains.toml)")
    p.add_argument("--gains", help="gains TOML whose limits and speeds to keep (default: the run's, else built-in)")
    p.add_argument("--axes", default=None, help="axes to tune, comma separated (default: those the log excites)")
    p.add_argument("--no-reference-model", dest="reference_model", action="store_false",
                   help="design the plain law (error against the undelayed reference)")
    p.add_argument("--no-feedforward", dest="feedforward", action="store_false",
                   help="keep the input's feed-forward matrix (default: the inverse of the identified gains)")
    p.add_argument("--prefix", help="robot prefix of the log to tune (default: the log's only robot)")
    p.add_argument("--no-plot", dest="plot", action="store_false", help="skip the PNG report")


def main(args: argparse.Namespace) -> int:
    axes = tuple(a.strip() for a in args.axes.split(",") if a.strip()) if args.axes else None
    bad = [a for a in axes or () if a not in AXES]
    if bad:
        raise ConfigError(f"--axes: unknown axis {bad[0]!r} (axes are {', '.join(AXES)})")
    if not 0 < args.phase_margin < 90:
        raise ConfigError(f"--phase-margin = {args.phase_margin} must be between 0 and 90 degrees")
    result = tune(args.run, args.out, args.phase_margin, args.gains_out, args.gains, axes, plot=args.plot,
                  reference_model=args.reference_model, feedforward=args.feedforward, prefix=args.prefix,
                  verify=loop_verify)
    print(result["table"])
    print(f"gains: {result['gains_file']} (details: {Path(result['gains_file']).parent / 'tune_report.txt'})")
    if "report_png" in result:
        print(f"report: {result['report_png']}")
    return 0



__all__ = ["add_arguments", "main"]
