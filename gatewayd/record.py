"""``gatewayd record OUT.mcap [KEYEXPR…]``: the published streams, from any host, into MCAP.

A Zenoh subscriber per key expression (default ``gatewayd/**``) whose callback only queues the
sample (SPEC §4: no Zenoh call inside a callback); the main thread writes. One MCAP channel per
key, topic ``/<key>``, created at the key's first sample:

* wrenches (``<prefix>/wrench/<estimator>``, ``<prefix>/sim/truth/wrench``) →
  ``geometry_msgs/msg/WrenchStamped``, joints (``<prefix>/joints``, ``<prefix>/sim/truth/joints``)
  → ``sensor_msgs/msg/JointState`` (position q, velocity dq, effort τ): ROS 2 CDR with a
  ``ros2msg`` schema, so Foxglove and ``ros2 bag`` read them. Names and frames that binary
  samples do not carry come from ``<prefix>/meta`` (asked when the prefix is first seen and,
  until it answers, again with a backoff from ``META_RETRY_S``, and once more when the recording
  ends; meanwhile the prefix's wrench and joints samples are held back, up to ``META_HOLD_S``;
  a joints key whose names are still unknown then is kept in its own encoding). What ROS has no field for (validity,
  covariance, P_C, currents) is in the stream's own encoding: ``--native`` keeps every stream
  so;
* every other stream in the daemon's own encoding: JSON samples as MCAP ``json`` with a
  ``jsonschema`` schema (inferred from the key's first sample), binary samples with their Zenoh
  encoding (``application/octet-stream;gatewayd.<stream>.v1``, layouts in docs/topics.md) as
  the message encoding and the layout's name in the channel's ``schema`` metadata.

``log_time`` is the receive time, ``publish_time`` the sample's source time ``t`` (the receive
time when it has none), ``sequence`` the stream's ``seq`` (a channel counter for samples without
one). Each prefix's ``meta`` reply is stored as an MCAP metadata record
(``<prefix>/meta``, its JSON under ``json``). A progress line (samples, MB, rates) is refreshed
in place on stderr; Ctrl-C, SIGTERM or ``--duration`` end the recording with the file finalised
(summary and index).
"""
from __future__ import annotations

import json
import math
import os
import queue
import sys
import time
from typing import Any

from . import codec
from .discover import fetch_meta, prefix_of
from .supervision import Backoff

WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
#: a prefix whose meta did not answer is asked again after this, then after twice as long each
#: time up to META_RETRY_MAX_S (an ask whose query is dropped unanswered returns at once; one
#: that a daemon leaves pending holds the writer up to META_TIMEOUT_S, the samples queue meanwhile)
META_RETRY_S, META_RETRY_MAX_S = 0.5, 60.0
META_TIMEOUT_S = 2.0
#: the samples of a ROS 2 stream (wrench, joints) whose prefix's meta has not come are held back
#: up to this long (its frame or joint names may only be in meta), then written without it
META_HOLD_S = 10.0
_SEP = "=" * 80 + "\n"
_HEADER_DEPS = (_SEP + "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
                + _SEP + "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
#: ros2msg schemas, with their dependencies in the concatenated form Foxglove and rosbag2 write
ROS2MSG = {
    WRENCH_STAMPED: ("std_msgs/Header header\ngeometry_msgs/Wrench wrench\n"
                     + _SEP + "MSG: geometry_msgs/Wrench\ngeometry_msgs/Vector3 force\n"
                     "geometry_msgs/Vector3 torque\n"
                     + _SEP + "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
                     + _HEADER_DEPS),
    JOINT_STATE: ("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                  "float64[] effort\n" + _HEADER_DEPS),
}
_NAN = float("nan")


def _num(v: Any) -> float:
    return _NAN if v is None else float(v)


def _nums(vs: Any) -> list[float] | None:
    return None if vs is None else [_num(v) for v in vs]


def json_schema_of(obj: Any) -> dict[str, Any]:
    """A JSON Schema for values shaped like ``obj`` (numbers may be null: NaN in JSON)."""
    if isinstance(obj, bool):
        return {"type": "boolean"}
    if isinstance(obj, (int, float)):
        return {"type": ["number", "null"]}
    if isinstance(obj, str):
        return {"type": "string"}
    if isinstance(obj, dict):
        return {"type": "object", "properties": {k: json_schema_of(v) for k, v in obj.items()}}
    if isinstance(obj, list):
        return {"type": "array", **({"items": json_schema_of(obj[0])} if obj else {})}
    return {}


def stream_kind(key: str, encoding: str) -> str | None:
    """``"wrench"``, ``"joints"`` or None: which ROS 2 type a stream maps to."""
    mime, _, schema = encoding.partition(";")
    if schema.startswith("gatewayd."):
        kind = schema.split(".")[1]
        return kind if kind in ("wrench", "joints") else None
    if mime.strip().lower() != codec.JSON_ENCODING:
        return None
    parts = key.split("/")
    if parts[-1] == "joints":
        return "joints"
    if parts[-1] == "wrench" or (len(parts) >= 2 and parts[-2] == "wrench"):
        return "wrench"
    return None


class _Channel:
    __slots__ = ("id", "kind", "encode", "seq")

    def __init__(self, cid: int, kind: str, encode: Any = None):
        self.id, self.kind, self.encode, self.seq = cid, kind, encode, 0


class StreamRecorder:
    """Writes the samples of ``keyexprs`` to an MCAP file (see the module's docstring)."""

    def __init__(self, session: Any, path: str, keyexprs: list[str], *, native: bool = False):
        from mcap.writer import CompressionType, Writer

        from . import __version__
        self.session = session
        self.path = path
        self.native = native
        self._fh = open(path, "wb")
        self._w = Writer(self._fh, compression=CompressionType.ZSTD)
        self._w.start(profile="", library=f"gatewayd {__version__}")
        self._schemas: dict[tuple[str, str], int] = {}
        self._channels: dict[tuple[str, str], _Channel] = {}     # (key, encoding) → channel
        self._meta: dict[str, dict | None] = {}                  # prefix → its meta reply
        self._meta_retry: dict[str, tuple[float, Backoff]] = {}  # prefix → (next ask, backoff)
        self._meta_missing: set[str] = set()                     # prefixes asked, no reply yet
        self._held: dict[str, list[tuple]] = {}                  # prefix → samples waiting for meta
        self._held_since: dict[str, float] = {}
        self.samples = 0
        self.bytes = 0
        self.undecodable = 0
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        put, now = self._q.put, time.time_ns

        def on_sample(sample: Any) -> None:      # Zenoh's thread: queue only
            put((now(), str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes()))

        self._subs = [session.declare_subscriber(k, on_sample) for k in keyexprs]

    # -- writing (main thread) -------------------------------------------------------------------
    def drain(self, timeout: float) -> int:
        """Write every queued sample, waiting up to ``timeout`` for the first; returns how many."""
        n = 0
        get = self._q.get
        try:
            item = get(timeout=timeout) if timeout > 0 else get_nowait(self._q)
            while True:
                self._write(*item)
                n += 1
                item = get_nowait(self._q)
        except queue.Empty:
            pass
        return n

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        k = (name, data.decode("utf-8", "replace") if encoding == "jsonschema" else encoding)
        sid = self._schemas.get(k)
        if sid is None:
            sid = self._schemas[k] = self._w.register_schema(name, encoding, data)
        return sid

    def _prefix_meta(self, key: str) -> dict | None:
        """The ``meta`` reply of the key's prefix: asked when the prefix is first seen, and
        while it has not come, again after ``META_RETRY_S``, doubling up to ``META_RETRY_MAX_S``
        (one ask of ``META_TIMEOUT_S`` each) — a daemon whose queryable is not routed yet, or a
        loaded one, may answer late; samples queue meanwhile. Stored once, when it comes."""
        prefix = prefix_of(key)
        meta = self._meta.get(prefix)
        if meta is not None:
            return meta
        first = prefix not in self._meta
        if not first and time.monotonic() < self._meta_retry[prefix][0]:
            return None
        meta = self._ask_meta(prefix)
        self._meta[prefix] = meta
        if meta is None:
            self._meta_missing.add(prefix)
            backoff = self._meta_retry[prefix][1] if not first else Backoff(META_RETRY_S, max(META_RETRY_S, META_RETRY_MAX_S))
            self._meta_retry[prefix] = (time.monotonic() + backoff.failed(), backoff)
        else:
            self._store_meta(prefix, meta)
        return meta

    def _store_meta(self, prefix: str, meta: dict) -> None:
        self._meta[prefix] = meta
        self._meta_missing.discard(prefix)
        self._meta_retry.pop(prefix, None)
        self._w.add_metadata(f"{prefix}/meta", {"json": codec.encode_json(meta).decode()})
        self._release(prefix)

    def _release(self, prefix: str) -> None:
        """Write the samples held back for ``prefix`` (its meta came, or the wait is over)."""
        for item in self._held.pop(prefix, ()):
            self._write(*item)

    def _hold(self, prefix: str, item: tuple) -> bool:
        """Hold a ROS 2 stream's sample back while its prefix's meta is missing (True), for at
        most META_HOLD_S from the first one held; after that they are all written without it."""
        since = self._held_since.setdefault(prefix, time.monotonic())
        if time.monotonic() - since <= META_HOLD_S:
            self._held.setdefault(prefix, []).append(item)
            return True
        if since != -math.inf:
            self._held_since[prefix] = -math.inf          # waited long enough: never again
            self._release(prefix)
        return False

    def _ask_meta(self, prefix: str) -> dict | None:
        """One ``<prefix>/meta`` query (``discover.fetch_meta``); None also when the session fails."""
        try:
            return fetch_meta(self.session, prefix, META_TIMEOUT_S)
        except Exception:
            return None

    def _ros_channel(self, key: str, encoding: str, kind: str, body: dict) -> _Channel | None:
        """The ROS 2 channel of a wrench / joints key, or None when it cannot be one."""
        if kind == "joints":
            names = body.get("names")
            if not names:
                meta = self._prefix_meta(key) or {}
                names = ((meta.get("signals") or {}).get("joints") or {}).get("names")
            if not names or len(names) != len(body.get("q") or ()):
                return None
            enc = codec.JointStateCdr(names)

            def encode(b: dict) -> bytes:
                return enc.encode(b["t"], _nums(b["q"]), _nums(b.get("dq") or [None] * enc.n),
                                  _nums(b.get("tau")))
            rtype = JOINT_STATE
        else:
            frame = body.get("frame")
            if frame is None:
                meta = self._prefix_meta(key) or {}
                est = key.rsplit("/", 1)[-1]
                frame = next((e.get("frame") for e in meta.get("estimators") or ()
                              if e.get("name") == est), None)
            frame = str(frame or "")

            def encode(b: dict) -> bytes:
                return codec.wrench_stamped_cdr(b["t"], frame, _nums(b["force"]), _nums(b.get("torque")))
            rtype = WRENCH_STAMPED
        sid = self._schema(rtype, "ros2msg", ROS2MSG[rtype].encode())
        cid = self._w.register_channel("/" + key, "cdr", sid, {"gatewayd_encoding": encoding})
        return _Channel(cid, kind, encode)

    def _channel(self, key: str, encoding: str, body: dict | None) -> _Channel:
        kind = stream_kind(key, encoding)
        if kind is not None and body is not None and not self.native:
            ch = self._ros_channel(key, encoding, kind, body)
            if ch is not None:
                return ch
        mime, _, schema = encoding.partition(";")
        if mime.strip().lower() == codec.JSON_ENCODING:
            name = "gatewayd." + "/".join(key.split("/")[2:])
            sid = self._schema(name, "jsonschema",
                               json.dumps(json_schema_of(body if body is not None else {})).encode())
            cid = self._w.register_channel("/" + key, "json", sid, {})
        else:
            cid = self._w.register_channel("/" + key, encoding, 0,
                                           {"schema": schema.strip(), "layout": "docs/topics.md"})
        return _Channel(cid, "native")

    def _write(self, rx_ns: int, key: str, encoding: str, payload: bytes) -> None:
        ch = self._channels.get((key, encoding))
        body = None
        if ch is None or ch.kind != "native" or encoding == codec.JSON_ENCODING:
            try:
                body = codec.decode(encoding, payload)
            except codec.DecodeError:
                self.undecodable += 1
        if ch is None:
            meta = self._prefix_meta(key)         # once per prefix: kept as metadata, names, frames
            if (meta is None and not self.native and stream_kind(key, encoding) is not None
                    and self._hold(prefix_of(key), (rx_ns, key, encoding, payload))):
                return                            # (written once meta comes)
            ch = self._channels.get((key, encoding))      # (samples released just now made it)
            if ch is None:
                ch = self._channels[(key, encoding)] = self._channel(key, encoding, body)
        elif self._meta_missing:
            self._prefix_meta(key)                # not answered yet: asked again now and then
        data = payload
        if ch.encode is not None:
            if body is None:
                return                          # (counted: undecodable)
            try:
                data = ch.encode(body)
            except (ValueError, TypeError, KeyError):
                self.undecodable += 1
                return
        ch.seq += 1
        seq = ch.seq
        if body is not None:
            t = body.get("t")
            pub = codec._t_ns(t) if isinstance(t, (int, float)) and math.isfinite(t) and t >= 0 else rx_ns
            if isinstance(body.get("seq"), int) and 0 <= body["seq"] < 2**32:
                seq = body["seq"]
        elif len(payload) >= 16 and payload[0] == codec.VERSION:  # every binary layout: u32 seq, i64 ns
            seq = int.from_bytes(payload[4:8], "little")
            pub = int.from_bytes(payload[8:16], "little", signed=True)
            pub = pub if pub >= 0 else rx_ns
        else:
            pub = rx_ns
        self._w.add_message(ch.id, log_time=rx_ns, data=data, publish_time=pub, sequence=seq)
        self.samples += 1
        self.bytes += len(data)

    @property
    def channels(self) -> int:
        return len(self._channels)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs = []
        self.drain(0)
        for prefix in sorted(self._meta_missing):    # a short recording's last chance at meta
            meta = self._ask_meta(prefix)
            if meta is not None:
                self._store_meta(prefix, meta)
        for prefix in list(self._held):              # never answered: written without it
            self._held_since[prefix] = -math.inf
            self._release(prefix)
        self._w.finish()
        self._fh.close()


def get_nowait(q: queue.SimpleQueue) -> Any:
    return q.get_nowait()


class Progress:
    """``gatewayd record: 12.0 s, 24013 samples (2001/s), 3.1 MB (0.26 MB/s), 9 channels``:
    rewritten in place on a terminal (every 0.5 s), a line per 5 s when stderr is not one."""

    def __init__(self, out=sys.stderr):
        self.out = out
        self.tty = out.isatty()
        self.period = 0.5 if self.tty else 5.0
        self.t0 = self.last_t = time.monotonic()
        self.last = (0, 0)
        self.next = self.t0 + self.period

    def line(self, rec: StreamRecorder, now: float) -> str:
        dt = max(now - self.last_t, 1e-9)
        rate = (rec.samples - self.last[0]) / dt
        mbps = (rec.bytes - self.last[1]) / dt / 1e6
        self.last, self.last_t = (rec.samples, rec.bytes), now
        return (f"gatewayd record: {now - self.t0:.1f} s, {rec.samples} samples ({rate:.0f}/s), "
                f"{rec.bytes / 1e6:.1f} MB ({mbps:.2f} MB/s), {rec.channels} channels -> {rec.path}")

    def tick(self, rec: StreamRecorder, now: float) -> None:
        if now < self.next:
            return
        self.next = now + self.period
        self.show(self.line(rec, now))

    def show(self, line: str) -> None:
        if self.tty:
            try:
                width = os.get_terminal_size(self.out.fileno()).columns - 1
            except OSError:
                width = len(line)
            self.out.write("\r\x1b[2K" + line[:width])
        else:
            self.out.write(line + "\n")
        self.out.flush()

    def final(self, rec: StreamRecorder) -> None:
        self.last, self.last_t = (0, 0), self.t0       # the averages over the whole recording
        line = self.line(rec, time.monotonic())
        if self.tty:
            self.out.write("\r\x1b[2K")
        self.out.write(line.replace("gatewayd record:", "gatewayd record: done,", 1) + "\n")
        self.out.flush()


def record(session: Any, path: str, keyexprs: list[str], stop: Any, *, native: bool = False) -> int:
    """Record until ``stop.wait`` says so (cli._StopOn: Ctrl-C, SIGTERM, ``--duration``)."""
    try:
        rec = StreamRecorder(session, path, keyexprs, native=native)
    except OSError as e:
        print(f"gatewayd record: {path}: {e.strerror or e}", file=sys.stderr)
        return 1
    progress = Progress()
    try:
        while not stop.wait(0):
            rec.drain(0.05)
            progress.tick(rec, time.monotonic())
    finally:
        rec.close()
        progress.final(rec)
    if rec.samples == 0:
        print(f"gatewayd record: no sample on {' '.join(keyexprs)} (is a daemon publishing there, "
              f"and reachable?)", file=sys.stderr)
    if rec.undecodable:
        print(f"gatewayd record: {rec.undecodable} sample(s) could not be decoded for their ROS 2 "
              f"channel and were not written", file=sys.stderr)
    return 0
