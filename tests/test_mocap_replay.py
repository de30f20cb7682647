"""Replay sources behind the bridge: a Motive CSV export and a recorded MCAP log, published over zenoh."""
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from bridges.mocap_bridge import MocapBridge, MocapConfig, load_config
from bridges.mocap_replay import MotiveCsv
from bridges.motive_sim import MotiveSimConfig
from tests.conftest import REPO, free_port_block, loopback_sessions, subprocess_env
from tse_fb.config import ConfigError
from tse_fb.messages import MarkerFrame, decode, encode, schema_bytes
from tse_fb.sysconfig import SystemConfig, loopback_mesh, write_config
from tse_fb.transport import open_session

SIM = SystemConfig(REPO / "configs" / "sim.toml")
MOCAP = load_config(SIM)
B2M = SIM.section("motive_sim", MotiveSimConfig).base2motive


def truth_base(k: int) -> np.ndarray:
    """Apex markers (base frame, m) of frame k: a plate drifting along y."""
    s3 = np.sqrt(3) / 2
    plate = np.array([[0.1, 0.0, 0.012], [-0.05, -0.1 * s3, 0.012], [-0.05, 0.1 * s3, 0.012]])
    return plate + [0.0, 0.001 * k, 1.17316]


def write_motive_csv(path, n=40, occluded=((5, 1), (6, 1), (7, 2)), labels=True):
    """A Motive 1.23 export in millimetres: a rigid body, its solved markers, the measured markers and a stray."""
    lab = (lambda s: s) if labels else (lambda s: "")
    names = ["plate:Marker1", "plate:Marker2", "plate:Marker3"]
    type_row = ["", lab("Type"), *["Rigid Body"] * 7, *["Rigid Body Marker"] * 9, *["Marker"] * 9, *["Marker"] * 3]
    name_row = ["", lab("Name"), *["plate"] * 7, *[n for n in names for _ in range(3)],
                *[n for n in names for _ in range(3)], *["Unlabeled 1000"] * 3]
    id_row = ["", lab("ID"), *["1"] * 7, *[f"1:{i}" for i in (1, 2, 3) for _ in range(3)],
              *[f"1:{i}" for i in (1, 2, 3) for _ in range(3)], *["9F:1"] * 3]
    cat_row = ["", "", *["Rotation"] * 4, *["Position"] * 3, *["Position"] * 9, *["Position"] * 9, *["Position"] * 3]
    axis_row = ["Frame", "Time (Seconds)", "X", "Y", "Z", "W", "X", "Y", "Z", *["X", "Y", "Z"] * 7]
    lines = ["Format Version,1.23,Take Name,jog,Take Notes,,Capture Frame Rate,100.000000,Export Frame Rate,"
             "100.000000,Capture Start Time,2024-05-01 10.00.00.000 AM,Total Frames in Take,40,Total Exported Frames,"
             "40,Rotation Type,Quaternion,Length Units,Millimeters,Coordinate Space,Global", ""]
    lines += [",".join(r) for r in (type_row, name_row, id_row)]
    if labels:
        lines.append(",".join(["", "Parent", *[""] * (len(type_row) - 2)]))
    lines += [",".join(cat_row), ",".join(axis_row)]
    for k in range(n):
        motive_mm = B2M.apply(truth_base(k)) * 1000.0
        cells = [str(k + 100), f"{k * 0.01:.6f}", "0", "0", "0", "1",
                 *[f"{v:.6f}" for v in motive_mm.mean(axis=0)]]
        cells += [f"{v:.6f}" for v in motive_mm.ravel()]               # solved: never missing
        for apex in range(3):
            if (k, apex) in occluded:
                cells += ["", "", ""]
            else:
                cells += [f"{v:.6f}" for v in motive_mm[apex]]
        cells += ["1.0", "2.0", "3.0"]
        lines.append(",".join(cells))
    lines.insert(12, "17,not-a-time,1,2,3")                          # a damaged row
    path.write_text("\n".join(lines) + "\n")
    return path


