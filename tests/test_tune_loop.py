"""tse-fb tune's check through the real loop (programs/tune_check.py): the identified plant, the model check
against the log, the candidates, and keeping the current gains.

A short synthetic log (tse_fb.simlog, experiments/short_jog.toml) with a known plant keeps these to seconds;
the proof on the full simulation is benchmarks/proof_tune.py.
"""
import numpy as np
import pytest

from programs import tune_check
from programs.tune_check import AxisPlant, IdentifiedPlant, loop_verify
from tse_fb import kinematics
from tse_fb.feedback import Gains
from tse_fb.geometry import CENTRE_POSE, Geometry
from tse_fb.plan import Plan
from tse_fb.simlog import LoopPlant, write_log
from tse_fb.tune import tune


NOISE = (3e-5, 3e-5, 3e-5, 2.5e-3, 2.5e-3, 1.0e-3)
# z's dead band (150 um) is wider than the 0.1 mm settle tolerance: a reversing jog ends outside it
PLANT = LoopPlant(gain=(0.95, 0.96, 0.92, 0.97, 0.97, 1.0), delay_frames=2, pole=0.2, noise=NOISE,
                  backlash=(0.0, 0.0, 1.5e-4, 0.0, 0.0, 0.0))


def _plant(axes):
    geom = Geometry.reference()
    return IdentifiedPlant(geom, axes, kinematics.inverse(np.asarray(CENTRE_POSE), geom)), geom


def _slides(geom, dx=0.0, dz=0.0):
    p = np.asarray(CENTRE_POSE, float).copy()
    p[0] += dx
    p[2] += dz
    return kinematics.inverse(p, geom)


def test_identified_plant_delays_by_whole_syncs_and_no_more():
    x0 = CENTRE_POSE[0]
    plant, geom = _plant({0: AxisPlant(0.9, 0.9, 0.0, 0.0)})
    assert plant.update(_slides(geom, dx=1e-3))[0][0] - x0 == pytest.approx(0.9e-3, abs=1e-8)  # no extra delay
    plant, geom = _plant({0: AxisPlant(0.9, 0.9, 0.0, 0.02)})
    seen = [plant.update(_slides(geom, dx=1e-3))[0][0] - x0 for _ in range(4)]
    assert seen[:2] == pytest.approx([0.0, 0.0], abs=1e-9)       # two SYNCs (20 ms) late
    assert seen[2:] == pytest.approx([0.9e-3, 0.9e-3], abs=1e-8)


def test_identified_plant_loses_the_dead_band_on_a_reversal():
    z0 = CENTRE_POSE[2]
    plant, geom = _plant({2: AxisPlant(1.0, 1.0, 1e-4, 0.0)})
    up = plant.update(_slides(geom, dz=1e-3))[0][2] - z0        # the nut starts centred: half the band lost
    assert up == pytest.approx(1e-3 - 0.5e-4, abs=1e-8)
    down = plant.update(_slides(geom, dz=0.0))[0][2] - z0       # reversal: the whole band lost
    assert up - down == pytest.approx(1e-3 - 1e-4, abs=1e-8)


def test_identified_plant_moves_an_axis_by_its_couplings():
    z0 = CENTRE_POSE[2]
    plant, geom = _plant({2: AxisPlant(1.0, 1.0, 0.0, 0.0, (0.02, 0.0, 0.0, 0.0, 0.0, 0.0))})
    pose = plant.update(_slides(geom, dx=1e-3))[0]
    assert pose[2] - z0 == pytest.approx(0.02e-3, abs=1e-8)   # an x jog moves z by the coupling


PLAN_XZ = ('name = "xz"\nstart_pose = [0.0, 0.0, 1.17316, 0.0, 0.0, 0.0]\nstart_hold_s = 1.5\nhold_s = 1.0\n'
           + "".join(f"[[steps]]\njog_mm = {j}\n" for j in ([6.35, 0, 0], [-6.35, 0, 0], [0, 0, 6.35], [0, 0, -6.35])))


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    """A jog out and back along x and along z (with its 150 um band): each check through the loop is then
    about a second; a shorter Kp ladder keeps the tests to seconds (the proof runs the whole one)."""
    d = tmp_path_factory.mktemp("short")
    (d / "plan.toml").write_text(PLAN_XZ)
    write_log(d / "log.mcap", Plan.from_toml(d / "plan.toml"), 100.0, "closed-loop", Gains(kp=(10.0,) * 6), PLANT,
              seed=3)
    return d / "log.mcap"


@pytest.fixture(scope="module", autouse=True)
def short_ladder():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(tune_check, "KP_LADDER", (1.0, 2.0))
        yield


@pytest.fixture(scope="module")
def checked(short_log, tmp_path_factory):
    return tune(short_log.parent, out=tmp_path_factory.mktemp("t"), plot=False, axes=("x", "z"), verify=loop_verify)


def test_the_model_check_keeps_the_dead_band_where_it_reproduces_the_log(checked):
    """z's 150 um band decides its reversing jog: through the loop the model with it reproduces the measured
    jogs better than without it; x has none to keep."""
    z = checked["axes"]["z"]["check"]["loop"]
    x = checked["axes"]["x"]["check"]["loop"]
    assert z["dead_band_used"] and z["dead_band_m"] > 5e-5
    assert min(z["reproduction_rms_s_by_variant"][i] for i in (0, 2)) < min(
        z["reproduction_rms_s_by_variant"][i] for i in (1, 3))
    assert x["dead_band_m"] < 5e-5


def test_chosen_gains_are_predicted_faster_than_measured_or_the_current_kept(checked):
    for name, a in checked["axes"].items():
        chk = a["check"]
        if chk["kept_current"]:
            assert (chk["chosen"]["kp"], chk["chosen"]["ki"]) == (chk["current"]["kp"], chk["current"]["ki"]), name
            continue
        assert chk["chosen"]["settled_all"], name
        assert chk["chosen"]["predicted_worst_s"] <= chk["measured_worst_s"] + 1e-9, name
        assert chk["chosen"]["predicted_mean_s"] < chk["measured_mean_s"], name
        assert chk["chosen"]["predicted_overshoot_percent"] <= 8.0, name
    assert not all(a["check"]["kept_current"] for a in checked["axes"].values())  # the log leaves room
    steps = checked["axes"]["x"]["check"]["loop"]["run_predicted_step_settle_s"]
    assert len(steps) == 4


def test_an_axis_whose_dead_band_no_allowed_gain_closes_keeps_its_gains(short_log, tmp_path):
    """z's 150 um band exceeds the 0.1 mm tolerance: a reversing jog ends outside it until the feedback makes it
    up. At an 89.5 deg phase margin Kp is held below ~0.5 1/s (the loop's delay), far too slow for that
    against the run's Kp 10: tune keeps z's gains and says why."""
    result = tune(short_log.parent, out=tmp_path, plot=False, phase_margin=89.5, axes=("z",), verify=loop_verify)
    chk = result["axes"]["z"]["check"]
    assert chk["kept_current"]
    assert all(t["kp"] < 1.0 for t in chk["loop"]["tried"])
    assert "z keeps the current gains:" in result["table"]
    written = Gains.from_toml(tmp_path / "gains.toml")
    assert (written.kp[2], written.ki[2], written.ref_delay_s[2]) == (10.0, 0.0, 0.0)
