"""One command source: the drive process obeys one claimant at a time (issue 10, item 2).

Two peers on the drive process over loopback zenoh, both named 'test' (as two controllers both
named 'controller'), each with its own claim id: the second is refused and reported in
drives/state; a hand-over needs a release or the lapse of the lease; ordering is by the
claimant's own seq; stamps ahead of the receiver's clock beyond max_clock_skew_s are refused.
The controller sees another's claim in drives/state, says so, and does not command.
"""
import re
import threading
import time

import numpy as np

from tse_fb import messages as m
from tse_fb.messages import DriveCommand, now_ns
from tse_fb.transport import loopback_config, open_session
from conftest import free_port_block
from test_drives import PERIOD, Q0, Peer, hold, process  # noqa: F401  (process: the fixture)

JERK = np.array([1, -1, 1, -1, 1, -1]) * 0.4e-3  # the second controller's throw: 0.4 mm per slide


def second_peer(proc):
    """Another zenoh session on its own port, connected to the drive process's (a second controller)."""
    drives_port = int(proc.zenoh_cfg.listen[0].rsplit(":", 1)[1])
    session = open_session(loopback_config(free_port_block(1), (drives_port,), prefix=proc.keys.prefix))
    peer = Peer(session, proc.keys)
    peer.wait(lambda s: True)
    return session, peer


def in_background(fn, *args):
    t = threading.Thread(target=fn, args=args, daemon=True)
    t.start()
    return t


def release(peer):
    peer.seq += 1
    peer.cmd.put(DriveCommand(seq=peer.seq, stamp_ns=now_ns(), q_target_m=tuple(Q0.tolist()), sender="test",
                              claim_id=peer.claim_id, release=True))


def test_a_second_controller_is_refused_and_reported(process):
    proc, a = process
    hold(a, Q0, 0.1)  # a claims the drives, and goes on commanding while b starts
    t_a = in_background(hold, a, Q0, 3.0)
    session, b = second_peer(proc)
    plate0 = np.asarray(a.truth[-1].pose[:3])  # the true plate (the plant's geometry) before b speaks
    n_truth = len(a.truth)
    try:
        end = time.monotonic() + 0.8
        k = 0
        while time.monotonic() < end:  # b throws the slides back and forth each cycle
            k += 1
            b.command(Q0 + JERK * (1 if k % 2 else -1))
            time.sleep(PERIOD)
        t_a.join()
        s = a.wait(lambda s: s.claim_refusals >= k - 2)
    finally:
        session.close()
    assert s.claim_id == a.claim_id and s.claimed_by == "test" and s.enabled
    assert f"(claim {b.claim_id}) refused: the drives are claimed by 'test' (claim {a.claim_id})" in s.last_refusal
    deviation_q = max(np.abs(np.subtract(x.q_m, Q0)).max() for x in a.states[-80:])
    deviation_plate = max(np.linalg.norm(np.subtract(t.pose[:3], plate0)) for t in a.truth[n_truth:])
    print(f"second controller: {s.claim_refusals} refused, slides moved {deviation_q * 1e3:.4f} mm, "
          f"plate {deviation_plate * 1e3:.4f} mm")
    assert deviation_q <= 0.5e-3 * 0.01 and deviation_plate <= 0.5e-3  # the 0.4 mm throws moved nothing


def test_hand_over_after_release(process):
    proc, a = process
    session, b = second_peer(proc)
    hold(a, Q0, 0.1)
    try:
        b.command(Q0)
        s = a.wait(lambda s: s.claim_refusals == 1)
        assert s.claim_id == a.claim_id
        release(a)
        a.wait(lambda s: s.claim_id == "")
        goal = Q0 + JERK / 4
        hold(b, goal, 0.2)  # the drives were still running: b follows at once, no stop between
        s = b.wait(lambda s: s.claim_id == b.claim_id and np.allclose(s.q_m, goal, atol=2e-6))
        assert s.enabled and s.stop_reason == "" and proc.counters.stops == 0
        a.command(Q0)  # now a is the stranger
        assert "claimed by 'test' (claim " + b.claim_id in b.wait(lambda s: s.claim_refusals == 2).last_refusal
    finally:
        session.close()


