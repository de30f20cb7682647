"""Messages: round trips, schemas, and refusal of malformed payloads with a clear error."""
import json

import pytest

from tse_fb import messages as m


def _frame(**kw):
    base = dict(seq=3, stamp_ns=10, frame_number=7,
                markers_base_m=((0.1, 0.0, 1.2), (-0.05, -0.0866, 1.2), (-0.05, 0.0866, 1.2)),
                valid=(True, True, False), received_ns=11)
    base.update(kw)
    return m.MarkerFrame(**base)


def test_round_trip_every_type():
    samples = [
        _frame(),
        m.DriveState(seq=1, stamp_ns=2, q_m=(0.03,) * 6, qdot_m_s=(0.0,) * 6,
                     cia402_state=("OPERATION ENABLED",) * 6, fault_codes=(0,) * 6, enabled=True),
        m.DriveCommand(seq=1, stamp_ns=2, q_target_m=(0.031,) * 6, sender="t"),
        m.PoseEstimate(seq=1, stamp_ns=2, pose=(0, 0, 1.17, 0, 0, 0), cov_pose=(0.0,) * 36, status="ok"),
        m.ControlStatus(seq=1, stamp_ns=2, mode="closed-loop", target_pose=(0.0,) * 6, error_pose=(0.0,) * 6,
                        kp=(1.0,) * 6, ki=(0.0,) * 6),
        m.Estop(seq=1, stamp_ns=2, sender="me", reason="test"),
        m.Target(seq=1, stamp_ns=2, pose=(0, 0, 1.17, 0, 0, 0)),
        m.Truth(seq=1, stamp_ns=2, pose=(0,) * 6, q_true_m=(0.03,) * 6, markers_base_m=((0.0,) * 3,) * 3),
        m.SimControl(seq=1, stamp_ns=2, mocap_outage_s=2.0),
        m.ClockStatus(seq=1, stamp_ns=2, role="drives", peers=("control",), offset_s=(2.5,), uncertainty_s=(1e-4,)),
    ]
    assert {type(s) for s in samples} == set(m.MESSAGE_TYPES.values())
    for s in samples:
        back = m.decode(m.encode(s), type(s))
        assert back == s
        assert m.MESSAGE_TYPES[type(s).key] is type(s)


def test_schema_is_json_schema_with_required_fields():
    sch = m.schema(m.MarkerFrame)
    body = sch["$defs"]["MarkerFrame"]
    assert "markers_base_m" in body["required"] and "valid" in body["required"]
    assert body["properties"]["valid"]["minItems"] == 3
    json.loads(m.schema_bytes(m.DriveState))


@pytest.mark.parametrize("payload, expect", [
    (b"garbage", "MarkerFrame: not valid JSON"),
    (b'{"seq": 1}', "MarkerFrame: Object missing required field"),
    (b"", "not valid JSON"),
])
def test_malformed_refused(payload, expect):
    with pytest.raises(m.MessageError, match=expect):
        m.decode(payload, m.MarkerFrame)


def test_wrong_length_and_type_named():
    d = json.loads(m.encode(_frame()))
    d["markers_base_m"][2] = [1.0, 2.0]
    with pytest.raises(m.MessageError, match=r"markers_base_m\[2\]"):
        m.decode(json.dumps(d).encode(), m.MarkerFrame)
    d = json.loads(m.encode(_frame()))
    d["valid"] = [True, "yes", False]
    with pytest.raises(m.MessageError, match=r"valid\[1\]"):
        m.decode(json.dumps(d).encode(), m.MarkerFrame)


def test_nan_and_inf_refused():
    with pytest.raises(m.MessageError, match=r"Target.pose\[0\] = nan is not finite"):
        m.encode(m.Target(seq=1, stamp_ns=1, pose=(float("nan"), 0, 0, 0, 0, 0)))
    d = json.loads(m.encode(m.DriveCommand(seq=1, stamp_ns=1, q_target_m=(0.03,) * 6)))
    raw = json.dumps(d).replace("0.03", "1e999", 1).encode()  # an overflow would be inf
    with pytest.raises(m.MessageError, match=r"out of range - at `\$.q_target_m\[0\]`"):
        m.decode(raw, m.DriveCommand)
    raw = json.dumps(d).replace("0.03", "null", 1).encode()  # what a NaN becomes in JSON
    with pytest.raises(m.MessageError, match=r"q_target_m\[0\]"):
        m.decode(raw, m.DriveCommand)


