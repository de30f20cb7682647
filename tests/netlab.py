"""Three (four) hosts in Linux network namespaces, for the cross-host proof (test_hosts.py,
benchmarks/bench_hosts.py).

One switch namespace holds a bridge; each host namespace has one veth pair to it with a
10.213.0.x/24 address on the host end only, no default route, ``tc netem`` delay on the
host end, and its own wall clock (libfaketime). Nothing is added to the root namespace;
:meth:`NetLab.down` removes everything. On a kernel without ``sch_netem`` the same delay is made
in user space: every cross-host link is a connection to the router, so tests/delay_link.py takes
the router's address on the control host and delays what it forwards in both directions.

The hosts share this machine's CPUs, which three PCs do not: on a machine of two or more, the
drive host's programs (the drive process with its six simulated drives, the busiest of the lab)
are held to a CPU of their own (:func:`host_cpus`), so that they cannot take the other hosts'
CPU as a drive PC could not; the others may use every CPU.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HOSTS = {"control": "10.213.0.1", "mocap": "10.213.0.2", "drives": "10.213.0.3", "stranger": "10.213.0.4"}
CLOCK_OFFSET_S = {"control": 0.0, "mocap": +2.5, "drives": -1.3, "stranger": 0.0}
DELAY_MS, JITTER_MS = 1.0, 0.2
NETEM = ("delay", f"{DELAY_MS:g}ms", f"{JITTER_MS:g}ms")
ROUTER_PORT = 7447
FAKETIME_LIB = next((p for p in ("/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1",
                                 "/usr/lib/aarch64-linux-gnu/faketime/libfaketime.so.1",
                                 "/usr/lib/faketime/libfaketime.so.1") if os.path.exists(p)), None)


def why_not() -> str | None:
    """Why the lab cannot be built here, or None."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (CI runs as root)"
    if shutil.which("ip") is None or shutil.which("tc") is None:
        return "iproute2 (ip, tc) is not installed"
    if FAKETIME_LIB is None:
        return "libfaketime is not installed (apt-get install -y faketime)"
    probe = f"tse-probe-{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot make a network namespace: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args, ns: str | None = None):
    cmd = ["ip"] + (["-n", ns] if ns else []) + list(args)
    subprocess.run(cmd, check=True, capture_output=True, text=True)


def host_cpus(host: str) -> str | None:
    """The CPUs (a taskset list) that ``host``'s programs run on, None: every CPU of this process."""
    cpus = sorted(os.sched_getaffinity(0))
    if host == "drives" and len(cpus) >= 2 and shutil.which("taskset"):
        return str(cpus[-1])
    return None


