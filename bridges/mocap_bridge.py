"""The mocap bridge: the plate's three apex markers from Motive (or a replay) onto zenoh.

``tse-fb mocap CONFIG [--print] [--replay FILE]`` reads ``[mocap]`` of the system
config and runs one source, looked up by kind in the registry of
:mod:`bridges.mocap_source` (``source = "natnet" | "csv" | "mcap"`` or any
registered one), built from its own table ``[mocap.<kind>]``; ``[mocap]`` holds
what every source shares. Per frame it:

1. counts missing frames (gaps in the frame numbers) and drops stale ones
   (a number at most 16 back: a late or repeated datagram; further back, or more
   than ``MAX_GAP_FRAMES`` ahead, means Motive restarted or the number is garbage,
   and counting starts again);
2. maps the markers to the base frame, ``p_base = R p_mocap + t``
   (``[mocap.mocap2base]``, Motive Y up -> base z up by default);
3. publishes ``<prefix>/mocap/markers`` (:class:`tse_fb.messages.MarkerFrame`):
   ``markers_base_m``, ``valid``, ``frame_number``, ``stamp_ns`` (capture time on
   this host's clock), ``received_ns`` (UDP arrival), ``publish_ns``,
   ``latency_s`` (capture -> publish), ``missing_frames`` (cumulative since start),
   ``source``.

When frames queue in the socket, the source publishes the newest and counts the older as
skipped ("stale backlog"); those, the kernel's drops and frames later than ``LATE_S`` are
reported under ``backpressure`` in ``mocap/stats`` and on the ``--print`` line.

This is done on the receiving thread itself, no queue in between, so a frame's
UDP arrival to its zenoh publication stays well under a millisecond
(``benchmarks/bench_mocap.py``). The zenoh publisher is express, real-time
priority, and blocks rather than drops when a link is slow (``congestion``):
the UDP receive buffer holds the frames meanwhile. ``realtime_priority`` puts
the receive thread under SCHED_FIFO so that other programs on the machine
cannot delay a frame; ``tse-fb mocap`` gives it to zenoh's threads too, which
write the frame to the link.

Like natnet_zenoh it also offers, under the robot prefix: ``mocap/server_info``,
``mocap/model`` and ``mocap/stats`` answerable by zenoh ``get`` (JSON), a
liveliness token ``mocap/alive``, and the statistics (rate, latencies, counts)
published on ``mocap/stats`` every ``stats_period_s``, with the ``mocap2base`` the
bridge applies (so a recorded log gives back the markers as Motive saw them).
``--print`` shows a live one-line status (rate, latency, markers valid), rewritten in place.
"""
from __future__ import annotations

import collections
import dataclasses
import json
import signal
import sys
import threading
import time
import typing
from pathlib import Path
from typing import Literal

import numpy as np
import zenoh

from tse_fb import config
from tse_fb.config import ConfigError, field, positive
from tse_fb.frames import MOTIVE2BASE_Y_UP, RigidTransform
from tse_fb.logs import logger
from tse_fb.messages import MarkerFrame, encode, now_ns
from tse_fb.mocap_error import MocapError
from tse_fb.runtime import realtime_priority

from .mocap_source import MocapSource, SourceFrame, import_modules, lookup, sources

STALE_WINDOW = 16             # a frame number at most this far back is a late or repeated datagram;
                              # further back means Motive restarted (or a replay looped)
LATE_S = 0.005                # arrival -> publish beyond this (a frame period at 200 Hz) is a late frame:
                              # the bridge is behind (backpressure)
MAX_GAP_FRAMES = 10_000       # a jump forward of more than 10 s at 1000 Hz (Motive's fastest cameras) is a
                              # restart or a garbage frame number, not frames missed


def _source_ok(v: str) -> str | None:
    return None if v in sources() else f"must be one of {sorted(sources())}"


def _modules_ok(v) -> str | None:
    return None if all(all(p.isidentifier() for p in m.split(".")) for m in v) else "must be dotted module names"


