"""The NatNet parser against a real Motive 4.2 stream decoded by OptiTrack's own Python client.

Data: tests/data/motive-4.2-datagrams.bin (1639 length-prefixed UDP payloads: the
server info, then 1638 frames of mocap data) and its decode,
tests/data/motive-4.2-capture.expected.json.gz (see /work/shared/natnet/README.md,
copied here). Every number must match: positions and quaternions are float32 on
the wire, so equality is exact (the JSON holds the float32 values as doubles); the
client reports marker residuals multiplied by 1000.
"""
import gzip
import json
import random
import struct

import pytest

from bridges import natnet as nn
from tests.conftest import DATA

CAPTURE = DATA / "motive-4.2-datagrams.bin"
EXPECTED = DATA / "motive-4.2-capture.expected.json.gz"


@pytest.fixture(scope="module")
def packets():
    return nn.read_capture(CAPTURE)


@pytest.fixture(scope="module")
def expected():
    with gzip.open(EXPECTED) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def version(packets):
    return nn.parse_packet(packets[0]).body.natnet_version


def test_capture_shape(packets, expected):
    assert len(packets) == 1639
    assert len(expected["frames"]) == 1638
    assert nn.HEADER.unpack_from(packets[0])[0] == nn.NAT_SERVERINFO
    assert all(nn.HEADER.unpack_from(p)[0] == nn.NAT_FRAMEOFDATA for p in packets[1:])


def test_server_info(packets, expected):
    pkt = nn.parse_packet(packets[0])
    assert pkt.message_id == nn.NAT_SERVERINFO
    info = pkt.body
    assert info.app_name == "NatNetLib"
    assert tuple(info.natnet_version[:2]) == tuple(expected["natnet_version"]) == (4, 2)
    assert info.app_version == (4, 2, 0, 0)
    assert info.clock_frequency_hz == 10_000_000  # the README's 10 MHz clock
    assert info.multicast is True
    # the packer writes the same fields back (the name's padding in the capture is not zeroed)
    again = nn.parse_packet(nn.pack_server_info(info)).body
    assert again == info


def _vec_equal(a, b):
    return len(a) == len(b) and all(float(x) == float(y) for x, y in zip(a, b))


def test_every_frame_decodes_to_the_expected_numbers(packets, expected, version):
    mismatches = []
    for i, (raw, exp) in enumerate(zip(packets[1:], expected["frames"])):
        f = nn.parse_packet(raw, version).body
        problems = []
        if f.frame_number != exp["frame_number"]:
            problems.append("frame_number")
        if len(raw) - 4 != exp["packet_size"] or f.bytes_consumed != exp["bytes_consumed"]:
            problems.append("sizes")
        if not f.eod or exp["trailing_bytes_hex"] != "00000000":
            problems.append("eod")
        if [m.name for m in f.marker_sets] != [m["name"] for m in exp["marker_sets"]]:
            problems.append("marker set names")
        for ms, ems in zip(f.marker_sets, exp["marker_sets"]):
            if len(ms.markers) != len(ems["markers"]) or not all(
                    _vec_equal(a, b) for a, b in zip(ms.markers, ems["markers"])):
                problems.append(f"marker set {ms.name}")
        if len(f.unlabeled_markers) != len(exp["unlabeled_markers"]) or not all(
                _vec_equal(a, b) for a, b in zip(f.unlabeled_markers, exp["unlabeled_markers"])):
            problems.append("unlabeled markers")
        if len(f.rigid_bodies) != len(exp["rigid_bodies"]):
            problems.append("rigid body count")
        for rb, erb in zip(f.rigid_bodies, exp["rigid_bodies"]):
            if (rb.id != erb["id"] or not _vec_equal(rb.pos, erb["pos"]) or not _vec_equal(rb.rot, erb["rot"])
                    or rb.mean_error != erb["error"] or rb.tracking_valid != erb["tracking_valid"]):
                problems.append(f"rigid body {rb.id}")
        if len(f.labeled_markers) != len(exp["labeled_markers"]):
            problems.append("labeled marker count")
        for m, em in zip(f.labeled_markers, exp["labeled_markers"]):
            if (m.id != em["id"] or not _vec_equal(m.pos, em["pos"]) or m.size != em["size"]
                    or m.params != em["param"] or m.residual * 1000.0 != em["residual"]):
                problems.append(f"labeled marker {m.id}")
        for name in ("timecode", "timecode_sub", "timestamp", "stamp_camera_mid_exposure", "stamp_data_received",
                     "stamp_transmit", "prec_timestamp_secs", "prec_timestamp_frac_secs"):
            if getattr(f, name) != exp[name]:
                problems.append(name)
        if f.params != exp["param"]:
            problems.append("param")
        if problems:
            mismatches.append((i, problems))
    assert mismatches == []


def test_labeled_marker_ids_and_flags(packets, version):
    f = nn.parse_packet(packets[1], version).body
    m = f.labeled_markers[0]
    assert (m.model_id, m.member_id) == (5, 1)          # 327681 = 5 << 16 | 1
    assert not m.occluded and not m.unlabeled
    assert f.tracked_models_changed and not f.is_recording  # param 2


def test_frames_repack_to_the_same_bytes(packets, version):
    """The packer is the parser's exact inverse on real Motive output."""
    for raw in packets[1:]:
        assert nn.pack_frame(nn.parse_packet(raw, version).body, version) == raw


