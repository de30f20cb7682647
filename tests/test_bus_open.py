"""The lab config on a PC without the CAN adapter's driver: one line naming the interface, channel and
cause, exit 2 (issue 10, item 7)."""
import shutil
import subprocess
import sys

import pytest

from bridges.canopen_master import BusOpenError, CanBusConfig
from tests.conftest import REPO, subprocess_env


def lab_config(tmp_path, interface):
    for f in (REPO / "configs").glob("*.toml"):
        shutil.copy(f, tmp_path / f.name)
    text = (REPO / "configs" / "lab.toml").read_text()
    # loopback only: the bus fails first, but never let a session scout the LAN
    text = text.replace("multicast_scouting = true", 'multicast_scouting = false\nlisten = ["tcp/127.0.0.1:0"]')
    text = text.replace('can_interface = "kvaser"', f'can_interface = "{interface}"')
    assert f'can_interface = "{interface}"' in text and "multicast_scouting = false" in text
    path = tmp_path / f"lab_{interface}.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("interface, says", [("kvaser", "driver library is not installed"),
                                             ("nonsense", "python-can has no such interface")])
def test_drives_without_the_adapter_say_one_line_and_exit_2(tmp_path, interface, says):
    path = lab_config(tmp_path, interface)
    p = subprocess.run([sys.executable, "-m", "tse_fb", "drives", str(path)], capture_output=True, text=True,
                       timeout=60, env=subprocess_env(), cwd=tmp_path)
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert p.returncode == 2, p.stderr
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith(f"drives: cannot open CAN interface '{interface}' channel 0: "), lines[0]
    assert says in lines[0] and "Traceback" not in p.stderr


def test_bus_open_error_names_the_cause():
    with pytest.raises(BusOpenError, match=r"'nonsense' channel 'x': python-can has no such interface \(known: .*kvaser"):
        CanBusConfig(interface="nonsense", channel="x").open()
    with pytest.raises(BusOpenError, match=r"'kvaser' channel 0: its driver library is not installed on this PC.*"
                                           r"python-can said \w+Error"):
        CanBusConfig(interface="kvaser", channel=0).open()