@dataclasses.dataclass(frozen=True)
class MocapConfig:
    """``[mocap]``: the mocap bridge, what every source shares; each source's own table is ``[mocap.<kind>]``.

    Load it with :meth:`from_mapping` (or :func:`load_config`), which types each source table by the
    registered source's ``config_class``.
    """

    modules: tuple[str, ...] = field((), doc="Python modules to import first, for the sources they register "
                                             "(a source outside bridges/, e.g. 'lab.vicon')", check=_modules_ok)
    source: str = field("natnet", doc="where frames come from, by kind: 'natnet' (Motive), 'csv' (a Motive CSV "
                                      "export), 'mcap' (a recorded log), or a registered one", check=_source_ok)
    mocap2base: RigidTransform = field(
        default_factory=lambda: RigidTransform(MOTIVE2BASE_Y_UP, (0.0, 0.0, 0.0)),
        doc="the calibrated Motive -> base transform: p_base = R p_motive + t (Motive Y up, base z up)")
    error: MocapError = field(default_factory=MocapError,
                              doc="the mocap's smooth systematic error, for tse-fb calibrate's measurement model")
    congestion: Literal["block", "drop"] = field(
        "block", doc="when a zenoh link cannot keep up: 'block' (the receive socket's buffer holds the frames "
                     "meanwhile; none is lost) or 'drop' (the newest frames are dropped, counted by subscribers)")
    realtime_priority: int = field(0, doc="SCHED_FIFO priority (1-99) of the receive thread and zenoh's threads, "
                                          "so other programs cannot delay a frame (needs root or CAP_SYS_NICE; "
                                          "0: normal scheduling)", check=lambda v: None if 0 <= v <= 99 else "must be 0 .. 99")
    stats_period_s: float = field(1.0, doc="period of the statistics on mocap/stats (s)", check=positive)
    latency_window: int = field(2000, doc="frames over which latency percentiles are taken", check=positive)
    tables: dict = field(default_factory=dict, doc="not a key: the [mocap.<kind>] tables given, typed by their "
                                                   "source's config_class (a kind not given takes its defaults)")

    @classmethod
    def from_mapping(cls, table: dict, where: str = "mocap") -> "MocapConfig":
        """``[mocap]`` from its TOML table (``zenoh`` left out): the shared keys, then each
        ``[mocap.<kind>]`` through its source; an unknown key, or a source's key left in
        ``[mocap]``, is refused by name."""
        shared = [f.name for f in dataclasses.fields(cls) if f.name != "tables"]
        own = {k: v for k, v in table.items() if k in shared}
        if "modules" in own:   # imported first: their sources are then known to the source check and below
            import_modules(config.from_mapping(cls, {"modules": own["modules"]}, where).modules)
        cfg = config.from_mapping(cls, own, where)
        known = sources()
        tables = {}
        for key, value in table.items():
            if key in shared or key == "zenoh":
                continue
            src = known.get(key)
            if src is None:
                homes = [k for k, c in sorted(known.items())
                         if key in {f.name for f in dataclasses.fields(c.config_class)}]
                hint = f"; it is a key of [{where}.{homes[0]}]" if homes else ""
                raise ConfigError(f"unknown key {where}.{key} = {value!r} (known: {', '.join(shared)}, "
                                  f"and the source tables {', '.join(sorted(known))}){hint}")
            if not isinstance(value, dict):
                raise ConfigError(f"{where}.{key} must be a table ([{where}.{key}]), got {value!r}")
            tables[key] = config.from_mapping(src.config_class, value, f"{where}.{key}")
        return dataclasses.replace(cfg, tables=tables)

    @staticmethod
    def table_class(path: str, table: dict):
        """The dataclass of the sub-table ``path`` (``mocap.<name>``) for the TOML comment tool
        (:mod:`tse_fb.config_template`): a shared field's own dataclass, else the source's config."""
        name = path.split(".")[1]
        hints = typing.get_type_hints(MocapConfig)
        if name in hints and name != "tables" and dataclasses.is_dataclass(hints[name]):
            return hints[name]
        return lookup(name).config_class

    def source_config(self, kind: str | None = None):
        """The ``[mocap.<kind>]`` table (of ``source`` by default), typed; its defaults if not given."""
        kind = self.source if kind is None else kind
        return self.tables[kind] if kind in self.tables else lookup(kind).config_class()

    def with_source(self, kind: str, **changes) -> "MocapConfig":
        """This config with ``source = kind`` and ``changes`` made to ``[mocap.<kind>]``."""
        own = dataclasses.replace(self.source_config(kind), **changes)
        return dataclasses.replace(self, source=kind, tables={**self.tables, kind: own})


