"""rmw_zenoh graph tokens, GIDs and ROS 2 names (gatewayd/ros2graph.py, publish.ros2 in the
config). ``graph_cache_entity`` below is an independent port of how rmw_zenoh's graph cache reads
a token — ``liveliness::Entity::make(keyexpr)`` and ``keyexpr_to_qos`` in
rmw_zenoh_cpp/src/detail/liveliness_utils.cpp (ros2/rmw_zenoh 3411fdec) and
``_demangle_if_ros_type`` in graph_cache.cpp — used here and by test_ros2_mirror.py and
tests/hil/test_ros2_graph_hil.py."""
from __future__ import annotations


import pytest
import xxhash

from conftest import derived_config
from gatewayd import ros2graph

# rmw/types.h and rmw/time.h
INFINITE = (9223372036, 854775807)
RMW_ZENOH_DEFAULT_QOS = {"reliability": 1, "durability": 2, "history": 1, "depth": 42,
                         "deadline": INFINITE, "lifespan": INFINITE, "liveliness": 1,
                         "liveliness_lease": INFINITE}          # qos.cpp QoS::QoS()
QOS_HISTORY, QOS_RELIABILITY, QOS_DURABILITY = {0, 1, 2, 3}, {0, 1, 2, 3}, {0, 1, 2, 3}
QOS_LIVELINESS = {0, 1, 3, 4, 5}
ENTITIES = {"NN": "node", "MP": "publisher", "MS": "subscription", "SS": "service", "SC": "client"}


def _num(s: str, default):
    if s == "":
        return default
    if not s.isdigit():
        raise ValueError(f"non-numeric QoS component {s!r}")
    return int(s)


def keyexpr_to_qos(s: str) -> dict:
    d = RMW_ZENOH_DEFAULT_QOS
    parts = s.split(":")
    assert len(parts) >= 6, s
    hist, dl, ls, live = (parts[i].split(",") for i in (2, 3, 4, 5))
    assert len(hist) >= 2 and len(dl) >= 2 and len(ls) >= 2 and len(live) >= 3, s

    def enum(v: str, default: int, allowed: set) -> int:
        x = _num(v, default)
        assert x in allowed, f"QoS value {v!r} is not in rmw_zenoh's map"
        return x
    return {"reliability": enum(parts[0], d["reliability"], QOS_RELIABILITY),
            "durability": enum(parts[1], d["durability"], QOS_DURABILITY),
            "history": enum(hist[0], d["history"], QOS_HISTORY),
            "depth": _num(hist[1], d["depth"]),
            "deadline": (_num(dl[0], d["deadline"][0]), _num(dl[1], d["deadline"][1])),
            "lifespan": (_num(ls[0], d["lifespan"][0]), _num(ls[1], d["lifespan"][1])),
            "liveliness": enum(live[0], d["liveliness"], QOS_LIVELINESS),
            "liveliness_lease": (_num(live[1], d["liveliness_lease"][0]),
                                 _num(live[2], d["liveliness_lease"][1]))}


def demangle_if_ros_type(t: str) -> str:
    if not t.endswith("_") or "dds_::" not in t:
        return t
    i = t.index("dds_::")
    return t[:i].replace("::", "/") + t[i + len("dds_::"):-1]


