"""The lab router on loopback: mutual TLS, access control by certificate name, reconnects."""
import dataclasses
import time

import pytest
import zenoh

from tse_fb.access import ROLES, access_control, owner, publishers_read_by
from tse_fb.certs import make_certs
from tse_fb.config import ConfigError
from tse_fb.router import open_router
from tse_fb.sysconfig import SystemConfig, free_port, write_config
from tse_fb.transport import TlsConfig

PREFIX = "tse/tse1"


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    d = tmp_path_factory.mktemp("lab")
    make_certs(d / "certs", list(ROLES), ("127.0.0.1",), days=2)
    port = free_port()
    data = {"robot_file": "unused.toml",
            "zenoh": {"mode": "client", "connect": [f"tls/127.0.0.1:{port}"],
                      "tls": {"root_ca_certificate": "certs/ca.pem"}},
            "router": {"access_control": True,
                       "zenoh": {"listen": [f"tls/127.0.0.1:{port}"],
                                 "tls": {"certificate": "certs/router.pem", "private_key": "certs/router.key"}}}}
    for role in ROLES:
        data[role] = {"zenoh": {"tls": {"certificate": f"certs/{role}.pem", "private_key": f"certs/{role}.key"}}}
    return SystemConfig(write_config(data, d / "lab.toml")), port


def _open_with_timeout(zcfg, timeout_ms=1500):
    conf = zcfg.to_zenoh()
    conf.insert_json5("connect/timeout_ms", str(timeout_ms))
    conf.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(conf)


def _collect(session, key):
    got = []
    sub = session.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    return got, sub


def test_acl_tables_are_consistent():
    acl = access_control(PREFIX)
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids))
    assert acl["default_permission"] == "deny"
    for p in acl["policies"]:
        assert set(p["rules"]) <= set(ids)
    assert owner("drives/command") == "control" and owner("drives/state") == "drives"
    assert owner("mocap/markers") == "mocap" and owner("target") == "control" and owner("estop") is None
    assert publishers_read_by("drives") == ("control",)
    assert publishers_read_by("control") == ("drives", "mocap")


def test_only_the_owner_puts_and_the_router_denies_the_rest(lab):
    config, _ = lab
    router, _ = open_router(config)
    with router:
        drives = zenoh.open(config.zenoh("drives").to_zenoh())
        control = zenoh.open(config.zenoh("control").to_zenoh())
        mocap = zenoh.open(config.zenoh("mocap").to_zenoh())
        recorder = zenoh.open(config.zenoh("recorder").to_zenoh())
        try:
            recorded, s5 = _collect(recorder, f"{PREFIX}/**")
            commands, s1 = _collect(drives, f"{PREFIX}/drives/command")
            estops, s2 = _collect(drives, f"{PREFIX}/estop")
            states, s3 = _collect(control, f"{PREFIX}/drives/state")
            snooped, s4 = _collect(mocap, f"{PREFIX}/drives/command")  # mocap may not read commands
            time.sleep(0.5)
            control.put(f"{PREFIX}/drives/command", b"control")
            mocap.put(f"{PREFIX}/drives/command", b"mocap")        # another role's valid certificate
            recorder.put(f"{PREFIX}/drives/command", b"recorder")
            mocap.put(f"{PREFIX}/drives/state", b"forged state")
            drives.put(f"{PREFIX}/drives/state", b"state")
            mocap.put(f"{PREFIX}/estop", b"estop from mocap")      # any authenticated program
            time.sleep(0.5)
            assert commands == [b"control"]
            assert states == [b"state"]
            assert estops == [b"estop from mocap"]
            assert b"control" not in snooped  # (its own put it hears inside its session)
            assert sorted(set(recorded) - {b"recorder"}) == [b"control", b"estop from mocap", b"state"]  # reads all
        finally:
            for s in (drives, control, mocap, recorder):
                s.close()


def test_a_session_without_a_certificate_cannot_connect(lab):
    config, port = lab
    router, _ = open_router(config)
    with router:
        base = config.zenoh("control")
        no_cert = dataclasses.replace(base, tls=dataclasses.replace(base.tls, certificate="", private_key=""))
        with pytest.raises(zenoh.ZError):
            _open_with_timeout(no_cert)
        plain = dataclasses.replace(base, connect=(f"tcp/127.0.0.1:{port}",), tls=TlsConfig())
        with pytest.raises(zenoh.ZError):
            _open_with_timeout(plain)
        with _open_with_timeout(base) as s:  # the control's own certificate does
            assert list(s.info.routers_zid())


def test_clients_reconnect_to_a_restarted_router(lab):
    config, _ = lab
    router, _ = open_router(config)
    drives = zenoh.open(config.zenoh("drives").to_zenoh())
    control = zenoh.open(config.zenoh("control").to_zenoh())
    try:
        commands, _ = _collect(drives, f"{PREFIX}/drives/command")
        router.close()
        time.sleep(0.5)
        router, _ = open_router(config)
        t0 = time.monotonic()
        while not commands and time.monotonic() - t0 < 10:
            control.put(f"{PREFIX}/drives/command", b"x")
            time.sleep(0.05)
        assert commands, "the clients did not come back to the restarted router within 10 s"
    finally:
        drives.close()
        control.close()
        router.close()


def test_router_config_errors_name_the_problem(lab, tmp_path):
    config, port = lab
    data = dict(config.data)
    data["router"] = {"zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]}}
    bad = SystemConfig(config.path, data)
    with pytest.raises(ConfigError, match="not TLS"):
        open_router(bad)
    data = dict(config.data)
    data["drives"] = {"zenoh": {"tls": {"certificate": "certs/nope.pem", "private_key": "certs/drives.key"}}}
    with pytest.raises(ConfigError, match="drives.zenoh.tls.certificate = 'certs/nope.pem'"):
        SystemConfig(config.path, data).zenoh("drives")
