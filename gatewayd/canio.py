"""Frames in batches: the hot-path receive and send of one open python-can bus.

python-can's ``recv()`` costs one ``select``, one ``recvmsg`` and a validated ``can.Message`` per
frame; at 1 kHz × 8 frames that is most of a core in the daemon and again in the simulator.
:func:`frame_io` wraps an open bus in a :class:`FrameIO` whose :meth:`~FrameIO.read` waits for the
first frame and then drains everything already queued in one go, returning light
:class:`Frame` objects (the attributes the drivers read: ``arbitration_id``, ``data``,
``timestamp``, ``is_extended_id``, ``is_remote_frame``, ``is_error_frame``, ``dlc``, ``channel``), and whose
:meth:`~FrameIO.send` sends a frame from an id and bytes.

``udp_multicast``: the wire format is python-can's own (one msgpack map per datagram, the keys of
``can.interfaces.udp_multicast.utils.pack_message``), read and written here on a duplicate of
the bus's socket, non-blocking, with the kernel receive timestamp (``SO_TIMESTAMPNS``) that
python-can enabled. Any python-can peer (``can.Bus(interface="udp_multicast")``) reads what we
send and we read what it sends. A datagram that is not such a map is a malformed frame: counted
(:attr:`FrameIO.malformed`) and skipped; the bus stays up. The drain is one call of a C function
(``gatewayd/_canio.c``, built by ``make install``): recvmmsg() of everything queued and the
msgpack map of each datagram unpacked into a :class:`Frame`, ≈ 1 µs per frame against ≈ 12 µs
for a recvmsg() and msgpack.unpackb() per datagram in Python. :func:`unpack_datagram` is the
reference: any datagram not of the plain shape python-can writes is handed back to it, so both
paths accept and refuse the same datagrams (``UdpMulticastIO.compiled = False`` reads with the
reference alone; tests/unit/test_canio_kernel.py compares them).

Every other interface: python-can's ``recv`` for the first frame, ``recv(0)`` to drain, and
``can.Message`` frames (they have the same attributes).
"""
from __future__ import annotations

import errno
import os
import select
import socket
import struct
import time
from typing import Any, Iterable

import can
import msgpack

from .compiled import PURE_PYTHON

try:                                     # the compiled drain (gatewayd/_canio.c)
    from . import _canio
except ImportError:                      # no C compiler at install: the Python reference below
    _canio = None
if PURE_PYTHON:
    _canio = None                        # (the reference code everywhere, as the estimators)

#: CiA 301 SYNC: the cycle clock that the core produces (``cycle.sync_producer``) and listens to
SYNC_ID = 0x080
#: at most this many frames per read (a burst is handed on in slices, never held back)
MAX_BATCH = 256
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
_MAX_ID = 0x1FFFFFFF


class Frame:
    """One received (or emulated) CAN frame: the attributes of ``can.Message`` that we read."""

    __slots__ = ("arbitration_id", "data", "timestamp", "is_extended_id", "is_remote_frame",
                 "is_error_frame", "dlc", "is_fd", "channel")

    def __init__(self, arbitration_id: int, data: bytes, timestamp: float = 0.0,
                 is_extended_id: bool = False, is_remote_frame: bool = False,
                 is_error_frame: bool = False, dlc: int | None = None, is_fd: bool = False,
                 channel: Any = None):
        self.arbitration_id = arbitration_id
        self.data = data
        self.timestamp = timestamp
        self.is_extended_id = is_extended_id
        self.is_remote_frame = is_remote_frame
        self.is_error_frame = is_error_frame
        self.dlc = len(data) if dlc is None else dlc
        self.is_fd = is_fd
        self.channel = channel

    def to_message(self) -> can.Message:
        """The same frame as a ``can.Message`` (log writers, python-can tools)."""
        return can.Message(timestamp=self.timestamp, arbitration_id=self.arbitration_id,
                           data=self.data, is_extended_id=self.is_extended_id,
                           is_remote_frame=self.is_remote_frame, is_error_frame=self.is_error_frame,
                           dlc=self.dlc, is_fd=self.is_fd, channel=self.channel)

    def __repr__(self) -> str:
        return f"Frame(0x{self.arbitration_id:03X}, {bytes(self.data).hex()}, t={self.timestamp:.6f})"


def as_message(frame: Any) -> can.Message:
    """``can.Message`` of a :class:`Frame` or a ``can.Message`` (unchanged)."""
    return frame.to_message() if isinstance(frame, Frame) else frame


# -- python-can's udp_multicast datagram ------------------------------------------------------