class NetLab:
    """The namespaces; ``ns(host)`` names one."""

    def __init__(self, tag: str | None = None):
        self.tag = tag or f"{os.getpid() % 100000}"
        self.switch = f"tse{self.tag}-sw"
        self.procs: list[tuple[str, subprocess.Popen, object]] = []
        self.netem = f"{' '.join(NETEM)} on each host's link"
        self.netem_applied = True

    def ns(self, host: str) -> str:
        return f"tse{self.tag}-{host}"

    def up(self) -> "NetLab":
        _ip("netns", "add", self.switch)
        _ip("link", "add", "br0", "type", "bridge", ns=self.switch)
        _ip("link", "set", "br0", "up", ns=self.switch)
        for host, addr in HOSTS.items():
            ns = self.ns(host)
            _ip("netns", "add", ns)
            _ip("link", "add", f"p-{host}", "type", "veth", "peer", "name", "eth0", "netns", ns, ns=self.switch)
            _ip("link", "set", f"p-{host}", "master", "br0", "up", ns=self.switch)
            _ip("addr", "add", f"{addr}/24", "dev", "eth0", ns=ns)
            _ip("link", "set", "eth0", "up", ns=ns)
            _ip("link", "set", "lo", "up", ns=ns)
            r = subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "eth0", "root", "netem",
                                *NETEM], capture_output=True, text=True)
            if r.returncode != 0:  # a kernel without sch_netem: the delay is made by tests/delay_link.py
                self.netem_applied = False
                self.netem = (f"tc netem unavailable ({r.stderr.strip()}); {DELAY_MS} ms +- {JITTER_MS} ms "
                              f"each way on every link to the router, by tests/delay_link.py")
        return self

    def link(self, host: str, up: bool) -> None:
        """Cut (or restore) a host's cable, at the switch."""
        _ip("link", "set", f"p-{host}", "up" if up else "down", ns=self.switch)

    def start(self, host: str, name: str, argv: list[str], log_dir: Path) -> subprocess.Popen:
        """``python -m tse_fb ARGV`` (or ``python FILE`` if argv[0] ends in .py) on ``host``, with its clock."""
        env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "PYTHONUNBUFFERED": "1",
               "PYTHONPATH": str(REPO), "HOME": os.environ.get("HOME", "/root")}
        if CLOCK_OFFSET_S[host]:   # the control host's clock is the reference: its programs run unshifted
            env.update({"LD_PRELOAD": FAKETIME_LIB, "FAKETIME": f"{CLOCK_OFFSET_S[host]:+.3f}",
                        "FAKETIME_DONT_FAKE_MONOTONIC": "1",
                        "PYTHONPATH": f"{REPO / 'tests' / 'faketime_shim'}{os.pathsep}{REPO}"})  # sleep by select
        py = [sys.executable] + ([argv[0]] + argv[1:] if argv[0].endswith(".py") else ["-m", "tse_fb", *argv])
        out = open(log_dir / f"{name}.log", "w")
        cpus = host_cpus(host)
        pin = ["taskset", "-c", cpus] if cpus else []
        p = subprocess.Popen(pin + ["ip", "netns", "exec", self.ns(host), "env", "-i",
                              *[f"{k}={v}" for k, v in env.items()], *py],
                             stdout=out, stderr=subprocess.STDOUT, cwd=str(log_dir), start_new_session=True)
        self.procs.append((name, p, out))
        return p

    def stop(self, name: str, sig=signal.SIGTERM, timeout_s: float = 10.0) -> int | None:
        for n, p, out in self.procs:
            if n == name and p.poll() is None:
                p.send_signal(sig)
                try:
                    p.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
        codes = [p.returncode for n, p, _ in self.procs if n == name]
        return codes[-1] if codes else None

    def stop_all(self) -> None:
        for n, p, out in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for n, p, out in reversed(self.procs):
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            out.close()
        self.procs = []

    def down(self) -> None:
        try:
            self.stop_all()
        finally:
            for ns in [self.ns(h) for h in HOSTS] + [self.switch]:
                subprocess.run(["ip", "netns", "del", ns], capture_output=True)

    def __enter__(self):
        try:
            return self.up()
        except Exception:
            self.down()
            raise

    def __exit__(self, *exc):
        self.down()


CONTROL_HOST_ROLES = ("control", "recorder", "runner")   # the programs the experiment runner starts there


def lab_config(run_dir: Path, router_listen: str = f"tls/{HOSTS['control']}:{ROUTER_PORT}",
               local_connect: str | None = None) -> Path:
    """configs/sim.toml turned into a lab of three hosts: clients of the router on "control"
    over mutual TLS, clock offsets measured every second, certificates in run_dir/certs.
    ``local_connect``: where the control host's own programs reach the router (its loopback)."""
    from tse_fb.access import ROLES
    from tse_fb.certs import make_certs
    from tse_fb.config import read_toml
    from tse_fb.sysconfig import write_config
    make_certs(run_dir / "certs", list(ROLES), (HOSTS["control"], "127.0.0.1"), days=2)
    data = read_toml(REPO / "configs" / "sim.toml")
    data["robot_file"] = str((REPO / "configs" / data["robot_file"]).resolve())
    for section, key in (("drives", "plant_file"), ("control", "gains_file")):
        if data.get(section, {}).get(key):
            data[section][key] = str((REPO / "configs" / data[section][key]).resolve())
    certs = run_dir / "certs"
    data["zenoh"] = {"prefix": "tse/tse1", "mode": "client", "multicast_scouting": False,
                     "connect": [f"tls/{HOSTS['control']}:{ROUTER_PORT}"], "clock_period_s": 1.0,
                     "tls": {"root_ca_certificate": str(certs / "ca.pem")}}
    data["router"] = {"access_control": True, "realtime_priority": 15,   # as configs/lab.toml
                      "zenoh": {"listen": [router_listen], "connect": [],
                                "tls": {"certificate": str(certs / "router.pem"),
                                        "private_key": str(certs / "router.key")}}}
    for role in ROLES:
        section = {k: v for k, v in data.get(role, {}).items() if k != "zenoh"}
        section["zenoh"] = {"tls": {"certificate": str(certs / f"{role}.pem"),
                                    "private_key": str(certs / f"{role}.key")}}
        if local_connect and role in CONTROL_HOST_ROLES:
            section["zenoh"]["connect"] = [local_connect]
        data[role] = section
    data["drives"]["backend"] = "sim"
    return write_config(data, run_dir / "lab.toml")


