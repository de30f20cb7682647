"""The fault suite of issue 10: every fault case of the issue against the real code, one table.

Each case runs the real programs (the drive process with simulated drives, the controller, the
mocap bridge, the recorder, the experiment runner's processes) over loopback zenoh, or the real
module where the case is about one, and measures what the issue's targets are about: time to stop,
plate motion, counts, the refusal text. Targets (issue 10, "Build" 8): forged frames or a second
controller move the plate <= 0.5 mm and the robot ends stopped with a latched reason (for a second
controller: its claim refused and reported, the first keeps the drives); no single message can stop
the controller from recovering; an estop of any payload stops within one SYNC period plus 5 ms.
The smaller items have the bounds of their tests.

Usage::

    python benchmarks/fault_suite.py [--quick] [--markdown]

``--quick`` skips the slow cases (the whole experiment, kill -9 of processes, SIGTERM tries).
Loopback only; every process and thread started is stopped in a ``finally``. Exit 1 if a case
fails its target.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import json
import random
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import uuid
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests"), str(REPO / "benchmarks")]

from bridges import cia402  # noqa: E402
from bridges import natnet as nn  # noqa: E402
from bridges.cia402 import State  # noqa: E402
from bridges.drive_process import DriveProcess  # noqa: E402
from bridges.sim_drive import ServoParams, SimDriveBus  # noqa: E402
from tse_fb import messages as m  # noqa: E402
from tse_fb.messages import ControlStatus, DriveState, MarkerFrame, PoseEstimate, Truth, decode, encode, now_ns  # noqa: E402
from tse_fb.sysconfig import SystemConfig, loopback_mesh, write_config  # noqa: E402
from tse_fb.transport import Keys, Publisher, loopback_config, open_session  # noqa: E402

from conftest import free_port_block, subprocess_env  # noqa: E402
from test_drives import GEOM, PERIOD, Q0, Peer, hold, process_config  # noqa: E402

ESTOP_BOUND_S = PERIOD + 0.005   # one SYNC period plus 5 ms
PLATE_BOUND_M = 0.5e-3


class Row:
    def __init__(self, case: str, target: str, measured: str, ok: bool, seconds: float = 0.0):
        self.case, self.target, self.measured, self.ok, self.seconds = case, target, measured, ok, seconds


CASES: list[tuple[str, bool, object]] = []  # (group, slow, function returning [Row])


def case(slow: bool = False):
    def register(fn):
        CASES.append((fn.__name__, slow, fn))
        return fn
    return register


# --- the drive process in a thread, a peer on its zenoh network --------------------------------------
@contextlib.contextmanager
def drive_process(tmp: Path):
    system = SystemConfig(process_config(tmp))
    stop = threading.Event()
    proc = DriveProcess(system, sim=True, stop_event=stop)
    thread = threading.Thread(target=proc.run, daemon=True)
    thread.start()
    try:
        if not proc.ready.wait(15):
            raise RuntimeError("drive process did not start")
        zcfg = system.zenoh("control")
        with open_session(zcfg) as session:
            peer = Peer(session, Keys(zcfg.prefix))
            try:
                peer.wait(lambda s: s.enabled, timeout=10)
                yield proc, peer
            finally:
                for sub in peer.subs:
                    sub.undeclare()
    finally:
        stop.set()
        thread.join(10)


def plate_motion(truth: list[Truth], p0) -> float:
    return max((float(np.linalg.norm(np.subtract(t.pose[:3], p0))) for t in truth), default=float("nan"))


def clip(text: str, n: int = 90) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= n else text[:n - 3] + "..."


# --- forged frames ---------------------------------------------------------------------------------
@case()
def forged_frames_loopsim(tmp):
    from test_plausibility import FORGE_S, FORGE_START_S, HOLD, RELEASE_S
    from programs.loopsim import T0_NS, run
    s = run(HOLD, 100.0, 3, forge=(FORGE_START_S, FORGE_S, 250.0, (0.03, 0.0, 0.0)), release_at_s=RELEASE_S,
            keep_log=True)
    log, ctl = s["log"], s["controller"]
    t_truth = np.array([(x.stamp_ns - T0_NS) * 1e-9 for x in log["sim/truth"]])
    p_truth = np.array([x.pose for x in log["sim/truth"]])
    before = p_truth[np.searchsorted(t_truth, FORGE_START_S)]
    during = (t_truth >= FORGE_START_S) & (t_truth <= RELEASE_S)
    motion = float(np.linalg.norm(p_truth[during, :3] - before[:3], axis=1).max())
    st = log["control/status"]
    faulted = [((x.stamp_ns - T0_NS) * 1e-9, x) for x in st if x.fault]
    t_latch = faulted[0][0] - FORGE_START_S if faulted else float("nan")
    held = all(not x.commanding for t, x in faulted if t < RELEASE_S)
    final_err = float(np.linalg.norm(p_truth[-1, :3] - np.asarray(HOLD.start_pose)[:3]))
    ok = motion <= PLATE_BOUND_M and bool(faulted) and held and ctl.filter.counters.resets == 0
    return [Row("forged frames 30 mm off, 250 Hz x 3 s (controller + simulated loop)",
                "plate <= 0.5 mm, fault latched, never re-based",
                f"plate {motion * 1e3:.3f} mm; latched {t_latch * 1e3:.0f} ms after the first "
                f"({clip(faulted[0][1].fault, 60) if faulted else 'none'}); "
                f"{ctl.filter.counters.frames_implausible} refused, 0 re-locks = {ctl.filter.counters.resets == 0}; "
                f"after the release {final_err * 1e3:.3f} mm from target", ok)]


@case(slow=True)
def forged_frames_over_zenoh(tmp):
    """As tests/test_plausibility_e2e.py: the experiment runner's processes, a stranger's session forging."""
    import zenoh
    from programs.experiment import run_experiment
    result = {}
    runner = threading.Thread(target=lambda: result.update(run_experiment(
        REPO / "experiments" / "paper_jog.toml", "closed-loop", out=tmp, progress=False)), daemon=True)
    runner.start()
    cfg_path = tmp / "config.toml"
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
    k = 0
    with zenoh.open(conf) as session:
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
            while time.monotonic() - t_forge < 3.0 and runner.is_alive():
                mk = np.asarray(latest["frame"].markers_base_m) + (0.03, 0.0, 0.0)
                t = now_ns()
                pub.put(encode(MarkerFrame(seq=10**6 + k, stamp_ns=t - 5_000_000, frame_number=10**6 + k,
                                           markers_base_m=tuple(map(tuple, mk.tolist())), valid=(True,) * 3,
                                           received_ns=t)))
                k += 1
                time.sleep(1 / 250)
        finally:
            runner.join(90)  # the runner stops its processes in its own finally
            for s in subs:
                s.undeclare()
    latched = [t for t, s in status if s.fault]
    t_latch = latched[0] - t_forge if latched else float("nan")
    p0 = np.asarray([tr for t, tr in truth if t <= t_forge][-1].pose[:3])
    motion = plate_motion([tr for t, tr in truth if t > t_forge], p0)
    failure = result.get("failure", "")
    ok = (not runner.is_alive() and motion <= PLATE_BOUND_M and bool(latched)
          and failure.startswith("stopped: fault latched") and not status[-1][1].commanding)
    return [Row("forged frames over zenoh on mocap/markers, 30 mm off, 250 Hz x 3 s (drives + controller + "
                "motive-sim + bridge + recorder processes)",
                "plate <= 0.5 mm, ends stopped with a latched reason",
                f"{k} forged; plate {motion * 1e3:.3f} mm; latched {t_latch * 1e3:.0f} ms after the first; "
                f"run ended '{clip(failure, 70)}'", ok)]


@case()
def forged_natnet_other_port(tmp):
    from test_natnet_source import Running, ScriptedMotive, frame
    motive = ScriptedMotive()
    r = Running(motive)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        r.wait(lambda: r.source.info is not None)
        target = r.source.local_address
        stranger.bind(("127.0.0.1", 0))
        n_forged = 750  # 250 Hz for 3 s, from Motive's address, another port, interleaved with genuine ones
        for k in range(n_forged):
            stranger.sendto(frame(100_000 + k), target)
            if k % 3 == 0:
                motive.data.sendto(frame(1 + k // 3), target)
            time.sleep(0.0005)
        r.wait(lambda: r.source.counts["wrong source"] >= n_forged, timeout=10)
        time.sleep(0.1)
    finally:
        stranger.close()
        r.close()
        motive.close()
    taken = [f.frame_number for f in r.frames if f.frame_number >= 100_000]
    genuine = [f.frame_number for f in r.frames if f.frame_number < 100_000]
    ok = not taken and r.source.counts["wrong source"] == n_forged and genuine
    return [Row("forged NatNet datagrams from Motive's address, another port (750 in 0.4 s)",
                "none taken, counted by source",
                f"forged taken {len(taken)}, refused 'wrong source' {r.source.counts['wrong source']}; "
                f"genuine published {len(genuine)}", bool(ok))]


# --- one command source ---------------------------------------------------------------------------
JERK = np.array([1, -1, 1, -1, 1, -1]) * 0.4e-3


def second_peer(proc):
    drives_port = int(proc.zenoh_cfg.listen[0].rsplit(":", 1)[1])
    session = open_session(loopback_config(free_port_block(1), (drives_port,), prefix=proc.keys.prefix))
    peer = Peer(session, proc.keys)
    peer.wait(lambda s: True)
    return session, peer


@case()
def second_controller(tmp):
    rows = []
    with drive_process(tmp) as (proc, a):
        hold(a, Q0, 0.1)
        t_a = threading.Thread(target=hold, args=(a, Q0, 2.0), daemon=True)
        t_a.start()
        session, b = second_peer(proc)
        try:
            plate0 = np.asarray(a.truth[-1].pose[:3])
            n_truth = len(a.truth)
            end, k = time.monotonic() + 1.0, 0
            while time.monotonic() < end:  # b throws the slides +-0.4 mm every cycle
                k += 1
                b.command(Q0 + JERK * (1 if k % 2 else -1))
                time.sleep(PERIOD)
            t_a.join()
            s = a.wait(lambda s: s.claim_refusals >= k - 2)
            motion = plate_motion(a.truth[n_truth:], plate0)
            qs = np.array([x.q_m for x in a.states[-100:]])
            reversals = int(np.sum(np.diff(np.sign(np.diff(qs[:, 0]))) != 0)) if len(qs) > 2 else 0
            reported = f"claim {b.claim_id}) refused: the drives are claimed by 'test'" in s.last_refusal
            ok = motion <= PLATE_BOUND_M and reported and s.claim_id == a.claim_id and s.enabled
            rows.append(Row("a second controller throwing the slides +-0.4 mm per cycle for 1 s (drive process)",
                            "plate <= 0.5 mm; second claim refused and reported in drives/state",
                            f"plate {motion * 1e3:.4f} mm, {reversals} reversals; {s.claim_refusals} of {k} "
                            f"refused; drives/state: '{clip(s.last_refusal, 60)}'", ok))
            # a stranger stamping 90 ms ahead every cycle, beside the genuine claimant
            obeyed0, refused0 = a.states[-1].last_command_seq, a.states[-1].refused_commands
            n = 200
            for _ in range(n):
                b.command(Q0 + JERK, stamp_ns=now_ns() + 90_000_000)
                a.command(Q0)
                time.sleep(PERIOD)
            s = a.wait(lambda s: s.last_command_seq == a.seq)
            obeyed = s.last_command_seq - obeyed0
            refused = s.refused_commands - refused0
            dq = float(np.abs(np.subtract(s.q_m, Q0)).max())
            ok = obeyed >= n - 1 and refused >= n and dq < 5e-6
            rows.append(Row("a stranger's commands stamped 90 ms ahead, 200 cycles, beside the genuine ones",
                            "stranger's refused, genuine obeyed",
                            f"genuine obeyed {obeyed}/{n}, refused {refused} (stranger's {n}); slides off by "
                            f"{dq * 1e6:.2f} um; '{clip(s.last_refusal, 50)}'", ok))
        finally:
            session.close()
    return rows


@case()
def controller_defers_to_another_claim(tmp):
    from programs.controller import ControlConfig, Controller
    from test_controller import NOMINAL, PLAN, LoopSim
    from tse_fb.feedback import Gains
    c = Controller(NOMINAL, ControlConfig(mode="closed-loop", ready_frames=5), Gains(), PLAN)
    sim = LoopSim(c)
    sim.run(0.5)
    real_state = sim.state
    other = "0123456789abcdef"
    sim.state = lambda: m.DriveState(**{**{f: getattr(real_state(), f) for f in real_state().__struct_fields__},
                                        "claim_id": other, "claimed_by": "controller"})
    seq = c.seq
    sim.run(0.3)
    st = sim.statuses[-1]
    ok = not st.commanding and c.seq == seq and "drives claimed by 'controller'" in st.reason
    return [Row("a second controller's claim seen by the controller (drives/state names another claimant)",
                "not commanding, says why in control/status",
                f"commands sent meanwhile {c.seq - seq}; status: '{clip(st.reason, 70)}'", ok)]


# --- one absurd value -----------------------------------------------------------------------------
def recovers(c, sim) -> tuple[bool, str]:
    n = len(sim.statuses)
    sim.run(1.0)
    est = c.filter.estimate(sim.t)
    after = sim.statuses[n + 5:]
    frac = sum(st.commanding for st in after) / max(1, len(after))
    tracebacks = c.refusals.counts.get("drive state failed", 0) + c.refusals.counts.get("mocap frame failed", 0)
    ok = (np.isfinite(est.pose).all() and np.isfinite(est.cov_pose).all() and est.status == "ok"
          and frac == 1.0 and tracebacks == 0)
    return ok, f"1 s later: estimate {est.status}, commanding {frac * 100:.0f} %, handler failures {tracebacks}"


@case()
def absurd_values(tmp):
    from test_plausibility import held_loop
    rows = []
    c, sim = held_loop()
    fr = sim.frame()
    bad = ((1.797e308, fr.markers_base_m[0][1], fr.markers_base_m[0][2]),) + fr.markers_base_m[1:]
    c.on_markers(m.MarkerFrame(seq=0, stamp_ns=sim.t + 1, frame_number=0, markers_base_m=bad, valid=(True,) * 3),
                 now=sim.t + 2)
    refused = c.filter.counters.refusals.get("marker out of workspace", 0) == 1
    text = c.filter.last_refusal
    ok, after = recovers(c, sim)
    rows.append(Row("a marker coordinate of 1.797e308", "refused by name; the controller recovers",
                    f"'{clip(text, 60)}'; {after}", refused and ok))
    for what, name in (("a slide of -1e300", "drive state out of travel"),
                       ("a drive-state stamp of 2^63", "drive state stamp out of range"),
                       ("a drive state stamped 30 s ahead", "drive state stamp outside the clock window")):
        c, sim = held_loop()
        st = sim.state()
        fields = {f: getattr(st, f) for f in st.__struct_fields__}
        if "slide" in what:
            fields.update(q_m=(-1e300,) + st.q_m[1:], stamp_ns=sim.t + 1)
        elif "2^63" in what:
            fields.update(stamp_ns=2 ** 63)
        else:
            fields.update(stamp_ns=sim.t + 30 * 10**9)
        c.on_drive_state(m.DriveState(**fields), now=sim.t + 2)
        refused = c.filter.counters.refusals.get(name, 0) == 1
        text = c.filter.last_refusal
        ok, after = recovers(c, sim)
        rows.append(Row(what, "refused by name; the controller recovers", f"'{clip(text, 60)}'; {after}",
                        refused and ok))
    return rows


# --- a fail-safe estop ------------------------------------------------------------------------------
@case()
def estop_any_payload(tmp, repeats=3):
    """Each payload ``repeats`` times, each in a fresh drive process (an estop latches); the worst time
    from the put to the last drive's quick-stop RPDO, and when the payload reached the estop callback."""
    from test_estop_failsafe import stop_after
    rows = []
    big = ('{"seq": 1, "stamp_ns": %d, "sender": "x", "reason": "%s"}' % (now_ns(), "r" * 1_000_000)).encode()
    for label, payload in (("garbage", b"garbage"), ('{"reason": "operator"}', b'{"reason": "operator"}'),
                           ("with a 1 MB reason", big)):
        stops, delivered, extra, good = [], [], "", True
        for k in range(repeats):
            folder = tmp / uuid.uuid4().hex
            folder.mkdir()
            with drive_process(folder) as (proc, peer):
                seen = []
                refuse = proc.refusals.refuse

                def timed(kind, text, refuse=refuse, seen=seen):  # when the estop callback got the payload
                    if kind == "malformed estop" and not seen:
                        seen.append(time.time())
                    return refuse(kind, text)
                proc.refusals.refuse = timed
                after_s, s = stop_after(proc, peer, payload)
                stops.append(after_s)
                if seen and proc.quick_stop_ns:  # the stop less the callback -> RPDO part: zenoh's delivery
                    delivered.append(after_s - (proc.quick_stop_ns * 1e-9 - seen[0]))
                good &= not s.enabled and s.stop_reason.startswith("malformed estop")
                reason = s.stop_reason
                if payload is big and k == repeats - 1:  # 100 Hz of them for 1 s: the SYNC keeps its period
                    n_sync = len(proc.sync_ns)
                    end = time.monotonic() + 1.0
                    while time.monotonic() < end:
                        peer.session.put(peer.keys.estop, big)
                        time.sleep(PERIOD)
                    time.sleep(0.05)
                    periods = np.diff(np.asarray(proc.sync_ns[n_sync:], dtype=np.int64)) * 1e-9
                    p99 = float(np.percentile(np.abs(periods - PERIOD), 99))
                    last = peer.states[-1]
                    longest = max(len(last.stop_reason), len(last.last_refusal))
                    extra = f"; 100 Hz x 1 s: SYNC period error p99 {p99 * 1e3:.2f} ms, longest text {longest} chars"
                    good &= p99 < 0.010 and longest <= m.TEXT_MAX
        a = np.asarray(stops) * 1e3
        ok = good and a.max() <= ESTOP_BOUND_S * 1e3
        rows.append(Row(f"estop payload {label} ({repeats} runs)", "stops within one SYNC + 5 ms = 15 ms",
                        f"quick-stop RPDOs {a.min():.2f} / {np.median(a):.2f} / {a.max():.2f} ms (min/median/max) "
                        f"after the put (delivered to the callback after {max(delivered, default=float('nan')) * 1e3:.2f} ms "
                        f"at worst); '{clip(reason, 45)}'" + extra, ok))
    return rows