def graph_cache_entity(keyexpr: str) -> dict:
    """A token as rmw_zenoh's Entity::make(keyexpr) reads it; AssertionError where it would
    refuse the token (and log "Received invalid liveliness token ...")."""
    parts = keyexpr.split("/")
    assert len(parts) >= 9, f"{len(parts)}/9 parts: {keyexpr}"
    assert all(parts), f"empty parts: {keyexpr}"
    assert parts[0] == "@ros2_lv", keyexpr
    assert parts[5] in ENTITIES, parts[5]
    e = {"domain_id": int(parts[1]), "zid": parts[2], "nid": parts[3], "id": parts[4],
         "kind": parts[5], "enclave": parts[6].replace("%", "/"),
         "namespace": parts[7].replace("%", "/"), "node": parts[8].replace("%", "/")}
    if parts[5] != "NN":
        assert len(parts) >= 13, f"{parts[5]} token without topic fields: {keyexpr}"
        e.update(topic=parts[9].replace("%", "/"), dds_type=parts[10].replace("%", "/"),
                 type_hash=parts[11].replace("%", "/"), qos=keyexpr_to_qos(parts[12]))
        e["type"] = demangle_if_ros_type(e["dds_type"])
        name = e["topic"]
        start = 1 if name[0] == "/" else 0
        end = len(name) - 1 if name[-1] == "/" else len(name)
        # TopicInfo's data key: <domain>/<name without leading/trailing '/'>/<type>/<hash>
        e["topic_keyexpr"] = f"{e['domain_id']}/{name[start:end]}/{e['dds_type']}/{e['type_hash']}"
    return e


# -- GID ---------------------------------------------------------------------------------------

# xxhash 4.1.0 (the xxHash library's Python binding): xxh3_128_hexdigest(bytes((i*131+7)%251
# for i in range(n))), one input per length class of XXH3 (0-16, 17-128, 129-240, long)
XXH3_VECTORS = [
    (0, "99aa06d3014798d86001c324468d497f"), (1, "495b62073ef70ca44c5cca45d0f4811f"),
    (3, "de0de73b78221781d079cb72d5dc8fe3"), (4, "2ec1f0e0927bbd72a7f588a0488a2ce1"),
    (8, "86352c64c51053a4f169e0e241e43d88"), (9, "2da82c32992eb47cecaf34715ab252db"),
    (16, "2ea9b26e0de3c1293ad9b09b55ff159d"), (17, "e98962a9feec88ce2aded60943cd42fc"),
    (32, "8dcf7ed3fd3a8e47991c78c7c6a2557b"), (33, "4c0b7c57bef56fe3f2d97aaed50d43b4"),
    (64, "fa68cbcaebaaaf6be208ac1527843170"), (65, "5bac047416b9eeebf0d783f4b56e908a"),
    (96, "d77cad3843de03e8b6f4f95c09890294"), (97, "76be9cf796cc0a11cd4ba5ba9f1ad9e2"),
    (128, "c2dbaea325ed4288a4623912aab4c938"), (129, "eac1039c6fbf7b8cf316461ff6b978d7"),
    (160, "5bd6629d71507b190b87b6b2cb3aae70"), (192, "b758e2f8b915aaa1c0355049690128b1"),
    (240, "4536dcb050ba614460a06c4f31468cc3"), (241, "b4125661642a66f9246c5fe4ed1436a3"),
    (1024, "4b8b4d51d1b23ed30b662daec235d4ca"), (1025, "1c489c9ad8646bff13d178f3e2b48e9e"),
    (1500, "22ddffc464ef2cd3fb3900f4409846aa"),
]


@pytest.mark.parametrize("n, hexdigest", XXH3_VECTORS)
def test_the_installed_xxhash_computes_stable_xxh3_128(n, hexdigest):
    """XXH3's output is fixed from xxHash 0.8.0 on (it changed before): rmw_zenoh's GIDs need
    that stable XXH3-128, in every length class a token key can fall in."""
    data = bytes((i * 131 + 7) % 251 for i in range(n))
    assert f"{xxhash.xxh3_128_intdigest(data):032x}" == hexdigest


def test_gid_is_the_xxh3_128_of_the_token_low_half_first():
    # rmw_zenoh copies XXH128_hash_t {low64, high64} into the 16-byte GID (liveliness_utils.cpp);
    # pinned: XXH3_128 of this key is 0x90e65d1871f88006_71ef690dffa0ce01 (xxhash 4.1.0, which
    # also agreed with the scalar port of xxHash this project carried before)
    key = "@ros2_lv/0/1f2e3d/0/1/MP/%/%arm7/gatewayd/%arm7%wrench%kf/x/y/::,10:,:,:,,"
    gid = ros2graph.entity_gid(key)
    assert gid.hex() == "01cea0ff0d69ef710680f871185de690"
    assert gid[:8] == (0x71EF690DFFA0CE01).to_bytes(8, "little")


