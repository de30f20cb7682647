"""Shared test helpers: free loopback ports, the repo root for subprocesses."""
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


@pytest.fixture
def python():
    return sys.executable
