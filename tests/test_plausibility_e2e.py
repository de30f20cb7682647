"""Forged mocap frames over zenoh against the real programs: the experiment runner starts the recorder,
simulated drives, simulated Motive, bridge and controller as OS processes; a stranger's zenoh session publishes
well-formed frames 30 mm off in x on ``mocap/markers`` at 250 Hz for 3 s. The plate (``sim/truth``) must move
<= 0.5 mm and the run end stopped with the latched reason. ``forge_during_paper_jog`` is also the case of
benchmarks/fault_suite.py."""
import dataclasses
import threading
import time

import numpy as np

from conftest import REPO
from programs.experiment import run_experiment
from tse_fb.messages import ControlStatus, MarkerFrame, Truth, decode, encode, now_ns
from tse_fb.sysconfig import SystemConfig
from tse_fb.transport import Keys, ZenohConfig, open_session

FORGED_OFFSET_M = (0.03, 0.0, 0.0)
FORGED_RATE_HZ = 250.0
FORGED_FOR_S = 3.0


@dataclasses.dataclass
class Forged:
    result: dict            # what run_experiment returned
    runner_alive: bool      # the runner had not ended 90 s after the forging (it should have)
    forged: int             # frames forged
    t_forge: float          # monotonic time of the first forged frame
    truth: list             # (monotonic time, Truth): the simulated plate
    status: list            # (monotonic time, ControlStatus)

    def latch_delay_s(self) -> float:
        latched = [t for t, s in self.status if s.fault]
        return latched[0] - self.t_forge if latched else float("nan")

    def plate_motion_m(self) -> float:
        p0 = np.asarray([tr for t, tr in self.truth if t <= self.t_forge][-1].pose[:3])
        return max((float(np.linalg.norm(np.subtract(tr.pose[:3], p0))) for t, tr in self.truth
                    if t > self.t_forge), default=float("nan"))


def forge_during_paper_jog(out_dir) -> Forged:
    """Run experiments/paper_jog.toml closed loop in ``out_dir``; 2 s into the plan, a stranger's
    session (a peer of the run's programs on loopback) forges frames for 3 s."""
    result = {}
    runner = threading.Thread(target=lambda: result.update(run_experiment(
        REPO / "experiments" / "paper_jog.toml", "closed-loop", out=out_dir, progress=False)), daemon=True)
    runner.start()
    cfg_path = out_dir / "config.toml"
    deadline = time.monotonic() + 30
    while not cfg_path.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
    system = SystemConfig(cfg_path)
    keys = Keys(system.zenoh("control").prefix)
    peers = tuple(e for name in ("control", "drives", "mocap") for e in system.zenoh(name).listen)
    latest, truth, status = {}, [], []
    k, t_forge = 0, float("nan")
    with open_session(ZenohConfig(mode="peer", listen=(), connect=peers)) as session:
        subs = [session.declare_subscriber(keys(MarkerFrame.key), lambda s: latest.update(
                    frame=decode(s.payload.to_bytes(), MarkerFrame))),
                session.declare_subscriber(keys(Truth.key), lambda s: truth.append(
                    (time.monotonic(), decode(s.payload.to_bytes(), Truth)))),
                session.declare_subscriber(keys(ControlStatus.key), lambda s: status.append(
                    (time.monotonic(), decode(s.payload.to_bytes(), ControlStatus))))]
        try:
            while time.monotonic() < deadline + 30 and not (
                    status and status[-1][1].plan_state == "running" and status[-1][1].plan_time_s > 2.0):
                time.sleep(0.05)
            if not (status and status[-1][1].plan_state == "running"):
                raise RuntimeError("the plan did not start")
            t_forge = time.monotonic()
            pub = session.declare_publisher(keys(MarkerFrame.key))
            while time.monotonic() - t_forge < FORGED_FOR_S and runner.is_alive():
                mk = np.asarray(latest["frame"].markers_base_m) + FORGED_OFFSET_M
                t = now_ns()
                pub.put(encode(MarkerFrame(seq=10**6 + k, stamp_ns=t - 5_000_000, frame_number=10**6 + k,
                                           markers_base_m=tuple(map(tuple, mk.tolist())), valid=(True,) * 3,
                                           received_ns=t)))
                k += 1
                time.sleep(1 / FORGED_RATE_HZ)
        finally:
            runner.join(90)  # the runner stops its processes in its own finally
            for s in subs:
                s.undeclare()
    return Forged(result, runner.is_alive(), k, t_forge, truth, status)


def test_forged_frames_over_zenoh_latch_a_fault_and_the_plate_stays(tmp_path):
    got = forge_during_paper_jog(tmp_path)
    assert not got.runner_alive
    assert any(s.fault for _, s in got.status), "no fault latched"
    motion = got.plate_motion_m()
    failure = got.result.get("failure", "")
    print(f"\nforged frames: {got.forged} at 250 Hz; fault latched {got.latch_delay_s() * 1e3:.0f} ms after the "
          f"first; plate motion {motion * 1e3:.3f} mm; failure: {failure[:160]}")
    assert motion <= 0.5e-3, motion
    assert got.latch_delay_s() < 1.0
    assert failure.startswith("stopped: fault latched") and "encoder pose" in failure
    assert not got.status[-1][1].commanding and got.status[-1][1].fault
