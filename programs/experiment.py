"""Experiment runner: ``tse-fb experiment run PLAN.toml [--mode ...] [--plant ...] [--gains ...] [--out DIR]``.

It starts the programs as separate OS processes that talk over zenoh on
loopback (with ``--sim``: the drive process with simulated drives and plant,
the simulated Motive, the mocap bridge, the controller and the recorder), runs
the plan with a progress bar, stops everything, and writes into the run folder
``log.mcap``, ``summary.json``, ``report.png``, the exact ``config.toml`` used
and each program's output (``<program>.log``).

With a lab config (``--config configs/lab.toml --no-sim``) it starts only the
recorder and the controller here; the drive process and the mocap bridge run
next to their hardware with the same config file.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from tse_fb.config import ConfigError, read_toml
from tse_fb.logs import logger
from tse_fb.messages import ControlStatus, MessageError, SimControl, decode, now_ns
from tse_fb.plan import Plan, check_reachable
from tse_fb.sysconfig import SystemConfig, free_port_block, loopback_mesh, write_config
from tse_fb.transport import Keys, Publisher, open_session

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = REPO / "configs" / "sim.toml"
PROGRAMS_SIM = ("recorder", "drives", "motive_sim", "mocap", "control")
MESH = PROGRAMS_SIM + ("runner",)
say = logger("experiment")


def prepare_config(base: Path, run_dir: Path, sim: bool, plant: str | None = None, rate_hz: float | None = None,
                   port_base: int | None = None) -> Path:
    """The run's own config: ports, file paths made absolute, plant and rate overrides."""
    data = read_toml(base)
    cfg = SystemConfig(base, data)
    if "robot_file" in data:
        data["robot_file"] = str(cfg.resolve(data["robot_file"]).resolve())
    for section, key in (("drives", "plant_file"), ("control", "gains_file"), ("control", "plan_file")):
        value = data.get(section, {}).get(key)
        if value:
            data[section][key] = str(cfg.resolve(value).resolve())
    if sim:
        data = loopback_mesh(data, port_base or free_port_block(len(MESH)), MESH)
        # the simulated Motive's NatNet ports, free ones so that runs can go side by side
        cmd_port = free_port_block(2, socket.SOCK_DGRAM)
        data_port = cmd_port + 1
        data.setdefault("motive_sim", {}).update(command_port=cmd_port, data_port=data_port)
        natnet = dict(data.setdefault("mocap", {}).get("natnet", {}))
        natnet.update(command_port=cmd_port, data_port=data_port)
        data["mocap"]["natnet"] = natnet
    if plant:
        data.setdefault("drives", {})["plant_file"] = str(Path(plant).resolve())
    if rate_hz:
        data.setdefault("motive_sim", {})["rate_hz"] = float(rate_hz)
        data.setdefault("control", {})["mocap_rate_hz"] = float(rate_hz)
    return write_config(data, run_dir / "config.toml")


class Programs:
    """The child processes of a run; stopped in reverse order of start, politely then firmly."""

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self.procs: list[tuple[str, subprocess.Popen, object]] = []

    def start(self, name: str, argv: list[str]) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        env["PYTHONUNBUFFERED"] = "1"
        out = open(self.run_dir / f"{name}.log", "w")
        proc = subprocess.Popen([sys.executable, "-m", "tse_fb", *argv], stdout=out, stderr=subprocess.STDOUT,
                                env=env, cwd=str(self.run_dir), start_new_session=True)
        self.procs.append((name, proc, out))

    def dead(self) -> list[str]:
        return [f"{n} (exit {p.returncode})" for n, p, _ in self.procs if p.poll() is not None]

    def dead_names(self) -> list[str]:
        return [n for n, p, _ in self.procs if p.returncode not in (None, 0) and p.returncode > 0]

    def log_tail(self, name: str, lines: int = 3) -> str:
        """The last lines a program wrote, for an error message."""
        path = self.run_dir / f"{name}.log"
        text = path.read_text(errors="replace").strip().splitlines() if path.exists() else []
        return f"\n  {name}.log: " + "\n  ".join(text[-lines:]) if text else ""

    def stop(self, timeout_s: float = 8.0) -> dict[str, int]:
        codes = {}
        for name, proc, out in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
            codes[name] = proc.returncode
            out.close()
        return codes


