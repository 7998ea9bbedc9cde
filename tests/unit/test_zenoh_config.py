"""Zenoh session configuration: SPEC §4 defaults, JSON5 passthrough, command-line overrides."""
from __future__ import annotations

import json

from gatewayd.settings import ZenohSettings
from gatewayd.zenohio import build_config


def ep(cfg, which):
    return json.loads(cfg.get_json(f"{which}/endpoints"))


def test_defaults_are_loopback_peer_without_scouting():
    c = build_config(ZenohSettings())
    assert json.loads(c.get_json("mode")) == "peer"
    # not 7447: a Zenoh router or rmw_zenohd owns it on the same host (SPEC §4) …
    assert ep(c, "listen") == ["tcp/127.0.0.1:7450"]
    # … and the daemon connects to it, without waiting at start when none runs
    assert ep(c, "connect") == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("open/return_conditions/connect_scouted")) is False
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    # explicit connect endpoints (a fleet's router) are kept, and waited for at open
    c = build_config(ZenohSettings(connect=["tcp/10.0.0.2:7447"]))
    assert ep(c, "connect") == ["tcp/10.0.0.2:7447"]
    assert ep(build_config(ZenohSettings(connect=[])), "connect") == []


def test_json5_file_is_the_base_and_keys_override(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:17999"] },'
                 ' transport: { unicast: { max_links: 2 } } }')
    c = build_config(ZenohSettings(config_file="z.json5"), config_dir=str(tmp_path))
    assert ep(c, "listen") == ["tcp/127.0.0.1:17999"]
    assert json.loads(c.get_json("transport/unicast/max_links")) == 2
    c = build_config(ZenohSettings(config_file=str(f), listen=["tcp/127.0.0.1:18000"]))
    assert ep(c, "listen") == ["tcp/127.0.0.1:18000"]
    c = build_config(ZenohSettings(config_file=str(f)), listen=["tcp/127.0.0.1:18001"])
    assert ep(c, "listen") == ["tcp/127.0.0.1:18001"]
    # tools connect to where the daemon listens
    c = build_config(ZenohSettings(config_file=str(f)), role="client")
    assert ep(c, "connect") == ["tcp/127.0.0.1:17999"] and ep(c, "listen") == []
    c = build_config(ZenohSettings(), role="sim")
    assert ep(c, "connect") == ["tcp/127.0.0.1:7450", "tcp/127.0.0.1:7447"] and ep(c, "listen") == ["tcp/127.0.0.1:0"]
    # a tool of a daemon that connects nowhere does not look for the router either
    c = build_config(ZenohSettings(connect=[]), role="client")
    assert ep(c, "connect") == ["tcp/127.0.0.1:7450"]


def test_shipped_secure_profiles_parse():
    import zenoh
    from conftest import CONFIG
    from gatewayd.zenohio import check_protocols
    for name in ("zenoh-remote.json5", "zenoh-operator.json5", "zenoh-sim.json5"):
        cfg = zenoh.Config.from_file(str(CONFIG / name))
        check_protocols(cfg, name)                       # TLS-only files with TLS endpoints only


def test_a_tool_profile_with_a_forbidden_endpoint_is_refused():
    import pytest
    from conftest import CONFIG
    from gatewayd.zenohio import tool_config
    cfg = tool_config(str(CONFIG / "zenoh-operator.json5"), connect=["tls/localhost:7448"])
    assert "tls/localhost:7448" in cfg.get_json("connect/endpoints")
    with pytest.raises(ValueError, match="uses tcp, but transport.link.protocols allows only tls"):
        tool_config(str(CONFIG / "zenoh-operator.json5"), connect=["tcp/127.0.0.1:7447"])
    with pytest.raises(ValueError, match="not a Zenoh JSON5"):
        tool_config(str(CONFIG / "arm7.yaml"))
