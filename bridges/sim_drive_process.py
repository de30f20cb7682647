"""The simulated drives as a program of their own: ``tse-fb sim-drives CONFIG``.

Six simulated Accelnets (:mod:`bridges.sim_drive`) on the bus ``[drives]`` names, so that the
drive process can run with ``backend = "can"`` against them from another process, and be killed
while they run on. Between processes the bus is python-can-remote's (``can_interface =
"remote"``, ``can_channel = "127.0.0.1:PORT"``): a websocket server sharing one python-can
``virtual`` channel among its clients, started with::

    python -m can_remote -i virtual -c tse-fb -H 127.0.0.1 -p PORT

Besides answering frames, the drives run on between them (heartbeat consumers, the servo when
the SYNCs stop), ticked every ``TICK_S``. No plant: nothing publishes ``sim/truth``.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

import numpy as np

from tse_fb import kinematics
from tse_fb.geometry import CENTRE_POSE
from tse_fb.sysconfig import SystemConfig
from tse_fb.logs import logger

say = logger("sim-drives")

TICK_S = 0.002  # how often the drives look at their heartbeat consumers and free-running servos
LOOPBACK_HOSTS = ("127.0.0.1:", "localhost:", "ws://127.0.0.1:", "ws://localhost:")


def check_bus(interface: str, channel) -> None:
    """Simulated drives only on a simulated bus: python-can ``virtual``, or ``remote`` on loopback."""
    if interface == "virtual":
        return
    if interface == "remote" and str(channel).startswith(LOOPBACK_HOSTS):
        return
    raise ValueError(f"[drives] can_interface {interface!r} channel {channel!r}: simulated drives run only on "
                     f"'virtual' or on 'remote' at 127.0.0.1:PORT (never on a real CAN adapter)")


def open_drives(system: SystemConfig):
    """The SimDriveBus of a system config's ``[drives]``, at the centre pose's slides."""
    from .canopen_master import Units
    from .drive_process import DrivesConfig
    from .sim_drive import ServoParams, SimDriveBus
    cfg = system.section("drives", DrivesConfig, required=False)
    check_bus(cfg.can_interface, cfg.can_channel)
    geom = system.robot()
    units = Units(geom.actuators, cfg.velocity_unit_counts_s, cfg.accel_unit_counts_s2)
    cpm = float(np.mean(np.abs(units.counts_per_m)))
    params = ServoParams(max_velocity_counts_s=cfg.sim_max_speed_m_s * cpm,
                         max_accel_counts_s2=cfg.sim_max_accel_m_s2 * cpm,
                         quick_stop_decel_counts_s2=cfg.quick_stop_decel_m_s2 * cpm)
    q0 = kinematics.inverse(np.asarray(CENTRE_POSE), geom)
    return SimDriveBus(str(cfg.can_channel), geom.actuators.node_ids, units.q_to_counts(q0), params,
                       interface=cfg.can_interface)


def run(system: SystemConfig, stop: threading.Event) -> int:
    try:
        bus = open_drives(system)
    except ValueError as exc:
        say(f"{exc}")
        return 2
    except Exception as exc:  # the remote server not there, ...
        say(f"cannot open the bus: {type(exc).__name__}: {exc}")
        return 1
    try:
        say(f"drives {list(bus.drives)} on {bus.channel} ready")
        while not stop.wait(TICK_S):
            bus.run_alone()
    finally:
        bus.close()
    lost = {nid: d.communication_lost for nid, d in bus.drives.items() if d.communication_lost}
    say(f"stopped; communication lost: {lost or 'never'}")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="system config TOML (uses [drives] can_interface/can_channel and the robot)")
    p.add_argument("-v", "--verbose", action="store_true", help="log the drives' transitions")


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(name)s: %(message)s", stream=sys.stderr)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return run(SystemConfig(args.config), stop)


__all__ = ["run", "open_drives", "check_bus", "main", "add_arguments", "TICK_S"]
