"""The ROS 2 mirror as a participant of rmw_zenoh's graph: one node, one publisher per topic.

rmw_zenoh (rmw_zenoh_cpp, ROS 2 Jazzy and later, Zenoh 1.x) finds nodes and endpoints only
through Zenoh liveliness tokens under ``@ros2_lv``; ``ros2 topic list/info/hz``, ``ros2 topic
echo`` without a type, ``ros2 bag record``, rviz and foxglove_bridge read that graph. This
module builds those tokens exactly as rmw_zenoh's ``liveliness::Entity`` does
(rmw_zenoh_cpp/src/detail/liveliness_utils.cpp, ros2/rmw_zenoh 3411fdec):

    @ros2_lv/<domain>/<zid>/<nid>/<id>/<NN|MP>/<enclave>/<namespace>/<node>
        [/<topic>/<dds type>/<type hash>/<qos>]       (publishers and other endpoints only)

``/`` inside a name is written ``%`` (``mangle_name``), so the enclave and namespace ``/`` are
``%``; ``<zid>`` is the session's Zenoh id as ``zenoh::Id::to_string()`` (Python's
``str(session.zid())``); ``<nid>`` and ``<id>`` are numbers unique in the session (the node's
own token has ``id == nid``); ``<qos>`` is ``qos_to_keyexpr``: each policy left empty when it
equals rmw_zenoh's default (qos.cpp). An entity's GID, which rmw_zenoh reports in ``ros2 topic
info -v`` and which every sample's attachment carries, is the XXH3-128 hash of its token key
(low 64 bits then high 64 bits, little-endian).

It also holds the ROS 2 name rules (rmw's validate_full_topic_name.c, validate_namespace.c,
validate_node_name.c, ros2/rmw 33118c9d) that the config is checked against.
Nothing here imports Zenoh or runs per cycle: tokens are declared once, at open.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import xxhash

ADMIN_SPACE = "@ros2_lv"
NODE = "NN"
PUBLISHER = "MP"

# rmw/types.h policy values
RELIABILITY_RELIABLE, RELIABILITY_BEST_EFFORT = 1, 2
DURABILITY_TRANSIENT_LOCAL, DURABILITY_VOLATILE = 1, 2
HISTORY_KEEP_LAST, HISTORY_KEEP_ALL = 1, 2
LIVELINESS_AUTOMATIC, LIVELINESS_MANUAL_BY_TOPIC = 1, 3
DURATION_INFINITE = (9223372036, 854775807)          # RMW_DURATION_INFINITE {sec, nsec}


@dataclass(frozen=True)
class QoS:
    """An rmw_qos_profile_t, as far as rmw_zenoh writes it into a token. The defaults are
    rmw_zenoh's ``QoS::default_qos()`` (qos.cpp): reliable, volatile, keep-last 42, infinite
    deadline, lifespan and lease, automatic liveliness."""
    reliability: int = RELIABILITY_RELIABLE
    durability: int = DURABILITY_VOLATILE
    history: int = HISTORY_KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] = DURATION_INFINITE
    lifespan: tuple[int, int] = DURATION_INFINITE
    liveliness: int = LIVELINESS_AUTOMATIC
    liveliness_lease: tuple[int, int] = DURATION_INFINITE


RMW_ZENOH_DEFAULT_QOS = QoS()


def qos_to_keyexpr(q: QoS, default: QoS = RMW_ZENOH_DEFAULT_QOS) -> str:
    """``<rel>:<dur>:<hist>,<depth>:<dl s>,<dl ns>:<ls s>,<ls ns>:<live>,<lease s>,<lease ns>``,
    each field empty where it equals rmw_zenoh's default (liveliness_utils.cpp qos_to_keyexpr)."""
    def f(v: Any, d: Any) -> str:
        return "" if v == d else str(v)
    return (f"{f(q.reliability, default.reliability)}:{f(q.durability, default.durability)}:"
            f"{f(q.history, default.history)},{f(q.depth, default.depth)}:"
            f"{f(q.deadline[0], default.deadline[0])},{f(q.deadline[1], default.deadline[1])}:"
            f"{f(q.lifespan[0], default.lifespan[0])},{f(q.lifespan[1], default.lifespan[1])}:"
            f"{f(q.liveliness, default.liveliness)},"
            f"{f(q.liveliness_lease[0], default.liveliness_lease[0])},"
            f"{f(q.liveliness_lease[1], default.liveliness_lease[1])}")


def mangle(name: str) -> str:
    """rmw_zenoh's ``mangle_name``: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Name`` → ``pkg::msg::dds_::Name_`` (rmw_zenoh's type_support_common.cpp), the
    type segment of data keys and tokens; graph tools show it demangled again."""
    pkg, sub, name = ros_type.split("/")
    return f"{pkg}::{sub}::dds_::{name}_"


@dataclass(frozen=True)
class TopicInfo:
    name: str                    # fully qualified ROS topic, e.g. /arm7/wrench/kf
    dds_type: str                # geometry_msgs::msg::dds_::WrenchStamped_
    type_hash: str               # RIHS01_<64 hex>, or TypeHashNotSupported (Humble)
    qos: QoS = RMW_ZENOH_DEFAULT_QOS