def test_every_truncation_is_refused_with_a_named_error(packets, version):
    raw = packets[1]
    for n in range(0, len(raw)):
        cut = raw[:n]
        with pytest.raises(nn.NatNetError) as e:
            nn.parse_packet(cut, version)
        assert e.value.kind == "truncated", (n, str(e.value))
    # payloads cut short behind a header that agrees: the reader says what ran out, and where
    for n in range(0, len(raw) - 4):
        payload = raw[4:4 + n]
        if n == len(raw) - 8:
            continue   # the frame without its end-of-data tag is a valid frame
        with pytest.raises(nn.NatNetError, match=r"^truncated: .* at byte \d+\)$") as e:
            nn.parse_packet(nn.HEADER.pack(nn.NAT_FRAMEOFDATA, n) + payload, version)
        assert e.value.kind == "truncated" and e.value.offset is not None


def test_oversized_and_inconsistent_packets_are_refused(packets, version):
    raw = packets[1]
    with pytest.raises(nn.NatNetError, match="header says 1546 payload bytes but the datagram carries 1550"):
        nn.parse_packet(raw + b"\x00" * 4, version)
    body = raw[4:] + b"\xff" * 8     # extra bytes inside a consistent header
    with pytest.raises(nn.NatNetError, match="unexpected bytes after the frame params") as e:
        nn.parse_packet(nn.HEADER.pack(nn.NAT_FRAMEOFDATA, len(body)) + body, version)
    assert e.value.kind == "oversized"
    with pytest.raises(nn.NatNetError, match="larger than any UDP payload"):
        nn.parse_packet(b"\x07\x00\xff\xff" + b"\x00" * 70000, version)
    # a count that cannot fit: labeled marker count set to a huge number
    f = nn.parse_packet(raw, version).body
    big = f._replace(labeled_markers=f.labeled_markers[:1])
    packed = bytearray(nn.pack_frame(big, version))
    at = packed.find(struct.pack("<ii", 1, 26))   # count 1, section size 26
    packed[at:at + 4] = struct.pack("<i", 5000)
    with pytest.raises(nn.NatNetError, match="truncated: labeled marker count = 5000 needs at least"):
        nn.parse_packet(bytes(packed), version)
    packed[at:at + 4] = struct.pack("<i", -3)
    with pytest.raises(nn.NatNetError, match="labeled marker count = -3 is negative"):
        nn.parse_packet(bytes(packed), version)
    # a 4.1 section size that disagrees with the contents
    packed[at:at + 8] = struct.pack("<ii", 1, 30)
    with pytest.raises(nn.NatNetError, match="labeled markers: the section's byte count says 30, its contents took 26"):
        nn.parse_packet(bytes(packed), version)


def test_garbage_never_escapes_as_anything_but_natnet_error(packets, version):
    rng = random.Random(1234)
    raw = packets[1]
    refused = 0
    for k in range(3000):
        mode = k % 3
        if mode == 0:       # random bytes with a plausible frame header
            n = rng.randrange(0, 400)
            data = nn.HEADER.pack(nn.NAT_FRAMEOFDATA, n) + rng.randbytes(n)
        elif mode == 1:     # a real frame with a few bytes flipped
            data = bytearray(raw)
            for _ in range(rng.randrange(1, 6)):
                data[rng.randrange(4, len(data))] = rng.randrange(256)
            data = bytes(data)
        else:               # anything at all
            data = rng.randbytes(rng.randrange(0, 200))
        try:
            nn.parse_packet(data, version)
        except nn.NatNetError:
            refused += 1
    assert refused > 1000   # most garbage is caught; flipped float bits may still decode


def test_versions_outside_the_supported_set_are_refused(packets):
    with pytest.raises(nn.NatNetError, match="NatNet 2.9 is not supported"):
        nn.parse_packet(packets[1], (2, 9))
    with pytest.raises(nn.NatNetError, match="before the server info"):
        nn.parse_packet(packets[1], None)


def test_lean_parser_agrees_with_the_full_parser(packets, version):
    """The bridge's per-frame fast path gives the same markers, stamps and params on every real frame."""
    for raw in packets[1:]:
        full = nn.parse_packet(raw, version).body
        lean = nn.parse_frame_lean(raw[4:], version)
        assert lean.frame_number == full.frame_number and lean.params == full.params
        assert lean.labeled_markers == tuple((m.id, *m.pos, m.size, m.params, m.residual)
                                             for m in full.labeled_markers)
        assert (lean.stamp_camera_mid_exposure, lean.stamp_transmit) == (full.stamp_camera_mid_exposure,
                                                                         full.stamp_transmit)


def test_lean_parser_refuses_truncation_and_garbage(packets, version):
    raw = packets[1]
    for n in range(0, len(raw) - 4):
        if n == len(raw) - 8:
            continue   # without the end-of-data tag: valid
        with pytest.raises(nn.NatNetError) as e:
            nn.parse_frame_lean(raw[4:4 + n], version)
        assert e.value.kind == "truncated", (n, str(e.value))
    with pytest.raises(nn.NatNetError, match="bytes after the frame params"):
        nn.parse_frame_lean(raw[4:] + b"\x00" * 8, version)
    rng = random.Random(99)
    for _ in range(3000):
        data = bytearray(raw[4:])
        for _ in range(rng.randrange(1, 6)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        try:
            nn.parse_frame_lean(bytes(data), version)
        except nn.NatNetError:
            pass
    # before 4.1 there are no byte counts: the lean path is the full parser
    f = nn.parse_packet(raw, version).body
    data31 = nn.pack_frame(f, (3, 1))
    lean31 = nn.parse_frame_lean(data31[4:], (3, 1))
    assert lean31.labeled_markers == nn.parse_frame_lean(raw[4:], version).labeled_markers
