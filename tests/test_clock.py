"""Clock offsets by echo over zenoh (tse_fb.clock), and the recorder's alignment to one clock."""
import time

import msgspec

from tse_fb.clock import ClockSync, NoClock
from tse_fb.messages import ClockStatus, DriveState, decode, encode
from tse_fb.recorder import align
from tse_fb.sysconfig import free_port_block
from tse_fb.transport import loopback_config, open_session

PREFIX = "tse/tse1"


def test_offset_of_a_shifted_clock_is_measured_within_its_uncertainty():
    port = free_port_block(2)
    a = open_session(loopback_config(port))
    b = open_session(loopback_config(port + 1, (port,)))
    statuses = []
    sub = a.declare_subscriber(f"{PREFIX}/{ClockStatus.key}", lambda s: statuses.append(
        decode(s.payload.to_bytes(), ClockStatus)))
    shift_ns = 2_500_000_000
    try:
        time.sleep(0.3)
        remote = ClockSync(b, PREFIX, "control", now=lambda: time.time_ns() + shift_ns).start()
        local = ClockSync(a, PREFIX, "drives", ("control",), period_s=0.2, samples=8).start()
        t0 = time.monotonic()
        while "control" not in local.offsets and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        o = local.offsets["control"]
        assert abs(o.offset_ns - shift_ns) <= o.uncertainty_ns + 200_000, o
        assert 0 < o.uncertainty_ns < 50_000_000 and o.rtt_ns // 2 == o.uncertainty_ns
        assert local.to_local("control", 10 * shift_ns) == 10 * shift_ns - o.offset_ns
        assert local.to_local("control", 0) == 0  # no stamp stays no stamp
        assert local.offset_ns("mocap") == 0       # never measured
        time.sleep(0.5)
        assert statuses and statuses[-1].role == "drives" and statuses[-1].peers == ("control",)
        assert abs(statuses[-1].offset_s[0] - 2.5) < 0.01
        local.close()
        remote.close()
    finally:
        sub.undeclare()
        a.close()
        b.close()


def test_no_clock_is_the_identity():
    assert NoClock().to_local("control", 123) == 123


def test_align_moves_every_absolute_time_onto_the_recorders_clock():
    state = DriveState(seq=3, stamp_ns=5_000_000_000, publish_ns=5_000_100_000, q_m=(0.0,) * 6, qdot_m_s=(0.0,) * 6,
                       cia402_state=("x",) * 6, fault_codes=(0,) * 6, enabled=True)
    out = decode(align(encode(state), -1_300_000_000), DriveState)
    assert out.stamp_ns == 6_300_000_000 and out.publish_ns == 6_300_100_000
    assert msgspec.structs.replace(out, stamp_ns=state.stamp_ns, publish_ns=state.publish_ns) == state
    assert align(b"not json", 5) == b"not json"
