"""tse_fb.runtime.realtime_priority: which threads get SCHED_FIFO (in a child process, so the test's stays normal)."""
import json
import subprocess
import sys

import pytest

from tests.conftest import subprocess_env

CHILD = r"""
import json, os, threading
from tse_fb.runtime import realtime_priority

def policy(tid):
    return os.sched_getscheduler(tid) == os.SCHED_FIFO

def tid_of(box, ready):
    box.append(threading.get_native_id()); ready.set(); threading.Event().wait(0.5)

def started():
    box, ready = [], threading.Event()
    t = threading.Thread(target=tid_of, args=(box, ready)); t.start(); ready.wait()   # no spinning at SCHED_FIFO
    return t, box[0]

logs = []
t1, before = started()
mode = os.environ["MODE"]
granted = realtime_priority(1, whole_process=(mode == "process"), log=logs.append)
t2, after = started()
print(json.dumps(dict(granted=granted, logs=logs, main=policy(0), before=policy(before), after=policy(after))))
t1.join(); t2.join()
"""


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_realtime_priority_reaches_the_threads_it_says(mode):
    env = dict(subprocess_env(), MODE=mode)
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    if r["granted"]:
        assert r["logs"] == []
        assert r["main"] and r["after"]                  # the caller, and threads it starts later
        assert r["before"] == (mode == "process")        # an existing thread only with whole_process
    else:                                                # no privilege: one line naming the setting, all normal
        assert len(r["logs"]) == 1 and "realtime_priority = 1 not granted" in r["logs"][0]
        assert not (r["main"] or r["before"] or r["after"])


def test_priority_zero_is_off():
    from tse_fb.runtime import realtime_priority
    logs = []
    assert realtime_priority(0, log=logs.append) is False and logs == []
