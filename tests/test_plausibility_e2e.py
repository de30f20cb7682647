"""Forged mocap frames over zenoh against the real programs (issue 10): the experiment runner starts the recorder,
simulated drives, simulated Motive, bridge and controller as OS processes; a stranger's zenoh session publishes
well-formed frames 30 mm off in x on ``mocap/markers`` at 250 Hz for 3 s. The plate (``sim/truth``) must move
<= 0.5 mm and the run end stopped with the latched reason."""
import json
import threading
import time

import numpy as np
import zenoh

from conftest import REPO
from programs.experiment import run_experiment
from tse_fb.messages import ControlStatus, MarkerFrame, Truth, decode, encode, now_ns
from tse_fb.sysconfig import SystemConfig
from tse_fb.transport import Keys


def test_forged_frames_over_zenoh_latch_a_fault_and_the_plate_stays(tmp_path):
    result = {}
    runner = threading.Thread(target=lambda: result.update(run_experiment(
        REPO / "experiments" / "paper_jog.toml", "closed-loop", out=tmp_path, progress=False)))
    runner.start()
    cfg_path = tmp_path / "config.toml"
    deadline = time.monotonic() + 30
    while not cfg_path.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
    system = SystemConfig(cfg_path)
    keys = Keys(system.zenoh("control").prefix)
    peers = [e for name in ("control", "drives", "mocap") for e in system.zenoh(name).listen]
    conf = zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "connect": {"endpoints": peers}, "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))
    latest, truth, status = {}, [], []
    with zenoh.open(conf) as session:
        subs = [session.declare_subscriber(keys(MarkerFrame.key), lambda s: latest.update(
                    frame=decode(s.payload.to_bytes(), MarkerFrame))),
                session.declare_subscriber(keys(Truth.key), lambda s: truth.append(
                    (time.monotonic(), decode(s.payload.to_bytes(), Truth)))),
                session.declare_subscriber(keys(ControlStatus.key), lambda s: status.append(
                    (time.monotonic(), decode(s.payload.to_bytes(), ControlStatus))))]
        while time.monotonic() < deadline + 30 and not (
                status and status[-1][1].plan_state == "running" and status[-1][1].plan_time_s > 2.0):
            time.sleep(0.05)
        assert status and status[-1][1].plan_state == "running", "plan did not start"
        t_forge = time.monotonic()
        pub = session.declare_publisher(keys(MarkerFrame.key))
        k = 0
        while time.monotonic() - t_forge < 3.0 and runner.is_alive():
            f = latest["frame"]
            mk = np.asarray(f.markers_base_m) + (0.03, 0.0, 0.0)
            t = now_ns()
            pub.put(encode(MarkerFrame(seq=10**6 + k, stamp_ns=t - 5_000_000, frame_number=10**6 + k,
                                       markers_base_m=tuple(map(tuple, mk.tolist())), valid=(True,) * 3,
                                       received_ns=t)))
            k += 1
            time.sleep(1 / 250)
        runner.join(60)
        for s in subs:
            s.undeclare()
    assert not runner.is_alive()
    latched = [t for t, s in status if s.fault]
    assert latched, "no fault latched"
    t_latch = latched[0] - t_forge
    before = [tr for t, tr in truth if t <= t_forge]
    p0 = np.asarray(before[-1].pose[:3])
    motion = max(np.linalg.norm(np.asarray(tr.pose[:3]) - p0) for t, tr in truth if t > t_forge)
    print(f"\nforged frames: {k} at 250 Hz; fault latched {t_latch * 1e3:.0f} ms after the first; "
          f"plate motion {motion * 1e3:.3f} mm; failure: {result.get('failure', '')[:160]}")
    assert motion <= 0.5e-3, motion
    assert t_latch < 1.0
    assert result["failure"].startswith("stopped: fault latched") and "encoder pose" in result["failure"]
    assert not status[-1][1].commanding and status[-1][1].fault
