"""A fail-safe estop (issue 10, item 3): anything on ``estop`` stops the drives, a payload
that does not decode too ("malformed estop"); only a release must be valid and fresh; a
1 MB reason is refused and copied nowhere, and the SYNC keeps its period."""
import threading
import time

import numpy as np
import pytest

from tse_fb.messages import TEXT_MAX, Estop, now_ns
from test_drives import GEOM, PERIOD, Q0, hold, process, quick_stop_frames  # noqa: F401  (process: the fixture)


def commanding(peer, seconds):
    t = threading.Thread(target=hold, args=(peer, Q0, seconds), daemon=True)
    t.start()
    return t


def stop_after(proc, peer, payload: bytes):
    """Publish ``payload`` on estop while commanding; (seconds from the put to the last drive's
    quick-stop RPDO on the bus, the first state showing the stop)."""
    nodes = set(GEOM.actuators.node_ids)
    hold(peer, Q0, 0.05)
    t = commanding(peer, 0.4)
    seen, done, bus, thread = quick_stop_frames(proc.master.bus_config.channel, nodes)
    try:
        time.sleep(0.05)
        t_put = time.time()
        peer.session.put(peer.keys.estop, payload)
        s = peer.wait(lambda s: not s.enabled and s.stop_reason.startswith(("malformed estop", "estop")))
        time.sleep(0.03)
    finally:
        done.set()
        thread.join()
        bus.shutdown()
        t.join()
    assert set(seen) == nodes
    return max(seen.values()) - t_put, s


@pytest.mark.parametrize("payload, reason", [
    (b"garbage", "malformed estop: Estop: not valid JSON"),
    (b'{"reason": "operator"}', "malformed estop: Estop: Object missing required field `seq`"),
    (b'{"seq": 1, "stamp_ns": 1, "release": true, "release": false}', "malformed estop: Estop: key 'release' given"),
])
def test_any_payload_on_estop_stops_within_a_sync_period(process, payload, reason):
    proc, peer = process
    after_s, s = stop_after(proc, peer, payload)
    print(f"estop {payload[:24]!r}: quick-stop RPDOs {after_s * 1e3:.2f} ms after the put")
    assert after_s <= PERIOD + 0.005, after_s
    assert s.stop_reason.startswith(reason), s.stop_reason
    hold(peer, Q0, 0.15)  # latched: commands refused, the drives stay stopped
    s = peer.wait(lambda s: set(s.cia402_state) == {"QUICK_STOP_ACTIVE"})
    assert not s.enabled and "send an estop release first" in s.last_refusal


def test_only_a_valid_fresh_release_unlatches(process):
    proc, peer = process
    _, s = stop_after(proc, peer, b"\xff\x00")
    time.sleep(0.05)  # the commands still in flight are refused first
    for payload, missing in ((b'{"release": true}', "seq"), (b'{"seq": 5, "release": true, "sender": "op"}',
                                                            "stamp_ns")):  # no seq / no stamp
        peer.session.put(peer.keys.estop, payload)
        s = peer.wait(lambda s: f"missing required field `{missing}`" in s.last_refusal)
        assert s.stop_reason.startswith("malformed estop: Estop: not valid JSON")  # the first reason stays
    peer.estop.put(Estop(seq=6, stamp_ns=now_ns() - 1_000_000_000, sender="op", release=True))  # stale
    s = peer.wait(lambda s: "estop release seq 6 from 'op' refused: stamped 1.0" in s.last_refusal)
    peer.estop.put(Estop(seq=7, stamp_ns=now_ns() + 90_000_000, sender="op", release=True))  # ahead
    s = peer.wait(lambda s: "estop release seq 7 from 'op' refused: stamped 0.09" in s.last_refusal)
    assert "in the future (max_clock_skew_s 0.02)" in s.last_refusal
    time.sleep(0.1)
    s = peer.states[-1]
    assert s.stop_reason.startswith("malformed estop") and set(s.cia402_state) == {"QUICK_STOP_ACTIVE"}
    peer.estop.put(Estop(seq=8, stamp_ns=now_ns(), sender="op", release=True))
    peer.wait(lambda s: s.stop_reason == "released; waiting for a command")
    peer.estop.put(Estop(seq=8, stamp_ns=now_ns(), sender="op", reason="again"))
    peer.wait(lambda s: s.stop_reason == "estop from 'op': again")
    peer.estop.put(Estop(seq=8, stamp_ns=now_ns(), sender="op", release=True))  # the same seq replayed
    s = peer.wait(lambda s: "seq 8 is not after the last obeyed release's 8" in s.last_refusal)
    assert s.stop_reason == "estop from 'op': again"


def test_a_megabyte_reason_is_refused_copied_nowhere_and_the_sync_keeps_time(process):
    proc, peer = process
    hold(peer, Q0, 0.05)
    big = ('{"seq": 1, "stamp_ns": %d, "sender": "x", "reason": "%s"}' % (now_ns(), "r" * 1_000_000)).encode()
    n_sync = len(proc.sync_ns)
    end = time.monotonic() + 1.0
    while time.monotonic() < end:  # 100 Hz of them, for a second
        peer.session.put(peer.keys.estop, big)
        time.sleep(PERIOD)
    time.sleep(0.05)
    s = peer.states[-1]
    assert not s.enabled and s.stop_reason.startswith("malformed estop: Estop: payload of 1000")
    assert "MAX_PAYLOAD_BYTES 65536" in s.stop_reason
    assert len(s.stop_reason) <= TEXT_MAX and len(s.last_refusal) <= TEXT_MAX
    periods = np.diff(np.asarray(proc.sync_ns[n_sync:], dtype=np.int64)) * 1e-9
    p99 = float(np.percentile(np.abs(periods - PERIOD), 99))
    print(f"1 MB estops at 100 Hz: SYNC period error p99 {p99 * 1e3:.2f} ms over {periods.size} periods")
    assert periods.size > 80 and p99 < 0.010  # today: 54 ms
