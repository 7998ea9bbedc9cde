"""HIL: gatewayd beside an rmw_zenohd-style router on one host. A python-zenoh router stands in
for rmw_zenohd (on a free test port instead of 7447); `gatewayd run` listens on a port of its own
and connects to the router, `gatewayd sim` drives the arm; a Zenoh session connected only to the
router — where a ROS 2 node on rmw_zenoh_cpp would be — sees gatewayd's node and publisher
tokens (parsed as rmw_zenoh's graph cache does) and the WrenchStamped and JointState samples,
and sees the tokens go when the daemon stops."""
from __future__ import annotations

import importlib.util
import json
import threading

import pytest

from conftest import ROOT, derived_config, free_port, udp_bus, wait_until, zenoh_session

pytestmark = pytest.mark.hil
zenoh = pytest.importorskip("zenoh")
rosbags = pytest.importorskip("rosbags.typesys")

_spec = importlib.util.spec_from_file_location("ros2_graph_cache", ROOT / "tests" / "unit" / "test_ros2_graph.py")
graph = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(graph)


def _router(port: int):
    return zenoh_session("router", listen=[f"tcp/127.0.0.1:{port}"])


def _ros_side(port: int):
    return zenoh_session("client", connect=[f"tcp/127.0.0.1:{port}"])


def test_ros_side_of_a_router_sees_graph_and_samples(tmp_path, mcast, zport, procs):
    from rosbags.typesys import Stores, get_typestore

    from gatewayd.ros2graph import entity_gid
    ts = get_typestore(Stores.ROS2_JAZZY)
    gw_port = free_port()

    def patch(d):
        d["estimators"] = [e for e in d["estimators"] if e["name"] == "kf"]
        d["zenoh"]["connect"] = [f"tcp/127.0.0.1:{zport}"]       # the router (rmw_zenohd)
        d.setdefault("publish", {})["ros2"] = {"enabled": True, "domain_id": 9}
    cfg = derived_config(tmp_path, bus=udp_bus(mcast), zenoh_port=gw_port, patch=patch)
    router = _router(zport)
    ros = _ros_side(zport)
    got: dict[str, list[tuple[bytes, bytes]]] = {}
    lock = threading.Lock()

    def on(sample):
        with lock:
            got.setdefault(str(sample.key_expr), []).append(
                (sample.payload.to_bytes(), sample.attachment.to_bytes()))
    sub = ros.declare_subscriber("9/**", on)
    try:
        run = procs("run", "-c", str(cfg))
        sim = procs("sim", "-c", str(cfg))

        def tokens():
            keys = [str(r.ok.key_expr) for r in ros.liveliness().get("@ros2_lv/9/**", timeout=1.0)
                    if r.ok is not None]
            return keys if len(keys) == 3 else None
        keys = wait_until(tokens, "gatewayd's node and two publisher tokens via the router", 20,
                          info=lambda: f"daemon: {run.output[-1500:]}", poll=0.2)
        ents = {e["kind"] + e.get("topic", ""): e for e in map(graph.graph_cache_entity, keys)}
        assert set(ents) == {"NN", "MP/arm7/wrench/kf", "MP/arm7/joint_states"}
        meta = json.loads(next(r.ok.payload.to_bytes() for r in ros.get("gatewayd/arm7/meta", timeout=3.0)
                               if r.ok is not None))
        for e in ents.values():
            assert (e["domain_id"], e["zid"], e["nid"], e["namespace"], e["node"], e["enclave"]) == \
                (9, meta["zid"], ents["NN"]["id"], "/arm7", "gatewayd", "/")
        wrench, joints = ents["MP/arm7/wrench/kf"], ents["MP/arm7/joint_states"]
        assert (wrench["type"], joints["type"]) == ("geometry_msgs/msg/WrenchStamped",
                                                    "sensor_msgs/msg/JointState")

        def enough():
            with lock:
                return all(len(got.get(e["topic_keyexpr"], [])) >= 50 for e in (wrench, joints))
        wait_until(enough, "50 WrenchStamped and 50 JointState samples via the router", 20,
                   info=lambda: f"{ {k: len(v) for k, v in got.items()} }; sim: {sim.output[-1000:]}",
                   poll=0.1)
        with lock:
            w = list(got[wrench["topic_keyexpr"]])
            j = list(got[joints["topic_keyexpr"]])
        m = ts.deserialize_cdr(w[-1][0], "geometry_msgs/msg/WrenchStamped")
        assert m.header.frame_id == "tcp" and m.header.stamp.sec > 1_600_000_000
        js = ts.deserialize_cdr(j[-1][0], "sensor_msgs/msg/JointState")
        assert len(js.name) == len(js.position) == 7
        seqs = [int.from_bytes(a[:8], "little") for _, a in j]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))     # none lost on loopback
        assert {a[17:] for _, a in j} == {entity_gid(next(k for k in keys if "joint_states" in k))}

        # the daemon stops: its tokens leave the graph (ros2 node list forgets it)
        assert run.stop(10.0) == 0
        wait_until(lambda: not list(r for r in ros.liveliness().get("@ros2_lv/9/**", timeout=1.0)
                                    if r.ok is not None),
                   "the tokens to go with the daemon", 10, poll=0.2)
    finally:
        sub.undeclare()
        ros.close()
        router.close()
