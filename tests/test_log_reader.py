"""The block-wise MCAP reader behind iter_log and read_topics: same messages as the mcap library, any file."""
import msgspec
import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from tse_fb import messages as m
from tse_fb import recorder
from tse_fb.recorder import McapLog, iter_log, read_log, read_topics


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
    monkeypatch.setattr(recorder, "_BLOCK_BYTES", 97)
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
