"""Zenoh on loopback between real sessions, malformed payloads counted, and the MCAP recorder."""
import json
import signal
import subprocess
import sys
import textwrap
import threading
import time


from tse_fb import messages as m
from tse_fb.log_reader import iter_log, read_log
from tse_fb.recorder import McapLog, record
from tse_fb.sysconfig import SystemConfig, loopback_mesh
from tse_fb.transport import Keys, Publisher, RefusalCounter, loopback_config, open_session, subscribe
from conftest import REPO, free_port_block, loopback_sessions, subprocess_env


def _wait(pred, timeout=5.0):
    t = time.monotonic() + timeout
    while time.monotonic() < t:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_zenoh_config_is_loopback_without_scouting():
    z = loopback_config(7999, (7998,)).to_zenoh()
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("scouting/gossip/enabled")) is False
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7998"]
    assert json.loads(z.get_json("mode")) == "peer"


def test_publish_subscribe_and_malformed_counted():
    keys = Keys("tse/test")
    got, refusals = [], RefusalCounter()
    a, b = loopback_sessions(2, prefix="tse/test")
    with a, b:
        sub = subscribe(b, keys, m.Target, got.append, refusals)
        pub = Publisher(a, keys, m.Target)
        raw = a.declare_publisher(keys("target"))
        assert _wait(lambda: (pub.put(m.Target(seq=0, stamp_ns=1, pose=(0, 0, 1.1, 0, 0, 0))) and False) or got)
        raw.put(b"not json")
        raw.put(b'{"seq": 1, "stamp_ns": 2, "pose": [0, 0, null, 0, 0, 0]}')
        assert _wait(lambda: refusals.total == 2)
        assert "malformed target" in refusals.counts
        assert "pose[2]" in refusals.last
        assert got[0].publish_ns > 0 and got[0].pose[2] == 1.1
        sub.undeclare()


def test_mcap_log_round_trip(tmp_path):
    path = tmp_path / "log.mcap"
    log = McapLog(path, "tse/tse1")
    for i in range(50):
        msg = m.Target(seq=i, stamp_ns=i, pose=(0.001 * i, 0, 1.17, 0, 0, 0))
        log.write("tse/tse1/target", m.encode(msg), log_time_ns=1000 + i)
    log.write("tse/tse1/something/else", b'{"x": 1}')
    log.close()
    decoded = read_log(path)
    assert [t.seq for t in decoded["target"]] == list(range(50))
    topics = {r.topic for r in iter_log(path)}
    assert topics == {"tse/tse1/target", "tse/tse1/something/else"}
    # the schema travels with the data (Foxglove reads it)
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        reader = make_reader(f)
        schemas = {s.name: s for s in reader.get_summary().schemas.values()}
    assert schemas["tse_fb.Target"].encoding == "jsonschema"
    assert b"pose" in schemas["tse_fb.Target"].data


def test_killed_writer_loses_nothing(tmp_path):
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import sys, time
        from tse_fb import messages as m
        from tse_fb.recorder import McapLog
        log = McapLog({str(path)!r}, "tse/tse1")
        for i in range(300):
            log.write("tse/tse1/target", m.encode(m.Target(seq=i, stamp_ns=i, pose=(0, 0, 1.17, 0, 0, 0))))
        print("written", flush=True)
        time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, env=subprocess_env(), text=True)
    try:
        assert proc.stdout.readline().strip() == "written"
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
    finally:
        if proc.poll() is None:
            proc.kill()
    decoded = read_log(path)
    assert [t.seq for t in decoded["target"]] == list(range(300))


def test_recorder_over_zenoh(tmp_path):
    base = free_port_block(2)
    data = loopback_mesh(SystemConfig(REPO / "configs" / "sim.toml").data, base, ("recorder", "test"))
    cfg = SystemConfig(REPO / "configs" / "sim.toml", data)
    stop, ready = threading.Event(), threading.Event()
    out = tmp_path / "rec.mcap"
    th = threading.Thread(target=record, args=(cfg, out, stop), kwargs={"ready": ready})
    th.start()
    try:
        assert ready.wait(10)
        with open_session(cfg.zenoh("test")) as s:
            keys = Keys(cfg.zenoh("test").prefix)
            pub = Publisher(s, keys, m.Estop)
            n = 0
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                pub.put(m.Estop(seq=n, stamp_ns=m.now_ns(), sender="test", reason="ping"))
                n += 1
                time.sleep(0.02)
                if n > 60:
                    break
    finally:
        stop.set()
        th.join(10)
    got = read_log(out)["estop"]
    assert len(got) >= 30
    seqs = [e.seq for e in got]
    assert seqs == sorted(seqs) and seqs[-1] == n - 1  # nothing after the link came up was dropped
