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
import struct
from dataclasses import dataclass, field
from typing import Any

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
    lo, hi = xxh3_128(keyexpr.encode("utf-8"))
    return struct.pack("<QQ", lo, hi)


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


# --------------------------------------------------------------------------------------------
# XXH3-128 (seed 0, default secret), as rmw_zenoh's simplified_xxhash3.cpp computes it: the
# portable scalar path of xxHash (Cyan4973/xxHash 8ffd354c). Run once per token, at open.
# --------------------------------------------------------------------------------------------

_M64 = (1 << 64) - 1
_P32_1, _P32_2, _P32_3 = 0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D
_P64_1, _P64_2, _P64_3 = 0x9E3779B185EBCA87, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9
_P64_4, _P64_5 = 0x85EBCA77C2B2AE63, 0x27D4EB2F165667C5
_PRIME_MX1, _PRIME_MX2 = 0x165667919E3779F9, 0x9FB21C651E98DF25
_SECRET = bytes.fromhex(
    "b8fe6c3923a44bbe7c01812cf721ad1cded46de9839097db7240a4a4b7b3671f"
    "cb79e64eccc0e578825ad07dccff7221b8084674f743248ee03590e6813a264c"
    "3c2852bb91c300cb88d0658b1b532ea371644897a20df94e3819ef46a9deacd8"
    "a8fa763fe39c343ff9dcbbc7c70b4f1d8a51e04bcdb45931c89f7ec9d9787364"
    "eac5ac8334d3ebc3c581a0fffa1363eb170ddd51b7f0da49d316552629d4689e"
    "2b16be587d47a1fc8ff8b8d17ad031ce45cb3a8f95160428afd7fbcabb4b407e")
assert len(_SECRET) == 192
_STRIPE, _ACC_NB, _CONSUME = 64, 8, 8


def _r64(b: bytes, i: int) -> int:
    return int.from_bytes(b[i:i + 8], "little")


def _r32(b: bytes, i: int) -> int:
    return int.from_bytes(b[i:i + 4], "little")


def _mul128(a: int, b: int) -> tuple[int, int]:
    p = a * b
    return p & _M64, p >> 64


def _fold64(a: int, b: int) -> int:
    lo, hi = _mul128(a, b)
    return lo ^ hi


def _avalanche(h: int) -> int:
    h ^= h >> 37
    h = (h * _PRIME_MX1) & _M64
    return h ^ (h >> 32)


def _xxh64_avalanche(h: int) -> int:
    h ^= h >> 33
    h = (h * _P64_2) & _M64
    h ^= h >> 29
    h = (h * _P64_3) & _M64
    return h ^ (h >> 32)


def _swap64(x: int) -> int:
    return int.from_bytes(x.to_bytes(8, "little"), "big")


def _swap32(x: int) -> int:
    return int.from_bytes(x.to_bytes(4, "little"), "big")


def _mix16(b: bytes, i: int, s: int) -> int:
    return _fold64(_r64(b, i) ^ _r64(_SECRET, s), _r64(b, i + 8) ^ _r64(_SECRET, s + 8))


def _mix32(lo: int, hi: int, b: bytes, i1: int, i2: int, s: int) -> tuple[int, int]:
    lo = (lo + _mix16(b, i1, s)) & _M64
    lo ^= (_r64(b, i2) + _r64(b, i2 + 8)) & _M64
    hi = (hi + _mix16(b, i2, s + 16)) & _M64
    hi ^= (_r64(b, i1) + _r64(b, i1 + 8)) & _M64
    return lo, hi


def _finish_mid(lo: int, hi: int, n: int) -> tuple[int, int]:
    h_lo = (lo + hi) & _M64
    h_hi = (lo * _P64_1 + hi * _P64_4 + n * _P64_2) & _M64
    return _avalanche(h_lo), (-_avalanche(h_hi)) & _M64


