"""The mocap-source registry: a source registered from this file runs through the real bridge, unedited.

``ScriptedSource`` is what a new source (say Vicon) looks like: one class in its own
module declaring its kind, its ``[mocap.<kind>]`` table, how it is built from it and
what it counts as malformed. Nothing in ``bridges/`` names it.
"""
import ast
import dataclasses
import subprocess
import sys
import time

import numpy as np
import pytest

from bridges.mocap_bridge import MocapBridge, MocapConfig, load_config
from bridges.mocap_source import SOURCES, MocapSource, SourceFrame, lookup, register, sources
from tests.conftest import REPO, free_port_block, loopback_sessions, subprocess_env
from tse_fb.config import ConfigError, field, non_negative, positive
from tse_fb.messages import MarkerFrame, decode, now_ns
from tse_fb.sysconfig import SystemConfig, loopback_mesh, write_config
from tse_fb.transport import open_session

APEX_MOCAP_M = np.array([[0.1, 1.2, 0.0], [-0.05, 1.2, 0.0866], [-0.05, 1.2, -0.0866]])   # Motive frame, Y up


@dataclasses.dataclass(frozen=True)
class ScriptedConfig:
    """``[mocap.scripted]``: a plate stepping along Motive x, a few frames."""

    frames: int = field(doc="frames to emit", check=positive)        # no default: a required key
    first_frame: int = field(100, doc="frame number of the first frame", check=non_negative)
    step_m: float = field(0.001, doc="plate motion per frame along Motive x (m)")
    garbage_every: int = field(0, doc="refuse every this-many-th frame as garbage (0: none)", check=non_negative)
    period_s: float = field(0.0, doc="time between frames (s)", check=non_negative)


@register
class ScriptedSource(MocapSource):
    """Frames from a script: apex k of frame i at ``APEX_MOCAP_M[k] + (i * step_m, 0, 0)``, Motive frame."""

    kind = "scripted"
    config_class = ScriptedConfig
    malformed_kinds = frozenset({"garbage lines"})

    @classmethod
    def from_config(cls, cfg: ScriptedConfig, base_dir, log) -> "ScriptedSource":
        return cls(cfg, log)

    def __init__(self, cfg: ScriptedConfig, log):
        super().__init__(log)
        self.cfg = cfg

    def open(self):
        self.counts["opened"] += 1          # an event, not a malformed input: left out of malformed()

    def run(self, emit, stop):
        c = self.cfg
        for i in range(c.frames):
            if stop.wait(c.period_s) if c.period_s else stop.is_set():
                return
            if c.garbage_every and (i + 1) % c.garbage_every == 0:
                self.refuse("garbage lines", f"script line {i} is garbage")
                continue
            rx = now_ns()
            markers = tuple(map(tuple, (APEX_MOCAP_M + [i * c.step_m, 0.0, 0.0]).tolist()))
            emit(SourceFrame(c.first_frame + i, markers, (True, True, True), "mocap", rx, rx - 2_000_000))


@pytest.fixture(autouse=True, scope="module")
def _unregister_at_the_end():
    """Leave the registry as the other test files expect it (registered at import, gone after this file)."""
    yield
    SOURCES.pop(ScriptedSource.kind, None)


def scripted_markers_base(cfg: MocapConfig, i: int) -> np.ndarray:
    """Where the bridge must put frame ``i``'s apexes: mocap2base applied to the script's Motive positions."""
    return cfg.mocap2base.apply(APEX_MOCAP_M + [i * cfg.source_config().step_m, 0.0, 0.0])


