"""The ROS 2 mirror's message types: RIHS01 type hashes recomputed from the .msg definitions
(REP-2011: the type description — fields with type ids, capacities and nested type names, and
every referenced type sorted by name — as JSON, SHA-256), and the CDR payloads checked against an
independent implementation (rosbags): decoded by its deserializer and byte-equal to its
serializer."""
from __future__ import annotations

import hashlib
import json
import math

import pytest

from gatewayd import codec

rosbags = pytest.importorskip("rosbags.typesys")

# ros2/common_interfaces and rcl_interfaces, comments and constants dropped
MSGS = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/msg/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/msg/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/msg/Wrench": "Vector3 force\nVector3 torque",
    "geometry_msgs/msg/WrenchStamped": "std_msgs/Header header\nWrench wrench",
    "sensor_msgs/msg/JointState": ("std_msgs/Header header\nstring[] name\nfloat64[] position\n"
                                   "float64[] velocity\nfloat64[] effort"),
}
# type_description_interfaces/msg/FieldType
FIELD_TYPE = {"int8": 2, "uint8": 3, "int16": 4, "uint16": 5, "int32": 6, "uint32": 7,
              "int64": 8, "uint64": 9, "float32": 10, "float64": 11, "char": 13, "bool": 15,
              "byte": 16, "string": 17}
NESTED, UNBOUNDED_SEQUENCE = 1, 144


def _full_name(typ: str, pkg: str) -> str:
    if "/" in typ:
        p, n = typ.split("/")
        return f"{p}/msg/{n}"
    return f"{pkg}/msg/{typ}"


def _description(name: str) -> dict:
    pkg = name.split("/")[0]
    fields = []
    for line in MSGS[name].splitlines():
        typ, fname = line.split()
        seq = typ.endswith("[]")
        typ = typ.removesuffix("[]")
        if typ in FIELD_TYPE:
            tid, nested = FIELD_TYPE[typ], ""
        else:
            tid, nested = NESTED, _full_name(typ, pkg)
        fields.append({"name": fname, "type": {"type_id": tid + (UNBOUNDED_SEQUENCE if seq else 0),
                                               "capacity": 0, "string_capacity": 0,
                                               "nested_type_name": nested}})
    return {"type_name": name, "fields": fields}


def rihs01(name: str) -> str:
    refs: dict[str, dict] = {}

    def walk(n: str) -> None:
        for f in _description(n)["fields"]:
            sub = f["type"]["nested_type_name"]
            if sub and sub not in refs:
                refs[sub] = _description(sub)
                walk(sub)
    walk(name)
    doc = {"type_description": _description(name),
           "referenced_type_descriptions": [refs[k] for k in sorted(refs)]}
    text = json.dumps(doc, ensure_ascii=True, allow_nan=False, separators=(", ", ": "))
    return "RIHS01_" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def _store():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


@pytest.mark.parametrize("ros_type, const", [
    ("geometry_msgs/msg/WrenchStamped", codec.WRENCH_STAMPED_TYPE_HASH),
    ("sensor_msgs/msg/JointState", codec.JOINT_STATE_TYPE_HASH),
])
def test_type_hashes_are_the_rep2011_hashes_of_the_definitions(ros_type, const):
    assert rihs01(ros_type) == const
    assert _store().hash_rihs01(ros_type) == const          # and rosbags agrees


def test_hash_algorithm_sees_a_changed_definition():
    """The recomputation is sensitive: one field type changed gives another hash."""
    saved = MSGS["geometry_msgs/msg/Vector3"]
    try:
        MSGS["geometry_msgs/msg/Vector3"] = "float64 x\nfloat64 y\nfloat32 z"
        assert rihs01("geometry_msgs/msg/WrenchStamped") != codec.WRENCH_STAMPED_TYPE_HASH
    finally:
        MSGS["geometry_msgs/msg/Vector3"] = saved


