"""The ROS 2 mirror through the runtime: a replayed arm7 log with publish.ros2 on; a second Zenoh
session (as a ROS 2 node on rmw_zenoh would be) receives every mirrored sample and reads the
graph tokens. rmw_zenoh's loss rule counts gaps per publisher, so each topic has a publisher
GID of its own — rmw_zenoh's, the hash of its token — and a sequence that counts 1, 2, 3…
without gaps; the tokens parse the way rmw_zenoh's graph cache parses them, field by field; the
payloads decode with rosbags."""
from __future__ import annotations

import struct
import threading
import time

import pytest

from conftest import ROOT, derived_config, free_port
from test_ros2_graph import RMW_ZENOH_DEFAULT_QOS, graph_cache_entity

zenoh = pytest.importorskip("zenoh")

ROS2 = {"enabled": True, "domain_id": 5, "namespace": "/lab/arm7", "node_name": "gw", "depth": 7}


def _replay(tmp_path, ros2: dict):
    from gatewayd.replay import _LogClock, feed_log
    from gatewayd.runtime import Runtime
    from gatewayd.settings import ZenohSettings, load_settings
    from gatewayd.zenohio import build_config
    port = free_port()
    cfg = derived_config(tmp_path, zenoh_port=port,
                         patch=lambda d: d.setdefault("publish", {}).update({"ros2": ros2}))
    s = load_settings(cfg)
    session = zenoh.open(build_config(s.zenoh, config_dir=s.config_dir))
    ros = zenoh.open(build_config(ZenohSettings(), connect=[f"tcp/127.0.0.1:{port}"], role="client"))
    got: list[tuple[str, bytes, bytes]] = []
    lock = threading.Lock()

    def on(sample):
        with lock:
            got.append((str(sample.key_expr), bytes(sample.attachment.to_bytes()), sample.payload.to_bytes()))
    sub = ros.declare_subscriber(f"{ros2.get('domain_id', 0)}/**", on)
    clock = _LogClock()
    rt = Runtime(s, session=session, clock=clock, live=False)
    try:
        feed_log(rt, clock, str(ROOT / "tests" / "data" / "arm7_short.log"))
        time.sleep(0.5)
        tokens = sorted(str(r.ok.key_expr) for r in
                        ros.liveliness().get(f"@ros2_lv/{ros2.get('domain_id', 0)}/**", timeout=2.0)
                        if r.ok is not None)
        zid = str(session.zid())
    finally:
        rt.stop()
        sub.undeclare()
        ros.close()
        session.close()
    return rt, got, tokens, zid


def test_mirrored_topics_tokens_gids_sequences_and_payloads(tmp_path):
    from rosbags.typesys import Stores, get_typestore

    from gatewayd import codec, ros2graph
    ts = get_typestore(Stores.ROS2_JAZZY)
    rt, got, tokens, zid = _replay(tmp_path, ROS2)
    pub = rt.publisher
    names = [e.name for e in rt.estimators]
    assert len(names) == 3

    # the graph: one node, one publisher per topic, as rmw_zenoh's graph cache reads them
    entities = [graph_cache_entity(k) for k in tokens]
    nodes = [e for e in entities if e["kind"] == "NN"]
    pubs = {e["topic"]: e for e in entities if e["kind"] == "MP"}
    assert len(nodes) == 1 and len(entities) == 1 + 3 + 1
    node = nodes[0]
    assert node == {"domain_id": 5, "zid": zid, "nid": node["id"], "id": node["id"], "kind": "NN",
                    "enclave": "/", "namespace": "/lab/arm7", "node": "gw"}
    assert zid == pub.zid                         # the zid meta names, too
    expected = {f"/lab/arm7/wrench/{n}": ("geometry_msgs/msg/WrenchStamped", pub.ros2_key(n))
                for n in names}
    expected["/lab/arm7/joint_states"] = ("sensor_msgs/msg/JointState", pub.ros2_joint_states_key())
    assert set(pubs) == set(expected)
    ids = {e["id"] for e in pubs.values()}
    assert len(ids) == 4 and node["id"] not in ids
    for topic, e in pubs.items():
        ros_type, data_key = expected[topic]
        assert {k: e[k] for k in ("domain_id", "zid", "nid", "enclave", "namespace", "node")} == \
            {"domain_id": 5, "zid": zid, "nid": node["nid"], "enclave": "/",
             "namespace": "/lab/arm7", "node": "gw"}
        assert e["type"] == ros_type and e["type_hash"] == ts.hash_rihs01(ros_type)
        assert e["qos"] == {**RMW_ZENOH_DEFAULT_QOS, "depth": 7}
        assert e["topic_keyexpr"] == data_key     # the key its samples arrive on

    # the samples: per topic one GID (its token's hash), sequence 1, 2, 3… and rosbags decodes them
    keys = sorted({k for k, _, _ in got})
    assert keys == sorted(d for _, d in expected.values())
    token_of = {e["topic_keyexpr"]: k for k, e in zip(tokens, entities) if e["kind"] == "MP"}
    gids = set()
    for key in keys:
        att = [codec.decode_rmw_zenoh_attachment(a) for k, a, _ in got if k == key]
        assert len(att) > 50, key
        assert [a["seq"] for a in att] == list(range(1, len(att) + 1)), key   # no gaps, per topic
        assert {a["gid"] for a in att} == {ros2graph.entity_gid(token_of[key])}, key
        gids.add(att[0]["gid"])
        for k, a, payload in (g for g in got if g[0] == key):
            if "WrenchStamped" in key:
                m = ts.deserialize_cdr(payload, "geometry_msgs/msg/WrenchStamped")
                assert m.header.frame_id == "tcp"
            else:
                m = ts.deserialize_cdr(payload, "sensor_msgs/msg/JointState")
                assert len(m.name) == len(m.position) == len(m.velocity) == len(m.effort) == 7
                assert list(m.name) == rt.state.groups["joints"].names
            t_ns = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            assert t_ns == struct.unpack_from("<q", a, 8)[0]    # attachment time = header stamp
    assert len(gids) == 4, "one publisher GID per topic"


def test_joints_mirror_can_be_off_and_humble_keys(tmp_path):
    from gatewayd import codec
    rt, got, tokens, _ = _replay(tmp_path, {"enabled": True, "joints": False, "humble": True})
    keys = {k for k, _, _ in got}
    assert keys == {rt.publisher.ros2_key(e.name) for e in rt.estimators}
    assert all(k.endswith("/" + codec.TYPE_HASH_NOT_SUPPORTED) and k.startswith("0/arm7/wrench/")
               for k in keys)
    entities = [graph_cache_entity(k) for k in tokens]
    assert sorted(e["kind"] for e in entities) == ["MP", "MP", "MP", "NN"]
    assert {e["namespace"] for e in entities} == {"/arm7"} and {e["node"] for e in entities} == {"gatewayd"}
    assert {e["type_hash"] for e in entities if e["kind"] == "MP"} == {codec.TYPE_HASH_NOT_SUPPORTED}