def load_config(system) -> MocapConfig:
    """``[mocap]`` of a :class:`tse_fb.sysconfig.SystemConfig` (defaults if it has none)."""
    return MocapConfig.from_mapping(system.raw("mocap"), "mocap")


def make_source(cfg: MocapConfig, base_dir: Path, log) -> MocapSource:
    """The source named by ``cfg.source``, through the registry, built from its own table."""
    return lookup(cfg.source).from_config(cfg.source_config(), Path(base_dir), log)


class LatencyHistogram:
    """Latencies since start in fixed 10 us bins up to 50 ms (O(1) per frame, no GIL-heavy sorting)."""

    BIN_NS = 10_000
    BINS = 5_000

    def __init__(self):
        self.counts = [0] * (self.BINS + 1)   # the last bin holds everything beyond 50 ms
        self.n = 0
        self.max_ns = 0

    def add(self, ns: int):
        i = ns // self.BIN_NS
        self.counts[i if 0 <= i < self.BINS else (self.BINS if i > 0 else 0)] += 1
        self.n += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def summary(self) -> dict:
        """n, p50, p99, p99.9 (upper edges of their bins) and max, in seconds."""
        if not self.n:
            return {"n": 0, "p50": None, "p99": None, "p99.9": None, "max": None}
        cum = np.cumsum(self.counts)
        out = {"n": self.n}
        for name, q in (("p50", 0.5), ("p99", 0.99), ("p99.9", 0.999)):
            i = int(np.searchsorted(cum, q * self.n))
            out[name] = (i + 1) * self.BIN_NS * 1e-9 if i < self.BINS else self.max_ns * 1e-9
        out["max"] = self.max_ns * 1e-9
        return out


def _percentiles(samples) -> dict:
    if not samples:
        return {"p50": None, "p99": None, "max": None}
    a = np.fromiter(samples, dtype=float)
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(a.max())}


