"""Geometry as config: the reference robot, the TOML round trip and its errors."""
import dataclasses
import math

import pytest

from tse_fb.config import ConfigError
from tse_fb.geometry import Geometry
from tse_fb.sysconfig import SystemConfig, loopback_mesh
from conftest import REPO


def test_reference_matches_kinematics_md():
    g = Geometry.reference()
    assert g.L == 1.651
    assert g.l0 == pytest.approx(0.0247 * 1.651, rel=1e-12)
    assert (g.lt, g.d) == (0.100, 0.300)
    assert math.degrees(g.alpha_min) == pytest.approx(13.5)
    assert math.degrees(g.alpha_max) == pytest.approx(81.5)
    assert (g.slide_min, g.slide_max) == (0.004, 0.0475)
    assert g.c == pytest.approx((1 - (1 / 0.0247) ** 2) / 4)
    # d = 2 gamma / sqrt(3) with gamma = 0.2598 m (docs/kinematics.md, "Reference geometry")
    assert 2 * 0.2598 / math.sqrt(3) == pytest.approx(g.d, abs=1e-4)


def test_geometry_is_immutable():
    g = Geometry.reference()
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.L = 2.0


def test_toml_round_trip(tmp_path):
    g = dataclasses.replace(Geometry.reference(), lt=0.1234, payload_kg=5.0)
    path = tmp_path / "robot.toml"
    g.to_toml(path)
    assert Geometry.from_toml(path) == g


def test_shipped_robot_file_is_the_reference():
    assert Geometry.from_toml(REPO / "configs" / "robot_reference.toml") == Geometry.reference()


def _write(tmp_path, text):
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return p


def _reference_text():
    return Geometry.reference().to_toml()


def test_missing_field_is_named(tmp_path):
    text = "\n".join(l for l in _reference_text().splitlines() if not l.startswith("lt ="))
    with pytest.raises(ConfigError, match=r"missing key robot\.lt"):
        Geometry.from_toml(_write(tmp_path, text))


def test_bad_value_is_named_with_value(tmp_path):
    text = _reference_text().replace("L = 1.651", "L = -1.0")
    with pytest.raises(ConfigError, match=r"robot\.L = -1\.0 must be > 0"):
        Geometry.from_toml(_write(tmp_path, text))


def test_wrong_type_is_named(tmp_path):
    text = _reference_text().replace("d = 0.3", 'd = "far"')
    with pytest.raises(ConfigError, match=r"robot\.d must be a number, got 'far'"):
        Geometry.from_toml(_write(tmp_path, text))


def test_unknown_key_is_refused(tmp_path):
    text = _reference_text().replace("d = 0.3", "d = 0.3\nlenght = 2.0")
    with pytest.raises(ConfigError, match=r"unknown key robot\.lenght = 2\.0"):
        Geometry.from_toml(_write(tmp_path, text))


def test_nested_actuator_errors(tmp_path):
    text = _reference_text().replace("direction = [1, 1, 1, 1, 1, 1]", "direction = [1, 1, 0, 1, 1, 1]")
    with pytest.raises(ConfigError, match=r"robot\.actuators\.direction = \[1, 1, 0, 1, 1, 1\] must be \+1 or -1"):
        Geometry.from_toml(_write(tmp_path, text))
    text = _reference_text().replace("node_ids = [1, 2, 3, 4, 5, 6]", "node_ids = [1, 2, 3]")
    with pytest.raises(ConfigError, match=r"robot\.actuators\.node_ids must have 6 elements, got 3"):
        Geometry.from_toml(_write(tmp_path, text))


def test_cross_field_check(tmp_path):
    text = _reference_text().replace("alpha_max_deg = 81.5", "alpha_max_deg = 95.0")
    with pytest.raises(ConfigError, match="alpha limits"):
        Geometry.from_toml(_write(tmp_path, text))
    text = _reference_text().replace("alpha_min_deg = 13.5", "alpha_min_deg = nan")
    with pytest.raises(ConfigError, match=r"robot\.alpha_min_deg must be a finite number, got nan"):
        Geometry.from_toml(_write(tmp_path, text))


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        Geometry.from_toml(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        Geometry.from_toml(_write(tmp_path, "L = = 3"))
    with pytest.raises(ConfigError, match=r"no \[robot\] table"):
        Geometry.from_toml(_write(tmp_path, "x = 1"))


def test_system_config_sections():
    cfg = SystemConfig(REPO / "configs" / "sim.toml")
    assert cfg.robot() == Geometry.reference()
    z = cfg.zenoh("control")
    assert z.prefix == "tse/tse1" and z.multicast_scouting is False
    assert z.listen == ("tcp/127.0.0.1:7464",)
    mesh = loopback_mesh(cfg.data, 20000, ("a", "b", "c"))
    assert mesh["b"]["zenoh"] == {"listen": ["tcp/127.0.0.1:20001"],
                                  "connect": ["tcp/127.0.0.1:20000", "tcp/127.0.0.1:20002"]}
    assert mesh["zenoh"]["multicast_scouting"] is False


def test_free_ports_are_below_the_ephemeral_range():
    # a port the kernel could also hand out as a connection's source port may be taken
    # between choice and bind (seen on CI); ours come from below that range, and are free
    import socket

    from tse_fb.sysconfig import _port_range, free_port, free_port_block
    lo, hi = _port_range()
    low = int(open("/proc/sys/net/ipv4/ip_local_port_range").read().split()[0])
    assert hi <= low or lo >= low
    for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
        port = free_port(kind)
        assert lo <= port < hi
        with socket.socket(socket.AF_INET, kind) as s:
            s.bind(("127.0.0.1", port))
    base = free_port_block(6)
    held = []
    try:
        for i in range(6):
            s = socket.socket()
            s.bind(("127.0.0.1", base + i))
            held.append(s)
    finally:
        for s in held:
            s.close()
    # the block is random, so two runs side by side do not collide
    assert len({free_port_block(6) for _ in range(5)}) > 1
