"""Logs that open anywhere: a killed recorder's file read by mcap's make_reader, and record --recover.

The recorder's file ends in a footer after every message, so a kill -9 leaves a file that
``make_reader(f).iter_messages()`` reads; ``tse-fb record --recover`` rewrites any log cut
short (at a random byte) into a complete MCAP whose summary make_reader finds.
"""
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from tse_fb import messages as m
from tse_fb.log_reader import iter_log, read_log
from tse_fb.log_recover import MAGIC, LogRecoveryError, recover
from tse_fb.recorder import McapLog, recover_unclean
from tse_fb.sysconfig import SystemConfig, loopback_mesh, write_config
from tse_fb.transport import Keys, open_session
from conftest import REPO, free_port_block, subprocess_env

PREFIX = "tse/tse1"
MOCAP_HZ, OTHERS_HZ = 360.0, 100.0  # the experiment's rates
OTHERS = ("drives/state", "drives/command", "estimate", "control/status")
# Messages published this long before the kill must be in the killed recorder's file: the
# file itself loses nothing the recorder wrote; this is zenoh's delivery to the recorder
# process and its scheduling on a loaded machine (measured: a few ms).
DELIVERY_BOUND_S = 0.5


def _payload(suffix: str, seq: int) -> bytes:
    """A realistic message of the key ``suffix`` numbered ``seq``."""
    now, six = m.now_ns(), (0.001 * (seq % 7), 0.0, 0.25, 0.0, 0.0, 0.0)
    if suffix == "mocap/markers":
        msg = m.MarkerFrame(seq=seq, stamp_ns=now, frame_number=seq, valid=(True, True, True),
                            markers_base_m=((0.1, 0.0, 1.1), (-0.05, 0.087, 1.1), (-0.05, -0.087, 1.1)))
    elif suffix == "drives/state":
        msg = m.DriveState(seq=seq, stamp_ns=now, q_m=six, qdot_m_s=six, cia402_state=("operation enabled",) * 6,
                           fault_codes=(0,) * 6, enabled=True, q_demand_m=six)
    elif suffix == "drives/command":
        msg = m.DriveCommand(seq=seq, stamp_ns=now, q_target_m=six, sender="controller")
    elif suffix == "estimate":
        msg = m.PoseEstimate(seq=seq, stamp_ns=now, pose=(0, 0, 1.17, 0, 0, 0), cov_pose=(1e-9,) * 36, status="ok")
    else:
        msg = m.ControlStatus(seq=seq, stamp_ns=now, mode="closed-loop", target_pose=(0, 0, 1.17, 0, 0, 0),
                              error_pose=(0,) * 6, kp=(0.5,) * 6, ki=(0.1,) * 6)
    return m.encode(msg)


def _library_messages(path, **kw):
    """(topic, log time, publish time, sequence, payload, schema name, schema encoding) via make_reader."""
    with open(path, "rb") as f:
        return [(c.topic, msg.log_time, msg.publish_time, msg.sequence, bytes(msg.data),
                 s.name if s else None, s.encoding if s else None)
                for s, c, msg in make_reader(f).iter_messages(log_time_order=False, **kw)]


def _run_cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "tse_fb", "record", *map(str, args)], capture_output=True,
                          text=True, env=subprocess_env(), timeout=timeout)


# --- (a) kill -9 a real recorder while messages flow ------------------------------------------


