"""A burst of real NatNet frames into the mocap bridge: arrival -> publish latency and backpressure.

``python benchmarks/bench_mocap_burst.py [--frames 10000] [--seconds 0.2]`` sends the frames from a
scripted Motive (its two sockets on loopback) to a NatNetSource inside a MocapBridge publishing on
a loopback zenoh session, and prints the arrival -> publish percentiles with the bridge's
backpressure counts. :func:`burst` is the helper the tests use.
"""
from __future__ import annotations

import argparse
import json
import socket
import threading
import time

from bridges import natnet as nn
from bridges.mocap_bridge import MocapBridge, MocapConfig
from tse_fb.sysconfig import free_port_block
from tse_fb.transport import loopback_config, open_session

V41 = nn.Version(4, 1)
APEX = tuple((1 << 16) | k for k in (1, 2, 3))


def frame(fn: int) -> bytes:
    labeled = tuple(nn.LabeledMarker(i, (0.1 * k, 0.2, 0.3), 0.01, 0, 0.0) for k, i in enumerate(APEX))
    return nn.pack_frame(nn.FrameOfData(frame_number=fn, labeled_markers=labeled, timestamp=1.0), V41)


class ScriptedMotive:
    """Motive's command and data sockets on loopback; answers NAT_CONNECT with a unicast server info."""

    def __init__(self):
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind(("127.0.0.1", 0))
        self.data.bind(("127.0.0.1", 0))
        self.cmd.settimeout(0.05)
        self.client = None
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    @property
    def ports(self) -> tuple[int, int]:
        return self.cmd.getsockname()[1], self.data.getsockname()[1]

    def _run(self):
        info = nn.ServerInfo("Motive", nn.Version(3, 1), V41, 10_000_000, self.ports[1], False, "239.255.42.99")
        while not self._stop.is_set():
            try:
                data, addr = self.cmd.recvfrom(65536)
            except (socket.timeout, OSError):
                continue
            if data[0] == nn.NAT_CONNECT:
                self.client = addr
                self.cmd.sendto(nn.pack_server_info(info), addr)
            elif data[0] == nn.NAT_REQUEST_MODELDEF:
                self.cmd.sendto(nn.pack_model_definitions(nn.ModelDefinitions(()), V41), addr)

    def close(self):
        self._stop.set()
        self._t.join()
        self.cmd.close()
        self.data.close()


def burst(frames: int = 10_000, seconds: float = 0.2, settle_s: float = 1.0) -> dict:
    """Send ``frames`` frames evenly over ``seconds`` and return the bridge's view of them:
    frames published, arrival -> publish percentiles (s) over all of them, backpressure counts."""
    import sys
    from tse_fb.runtime import SWITCH_INTERVAL_S
    sys.setswitchinterval(SWITCH_INTERVAL_S)          # as `tse-fb mocap` runs
    motive = ScriptedMotive()
    port = free_port_block(1)
    session = open_session(loopback_config(port))
    cmd, data = motive.ports
    cfg = MocapConfig(latency_window=frames).with_source("natnet", command_port=cmd, data_port=data,
                                                         marker_ids=APEX, echo_count=0)
    bridge = MocapBridge(cfg, session, log=lambda m: None)
    try:
        bridge.start()
        end = time.monotonic() + 5.0
        while (motive.client is None or bridge.source.info is None) and time.monotonic() < end:
            time.sleep(0.01)
        assert bridge.source.info is not None, "the bridge never connected"
        packets = [frame(n) for n in range(1, frames + 1)]
        target = motive.client
        batch = 50
        period = seconds * batch / frames
        t0 = time.monotonic()
        for k in range(0, frames, batch):
            for p in packets[k:k + batch]:
                motive.data.sendto(p, target)
            delay = t0 + (k // batch + 1) * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        sent_s = time.monotonic() - t0
        last = 0
        end = time.monotonic() + settle_s + 10.0
        while time.monotonic() < end:           # until the bridge has been idle for settle_s
            time.sleep(settle_s / 4)
            if bridge.frames == last and bridge.last_frame_number is not None:
                break
            last = bridge.frames
        stats = bridge.stats()
        lat = stats["latency_arrival_to_publish_s"]
        return {"frames_sent": frames, "send_s": sent_s, "frames_published": bridge.frames,
                "last_frame_number": bridge.last_frame_number,
                "arrival_to_publish_p50_s": lat["p50"], "arrival_to_publish_p99_s": lat["p99"],
                "arrival_to_publish_max_s": lat["max"],
                "backpressure": stats.get("backpressure"), "missing_frames": stats["missing_frames"]}
    finally:
        bridge.close()
        session.close()
        motive.close()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--seconds", type=float, default=0.2)
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    for _ in range(a.runs):
        print(json.dumps(burst(a.frames, a.seconds)))


if __name__ == "__main__":
    main()