# -- tokens --------------------------------------------------------------------------------------

def test_qos_string_leaves_rmw_zenoh_defaults_empty():
    assert ros2graph.qos_to_keyexpr(ros2graph.QoS()) == "::,:,:,:,,"
    assert ros2graph.qos_to_keyexpr(ros2graph.QoS(depth=10)) == "::,10:,:,:,,"
    q = ros2graph.QoS(reliability=2, durability=1, history=2, depth=5, deadline=(5, 0),
                      lifespan=(60, 3000), liveliness=3, liveliness_lease=(0, 0))
    s = ros2graph.qos_to_keyexpr(q)
    assert s == "2:1:2,5:5,0:60,3000:3,0,0"
    assert keyexpr_to_qos(s) == {"reliability": 2, "durability": 1, "history": 2, "depth": 5,
                                 "deadline": (5, 0), "lifespan": (60, 3000), "liveliness": 3,
                                 "liveliness_lease": (0, 0)}


def test_participant_tokens_read_back_field_by_field():
    p = ros2graph.Participant(7, "a1b2c3", "/lab/arm7", "gw", enclave="/secure/gw")
    topics = [("/lab/arm7/wrench/kf", "geometry_msgs::msg::dds_::WrenchStamped_", "RIHS01_" + "1" * 64),
              ("/lab/arm7/joint_states", "sensor_msgs::msg::dds_::JointState_", "TypeHashNotSupported")]
    for name, dds, h in topics:
        p.add_publisher(ros2graph.TopicInfo(name, dds, h, ros2graph.QoS(depth=3)), "unused")
    node, *pubs = [graph_cache_entity(k) for k in p.token_keys()]
    assert node == {"domain_id": 7, "zid": "a1b2c3", "nid": "0", "id": "0", "kind": "NN",
                    "enclave": "/secure/gw", "namespace": "/lab/arm7", "node": "gw"}
    assert [e["id"] for e in pubs] == ["1", "2"]
    for e, (name, dds, h) in zip(pubs, topics):
        assert {k: e[k] for k in ("domain_id", "zid", "nid", "kind", "enclave", "namespace", "node")} \
            == {**{k: node[k] for k in node if k != "id"}, "kind": "MP"}
        assert (e["topic"], e["dds_type"], e["type_hash"]) == (name, dds, h)
        assert e["qos"] == {**RMW_ZENOH_DEFAULT_QOS, "depth": 3}
        assert e["topic_keyexpr"] == f"7/{name[1:]}/{dds}/{h}"
    assert pubs[0]["type"] == "geometry_msgs/msg/WrenchStamped"
    assert pubs[1]["type"] == "sensor_msgs/msg/JointState"
    # one GID per entity, from its own token
    gids = [ep.gid for ep in p.endpoints]
    assert gids == [ros2graph.entity_gid(k) for k in p.token_keys()[1:]] and gids[0] != gids[1]


def test_graph_cache_port_refuses_what_rmw_zenoh_refuses():
    good = ros2graph.Participant(0, "ab", "/", "n").node_key
    assert graph_cache_entity(good)["namespace"] == "/"
    for bad in (good.replace("@ros2_lv", "@ros2"), good.replace("/NN/", "/XX/"),
                good.replace("/%/n", "//n"), "@ros2_lv/0/ab/0/1/MP/%/%/n/%t/T/H"):
        with pytest.raises(AssertionError):
            graph_cache_entity(bad)


