"""The publisher: every stream one daemon puts on Zenoh, and nothing else.

Built from what the config publishes (the state groups with a wire format, the drivers' and
estimators' declared streams, wrench/contact per estimator, health), it owns the codecs and
encodings of those streams (SPEC §4, gatewayd/codec.py), one sequence counter per stream, the
Zenoh publishers with the daemon's provenance attachment, an optional sink that sees every
payload (replay's ``--out``), and the ROS 2 mirror (``publish.ros2``): each wrench as
``geometry_msgs/msg/WrenchStamped`` and the joints as ``sensor_msgs/msg/JointState``, on rmw_zenoh
keys with rmw_zenoh's attachment, one publisher entity (GID, sequence from 1) per topic, and the
``@ros2_lv`` graph tokens of one node and its publishers (gatewayd/ros2graph.py) so that graph
tools see them. The runtime's cycle collects its payloads (:meth:`next_seq`, bound once) and
hands them over in one :meth:`put_cycle` at its end; everything else publishes through
:meth:`publish`. Puts spread over a cycle each wake Zenoh's transmit thread for a write of its
own: the same seven arm7 puts cost ≈ 40 µs in one burst against ≈ 90 µs spread over the cycle
(in the putting thread; ≈ 200 µs per cycle for the whole process; bench/README.md). The
JointState mirror rides on the joints stream's encoder (wrapped in :meth:`add`, only when
enabled): the runtime needs no hook of its own.
"""
from __future__ import annotations

import logging
from typing import Any, Callable

from . import codec, ros2graph
from .errors import ConfigError
from .settings import Settings

log = logging.getLogger("gatewayd.publisher")