def entity_keyexpr(domain_id: int, zid: str, nid: str, eid: str, kind: str, enclave: str,
                   namespace: str, node: str, topic: TopicInfo | None = None) -> str:
    """The liveliness key of one entity, as rmw_zenoh's ``Entity`` constructor joins it."""
    parts = [ADMIN_SPACE, str(int(domain_id)), zid, nid, eid, kind, mangle(enclave),
             mangle(namespace), mangle(node)]
    if topic is not None:
        parts += [mangle(topic.name), mangle(topic.dds_type), mangle(topic.type_hash),
                  qos_to_keyexpr(topic.qos)]
    return "/".join(parts)


def entity_gid(keyexpr: str) -> bytes:
    """An entity's 16-byte GID: XXH3-128 of its token key, low64 then high64, little-endian."""
    return xxhash.xxh3_128_intdigest(keyexpr.encode("utf-8")).to_bytes(16, "little")


@dataclass
class Endpoint:
    """One mirrored topic: its token, GID and rmw_zenoh data key."""
    topic: TopicInfo
    eid: str
    token_key: str
    gid: bytes
    data_key: str


@dataclass
class Participant:
    """gatewayd's node in the ROS 2 graph of one Zenoh session, with its publishers.

    Build with the session's zid string, add publishers, then :meth:`declare` the tokens on the
    session (node first) and :meth:`undeclare` them at close. Ids count from 0 as rmw_zenoh's
    context does: the node is 0, the publishers 1, 2, …"""
    domain_id: int
    zid: str
    namespace: str
    node: str
    enclave: str = "/"
    nid: str = "0"
    endpoints: list[Endpoint] = field(default_factory=list)
    _tokens: list[Any] = field(default_factory=list, repr=False)

    @property
    def node_key(self) -> str:
        return entity_keyexpr(self.domain_id, self.zid, self.nid, self.nid, NODE, self.enclave,
                              self.namespace, self.node)

    def add_publisher(self, topic: TopicInfo, data_key: str) -> Endpoint:
        eid = str(int(self.nid) + 1 + len(self.endpoints))
        key = entity_keyexpr(self.domain_id, self.zid, self.nid, eid, PUBLISHER, self.enclave,
                             self.namespace, self.node, topic)
        ep = Endpoint(topic, eid, key, entity_gid(key), data_key)
        self.endpoints.append(ep)
        return ep

    def token_keys(self) -> list[str]:
        return [self.node_key] + [ep.token_key for ep in self.endpoints]

    def declare(self, session: Any) -> None:
        lv = session.liveliness()
        for key in self.token_keys():
            self._tokens.append(lv.declare_token(key))

    def undeclare(self) -> None:
        # endpoints before the node, as rmw_zenoh shuts them down
        for tok in reversed(self._tokens):
            try:
                tok.undeclare()
            except Exception:
                pass
        self._tokens.clear()


# --------------------------------------------------------------------------------------------
# ROS 2 name rules (ros2/rmw: validate_full_topic_name.c, validate_namespace.c,
# validate_node_name.c). Each returns None for a valid name, else the reason.
# --------------------------------------------------------------------------------------------

TOPIC_MAX_NAME_LENGTH = 255 - 8          # RMW_TOPIC_MAX_NAME_LENGTH
NAMESPACE_MAX_LENGTH = TOPIC_MAX_NAME_LENGTH - 2
NODE_NAME_MAX_LENGTH = 255
_ALLOWED_TOPIC = re.compile(r"[A-Za-z0-9_/]*")
_ALLOWED_NODE = re.compile(r"[A-Za-z0-9_]*")


def _topic_problem(name: str, *, check_length: bool = True) -> str | None:
    if not name:
        return "is empty"
    if name[0] != "/":
        return "must be absolute (start with '/')"
    if name[-1] == "/":
        return "must not end with '/'"
    m = _ALLOWED_TOPIC.match(name)
    if m.end() != len(name):
        return (f"contains {name[m.end()]!r} at index {m.end()} (allowed: letters, digits, "
                "'_' and '/')")
    for i in range(len(name) - 1):
        if name[i] == "/":
            if name[i + 1] == "/":
                return f"contains a repeated '/' at index {i + 1}"
            if name[i + 1].isdigit():
                return f"has a name token starting with a digit at index {i + 1}"
    if check_length and len(name) > TOPIC_MAX_NAME_LENGTH:
        return f"is {len(name)} characters long, longer than {TOPIC_MAX_NAME_LENGTH}"
    return None


def topic_name_problem(name: str) -> str | None:
    """rmw_validate_full_topic_name: a fully qualified topic name."""
    return _topic_problem(name)


def namespace_problem(ns: str) -> str | None:
    """rmw_validate_namespace: ``/`` or a fully qualified name up to 245 characters."""
    if ns == "/":
        return None
    p = _topic_problem(ns, check_length=False)
    if p is not None:
        return p
    if len(ns) > NAMESPACE_MAX_LENGTH:
        return f"is {len(ns)} characters long, longer than {NAMESPACE_MAX_LENGTH}"
    return None


def node_name_problem(name: str) -> str | None:
    """rmw_validate_node_name: letters, digits and '_', not starting with a digit."""
    if not name:
        return "is empty"
    m = _ALLOWED_NODE.match(name)
    if m.end() != len(name):
        return (f"contains {name[m.end()]!r} at index {m.end()} (allowed: letters, digits "
                "and '_')")
    if name[0].isdigit():
        return "must not start with a digit"
    if len(name) > NODE_NAME_MAX_LENGTH:
        return f"is {len(name)} characters long, longer than {NODE_NAME_MAX_LENGTH}"
    return None
