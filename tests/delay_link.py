"""A TCP relay that delays what it forwards, for the cross-host proof on kernels without ``tc netem``.

Every cross-host link of the lab (tests/netlab.py) is a zenoh TCP (TLS) connection from a client to
the router on the "control" host. Where ``sch_netem`` is missing, this relay takes the router's
address on that host and forwards each connection to the router, which then listens on the host's
loopback only. Each chunk is held ``delay`` ± ``jitter`` (normal, clipped at 0) before it is
forwarded, in order, in both directions: the client's and the control host's egress delay that
``tc netem delay 1ms 0.2ms`` on each host's link would add. Connections from the control host itself
go over its loopback in the real lab, so they are forwarded undelayed. TLS passes through untouched
(the relay sees ciphertext only). A cut link stalls the relay's connections like any other; a killed
router closes them, and clients reconnect through the relay to the restarted one.

    python tests/delay_link.py LISTEN_HOST:PORT UPSTREAM_HOST:PORT [--delay-ms 1] [--jitter-ms 0.2]
                               [--undelayed HOST]
"""
from __future__ import annotations

import argparse
import collections
import os
import random
import signal
import socket
import sys
import threading
import time


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


class _Direction:
    """One direction of one connection: a reader that stamps each chunk with its due time, a writer
    that sends it then (TCP keeps order, so due times never decrease)."""

    def __init__(self, src: socket.socket, dst: socket.socket, delay_s: float, jitter_s: float,
                 close_both, rng: random.Random):
        self.src, self.dst = src, dst
        self.delay_s, self.jitter_s = delay_s, jitter_s
        self.close_both = close_both
        self.rng = rng
        self.queue: collections.deque = collections.deque()
        self.ready = threading.Condition()
        self.last_due = 0.0

    def start(self):
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._write, daemon=True).start()

    def _read(self):
        while True:
            try:
                data = self.src.recv(65536)
            except OSError:
                data = b""
            now = time.monotonic()
            d = max(0.0, self.rng.gauss(self.delay_s, self.jitter_s)) if self.delay_s > 0 else 0.0
            self.last_due = max(self.last_due, now + d)
            with self.ready:
                self.queue.append((self.last_due, data))
                self.ready.notify()
            if not data:
                return

    def _write(self):
        while True:
            with self.ready:
                while not self.queue:
                    self.ready.wait()
                due, data = self.queue.popleft()
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            if not data:
                self.close_both()
                return
            try:
                self.dst.sendall(data)
            except OSError:
                self.close_both()
                return


def _serve(client: socket.socket, peer, upstream: tuple[str, int], undelayed: set, delay_s: float,
           jitter_s: float, rng: random.Random):
    try:
        up = socket.create_connection(upstream, timeout=2.0)
    except OSError:
        client.close()   # the router is down: the client sees its connection closed, as it would
        return
    up.settimeout(None)
    for s in (client, up):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    lock = threading.Lock()
    closed = []

    def close_both():
        with lock:
            if closed:
                return
            closed.append(True)
        for s in (client, up):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    d = 0.0 if peer[0] in undelayed else delay_s   # the control host's own programs use its loopback
    _Direction(client, up, d, jitter_s, close_both, rng).start()
    _Direction(up, client, d, jitter_s, close_both, rng).start()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("listen")
    p.add_argument("upstream")
    p.add_argument("--delay-ms", type=float, default=1.0)
    p.add_argument("--jitter-ms", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--realtime", type=int, default=0, metavar="PRIORITY",
                   help="SCHED_FIFO priority of the relay's threads: a wire is never late for want of a CPU")
    p.add_argument("--undelayed", action="append", default=[], metavar="HOST",
                   help="clients from this address are forwarded without delay (the relay's own host)")
    args = p.parse_args(argv)
    listen, upstream = _addr(args.listen), _addr(args.upstream)
    rng = random.Random(args.seed)
    if args.realtime > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime))   # its threads inherit it
        except (PermissionError, OSError) as exc:
            print(f"delay_link: SCHED_FIFO {args.realtime} not granted ({exc})", flush=True)
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(listen)
    server.listen(64)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    print(f"delay_link: {listen[0]}:{listen[1]} -> {upstream[0]}:{upstream[1]}, "
          f"delay {args.delay_ms} ms +- {args.jitter_ms} ms", flush=True)
    while True:
        client, peer = server.accept()
        _serve(client, peer, upstream, set(args.undelayed), args.delay_ms / 1e3, args.jitter_ms / 1e3, rng)


if __name__ == "__main__":
    sys.exit(main())