def run_experiment(plan_path: str | Path, mode: str = "closed-loop", config_path: str | Path | None = None,
                   plant: str | None = None, gains: str | None = None, out: str | Path | None = None,
                   sim: bool = True, rate_hz: float | None = None, progress: bool = True,
                   port_base: int | None = None) -> dict:
    """Run one experiment end to end; returns the summary (also written to ``out/summary.json``)."""
    from tse_fb.log_reader import read_log
    from tse_fb.recorder import recover_unclean
    from tse_fb.report import plot_iso9283, plot_run
    from tse_fb.summary import summarize, write_summary

    plan = Plan.from_toml(plan_path)
    base = Path(config_path or DEFAULT_CONFIG)
    system = SystemConfig(base)
    geom = system.robot()
    # refuse bad files and plans here, with their names, before anything starts or moves
    from tse_fb.feedback import Gains
    check_reachable(plan, geom, Gains.from_toml(gains) if gains else None)
    if plant:
        from bridges.plant import PlantConfig
        PlantConfig.from_toml(plant)
    run_dir = Path(out or Path("runs") / f"{plan.name}-{mode}-{time.strftime('%Y%m%d-%H%M%S')}").resolve()  # the programs run inside it
    run_dir.mkdir(parents=True, exist_ok=True)
    events = [{"at_s": e.at_s, "step": e.step, "mocap_outage_s": e.mocap_outage_s} for e in plan.events]
    log_path = run_dir / "log.mcap"
    for attempt in range(3):
        run_cfg = prepare_config(base, run_dir, sim, plant, rate_hz, port_base)
        system = SystemConfig(run_cfg)
        programs = _start_programs(run_dir, run_cfg, log_path, sim, mode, plan_path, gains)
        try:
            failure = _watch(system, plan, programs, events, progress, mode)
        except KeyboardInterrupt:
            failure = "interrupted"
        finally:
            time.sleep(0.3)  # let the recorder take the last messages
            codes = programs.stop()
        # a loopback port taken by another process between choice and bind: the run has not
        # begun (nothing moved), so choose new ports and start again
        taken = [n for n in programs.dead_names() if "Address already in use" in programs.log_tail(n, 20)]
        if not (taken and port_base is None and attempt < 2 and failure != "interrupted"):
            break
        say(f"a port of {', '.join(taken)} was taken; starting again on new ports")

    if failure:
        failure += "".join(programs.log_tail(name) for name in programs.dead_names())
    note = recover_unclean(log_path, codes.get("recorder"))  # a killed recorder's log: given its summary
    if note:
        say(note)
    if not log_path.exists():
        raise ConfigError(f"the run recorded nothing ({failure or 'the recorder did not start'}); "
                          f"see the program logs in {run_dir}")
    log = read_log(log_path, system.zenoh("runner").prefix)
    summary = summarize(log, plan, geom, mode, events)
    summary["run_dir"] = str(run_dir)
    summary["exit_codes"] = codes
    # a run that did not complete as planned (a failed or paused plan, or one that never reached its end)
    # is a failure, whatever the programs did
    summary["failure"] = failure or summary["not_as_planned"] or None
    summary["mocap_rate_hz"] = float(system.data.get("control", {}).get("mocap_rate_hz", 100.0))
    write_summary(summary, run_dir / "summary.json")
    try:
        plot_run(log, plan, geom, f"{plan.name}: {mode}", run_dir / "report.png")
    except Exception as exc:  # a report is not worth losing the summary for
        say(f"report not drawn: {exc}")
    if summary.get("iso9283"):
        try:
            plot_iso9283(summary["iso9283"], f"{plan.name}: {mode}", run_dir / "iso9283.png")
        except Exception as exc:
            say(f"iso9283.png not drawn: {exc}")
    return summary


def _start_programs(run_dir: Path, run_cfg: Path, log_path: Path, sim: bool, mode: str, plan_path, gains) -> Programs:
    """Start the run's programs, recorder first so that it sees every message."""
    programs = Programs(run_dir)
    cfg_arg = str(run_cfg)
    programs.start("recorder", ["record", cfg_arg, "--out", str(log_path.resolve())])
    if sim:
        programs.start("drives", ["drives", cfg_arg, "--sim"])
        programs.start("motive_sim", ["motive-sim", cfg_arg])
        programs.start("mocap", ["mocap", cfg_arg])
    control_argv = ["control", cfg_arg, "--mode", mode, "--plan", str(Path(plan_path).resolve())]
    if gains:
        control_argv += ["--gains", str(Path(gains).resolve())]
    programs.start("control", control_argv)
    return programs