def test_drive_state_demand_is_six_finite_values_or_none():
    cab = dict(qdot_m_s=(0.0,) * 6, cia402_state=("operation enabled",) * 6, fault_codes=(0,) * 6, enabled=True)
    state = m.DriveState(seq=1, stamp_ns=1, q_m=(0.03,) * 6, q_demand_m=(0.031,) * 6, **cab)
    assert m.decode(m.encode(state), m.DriveState).q_demand_m == (0.031,) * 6
    assert m.DriveState(seq=1, stamp_ns=1, q_m=(0.03,) * 6, **cab).q_demand_m == ()   # profile position: none
    d = json.loads(m.encode(state))
    d["q_demand_m"] = [0.031, 0.031]
    with pytest.raises(m.MessageError, match=r"q_demand_m has 2 values; 6 \(or none\) expected"):
        m.decode(json.dumps(d).encode(), m.DriveState)
    with pytest.raises(m.MessageError, match=r"DriveState.q_demand_m\[3\] = inf is not finite"):
        m.DriveState(seq=1, stamp_ns=1, q_m=(0.03,) * 6, q_demand_m=(0.031,) * 3 + (float("inf"),) * 3, **cab)


# --- bounded payloads (issue 10, item 7) ---------------------------------------------------
def _command_json(**kw):
    d = json.loads(m.encode(m.DriveCommand(seq=1, stamp_ns=1, q_target_m=(0.03,) * 6, claim_id="k")))
    d.update(kw)
    return d


@pytest.mark.parametrize("raw, expect", [
    (json.dumps(_command_json(colour="red")).encode(), r"DriveCommand: Object contains unknown field `colour`"),
    (json.dumps(_command_json()).replace('"seq": 1,', '"seq": 1, "seq": 2,').encode(), r"DriveCommand: key 'seq' given twice"),
    (json.dumps(_command_json()).replace('"seq": 1,', '"seq" : 2, "seq" :1,').encode(), r"key 'seq' given twice"),
    (json.dumps(_command_json(seq=10 ** 30)).encode(),
     r"Expected `int` <= 9223372036854775807 - at `\$.seq` \(DriveCommand.seq = 1000000000000000000000000000000\)"),
    (json.dumps(_command_json(stamp_ns=-5)).encode(), r"Expected `int` >= 0 - at `\$.stamp_ns` \(DriveCommand.stamp_ns = -5\)"),
    (json.dumps(_command_json(q_target_m=[0.03, float("nan"), 0.03, 0.03, 0.03, 0.03])).encode(),
     r"^DriveCommand: q_target_m\[1\] = nan is not finite$"),
    (json.dumps(_command_json(q_target_m=[0.03] * 5 + [float("-inf")])).encode(),
     r"^DriveCommand: q_target_m\[5\] = -inf is not finite$"),
    (json.dumps(_command_json(sender="s" * 201)).encode(),
     r"Expected `str` of length <= 200 - at `\$.sender` \(DriveCommand.sender has 201 characters\)"),
    (b'{"seq": 1, "stamp_ns": 1, "reason": "' + b"r" * 100_000 + b'"}', r"Estop: payload of 100039 bytes, more than MAX_PAYLOAD_BYTES 65536"),
])
def test_unbounded_or_ambiguous_payloads_refused_by_name(raw, expect):
    cls = m.Estop if b'"reason"' in raw[:40] else m.DriveCommand
    with pytest.raises(m.MessageError, match=expect):
        m.decode(raw, cls)


def test_a_payload_from_another_encoder_without_duplicates_is_accepted():
    d = _command_json(sender="a \\\"seq\\\": 2 : colon")
    assert m.decode(json.dumps(d, indent=1).encode(), m.DriveCommand).sender == d["sender"]


def test_text_built_here_is_clipped_and_every_text_field_bounded():
    s = m.Estop(seq=1, stamp_ns=1, reason="x" * 10_000)
    assert len(s.reason) == m.TEXT_MAX and s.reason.endswith("...")
    assert m.decode(m.encode(s), m.Estop) == s  # what a program sends, a program accepts
    assert m.DriveState.text_fields == ("stop_reason", "last_refusal", "claim_id", "claimed_by")
    for cls in m.MESSAGE_TYPES.values():
        for name, prop in m.schema(cls)["$defs"][cls.__name__]["properties"].items():
            if prop.get("type") == "string":
                assert prop["maxLength"] == m.TEXT_MAX, (cls, name)
            if prop.get("type") == "integer":
                assert prop["maximum"] == 2 ** 63 - 1, (cls, name)
