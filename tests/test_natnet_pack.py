"""Our NatNet packers read back by an independent client: the `natnet` package from PyPI.

The `natnet` package (0.3, Tim Schneider) has its own frame, description and
server-info readers (natnet.DataFrame, natnet.DataDescriptions, natnet.ServerInfo
on a natnet.packet_buffer.PacketBuffer). It does not read the 4.1 precision
timestamp, so for 4.1+ frames its view of the frame params is off; everything
before that must agree with what we packed.
"""
import math

import natnet
import pytest
from natnet.packet_buffer import PacketBuffer

from bridges import natnet as nn
from bridges.motive_sim import MotiveSim, MotiveSimConfig
from tse_fb.geometry import Geometry

VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1), (4, 2)]


def _frame() -> nn.FrameOfData:
    lm = (nn.LabeledMarker(65537, (0.1, 1.2, -0.3), 0.0127, nn.MARKER_PC_SOLVED | nn.MARKER_HAS_MODEL, 0.00021),
          nn.LabeledMarker(65538, (-0.05, 1.2, 0.0866), 0.0127, nn.MARKER_OCCLUDED | nn.MARKER_MODEL_SOLVED, 0.0),
          nn.LabeledMarker(50001, (0.5, 0.5, 0.5), 0.01, nn.MARKER_UNLABELED, 0.0))
    rb = (nn.RigidBody(1, (0.01, 1.2, 0.02), (0.0, 0.0, 0.0, 1.0), 0.00025, nn.RB_TRACKING_VALID),
          nn.RigidBody(7, (1.0, 2.0, 3.0), (0.5, 0.5, 0.5, 0.5), 0.001, 0))
    return nn.FrameOfData(
        frame_number=4242,
        marker_sets=(nn.MarkerSet("plate", ((0.1, 1.2, -0.3), (-0.05, 1.2, 0.0866))), nn.MarkerSet("all", ())),
        unlabeled_markers=((9.0, 8.0, 7.0),),
        rigid_bodies=rb,
        skeletons=(nn.Skeleton(3, (nn.RigidBody(2, (0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.0, 1),)),),
        assets=(nn.Asset(9, (rb[0],), (nn.AssetMarker(5, (1.0, 1.0, 1.0), 0.02, 2, 0.001),)),),
        labeled_markers=lm,
        force_plates=(nn.AnalogData(1, ((1.0, 2.0), (3.0,))),),
        devices=(nn.AnalogData(2, ((0.5,),)),),
        timecode=11, timecode_sub=3, timestamp=5001.25,
        stamp_camera_mid_exposure=50_012_500_000, stamp_data_received=50_012_530_000, stamp_transmit=50_012_540_000,
        prec_timestamp_secs=17, prec_timestamp_frac_secs=99, params=nn.FRAME_RECORDING)


def _close(a, b, tol=1e-6):
    return len(a) == len(b) and all(math.isclose(x, y, abs_tol=tol) for x, y in zip(a, b))


@pytest.mark.parametrize("version", VERSIONS)
def test_frame_read_by_the_natnet_package(version):
    f = _frame()
    data = nn.pack_frame(f, version)
    buf = PacketBuffer(data)
    assert buf.read_uint16() == nn.NAT_FRAMEOFDATA
    assert buf.read_uint16() == len(data) - 4
    theirs = natnet.DataFrame.read_from_buffer(buf, natnet.Version(*version))
    assert theirs.prefix.frame_number == 4242
    assert [m.model_name for m in theirs.marker_sets] == ["plate", "all"]
    assert _close(theirs.marker_sets[0].marker_pos_list[1], (-0.05, 1.2, 0.0866))
    assert _close(theirs.unlabeled_marker_pos[0], (9.0, 8.0, 7.0))
    assert [(r.id_num, r.tracking_valid) for r in theirs.rigid_bodies] == [(1, True), (7, False)]
    assert _close(theirs.rigid_bodies[1].rot, (0.5, 0.5, 0.5, 0.5))
    assert math.isclose(theirs.rigid_bodies[0].marker_error, 0.00025, rel_tol=1e-6)
    assert theirs.skeletons[0].id_num == 3 and theirs.skeletons[0].rigid_bodies[0].id_num == 2
    if version >= (4, 1):
        assert theirs.assets[0].asset_id == 9 and theirs.assets[0].markers[0].marker_id == 5
    else:
        assert theirs.assets is None
    lm = theirs.labeled_markers
    assert [(m.model_id, m.marker_id) for m in lm] == [(1, 1), (1, 2), (0, 50001)]
    assert [m.occluded for m in lm] == [False, True, False] and lm[2].unlabeled
    assert _close(lm[0].pos, (0.1, 1.2, -0.3)) and math.isclose(lm[0].residual, 0.00021, rel_tol=1e-6)
    assert theirs.force_plates[0].channel_arrays == ((1.0, 2.0), (3.0,))
    assert theirs.devices[0].channel_arrays == ((0.5,),)
    s = theirs.suffix
    assert (s.timecode, s.timecode_sub, s.timestamp) == (11, 3, 5001.25)
    assert (s.stamp_camera_mid_exposure, s.stamp_data_received, s.stamp_transmit) == (
        50_012_500_000, 50_012_530_000, 50_012_540_000)
    if version < (4, 1):   # no precision timestamp in between: the params are where it reads them
        assert s.is_recording and not s.tracked_models_changed
    # and ours reads it back exactly
    ours = nn.parse_packet(data, version).body
    assert ours.frame_number == 4242 and ours.params == nn.FRAME_RECORDING
    assert ours.prec_timestamp_secs == (17 if version >= (4, 1) else 0)
    assert nn.pack_frame(ours, version) == data


@pytest.mark.parametrize("version", VERSIONS)
def test_model_definitions_read_by_the_natnet_package(version):
    sim = MotiveSim(MotiveSimConfig(), Geometry.reference())
    defs = sim.model_definitions()
    data = nn.pack_model_definitions(defs, version)
    buf = PacketBuffer(data)
    assert buf.read_uint16() == nn.NAT_MODELDEF
    assert buf.read_uint16() == len(data) - 4
    theirs = natnet.DataDescriptions.read_from_buffer(buf, natnet.Version(*version))
    assert [m.name for m in theirs.marker_sets] == ["plate", "all"]
    assert theirs.marker_sets[0].marker_names == ("Marker1", "Marker2", "Marker3")
    (rb,) = theirs.rigid_bodies
    assert (rb.name, rb.id_num) == ("plate", 1)
    assert len(rb.markers) == 3
    ours_rb = defs.rigid_bodies[0]
    for m_theirs, m_ours in zip(rb.markers, ours_rb.markers):
        assert _close(m_theirs.pos, m_ours.offset)
        assert m_theirs.name == (m_ours.name if version >= (4, 0) else None)
    assert (rb.quat is not None) == (version >= (4, 2))
    again = nn.parse_packet(data, version).body
    assert [type(d).__name__ for d in again.items] == ["MarkerSetDescription", "MarkerSetDescription",
                                                      "RigidBodyDescription"]
    assert nn.pack_model_definitions(again, version) == data


def test_all_description_types_round_trip():
    defs = nn.ModelDefinitions((
        nn.MarkerSetDescription("ms", ("a", "b")),
        nn.RigidBodyDescription("rb", 2, -1, (0.0, 0.125, 0.0), (nn.RigidBodyMarkerDescription("m1", 4, (0.25, 0.0, 0.0)),),
                                (0.0, 0.0, 0.0, 1.0)),
        nn.SkeletonDescription("sk", 3, (nn.RigidBodyDescription("bone", 1, 0, (0.0, 0.0, 0.0), (), (0.0, 0.0, 0.0, 1.0)),)),
        nn.ForcePlateDescription(4, "FP-1", 0.5, 0.75, (0.0, 0.0, 0.0), tuple(float(i) for i in range(144)),
                                 tuple(float(i) for i in range(12)), 1, 2, ("Fx", "Fy")),
        nn.DeviceDescription(5, "daq", "SN9", 1, 2, ("ch1",)),
        nn.CameraDescription("cam", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)),
        nn.AssetDescription("asset", 1, 6, (), (nn.MarkerDescription("am", 7, (0.0, 0.0, 0.0), 0.015625, 3),)),
    ))
    # values exact in float32, so the round trip is exact; the rigid body orientation exists from 4.2
    assert nn.parse_packet(nn.pack_model_definitions(defs, (4, 2)), (4, 2)).body == defs
    back = nn.parse_packet(nn.pack_model_definitions(defs, (4, 1)), (4, 1)).body
    assert back.items[1] == defs.items[1]._replace(rot=None) and back.items[3:] == defs.items[3:]
    # an unknown description type is skipped in 4.1+ (its byte count says how far) ...
    data = bytearray(nn.pack_model_definitions(nn.ModelDefinitions((nn.MarkerSetDescription("x", ()),)), (4, 1)))
    data[8:12] = (99).to_bytes(4, "little")
    assert nn.parse_packet(bytes(data), (4, 1)).body.items == ()
    # ... and refused before, where nothing says how long it is
    data = bytearray(nn.pack_model_definitions(nn.ModelDefinitions((nn.MarkerSetDescription("x", ()),)), (3, 1)))
    data[8:12] = (99).to_bytes(4, "little")
    with pytest.raises(nn.NatNetError, match="unknown type 99"):
        nn.parse_packet(bytes(data), (3, 1))