class MocapBridge:
    """Runs a source and publishes its frames on zenoh; see the module doc.

    Parameters
    ----------
    cfg : MocapConfig
    session : zenoh.Session
    prefix : str
        The robot's key prefix, e.g. ``"tse/tse1"``.
    base_dir : path
        Folder that relative replay paths are taken from (the config file's).
    status : bool
        Show the live one-line status on stdout.
    """

    def __init__(self, cfg: MocapConfig, session: zenoh.Session, prefix: str = "tse/tse1",
                 base_dir: str | Path = ".", status: bool = False, log=None):
        self.cfg = cfg
        self.session = session
        self.prefix = prefix
        self.log = log or logger("mocap")
        self.source = make_source(cfg, Path(base_dir), self.log)
        self.status = status
        self._m2b = cfg.mocap2base.fast()
        self._stop = threading.Event()
        self._done = threading.Event()
        self._threads: list[threading.Thread] = []
        self._decls = []
        self.seq = 0
        self.frames = 0
        self.missing = 0
        self.stale = 0
        self.restarts = 0
        self.publish_errors = 0
        self._skipped_seen = 0
        self.late = 0                                     # frames published more than LATE_S after arrival
        self.last_frame_number: int | None = None
        self.last: MarkerFrame | None = None
        self.source_frame = ""  # "mocap" (mocap2base applied) or "base", of the last frame
        self.valid_counts = [0, 0, 0]
        n = cfg.latency_window
        self._lat_capture = collections.deque(maxlen=n)   # capture -> publish (s)
        self._lat_bridge = collections.deque(maxlen=n)    # UDP arrival -> publish (s)
        self._pub_times = collections.deque(maxlen=200)   # publish_ns of the latest frames, for the rate
        self.put_done_hist = LatencyHistogram()           # UDP arrival -> zenoh put returned, since start
        self._status_len = 0

    # --- lifecycle -------------------------------------------------------------------
    def start(self) -> "MocapBridge":
        k = f"{self.prefix}/mocap"
        s = self.session
        cc = zenoh.CongestionControl.BLOCK if self.cfg.congestion == "block" else zenoh.CongestionControl.DROP
        self._pub = s.declare_publisher(f"{self.prefix}/{MarkerFrame.key}", congestion_control=cc,
                                        priority=zenoh.Priority.REAL_TIME, express=True)
        self._stats_pub = s.declare_publisher(f"{k}/stats")
        self._decls = [
            self._pub, self._stats_pub,
            s.declare_queryable(f"{k}/server_info", self._reply(f"{k}/server_info", self.source.server_info)),
            s.declare_queryable(f"{k}/model", self._reply(f"{k}/model", self.source.model)),
            s.declare_queryable(f"{k}/stats", self._reply(f"{k}/stats", self.stats)),
            s.liveliness().declare_token(f"{k}/alive"),
        ]
        self.source.open()
        t = threading.Thread(target=self._run_source, name="mocap-source", daemon=True)
        t.start()
        self._threads.append(t)
        t = threading.Thread(target=self._stats_loop, name="mocap-stats", daemon=True)
        t.start()
        self._threads.append(t)
        self.log(f"source {self.source.describe()} -> {self.prefix}/{MarkerFrame.key}")
        return self

    def _run_source(self):
        prio = self.cfg.realtime_priority
        if realtime_priority(prio, log=self.log):     # this thread only
            self.log(f"receive thread runs SCHED_FIFO priority {prio}")
        try:
            self.source.run(self._emit, self._stop)
        finally:
            self._done.set()

    def stop(self):
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the source ends (a replay finished) or ``stop()``; True if it ended."""
        end = None if timeout is None else time.monotonic() + timeout
        while not self._done.wait(0.2):
            if self._stop.is_set() or (end is not None and time.monotonic() > end):
                return self._done.is_set()
        return True

    def close(self):
        self._stop.set()
        for t in self._threads:
            t.join(timeout=3.0)
        self._threads = []
        self.source.close()
        if self.status and self._status_len:
            sys.stdout.write("\n")
            sys.stdout.flush()
        try:
            self._publish_stats()
        except Exception:  # noqa: BLE001 - the session may be closing
            pass
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._decls = []

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # --- the per-frame path ----------------------------------------------------------
    def _emit(self, sf: SourceFrame):
        fn = sf.frame_number
        last = self.last_frame_number
        skipped = self.source.counts.get("stale backlog", 0)     # received but skipped: not missing
        new_skipped, self._skipped_seen = skipped - self._skipped_seen, skipped
        if last is not None:
            if fn > last + 1 + MAX_GAP_FRAMES:
                self.restarts += 1
                self.log(f"frame number jumped {last} -> {fn} (more than {MAX_GAP_FRAMES} ahead): "
                         f"a restart or a garbage number, not counted as missing frames")
            elif fn > last + 1:
                self.missing += max(0, fn - last - 1 - new_skipped)
            elif fn <= last:
                if last - fn < STALE_WINDOW:
                    self.stale += 1
                    return
                self.restarts += 1
                self.log(f"frame numbers restarted ({last} -> {fn})")
        self.last_frame_number = fn
        self.source_frame = sf.frame
        if sf.frame == "mocap":
            m2b = self._m2b
            markers = (m2b(sf.markers[0]), m2b(sf.markers[1]), m2b(sf.markers[2]))
        else:
            markers = sf.markers
        self.seq += 1
        pub_ns = now_ns()
        msg = MarkerFrame(seq=self.seq, stamp_ns=sf.stamp_ns, publish_ns=pub_ns, frame_number=fn,
                          markers_base_m=markers, valid=sf.valid, latency_s=(pub_ns - sf.stamp_ns) * 1e-9,
                          missing_frames=self.missing, source=self.source.kind, received_ns=sf.received_ns)
        try:
            self._pub.put(encode(msg))
        except Exception as exc:  # noqa: BLE001 - a closing session must not kill the receive loop
            self.publish_errors += 1
            if self.publish_errors <= 5:
                self.log(f"cannot publish frame {fn}: {exc}")
            return
        self.put_done_hist.add(time.time_ns() - sf.received_ns)
        if pub_ns - sf.received_ns > LATE_S * 1e9:
            self.late += 1
        self.frames += 1
        self.last = msg
        v = sf.valid
        self.valid_counts[0] += v[0]
        self.valid_counts[1] += v[1]
        self.valid_counts[2] += v[2]
        self._lat_capture.append(msg.latency_s)
        self._lat_bridge.append((pub_ns - sf.received_ns) * 1e-9)
        self._pub_times.append(pub_ns)

    # --- statistics ------------------------------------------------------------------------
    @property
    def rate_hz(self) -> float:
        """Frames published per second over the latest ones (0 when nothing came for a second)."""
        t = list(self._pub_times)
        if len(t) < 2 or now_ns() - t[-1] > 1_000_000_000:
            return 0.0
        return (len(t) - 1) / ((t[-1] - t[0]) * 1e-9)

    def stats(self) -> dict:
        last = self.last
        return {
            "source": self.source.describe(),
            "rate_hz": self.rate_hz,
            "frames_published": self.frames,
            "missing_frames": self.missing,
            "stale_frames": self.stale,
            "frame_restarts": self.restarts,
            "publish_errors": self.publish_errors,
            "backpressure": self.backpressure(),
            "malformed_packets": self.malformed(),
            "counts": dict(self.source.counts),
            "last_frame_number": self.last_frame_number,
            "valid": list(last.valid) if last else None,
            "valid_fraction": [c / self.frames if self.frames else 0.0 for c in self.valid_counts],
            "latency_capture_to_publish_s": _percentiles(list(self._lat_capture)),
            "latency_arrival_to_publish_s": _percentiles(list(self._lat_bridge)),
            "latency_arrival_to_put_done_since_start_s": self.put_done_hist.summary(),
            # the transform applied to Motive-frame sources, so a log can give back what Motive saw
            "mocap2base": {"rotation": [list(r) for r in self.cfg.mocap2base.rotation],
                           "translation_m": list(self.cfg.mocap2base.translation_m),
                           "applied": self.source_frame == "mocap"},
        }

    def backpressure(self) -> dict:
        """Signs that the bridge falls behind: datagrams the kernel dropped (full receive buffer), frames
        skipped because newer ones waited behind them, and frames published later than ``LATE_S``."""
        return {"kernel_drops": getattr(self.source, "kernel_drops", 0),
                "stale_backlog": self.source.counts.get("stale backlog", 0),
                "late_frames": self.late, "late_bound_s": LATE_S}

    def malformed(self) -> int:
        """Datagrams or records refused as malformed (truncated, oversized, garbage, ...)."""
        kinds = self.source.malformed_kinds
        return sum(n for k, n in self.source.counts.items() if k in kinds)

    def _publish_stats(self):
        self._stats_pub.put(json.dumps(self.stats()).encode())

    def _reply(self, key: str, what):
        def on_query(query):
            try:
                query.reply(key, json.dumps(what()).encode())
            except Exception as exc:  # noqa: BLE001 - a failed reply must not reach zenoh's thread
                self.log(f"cannot answer {key}: {exc}")
        return on_query

    def _stats_loop(self):
        period = self.cfg.stats_period_s
        next_stats = time.monotonic() + period
        while not self._stop.wait(0.25 if self.status else min(period, 0.5)):
            now = time.monotonic()
            if self.status:
                self._print_status()
            if now >= next_stats:
                next_stats = now + period
                self._publish_stats()

    def status_line(self) -> str:
        last = self.last
        cap = _percentiles(list(self._lat_capture)[-200:])
        br = _percentiles(list(self._lat_bridge)[-200:])
        if last is None:
            valid = "no frames yet"
        else:
            valid = f"valid {sum(last.valid)}/3 " + "".join("+" if v else "-" for v in last.valid)
        lat = (f"latency {cap['p50'] * 1e3:.2f} ms (p99 {cap['p99'] * 1e3:.2f}) | bridge {br['p99'] * 1e3:.3f} ms"
               if cap["p50"] is not None else "latency -")
        refused = self.malformed()
        bp = self.backpressure()
        behind = (f" | behind: kernel drops {bp['kernel_drops']} skipped {bp['stale_backlog']} late {bp['late_frames']}"
                  if bp["kernel_drops"] or bp["stale_backlog"] or bp["late_frames"] else "")
        return (f"{self.source.describe()} | {self.rate_hz:6.1f} Hz | {lat} | {valid} | "
                f"frame {self.last_frame_number} missing {self.missing} malformed {refused}{behind}")

    def _print_status(self):
        line = self.status_line()
        sys.stdout.write("\r\x1b[2K" + line)
        sys.stdout.flush()
        self._status_len = len(line)


# --- command line -----------------------------------------------------------------------------
def add_arguments(parser):
    parser.add_argument("config", help="system config TOML (its [mocap] table)")
    parser.add_argument("--print", action="store_true", help="show a live one-line status (rate, latency, markers)")
    parser.add_argument("--replay", metavar="FILE", help="replay a Motive CSV export (.csv) or a recorded log "
                                                         "(.mcap) instead of the configured source")


def main(args) -> int:
    from tse_fb.runtime import SWITCH_INTERVAL_S, freeze_startup_objects
    from tse_fb.sysconfig import SystemConfig
    from tse_fb.transport import open_session

    cfg = SystemConfig(args.config)
    mcfg = load_config(cfg)
    base_dir = cfg.dir
    if args.replay:
        path = Path(args.replay).resolve()
        if path.suffix.lower() in (".csv", ".mcap"):
            mcfg = mcfg.with_source(path.suffix.lower()[1:], path=str(path))
        else:
            raise ConfigError(f"--replay {args.replay!r}: give a .csv (Motive export) or .mcap (recorded log)")
    zcfg = cfg.zenoh("mocap")
    # A thread woken by a datagram waits for the GIL up to the switch interval (5 ms by default)
    # while another thread computes; keep that wait well under the per-frame budget.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    session = open_session(zcfg)
    try:
        bridge = MocapBridge(mcfg, session, zcfg.prefix, base_dir=base_dir, status=args.print)
        signal.signal(signal.SIGTERM, lambda *_: bridge.stop())
        bridge.start()
        from tse_fb.clock import clock_for
        clock = clock_for(session, zcfg, "mocap")  # answers the others' clock echoes
        freeze_startup_objects()   # no full garbage collection through the start-up objects mid-frame
        # zenoh's own threads write each frame to the link: a program of normal priority must not
        # hold them up either (the receive thread took the priority itself when it started)
        realtime_priority(mcfg.realtime_priority, whole_process=True, log=bridge.log)
        try:
            bridge.wait()
        except KeyboardInterrupt:
            pass
        finally:
            clock.close()
            bridge.close()
    finally:
        session.close()
    return 0


__all__ = ["MocapConfig", "MocapBridge", "load_config", "make_source"]
