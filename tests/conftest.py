"""Shared test helpers: free loopback ports, the repo root for subprocesses, a jog through the law."""
import collections
import dataclasses
import os
import sys
from pathlib import Path

import pytest

from tse_fb.sysconfig import free_port, free_port_block  # noqa: F401  (re-exported for tests)

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"


def subprocess_env() -> dict:
    """Environment for a child `python -m tse_fb ...` that imports this checkout."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def loopback_sessions(n: int, prefix: str = "tse/tse1", attempts: int = 3) -> list:
    """``n`` zenoh peers in this process on free 127.0.0.1 ports, each connected to those before it,
    scouting off. A port that another process takes between its choice and the bind is chosen again."""
    from tse_fb.config import ConfigError
    from tse_fb.transport import loopback_config, open_session
    for attempt in range(attempts):
        base = free_port_block(n)
        sessions = []
        try:
            for i in range(n):
                sessions.append(open_session(loopback_config(base + i, tuple(range(base, base + i)), prefix=prefix)))
            return sessions
        except ConfigError as exc:
            for s in reversed(sessions):
                s.close()
            if "Address already in use" not in str(exc) or attempt == attempts - 1:
                raise
    raise AssertionError("unreachable")


@pytest.fixture
def python():
    return sys.executable


def jog_long_scissors(gains, delay_cycles=3, steps=150, dt=0.01, jog=(0.00635, 0.0, 0.0)):
    """The real FeedbackLaw with the nominal model on a 'true' robot whose scissors are 2 % longer,
    seeing the pose ``delay_cycles`` late, jogging ``jog`` (m) from the centre pose.

    Returns (true poses after each cycle (steps, 6), the goal pose (6,), the law)."""
    import numpy as np
    from tse_fb import kinematics
    from tse_fb.feedback import FeedbackLaw, ramp_towards
    from tse_fb.geometry import CENTRE_POSE, Geometry
    nominal = Geometry.reference()
    true = dataclasses.replace(nominal, L=nominal.L * 1.02, l0=nominal.l0 * 1.02)
    q = kinematics.inverse(np.array(CENTRE_POSE), nominal)
    p_true = kinematics.forward(q, true)
    law = FeedbackLaw(nominal, gains)
    law.reset(q, p_true)
    goal = p_true + np.r_[jog, 0, 0, 0]
    p_ref = p_true.copy()
    seen = collections.deque([p_true.copy()] * (delay_cycles + 1), maxlen=delay_cycles + 1)
    poses = []
    for _ in range(steps):
        p_ref = ramp_towards(p_ref, goal, dt, gains)
        q, _ = law.step(p_ref, seen[0], dt)
        p_true = kinematics.forward(q, true, guess=p_true)
        seen.append(p_true.copy())
        poses.append(p_true)
    return np.array(poses), goal, law
