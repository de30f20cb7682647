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


# --- the plant's own robot, per-scissor errors (issue 14 item 4) ------------------------------------

def test_plant_truth_does_not_follow_the_system_robot_file(tmp_path):
    """A config whose robot_file is another robot changes the model, not the simulated robot."""
    from tse_fb.sysconfig import SystemConfig
    other = Geometry.reference()
    other = dataclasses.replace(other, L=other.L + 0.01, d=other.d - 0.002,
                                actuators=dataclasses.replace(other.actuators, zero_counts=(100,) * 6))
    robot = tmp_path / "calibrated.toml"
    other.to_toml(robot)
    data = {"robot_file": str(robot), "drives": {"plant_file": str(DEFAULT)}}
    system = SystemConfig(tmp_path / "c.toml", data)
    assert system.robot().L != GEOM.L
    plant = Plant(PlantConfig.from_toml(system.resolve(data["drives"]["plant_file"])))
    reference = Plant(PlantConfig.from_toml(DEFAULT))
    assert plant.robot == GEOM and plant.geometry == reference.geometry
    counts = reference.counts_from_slides(Q0 + 1e-3)
    assert np.array_equal(plant.update(plant.slides_from_counts(counts))[0],
                          reference.update(reference.slides_from_counts(counts))[0])
    # the plant counts with its own robot's actuators, not the config's zero_counts
    assert np.allclose(plant.slides_from_counts(counts), Q0 + 1e-3, atol=1e-6)


def test_plant_robot_file_in_the_plant_toml(tmp_path):
    robot = dataclasses.replace(GEOM, L=GEOM.L - 0.02)
    robot.to_toml(tmp_path / "mine.toml")
    path = write_plant(tmp_path, '[plant]\nrobot_file = "mine.toml"\nL_error_m = 0.005\n')
    plant = Plant(PlantConfig.from_toml(path))
    assert plant.geometry.scissor_L(1) == pytest.approx(GEOM.L - 0.02 + 0.005)
    with pytest.raises(ConfigError, match="does not exist"):
        Plant(PlantConfig.from_toml(write_plant(tmp_path, '[plant]\nrobot_file = "none.toml"\n')))


def test_single_value_keys_equal_the_same_value_per_scissor():
    one = PlantConfig(L_error_m=-0.015, l0_error_m=0.0006, d_error_m=-0.004)
    three = PlantConfig(L_error_m=(-0.015,) * 3, l0_error_m=(0.0006,) * 3, d_error_m=(-0.004,) * 3)
    assert one.true_geometry(GEOM) == three.true_geometry(GEOM)


def _constraints_by_hand(pose, q, L, l0, origin, dir_a, dir_b, apex_plate):
    """eq 13 and 17 per scissor written without the scissor frame, from the slide lines
    A = O + sA a, B = O + sB b: |C-A|^2 - |C-B|^2 and L^2 + c |A-B|^2 - |C-A|^2 (6,)."""
    from tse_fb.frames import matrix_from_euler_xyz
    R = matrix_from_euler_xyz(pose[3:])
    out = []
    for i in range(3):
        C = pose[:3] + R @ apex_plate[i]
        A, B = origin[i] + q[2 * i] * dir_a[i], origin[i] + q[2 * i + 1] * dir_b[i]
        c = (1 - (L[i] / l0[i]) ** 2) / 4
        out += [np.sum((C - A) ** 2) - np.sum((C - B) ** 2), L[i] ** 2 + c * np.sum((A - B) ** 2) - np.sum((C - A) ** 2)]
    return np.array(out)


