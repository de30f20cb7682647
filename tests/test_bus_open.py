"""The lab config on a PC without the CAN adapter's driver: one line naming the interface, channel and
cause, exit 2 (issue 10, item 7)."""
import shutil
import subprocess
import sys

import pytest

from tse_fb.config import read_toml
from tse_fb.sysconfig import write_config

from bridges.canopen_master import BusOpenError, CanBusConfig
from tests.conftest import REPO, subprocess_env


def lab_config(tmp_path, interface):
    """configs/lab.toml with the given CAN interface; its network made loopback-only and plain (no router,
    no TLS): the test is about the CAN adapter, and the drive process opens its zenoh session first."""
    for f in (REPO / "configs").glob("*.toml"):
        shutil.copy(f, tmp_path / f.name)
    data = read_toml(REPO / "configs" / "lab.toml")

    def loopback(table):
        for key, value in list(table.items()):
            if not isinstance(value, dict):
                continue
            if key == "zenoh":  # the shared [zenoh] and every [<program>.zenoh]
                value.pop("tls", None)
                value.update(mode="peer", connect=[], listen=["tcp/127.0.0.1:0"], multicast_scouting=False)
            else:
                loopback(value)

    loopback(data)
    assert data["drives"]["can_interface"] == "kvaser"
    data["drives"]["can_interface"] = interface
    return write_config(data, tmp_path / f"lab_{interface}.toml")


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