def test_motive_csv_reader_finds_columns_by_header(tmp_path):
    for labels in (True, False):
        take = MotiveCsv(write_motive_csv(tmp_path / f"take{labels}.csv", labels=labels),
                         ("plate:Marker1", "plate:Marker2", "plate:Marker3"))
        assert take.scale == 1e-3 and len(take.rows) == 40 and len(take.bad_rows) == 1
        fn, t, pos, valid = take.rows[5]
        assert (fn, t, valid) == (105, 0.05, (True, False, True))   # apex 2 occluded: empty cells
        assert np.allclose(pos[2], B2M.apply(truth_base(5))[2], atol=1e-9)
    solved = MotiveCsv(tmp_path / "takeTrue.csv", ("plate:Marker1", "plate:Marker2", "plate:Marker3"),
                       "Rigid Body Marker")
    assert all(all(v) for *_, v in solved.rows)
    with pytest.raises(ValueError, match=r"no 'Marker' columns named 'plate:Marker9' for apex 2 .*plate:Marker1"):
        MotiveCsv(tmp_path / "takeTrue.csv", ("plate:Marker1", "plate:Marker9", "plate:Marker3"))
    (tmp_path / "bad.csv").write_text("hello,world\n")
    with pytest.raises(ValueError, match="not a Motive CSV export"):
        MotiveCsv(tmp_path / "bad.csv", ("a", "b", "c"))


@pytest.fixture
def pair():
    a, b = loopback_sessions(2)
    yield a, b
    b.close()
    a.close()


def run_replay(pair, cfg, base_dir, n_expected, timeout=10.0):
    test, bridge_s = pair
    got = []
    sub = test.declare_subscriber("tse/tse1/mocap/markers", lambda s: got.append(decode(s.payload.to_bytes(),
                                                                                         MarkerFrame)))
    time.sleep(0.3)   # let the subscription reach the bridge's peer
    bridge = MocapBridge(cfg, bridge_s, base_dir=base_dir, log=lambda m: None)
    try:
        bridge.start()
        assert bridge.wait(timeout), "the replay did not end"
        end = time.monotonic() + 2.0
        while len(got) < n_expected and time.monotonic() < end:
            time.sleep(0.02)
    finally:
        bridge.close()
        sub.undeclare()
    return got, bridge


def test_csv_replay_to_base_frame(pair, tmp_path):
    write_motive_csv(tmp_path / "take.csv")
    cfg = MOCAP.with_source("csv", path="take.csv", speed=0.0, delay_s=0.005)
    got, bridge = run_replay(pair, cfg, tmp_path, 40)
    assert [f.frame_number for f in got] == list(range(100, 140))
    for k, f in enumerate(got):
        exp_valid = tuple(not ((k, a) in ((5, 1), (6, 1), (7, 2))) for a in range(3))
        assert f.valid == exp_valid and f.source == "csv"
        m = np.array(f.markers_base_m)
        truth = truth_base(k)
        assert np.allclose(m[list(exp_valid)], truth[list(exp_valid)], atol=1e-8)   # mm with 6 decimals
        assert f.received_ns - f.stamp_ns == 5_000_000
    assert bridge.source.counts["bad csv rows"] == 1 and bridge.malformed() == 1


def test_csv_replay_keeps_the_recorded_pace(pair, tmp_path):
    write_motive_csv(tmp_path / "take.csv", n=25)
    cfg = MOCAP.with_source("csv", path="take.csv", speed=1.0)
    got, _ = run_replay(pair, cfg, tmp_path, 25)
    dt = np.diff([f.publish_ns for f in got]) * 1e-9
    assert len(got) == 25 and abs(np.median(dt) - 0.01) < 0.002


def write_log(path, frames, extra_bad=True, topic="tse/tse1/mocap/markers"):
    """An MCAP log as the recorder writes it: topic = zenoh key, JSON messages with a JSON Schema."""
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False, compression=CompressionType.NONE)
        w.start(profile="", library="test")
        sid = w.register_schema("tse_fb.MarkerFrame", "jsonschema", schema_bytes(MarkerFrame))
        cid = w.register_channel(topic, "json", sid)
        other = w.register_channel("tse/tse1/drives/state", "json", 0)
        for i, m in enumerate(frames):
            w.add_message(cid, m.publish_ns, encode(m), m.publish_ns, i)
            w.add_message(other, m.publish_ns, b'{"not": "a marker frame"}', m.publish_ns, i)
            if extra_bad and i == 3:
                w.add_message(cid, m.publish_ns, b'{"seq": "broken', m.publish_ns, i)
        w.finish()
    return path


