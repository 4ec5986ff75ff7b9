"""ZenohSettings: validation of the [zenoh] table, CLI overrides, the generated zenoh.Config."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kinestream.errors import ConfigError
from kinestream.zenoh_io import ZenohSettings, check_box_id

ROOT = Path(__file__).resolve().parents[2]


def _cfg(settings: ZenohSettings, key: str):
    return json.loads(settings.to_zenoh_config().get_json(key))


def test_defaults_are_a_local_router_without_multicast():
    s = ZenohSettings.from_table({}, "box1")
    assert s == ZenohSettings()
    assert s.mode == "router" and s.listen == ["tcp/127.0.0.1:7447"] and s.connect == []
    assert _cfg(s, "mode") == "router"
    assert _cfg(s, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _cfg(s, "connect/endpoints") == []
    assert _cfg(s, "scouting/multicast/enabled") is False
    assert _cfg(s, "scouting/delay") == 0
    assert _cfg(s, "transport/link/tx/lease") == 3000


def test_full_table():
    s = ZenohSettings.from_table(
        {"mode": "peer", "listen": "tcp/0.0.0.0:7448", "connect": ["tcp/10.0.0.2:7447"], "prefix": "lab/ks",
         "multicast_scouting": True, "lease_ms": 2000, "binary_angles": True, "queue_size": 64}, "b-2")
    assert s.listen == ["tcp/0.0.0.0:7448"] and s.connect == ["tcp/10.0.0.2:7447"]
    assert (s.prefix, s.lease_ms, s.binary_angles, s.queue_size) == ("lab/ks", 2000, True, 64)
    assert _cfg(s, "scouting/multicast/enabled") is True and _cfg(s, "mode") == "peer"
    assert _cfg(s, "transport/link/tx/lease") == 2000


def test_client_defaults_to_no_listen_and_needs_connect():
    s = ZenohSettings.from_table({"mode": "client", "connect": ["tcp/127.0.0.1:7447"]}, "box1")
    assert s.listen == []
    with pytest.raises(ConfigError, match=r"zenoh.connect: mode \"client\" needs at least one router"):
        ZenohSettings.from_table({"mode": "client"}, "box1")


@pytest.mark.parametrize(("table", "message"), [
    ({"mdoe": "peer"}, r"unknown key\(s\) mdoe; valid keys are mode, listen"),
    ({"mode": "server"}, r"zenoh.mode = 'server' is not valid; use one of router, peer, client"),
    ({"listen": ["127.0.0.1:7447"]}, r"zenoh.listen: '127.0.0.1:7447' is not a Zenoh endpoint"),
    ({"connect": ["http/host:80"]}, r"zenoh.connect: 'http/host:80' is not a Zenoh endpoint"),
    ({"listen": 7447}, r"zenoh.listen must be a list of endpoint strings"),
    ({"prefix": "ks/*"}, r"zenoh.prefix = 'ks/\*' is not a valid key"),
    ({"prefix": "/ks"}, r"zenoh.prefix = '/ks' is not a valid key"),
    ({"multicast_scouting": "no"}, r"zenoh.multicast_scouting = 'no' must be true or false"),
    ({"lease_ms": 10}, r"zenoh.lease_ms = 10 must be an integer between 500 and 600000"),
    ({"queue_size": True}, r"zenoh.queue_size = True must be an integer"),
])
def test_bad_tables_name_the_key_and_fix(table, message):
    with pytest.raises(ConfigError, match=message):
        ZenohSettings.from_table(table, "box1")


@pytest.mark.parametrize("box", ["", "a/b", "box*", "b x", None])
def test_bad_box_ids(box):
    with pytest.raises(ConfigError, match="cannot be used as a Zenoh key part"):
        check_box_id(box)
    with pytest.raises(ConfigError):
        ZenohSettings.from_table({}, box)


def test_overrides_replace_endpoints_only():
    base = ZenohSettings.from_table({"mode": "peer", "listen": ["tcp/127.0.0.1:7447"], "lease_ms": 4000}, "b")
    s = base.with_overrides(listen=["tcp/0.0.0.0:9000"])
    assert s.listen == ["tcp/0.0.0.0:9000"] and s.connect == [] and s.lease_ms == 4000 and s.mode == "peer"
    s2 = base.with_overrides(connect=["unixsock-stream//run/ks/z.sock"])
    assert s2.listen == base.listen and s2.connect == ["unixsock-stream//run/ks/z.sock"]
    assert base.with_overrides() == base
    with pytest.raises(ConfigError, match="--zenoh-listen: 'localhost' is not a Zenoh endpoint"):
        base.with_overrides(listen=["localhost"])
    client = ZenohSettings(mode="client", listen=[], connect=["tcp/127.0.0.1:7447"])
    with pytest.raises(ConfigError, match="--zenoh-connect: mode \"client\" needs"):
        client.with_overrides(connect=[])


def test_example_deploy_config_validates():
    from kinestream.config import load_config

    example = ROOT / "deploy" / "example.toml"
    if not example.exists():
        pytest.skip("deploy/example.toml not written yet")
    cfg = load_config(example, zenoh_validator=ZenohSettings.from_table)
    s = ZenohSettings.from_table(cfg.zenoh_table, cfg.box_id)
    assert s.multicast_scouting is False and s.mode in ("router", "peer", "client")
