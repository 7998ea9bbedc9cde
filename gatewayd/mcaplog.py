"""MCAP raw-input recordings: what ``gatewayd run --record FILE.mcap`` writes and ``gatewayd
replay`` (and ``calibrate``) read back — every source kind's input, as it was received.

One MCAP file, one channel per input, every message stamped with its receive time
(``log_time`` = ``publish_time``, ns since epoch):

``/can/<bus>`` — every frame received on CAN bus ``<bus>``: ROS 2 ``can_msgs/msg/Frame``
    (``ros2msg`` schema, ``cdr`` encoding; ``header.stamp`` the frame's receive timestamp,
    ``header.frame_id`` the bus name), so Foxglove and ``ros2 bag`` open it. CAN FD frames
    (more than 8 data bytes) have no such type: they are counted (``fd_skipped``), not written.
``/raw/<source>`` — the byte traffic of one serial or interrogator source (drivers.modbus,
    drivers.hyperion, drivers.sm130), message encoding ``gatewayd.raw.v1``: one event byte,
    then its payload:

    ====  =======  ================================================================================
    byte  event    payload
    ====  =======  ================================================================================
    0     RX       bytes received from the device (a TCP read of the interrogator's stream or
                   replies), as the driver's decoder was fed them
    1     OPEN     a link opened: UTF-8 JSON of what its set-up established (the Hyperion's
                   channel and peak counts from the command port, the serial port)
    2     END      a link ended: JSON ``{"error": str | null, "timeout": bool, "was_up": bool}``
    3     REPLY    one Modbus RTU exchange: u32 LE bytes discarded before the request, u8 request
                   length, the request, then every byte read for its response
    ====  =======  ================================================================================

The file's ``gatewayd`` metadata record names the recording daemon (version, robot, prefix,
config path) and the inputs (``sources`` as JSON). Drivers see a recorder as their
``raw_tap(event, t, payload)`` attribute (None when not recording: one attribute test per read),
and replay hands each record back through the driver's ``replay_raw(event, t, payload)``.
"""
from __future__ import annotations

import json
import logging
import queue
import struct
import threading
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterator

from .rawio import END, EVENTS, OPEN, RAW_ENCODING, REPLY, RX, json_payload, reply_payload, split_reply  # noqa: F401

log = logging.getLogger("gatewayd.record")

CAN_TOPIC = "/can/"
RAW_TOPIC = "/raw/"
SUFFIX = ".mcap"

