"""The proof across hosts: three network namespaces with their own wall clocks (mocap +2.5 s,
drives -1.3 s), the router and mutual TLS, a stranger, a cut link and a restarted router.
Needs root, iproute2 and libfaketime (tests/netlab.py); skips with the reason otherwise."""
import re

import pytest

from netlab import why_not, run_lab

REASON = why_not()
pytestmark = [pytest.mark.skipif(REASON is not None, reason=f"cross-host proof skipped: {REASON}"),
              pytest.mark.timeout(420)]

WATCHDOG_S, SYNC_S = 0.1, 0.01  # configs/sim.toml [drives]


def _settled(summary, within_s=0.5):
    return sum(1 for s in summary["steps"] if s.get("settle_s") is not None and s["settle_s"] <= within_s)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return run_lab(tmp_path_factory.mktemp("hosts-clean"), stranger=True)


def test_paper_jog_closed_loop_across_hosts(clean):
    """What must hold on any machine: every jog reached and held within 0.1 mm of the truth, the
    clocks measured, nothing worse than a pause on the way. The timing targets (every jog within
    0.5 s, mocap -> command p99 <= 5 ms) depend on the machine the eight programs share: they are
    benchmarks/bench_hosts.py's figures, not a timed test."""
    s = clean["summary"]
    assert clean["experiment_exit"] == 0 or (s["failure"] or "").startswith("the plan paused"), s.get("failure")
    assert s["steps_settled"] == len(s["steps"]) == 24, [x.get("settle_s") for x in s["steps"]]
    assert s["rms_final_error_truth_m"] <= 0.1e-3
    lat = s["latency_mocap_to_command_s"]
    assert lat["n"] > 1000 and lat["p50"] < WATCHDOG_S   # the loop ran on the mocap, across the hosts
    print(f"\nacross hosts: {_settled(s)}/24 within 0.5 s, RMS {s['rms_final_error_truth_m'] * 1e3:.4f} mm, "
          f"mocap->command p50 {lat['p50'] * 1e3:.2f} ms p99 {lat['p99'] * 1e3:.2f} ms; link delay: {clean['netem']}")
    # every program measured the clocks it compares: the offsets of the hosts, within their uncertainty
    # (the drive PC's clock is 1.3 s behind the control PC's: it must see the control host 1300 ms ahead)
    logs = clean["logs"]
    offsets = [(float(o), float(u)) for o, u in
               re.findall(r"\bcontrol ([+-]\d+\.\d+) ms \+-(\d+\.\d+) ms", logs["drives"])]
    assert offsets, logs["drives"][-2000:]
    assert all(abs(o - 1300.0) <= u + 0.5 for o, u in offsets), offsets   # the echo's bound, plus reading


def test_a_stranger_cannot_connect_or_command(clean):
    got = clean["stranger"]
    assert got is not None, clean["logs"].get("stranger")
    assert got["no_certificate"].startswith("refused")
    assert got["mocap_certificate"] == "connected"     # a valid certificate of another role connects...
    drives_log = clean["logs"]["drives"]
    assert "stranger" not in drives_log                 # ...but its drives/command never reaches the drives:
    # the drive process refused nothing but the controller's first commands, stamped before it had
    # measured the control host's clock (a stranger's command reaching it would be refused and logged)
    refusals = [ln for ln in drives_log.splitlines() if "refused (" in ln]
    assert all("refused (stale" in ln and "from 'controller'" in ln for ln in refusals), refusals[:5]


def test_link_cut_and_router_restart_quick_stop_and_resume(tmp_path):
    # short_jog's six jogs take 20-30 s (each waits for its settle, then holds 1 s): the link cut falls
    # in the first jogs, the router restart in the later ones, wherever between 5 and 10 s the plan starts
    got = run_lab(tmp_path / "hosts-faults", plan="short_jog.toml", faults=True, fault_at_s=(11.0, 18.0))
    s, st = got["summary"], got["drives_stats"]
    assert [f["experiment_running"] for f in got["faults"]] == [True, True], got["faults"]
    wd = st["watchdog_stop_after_last_command_s"]
    # both faults stopped the drives by their watchdog, within the watchdog and one SYNC period
    assert wd["n"] >= 2 and st["stops"] >= 2, st
    assert wd["max"] <= WATCHDOG_S + SYNC_S, wd
    # the stops are watchdog stops: the next obeyed command resumes, no release needed (bridges.stop_logic)
    assert "send an estop release" not in got["logs"]["drives"]
    # the run goes on to the plan's end; if a fault paused it, it says so (and exits 1), nothing worse
    assert got["experiment_exit"] == 0 or (s["failure"] or "").startswith("the plan paused"), s.get("failure")
    assert _settled(s, within_s=3.0) >= len(s["steps"]) - 2  # the two jogs hit by a fault may settle late