def test_dds_type_names_match_rmw_zenoh_mangling():
    from gatewayd.ros2graph import dds_type_name
    assert dds_type_name("geometry_msgs/msg/WrenchStamped") == codec.WRENCH_STAMPED_DDS_TYPE
    assert dds_type_name("sensor_msgs/msg/JointState") == codec.JOINT_STATE_DDS_TYPE


@pytest.mark.parametrize("frame", ["", "tcp", "tool0", "a_much_longer_frame_name"])
def test_wrench_stamped_round_trips_through_rosbags(frame):
    ts = _store()
    t = 1_712_345_678.000123456
    payload = codec.wrench_stamped_cdr(t, frame, [1.5, -2.0, 3.25], [0.1, 0.2, -0.3])
    m = ts.deserialize_cdr(payload, "geometry_msgs/msg/WrenchStamped")
    assert m.header.frame_id == frame
    assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == codec._t_ns(t)
    f, tq = m.wrench.force, m.wrench.torque
    assert (f.x, f.y, f.z, tq.x, tq.y, tq.z) == (1.5, -2.0, 3.25, 0.1, 0.2, -0.3)
    assert bytes(ts.serialize_cdr(m, "geometry_msgs/msg/WrenchStamped")) == payload


@pytest.mark.parametrize("names", [["j1"], ["shoulder_pan", "b", "elbow", "w1", "w2", "w3", "w4"],
                                   ["a" * 9] * 3, []])
@pytest.mark.parametrize("frame", ["", "base_link"])
def test_joint_state_round_trips_through_rosbags(names, frame):
    ts = _store()
    n = len(names)
    q = [0.25 * i - 1.0 for i in range(n)]
    dq = [3.0 + i for i in range(n)]
    tau = [-0.5 * i for i in range(n)]
    t = 1_700_000_001.5
    enc = codec.JointStateCdr(names, frame)
    payload = enc.encode(t, q, dq, tau)
    assert len(payload) == enc.size
    m = ts.deserialize_cdr(payload, "sensor_msgs/msg/JointState")
    assert (m.header.frame_id, m.header.stamp.sec, m.header.stamp.nanosec) == (frame, 1_700_000_001,
                                                                               500_000_000)
    assert list(m.name) == names
    assert (list(m.position), list(m.velocity), list(m.effort)) == (q, dq, tau)
    assert bytes(ts.serialize_cdr(m, "sensor_msgs/msg/JointState")) == payload
    d = codec.decode_joint_state_cdr(payload)
    assert (d["name"], d["position"], d["velocity"], d["effort"], d["t"]) == (names, q, dq, tau, t)


def test_joint_state_without_effort_sends_nan_and_checks_sizes():
    enc = codec.JointStateCdr(["a", "b"])
    m = _store().deserialize_cdr(enc.encode(1.0, [1, 2], [3, 4]), "sensor_msgs/msg/JointState")
    assert all(math.isnan(x) for x in m.effort) and len(m.effort) == 2
    with pytest.raises(ValueError, match="position: expected 2 values"):
        enc.encode(1.0, [1, 2, 3], [3, 4])
    with pytest.raises(ValueError, match="NUL"):
        codec.JointStateCdr(["a\x00b"])
    with pytest.raises(codec.DecodeError):
        codec.decode_joint_state_cdr(enc.encode(1.0, [1, 2], [3, 4])[:-3])


def test_rmw_zenoh_key_of_a_joint_state_topic():
    assert (codec.rmw_zenoh_key(3, "/arm7/joint_states", codec.JOINT_STATE_TYPE_HASH,
                                codec.JOINT_STATE_DDS_TYPE)
            == f"3/arm7/joint_states/sensor_msgs::msg::dds_::JointState_/{codec.JOINT_STATE_TYPE_HASH}")
    assert codec.rmw_zenoh_key(0, "/a/b") == (f"0/a/b/geometry_msgs::msg::dds_::WrenchStamped_/"
                                             f"{codec.WRENCH_STAMPED_TYPE_HASH}")
