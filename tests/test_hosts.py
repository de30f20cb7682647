"""The proof across hosts: three network namespaces with their own wall clocks (mocap +2.5 s,
drives -1.3 s), the router and mutual TLS, a stranger, a cut link and a restarted router.
Needs root, iproute2 and libfaketime (tests/netlab.py); skips with the reason otherwise."""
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
    s = clean["summary"]
    assert clean["experiment_exit"] == 0, s.get("failure")
    assert _settled(s) == len(s["steps"]) == 24, [x.get("settle_s") for x in s["steps"]]
    assert s["rms_final_error_truth_m"] <= 0.1e-3
    assert s["latency_mocap_to_command_s"]["p99"] <= 5e-3
    # every program measured the clocks it compares: the offsets of the hosts, within their uncertainty
    logs = clean["logs"]
    assert "control -1300." not in logs["drives"] and "control +1300." in logs["drives"], logs["drives"][-2000:]


def test_a_stranger_cannot_connect_or_command(clean):
    got = clean["stranger"]
    assert got is not None, clean["logs"].get("stranger")
    assert got["no_certificate"].startswith("refused")
    assert got["mocap_certificate"] == "connected"     # a valid certificate of another role connects...
    assert "stranger" not in clean["logs"]["drives"]   # ...but its drives/command never reaches the drives
    assert clean["drives_stats"]["stops"] == 0


def test_link_cut_and_router_restart_quick_stop_and_resume(tmp_path):
    got = run_lab(tmp_path / "hosts-faults", faults=True)
    s, st = got["summary"], got["drives_stats"]
    wd = st["watchdog_stop_after_last_command_s"]
    # both faults stopped the drives by their watchdog, within the watchdog and one SYNC period
    assert wd["n"] >= 2 and st["stops"] >= 2, st
    assert wd["max"] <= WATCHDOG_S + SYNC_S, wd
    # the stops are watchdog stops: the next obeyed command resumes, no release needed (bridges.stop_logic)
    assert "send an estop release" not in got["logs"]["drives"]
    assert got["experiment_exit"] == 0 and s["plan_state"] if "plan_state" in s else got["experiment_exit"] == 0
    assert _settled(s, within_s=3.0) >= len(s["steps"]) - 2  # the two jogs hit by a fault may settle late
