"""The ``tse-fb`` command line: one subcommand per program, parsing only.

Each subcommand lives in its own module, imported only when it runs, which
defines ``add_arguments(parser)`` and ``main(args) -> int``. Errors a user can
fix (a bad config key, an unreachable target) end with a one-line message and
exit status 2, never a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .config import ConfigError
from .logs import write_line

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "analyze": ("tse_fb.analysis", "the paper's kinematic analysis: gear ratios, Jacobian ellipsoids, workspace"),
    "drives": ("bridges.drive_process", "the CAN drive process (CiA 402 over python-can), or --sim"),
    "sim-drives": ("bridges.sim_drive_process", "simulated drives as a program of their own, on a shared CAN bus"),
    "motive-sim": ("bridges.motive_sim", "a simulated OptiTrack Motive speaking NatNet over UDP"),
    "mocap": ("bridges.mocap_bridge", "the mocap bridge: NatNet (or replay) onto zenoh"),
    "control": ("programs.controller", "the controller: state estimation and the feedback law"),
    "router": ("tse_fb.router", "the lab's zenoh router: mutual TLS, access control by program"),
    "certs": ("tse_fb.certs", "make a lab CA and one TLS certificate per program"),
    "record": ("tse_fb.recorder", "record every message under the robot prefix into an MCAP file"),
    "experiment": ("programs.experiment", "run a positioning experiment (open or closed loop)"),
    "tune": ("programs.tune", "identify the loop from a run's log and design gains"),
    "calibrate": ("tse_fb.calibrate", "the robot's geometry, the mocap registration and delay from a run's log"),
    "demo": ("programs.demo", "the README's main job: the paper's jog experiment, open and closed loop, on the simulation"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tse-fb", description="Closed-loop endpoint feedback for the Triple Scissor Extender")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == only:
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if a in COMMANDS), None)
    args = build_parser(command).parse_args(argv)
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        return int(module.main(args) or 0)
    except (ConfigError, FileNotFoundError) as exc:
        write_line(f"tse-fb {args.command}: {exc}")
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
