"""The feedback law: convergence on a plant with a gain error and a delay; rate limits; gains file."""
import numpy as np
import pytest

from tse_fb import kinematics
from tse_fb.config import ConfigError
from tse_fb.feedback import OPEN_LOOP_GAINS, FeedbackLaw, Gains
from tse_fb.geometry import CENTRE_POSE, Geometry
from conftest import jog_long_scissors


def _simulate(gains, delay_cycles=3, steps=150, dt=0.01, jog=(0.00635, 0.0, 0.0)):
    """Nominal-model controller on a 'true' robot whose scissors are 2 % longer, seeing the pose late:
    the position error to the goal after each cycle, and the law."""
    poses, goal, law = jog_long_scissors(gains, delay_cycles, steps, dt, jog)
    return np.linalg.norm(poses[:, :3] - goal[:3], axis=1), law


def test_closed_loop_removes_the_model_error():
    err, _ = _simulate(Gains(kp=(8.0,) * 6))
    assert err[-1] < 1e-6  # 1 micrometre after 1.5 s
    assert err.max() < 0.0067  # no wild overshoot


def test_open_loop_keeps_the_model_error():
    err, _ = _simulate(OPEN_LOOP_GAINS)
    # same jog, no feedback: the longer scissors scale the motion; the error stays
    assert err[-1] > 2e-5
    assert abs(err[-1] - err[-20]) < 1e-9


def test_integral_term_and_antiwindup():
    gains = Gains(kp=(8.0,) * 6, ki=(10.0,) * 6, integral_limit=(1e-4,) * 6)
    err, law = _simulate(gains, steps=400)
    assert err[-1] < 1e-6
    assert np.all(np.abs(law.integral) <= 1e-4 + 1e-15)


def test_too_much_delay_for_the_gain_diverges():
    """The check can fail: a gain far beyond what a 10-cycle delay allows does not converge."""
    try:
        err, _ = _simulate(Gains(kp=(150.0,) * 6, max_slide_speed_m_s=1.0), delay_cycles=10, steps=120)
    except kinematics.WorkspaceError:
        return  # it oscillated out of the slide travel
    assert err[-1] > 1e-3


def test_rate_limit_caps_each_slide_step():
    gains = Gains(kp=(8.0,) * 6, max_slide_speed_m_s=0.001, ref_speed_m_s=1.0)
    nominal = Geometry.reference()
    law = FeedbackLaw(nominal, gains)
    q0 = kinematics.inverse(np.array(CENTRE_POSE), nominal)
    law.reset(q0, np.array(CENTRE_POSE))
    q1, _ = law.step(np.array(CENTRE_POSE) + [0.01, 0, 0, 0, 0, 0], np.array(CENTRE_POSE), 0.01)
    assert np.max(np.abs(q1 - q0)) == pytest.approx(0.001 * 0.01)
    assert law.rate_limited == 1


def test_gains_file_round_trip_and_errors(tmp_path):
    g = Gains(kp=(20.0, 21.0, 22.0, 5.0, 5.0, 5.0), ki=(1.0,) * 6, note="tuned")
    path = tmp_path / "gains.toml"
    g.to_toml(path)
    assert Gains.from_toml(path) == g
    path.write_text(path.read_text().replace("kp = [20.0", "kp = [-20.0"))
    with pytest.raises(ConfigError, match=r"gains\.kp = \[-20\.0, .* must have no negative entry"):
        Gains.from_toml(path)
    path.write_text("[gainz]\n")
    with pytest.raises(ConfigError, match=r"no \[gains\] table"):
        Gains.from_toml(path)