def recorded_frames(n=30, t0=1_700_000_000_000_000_000):
    out = []
    for k in range(n):
        stamp = t0 + k * 10_000_000
        valid = (True, k % 7 != 3, True)
        out.append(MarkerFrame(seq=k + 1, stamp_ns=stamp, received_ns=stamp + 4_000_000,
                               publish_ns=stamp + 4_100_000, frame_number=500 + k,
                               markers_base_m=tuple(map(tuple, truth_base(k).tolist())), valid=valid,
                               latency_s=0.0041, source="natnet"))
    return out


def test_mcap_replay_republishes_the_recorded_frames(pair, tmp_path):
    frames = recorded_frames()
    write_log(tmp_path / "log.mcap", frames)
    cfg = MOCAP.with_source("mcap", path="log.mcap", speed=0.0)
    got, bridge = run_replay(pair, cfg, tmp_path, len(frames))
    assert [f.frame_number for f in got] == [f.frame_number for f in frames]
    for a, b in zip(got, frames):
        assert a.markers_base_m == b.markers_base_m and a.valid == b.valid     # base frame: no transform
        assert a.received_ns - a.stamp_ns == 4_000_000                         # latency kept, times of now
        assert abs(a.publish_ns - time.time_ns()) < 30e9 and a.source == "mcap"
    assert bridge.source.counts["bad messages"] == 1


def test_mcap_replay_of_a_log_cut_short(pair, tmp_path):
    frames = recorded_frames(40)
    path = write_log(tmp_path / "log.mcap", frames, extra_bad=False)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])    # a recorder killed mid-write
    cfg = MOCAP.with_source("mcap", path="log.mcap", speed=0.0, restamp=False)
    got, bridge = run_replay(pair, cfg, tmp_path, 10)
    assert 10 < len(got) < 40
    assert [(f.stamp_ns, f.frame_number) for f in got] == [(f.stamp_ns, f.frame_number) for f in frames[:len(got)]]
    assert bridge.source.counts["bad log"] == 1


def test_replay_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="mocap.mcap.path is empty"):
        MocapBridge(MOCAP.with_source("mcap"), None)
    cfg = MOCAP.with_source("mcap", path="nope.mcap")
    with pytest.raises(ConfigError, match="does not exist"):
        MocapBridge(cfg, None, base_dir=tmp_path).source.open()
    write_log(tmp_path / "other.mcap", recorded_frames(2), topic="tse/tse2/estimate")
    cfg = MOCAP.with_source("mcap", path="other.mcap")
    with pytest.raises(ConfigError, match=r"has no channel '\*/mocap/markers' \(it has \['tse/tse1/drives/state', "
                                          r"'tse/tse2/estimate'\]\)"):
        MocapBridge(cfg, None, base_dir=tmp_path).source.open()
    # the built-in kinds, and any a test file registered (tests/test_mocap_registry.py)
    with pytest.raises(ConfigError,
                       match=r"mocap.source = 'vicon' must be one of \['csv', 'mcap', 'natnet'(, '\w+')*\]"):
        MocapConfig.from_mapping({"source": "vicon"}, "mocap")


def test_cli_replay_ends_by_itself(tmp_path):
    """`tse-fb mocap CONFIG --replay log.mcap` publishes the log and exits 0 when it ends."""
    frames = recorded_frames(20)
    log = write_log(tmp_path / "log.mcap", frames)
    data = loopback_mesh(SIM.data, free_port_block(5))
    data["robot_file"] = str(REPO / "configs" / "robot_reference.toml")
    data["mocap"]["mcap"] = {"speed": 0.5}
    cfg_path = write_config(data, tmp_path / "sys.toml")
    test = open_session(SystemConfig(cfg_path).zenoh("recorder"))
    got = []
    sub = test.declare_subscriber("tse/tse1/mocap/markers", lambda s: got.append(decode(s.payload.to_bytes(),
                                                                                         MarkerFrame)))
    try:
        out = subprocess.run([sys.executable, "-m", "tse_fb", "mocap", str(cfg_path), "--replay", str(log)],
                             env=subprocess_env(), capture_output=True, timeout=30)
        time.sleep(0.3)
    finally:
        sub.undeclare()
        test.close()
    assert out.returncode == 0, out.stderr.decode()
    assert [f.frame_number for f in got][-5:] == [f.frame_number for f in frames][-5:]
    bad = subprocess.run([sys.executable, "-m", "tse_fb", "mocap", str(cfg_path), "--replay", "x.txt"],
                         env=subprocess_env(), capture_output=True, timeout=30)
    assert bad.returncode == 2 and b"give a .csv (Motive export) or .mcap" in bad.stderr
