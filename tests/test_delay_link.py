"""The user-space link delay of the cross-host proof (tests/delay_link.py), on loopback."""
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

RELAY = Path(__file__).with_name("delay_link.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _echo_server():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)

    def serve():
        while True:
            try:
                c, _ = srv.accept()
            except OSError:
                return
            def echo(c=c):
                with c:
                    while data := c.recv(65536):
                        c.sendall(data)
            threading.Thread(target=echo, daemon=True).start()
    threading.Thread(target=serve, daemon=True).start()
    return srv


def _round_trips(port: int, n: int = 40) -> np.ndarray:
    c = socket.create_connection(("127.0.0.1", port))
    c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    rtt, got = [], b""
    with c:
        for i in range(n):
            msg = f"{i:06d}".encode()
            t = time.perf_counter()
            c.sendall(msg)
            got = b""
            while len(got) < len(msg):
                got += c.recv(64)
            rtt.append(time.perf_counter() - t)
            assert got == msg                               # in order, intact
    return np.array(rtt)


def _relay(args):
    port = _free_port()
    p = subprocess.Popen([sys.executable, str(RELAY), f"127.0.0.1:{port}", *args], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().startswith("delay_link:")
    return p, port


def test_each_direction_is_delayed_in_order():
    srv = _echo_server()
    up = f"127.0.0.1:{srv.getsockname()[1]}"
    delayed, port = _relay([up, "--delay-ms", "5", "--jitter-ms", "0.5"])
    try:
        rtt = _round_trips(port)
        assert 9.0e-3 < np.median(rtt) < 14e-3, rtt       # 5 ms out and 5 ms back
        assert rtt.min() > 8.0e-3                          # jitter 0.5 ms: never near zero
    finally:
        delayed.terminate()
        delayed.wait(5)
        srv.close()


def test_a_dead_upstream_closes_the_client_connection():
    dead = _free_port()
    p, port = _relay([f"127.0.0.1:{dead}"])
    try:
        c = socket.create_connection(("127.0.0.1", port))
        c.settimeout(3.0)
        assert c.recv(16) == b""                           # closed, as a killed router's link would be
        c.close()
    finally:
        p.terminate()
        p.wait(5)
