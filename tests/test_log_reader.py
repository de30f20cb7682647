"""The block-wise MCAP reader behind iter_log and read_topics: same messages as the mcap library, any file."""
import msgspec
import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from tse_fb import messages as m
from tse_fb import log_reader
from tse_fb.log_reader import iter_log, read_log, read_topics
from tse_fb.recorder import McapLog


def _write(path, n=300):
    log = McapLog(path, "tse/tse1")
    for i in range(n):
        log.write("tse/tse1/target", m.encode(m.Target(seq=i, stamp_ns=i, pose=(0.001 * i, 0, 1.17, 0, 0, 0))), 1000 + i)
        if i % 3 == 0:
            log.write("tse/tse1/estop", m.encode(m.Estop(seq=i, stamp_ns=i, reason="r" * (i % 17))), 1000 + i)
    log.write("tse/tse1/target", b'{"not": "a target"}', 5000)
    log.close()


def _library(path):
    out = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            out.append((channel.topic, message.log_time, message.publish_time, bytes(message.data)))
    return out


def test_iter_log_equals_the_mcap_library(tmp_path, monkeypatch):
    path = tmp_path / "a.mcap"
    _write(path)
    ours = [(r.topic, r.log_time_ns, r.publish_time_ns, r.data) for r in iter_log(path)]
    assert ours == _library(path)
    # small blocks: records cut by block ends are carried over, not lost
    monkeypatch.setattr(log_reader, "_BLOCK_BYTES", 97)
    assert [(r.topic, r.log_time_ns, r.publish_time_ns, r.data) for r in iter_log(path)] == ours
    assert [r.data for r in iter_log(path, {"tse/tse1/estop"})] == [o[3] for o in ours if o[0] == "tse/tse1/estop"]


def test_chunked_and_compressed_file_falls_back_to_the_library(tmp_path):
    path = tmp_path / "chunked.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=500, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("tse_fb.Target", "jsonschema", m.schema_bytes(m.Target))
        cid = w.register_channel("tse/tse1/target", "json", sid)
        for i in range(100):
            w.add_message(cid, i, m.encode(m.Target(seq=i, stamp_ns=i, pose=(0, 0, 1.17, 0, 0, 0))), i)
        w.finish()
    assert [t.seq for t in read_log(path)["target"]] == list(range(100))
    got = read_topics(path, {"target": m.Target})["target"]
    assert [t.seq for t in got.items] == list(range(100)) and got.log_time_ns.tolist() == list(range(100))


def test_truncated_file_reads_to_its_last_whole_record(tmp_path):
    path = tmp_path / "a.mcap"
    _write(path)
    whole = [r.data for r in iter_log(path)]
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    for size in (len(data) // 2, len(data) // 2 + 7, 30):
        cut.write_bytes(data[:size])
        got = [r.data for r in iter_log(cut)]
        assert got == whole[:len(got)]
    cut.write_bytes(b"not an mcap file at all")
    assert list(iter_log(cut)) == []


class _LeanTarget(msgspec.Struct):
    seq: int
    pose: tuple[float, float, float, float, float, float]


def test_read_topics_decodes_in_bulk_and_skips_bad_messages(tmp_path):
    path = tmp_path / "a.mcap"
    _write(path)
    full = read_log(path)
    got = read_topics(path, {"target": _LeanTarget, "estop": m.Estop})
    assert [t.seq for t in got["target"].items] == [t.seq for t in full["target"]]  # the bad payload skipped
    assert [t.pose for t in got["target"].items] == [t.pose for t in full["target"]]
    assert got["estop"].items == full["estop"]
    assert np.array_equal(got["target"].log_time_ns, 1000 + np.arange(300))


def test_read_columns_parses_fields_as_msgspec_does(tmp_path):
    from tse_fb.log_columns import Field, read_columns, text_code
    path = tmp_path / "c.mcap"
    rng = np.random.default_rng(4)
    log = McapLog(path, "tse/tse1")
    sent = []
    for i in range(500):
        pose = tuple(float(v) for v in rng.normal(size=6) * 10.0 ** rng.integers(-9, 3, size=6))
        msg = m.PoseEstimate(seq=i, stamp_ns=1_700_000_000_123_456_789 + i, pose=pose, cov_pose=(1e-9,) * 36,
                             status=("ok", "coasting", "unhealthy")[i % 3], publish_ns=1_700_000_000_123_456_999 + i)
        sent.append(msg)
        log.write("tse/tse1/estimate", m.encode(msg), 1000 + i)
    # the same fields written differently (spaces, another order, an escaped string): the slow path reads them
    log.write("tse/tse1/estimate", b'{ "status" : "ok", "pose" : [1, 2.5e-3, -3E2, 0.0, 4, 5], "publish_ns": 7 }', 2000)
    log.write("tse/tse1/estimate", b'{"pose": [1, 2, 3, 4, 5, 6], "status": "o\\u006b", "publish_ns": 9}', 2000)
    log.write("tse/tse1/estimate", b'{"pose": [1, 2, 3], "status": "ok", "publish_ns": 8}', 2001)  # 3 values: skipped
    log.write("tse/tse1/estimate", b'{"pose": [1, 2, 3, 4, 5, 6], "status": "ok"}', 2002)  # a field missing: skipped
    log.close()
    cols = read_columns(path, {"estimate": (Field("pose", count=6), Field("status", "text"),
                                            Field("publish_ns", "int"), Field("stamp_ns", "int", last=True))})
    est = cols["estimate"]
    assert len(est) == 502 and est.fallback == 1  # spaces and order: the fast parser; the escape: msgspec
    want = np.array([s.pose for s in sent])
    assert np.allclose(est["pose"][:500], want, rtol=1e-15, atol=0)  # within a few ulp
    assert np.array_equal(est["publish_ns"][:500], [s.publish_ns for s in sent])
    assert list(est["status"][:3]) == [text_code("ok"), text_code("coasting"), text_code("unhealthy")]
    assert est["pose"][500].tolist() == [1.0, 2.5e-3, -300.0, 0.0, 4.0, 5.0] and est["publish_ns"][500] == 7
    assert est["status"][501] == text_code("ok") and est["publish_ns"][501] == 9
    assert np.array_equal(est.log_time_ns[:500], 1000 + np.arange(500))
    # last-only: one row, the newest message that has the field in the fast layout ... or any layout
    assert est["stamp_ns"].shape == (1,)
