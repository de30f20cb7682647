"""SIGTERM of `tse-fb control` while messages flow: an orderly stop, no traceback (issue 10, item 7)."""
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests.conftest import REPO, free_port_block, subprocess_env
from tse_fb import kinematics
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.messages import DriveState, MarkerFrame, PoseEstimate, decode, now_ns
from tse_fb.sysconfig import SystemConfig, loopback_mesh, write_config
from tse_fb.transport import Keys, Publisher, open_session

SIM_TOML = REPO / "configs" / "sim.toml"


@pytest.mark.parametrize("plan", [None, "experiments/paper_jog.toml"])
def test_sigterm_while_messages_flow_gives_no_traceback(tmp_path, plan):
    data = loopback_mesh(SystemConfig(SIM_TOML).data, free_port_block(5))
    data["robot_file"] = str(REPO / "configs" / "robot_reference.toml")
    cfg_path = write_config(data, tmp_path / "sys.toml")
    q = tuple(kinematics.inverse(np.asarray(CENTRE_POSE), Geometry.reference()).tolist())
    drives = open_session(SystemConfig(cfg_path).zenoh("drives"))     # the test plays the drive process
    keys = Keys("tse/tse1")
    pub = Publisher(drives, keys, DriveState)
    seen = []
    sub = drives.declare_subscriber(keys(PoseEstimate.key), lambda s: seen.append(decode(s.payload.to_bytes(),
                                                                                          PoseEstimate)))
    stop = threading.Event()

    def feed():
        seq = 0
        while not stop.is_set():
            seq += 1
            try:
                pub.put(DriveState(seq=seq, stamp_ns=now_ns(), q_m=q, qdot_m_s=(0.0,) * 6,
                                   cia402_state=("operation enabled",) * 6, fault_codes=(0,) * 6, enabled=True))
            except Exception:  # noqa: BLE001 - the test's own session closing
                return
            time.sleep(0.0005)

    cmd = [sys.executable, "-m", "tse_fb", "control", str(cfg_path)]
    if plan:
        cmd += ["--plan", str(REPO / plan)]
    errs = []
    feeder = threading.Thread(target=feed, daemon=True)
    feeder.start()
    try:
        for _ in range(3):      # the race needs callbacks in flight at the signal: try a few times
            p = subprocess.Popen(cmd, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
            n = len(seen)
            end = time.monotonic() + 20.0
            while len(seen) < n + 200 and time.monotonic() < end and p.poll() is None:
                time.sleep(0.02)
            assert len(seen) >= n + 200, "the controller never answered the drive states"
            p.send_signal(signal.SIGTERM)
            out, err = p.communicate(timeout=15)
            errs.append(err)
            assert p.returncode == 0, err
    finally:
        stop.set()
        feeder.join()
        sub.undeclare()
        drives.close()
    for err in errs:
        assert "Traceback" not in err and "ZError" not in err, err
        assert "control: stopped;" in err


def test_a_callback_still_running_at_shutdown_publishes_into_nothing(tmp_path, capfd, caplog, monkeypatch):
    """Deterministic: a drive-state callback is still computing when ``stop`` is set and the session
    closes; its estimate and status are dropped, nothing raises."""
    from programs import controller as control
    data = loopback_mesh(SystemConfig(SIM_TOML).data, free_port_block(5))
    data["robot_file"] = str(REPO / "configs" / "robot_reference.toml")
    config = SystemConfig(write_config(data, tmp_path / "sys.toml"))
    geom, cfg, gains, plan = control.load(config, None, None, None)
    ctl = control.Controller(geom, cfg, gains, plan)
    stop = threading.Event()
    done = threading.Event()
    original = ctl.on_drive_state
    results = []

    def slow(msg):
        stop.set()                      # the signal arrives while this callback runs
        time.sleep(0.5)                 # meanwhile run() undeclares and closes the session
        try:
            result = original(msg)
            results.append(result is not None)
            return result
        finally:
            done.set()
    ctl.on_drive_state = slow
    escaped = []      # zenoh hands an exception raised in a callback to sys.unraisablehook (a traceback)
    monkeypatch.setattr(sys, "unraisablehook", lambda u: escaped.append(f"{type(u.exc_value).__name__}: {u.exc_value}"))
    monkeypatch.setattr(threading, "excepthook", lambda a: escaped.append(f"{a.exc_type.__name__}: {a.exc_value}"))
    runner = threading.Thread(target=control.run, args=(config, ctl, stop))
    runner.start()
    q = tuple(kinematics.inverse(np.asarray(CENTRE_POSE), Geometry.reference()).tolist())
    drives = open_session(config.zenoh("drives"))
    try:
        pub = Publisher(drives, Keys("tse/tse1"), DriveState)
        end = time.monotonic() + 10.0
        seq = 0
        while not stop.is_set() and time.monotonic() < end:
            seq += 1
            pub.put(DriveState(seq=seq, stamp_ns=now_ns(), q_m=q, qdot_m_s=(0.0,) * 6,
                               cia402_state=("operation enabled",) * 6, fault_codes=(0,) * 6, enabled=True))
            time.sleep(0.01)
        runner.join(timeout=10.0)
        assert done.wait(5.0)
        time.sleep(0.2)
    finally:
        drives.close()
    err = capfd.readouterr().err + "".join(f"{r.getMessage()} {r.exc_text or ''} {r.exc_info}\n"
                                            for r in caplog.records)
    assert not runner.is_alive()
    assert not escaped, escaped
    assert results == [True], results          # it did publish an estimate and a status
    assert "Traceback" not in err and "ZError" not in err and "closed" not in err.lower(), err


def test_publisher_put_after_close_is_ignored(tmp_path):
    data = loopback_mesh(SystemConfig(SIM_TOML).data, free_port_block(5))
    session = open_session(SystemConfig(write_config(data, tmp_path / "sys.toml")).zenoh("control"))
    try:
        pub = Publisher(session, Keys("tse/tse1"), MarkerFrame)
        pub.close()
        pub.close()                                      # idempotent
        msg = MarkerFrame(seq=1, stamp_ns=now_ns(), frame_number=1, markers_base_m=((0.0,) * 3,) * 3,
                          valid=(True,) * 3, latency_s=0.0, missing_frames=0, source="test")
        assert pub.put(msg).seq == 1
    finally:
        session.close()
    assert pub.put(msg).seq == 1                         # after the session too
