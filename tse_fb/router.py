"""The zenoh router of a lab: ``tse-fb router CONFIG``.

Every program connects to it as a ``client`` (``[zenoh] mode = "client"``,
``connect = ["tls/<router-host>:7447"]``); it listens on ``[router.zenoh].listen``
with its own certificate, refuses a session without a certificate of the lab CA
(mutual TLS) and applies the access control of :mod:`tse_fb.access`. It runs on the
control PC, next to the controller. A restarted router is reconnected to by every
client on its own (they retry every 0.5 s).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import threading

from .config import ConfigError, field
from .sysconfig import SystemConfig
from .transport import ZenohConfig
from .logs import write_line
from .runtime import realtime_priority


@dataclasses.dataclass(frozen=True)
class RouterConfig:
    """``[router]``: the lab's zenoh router (its endpoints and certificate in ``[router.zenoh]``)."""

    access_control: bool = field(True, doc="apply tse_fb.access: each program (by its certificate's common name) "
                                 "puts and reads only its own keys; everything else denied")
    realtime_priority: int = field(0, doc="SCHED_FIFO priority (1-99) of the router's threads: every message of the "
                                   "loop passes through it (needs root or CAP_SYS_NICE; else normal); 0: off")


def router_zenoh(config: SystemConfig) -> ZenohConfig:
    """``[zenoh]`` merged with ``[router.zenoh]`` as a router; it connects only where ``[router.zenoh]`` says."""
    cfg = config.zenoh("router")
    own = config.data.get("router", {}).get("zenoh", {})
    cfg = dataclasses.replace(cfg, mode="router", connect=tuple(own.get("connect", ())))
    if not cfg.listen:
        raise ConfigError("[router.zenoh] listen is empty: the router must listen, e.g. listen = ['tls/0.0.0.0:7447']")
    insecure = [e for e in cfg.listen if not e.startswith("tls/")]
    if cfg.tls.enabled and insecure:
        raise ConfigError(f"[router.zenoh] listen {insecure} is not TLS while [zenoh.tls] is set: "
                          f"every link must be tls/")
    return cfg


def open_router(config: SystemConfig, rcfg: RouterConfig | None = None):
    """The router's zenoh session (router mode, TLS, access control); ``rcfg``: ``[router]``, read if not given."""
    import zenoh
    if rcfg is None:
        rcfg = config.section("router", RouterConfig, required=False)
    zcfg = router_zenoh(config)
    conf = zcfg.to_zenoh()
    if rcfg.access_control:
        if not (zcfg.tls.enabled and zcfg.tls.enable_mtls):
            raise ConfigError("[router] access_control needs mutual TLS ([zenoh.tls] root_ca_certificate, "
                              "certificate, private_key, enable_mtls = true): roles are certificate names")
        from .access import access_control
        conf.insert_json5("access_control", json.dumps(access_control(zcfg.prefix)))
    try:
        return zenoh.open(conf), zcfg
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh router could not start with listen={list(zcfg.listen)}: {exc}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="system config TOML (uses [router], [router.zenoh] and [zenoh])")


def main(args: argparse.Namespace) -> int:
    config = SystemConfig(args.config)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    rcfg = config.section("router", RouterConfig, required=False)
    # before the session opens: zenoh's runtime threads, started by it, inherit the policy
    realtime_priority(rcfg.realtime_priority, log=write_line, hint=" for the router")
    session, zcfg = open_router(config, rcfg)
    with session:
        write_line(f"router: listening on {list(zcfg.listen)}, prefix {zcfg.prefix}, "
              f"{'mutual TLS' if zcfg.tls.enable_mtls and zcfg.tls.enabled else 'TLS' if zcfg.tls.enabled else 'plain TCP'}"
                   f", access control {'on' if rcfg.access_control else 'off'}")
        while not stop.wait(0.2):
            pass
    write_line("router: stopped")
    return 0


__all__ = ["RouterConfig", "router_zenoh", "open_router", "add_arguments", "main"]
