"""Zenoh: the one place that builds session configs and the robot's key expressions.

Two shapes of network:

* ``peer`` on loopback with multicast scouting off (tests, the simulation, and
  one-machine labs): each program listens on its own 127.0.0.1 port and connects
  to the others' ports; nothing leaves the host.
* a lab network: ``client`` sessions to a zenoh router (``tse-fb router``,
  :mod:`tse_fb.router`) over mutual TLS, one certificate per program from a lab CA
  (``tse-fb certs``, :mod:`tse_fb.certs`); the router's access control
  (:mod:`tse_fb.access`) says which program may put and read which key.
"""
from __future__ import annotations

import dataclasses
import json
from typing import Callable, Literal

import zenoh

from .config import ConfigError, field
from .messages import MESSAGE_TYPES, Message, MessageError, clip, decode, encode, now_ns

DEFAULT_PREFIX = "tse/tse1"


def _prefix_ok(v: str) -> str | None:
    if not v or v.startswith("/") or v.endswith("/") or any(c in v for c in "*$?#"):
        return "must be a plain key expression like 'tse/tse1'"
    return None


@dataclasses.dataclass(frozen=True)
class TlsConfig:
    """``[zenoh.tls]``: TLS on every link; with ``enable_mtls`` each side shows a certificate of the lab CA."""

    root_ca_certificate: str = field("", doc="the lab CA's certificate (PEM), relative to the config file; empty: plain TCP (loopback simulation only)")
    certificate: str = field("", doc="this program's certificate (PEM; its common name is the program's role in the router's access control)")
    private_key: str = field("", doc="this program's private key (PEM)")
    enable_mtls: bool = field(True, doc="mutual TLS: a listener refuses a peer without a certificate of the lab CA")
    verify_name_on_connect: bool = field(True, doc="check that the router's certificate names the address connected to (its SANs)")

    @property
    def enabled(self) -> bool:
        return bool(self.root_ca_certificate)

    def resolved(self, resolve: Callable[[str], str]) -> "TlsConfig":
        """The same with its file names passed through ``resolve`` (relative to the config file)."""
        return dataclasses.replace(self, **{k: resolve(getattr(self, k)) if getattr(self, k) else ""
                                            for k in ("root_ca_certificate", "certificate", "private_key")})

    def insert(self, conf: zenoh.Config) -> None:
        """Put the TLS keys into a zenoh config (``transport/link/tls``)."""
        tls = {"root_ca_certificate": self.root_ca_certificate, "enable_mtls": self.enable_mtls,
               "verify_name_on_connect": self.verify_name_on_connect}
        if self.certificate:
            tls.update(listen_certificate=self.certificate, listen_private_key=self.private_key,
                       connect_certificate=self.certificate, connect_private_key=self.private_key)
        for k, v in tls.items():
            conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))


def _clock_period_ok(v) -> str | None:
    return None if v == 0 or v >= 0.05 else "must be 0 (off) or >= 0.05 s"


@dataclasses.dataclass(frozen=True)
class ZenohConfig:
    """``[zenoh]``: how a program joins the zenoh network."""

    mode: Literal["peer", "client", "router"] = field("peer", doc="zenoh session mode")
    listen: tuple[str, ...] = field((), doc="endpoints to listen on, e.g. 'tcp/127.0.0.1:7447'")
    connect: tuple[str, ...] = field((), doc="endpoints to connect to (other programs or a router)")
    multicast_scouting: bool = field(False, doc="find peers by UDP multicast (lab networks only, never in tests)")
    prefix: str = field(DEFAULT_PREFIX, doc="robot key prefix; several robots share a network by prefix", check=_prefix_ok)
    clock_period_s: float = field(0.0, doc="measure this program's clock offset to the programs it hears from this often "
                                  "(s; tse_fb.clock); 0: off (every program on one host)", check=_clock_period_ok)
    clock_samples: int = field(8, doc="echo round trips per offset measurement; the one with the shortest round trip "
                               "counts", check=lambda v: None if 1 <= v <= 1000 else "must be 1..1000")
    tls: TlsConfig = field(default_factory=TlsConfig, doc="TLS and mutual TLS (tls/ endpoints); every key optional")

    def to_zenoh(self, listen: tuple[str, ...] | None = None) -> zenoh.Config:
        """The zenoh.Config; ``listen`` overrides the configured listen endpoints."""
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if not self.multicast_scouting:
            conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen if listen is None else listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.mode == "client":
            # a client whose router is away (restarted, a link cut) keeps trying to reach it
            conf.insert_json5("connect/timeout_ms", "-1")
            conf.insert_json5("connect/exit_on_failure", "false")
            conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500,
                                                           "period_increase_factor": 2}))
        if self.tls.enabled:
            self.tls.insert(conf)
        return conf


