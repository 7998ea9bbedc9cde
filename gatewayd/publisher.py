"""The publisher: every stream one daemon puts on Zenoh, and nothing else.

Built from what the config publishes (the state groups with a wire format, the drivers' and
estimators' declared streams, wrench/contact per estimator, health), it owns the codecs and
encodings of those streams (SPEC §4, gatewayd/codec.py), one sequence counter per stream, the
Zenoh publishers with the daemon's provenance attachment, an optional sink that sees every
payload (replay's ``--out``), and the ROS 2 mirror of the wrenches (rmw_zenoh keys and
attachment, with one GID and sequence per topic). The runtime's cycle calls :meth:`put` and
:meth:`next_seq` directly (bound once); everything else publishes through :meth:`publish`.
"""
from __future__ import annotations

import logging
import os
from typing import Any, Callable

from . import codec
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
        self._ros2_pubs: dict[str, Any] = {}
        self._ros2_seq: dict[str, int] = {}
        self._ros2_gid: dict[str, bytes] = {}

    # -- building ------------------------------------------------------------------------------
    def add(self, name: str, c: Any, kind: str | None = None) -> None:
        """Stream ``name`` with codec ``c``, in the encoding the config asks for ``kind or name``."""
        enc = self.settings.encoding_of(kind or name)
        self.codecs[name] = c.binary if enc == "binary" else c.json
        self.encodings[name] = c.encoding if enc == "binary" else codec.JSON_ENCODING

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
            for e in wrench_estimators:
                self._ros2_pubs[e] = self.streams.raw_publisher(self.ros2_key(e), "application/cdr")
                self._ros2_seq[e] = 0
                self._ros2_gid[e] = os.urandom(16)     # one rmw_zenoh publisher GID per topic

    def close(self) -> None:
        self._ros2_pubs.clear()              # (declared through streams: closed with them)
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
        topic = f"{r.topic_prefix or self.settings.robot}/wrench/{estimator}"
        return codec.rmw_zenoh_key(r.domain_id, topic, codec.TYPE_HASH_NOT_SUPPORTED if r.humble
                                   else codec.WRENCH_STAMPED_TYPE_HASH)

    def mirror_ros2(self, name: str, w: Any) -> None:
        """The wrench as geometry_msgs/msg/WrenchStamped CDR, with the rmw_zenoh attachment."""
        if not w.valid:
            return                       # ROS 2 messages carry no validity: send only valid ones
        seq = self._ros2_seq[name] = self._ros2_seq[name] + 1
        try:
            self._ros2_pubs[name].put(codec.wrench_stamped_cdr(w.t, w.frame, w.force, w.torque),
                                      attachment=codec.rmw_zenoh_attachment(seq, w.t, self._ros2_gid[name]))
        except Exception as e:
            log.debug("ros2 mirror: %s", e)