def test_server_info_and_requests():
    info = nn.ServerInfo("Motive", nn.Version(3, 1, 0, 0), nn.Version(4, 1, 0, 0), 10_000_000, 1511, False,
                         "239.255.42.99")
    data = nn.pack_server_info(info)
    buf = PacketBuffer(data)
    assert buf.read_uint16() == nn.NAT_SERVERINFO
    buf.read_uint16()
    theirs = natnet.ServerInfo.read_from_buffer(buf, None)
    assert theirs.application_name == "Motive"
    assert str(theirs.nat_net_protocol_version) == "4.1.0.0"
    assert nn.parse_packet(data).body == info
    # client requests as a server reads them
    conn = nn.parse_packet(nn.pack_connect((3, 1, 0, 0)), requests=True).body
    assert conn.version == (3, 1, 0, 0)
    assert nn.parse_packet(b"\x00\x00\x05\x00Ping\x00", requests=True).body.version is None  # natnet 0.3's connect
    assert nn.parse_packet(b"\x0a\x00\x00\x00\x00", requests=True).body.message_id == nn.NAT_KEEPALIVE  # size 0 + NUL
    assert nn.parse_packet(nn.pack_request("Bitstream,3.1"), requests=True).body.text == "Bitstream,3.1"
    assert nn.parse_packet(nn.pack_echo_request(123), requests=True).body.client_stamp == 123
    assert nn.parse_packet(nn.pack_echo_response(123, 456)).body == nn.EchoResponse(123, 456)
    assert nn.parse_packet(nn.pack_response(code=0)).body.code == 0
    assert nn.parse_packet(nn.pack_response(text="Bitstream,4.1")).body.text == "Bitstream,4.1"
    with pytest.raises(nn.NatNetError, match="unknown message id 77"):
        nn.parse_packet(b"\x4d\x00\x00\x00")
    with pytest.raises(nn.NatNetError, match="does not fit one NatNet datagram"):
        nn.pack_message(nn.NAT_MODELDEF, b"\x00" * 70000)
