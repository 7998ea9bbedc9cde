"""bench/latency.py's temp config (derive_config): what it changes loads as a daemon config —
every bus on its own udp_multicast group, Zenoh on the given port, and ``--ros2 on|off``."""
from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("latency_bench", ROOT / "bench" / "latency.py")
L = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(L)


def test_derive_config_sets_the_ros2_mirror_and_keeps_the_rest(tmp_path):
    from gatewayd.settings import load_settings
    src = ROOT / "config" / "arm7.yaml"
    for ros2, want in ((True, True), (False, False), (None, load_settings(src).publish.ros2.enabled)):
        d = tmp_path / str(ros2)
        d.mkdir()
        path, overrides, _ = L.derive_config(src, d, 47123, ros2=ros2)
        s = load_settings(path)                                   # the daemon would accept it
        assert s.publish.ros2.enabled is want, ros2
        assert s.zenoh.listen == ["tcp/127.0.0.1:47123"]
        assert all(b.interface == "udp_multicast" for b in s.buses.values())
        assert len(overrides) == len(s.buses) and [e.name for e in s.estimators] == \
            [e.name for e in load_settings(src).estimators]
