"""End to end: the experiment runner starts the five programs as OS processes that talk
over real zenoh sessions on loopback (simulated drives on a virtual CAN bus, simulated
Motive over UDP), runs a plan, and writes log, summary and report."""
import json
import os

import pytest

from programs.experiment import run_experiment
from tse_fb.log_reader import read_log
from conftest import REPO

PLANS = REPO / "experiments"


@pytest.fixture(scope="module")
def closed_loop(tmp_path_factory):
    out = tmp_path_factory.mktemp("closed")
    return run_experiment(PLANS / "short_jog.toml", "closed-loop", out=out, progress=False), out


@pytest.fixture(scope="module")
def open_loop(tmp_path_factory):
    # as `tse-fb demo` does: a run folder relative to the working directory
    cwd = tmp_path_factory.mktemp("cwd")
    here = os.getcwd()
    os.chdir(cwd)
    try:
        s = run_experiment(PLANS / "short_jog.toml", "open-loop", out="runs/open", progress=False)
    finally:
        os.chdir(here)
    return s, cwd / "runs" / "open"


def test_closed_loop_run_reaches_every_target(closed_loop):
    s, out = closed_loop
    assert s["failure"] is None, s["failure"]
    assert set(s["exit_codes"].values()) == {0}, s["exit_codes"]
    assert s["plan_completed"]
    assert len(s["steps"]) == 6
    assert s["rms_final_error_truth_m"] <= 1e-4
    assert s["steps_settled"] == 6
    for a in "xyz":
        assert s["ratio_achieved_over_desired"][a] == pytest.approx(1.0, abs=0.03)
    assert s["latency_mocap_to_command_s"]["n"] > 300
    assert s["mocap_frames"]["used"] > 300
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["rms_final_error_truth_m"] == s["rms_final_error_truth_m"]
    assert (out / "report.png").stat().st_size > 10_000


def test_closed_loop_log_reads_back(closed_loop):
    s, out = closed_loop
    log = read_log(out / "log.mcap")
    for key in ("mocap/markers", "drives/state", "drives/command", "estimate", "control/status", "sim/truth"):
        assert len(log[key]) > 100, key
    seqs = [c.seq for c in log["drives/command"]]
    assert seqs == sorted(seqs)
    assert len(log["drives/command"]) == s["commands"]


def test_open_loop_shows_the_papers_systematic_error(open_loop):
    s, _ = open_loop
    assert s["failure"] is None, s["failure"]
    ratios = s["ratio_achieved_over_desired"]
    for a in "xyz":
        r = ratios[a]
        assert abs(r - 1.0) > 0.02, f"{a}: open loop should miss, ratio {r}"
        # systematic: the jog-to-jog spread is small beside the error itself
        assert s["ratio_std"][a] < 0.5 * abs(r - 1.0), f"{a}: jogs should move consistently, spread {s['ratio_std'][a]}"
    assert s["rms_final_error_truth_m"] > 2e-4


def test_mocap_outage_coasts_and_recovers(tmp_path):
    s = run_experiment(PLANS / "outage_jog.toml", "closed-loop", out=tmp_path, progress=False)
    assert s["failure"] is None, s["failure"]
    (outage,) = s["outages"]
    assert outage["coasted"] and outage["recovered"] and outage["ok_fraction_after"] > 0.9, outage
    assert not outage["stopped_commanding"], outage
    assert outage["max_drift_truth_m"] < 1e-4, outage  # held position on the encoders
    assert s["rms_final_error_truth_m"] <= 1e-4, [st["final_error_truth_m"] for st in s["steps"]]


def test_a_taken_port_starts_the_run_again_on_new_ports(tmp_path, monkeypatch, capsys):
    import socket

    import programs.experiment as experiment
    from conftest import free_port_block

    # the first block handed out has its drives port (second in the mesh) taken as the source
    # port of a connection, as another process's outgoing zenoh link took one on CI
    first = free_port_block(len(experiment.MESH))
    peer = socket.socket()
    peer.bind(("127.0.0.1", 0))
    peer.listen()
    squatter = socket.socket()
    squatter.bind(("127.0.0.1", first + 1))
    squatter.connect(peer.getsockname())
    blocks = iter([first])
    monkeypatch.setattr(experiment, "free_port_block", lambda n, *kind: next(blocks, None) or free_port_block(n, *kind))
    plan = tmp_path / "one_jog.toml"
    plan.write_text('name = "one_jog"\nstart_pose = [0.0, 0.0, 1.17316, 0.0, 0.0, 0.0]\n'
                    'start_hold_s = 0.5\nhold_s = 0.5\n\n[[steps]]\njog_mm = [1.0, 0.0, 0.0]\n')
    try:
        s = run_experiment(plan, "open-loop", out=tmp_path / "run", progress=False)
    finally:
        squatter.close()
        peer.close()
    assert "was taken; starting again on new ports" in capsys.readouterr().err
    assert s["failure"] is None, s["failure"]
    assert s["plan_completed"] and len(s["steps"]) == 1