def test_hand_over_after_the_lease_lapses(process):
    proc, a = process
    lease = proc.cfg.lease_s
    session, b = second_peer(proc)
    hold(a, Q0, 0.1)
    t_silent = time.monotonic()  # a dies
    try:
        hold(b, Q0, lease * 0.6)  # refused while a's lease lives; the watchdog stops the drives meanwhile
        s = b.states[-1]
        assert s.claim_id == a.claim_id and s.claim_refusals > 10 and s.stop_reason.startswith("watchdog")
        while time.monotonic() - t_silent < lease + 0.05:
            time.sleep(0.01)
        assert b.states[-1].claim_id == ""  # lapsed: free, and stopped by the watchdog
        goal = Q0 + JERK / 4
        hold(b, goal, 0.3)  # the new claimant re-enables the stopped drives (stop table row 9)
        s = b.wait(lambda s: s.claim_id == b.claim_id and s.enabled and np.allclose(s.q_m, goal, atol=2e-6))
        assert s.stop_reason == ""
    finally:
        session.close()


def test_a_stamp_ahead_of_the_clock_is_refused_and_genuine_commands_go_on(process):
    proc, a = process
    session, b = second_peer(proc)
    hold(a, Q0, 0.1)
    try:
        # the claimant's own command stamped 90 ms ahead: refused with the value
        a.command(Q0, stamp_ns=now_ns() + 90_000_000)
        s = a.wait(lambda s: "in the future" in s.last_refusal)
        # the value as the receiver saw it: 90 ms less the message's transit
        ahead_s = float(re.search(r"stamped ([0-9.]+) s in the future", s.last_refusal).group(1))
        assert 0.07 <= ahead_s <= 0.09 and "max_clock_skew_s 0.02" in s.last_refusal
        # a stranger stamping 90 ms ahead every cycle: every one refused, every genuine one obeyed
        obeyed_before, refused_before = a.states[-1].last_command_seq, a.states[-1].refused_commands
        for _ in range(20):
            b.command(Q0 + JERK, stamp_ns=now_ns() + 90_000_000)
            a.command(Q0)
            time.sleep(PERIOD)
        s = a.wait(lambda s: s.last_command_seq == a.seq)
        assert s.last_command_seq - obeyed_before >= 19 and s.claim_id == a.claim_id
        assert s.refused_commands - refused_before >= 20  # as in the future (checked before the claim)
        assert np.abs(np.subtract(s.q_m, Q0)).max() < 5e-6
    finally:
        session.close()


def test_the_controller_defers_to_another_claimant_and_releases_at_shutdown():
    from test_controller import LoopSim, PLAN
    from programs.controller import ControlConfig, Controller
    from tse_fb.feedback import Gains
    from test_controller import NOMINAL
    c = Controller(NOMINAL, ControlConfig(mode="closed-loop", ready_frames=5), Gains(), PLAN)
    sim = LoopSim(c)
    sim.run(0.5)
    assert sim.statuses[-1].commanding
    other = "0123456789abcdef"
    real_state = sim.state
    sim.state = lambda: m.DriveState(**{**{f: getattr(real_state(), f) for f in real_state().__struct_fields__},
                                        "claim_id": other, "claimed_by": "controller"})
    seq = c.seq
    sim.run(0.2)
    st = sim.statuses[-1]
    assert not st.commanding and c.seq == seq  # no command while another holds the drives
    assert st.reason == f"drives claimed by 'controller' (claim {other}): not commanding"
    sim.state = real_state
    sim.run(0.2)
    assert sim.statuses[-1].commanding  # free again: it claims them
    cmd = c.release_command()
    assert cmd.release and cmd.claim_id == c.claim_id and cmd.seq == c.seq
    assert len(c.claim_id) == 16 and c.claim_id != Controller(NOMINAL, ControlConfig(), Gains()).claim_id