def test_registered_source_runs_through_the_bridge():
    """From a config naming source = "scripted" to MarkerFrames on zenoh, through the real bridge."""
    sim = SystemConfig(REPO / "configs" / "sim.toml")
    # sim.toml as it is, but for the source: one key changed and one table added
    mocap = {**sim.data["mocap"], "source": "scripted", "scripted": {"frames": 12, "garbage_every": 5}}
    system = SystemConfig(sim.path, {**sim.data, "mocap": mocap})
    cfg = load_config(system)
    assert cfg.source == "scripted" and cfg.source_config() == ScriptedConfig(frames=12, garbage_every=5)
    assert not np.allclose(cfg.mocap2base.t, 0.0)             # a real transform, so the check below means something
    test, bridge_s = loopback_sessions(2)
    got = []
    sub = test.declare_subscriber("tse/tse1/mocap/markers", lambda s: got.append(decode(s.payload.to_bytes(),
                                                                                         MarkerFrame)))
    time.sleep(0.3)   # let the subscription reach the bridge's peer
    bridge = MocapBridge(cfg, bridge_s, base_dir=system.dir, log=lambda m: None)
    try:
        assert isinstance(bridge.source, ScriptedSource)
        bridge.start()
        assert bridge.wait(10.0), "the script did not end"
        end = time.monotonic() + 2.0
        while len(got) < 10 and time.monotonic() < end:
            time.sleep(0.02)
        stats = bridge.stats()
    finally:
        bridge.close()
        sub.undeclare()
        bridge_s.close()
        test.close()
    kept = [i for i in range(12) if (i + 1) % 5]               # frames 4 and 9 refused as garbage
    assert [f.frame_number for f in got] == [100 + i for i in kept]
    for i, f in zip(kept, got):
        assert f.source == "scripted" and f.valid == (True, True, True)
        assert np.allclose(f.markers_base_m, scripted_markers_base(cfg, i), atol=1e-12)
        assert f.received_ns - f.stamp_ns == 2_000_000
    # the source's own malformed kinds are what the bridge counts; its other counts are not
    assert bridge.source.counts == {"garbage lines": 2, "opened": 1}
    assert bridge.malformed() == 2 and stats["malformed_packets"] == 2
    assert stats["missing_frames"] == 2 and stats["frames_published"] == 10


def test_registered_source_from_the_command_line(tmp_path):
    """`tse-fb mocap CONFIG` in its own process: [mocap] modules imports this file, whose source then runs."""
    data = loopback_mesh(SystemConfig(REPO / "configs" / "sim.toml").data, free_port_block(5))
    data["robot_file"] = str(REPO / "configs" / "robot_reference.toml")
    data["mocap"] = {"source": "scripted", "modules": ["tests.test_mocap_registry"], "zenoh": data["mocap"]["zenoh"],
                     "scripted": {"frames": 40, "period_s": 0.02}}
    cfg_path = write_config(data, tmp_path / "sys.toml")
    test = open_session(SystemConfig(cfg_path).zenoh("recorder"))
    got = []
    sub = test.declare_subscriber("tse/tse1/mocap/markers", lambda s: got.append(decode(s.payload.to_bytes(),
                                                                                         MarkerFrame)))
    try:
        out = subprocess.run([sys.executable, "-m", "tse_fb", "mocap", str(cfg_path)], env=subprocess_env(),
                             capture_output=True, timeout=30)
        time.sleep(0.3)
    finally:
        sub.undeclare()
        test.close()
    assert out.returncode == 0, out.stderr.decode()
    assert [f.frame_number for f in got][-5:] == list(range(135, 140))
    assert all(f.source == "scripted" for f in got)