STRANGER = r'''
"""A stranger on the lab network: connect to the router without a certificate, then with
another role's valid certificate try to command the drives. Prints one JSON line."""
import dataclasses, json, sys, time
import zenoh
from tse_fb.messages import DriveCommand, encode
from tse_fb.sysconfig import SystemConfig
config = SystemConfig(sys.argv[1])
out = {}
base = config.zenoh("mocap")
no_cert = dataclasses.replace(base, tls=dataclasses.replace(base.tls, certificate="", private_key=""))
for label, z in (("no_certificate", no_cert), ("mocap_certificate", base)):
    conf = z.to_zenoh()
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("connect/exit_on_failure", "true")
    try:
        s = zenoh.open(conf)
    except zenoh.ZError as exc:
        out[label] = "refused: " + str(exc).splitlines()[0][:120]
        continue
    out[label] = "connected"
    for i in range(50):
        s.put("tse/tse1/drives/command", encode(DriveCommand(seq=10**6 + i, stamp_ns=time.time_ns(),
              q_target_m=(0.03,) * 6, sender="stranger", claim_id="stranger")))
        time.sleep(0.01)
    s.close()
print(json.dumps(out), flush=True)
'''


def run_lab(run_dir: Path, plan: str = "paper_jog.toml", faults: bool = False, stranger: bool = False,
            fault_at_s: tuple[float, float] = (15.0, 25.0), log=print) -> dict:
    """One closed-loop run of ``plan`` across the hosts; with ``faults`` the control host's link is cut
    for 1 s at ``fault_at_s[0]`` after the runner started, and at ``fault_at_s[1]`` the router is killed
    and restarted after 1 s (both must fall inside the plan). Returns what it saw."""
    run_dir.mkdir(parents=True, exist_ok=True)
    out: dict = {"faults": []}
    lab = NetLab()
    with lab:
        out["netem"] = lab.netem
        log(f"bench_hosts: link delay: {lab.netem}")
        if lab.netem_applied:
            cfg = lab_config(run_dir)
        else:   # the router behind the delaying relay, which takes its address on the control host
            local = f"tls/127.0.0.1:{ROUTER_PORT + 1}"
            cfg = lab_config(run_dir, router_listen=local, local_connect=local)
            lab.start("control", "delay_link", [str(REPO / "tests" / "delay_link.py"),
                                                f"{HOSTS['control']}:{ROUTER_PORT}", f"127.0.0.1:{ROUTER_PORT + 1}",
                                                "--delay-ms", str(DELAY_MS), "--jitter-ms", str(JITTER_MS),
                                                "--realtime", "30"],
                      run_dir)
        lab.start("control", "router", ["router", str(cfg)], run_dir)
        time.sleep(1.0)
        lab.start("drives", "drives", ["drives", str(cfg), "--sim", "--stats", str(run_dir / "drives_stats.json")],
                  run_dir)
        lab.start("mocap", "motive_sim", ["motive-sim", str(cfg)], run_dir)
        lab.start("mocap", "mocap", ["mocap", str(cfg)], run_dir)
        time.sleep(2.0)
        exp = lab.start("control", "experiment", ["experiment", "run", str(REPO / "experiments" / plan), "--config",
                                                  str(cfg), "--no-sim", "--no-progress", "--out",
                                                  str(run_dir / "run")], run_dir)
        t0 = time.monotonic()
        if stranger:
            (run_dir / "stranger.py").write_text(STRANGER)
            s = lab.start("stranger", "stranger", [str(run_dir / "stranger.py"), str(cfg)], run_dir)
            s.wait(60)
        if faults:
            # the plan starts some 5-10 s after the runner (20 fused frames and the start pose settled)
            for at_s, what in zip(fault_at_s, ("link", "router")):
                while time.monotonic() - t0 < at_s and exp.poll() is None:
                    time.sleep(0.05)
                t_cut = time.time()
                if what == "link":
                    lab.link("control", False)
                    time.sleep(1.0)
                    lab.link("control", True)
                else:
                    lab.stop("router", signal.SIGKILL)
                    time.sleep(1.0)
                    lab.start("control", "router", ["router", str(cfg)], run_dir)
                out["faults"].append({"what": what, "at_unix_s": t_cut, "experiment_running": exp.poll() is None})
                log(f"bench_hosts: {what} cut for 1 s")
        exp.wait(240)
        out["experiment_exit"] = exp.returncode
        lab.stop("mocap")
        lab.stop("motive_sim")
        lab.stop("drives")
        lab.stop_all()
    out["summary"] = json.loads((run_dir / "run" / "summary.json").read_text())
    stats = run_dir / "drives_stats.json"
    out["drives_stats"] = json.loads(stats.read_text()) if stats.exists() else None
    out["logs"] = {p.stem: p.read_text(errors="replace") for p in run_dir.glob("*.log")}
    if stranger:
        lines = [ln for ln in out["logs"].get("stranger", "").splitlines() if ln.startswith("{")]
        out["stranger"] = json.loads(lines[-1]) if lines else None
    return out
