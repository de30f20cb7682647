"""The paper's jog plan in the closed loop simulated in one process (programs.loopsim): the settling target.

Each 6.35 mm jog must settle (truth within 0.1 mm) in 0.5 s with 0.3 mm marker
noise at 100 Hz, also when the mocap stamps are 10 ms off. (The pure random walk
of the model error, the estimator before its gain states, missed it on some jogs
while the loop's dither at rest counted as slide travel; since motion_deadband_m
it meets it on the seeds tried too. The gain states' advantage during a jog is
tests/test_estimator.py's repeated-jog test.)
"""
from __future__ import annotations

import dataclasses

import pytest

from estimators.pose_filter import EstimatorConfig
from tse_fb.config import read_toml
from programs.loopsim import REPO, run
from tse_fb.plan import Plan

PLAN = Plan.from_toml(REPO / "experiments" / "paper_jog.toml")
SIM = EstimatorConfig.from_mapping(read_toml(REPO / "configs" / "sim.toml")["control"]["estimator"])


def settles(summary):
    return [s["settle_s"] for s in summary["steps"]]


@pytest.mark.parametrize("seed", [1, 2])
def test_every_jog_settles_within_half_a_second_at_100_hz(seed):
    s = run(PLAN, 100.0, seed, estimator=SIM)
    st = settles(s)
    assert len(st) == 24 and None not in st and max(st) <= 0.5, st
    assert s["rms_final_error_truth_m"] <= 0.05e-3
    assert s["mocap_frames"]["rejected"] == 0


def test_a_10_ms_stamp_error_is_not_learned_as_a_gain_error():
    """Frames stamped 10 ms early: each move looks like a gain error unless moving frames count less."""
    st = settles(run(PLAN, 100.0, 1, estimator=SIM, stamp_error_s=-0.01))
    assert None not in st and max(st) <= 0.5, st
    st0 = settles(run(PLAN, 100.0, 1, estimator=dataclasses.replace(SIM, capture_time_sigma_s=0.0),
                      stamp_error_s=-0.01))
    # the control: without the weighting some jog misses the bound that the weighting meets
    assert None in st0 or max(st0) > 0.5, st0


def test_tuned_gains_settle_as_fast_whatever_the_frames_phase_to_the_sync():
    """A frame that arrives after a SYNC but before that SYNC's drive state (here 0.2 ms after it, the
    state 0.5 ms) saw the older encoders: the loop's delay grew by a period and the tuned 20 ms reference
    model no longer fitted (0.37 s mean settle instead of 0.17 s). With the drives' latched demand in
    the state, the estimate is of the SYNC that passed, and the phase no longer matters."""
    from tse_fb.feedback import Gains
    gains = Gains.from_toml(REPO / "configs" / "gains_tuned_sim.toml")
    plan = Plan.from_toml(REPO / "experiments" / "short_jog.toml")

    def mean_settle(phase_s, demand=True):
        st = settles(run(plan, 100.0, 0, gains=gains, phase_s=phase_s, demand=demand))
        assert None not in st, st
        return sum(st) / len(st)

    just_before_state, after_state = mean_settle(5.2e-3), mean_settle(7e-3)   # + 5 ms latency
    assert just_before_state < 0.22 and after_state < 0.22, (just_before_state, after_state)
    assert mean_settle(5.2e-3, demand=False) > 1.4 * just_before_state