def test_killed_recorder_file_opens_with_make_reader(tmp_path):
    data = loopback_mesh(SystemConfig(REPO / "configs" / "sim.toml").data, free_port_block(2), ("recorder", "test"))
    cfg_path = write_config(data, tmp_path / "config.toml")
    cfg = SystemConfig(cfg_path)
    raw = tmp_path / "killed.mcap"
    err = open(tmp_path / "recorder.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "tse_fb", "record", str(cfg_path), "--out", str(raw)],
                            stdout=err, stderr=subprocess.STDOUT, env=subprocess_env())
    sent: dict[str, list[float]] = {s: [] for s in ("mocap/markers", *OTHERS)}  # put time of each seq
    keys = Keys(cfg.zenoh("test").prefix)
    try:
        with open_session(cfg.zenoh("test")) as session:
            pubs = {s: session.declare_publisher(keys(s)) for s in sent}
            t0 = time.monotonic()
            tick = 0
            kill_at = killed_at = None
            next_look = t0

            def publish_due(now):
                nonlocal tick
                while tick / MOCAP_HZ <= now - t0:
                    pubs["mocap/markers"].put(_payload("mocap/markers", len(sent["mocap/markers"])))
                    sent["mocap/markers"].append(time.monotonic())
                    for s in OTHERS:
                        while len(sent[s]) / OTHERS_HZ <= tick / MOCAP_HZ:
                            pubs[s].put(_payload(s, len(sent[s])))
                            sent[s].append(time.monotonic())
                    tick += 1

            while True:
                now = time.monotonic()
                publish_due(now)
                if kill_at is None and now - t0 > 30:
                    pytest.fail("the recorder recorded nothing in 30 s: " + (tmp_path / "recorder.log").read_text())
                if kill_at is None and now >= next_look:
                    next_look = now + 0.1
                    if raw.exists() and any(True for _ in iter_log(raw)):
                        kill_at = now + 1.5  # the recorder is subscribed: 1.5 s more at full rate, then the kill
                if kill_at is not None and killed_at is None and now >= kill_at:
                    proc.send_signal(signal.SIGKILL)
                    killed_at = time.monotonic()
                if killed_at is not None and now > killed_at + 0.2:  # messages still flowing at the kill
                    break
                time.sleep(0.001)
        assert proc.wait(10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()

    got = _library_messages(raw)  # today: RecordLengthLimitExceeded (no footer)
    assert got, "make_reader found no message in the killed recorder's file"
    by_topic: dict[str, list[int]] = {}
    for topic, _, _, _, payload, schema_name, schema_encoding in got:
        suffix = keys.suffix(topic)
        assert schema_name == f"tse_fb.{m.MESSAGE_TYPES[suffix].__name__}" and schema_encoding == "jsonschema"
        by_topic.setdefault(suffix, []).append(json.loads(payload)["seq"])
    assert set(by_topic) == set(sent)
    lost_window_s = {}
    for suffix, seqs in by_topic.items():
        first = seqs[0]
        assert seqs == list(range(first, seqs[-1] + 1)), f"{suffix}: a gap or a repeat in the recorded messages"
        put = sent[suffix]
        must_have = [i for i in range(first, len(put)) if put[i] <= killed_at - DELIVERY_BOUND_S]
        assert must_have and seqs[-1] >= must_have[-1], (
            f"{suffix}: messages up to seq {must_have[-1]} were published {DELIVERY_BOUND_S} s before the kill, "
            f"the file ends at {seqs[-1]}")
        if seqs[-1] + 1 < len(put):
            lost_window_s[suffix] = killed_at - put[seqs[-1] + 1]
    print(f"killed recorder: {len(got)} messages; last missing message published "
          f"{ {k: round(v * 1e3, 2) for k, v in lost_window_s.items()} } ms before the kill")

    # the same file through the CLI's recovery: a summary, the same messages
    fixed = tmp_path / "fixed.mcap"
    res = _run_cli("--recover", raw, "--out", fixed)
    assert res.returncode == 0, res.stderr
    assert f"recovered {len(got)} messages on {len(sent)} channels" in res.stderr
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == len(got)
    assert {c.topic for c in summary.channels.values()} == {keys(s) for s in sent}
    assert _library_messages(fixed) == got
    assert [t.seq for t in read_log(fixed)["estimate"]] == by_topic["estimate"]  # the project's reader too


# --- (b) recovery of a log cut at any byte ----------------------------------------------------


def _write_log(path, n=400, close=True):
    """A log as the recorder writes it: metadata, five typed topics, one schemaless topic."""
    log = McapLog(path, PREFIX, {"plan": "jog", "mode": "closed-loop"})
    for i in range(n):
        log.write(f"{PREFIX}/mocap/markers", _payload("mocap/markers", i), 1_000_000 + 10 * i, 999_000 + 10 * i, i)
        if i % 4 == 0:
            for s in OTHERS:
                log.write(f"{PREFIX}/{s}", _payload(s, i // 4), 1_000_000 + 10 * i + 1, sequence=i // 4)
        if i % 50 == 0:
            log.write(f"{PREFIX}/unknown/key", b'{"x": %d}' % i, 1_000_000 + 10 * i + 2)
    if close:
        log.close()
    return log


def _message_ends(data: bytes):
    """(end offset, channel id, sequence, log time, publish time, payload) of each message record,
    walking the records by their opcode and length (independent of the mcap library)."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(data):
        op, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        body, end = pos + 9, pos + 9 + length
        if op == 0x05:
            out.append((end, int.from_bytes(data[body:body + 2], "little"),
                        int.from_bytes(data[body + 2:body + 6], "little"),
                        int.from_bytes(data[body + 6:body + 14], "little"),
                        int.from_bytes(data[body + 14:body + 22], "little"), data[body + 22:end]))
        if op == 0x02:  # footer
            break
        pos = end
    return out


def _check_recovered(path, want):
    """``path`` is a complete MCAP whose messages are ``want`` (sequence, log time, publish time, payload)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics.message_count == len(want)
        for c in summary.channels.values():
            assert c.schema_id == 0 or summary.schemas[c.schema_id].encoding == "jsonschema"
    assert [(seq, lt, pt, d) for _, lt, pt, seq, d, _, _ in _library_messages(path)] == want


def test_recover_keeps_every_whole_message_of_a_log_cut_at_random_bytes(tmp_path):
    src = tmp_path / "whole.mcap"
    _write_log(src)
    data = src.read_bytes()
    ends = _message_ends(data)
    assert len(ends) == 400 + 4 * 100 + 8
    topics = {c.id: c.topic for c in make_reader(open(src, "rb")).get_summary().channels.values()}
    rng = np.random.default_rng(10)
    cuts = sorted({int(c) for c in rng.integers(len(MAGIC), len(data) + 1, 40)} | {len(MAGIC), ends[0][0], len(data)})
    cut = tmp_path / "cut.mcap"
    for size in cuts:
        cut.write_bytes(data[:size])
        want = [(seq, lt, pt, d) for end, _, seq, lt, pt, d in ends if end <= size]
        got = recover(cut, tmp_path / "fixed.mcap")
        assert got.messages == len(want) and got.total_bytes == size and got.kept_bytes <= size
        _check_recovered(tmp_path / "fixed.mcap", want)
        # topics travel with their channel ids remapped
        lib = _library_messages(tmp_path / "fixed.mcap")
        assert [t for t, *_ in lib] == [topics[cid] for end, cid, *_ in ends if end <= size]
    # in place, through the command line, and the metadata kept
    size = cuts[len(cuts) // 2]
    cut.write_bytes(data[:size])
    res = _run_cli("--recover", cut)
    assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr
    _check_recovered(cut, [(seq, lt, pt, d) for end, _, seq, lt, pt, d in ends if end <= size])
    assert list(make_reader(open(cut, "rb")).iter_metadata())[0].metadata == {"plan": "jog", "mode": "closed-loop"}
    assert not (tmp_path / "cut.mcap.recovering").exists()
    # the recovered file keeps the layout the project's fast reader scans
    markers = [e[2] for e in ends if e[0] <= size and topics[e[1]].endswith("/mocap/markers")]
    assert [t.seq for t in read_log(cut)["mocap/markers"]] == markers


def test_log_being_written_opens_with_make_reader_after_every_message(tmp_path):
    path = tmp_path / "open.mcap"
    log = McapLog(path, PREFIX)
    assert _library_messages(path) == []
    for i in range(30):
        log.write(f"{PREFIX}/estimate", _payload("estimate", i), 1000 + i)
        got = _library_messages(path)
        assert [json.loads(g[4])["seq"] for g in got] == list(range(i + 1))
        assert got[-1][5] == "tse_fb.PoseEstimate"
    log.close()
    with open(path, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == 30  # a clean close: the summary


def test_recover_unclean_runs_only_after_an_unclean_exit(tmp_path):
    path = tmp_path / "log.mcap"
    _write_log(path, n=100, close=False)  # as a killed recorder leaves it: no summary
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is None
    before = path.read_bytes()
    assert recover_unclean(path, 0) is None and path.read_bytes() == before
    note = recover_unclean(path, -9)
    assert "recorder exited with -9" in note and "recovered 202 messages on 6 channels" in note
    with open(path, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == 202
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"")
    assert "not recovered" in recover_unclean(bad, 1) and "empty file" in recover_unclean(bad, 1)
    assert recover_unclean(tmp_path / "absent.mcap", -9) is None


# --- (c) files that are no MCAP log -----------------------------------------------------------


def test_recover_refuses_empty_and_non_mcap_files_by_name(tmp_path):
    empty, text, short = tmp_path / "empty.mcap", tmp_path / "notes.mcap", tmp_path / "short.mcap"
    empty.write_bytes(b"")
    text.write_text("just some text\n")
    short.write_bytes(MAGIC[:5])
    (tmp_path / "dir.mcap").mkdir()
    for path, why in ((empty, "empty file (0 bytes)"), (text, "not an MCAP file (starts with b'just som"),
                      (short, "not an MCAP file"), (tmp_path / "dir.mcap", "is a directory"),
                      (tmp_path / "absent.mcap", "no such file")):
        with pytest.raises(LogRecoveryError, match="not an MCAP|empty|directory|no such") as exc:
            recover(path, tmp_path / "out.mcap")
        assert str(path) in str(exc.value) and why in str(exc.value)
        assert not (tmp_path / "out.mcap").exists() and not (tmp_path / "out.mcap.recovering").exists()
    for path, why in ((empty, "empty file (0 bytes), not an MCAP log"), (text, "not an MCAP file")):
        res = _run_cli("--recover", path, "--out", tmp_path / "out.mcap")
        assert res.returncode == 2 and "Traceback" not in res.stderr
        assert res.stderr.strip() == res.stderr.strip().splitlines()[0]  # one line
        assert str(path) in res.stderr and why in res.stderr
        assert not (tmp_path / "out.mcap").exists()
    assert text.read_text() == "just some text\n"  # never touched
