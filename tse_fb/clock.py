"""Clock offsets between the programs' hosts: an NTP-like echo over zenoh.

Each program answers ``<prefix>/clock/<role>`` with its wall clock (``time.time_ns``)
and, every ``clock_period_s``, asks each program it hears from ``clock_samples``
times: with t0 sent and t1 received on its own clock and t the answer,
offset = t - (t0 + t1) / 2, uncertainty = (t1 - t0) / 2; the sample with the
shortest round trip counts (the one least delayed either way). A program then
takes another host's stamp onto its own clock with :meth:`ClockSync.to_local`, and
publishes the offsets on ``clock/status``. With ``clock_period_s = 0`` it only
answers and every offset is 0 (one host). The reasoning: docs/hosts.md.
"""
from __future__ import annotations

import dataclasses
import struct
import threading
import time
from typing import Callable

from .messages import ClockStatus, encode
from .logs import logger

_STAMP = struct.Struct("<q")


@dataclasses.dataclass(frozen=True)
class Offset:
    """A peer's clock minus ours, its uncertainty and the round trip it came from (ns)."""

    offset_ns: int
    uncertainty_ns: int
    rtt_ns: int
    measured_ns: int  # our clock when measured


class ClockSync:
    """Answer clock echoes for ``role`` and measure the offsets to ``peers``.

    Parameters
    ----------
    session : zenoh.Session
    prefix, role : str
        The robot prefix and this program's role (``tse_fb.access.ROLES``).
    peers : sequence of str
        Roles whose clocks to measure.
    period_s : float
        Measure every this long; 0: answer only.
    samples : int
        Echo round trips per measurement.
    now : callable, optional
        This host's clock (ns); tests give a shifted one.
    """

    TIMEOUT_S = 0.5  # one echo unanswered for this long does not count

    def __init__(self, session, prefix: str, role: str, peers=(), period_s: float = 0.0, samples: int = 8,
                 now: Callable[[], int] = time.time_ns, log: Callable[[str], None] | None = None):
        self.session, self.prefix, self.role = session, prefix, role
        self.peers = tuple(p for p in peers if p != role) if period_s > 0 else ()
        self.period_s, self.samples, self.now = period_s, samples, now
        self.offsets: dict[str, Offset] = {}
        self._log = log or logger(role)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._queryable = None
        self._pub = None
        self._seq = 0

    def start(self) -> "ClockSync":
        def answer(query):
            query.reply(query.key_expr, _STAMP.pack(self.now()))
        self._queryable = self.session.declare_queryable(f"{self.prefix}/clock/{self.role}", answer)
        if self.peers:
            self._pub = self.session.declare_publisher(f"{self.prefix}/{ClockStatus.key}")
            self._thread = threading.Thread(target=self._loop, name="clock-sync", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for d in (self._queryable, self._pub):
            if d is not None:
                try:
                    d.undeclare()
                except Exception:  # the session may be closed already
                    pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # --- measuring ---------------------------------------------------------------------------
    def echo(self, peer: str) -> tuple[int, int] | None:
        """One round trip to ``peer``: (offset, round trip) in ns, or None if unanswered."""
        t0 = self.now()
        for reply in self.session.get(f"{self.prefix}/clock/{peer}", timeout=self.TIMEOUT_S):
            t1 = self.now()
            if reply.ok is None:
                continue
            (t,) = _STAMP.unpack(reply.ok.payload.to_bytes())
            return t - (t0 + t1) // 2, t1 - t0
        return None

    def measure(self, peer: str) -> Offset | None:
        """The min-round-trip offset to ``peer`` over ``samples`` echoes (None: no answer)."""
        best = None
        for _ in range(self.samples):
            got = self.echo(peer)
            if got is not None and (best is None or got[1] < best[1]):
                best = got
            if self._stop.is_set():
                break
        if best is None:
            return None
        return Offset(best[0], best[1] // 2, best[1], self.now())

    def _loop(self) -> None:
        while not self._stop.is_set():
            changed = []
            for peer in self.peers:
                o = self.measure(peer)
                if o is None:
                    continue
                old = self.offsets.get(peer)
                self.offsets[peer] = o
                if old is None or abs(o.offset_ns - old.offset_ns) > max(o.uncertainty_ns, 1_000_000):
                    changed.append(peer)
            if changed:
                self._log("clock offsets " + self.describe())
            self._publish()
            self._stop.wait(self.period_s)

    def _publish(self) -> None:
        if self._pub is None:
            return
        peers = [p for p in self.peers if p in self.offsets]
        self._seq += 1
        msg = ClockStatus(seq=self._seq, stamp_ns=self.now(), role=self.role, peers=tuple(peers),
                          offset_s=tuple(self.offsets[p].offset_ns * 1e-9 for p in peers),
                          uncertainty_s=tuple(self.offsets[p].uncertainty_ns * 1e-9 for p in peers))
        try:
            self._pub.put(encode(msg))
        except Exception:  # the session is closing
            pass

    # --- using ---------------------------------------------------------------------------------
    def offset_ns(self, peer: str) -> int:
        """``peer``'s clock minus ours (ns); 0 while unmeasured (or with measuring off)."""
        o = self.offsets.get(peer)
        return 0 if o is None else o.offset_ns

    def to_local(self, peer: str, stamp_ns: int) -> int:
        """A stamp on ``peer``'s clock, on ours (0 stays 0: no stamp)."""
        return stamp_ns - self.offset_ns(peer) if stamp_ns else 0

    def describe(self) -> str:
        """'drives -1300.112 ms +-0.210 ms, ...' for logs."""
        return ", ".join(f"{p} {o.offset_ns * 1e-6:+.3f} ms +-{o.uncertainty_ns * 1e-6:.3f} ms"
                         for p, o in self.offsets.items()) or "not measured yet"


class NoClock:
    """A ClockSync stand-in for one host: every offset 0."""

    offsets: dict = {}

    def offset_ns(self, peer: str) -> int:
        return 0

    def to_local(self, peer: str, stamp_ns: int) -> int:
        return stamp_ns

    def describe(self) -> str:
        return "one clock"


def clock_for(session, zcfg, role: str, log=None) -> ClockSync:
    """A started ClockSync for ``role`` from its ZenohConfig (peers: whom it hears from)."""
    from .access import publishers_read_by
    return ClockSync(session, zcfg.prefix, role, publishers_read_by(role), zcfg.clock_period_s,
                     zcfg.clock_samples, log=log).start()


__all__ = ["Offset", "ClockSync", "NoClock", "clock_for"]