def test_per_scissor_errors_move_the_truth_as_their_forward_kinematics():
    """Each scissor's own L, l0, placement, slide yaw and tilt, and markers: the plant's true robot is one
    Geometry with [robot.scissors] errors, and its true pose satisfies eq 13 and 17 written independently
    (slide lines as base-frame lines, the slide plane turned by the stated angles)."""
    from tse_fb.frames import matrix_from_euler_xyz
    yaw, pitch, roll = (0.002, 0.0, -0.001), (0.0, 0.001, -0.002), (0.0015, 0.0, 0.0)
    cfg = PlantConfig(L_error_m=(-0.01, 0.004, 0.0), l0_error_m=(0.0, 0.0003, -0.0002), d_error_m=(0.002, 0, -0.001),
                      lt_error_m=(0.0, 0.0004, 0.0),
                      base_offset_m=((0.001, -0.002, 0.0), (0.0, 0.0, 0.0005), (-0.001, 0.0, 0.0)),
                      slide_yaw_error_rad=yaw, slide_pitch_error_rad=pitch, slide_roll_error_rad=roll,
                      marker_offset_error_m=((0.0005, 0, 0), (0, 0, 0), (0, -0.0003, 0.0002)))
    plant = Plant(cfg, Q0)
    g = plant.geometry
    assert [g.scissor_L(i) for i in range(3)] == pytest.approx(GEOM.L + np.array([-0.01, 0.004, 0.0]))
    # the same robot by hand: slide lines at +-30 deg from the outward u_i, turned by yaw about z, the
    # plane turned by pitch about x_i and roll about u_i (rotation matrices built independently)
    th = np.radians([0.0, 240.0, 120.0])
    origin, dir_a, dir_b, apex = [], [], [], []
    for i in range(3):
        Rz = matrix_from_euler_xyz((0.0, 0.0, th[i] + yaw[i] - np.pi / 2))  # local x_i, y_i = u_i, z
        local = Rz @ _rot_about(np.array([1.0, 0, 0]), pitch[i]) @ _rot_about(np.array([0, 1.0, 0]), roll[i])
        dir_a.append(local @ [np.cos(np.pi / 6), 0.5, 0.0])
        dir_b.append(local @ [-np.cos(np.pi / 6), 0.5, 0.0])
        u = np.array([np.cos(th[i]), np.sin(th[i]), 0.0])
        origin.append((GEOM.d + cfg.d_error_m[i]) * u + np.asarray(cfg.base_offset_m[i]))
        apex.append((GEOM.lt + cfg.lt_error_m[i]) * np.array([np.cos(th[i]), np.sin(th[i]), 0.0]))
    L = GEOM.L + np.asarray(cfg.L_error_m)
    l0 = GEOM.l0 + np.asarray(cfg.l0_error_m)
    q = Q0 + np.array([0.4, -0.2, 0.1, 0.3, -0.5, 0.2]) * 1e-3
    pose, q_true, markers = plant.update(q)
    r = _constraints_by_hand(pose, q_true, L, l0, origin, dir_a, dir_b, apex)
    assert np.abs(r).max() < 1e-11, r
    R = matrix_from_euler_xyz(pose[3:])
    mk = np.asarray(GEOM.marker_offsets_plate) + np.asarray(cfg.marker_offset_error_m)
    assert np.allclose(markers, [pose[:3] + R @ (apex[i] + mk[i]) for i in range(3)], atol=1e-15)
    # the tilt matters: without it the same slides give another pose
    flat = Plant(dataclasses.replace(cfg, slide_pitch_error_rad=0.0, slide_roll_error_rad=0.0), Q0).update(q)[0]
    assert np.linalg.norm(flat[:3] - pose[:3]) > 1e-5
    # the errors move the plate by millimetres from the symmetric plant's pose
    sym = Plant(PlantConfig(), Q0).update(q)[0]
    assert 1e-4 < np.linalg.norm(pose[:3] - sym[:3]) < 0.05
    # only scissor 1 longer: the plate tilts away from scissor 1 (it rises on the +x side)
    tall = Plant(PlantConfig(L_error_m=(0.005, 0.0, 0.0)), Q0).update(Q0)[0]
    assert tall[4] < -1e-4 and tall[2] > CENTRE[2]


def _rot_about(axis, angle):
    """Rodrigues rotation matrix about a unit axis."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


@pytest.mark.parametrize("text, message", [
    ("[plant]\nL_error_m = [0.0, 0.2, 0.0]\n", r"plant.L_error_m = \[0.0, 0.2, 0.0\] must be smaller"),
    ("[plant]\nd_error_m = [0.0, 0.0]\n", "plant.d_error_m must have 3 elements"),
    ("[plant]\nslide_yaw_error_rad = [0.1, 0, 0]\n", "plant.slide_yaw_error_rad"),
    ("[plant]\nslide_pitch_error_rad = [0, 0, 0, 0, 0, 0]\n", "plant.slide_pitch_error_rad"),
    ("[plant]\nbase_offset_m = [[0, 0, 0.06], [0, 0, 0], [0, 0, 0]]\n", "plant.base_offset_m"),
    ("[registration]\nrotation_deg = [1, 2]\n[plant]\n", "registration.rotation_deg must have 3 elements"),
])
def test_per_scissor_toml_errors_name_field_and_value(tmp_path, text, message):
    from bridges.plant import Registration
    with pytest.raises(ConfigError, match=message):
        path = write_plant(tmp_path, text)
        PlantConfig.from_toml(path)
        Registration.from_toml(path)
