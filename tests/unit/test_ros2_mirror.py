"""The ROS 2 mirror through the runtime: a replayed arm7 log with publish.ros2 on, every mirrored
WrenchStamped received over a real Zenoh session. rmw_zenoh's loss rule counts gaps per
publisher, so each topic must have a publisher GID of its own and a sequence that counts 1, 2, 3…
without gaps; the payloads decode with the CDR decoder."""
from __future__ import annotations

import threading
import time

import pytest

from conftest import ROOT, derived_config, free_port

zenoh = pytest.importorskip("zenoh")


def test_each_mirrored_topic_has_its_own_gid_and_sequence(tmp_path):
    from gatewayd import codec
    from gatewayd.replay import _LogClock, feed_log
    from gatewayd.runtime import Runtime
    from gatewayd.settings import load_settings
    from gatewayd.zenohio import build_config
    port = free_port()
    cfg = derived_config(tmp_path, zenoh_port=port,
                         patch=lambda d: d.setdefault("publish", {}).update({"ros2": {"enabled": True}}))
    s = load_settings(cfg)
    session = zenoh.open(build_config(s.zenoh, config_dir=s.config_dir))
    got: list[tuple[str, bytes, bytes]] = []
    lock = threading.Lock()

    def on(sample):
        with lock:
            got.append((str(sample.key_expr), bytes(sample.attachment.to_bytes()), sample.payload.to_bytes()))
    sub = session.declare_subscriber("0/**", on)
    clock = _LogClock()
    rt = Runtime(s, session=session, clock=clock, live=False)
    try:
        feed_log(rt, clock, str(ROOT / "tests" / "data" / "arm7_short.log"))
        time.sleep(0.5)
    finally:
        rt.stop()
        sub.undeclare()
        session.close()
    keys = sorted({k for k, _, _ in got})
    assert keys == sorted(rt.publisher.ros2_key(e.name) for e in rt.estimators) and len(keys) == 3
    gids = {}
    for key in keys:
        att = [codec.decode_rmw_zenoh_attachment(a) for k, a, _ in got if k == key]
        assert [a["seq"] for a in att] == list(range(1, len(att) + 1)), key   # no gaps, per topic
        assert len({a["gid"] for a in att}) == 1
        gids[key] = att[0]["gid"]
        for k, _, payload in got:
            if k == key:
                d = codec.decode_wrench_stamped_cdr(payload)
                assert d["frame"] == "tcp" and len(d["force"]) == 3
    assert len(set(gids.values())) == 3, "one publisher GID per topic"