def _watch(system: SystemConfig, plan: Plan, programs: Programs, events: list[dict], progress: bool, mode: str):
    """Follow control/status until the plan is done; send timed sim events; returns a failure text or None."""
    zcfg = system.zenoh("runner")
    keys = Keys(zcfg.prefix)
    latest: dict = {}
    done = threading.Event()

    def on_status(sample):
        try:
            s = decode(sample.payload.to_bytes(), ControlStatus)
        except MessageError:
            return
        latest["status"] = s
        if s.plan_state in ("done", "failed"):
            done.set()

    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=round(plan.duration_s, 1), unit="s", desc=f"{plan.name} {mode}", leave=True,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s {postfix}")
    pending = list(events)

    def due(ev, s) -> bool:
        if ev.get("step") is None:
            return s.plan_time_s >= ev["at_s"]
        return s.step_index > ev["step"] or (s.step_index == ev["step"] and 0.0 <= ev["at_s"] <= s.step_settled_s)

    ready_deadline = time.monotonic() + 45.0
    with open_session(zcfg) as session:
        sub = session.declare_subscriber(keys("control/status"), on_status)
        sim_pub = Publisher(session, keys, SimControl)
        try:
            while not done.wait(0.1):
                dead = programs.dead()
                if dead:
                    return f"program(s) ended early: {', '.join(dead)}"
                s = latest.get("status")
                if s is None or s.plan_state == "waiting":
                    if time.monotonic() > ready_deadline:
                        return f"not ready after 45 s: {s.reason if s else 'no control/status received'}"
                    continue
                if bar is not None:
                    bar.n = min(round(s.plan_time_s, 1), bar.total)
                    bar.set_postfix_str(f"step {s.step_index} err {1e3 * sum(x * x for x in s.error_pose[:3]) ** 0.5:.3f} mm")
                    bar.refresh()
                for ev in [e for e in pending if due(e, s)]:
                    pending.remove(ev)
                    ev["sent_ns"] = now_ns()
                    sim_pub.put(SimControl(seq=len(events) - len(pending), stamp_ns=ev["sent_ns"],
                                           mocap_outage_s=ev["mocap_outage_s"], sender="experiment"))
                if s.fault:  # the controller has stopped until an operator release: the run is over
                    time.sleep(1.0)  # the recorder sees the plate stay where it stopped
                    return f"stopped: fault latched: {s.fault}"
                if s.plan_time_s > plan.max_duration_s(1e-3, 1e-3) + 30:  # the controller times steps out first
                    return "plan did not finish in time"
        finally:
            sub.undeclare()
            if bar is not None:
                if done.is_set():
                    bar.n = bar.total
                bar.close()
    return None


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True)
    r = sub.add_parser("run", help="run a plan")
    r.add_argument("plan", help="experiment plan TOML (e.g. experiments/paper_jog.toml)")
    r.add_argument("--mode", choices=["open-loop", "closed-loop"], default="closed-loop")
    r.add_argument("--config", help=f"system config (default {DEFAULT_CONFIG.relative_to(REPO)})")
    r.add_argument("--plant", help="plant TOML for the simulated robot")
    r.add_argument("--gains", help="gains TOML for the controller")
    r.add_argument("--rate", type=float, help="simulated Motive frame rate (Hz)")
    r.add_argument("--out", help="run folder (default runs/<plan>-<mode>-<time>)")
    r.add_argument("--no-sim", dest="sim", action="store_false", help="real hardware: start only recorder and controller")
    r.add_argument("--no-progress", dest="progress", action="store_false")


def main(args: argparse.Namespace) -> int:
    summary = run_experiment(args.plan, args.mode, args.config, args.plant, args.gains, args.out, args.sim,
                             args.rate, args.progress)
    print(format_table([summary]))
    print(f"run folder: {summary['run_dir']}")
    if summary["failure"]:
        say(f"{summary['failure']}")
        return 1
    return 0


def _fmt(v, scale=1.0, digits=3):
    return "-" if v is None else f"{v * scale:.{digits}f}"


def format_table(summaries: list[dict]) -> str:
    """Summaries side by side, one column per run."""
    rows = [("mode", lambda s: s["mode"])]
    for a in "xyz":
        rows.append((f"achieved/desired {a}", lambda s, a=a: _fmt(s["ratio_achieved_over_desired"][a], 1, 4)))
        rows.append((f"  spread (std) {a}", lambda s, a=a: _fmt(s["ratio_std"][a], 1, 4)))
    for a in ("roll", "pitch", "yaw"):
        rows.append((f"achieved/desired {a}", lambda s, a=a: _fmt(s["ratio_achieved_over_desired"].get(a), 1, 4)))
    rows += [
        ("RMS final error (mm)", lambda s: _fmt(s["rms_final_error_truth_m"], 1e3, 4)),
        ("RMS final rotation error (mrad)", lambda s: _fmt(s.get("rms_final_error_truth_rad"), 1e3, 4)),
        ("path tracking RMS / max (mm)", lambda s: "{} / {}".format(
            _fmt(s.get("path_tracking_truth_m", {}).get("rms"), 1e3, 4),
            _fmt(s.get("path_tracking_truth_m", {}).get("max"), 1e3, 4))),
        ("completed as planned", lambda s: "yes" if s.get("plan_completed") else "no"),
        ("steps settled (0.1 mm)", lambda s: f"{s['steps_settled']}/{len(s['steps'])}"),
        ("slowest settle (s)", lambda s: _fmt(s["max_settle_s"], 1, 3)),
        ("mocap->command p50 (ms)", lambda s: _fmt(s["latency_mocap_to_command_s"]["p50"], 1e3, 3)),
        ("mocap->command p99 (ms)", lambda s: _fmt(s["latency_mocap_to_command_s"]["p99"], 1e3, 3)),
        ("loop overruns", lambda s: str(s["loop_overruns"])),
        ("mocap frames recv/used/rej/miss", lambda s: "{received}/{used}/{rejected}/{missing}".format(**s["mocap_frames"])),
    ]
    w0 = max(len(r[0]) for r in rows)
    cols = [[fn(s) for _, fn in rows] for s in summaries]
    w = [max(len(c) for c in col) for col in cols]
    lines = []
    for i, (name, _) in enumerate(rows):
        lines.append(f"{name:<{w0}}  " + "  ".join(f"{col[i]:>{wi}}" for col, wi in zip(cols, w)))
    return "\n".join(lines)


__all__ = ["run_experiment", "format_table", "prepare_config", "ConfigError", "json"]