def loopback_config(port: int, peer_ports: tuple[int, ...] = (), prefix: str = DEFAULT_PREFIX) -> ZenohConfig:
    """A peer on 127.0.0.1:``port`` that connects to the given local peers; scouting off."""
    return ZenohConfig(mode="peer", listen=(f"tcp/127.0.0.1:{port}",),
                       connect=tuple(f"tcp/127.0.0.1:{p}" for p in peer_ports), prefix=prefix)


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open a zenoh session; a bad endpoint is a ConfigError naming it."""
    try:
        return zenoh.open(cfg.to_zenoh())
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh could not open a session with listen={list(cfg.listen)} "
                          f"connect={list(cfg.connect)}: {exc}") from None


class Keys:
    """Key expressions under a robot prefix (``tse/<robot>/...``)."""

    def __init__(self, prefix: str = DEFAULT_PREFIX):
        self.prefix = prefix

    def __call__(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    def suffix(self, key_expr: str) -> str:
        """The part of a full key after the prefix ('tse/tse1/drives/state' -> 'drives/state')."""
        k = str(key_expr)
        return k[len(self.prefix) + 1:] if k.startswith(self.prefix + "/") else k

    mocap_markers = property(lambda self: self("mocap/markers"))
    drives_state = property(lambda self: self("drives/state"))
    drives_command = property(lambda self: self("drives/command"))
    estimate = property(lambda self: self("estimate"))
    control_status = property(lambda self: self("control/status"))
    estop = property(lambda self: self("estop"))
    target = property(lambda self: self("target"))
    sim_truth = property(lambda self: self("sim/truth"))
    sim_control = property(lambda self: self("sim/control"))


class Publisher:
    """Publishes one message type on its key, stamping ``publish_ns``.

    After :meth:`close` a ``put`` (from a callback still running at shutdown) is ignored, not an error.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, cls: type[Message]):
        self.cls = cls
        self._pub = session.declare_publisher(keys(cls.key))
        self.closed = False

    def put(self, msg: Message) -> Message:
        import msgspec
        msg = msgspec.structs.replace(msg, publish_ns=now_ns())
        if self.closed:
            return msg
        try:
            self._pub.put(encode(msg))
        except zenoh.ZError:
            if not self.closed:      # closed meanwhile by another thread: shutting down, nothing to say
                raise
        return msg

    def close(self):
        """Stop publishing; idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            self._pub.undeclare()
        except zenoh.ZError:         # the session went first
            pass

    undeclare = close


class RefusalCounter:
    """Counts refused inputs by kind and keeps the last message, for status reports."""

    def __init__(self, log: Callable[[str], None] | None = None):
        self.counts: dict[str, int] = {}
        self.last: str = ""
        self._log = log

    def refuse(self, kind: str, message: str) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + 1
        self.last = message = clip(message)  # it goes into status messages: bounded
        if self._log is not None and (self.counts[kind] <= 10 or self.counts[kind] % 1000 == 0):
            self._log(f"refused ({kind}, #{self.counts[kind]}): {message}")

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def subscribe(session: zenoh.Session, keys: Keys, cls: type[Message],
              handler: Callable[[Message], None], refusals: RefusalCounter,
              on_malformed: Callable[[MessageError], None] | None = None):
    """Subscribe to ``cls``'s key; decoded messages go to ``handler``, bad payloads are counted
    and, if given, passed to ``on_malformed`` (the estop's path: a payload that fails to decode
    must act too)."""

    def on_sample(sample):
        try:
            msg = decode(sample.payload.to_bytes(), cls)
        except MessageError as exc:
            refusals.refuse(f"malformed {cls.key}", str(exc))
            if on_malformed is not None:
                on_malformed(exc)
            return
        handler(msg)

    return session.declare_subscriber(keys(cls.key), on_sample)


__all__ = ["ZenohConfig", "TlsConfig", "loopback_config", "open_session", "Keys", "Publisher", "subscribe",
           "RefusalCounter", "MESSAGE_TYPES", "DEFAULT_PREFIX"]