def _len_0to16(b: bytes, n: int) -> tuple[int, int]:
    if n > 8:
        bitflipl = _r64(_SECRET, 32) ^ _r64(_SECRET, 40)
        bitfliph = _r64(_SECRET, 48) ^ _r64(_SECRET, 56)
        in_lo, in_hi = _r64(b, 0), _r64(b, n - 8)
        m_lo, m_hi = _mul128(in_lo ^ in_hi ^ bitflipl, _P64_1)
        m_lo = (m_lo + ((n - 1) << 54)) & _M64
        in_hi ^= bitfliph
        m_hi = (m_hi + in_hi + (in_hi & 0xFFFFFFFF) * (_P32_2 - 1)) & _M64
        m_lo ^= _swap64(m_hi)
        h_lo, h_hi = _mul128(m_lo, _P64_2)
        h_hi = (h_hi + m_hi * _P64_2) & _M64
        return _avalanche(h_lo), _avalanche(h_hi)
    if n >= 4:
        in64 = _r32(b, 0) + (_r32(b, n - 4) << 32)
        bitflip = _r64(_SECRET, 16) ^ _r64(_SECRET, 24)
        m_lo, m_hi = _mul128(in64 ^ bitflip, (_P64_1 + (n << 2)) & _M64)
        m_hi = (m_hi + (m_lo << 1)) & _M64
        m_lo ^= m_hi >> 3
        m_lo ^= m_lo >> 35
        m_lo = (m_lo * _PRIME_MX2) & _M64
        m_lo ^= m_lo >> 28
        return m_lo, _avalanche(m_hi)
    if n:
        c1, c2, c3 = b[0], b[n >> 1], b[n - 1]
        combl = (c1 << 16) | (c2 << 24) | c3 | (n << 8)
        sw = _swap32(combl)
        combh = ((sw << 13) | (sw >> 19)) & 0xFFFFFFFF
        kl = combl ^ (_r32(_SECRET, 0) ^ _r32(_SECRET, 4))
        kh = combh ^ (_r32(_SECRET, 8) ^ _r32(_SECRET, 12))
        return _xxh64_avalanche(kl), _xxh64_avalanche(kh)
    return (_xxh64_avalanche(_r64(_SECRET, 64) ^ _r64(_SECRET, 72)),
            _xxh64_avalanche(_r64(_SECRET, 80) ^ _r64(_SECRET, 88)))


def _accumulate_512(acc: list[int], b: bytes, i: int, s: int) -> None:
    for lane in range(_ACC_NB):
        v = _r64(b, i + 8 * lane)
        k = v ^ _r64(_SECRET, s + 8 * lane)
        acc[lane ^ 1] = (acc[lane ^ 1] + v) & _M64
        acc[lane] = (acc[lane] + (k & 0xFFFFFFFF) * (k >> 32)) & _M64


def _hash_long(b: bytes, n: int) -> tuple[int, int]:
    acc = [_P32_3, _P64_1, _P64_2, _P64_3, _P64_4, _P32_2, _P64_5, _P32_1]
    per_block = (len(_SECRET) - _STRIPE) // _CONSUME
    block_len = _STRIPE * per_block
    nb_blocks = (n - 1) // block_len
    for blk in range(nb_blocks):
        for s in range(per_block):
            _accumulate_512(acc, b, blk * block_len + s * _STRIPE, s * _CONSUME)
        key0 = len(_SECRET) - _STRIPE
        for lane in range(_ACC_NB):
            a = acc[lane]
            a ^= a >> 47
            a ^= _r64(_SECRET, key0 + 8 * lane)
            acc[lane] = (a * _P32_1) & _M64
    stripes = ((n - 1) - block_len * nb_blocks) // _STRIPE
    for s in range(stripes):
        _accumulate_512(acc, b, nb_blocks * block_len + s * _STRIPE, s * _CONSUME)
    _accumulate_512(acc, b, n - _STRIPE, len(_SECRET) - _STRIPE - 7)

    def merge(s: int, start: int) -> int:
        r = start
        for i in range(4):
            r = (r + _fold64(acc[2 * i] ^ _r64(_SECRET, s + 16 * i),
                             acc[2 * i + 1] ^ _r64(_SECRET, s + 16 * i + 8))) & _M64
        return _avalanche(r)
    return (merge(11, (n * _P64_1) & _M64),
            merge(len(_SECRET) - 64 - 11, ~(n * _P64_2) & _M64))


def xxh3_128(data: bytes) -> tuple[int, int]:
    """XXH3_128bits(data) with seed 0: ``(low64, high64)``."""
    b = bytes(data)
    n = len(b)
    if n <= 16:
        return _len_0to16(b, n)
    if n <= 128:
        lo, hi = (n * _P64_1) & _M64, 0
        if n > 32:
            if n > 64:
                if n > 96:
                    lo, hi = _mix32(lo, hi, b, 48, n - 64, 96)
                lo, hi = _mix32(lo, hi, b, 32, n - 48, 64)
            lo, hi = _mix32(lo, hi, b, 16, n - 32, 32)
        lo, hi = _mix32(lo, hi, b, 0, n - 16, 0)
        return _finish_mid(lo, hi, n)
    if n <= 240:
        lo, hi = (n * _P64_1) & _M64, 0
        for i in range(32, 160, 32):
            lo, hi = _mix32(lo, hi, b, i - 32, i - 16, i - 32)
        lo, hi = _avalanche(lo), _avalanche(hi)
        for i in range(160, n + 1, 32):
            lo, hi = _mix32(lo, hi, b, i - 32, i - 16, 3 + i - 160)
        lo, hi = _mix32(lo, hi, b, n - 16, n - 32, 136 - 17 - 16)
        return _finish_mid(lo, hi, n)
    return _hash_long(b, n)
