"""The system config: one TOML file that every program reads its own part of.

A file such as ``configs/sim.toml`` (simulation) or ``configs/lab.toml`` (the
real robot) holds:

* ``robot_file``: the robot geometry TOML (``[robot]``), relative to this file,
  or an inline ``[robot]`` table;
* ``[zenoh]``: the network every program shares (prefix, mode, scouting);
* one table per program, ``[drives]``, ``[mocap]``, ``[motive_sim]``,
  ``[control]``, ``[recorder]``, each with an optional ``[<program>.zenoh]``
  that sets that program's own ``listen``/``connect`` endpoints.

Going from the simulation to the robot is a change of this file, not of code.
"""
from __future__ import annotations

import dataclasses
import random
import socket
from pathlib import Path
from typing import TypeVar

from .config import ConfigError, field, from_mapping, read_toml
from .geometry import Geometry
from .transport import ZenohConfig

T = TypeVar("T")

PROGRAMS = ("drives", "motive_sim", "mocap", "control", "recorder")  # each with its own zenoh session


@dataclasses.dataclass(frozen=True)
class SystemFile:
    """The top-level keys of a system config (read by :meth:`SystemConfig.robot`)."""

    robot_file: str = field("", doc="robot geometry TOML ([robot]), relative to this file; or an inline [robot] table")


# The dataclass of each table of a system config, as "module:name", imported only by
# tools that need them all (tse_fb.config_template), so that tse_fb imports no program.
# "" is the top level, "*" any one table name; a nested table not listed is its parent's
# field. A name may be a function (path, table) -> dataclass, for a table whose dataclass
# a kind string in it (or its name) chooses through a registry.
TABLES = {
    "": "tse_fb.sysconfig:SystemFile",
    "zenoh": "tse_fb.transport:ZenohConfig",
    "*.zenoh": "tse_fb.transport:ZenohConfig",
    "drives": "bridges.drive_process:DrivesConfig",
    "motive_sim": "bridges.motive_sim:MotiveSimConfig",
    "mocap": "bridges.mocap_bridge:MocapConfig",
    "mocap.*": "bridges.mocap_bridge:MocapConfig.table_class",
    "control": "programs.controller:ControlConfig",
    "recorder": "tse_fb.recorder:RecorderConfig",
    "router": "tse_fb.router:RouterConfig",
}


class SystemConfig:
    """A parsed system config file; each program asks for its own section."""

    def __init__(self, path: str | Path, data: dict | None = None):
        self.path = Path(path)
        self.data = read_toml(self.path) if data is None else data

    @property
    def dir(self) -> Path:
        return self.path.parent

    def resolve(self, name: str | Path) -> Path:
        """A path from the config, relative to the config file's folder."""
        p = Path(name)
        return p if p.is_absolute() else (self.dir / p)

    def robot(self) -> Geometry:
        """The robot geometry: inline ``[robot]`` or the file named by ``robot_file``."""
        if "robot" in self.data:
            return Geometry.from_mapping(self.data["robot"], "robot")
        if "robot_file" not in self.data:
            raise ConfigError(f"config file {str(self.path)!r} has neither robot_file nor a [robot] table")
        return Geometry.from_toml(self.resolve(self.data["robot_file"]))

    def zenoh(self, program: str) -> ZenohConfig:
        """``[zenoh]`` merged with ``[<program>.zenoh]`` (the program's own endpoints win)."""
        table = dict(self.data.get("zenoh", {}))
        own = self.data.get(program, {}).get("zenoh", {})
        if not isinstance(own, dict):
            raise ConfigError(f"{program}.zenoh must be a table, got {own!r}")
        for k, v in own.items():  # a sub-table ([<program>.zenoh.tls]) merges key by key
            table[k] = {**table[k], **v} if isinstance(v, dict) and isinstance(table.get(k), dict) else v
        cfg = from_mapping(ZenohConfig, table, f"{program}.zenoh")
        if cfg.tls.enabled:
            tls = cfg.tls.resolved(lambda name: str(self.resolve(name)))
            for key in ("root_ca_certificate", "certificate", "private_key"):
                path = getattr(tls, key)
                if path and not Path(path).is_file():
                    raise ConfigError(f"{program}.zenoh.tls.{key} = {getattr(cfg.tls, key)!r}: no such file {path!r} "
                                      f"(make them with `tse-fb certs DIR`)")
            cfg = dataclasses.replace(cfg, tls=tls)
        return cfg

    def section(self, program: str, cls: type[T], required: bool = True) -> T:
        """``[<program>]`` without its zenoh sub-table, as dataclass ``cls``."""
        if program not in self.data:
            if required:
                raise ConfigError(f"config file {str(self.path)!r} has no [{program}] table")
            table = {}
        else:
            table = {k: v for k, v in self.data[program].items() if k != "zenoh"}
        return from_mapping(cls, table, program)

    def raw(self, program: str) -> dict:
        return {k: v for k, v in self.data.get(program, {}).items() if k != "zenoh"}


def _port_range() -> tuple[int, int]:
    """Loopback ports to choose from: below the kernel's ephemeral range.

    A port the kernel hands out for ``bind(0)`` is also one it hands out as the source
    port of any process's outgoing connection, so between our choice and a program's
    listen, a zenoh peer connecting elsewhere could take it ("Address already in use",
    seen on CI). The kernel never assigns ports below ``ip_local_port_range`` on its own.
    """
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768  # the Linux default; also a sane guess elsewhere (Windows/macOS use 49152+)
    return (10000, low) if low >= 12000 else (low, 65000)


def _bindable(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that nothing uses right now (TCP, or UDP with SOCK_DGRAM),
    chosen at random outside the ephemeral range so that it stays free until bound."""
    return free_port_block(1, kind)


def free_port_block(n: int, kind: int = socket.SOCK_STREAM) -> int:
    """The first of ``n`` consecutive free ports on 127.0.0.1 (for a loopback mesh)."""
    lo, hi = _port_range()
    pick = random.SystemRandom()  # not the seeded global generator: runs side by side must differ
    for _ in range(500):
        base = pick.randrange(lo, hi - n)
        if all(_bindable(base + i, kind) for i in range(n)):
            return base
    raise RuntimeError(f"no block of {n} free loopback ports in {lo}-{hi}")


def loopback_mesh(data: dict, port_base: int, programs=PROGRAMS) -> dict:
    """A copy of a config whose programs are zenoh peers on 127.0.0.1 ports
    ``port_base + i``, each connected to all the others, scouting off."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    zen = dict(out.get("zenoh", {}))
    zen.update(mode="peer", multicast_scouting=False)
    zen.pop("listen", None)
    zen.pop("connect", None)
    out["zenoh"] = zen
    ports = {p: port_base + i for i, p in enumerate(programs)}
    for p in programs:
        section = dict(out.get(p, {}))
        section["zenoh"] = {
            "listen": [f"tcp/127.0.0.1:{ports[p]}"],
            "connect": [f"tcp/127.0.0.1:{ports[o]}" for o in programs if o != p],
        }
        out[p] = section
    return out


def write_config(data: dict, path: str | Path) -> Path:
    """Write a system config dict as TOML."""
    from .config import dumps_toml
    path = Path(path)
    path.write_text(dumps_toml(data))
    return path


__all__ = ["SystemConfig", "SystemFile", "TABLES", "loopback_mesh", "free_port", "free_port_block", "write_config", "PROGRAMS"]