# --- bounded and strict messages over zenoh into the drive process ----------------------------------
@case()
def strict_commands(tmp):
    from test_messages import _command_json
    rows = []
    with drive_process(tmp) as (proc, peer):
        hold(peer, Q0, 0.05)
        for label, raw, want in (
                ("an unknown field", json.dumps(_command_json(colour="red")), "unknown field `colour`"),
                ("a duplicate key", json.dumps(_command_json()).replace('"seq": 1,', '"seq": 1, "seq": 2,'),
                 "key 'seq' given twice"),
                ("seq = 1e30", json.dumps(_command_json(seq=10 ** 30)), "DriveCommand.seq = 1000000000000"),
                ("a NaN", json.dumps(_command_json(q_target_m=[0.03, float("nan")] + [0.03] * 4)),
                 "q_target_m[1] = nan is not finite")):
            n0 = peer.states[-1].refused_commands
            peer.raw(raw.encode())
            try:
                s = peer.wait(lambda s: want in s.last_refusal)
                ok, text = s.refused_commands == n0 + 1, s.last_refusal
            except AssertionError:
                ok, text = False, peer.states[-1].last_refusal
            rows.append(Row(f"a command with {label}", "refused naming the field and value",
                            f"'{clip(text, 80)}'", ok))
    return rows


