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
    assert ep(c, "listen") == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False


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
    assert ep(c, "connect") == ["tcp/127.0.0.1:7447"] and ep(c, "listen") == ["tcp/127.0.0.1:0"]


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
