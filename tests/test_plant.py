"""The simulated robot: a perfect plant is the model, the default plant misses
open-loop jogs the paper's way, and every plant TOML error names field and value."""
import dataclasses
import shutil

import numpy as np
import pytest

from bridges.plant import Plant, PlantConfig
from tse_fb import kinematics
from tse_fb.config import ConfigError
from tse_fb.geometry import CENTRE_POSE, Geometry
from conftest import REPO

GEOM = Geometry.reference()
CENTRE = np.asarray(CENTRE_POSE)
Q0 = kinematics.inverse(CENTRE, GEOM)
DEFAULT = REPO / "configs" / "plant_default.toml"
JOG_M = 0.00635
PATTERN = (1, 1, -1, -1, -1, -1, 1, 1)  # experiments/paper_jog.toml along each axis


def open_loop_jogs(plant: Plant, steps=10):
    """The paper's scheme (eq 19): q += J_I(p_des) dp from the model's known start; true motion per jog."""
    q, p_des = Q0.copy(), CENTRE.copy()
    ratios = np.zeros((3, len(PATTERN)))
    for axis in range(3):
        for k, sign in enumerate(PATTERN):
            dp = np.zeros(6)
            dp[axis] = sign * JOG_M
            before = plant.pose.copy()
            q_new = q + kinematics.inverse_jacobian(p_des, GEOM) @ dp
            for a in np.linspace(0.0, 1.0, steps + 1)[1:]:  # the slides move there in small steps
                plant.update(q + a * (q_new - q))
            q, p_des = q_new, p_des + dp
            ratios[axis, k] = (plant.pose - before)[axis] / dp[axis]
    return ratios


def test_perfect_plant_is_the_model():
    plant = Plant(PlantConfig(), Q0)
    q = Q0 + np.array([0.4, -0.2, 0.1, 0.3, -0.5, 0.2]) * 1e-3
    pose, q_true, markers = plant.update(q)
    assert np.allclose(q_true, q, atol=1e-15)
    assert np.allclose(pose, kinematics.forward(q, GEOM), atol=1e-10)
    assert np.allclose(markers, kinematics.markers(pose, GEOM), atol=1e-12)


def test_default_plant_misses_open_loop_jogs_consistently():
    plant = Plant(PlantConfig.from_toml(DEFAULT), Q0)
    assert np.linalg.norm(plant.pose[:3] - CENTRE[:3]) < 0.005  # near, not at, the centre
    ratios = open_loop_jogs(plant)
    mean, spread = ratios.mean(axis=1), ratios.std(axis=1)
    assert np.all((mean > 0.88) & (mean < 0.97)), mean       # the wrong amount, on every axis
    assert np.all(spread < 0.015), spread                      # the same wrong amount jog after jog
    assert min(abs(mean[0] - mean[1]), abs(mean[1] - mean[2]), abs(mean[0] - mean[2])) > 0.01, mean
    # the model alone (a perfect plant) is right to within the first-order error of a 6.35 mm jog
    perfect = open_loop_jogs(Plant(PlantConfig(), Q0)).mean(axis=1)
    assert np.all(np.abs(perfect - 1.0) < 0.01), perfect


def test_backlash_is_lost_on_reversal():
    b = 20e-6
    plant = Plant(PlantConfig(backlash_m=(b,) * 6), Q0)
    up = Q0 + 1e-3
    plant.update(up)
    _, s_up, _ = plant.update(up)
    _, s_back, _ = plant.update(up - 0.5e-3)
    assert np.allclose(s_up, up - b / 2)               # pushed from the middle of the dead band
    assert np.allclose(s_up - s_back, 0.5e-3 - b)       # reversing crosses the whole band first


def test_lead_and_zero_errors_on_the_slides():
    cfg = PlantConfig(lead_error=(-0.02,) * 6, zero_offset_m=(1e-4, 0, 0, 0, 0, -1e-4))
    plant = Plant(cfg, Q0)
    _, s, _ = plant.update(Q0 + 2e-3)
    assert np.allclose(s, Q0 + 2e-3 * 0.98 + np.array(cfg.zero_offset_m))


def test_sag_grows_with_height_and_payload():
    cfg = PlantConfig(sag_at_ref_m=0.004, sag_exponent=5.0)
    z = np.array([0.5, 0.9144, 1.17316, 1.5])
    sag = cfg.sag_m(z)
    assert np.all(np.diff(sag) > 0) and sag[2] == pytest.approx(0.004)
    heavy = dataclasses.replace(cfg, payload_kg=2 * cfg.sag_ref_payload_kg)
    assert heavy.sag_m(1.17316) == pytest.approx(0.008)
    plant = Plant(cfg, Q0)
    assert plant.pose[2] == pytest.approx(kinematics.forward(Q0, GEOM)[2] - 0.004, abs=1e-9)


def write_plant(tmp_path, text):
    path = tmp_path / "plant.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("text, message", [
    ("[plant]\nlead_error = [0.3, 0, 0, 0, 0, 0]\n", "plant.lead_error"),
    ("[plant]\nlead_error = [0.0, 0.0]\n", "plant.lead_error must have 6 elements"),
    ("[plant]\nbacklash_m = [-1e-6, 0, 0, 0, 0, 0]\n", "plant.backlash_m"),
    ("[plant]\nsag_at_ref_m = -0.001\n", "plant.sag_at_ref_m = -0.001"),
    ("[plant]\nL_error_m = 0.2\n", "plant.L_error_m = 0.2"),
    ("[plant]\nsag_exponent = 'steep'\n", "plant.sag_exponent must be a number, got 'steep'"),
    ("[plant]\nlead_eror = [0, 0, 0, 0, 0, 0]\n", "unknown key plant.lead_eror"),
    ("[plants]\n", "has no [plant] table"),
    ("[plant\n", "not valid TOML"),
])
def test_plant_toml_errors_name_field_and_value(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        PlantConfig.from_toml(write_plant(tmp_path, text))


def test_plant_geometry_error_is_a_config_error(tmp_path):
    cfg = PlantConfig(l0_error_m=-0.045)  # l0 would be negative
    with pytest.raises(ConfigError, match="plant.l0_error_m = -0.045 makes the perturbed geometry"):
        cfg.true_geometry(GEOM)


def test_default_plant_file_loads_with_its_comments(tmp_path):
    copy = tmp_path / "p.toml"
    shutil.copy(DEFAULT, copy)
    cfg = PlantConfig.from_toml(copy)
    assert cfg.lateral_compliance == (0.0, 0.02) and len(cfg.lead_error) == 6