# --- heartbeats -------------------------------------------------------------------------------------
@case(slow=True)
def kill_drive_process(tmp):
    from test_heartbeat import MASTER_HB_S, QUICK_STOP_DONE_S, kill_master_and_time_quick_stop
    t = kill_master_and_time_quick_stop(tmp)
    return [Row("kill -9 of the drive process (sim-drives on a shared CAN bus, heartbeat consumer 0x1016)",
                f"drives quick-stop on their own within {QUICK_STOP_DONE_S * 1e3:.0f} ms "
                f"(3 x master_heartbeat_s {MASTER_HB_S:g} + ramp)",
                f"all six quick-stopped and standing {t * 1e3:.1f} ms after the kill", t <= QUICK_STOP_DONE_S)]


# --- logs -------------------------------------------------------------------------------------------
@case(slow=True)
def kill_recorder(tmp):
    from mcap.reader import make_reader
    from test_log_recover import _library_messages, _payload
    from tse_fb.log_reader import iter_log
    data = loopback_mesh(SystemConfig(REPO / "configs" / "sim.toml").data, free_port_block(2), ("recorder", "test"))
    cfg_path = write_config(data, tmp / "config.toml")
    cfg = SystemConfig(cfg_path)
    raw, fixed = tmp / "killed.mcap", tmp / "fixed.mcap"
    topics = ("mocap/markers", "drives/state", "estimate", "control/status")
    sent = {t: 0 for t in topics}
    with open(tmp / "recorder.log", "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "tse_fb", "record", str(cfg_path), "--out", str(raw)],
                                stdout=err, stderr=subprocess.STDOUT, env=subprocess_env())
        try:
            keys = Keys(cfg.zenoh("test").prefix)
            with open_session(cfg.zenoh("test")) as session:
                pubs = {t: session.declare_publisher(keys(t)) for t in topics}
                t0, kill_at = time.monotonic(), None
                while True:
                    for t in topics:
                        pubs[t].put(_payload(t, sent[t]))
                        sent[t] += 1
                    now = time.monotonic()
                    if kill_at is None and raw.exists() and any(True for _ in iter_log(raw)):
                        kill_at = now + 1.0
                    if kill_at is None and now - t0 > 30:
                        raise RuntimeError("the recorder recorded nothing in 30 s")
                    if kill_at is not None and now >= kill_at:
                        proc.send_signal(signal.SIGKILL)
                        break
                    time.sleep(0.005)
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    try:
        got = _library_messages(raw)
        read = f"make_reader read {len(got)} of {sum(sent.values())} published"
    except Exception as exc:  # noqa: BLE001 - the measured outcome
        got, read = [], f"make_reader raised {type(exc).__name__}"
    res = subprocess.run([sys.executable, "-m", "tse_fb", "record", "--recover", str(raw), "--out", str(fixed)],
                         capture_output=True, text=True, env=subprocess_env(), timeout=60)
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    n_fixed = summary.statistics.message_count if summary is not None else 0
    ok = bool(got) and res.returncode == 0 and n_fixed == len(got)
    return [Row("kill -9 of the recorder, then mcap's make_reader(f).iter_messages()",
                "the file reads; --recover writes a summary",
                f"{read}; record --recover: exit {res.returncode}, summary of {n_fixed} messages", ok)]