def pack_datagram(packer: msgpack.Packer, arbitration_id: int, data: bytes, *,
                  is_extended_id: bool = False, is_remote_frame: bool = False,
                  timestamp: float | None = None) -> bytes:
    """A datagram as python-can's ``pack_message`` writes it (same keys, same order)."""
    return packer.pack({
        "timestamp": time.time() if timestamp is None else timestamp,
        "arbitration_id": arbitration_id, "is_extended_id": is_extended_id,
        "is_remote_frame": is_remote_frame, "is_error_frame": False, "channel": None,
        "dlc": len(data), "data": data, "is_fd": False, "bitrate_switch": False,
        "error_state_indicator": False,
    })


def unpack_datagram(raw: bytes, timestamp: float, fd: bool = False) -> Frame | None:
    """The frame of one datagram; None when it is not a valid python-can udp_multicast frame
    (or an FD frame on a classic bus). Never raises."""
    try:
        d = msgpack.unpackb(raw, raw=False)
        aid = d["arbitration_id"]
        data = d["data"]
        ext = d.get("is_extended_id", True)
        is_fd = d.get("is_fd", False)
        if type(aid) is not int or not 0 <= aid <= (_MAX_ID if ext else 0x7FF) \
                or not isinstance(data, (bytes, bytearray)) or len(data) > (64 if is_fd else 8):
            return None
        if is_fd and not fd:
            return None
        return Frame(aid, data, timestamp, bool(ext), bool(d.get("is_remote_frame", False)),
                     bool(d.get("is_error_frame", False)), d.get("dlc", len(data)), bool(is_fd))
    except Exception:
        return None


class FrameIO:
    """Batch reads and cheap sends on one open bus (python-can's own path)."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.malformed = 0                # datagrams that were not frames (udp_multicast)

    def fileno(self) -> int | None:
        """A descriptor that polls readable when a frame is queued (SocketCAN), else None."""
        if type(self.bus).__name__ == "SocketcanBus":
            return self.bus.fileno()
        return None

    def read_ready(self) -> list[Any]:
        """:meth:`read` without waiting: the caller's poll said a frame is queued."""
        return self.read(0.0)

    def read(self, timeout: float) -> list[Any]:
        """Frames already queued, waiting up to ``timeout`` s for the first; [] on timeout.
        Raises ``can.CanOperationError`` (with ``error_code``) when the link fails."""
        m = self.bus.recv(timeout)
        if m is None:
            return []
        out = [m]
        recv = self.bus.recv
        while len(out) < MAX_BATCH:
            m = recv(0)
            if m is None:
                break
            out.append(m)
        return out

    def send(self, arbitration_id: int, data: bytes, *, is_extended_id: bool = False) -> None:
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                  is_extended_id=is_extended_id), timeout=0.01)

    def send_frame(self, frame: Any) -> None:
        if isinstance(frame, can.Message):
            self.bus.send(frame, timeout=0.01)
        else:
            self.send(frame.arbitration_id, frame.data, is_extended_id=frame.is_extended_id)

    def send_frames(self, frames: list[Any]) -> int:
        """Send a burst in order; returns how many could not be sent (each is lost, as on a bus
        that refuses a frame; the rest still go)."""
        failed = 0
        for f in frames:
            try:
                self.send_frame(f)
            except can.CanError:
                failed += 1
        return failed

    def accept_only(self, ids: Iterable[int] | None) -> None:
        """Keep only standard frames with these ids (None: all): the bus's own filters
        (``bus.set_filters``: kernel filters on SocketCAN), which python-can's receive path
        applies. UdpMulticastIO, which reads around python-can, drops them in its drain."""
        self.bus.set_filters(None if ids is None else
                             [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])

    def close(self) -> None:
        pass