# -- ROS 2 names ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name, ok", [
    ("/arm7/wrench/kf", True), ("/a", True), ("/", False), ("arm7/x", False), ("/a/", False),
    ("/a//b", False), ("/a/7b", False), ("/a-b", False), ("/a b", False), ("/a~b", False),
    ("/_a/b_", True), ("/" + "a" * 246, True), ("/" + "a" * 247, False), ("", False)])
def test_topic_names(name, ok):
    assert (ros2graph.topic_name_problem(name) is None) == ok


@pytest.mark.parametrize("ns, ok", [("/", True), ("/lab/arm7", True), ("lab", False),
                                    ("/lab/", False), ("/1lab", False), ("/" + "a" * 244, True),
                                    ("/" + "a" * 245, False)])
def test_namespaces(ns, ok):
    assert (ros2graph.namespace_problem(ns) is None) == ok


@pytest.mark.parametrize("name, ok", [("gatewayd", True), ("_gw2", True), ("2gw", False),
                                      ("gw-1", False), ("gw/1", False), ("", False),
                                      ("a" * 255, True), ("a" * 256, False)])
def test_node_names(name, ok):
    assert (ros2graph.node_name_problem(name) is None) == ok


def _bad_config(tmp_path, ros2: dict, robot: str | None = None, estimator: str | None = None):
    from gatewayd.errors import ConfigError
    from gatewayd.settings import load_settings

    def patch(d):
        d.setdefault("publish", {})["ros2"] = {"enabled": True, **ros2}
        if robot is not None:
            d["robot"] = robot
        if estimator is not None:
            d["estimators"][0]["name"] = estimator
    cfg = derived_config(tmp_path, zenoh_port=7, patch=patch)
    with pytest.raises(ConfigError) as ei:
        load_settings(cfg)
    lines = cfg.read_text().splitlines()
    return str(ei.value), lines, str(cfg)


@pytest.mark.parametrize("ros2, needle, what", [
    ({"namespace": "/lab/9arm"}, "namespace: /lab/9arm", "namespace"),
    ({"node_name": "gw-1"}, "node_name: gw-1", "node_name"),
    ({"enclave": "secure"}, "enclave: secure", "enclave"),
    ({"topic_prefix": "a//b"}, "topic_prefix: a//b", "topic_prefix"),
])
def test_bad_ros_names_in_the_config_are_file_line_errors(tmp_path, ros2, needle, what):
    msg, lines, path = _bad_config(tmp_path, ros2)
    line = next(i for i, s in enumerate(lines, 1) if s.strip() == needle)
    assert f"{path}:{line}: " in msg and what in msg and "ROS 2" in msg, msg


def test_estimator_and_robot_names_that_make_bad_topics_are_refused(tmp_path):
    msg, lines, path = _bad_config(tmp_path, {}, estimator="k-f")
    line = next(i for i, s in enumerate(lines, 1) if s.strip() in ("- name: k-f", "name: k-f"))
    assert f"{path}:{line}: publish.ros2: topic '/arm7/wrench/k-f' is not a valid ROS 2 topic" in msg
    msg, lines, path = _bad_config(tmp_path, {}, robot="arm-7")
    line = next(i for i, s in enumerate(lines, 1) if s.startswith("robot:"))
    assert f"{path}:{line}: publish.ros2: the default namespace '/arm-7'" in msg
    assert "set publish.ros2.namespace" in msg


def test_the_same_names_pass_with_the_mirror_off_or_a_namespace(tmp_path):
    from gatewayd.settings import load_settings

    def patch(d):
        d["robot"] = "arm-7"
        d.setdefault("publish", {})["ros2"] = {"enabled": True, "namespace": "/arm_7"}
    s = load_settings(derived_config(tmp_path, zenoh_port=7, patch=patch))
    assert s.publish.ros2.topic(s.robot, "joint_states") == "/arm_7/joint_states"
    s.publish.ros2.topic_prefix = "/"
    assert s.publish.ros2.topic(s.robot, "wrench/kf") == "/wrench/kf"