@case()
def concurrent_log_lines(tmp):
    import re
    from test_logs import SlowStream
    from tse_fb.logs import logger
    stream = SlowStream()
    saved, sys.stderr = sys.stderr, stream
    try:
        logs = [logger("mocap"), logger("control")]
        threads = [threading.Thread(target=lambda k=k: [logs[k](f"thread {k} line {i} " + "x" * 40)
                                                        for i in range(300)]) for k in (0, 1)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.stderr = saved
    lines = "".join(stream.parts).splitlines()
    pattern = re.compile(r"^(mocap: thread 0|control: thread 1) line \d+ x{40}$")
    broken = sum(not pattern.match(x) for x in lines)
    return [Row("log lines from two threads at once (300 each, a stream yielding in every write)",
                "every line whole", f"{len(lines)} lines, {broken} broken", len(lines) == 600 and broken == 0)]


# --- CiA 402 ----------------------------------------------------------------------------------------
@case()
def cia402_exact(tmp):
    import test_cia402 as t4
    rows = []
    ends = []
    all_ok = True
    for code in range(9):
        channel = f"fault-suite-{uuid.uuid4().hex}"
        w = t4.Wire(channel)
        sim = SimDriveBus(channel, [t4.NODE], [1000], ServoParams(coast_decel_counts_s2=t4.COAST_DECEL))
        try:
            target, _ = t4.moving_at_speed(w, code)
            answers, _ = t4.stop_until_at_rest(w, target)
            final = cia402.decode_state(answers[-1][0])
        finally:
            sim.close()
            w.close()
        want = State.QUICK_STOP_ACTIVE if t4.STANDARD_OPTIONS[code][1] else State.SWITCH_ON_DISABLED
        all_ok &= final is want and answers[-1][1] == answers[-2][1]
        ends.append(f"{code}:{'QSA' if final is State.QUICK_STOP_ACTIVE else 'SOD' if final is State.SWITCH_ON_DISABLED else final.name}")
    rows.append(Row("CiA 402 quick stop with 0x605A = 0..8 (simulated drive, over RPDO / SYNC)",
                    "0-4 end in Switch On Disabled, 5-8 stay in Quick Stop Active",
                    "end states " + " ".join(ends), all_ok))
    channel = f"fault-suite-{uuid.uuid4().hex}"
    w = t4.Wire(channel)
    sim = SimDriveBus(channel, [t4.NODE], [1000])
    try:
        advertised = w.sdo_read(cia402.SUPPORTED_DRIVE_MODES)
        modes = cia402.supported_modes(advertised)
        accepted = [mode for mode in range(1, 11) if w.sdo_write(cia402.MODES_OF_OPERATION, 0, mode, 1)[0] == 0x60]
    finally:
        sim.close()
        w.close()
    rows.append(Row("0x6502 against the modes 0x6060 accepts", "advertises only what it accepts",
                    f"0x6502 = 0x{advertised:08X} ({cia402.mode_names(modes)}); 0x6060 accepts "
                    f"{cia402.mode_names(accepted)}", sorted(modes) == accepted))
    return rows


# --- mocap: burst, edited lengths, multicast hint ------------------------------------------------------
@case()
def burst_10000(tmp):
    from bench_mocap_burst import burst
    out = burst(10_000, 0.2)
    bp = out["backpressure"]
    ok = (out["last_frame_number"] == 10_000 and out["arrival_to_publish_p99_s"] < 0.1 and bp["stale_backlog"] > 0
          and out["missing_frames"] <= bp["kernel_drops"] + 10)
    return [Row("10,000 real NatNet frames in 0.2 s into the bridge",
                "p99 arrival->publish < 0.1 s, newest published, backlog reported",
                f"p99 {out['arrival_to_publish_p99_s'] * 1e3:.1f} ms; published {out['frames_published']}, "
                f"skipped {bp['stale_backlog']}, kernel drops {bp['kernel_drops']}, missing {out['missing_frames']}; "
                f"last frame {out['last_frame_number']}", ok)]


@case()
def edited_length_fields(tmp):
    from bridges.mocap_bridge import MAX_GAP_FRAMES, MocapBridge, MocapConfig
    from bridges.mocap_source import SourceFrame
    from test_natnet_source import APEX
    rng = random.Random(7)
    version = nn.Version(4, 1)
    labeled = tuple(nn.LabeledMarker(i, (0.1 * k, 0.2, 0.3), 0.01, 0, 0.0) for k, i in enumerate(APEX))
    f = nn.FrameOfData(frame_number=1000, marker_sets=(nn.MarkerSet("plate", ((0.1, 0.2, 0.3),) * 3),),
                       unlabeled_markers=((1.0, 2.0, 3.0),),
                       rigid_bodies=(nn.RigidBody(1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.001, 1),),
                       labeled_markers=labeled, timestamp=1.0)
    data = nn.pack_frame(f, version)
    want = nn.parse_frame_lean(nn.split_header(data)[1], version)
    refused = same = wrong = 0
    for off in range(8, len(data) - 3):
        for val in (0, 1, 3, 28, 1000, 2**31 - 1, -1, rng.randrange(-2**31, 2**31)):
            d = bytearray(data)
            struct.pack_into("<i", d, off, val)
            if bytes(d) == data:
                continue
            try:
                got = nn.parse_frame_lean(nn.split_header(bytes(d))[1], version)
            except nn.NatNetError:
                refused += 1
                continue
            if got.frame_number == want.frame_number and len(got.labeled_markers) == 3:
                same += 1
            else:
                wrong += 1

    class Pub:
        def put(self, data):
            pass
    bridge = MocapBridge(MocapConfig(), None, log=lambda line: None)
    bridge._pub = Pub()
    zero = ((0.0, 0.0, 0.0),) * 3
    for fn in (1000, 1001, 2**31 - 1, 1002, 1003, 1005, 1003 + MAX_GAP_FRAMES + 5, 1006):
        t = time.time_ns()
        bridge._emit(SourceFrame(fn, zero, (True, True, True), "mocap", t, t - 4_000_000))
    ok = wrong == 0 and refused > 100 and bridge.missing == 1
    return [Row("edited length / count fields in NatNet 4.1 frames; garbage frame numbers between genuine ones",
                "each refused or the same frame; missing counter counts real gaps only",
                f"{refused} refused, {same} parse to the same frame, {wrong} to another; missing frames "
                f"{bridge.missing} (1 real gap), restarts {bridge.restarts}", ok)]


@case()
def multicast_hint(tmp):
    from bridges.natnet_client import HINT_AFTER_RECONNECTS
    from test_natnet_source import Running, ScriptedMotive
    motive = ScriptedMotive(multicast=True)
    t0 = time.monotonic()
    r = Running(motive, reconnect_s=0.2)
    t_hint = None
    try:
        end = time.monotonic() + 10
        while time.monotonic() < end and r.source.counts["reconnects"] < HINT_AFTER_RECONNECTS + 2:
            if t_hint is None and any("multicast = true" in x for x in r.lines):
                t_hint = time.monotonic() - t0
            time.sleep(0.01)
    finally:
        r.close()
        motive.close()
    hints = [x for x in r.lines if "[mocap.natnet] multicast = true" in x]
    return [Row("a unicast config against a multicast Motive", "suggests multicast = true, once",
                f"{len(hints)} hint(s) in {r.source.counts['reconnects']} reconnects"
                + (f", after {t_hint:.2f} s" if t_hint is not None else "")
                + (f": '{clip(hints[0], 60)}'" if hints else ""), len(hints) == 1)]


# --- programs: SIGTERM of the controller, the lab config without a Kvaser -----------------------------
@case(slow=True)
def sigterm_controller(tmp, tries=3):
    from tse_fb import kinematics
    from tse_fb.geometry import CENTRE_POSE, Geometry
    data = loopback_mesh(SystemConfig(REPO / "configs" / "sim.toml").data, free_port_block(5))
    data["robot_file"] = str(REPO / "configs" / "robot_reference.toml")
    cfg_path = write_config(data, tmp / "sys.toml")
    q = tuple(kinematics.inverse(np.asarray(CENTRE_POSE), Geometry.reference()).tolist())
    keys = Keys("tse/tse1")
    seen, results = [], []
    stop = threading.Event()
    with open_session(SystemConfig(cfg_path).zenoh("drives")) as drives:
        pub = Publisher(drives, keys, DriveState)
        sub = drives.declare_subscriber(keys(PoseEstimate.key), lambda s: seen.append(1))

        def feed():
            seq = 0
            while not stop.is_set():
                seq += 1
                try:
                    pub.put(DriveState(seq=seq, stamp_ns=now_ns(), q_m=q, qdot_m_s=(0.0,) * 6,
                                       cia402_state=("operation enabled",) * 6, fault_codes=(0,) * 6, enabled=True))
                except Exception:  # noqa: BLE001 - our own session closing
                    return
                time.sleep(0.0005)
        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        try:
            for _ in range(tries):
                p = subprocess.Popen([sys.executable, "-m", "tse_fb", "control", str(cfg_path), "--plan",
                                      str(REPO / "experiments" / "paper_jog.toml")], env=subprocess_env(),
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                try:
                    n, end = len(seen), time.monotonic() + 20
                    while len(seen) < n + 200 and time.monotonic() < end and p.poll() is None:
                        time.sleep(0.02)
                    p.send_signal(signal.SIGTERM)
                    _, err = p.communicate(timeout=15)
                finally:
                    if p.poll() is None:
                        p.kill()
                        p.communicate()
                results.append((p.returncode, "Traceback" in err or "ZError" in err, "control: stopped;" in err))
        finally:
            stop.set()
            feeder.join()
            sub.undeclare()
    clean = sum(rc == 0 and not tb and said for rc, tb, said in results)
    return [Row(f"SIGTERM of the controller while 2 kHz of drive states flow ({tries} tries)",
                "exit 0, no traceback, 'control: stopped;'",
                f"{clean}/{tries} clean; exit codes {[r[0] for r in results]}, tracebacks "
                f"{sum(r[1] for r in results)}", clean == tries)]


@case()
def lab_config_without_kvaser(tmp):
    from test_bus_open import lab_config
    path = lab_config(tmp, "kvaser")
    p = subprocess.run([sys.executable, "-m", "tse_fb", "drives", str(path)], capture_output=True, text=True,
                       timeout=60, env=subprocess_env(), cwd=tmp)
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    ok = p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr
    return [Row("the lab config on a PC without a Kvaser (tse-fb drives)", "one line naming the cause, exit 2",
                f"exit {p.returncode}, {len(lines)} line(s): '{clip(lines[0] if lines else '', 80)}'", ok)]


# --- the table ----------------------------------------------------------------------------------------
def run_all(quick: bool) -> list[Row]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="fault-suite-") as tmp:
        for name, slow, fn in CASES:
            if slow and quick:
                continue
            folder = Path(tmp) / name
            folder.mkdir()
            t0 = time.monotonic()
            try:
                got = fn(folder)
            except Exception as exc:  # noqa: BLE001 - a case that raises is a failed case, shown with its cause
                got = [Row(name, "", f"ERROR {type(exc).__name__}: {clip(exc, 150)}", False)]
                traceback.print_exc(file=sys.stdout)
            dt = time.monotonic() - t0
            for r in got:
                r.seconds = dt / len(got)
                rows.append(r)
                print(f"[{'pass' if r.ok else 'FAIL'}] {r.case}: {r.measured} ({dt:.1f} s)", flush=True)
    return rows


def table(rows: list[Row], stamp: str, commit: str) -> str:
    out = ["| date | commit | case | target | measured | result |", "|---|---|---|---|---|---|"]
    for r in rows:
        cells = [stamp, commit, r.case, r.target, r.measured, "pass" if r.ok else "**FAIL**"]
        out.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip the slow cases (whole runs, kill -9, SIGTERM)")
    a = ap.parse_args()
    t0 = time.monotonic()
    rows = run_all(a.quick)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M")
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip() or "?"
    print()
    print(table(rows, stamp, commit))
    failed = [r for r in rows if not r.ok]
    print(f"\n{len(rows) - len(failed)} of {len(rows)} cases pass in {time.monotonic() - t0:.0f} s"
          + (f"; FAILED: {', '.join(r.case for r in failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