class Publisher:
    def __init__(self, settings: Settings, *, sink: Callable[[str, str, bytes], None] | None = None):
        self.settings = settings
        self.prefix = settings.prefix
        self.sink = sink                       # optional extra consumer of (key, encoding, payload)
        self.codecs: dict[str, Callable[..., bytes]] = {}     # stream → its encode function
        self.encodings: dict[str, str] = {}                   # stream → Zenoh encoding string
        self.seq: dict[str, int] = {}
        self.streams = None                    # zenohio.Streams once open
        self.zid: str | None = None            # the session's Zenoh id (meta, provenance)
        self._attachment: bytes | None = None
        self.ros2 = settings.publish.ros2
        self.participant: ros2graph.Participant | None = None    # the graph tokens, once open
        self._ros2_pubs: dict[str, Any] = {}       # estimator → its WrenchStamped publisher
        self._ros2_seq: dict[str, int] = {}
        self._ros2_gid: dict[str, bytes] = {}
        self._js: codec.JointStateCdr | None = None          # the JointState layout, if mirrored
        self._js_pub: Any = None
        self._js_seq = 0
        self._js_gid = b""
        self._mirror_held: list[tuple[Any, bytes, bytes]] = []   # the cycle's ROS 2 puts (cycle thread)

    # -- building ------------------------------------------------------------------------------
    def add(self, name: str, c: Any, kind: str | None = None) -> None:
        """Stream ``name`` with codec ``c``, in the encoding the config asks for ``kind or name``."""
        enc = self.settings.encoding_of(kind or name)
        self.codecs[name] = c.binary if enc == "binary" else c.json
        self.encodings[name] = c.encoding if enc == "binary" else codec.JSON_ENCODING
        if name == "joints" and self.ros2.enabled and self.ros2.joints:
            names = c.names if c.names is not None else [f"joint_{i + 1}" for i in range(c.n)]
            self._js = codec.JointStateCdr(names)
            self.codecs[name] = self._mirroring_joints(self.codecs[name])

    def finish(self) -> None:
        """All streams added: check ``publish.encodings`` against them, add health."""
        known = set(self.codecs) | {"wrench", "contact"}
        bad = [k for k in self.settings.publish.encodings if k not in known]
        if bad:
            have = ", ".join(sorted(known))
            raise ConfigError([self.settings.problem(("publish", "encodings", k),
                                                     f"publish.encodings: no stream {k!r} in this config "
                                                     f"(have: {have})") for k in bad])
        self.encodings["health"] = codec.JSON_ENCODING
        self.seq = {k: 0 for k in self.encodings}

    # -- Zenoh -----------------------------------------------------------------------------------
    def open(self, session: Any, wrench_estimators: list[str]) -> None:
        """Declare every stream's publisher (and the ROS 2 mirrors of these estimators)."""
        from .zenohio import Streams
        zid = bytes(session.zid())
        self.zid = codec.zid_hex(zid)
        self._attachment = codec.provenance_attachment(zid)
        self.streams = Streams(session, self.prefix, express=self.settings.publish.express)
        for name, enc in self.encodings.items():
            self.streams.declare(name, enc, realtime=name != "health")
        if self.ros2.enabled:
            self._open_ros2(session, wrench_estimators)

    def _open_ros2(self, session: Any, wrench_estimators: list[str]) -> None:
        """One ROS 2 node with a publisher per mirrored topic: data publishers, then the graph
        tokens (node, publishers), declared once."""
        r, robot = self.ros2, self.settings.robot
        part = ros2graph.Participant(r.domain_id, str(session.zid()), r.node_namespace(robot),
                                     r.node_name, r.enclave)
        qos = ros2graph.QoS(depth=r.depth)

        def endpoint(relative: str, dds_type: str, type_hash: str) -> ros2graph.Endpoint:
            h = codec.TYPE_HASH_NOT_SUPPORTED if r.humble else type_hash
            topic = r.topic(robot, relative)
            return part.add_publisher(ros2graph.TopicInfo(topic, dds_type, h, qos),
                                      codec.rmw_zenoh_key(r.domain_id, topic, h, dds_type))
        for e in wrench_estimators:
            ep = endpoint(f"wrench/{e}", codec.WRENCH_STAMPED_DDS_TYPE,
                          codec.WRENCH_STAMPED_TYPE_HASH)
            self._ros2_pubs[e] = self.streams.raw_publisher(ep.data_key, "application/cdr")
            self._ros2_seq[e] = 0
            self._ros2_gid[e] = ep.gid       # rmw_zenoh's GID of this publisher (its token's hash)
        if self._js is not None:
            ep = endpoint("joint_states", codec.JOINT_STATE_DDS_TYPE, codec.JOINT_STATE_TYPE_HASH)
            self._js_seq, self._js_gid = 0, ep.gid
            self._js_pub = self.streams.raw_publisher(ep.data_key, "application/cdr")
        part.declare(session)
        self.participant = part

    def close(self) -> None:
        if self.participant is not None:     # leave the ROS graph before the data publishers go
            self.participant.undeclare()
            self.participant = None
        self._ros2_pubs.clear()              # (declared through streams: closed with them)
        self._js_pub = None
        if self.streams is not None:
            self.streams.close()

    # -- putting ---------------------------------------------------------------------------------
    def next_seq(self, name: str) -> int:
        """The stream's next sequence number (one counter per stream, from 0)."""
        s = self.seq[name]
        self.seq[name] = s + 1
        return s

    def put(self, name: str, payload: bytes) -> None:
        if self.streams is not None:
            self.streams.put(name, payload, self._attachment)     # provenance (codec)
        if self.sink is not None:
            self.sink(f"{self.prefix}/{name}", self.encodings[name], payload)

    def put_cycle(self, items: list[tuple[str, bytes]]) -> None:
        """One cycle's samples, in order, then its ROS 2 mirror samples: one burst of puts."""
        streams, sink = self.streams, self.sink
        if streams is not None:
            streams.put_many(items, self._attachment)
        if sink is not None:
            prefix, encodings = self.prefix, self.encodings
            for name, payload in items:
                sink(f"{prefix}/{name}", encodings[name], payload)
        held = self._mirror_held
        if held:
            for pub, payload, attachment in held:
                try:
                    pub.put(payload, attachment=attachment)
                except Exception as e:
                    log.debug("ros2 mirror: %s", e)
            held.clear()

    def publish(self, name: str, payload_of_seq: Callable[[int], bytes]) -> None:
        """Put one sample on ``<prefix>/<name>``, the payload built from the stream's next seq
        (health, replay; the cycle's own streams go the same way, inlined)."""
        self.put(name, payload_of_seq(self.next_seq(name)))

    # -- ROS 2 mirror ----------------------------------------------------------------------------
    @property
    def mirrors(self) -> bool:
        return bool(self._ros2_pubs)

    def ros2_key(self, estimator: str) -> str:
        """rmw_zenoh key of an estimator's WrenchStamped mirror (docs/topics.md)."""
        r = self.ros2
        topic = r.topic(self.settings.robot, f"wrench/{estimator}")
        return codec.rmw_zenoh_key(r.domain_id, topic, codec.TYPE_HASH_NOT_SUPPORTED if r.humble
                                   else codec.WRENCH_STAMPED_TYPE_HASH)

    def ros2_joint_states_key(self) -> str:
        """rmw_zenoh key of the JointState mirror of the joints stream."""
        r = self.ros2
        return codec.rmw_zenoh_key(r.domain_id, r.topic(self.settings.robot, "joint_states"),
                                   codec.TYPE_HASH_NOT_SUPPORTED if r.humble
                                   else codec.JOINT_STATE_TYPE_HASH, codec.JOINT_STATE_DDS_TYPE)

    def mirror_ros2(self, name: str, w: Any) -> None:
        """The wrench as geometry_msgs/msg/WrenchStamped CDR, with the rmw_zenoh attachment."""
        if not w.valid:
            return                       # ROS 2 messages carry no validity: send only valid ones
        seq = self._ros2_seq[name] = self._ros2_seq[name] + 1
        self._mirror_held.append((self._ros2_pubs[name], codec.wrench_stamped_cdr(w.t, w.frame, w.force, w.torque),
                                  codec.rmw_zenoh_attachment(seq, w.t, self._ros2_gid[name])))

    def _mirroring_joints(self, encode: Callable[..., bytes]) -> Callable[..., bytes]:
        """The joints stream's encoder, which also mirrors each valid sample as JointState
        (position q, velocity dq, effort tau; NaN where not measured) once the mirror is open.
        Called by the cycle like any encoder; the ROS sample goes out with the cycle's other
        mirror samples (:meth:`put_cycle`)."""
        js = self._js
        assert js is not None

        def encode_and_mirror(*, seq: int, t: float, q, dq, tau=None, current=None,
                              valid: bool = True, valid_mask: int | None = None) -> bytes:
            payload = encode(seq=seq, t=t, q=q, dq=dq, tau=tau, current=current, valid=valid,
                             valid_mask=valid_mask)
            pub = self._js_pub
            if pub is not None and valid:    # ROS messages carry no validity: valid ones only
                self._js_seq = seq_ = self._js_seq + 1
                self._mirror_held.append((pub, js.encode(t, q, dq, tau),
                                          codec.rmw_zenoh_attachment(seq_, t, self._js_gid)))
            return payload
        return encode_and_mirror
