"""Plausibility that stays stopped (issue 10 item 1): impossible frames are refused however long they last, a
sustained disagreement latches a fault that only the operator's release clears, and no single absurd value
stops the controller from recovering."""
from __future__ import annotations

import numpy as np
import pytest

from estimators.pose_filter import EstimatorConfig, PoseFilter
from programs.controller import ControlConfig, Controller
from programs.loopsim import T0_NS, run
from test_controller import NOMINAL, LoopSim
from tse_fb import kinematics
from tse_fb import messages as m
from tse_fb.feedback import Gains
from tse_fb.geometry import CENTRE_POSE
from tse_fb.plan import Plan, Step

HOLD = Plan(name="hold", start_pose=CENTRE_POSE, start_hold_s=6.0, hold_s=3.0, steps=(Step(jog_mm=(0.0, 0.0, 0.0)),))
FORGE_START_S, FORGE_S, RELEASE_S = 1.5, 3.0, 5.0


def test_forged_frames_30_mm_off_latch_a_fault_and_do_not_move_the_plate():
    s = run(HOLD, 100.0, 3, forge=(FORGE_START_S, FORGE_S, 250.0, (0.03, 0.0, 0.0)), release_at_s=RELEASE_S,
            keep_log=True)
    log, ctl = s["log"], s["controller"]
    t_truth = np.array([(x.stamp_ns - T0_NS) * 1e-9 for x in log["sim/truth"]])
    p_truth = np.array([x.pose for x in log["sim/truth"]])
    before = p_truth[np.searchsorted(t_truth, FORGE_START_S)]
    during = (t_truth >= FORGE_START_S) & (t_truth <= RELEASE_S)
    motion = np.linalg.norm(p_truth[during, :3] - before[:3], axis=1).max()
    assert motion <= 0.5e-3, motion
    st = log["control/status"]
    t_st = np.array([(x.stamp_ns - T0_NS) * 1e-9 for x in st])
    faulted = [x for x, t in zip(st, t_st) if x.fault]
    assert faulted, "no fault latched"
    t_latch = t_st[[bool(x.fault) for x in st]][0]
    assert t_latch - FORGE_START_S < 0.2, t_latch
    assert "physically impossible" in faulted[0].fault and "encoder pose" in faulted[0].fault
    between = (t_st >= t_latch) & (t_st < RELEASE_S)
    assert not any(x.commanding for x, b in zip(st, between) if b)
    assert all("fault latched" in x.reason for x, b in zip(st, between) if b)
    t_cmd = np.array([(c.stamp_ns - T0_NS) * 1e-9 for c in log["drives/command"]])
    assert not ((t_cmd >= t_latch) & (t_cmd < RELEASE_S)).any()
    assert ctl.filter.counters.frames_implausible >= 0.9 * FORGE_S * 250
    assert ctl.filter.counters.frames_fused > 0 and ctl.filter.counters.resets == 0  # never re-locked
    # The release clears it; the loop commands again on the genuine frames and holds the target.
    after = t_st > RELEASE_S + 0.1
    assert all(not x.fault for x, a in zip(st, after) if a)
    assert all(x.commanding for x, a in zip(st, after) if a)
    final = p_truth[-1, :3]
    assert np.linalg.norm(final - np.asarray(CENTRE_POSE)[:3]) < 0.2e-3, final


def held_loop(seconds=1.0):
    c = Controller(NOMINAL, ControlConfig(ready_frames=5), Gains())
    sim = LoopSim(c)
    sim.run(seconds)
    assert sim.statuses[-1].commanding
    return c, sim


def genuine_afterwards(c, sim):
    n = len(sim.statuses)
    sim.run(1.0)
    est = c.filter.estimate(sim.t)
    assert np.isfinite(est.pose).all() and np.isfinite(est.cov_pose).all() and est.status == "ok", est.reason
    assert all(st.commanding for st in sim.statuses[n + 5:])
    assert c.refusals.counts.get("drive state failed", 0) == 0 and c.refusals.counts.get("mocap frame failed", 0) == 0