#: ``can_msgs/msg/Frame`` (ros-industrial ros_canopen), with its dependencies, as a ros2msg schema
CAN_FRAME_TYPE = "can_msgs/msg/Frame"
CAN_FRAME_MSG = """\
std_msgs/Header header
uint32 id
bool is_rtr
bool is_extended
bool is_error
uint8 dlc
uint8[8] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

_CDR_LE = b"\x00\x01\x00\x00"


def is_mcap(path: str | Path) -> bool:
    return str(path).lower().endswith(SUFFIX)


def _t_ns(t: float) -> int:
    from .codec import _t_ns as t_ns
    return t_ns(t)


# -- can_msgs/msg/Frame CDR ----------------------------------------------------------------------

@lru_cache(maxsize=32)
def _frame_struct(frame_id: str) -> tuple[struct.Struct, bytes]:
    fb = frame_id.encode("utf-8") + b"\x00"
    pad = (-(8 + 4 + len(fb))) % 4                 # uint32 id aligned to 4 (from the CDR body)
    return struct.Struct(f"<4siII{len(fb)}s{pad}xI???B8s"), fb


def can_frame_cdr(t: float, bus: str, arbitration_id: int, data: bytes, *, is_extended_id: bool = False,
                  is_remote_frame: bool = False, is_error_frame: bool = False, dlc: int | None = None) -> bytes:
    """A classic CAN frame as ``can_msgs/msg/Frame`` CDR (little-endian, with its header)."""
    st, fb = _frame_struct(str(bus))
    data = bytes(data)
    if len(data) > 8:
        raise ValueError(f"can_msgs/msg/Frame carries at most 8 data bytes, got {len(data)}")
    sec, nsec = divmod(_t_ns(t), 1_000_000_000)
    n = len(data) if dlc is None else int(dlc)
    return st.pack(_CDR_LE, sec, nsec, len(fb), fb, int(arbitration_id), bool(is_remote_frame),
                   bool(is_extended_id), bool(is_error_frame), n, data.ljust(8, b"\x00"))


def decode_can_frame_cdr(payload: bytes) -> dict[str, Any]:
    """Inverse of :func:`can_frame_cdr`: ``{"t", "bus", "id", "data", "is_extended_id",
    "is_remote_frame", "is_error_frame", "dlc"}`` (``data`` cut to the DLC)."""
    b = bytes(payload)
    if len(b) < 16 or b[0:2] != b"\x00\x01":
        raise ValueError("not a little-endian CDR can_msgs/msg/Frame")
    sec, nsec, slen = struct.unpack_from("<iII", b, 4)
    off = 16 + slen
    off += (-(off - 4)) % 4
    if len(b) < off + 4 + 4 + 8 or slen < 1:
        raise ValueError(f"can_msgs/msg/Frame of {len(b)} bytes is truncated")
    bus = b[16:16 + slen - 1].decode("utf-8", "replace")
    (aid,) = struct.unpack_from("<I", b, off)
    rtr, ext, err, dlc = b[off + 4], b[off + 5], b[off + 6], b[off + 7]
    data = b[off + 8:off + 16]
    return {"t": (sec * 1_000_000_000 + nsec) / 1_000_000_000, "bus": bus, "id": aid,
            "data": data[:min(dlc, 8)], "dlc": dlc, "is_extended_id": bool(ext),
            "is_remote_frame": bool(rtr), "is_error_frame": bool(err)}


# -- writing -----------------------------------------------------------------------------------

class RawRecorder:
    """Writes the daemon's raw input to an MCAP file, in a thread of its own.

    :meth:`can_tap` and :meth:`source_tap` return the callables the buses (``BusRunner.tap``) and
    drivers (``raw_tap``) call from their receive threads: they only queue. The writer thread
    encodes and writes; :meth:`close` drains the queue and finishes the file (summary, index).
    """

    def __init__(self, path: str | Path, *, meta: dict[str, str] | None = None):
        from mcap.writer import CompressionType, Writer
        self.path = str(path)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, compression=CompressionType.ZSTD)
        self._w.start(profile="ros2", library="gatewayd")
        if meta:
            self._w.add_metadata("gatewayd", {k: str(v) for k, v in meta.items()})
        self._can_schema = self._w.register_schema(CAN_FRAME_TYPE, "ros2msg", CAN_FRAME_MSG.encode())
        self._channels: dict[str, int] = {}           # topic → channel id (writer thread only)
        self._seq: dict[int, int] = {}
        self.messages = 0
        self.fd_skipped = 0
        self.errors = 0
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._t = threading.Thread(target=self._loop, name="gatewayd-record", daemon=True)
        self._t.start()

    # taps (any thread) -----------------------------------------------------------------------
    def can_tap(self, bus: str) -> Callable[[Any], None]:
        topic = CAN_TOPIC + bus
        put = self._q.put
        put(("channel", topic, "cdr", self._can_schema, {"bus": bus}))
        return lambda msg: put((topic, bus, msg))

    def source_tap(self, name: str, driver: str, protocol: str) -> Callable[[int, float, bytes], None]:
        topic = RAW_TOPIC + name
        put = self._q.put
        put(("channel", topic, RAW_ENCODING, 0, {"source": name, "driver": driver, "protocol": protocol}))
        return lambda event, t, payload: put((topic, event, t, payload))

    def attach(self, rt: Any) -> None:
        """Tap every input of a runtime: its CAN buses and its serial / interrogator drivers."""
        for name, b in rt.buses.items():
            b.tap = self.can_tap(name)
        for d, src in zip(rt.drivers, rt.settings.sources):
            if "raw_tap" in dir(d):
                d.raw_tap = self.source_tap(d.name, src.driver, getattr(d, "protocol", src.driver))
            elif d.bus is None:
                log.warning("record: source %s (driver %s) has no raw-input tap: its input is not "
                            "recorded", d.name, src.driver)

    # writer thread ---------------------------------------------------------------------------
    def _loop(self) -> None:
        get = self._q.get
        while True:
            item = get()
            if item is None:
                break
            try:
                self._write(item)
            except Exception as e:          # one bad record never ends the recording
                self.errors += 1
                if self.errors == 1:
                    log.error("record %s: %s", self.path, e)
        try:
            self._w.finish()
        finally:
            self._fh.close()

    def _write(self, item: tuple) -> None:
        if item[0] == "channel":
            _, topic, enc, schema, md = item
            if topic not in self._channels:
                self._channels[topic] = cid = self._w.register_channel(topic, enc, schema, md)
                self._seq[cid] = 0
            return
        topic = item[0]
        cid = self._channels[topic]
        if topic.startswith(CAN_TOPIC):
            _, bus, m = item
            data = bytes(m.data)
            if len(data) > 8:
                self.fd_skipped += 1
                if self.fd_skipped == 1:
                    log.warning("record: CAN FD frames on %s are not recorded (can_msgs/msg/Frame "
                                "carries 8 bytes)", bus)
                return
            t = m.timestamp
            payload = can_frame_cdr(t, bus, m.arbitration_id, data, is_extended_id=m.is_extended_id,
                                    is_remote_frame=m.is_remote_frame, is_error_frame=m.is_error_frame,
                                    dlc=m.dlc)
        else:
            _, event, t, raw = item
            payload = bytes((event,)) + bytes(raw)
        ns = _t_ns(t)
        seq = self._seq[cid] = self._seq[cid] + 1
        self._w.add_message(cid, log_time=ns, data=payload, publish_time=ns, sequence=seq)
        self.messages += 1

    def close(self, timeout: float = 1.5) -> None:
        self._q.put(None)
        self._t.join(timeout=timeout)
        if self._t.is_alive():
            log.warning("record %s: still writing after %.1f s", self.path, timeout)
        if self.fd_skipped:
            log.warning("record %s: %d CAN FD frame(s) not recorded", self.path, self.fd_skipped)


# -- reading -----------------------------------------------------------------------------------

class RawRecord:
    """One record of a raw-input MCAP: ``kind`` "can" (``frame``: a canio.Frame, ``bus``) or
    "raw" (``source``, ``event``, ``payload``); ``timestamp`` = receive time (s)."""

    __slots__ = ("kind", "timestamp", "bus", "frame", "source", "event", "payload")

    def __init__(self, kind: str, timestamp: float, *, bus: str = "", frame: Any = None,
                 source: str = "", event: int = -1, payload: bytes = b""):
        self.kind, self.timestamp, self.bus, self.frame = kind, timestamp, bus, frame
        self.source, self.event, self.payload = source, event, payload


class RawReader:
    """The records of a raw-input MCAP in receive-time order (``bad``: records that could not be
    decoded, counted and skipped; ``other``: messages on channels that are no raw input)."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        self.bad = 0
        self.other = 0
        self.metadata: dict[str, str] = {}

    def __iter__(self) -> Iterator[RawRecord]:
        from mcap.reader import make_reader

        from .canio import Frame
        with open(self.path, "rb") as fh:
            reader = make_reader(fh)
            try:
                for md in reader.iter_metadata():
                    if md.name == "gatewayd":
                        self.metadata = dict(md.metadata)
            except Exception:                 # no summary (a recording cut short): no metadata
                pass
            for _schema, ch, msg in reader.iter_messages(log_time_order=True):
                topic = ch.topic
                t = msg.log_time / 1_000_000_000
                if topic.startswith(CAN_TOPIC) and ch.message_encoding == "cdr":
                    try:
                        f = decode_can_frame_cdr(msg.data)
                    except (ValueError, struct.error):
                        self.bad += 1
                        continue
                    bus = topic[len(CAN_TOPIC):]
                    yield RawRecord("can", t, bus=bus, frame=Frame(
                        f["id"], f["data"], t, f["is_extended_id"], f["is_remote_frame"],
                        f["is_error_frame"], f["dlc"], False, bus))
                elif topic.startswith(RAW_TOPIC) and ch.message_encoding == RAW_ENCODING:
                    if not msg.data or msg.data[0] not in EVENTS:
                        self.bad += 1
                        continue
                    yield RawRecord("raw", t, source=topic[len(RAW_TOPIC):], event=msg.data[0],
                                    payload=bytes(msg.data[1:]))
                else:
                    self.other += 1


def recording_meta(settings: Any, config_path: str) -> dict[str, str]:
    from . import __version__
    return {"version": __version__, "robot": settings.robot, "prefix": settings.prefix,
            "config": str(config_path),
            "sources": json.dumps([{"name": s.name, "driver": s.driver} for s in settings.sources])}