@pytest.mark.parametrize("table, message", [
    ({"source": "vicon"}, r"mocap.source = 'vicon' must be one of \['csv', 'mcap', 'natnet', 'scripted'\]"),
    ({"marker_ids": [65537, 65538, 65539]}, r"unknown key mocap.marker_ids = \[65537, 65538, 65539\] .*"
                                            r"; it is a key of \[mocap.natnet\]"),
    ({"accept_occluded": True}, r"unknown key mocap.accept_occluded = True .*; it is a key of \[mocap.natnet\]"),
    ({"server": "10.0.0.1"}, r"unknown key mocap.server = '10.0.0.1' .*; it is a key of \[mocap.natnet\]"),
    ({"frames": 3}, r"unknown key mocap.frames = 3 .*; it is a key of \[mocap.scripted\]"),
    ({"vicon": {"host": "10.0.0.2"}}, r"unknown key mocap.vicon = \{'host': '10.0.0.2'\} \(known: .*source.*"
                                      r"the source tables csv, mcap, natnet, scripted\)"),
    ({"source": "scripted", "scripted": {}}, r"missing key mocap.scripted.frames \(frames to emit\)"),
    ({"source": "scripted", "scripted": {"frames": 0}}, r"mocap.scripted.frames = 0 must be > 0"),
    ({"source": "scripted", "scripted": {"frames": "ten"}}, r"mocap.scripted.frames must be an integer, got 'ten'"),
    ({"scripted": {"frames": 3, "colour": "red"}}, r"unknown key mocap.scripted.colour = 'red' \(known: "),
    ({"scripted": 3}, r"mocap.scripted must be a table \(\[mocap.scripted\]\), got 3"),
    ({"natnet": {"marker_ids": [1, 2]}}, r"mocap.natnet.marker_ids = \[1, 2\] must be empty or list three"),
    ({"modules": ["tests.no_such_source_module"]}, r"mocap.modules: cannot import 'tests.no_such_source_module'"),
    ({"modules": ["not a module"]}, r"mocap.modules = \['not a module'\] must be dotted module names"),
])
def test_bad_mocap_tables_are_refused_by_name(table, message):
    with pytest.raises(ConfigError, match=message):
        MocapConfig.from_mapping(table, "mocap")


def test_shipped_configs_keep_natnet_keys_in_their_table():
    for name in ("sim", "lab"):
        raw = SystemConfig(REPO / "configs" / f"{name}.toml").raw("mocap")
        natnet_keys = {f.name for f in dataclasses.fields(lookup("natnet").config_class)}
        assert not natnet_keys & set(raw), name
        assert {"marker_ids", "rigid_body_name", "apex_members", "accept_occluded"} <= set(raw["natnet"]), name


def test_a_source_given_no_table_takes_its_defaults():
    cfg = MocapConfig.from_mapping({"source": "mcap"})
    assert cfg.tables == {} and cfg.source_config() == lookup("mcap").config_class()
    with pytest.raises(ConfigError, match="missing key mocap.scripted.frames"):
        MocapConfig.from_mapping({"source": "scripted", "scripted": {}})
    changed = cfg.with_source("csv", path="take.csv")
    assert changed.source == "csv" and changed.source_config().path == "take.csv" and cfg.source == "mcap"


def test_register_refuses_an_incomplete_source():
    def make(**attrs):
        base = {"kind": "half", "config_class": ScriptedConfig, "malformed_kinds": frozenset(),
                "from_config": classmethod(lambda cls, cfg, base_dir, log: cls(log))}
        return type("Half", (MocapSource,), {k: v for k, v in {**base, **attrs}.items() if v is not None})

    with pytest.raises(TypeError, match=r"Half must define its own from_config \(building it from \[mocap.half\]\)"):
        register(make(from_config=None))
    with pytest.raises(TypeError, match=r"Half.config_class = .* must be the dataclass of \[mocap.half\]"):
        register(make(config_class=None))
    with pytest.raises(TypeError, match=r"Half.kind = 'a-b' must be a name"):
        register(make(kind="a-b"))
    with pytest.raises(TypeError, match=r"Half.malformed_kinds = \('x',\) must be a frozenset"):
        register(make(malformed_kinds=("x",)))
    with pytest.raises(TypeError, match=r"kind 'natnet' of .*Half is already bridges.natnet_client.NatNetSource's"):
        register(make(kind="natnet"))
    assert "half" not in sources() and sources()["natnet"].__name__ == "NatNetSource"


def test_the_bridge_names_no_source():
    """bridges/mocap_bridge.py imports no source module and names no source class: the registry does."""
    text = (REPO / "bridges" / "mocap_bridge.py").read_text()
    imported = {n.module for n in ast.walk(ast.parse(text)) if isinstance(n, ast.ImportFrom) and n.module}
    assert imported & {"natnet_client", "mocap_replay", "bridges.natnet_client", "bridges.mocap_replay"} == set()
    for name in ("NatNetSource", "CsvReplaySource", "McapReplaySource", "NatNetConfig", "CsvReplayConfig",
                 "McapReplayConfig", "MALFORMED_KINDS"):
        assert name not in text, name
