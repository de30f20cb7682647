"""[motive_sim] and [mocap] config: the shipped files load, agree with each other, and bad values are named."""
import subprocess
import sys

import numpy as np
import pytest

from tse_fb.frames import MOTIVE2BASE_Y_UP, RigidTransform
from bridges.mocap_bridge import MocapConfig, load_config
from bridges.motive_sim import MotiveSimConfig
from tests.conftest import REPO, subprocess_env
from tse_fb.config import ConfigError
from tse_fb.sysconfig import SystemConfig


def _is_identity(t: RigidTransform):
    return np.allclose(t.R, np.eye(3), atol=1e-12) and np.allclose(t.t, 0.0, atol=1e-12)


def test_sim_config_true_and_calibrated_transforms_agree():
    cfg = SystemConfig(REPO / "configs" / "sim.toml")
    sim = cfg.section("motive_sim", MotiveSimConfig)
    mocap = load_config(cfg)
    assert _is_identity(mocap.mocap2base.compose(sim.base2motive))
    assert not np.allclose(sim.base2motive.t, 0.0)           # a real offset, so the test means something
    natnet = mocap.source_config("natnet")
    assert natnet.command_port == sim.command_port not in (1510, 1511)
    assert natnet.server == sim.host == "127.0.0.1" and not sim.multicast and not natnet.multicast
    # the defaults agree too (Motive Y up, no offset)
    assert _is_identity(MocapConfig().mocap2base.compose(MotiveSimConfig().base2motive))
    # Y up -> z up: Motive's up axis (y) is the base's z
    assert np.allclose(RigidTransform(MOTIVE2BASE_Y_UP).apply([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0])


def test_lab_config_has_a_mocap_table():
    mocap = load_config(SystemConfig(REPO / "configs" / "lab.toml"))
    assert mocap.source == "natnet" and mocap.source_config().command_port == 1510
    assert mocap.source_config().fixed_delay_s > 0             # Flex 3 cameras give no exposure stamps


@pytest.mark.parametrize("table, message", [
    ({"natnet": {"natnet_version": "2.0"}}, r"mocap.natnet.natnet_version = '2.0' is not a supported NatNet version"),
    ({"natnet": {"marker_ids": [65537, 65538]}}, r"mocap.natnet.marker_ids = \[65537, 65538\] must be empty or "
                                                 r"list three"),
    ({"natnet": {"apex_members": [1, 1, 2]}}, r"mocap.natnet.apex_members = \[1, 1, 2\] must be three different"),
    ({"mocap2base": {"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}}, r"must be a proper rotation"),
    ({"natnet": {"server": "motive.local"}}, r"mocap.natnet.server = 'motive.local' must be an IPv4 address"),
    ({"natnet": {"capture_time": "guess"}}, r"mocap.natnet.capture_time must be one of \['auto', 'fixed'\]"),
    ({"csv": {"speed": -1.0}}, r"mocap.csv.speed = -1.0 must be >= 0"),
    ({"frobnicate": 1}, r"unknown key mocap.frobnicate = 1"),
])
def test_bad_mocap_values_are_named(table, message):
    with pytest.raises(ConfigError, match=message):
        MocapConfig.from_mapping(table, "mocap")


def test_cli_bad_config_is_one_line_exit_2(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('robot_file = "%s"\n[mocap]\nsource = "vicon"\n' % (REPO / "configs" / "robot_reference.toml"))
    for cmd in ("mocap", "motive-sim"):
        text = path.read_text() + ("[motive_sim]\nrate_hz = 0.5\n" if cmd == "motive-sim" else "")
        path.write_text(text)
        out = subprocess.run([sys.executable, "-m", "tse_fb", cmd, str(path)], env=subprocess_env(),
                             capture_output=True, timeout=30)
        assert out.returncode == 2, out.stderr
        err = out.stderr.decode().strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err
        assert ("mocap.source = 'vicon'" in err) if cmd == "mocap" else ("motive_sim.rate_hz = 0.5" in err)
