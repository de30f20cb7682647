"""A TCP relay that delays what it forwards, for the cross-host proof on kernels without ``tc netem``.

Every cross-host link of the lab (tests/netlab.py) is a zenoh TCP (TLS) connection from a client to
the router on the "control" host. Where ``sch_netem`` is missing, this relay takes the router's
address on that host and forwards each connection to the router, which then listens on the host's
loopback only. Each chunk is held ``delay`` ± ``jitter`` (normal, clipped at 0) before it is
forwarded, in order, in both directions: the client's and the control host's egress delay that
``tc netem delay 1ms 0.2ms`` on each host's link would add. The control host's own programs reach the
router on its loopback, not through the relay, as they would in the real lab. TLS passes through untouched
(the relay sees ciphertext only). A cut link stalls the relay's connections like any other; a killed
router closes them, and clients reconnect through the relay to the restarted one.

    python tests/delay_link.py LISTEN_HOST:PORT UPSTREAM_HOST:PORT [--delay-ms 1] [--jitter-ms 0.2]
"""
from __future__ import annotations

import argparse
import heapq
import os
import random
import selectors
import signal
import socket
import sys
import time


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


class _Link:
    """One relayed connection: two sockets, and per direction the chunks waiting for their due time."""

    def __init__(self, client: socket.socket, up: socket.socket):
        self.socks = (client, up)
        self.last_due = [0.0, 0.0]   # per direction (0: client -> up, 1: up -> client): TCP keeps order
        self.out = [bytearray(), bytearray()]   # per socket: due bytes its kernel buffer had no room for
        self.closed = False

    def close(self):
        if self.closed:
            return
        self.closed = True
        for s in self.socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()


class Relay:
    """Every connection in one thread: a selector for what arrives, a heap of (due time, chunk) for
    what leaves. (A thread per direction costs a wake-up of two threads per chunk: on a small
    machine the relay then takes the CPU that the lab's programs need.)"""

    def __init__(self, listen: tuple[str, int], upstream: tuple[str, int], delay_s: float, jitter_s: float,
                 rng: random.Random):
        self.upstream, self.delay_s, self.jitter_s = upstream, delay_s, jitter_s
        self.rng = rng
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(listen)
        self.server.listen(64)
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.server, selectors.EVENT_READ, None)
        self.due: list = []          # heap of (due, n, link, direction, chunk); chunk b"" means closed
        self.n = 0

    def _accept(self):
        client, peer = self.server.accept()
        try:
            up = socket.create_connection(self.upstream, timeout=2.0)
        except OSError:
            client.close()           # the router is down: the client sees its connection closed, as it would
            return
        for sock in (client, up):
            sock.setblocking(False)  # a stalled peer (a cut link) must not stall the other links
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        link = _Link(client, up)
        self.sel.register(client, selectors.EVENT_READ, (link, 0))
        self.sel.register(up, selectors.EVENT_READ, (link, 1))

    def _read(self, link: _Link, direction: int):
        try:
            data = link.socks[direction].recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:                 # closed: the other side is closed once what came before is sent
            try:
                self.sel.unregister(link.socks[direction])
            except (KeyError, ValueError):
                pass
        now = time.monotonic()
        d = max(0.0, self.rng.gauss(self.delay_s, self.jitter_s)) if self.delay_s > 0 else 0.0
        link.last_due[direction] = max(link.last_due[direction], now + d)
        self.n += 1
        heapq.heappush(self.due, (link.last_due[direction], self.n, link, direction, data))

    def _send_due(self):
        now = time.monotonic()
        while self.due and self.due[0][0] <= now:
            _, _, link, direction, data = heapq.heappop(self.due)
            if link.closed:
                continue
            if not data:              # one side closed: close both, once what came before it is sent
                self._close(link)
                continue
            link.out[1 - direction] += data
            self._flush(link, 1 - direction)

    def _flush(self, link: _Link, index: int):
        """Send what waits for socket ``index``; what does not fit waits for EVENT_WRITE."""
        buf = link.out[index]
        try:
            while buf:
                sent = link.socks[index].send(buf)
                del buf[:sent]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._close(link)
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if buf else 0)
        try:
            self.sel.modify(link.socks[index], events, (link, index))
        except (KeyError, ValueError):   # its read side already ended
            if buf:
                self.sel.register(link.socks[index], selectors.EVENT_WRITE, (link, index))

    def _close(self, link: _Link):
        for sock in link.socks:
            try:
                self.sel.unregister(sock)
            except (KeyError, ValueError):
                pass
        link.close()

    def serve_forever(self):
        while True:
            timeout = max(0.0, self.due[0][0] - time.monotonic()) if self.due else None
            for key, events in self.sel.select(timeout):
                if key.data is None:
                    self._accept()
                    continue
                link, index = key.data
                if events & selectors.EVENT_WRITE and not link.closed:
                    self._flush(link, index)
                if events & selectors.EVENT_READ and not link.closed:
                    self._read(link, index)
            self._send_due()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("listen")
    p.add_argument("upstream")
    p.add_argument("--delay-ms", type=float, default=1.0)
    p.add_argument("--jitter-ms", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--realtime", type=int, default=0, metavar="PRIORITY",
                   help="SCHED_FIFO priority of the relay's threads: a wire is never late for want of a CPU")
    args = p.parse_args(argv)
    listen, upstream = _addr(args.listen), _addr(args.upstream)
    if args.realtime > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.realtime))
        except (PermissionError, OSError) as exc:
            print(f"delay_link: SCHED_FIFO {args.realtime} not granted ({exc})", flush=True)
    relay = Relay(listen, upstream, args.delay_ms / 1e3, args.jitter_ms / 1e3, random.Random(args.seed))
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    print(f"delay_link: {listen[0]}:{listen[1]} -> {upstream[0]}:{upstream[1]}, "
          f"delay {args.delay_ms} ms +- {args.jitter_ms} ms", flush=True)
    relay.serve_forever()


if __name__ == "__main__":
    sys.exit(main())