def test_a_huge_marker_coordinate_is_refused_by_name():
    c, sim = held_loop()
    fr = sim.frame()
    bad = ((1.797e308, fr.markers_base_m[0][1], fr.markers_base_m[0][2]),) + fr.markers_base_m[1:]
    c.on_markers(m.MarkerFrame(seq=0, stamp_ns=sim.t + 1, frame_number=0, markers_base_m=bad, valid=(True,) * 3),
                 now=sim.t + 2)
    assert c.filter.counters.refusals["marker out of workspace"] == 1
    assert "1.797e+308" in c.filter.last_refusal
    genuine_afterwards(c, sim)


@pytest.mark.parametrize("what", ["slide", "stamp 2^63", "30 s ahead"])
def test_an_absurd_drive_state_is_refused_by_name(what):
    c, sim = held_loop()
    st = sim.state()
    if what == "slide":
        bad, name, value = m.DriveState(**{**{f: getattr(st, f) for f in st.__struct_fields__},
                                           "q_m": (-1e300,) + st.q_m[1:], "stamp_ns": sim.t + 1}), \
            "drive state out of travel", "-1e+300"
    elif what == "stamp 2^63":
        bad, name, value = m.DriveState(**{**{f: getattr(st, f) for f in st.__struct_fields__},
                                           "stamp_ns": 2 ** 63}), "drive state stamp out of range", str(2 ** 63)
    else:
        bad, name, value = m.DriveState(**{**{f: getattr(st, f) for f in st.__struct_fields__},
                                           "stamp_ns": sim.t + 30 * 10**9}), \
            "drive state stamp outside the clock window", "+30.000 s"
    assert c.on_drive_state(bad, now=sim.t + 2) is None
    assert c.filter.counters.refusals[name] == 1 and value in c.filter.last_refusal, c.filter.last_refusal
    assert c.refusals.counts["drive state refused"] == 1
    genuine_afterwards(c, sim)


def test_a_non_finite_state_resets_to_acquisition_with_a_reason():
    geom = NOMINAL
    f = PoseFilter(geom, EstimatorConfig())
    p = np.array(CENTRE_POSE)
    q = kinematics.inverse(p, geom)
    rng = np.random.default_rng(0)
    t = 10**18

    def step(k):
        f.on_drive_state(q, t + k * 10**7)
        return f.on_markers(np.asarray(kinematics.markers(p, geom)) + rng.normal(0, 3e-4, (3, 3)), (True,) * 3,
                            t + k * 10**7 + 10**6)

    for k in range(30):
        step(k)
    assert f.estimate(t + 30 * 10**7).status == "ok"
    x, P = f.state
    x[0] = np.nan
    f._core.reset(x, P)  # a core gone non-finite (inject through the core)
    r = step(30)
    assert f.counters.refusals["non-finite state"] == 1 and f.counters.resets == 1
    assert "initialised" in r.reason  # the same frame re-acquired the state: finite again
    assert np.isfinite(f.state[0]).all() and np.isfinite(f.state[1]).all()
    f._core.reset(x, P)
    f.on_drive_state(q, t + 31 * 10**7)
    e = f.estimate(t + 31 * 10**7)
    assert e.status != "ok"
    r = f.on_markers(np.full((3, 3), np.nan) + 0.0, (True,) * 3, t + 31 * 10**7 + 10**6)
    assert not r.fused


def test_a_handler_that_raises_is_a_counted_refusal_not_a_crash():
    c, sim = held_loop()
    c.filter.on_markers = lambda *a, **k: 1 / 0
    assert c.on_markers(sim.frame(), now=sim.t) is None
    assert c.refusals.counts["mocap frame failed"] == 1 and "ZeroDivisionError" in c.refusals.last