class UdpMulticastIO(FrameIO):
    """udp_multicast without python-can's per-frame path: drain the socket, unpack with msgpack."""

    def __init__(self, bus: can.BusABC):
        super().__init__(bus)
        mc = bus._multicast                                   # python-can's socket holder
        self._sock = socket.socket(fileno=os.dup(mc._socket.fileno()))
        self._sock.setblocking(False)
        self._fd = self._sock.fileno()
        self._dest = (mc.group, mc.port)
        self._bufsize = mc.max_buffer
        self._anc = socket.CMSG_SPACE(_TIMESPEC.size) if mc.timestamp_nanosecond else 0
        self._fd_bus = getattr(bus, "protocol", None) == can.CanProtocol.CAN_FD
        self._packer = msgpack.Packer(use_bin_type=True)
        self.send_errors = 0
        self.compiled = _canio is not None      # False: read with the Python reference only
        self._rxbuf = bytearray(64 * self._bufsize)  # this reader's recvmmsg() buffers (_canio.c)
        self._accept: bytes | None = None
        self.filtered = 0                       # standard frames of ids this reader does not take

    def accept_only(self, ids: Iterable[int] | None) -> None:
        """Keep only standard frames with these ids (and every extended frame); the others are
        dropped in the drain, before a frame object is built, and counted in ``filtered``.
        On udp_multicast every node hears the whole group, its own frames included: an emulator
        that handles a handful of ids skips its own TPDOs this way. None: keep every frame."""
        if ids is None:
            self._accept = None
            return
        bits = bytearray(256)
        for i in ids:
            if not 0 <= i <= 0x7FF:
                raise ValueError(f"0x{i:X} is not a standard CAN id")
            bits[i >> 3] |= 1 << (i & 7)
        self._accept = bytes(bits)

    def _accepts(self, f: Any) -> bool:
        acc = self._accept
        i = f.arbitration_id
        return acc is None or f.is_extended_id or bool(acc[i >> 3] >> (i & 7) & 1)

    def read(self, timeout: float) -> list[Any]:
        try:
            ready, _, _ = select.select((self._fd,), (), (), timeout)
        except (OSError, ValueError) as e:
            raise can.CanOperationError(f"udp_multicast wait failed: {e}",
                                        error_code=getattr(e, "errno", None)) from e
        if not ready:
            return []
        return self.read_ready()

    def fileno(self) -> int | None:
        return self._fd

    def read_ready(self) -> list[Any]:
        if not self.compiled:
            return self.read_ready_reference()
        items, bad, undecided, err, filtered = _canio.drain_udp(
            self._fd, self._rxbuf, self._bufsize, MAX_BATCH, bool(self._anc), self._fd_bus, Frame,
            self._accept)
        self.malformed += bad
        self.filtered += filtered
        if undecided:                      # datagrams of an unusual shape: the reference judges
            judged = []
            for it in items:
                if type(it) is tuple:
                    it = unpack_datagram(it[0], it[1], self._fd_bus)
                    if it is None:
                        self.malformed += 1
                        continue
                    if not self._accepts(it):
                        self.filtered += 1
                        continue
                judged.append(it)
            items = judged
        if err and not items:
            raise can.CanOperationError(f"udp_multicast receive failed: {os.strerror(err)}",
                                        error_code=err)
        return items

    def read_ready_reference(self) -> list[Any]:
        """:meth:`read_ready` in Python: one recvmsg() and :func:`unpack_datagram` per datagram."""
        out: list[Any] = []
        recvmsg, size, anc, fd_bus = self._sock.recvmsg, self._bufsize, self._anc, self._fd_bus
        unpack_ts = _TIMESPEC.unpack
        while len(out) < MAX_BATCH:
            try:
                raw, ancdata, _, _ = recvmsg(size, anc)
            except BlockingIOError:
                break
            except InterruptedError:
                continue
            except OSError as e:
                if out:
                    break                       # hand on what came; the next read raises
                raise can.CanOperationError(f"udp_multicast receive failed: {e}",
                                            error_code=e.errno) from e
            if ancdata:
                sec, nsec = unpack_ts(ancdata[0][2])
                t = sec + nsec * 1e-9
            else:
                t = time.time()
            f = unpack_datagram(raw, t, fd_bus)
            if f is None:
                self.malformed += 1
                continue
            if not self._accepts(f):
                self.filtered += 1
                continue
            out.append(f)
        return out

    def send_frames(self, frames: list[Any]) -> int:
        """One sendmmsg() of the burst (gatewayd/_canio.c; the reference: :meth:`send_frame` of
        each, FrameIO.send_frames)."""
        if not self.compiled:
            return super().send_frames(frames)
        try:
            _, failed, _ = _canio.send_udp(self._fd, self._dest[0], self._dest[1], frames)
        except OSError:                    # (a closed socket: every frame is lost)
            failed = len(frames)
        self.send_errors += failed
        return failed

    def send_frame(self, frame: Any) -> None:
        self.send(frame.arbitration_id, frame.data, is_extended_id=frame.is_extended_id,
                  is_remote_frame=frame.is_remote_frame)

    def send(self, arbitration_id: int, data: bytes, *, is_extended_id: bool = False,
             is_remote_frame: bool = False) -> None:
        payload = pack_datagram(self._packer, arbitration_id, bytes(data), is_extended_id=is_extended_id,
                                is_remote_frame=is_remote_frame)
        try:
            self._sock.sendto(payload, self._dest)
        except BlockingIOError:
            self.send_errors += 1               # socket buffer full: the frame is lost, as on a bus
            raise can.CanOperationError("udp_multicast send buffer full",
                                        error_code=errno.ENOBUFS) from None
        except OSError as e:
            self.send_errors += 1
            raise can.CanOperationError(f"udp_multicast send failed: {e}", error_code=e.errno) from e

    def close(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass


def frame_io(bus: can.BusABC) -> FrameIO:
    """The batch I/O of an open python-can bus."""
    if type(bus).__name__ == "UdpMulticastBus" and getattr(bus, "_multicast", None) is not None:
        return UdpMulticastIO(bus)
    return FrameIO(bus)
