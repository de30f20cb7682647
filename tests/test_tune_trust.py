"""tse-fb tune on logs a lab would give it: axes from the data, the dead band, the self-check, bad logs.

Synthetic logs (tse_fb.simlog) with a known plant; the proof on the full simulation is
benchmarks/proof_tune.py.
"""
import dataclasses
import subprocess
import sys

import pytest

from tse_fb import simlog
from tse_fb.feedback import Gains
from tse_fb.identify import identify, load_run
from tse_fb.deadband import identify_dead_band
from tse_fb.plan import Plan
from tse_fb.simlog import LoopPlant, write_log
from tse_fb.tune import tune

from conftest import REPO, subprocess_env

SHORT = REPO / "experiments" / "short_jog.toml"
PAPER = REPO / "experiments" / "paper_jog.toml"
NOISE = (3e-5, 3e-5, 3e-5, 2.5e-3, 2.5e-3, 1.0e-3)
BACKLASH = LoopPlant(gain=(0.95, 0.96, 0.92, 0.97, 0.97, 1.0), delay_frames=2, pole=0.2, noise=NOISE,
                     backlash=(6e-5, 0.0, 1.2e-4, 0.0, 0.0, 0.0))


def _tune_cli(*argv, timeout=240):
    return subprocess.run([sys.executable, "-m", "tse_fb", "tune", *map(str, argv)], capture_output=True, text=True,
                          env=subprocess_env(), timeout=timeout)


@pytest.fixture(scope="module")
def paper_log(tmp_path_factory):
    """The paper's jogs (translations only) closed loop on a plant with a known dead band in x and z."""
    path = tmp_path_factory.mktemp("paper") / "log.mcap"
    write_log(path, Plan.from_toml(PAPER), 100.0, "closed-loop", Gains(kp=(10.0,) * 6), BACKLASH, seed=4)
    return path


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    """One jog out and back per axis: enough to tune, short enough for the check through the loop."""
    path = tmp_path_factory.mktemp("short") / "log.mcap"
    write_log(path, Plan.from_toml(SHORT), 100.0, "closed-loop", Gains(kp=(10.0,) * 6), BACKLASH, seed=4)
    return path


def test_axes_come_from_the_data_and_the_others_are_named(paper_log, tmp_path):
    result = tune(paper_log.parent, out=tmp_path, plot=False)
    assert set(result["axes"]) == {"x", "y", "z"}
    assert set(result["skipped_axes"]) == {"roll", "pitch", "yaw"}
    table = result["table"]
    for name in ("roll", "pitch", "yaw"):
        assert f"{name}: not tuned" in table
    assert f"--gains {tmp_path / 'gains.toml'}" in table
    assert max(len(line) for line in table.splitlines()[:8]) < 130  # a short table, not 215 columns


def test_dead_band_identified_within_its_uncertainty(paper_log):
    data = load_run(paper_log)
    ident = identify(data, ("x", "y", "z"))
    for i, name in enumerate("xyz"):
        band = identify_dead_band(data, ident.plant[name])
        assert band.width == pytest.approx(BACKLASH.backlash[i], abs=max(3 * band.width_se, 5e-6)), name
        assert band.gain_up == pytest.approx(BACKLASH.gain[i], abs=max(4 * band.gain_up_se, 0.003)), name
        assert band.gain_down == pytest.approx(BACKLASH.gain[i], abs=max(4 * band.gain_down_se, 0.003)), name
        assert band.reversals >= 2
    assert identify_dead_band(data, ident.plant["z"]).identified()
    assert not identify_dead_band(data, ident.plant["y"]).identified()


def test_tuned_gains_are_predicted_no_slower_than_measured(paper_log, tmp_path):
    result = tune(paper_log.parent, out=tmp_path, plot=False)
    for name, a in result["axes"].items():
        chk = a["check"]
        if chk["kept_current"]:
            assert chk["chosen"] == chk["current"], name
            continue
        assert chk["chosen"]["predicted_worst_s"] <= chk["measured_worst_s"] + 1e-9, name
        assert chk["chosen"]["settled_all"], name


def test_empty_log_is_named(tmp_path):
    (tmp_path / "log.mcap").write_bytes(b"")
    proc = _tune_cli(tmp_path, "--out", tmp_path / "t")
    assert proc.returncode == 2 and "empty (0 bytes)" in proc.stderr and "Traceback" not in proc.stderr


def test_truncated_log_says_so_and_what_is_usable(short_log, tmp_path):
    raw = short_log.read_bytes()
    cut = tmp_path / "cut90" / "log.mcap"
    cut.parent.mkdir()
    cut.write_bytes(raw[: int(0.9 * len(raw))])
    proc = _tune_cli(cut, "--out", tmp_path / "t90", "--no-plot")
    assert proc.returncode == 0, proc.stderr
    assert "truncated" in proc.stdout and "using the" in proc.stdout
    tiny = tmp_path / "cut1" / "log.mcap"
    tiny.parent.mkdir()
    tiny.write_bytes(raw[: int(0.01 * len(raw))])
    proc = _tune_cli(tiny, "--out", tmp_path / "t1", "--no-plot")
    assert proc.returncode == 2 and "truncated" in proc.stderr and "Traceback" not in proc.stderr


def test_log_of_another_robot_is_named(tmp_path, monkeypatch):
    monkeypatch.setattr(simlog, "PREFIX", "tse/other")
    path = tmp_path / "log.mcap"
    write_log(path, Plan.from_toml(SHORT), 100.0, "closed-loop", Gains(), dataclasses.replace(BACKLASH), seed=1)
    proc = _tune_cli(path, "--prefix", "tse/tse1", "--out", tmp_path / "t", "--no-plot")
    assert proc.returncode == 2 and "robot prefix tse/other" in proc.stderr and "Traceback" not in proc.stderr


def test_a_log_that_excites_nothing_is_refused_naming_every_axis(tmp_path):
    flat = tmp_path / "flat.toml"
    flat.write_text('name = "flat"\nstart_pose = [0.0, 0.0, 1.17316, 0.0, 0.0, 0.0]\nhold_s = 4.0\n'
                    '[[steps]]\njog_mm = [0.0, 0.0, 0.0]\n')
    path = tmp_path / "log.mcap"
    write_log(path, Plan.from_toml(flat), 100.0, "closed-loop", Gains(), BACKLASH, seed=1)
    proc = _tune_cli(path, "--out", tmp_path / "t", "--no-plot")
    assert proc.returncode == 2 and "no axis is excited enough" in proc.stderr
    assert all(f"axis {a}" in proc.stderr for a in ("x", "y", "z", "roll", "pitch", "yaw"))
