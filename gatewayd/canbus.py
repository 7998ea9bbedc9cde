"""CAN transport: one python-can bus, its own receive loop, dispatch by arbitration id.

The loop is ours (python-can's Notifier thread dies on the first unhandled error): it switches on
the error — link down (ENETDOWN) marks the bus down and keeps the socket; a vanished adapter
(ENODEV, or any other failure) closes the bus and recreates it with exponential backoff. Kernel
filters are installed for exactly the ids that have handlers (where they run below Python), so the hot path sees only our
frames; on SocketCAN the receive buffer is enlarged for bursts.

``udp_multicast`` buses are kept on the loopback interface (TTL 0, multicast interface
127.0.0.1) unless ``loopback_only`` is false, so that a HIL pair on one host never sends CAN
traffic onto the LAN.
"""
from __future__ import annotations

import errno
import logging
import socket
import threading
from typing import Any, Callable, Sequence

import can

from .canio import FrameIO, frame_io
from .realtime import set_realtime

log = logging.getLogger("gatewayd.can")


Handler = Callable[[can.Message], None]


def open_bus(interface: str, channel: Any, *, bitrate: int | None = None,
             loopback_only: bool = True, receive_buffer: int | None = None,
             options: dict[str, Any] | None = None) -> can.BusABC:
    """Open a python-can bus by interface name and keyword configuration."""
    kw = dict(options or {})
    if bitrate is not None and interface not in ("udp_multicast", "virtual", "socketcan"):
        kw.setdefault("bitrate", bitrate)
    if interface == "udp_multicast":
        kw.setdefault("fd", False)
        if loopback_only:
            kw["hop_limit"] = 0
    bus = can.Bus(interface=interface, channel=channel, **kw)
    if interface == "udp_multicast" and loopback_only:
        _keep_multicast_on_loopback(bus)
    if receive_buffer and interface in ("socketcan", "udp_multicast"):
        # SocketCAN's raw socket, or the multicast socket under python-can's udp_multicast
        sock = getattr(bus, "socket", None) or getattr(getattr(bus, "_multicast", None), "_socket", None)
        if sock is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer)
            except OSError as e:   # pragma: no cover - depends on rmem_max
                log.warning("could not raise SO_RCVBUF: %s", e)
    return bus


def _keep_multicast_on_loopback(bus: can.BusABC) -> None:
    """Send and receive the multicast group on 127.0.0.1 only (python-can joins on INADDR_ANY)."""
    mc = getattr(bus, "_multicast", None)
    sock = getattr(mc, "_socket", None)
    if sock is None or getattr(mc, "ip_version", 4) != 4:
        raise can.CanInitializationError(
            "loopback_only needs an IPv4 multicast group for udp_multicast (e.g. 239.74.163.2)")
    lo = socket.inet_aton("127.0.0.1")
    group = socket.inet_aton(mc.group)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, lo)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    try:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, group + socket.inet_aton("0.0.0.0"))
    except OSError:
        pass
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, group + lo)
    # the socket is bound to INADDR_ANY on the shared port: without this Linux delivers every
    # group's datagrams on that port to it, and two HIL pairs on one host would mix their buses
    try:
        sock.setsockopt(socket.IPPROTO_IP, getattr(socket, "IP_MULTICAST_ALL", 49), 0)
    except OSError:   # pragma: no cover - not Linux
        pass


#: python-can buses whose set_filters() would only filter in Python
_PYTHON_FILTERED = {"VirtualBus", "UdpMulticastBus"}


class BusRunner:
    """A named bus: handler table, receive thread, reconnects, counters."""

    def __init__(self, name: str, opener: Callable[[], can.BusABC], *, own_loop: bool = True,
                 rt_priority: int | None = None):
        self.rt_priority = rt_priority
        self.name = name
        self._opener = opener
        self.handlers: dict[int, Handler] = {}
        self.bus: can.BusABC | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._own_loop = own_loop
        self.state = "closed"          # closed | up | down | reconnecting
        self.frames = 0
        self.unhandled = 0
        self.error_frames = 0
        self.bus_errors = 0
        self.reconnects = 0
        self.malformed = 0             # datagrams that were not CAN frames (udp_multicast)
        self.last_error = ""
        self.io: FrameIO | None = None     # batch receive of the open bus
        self.tap: Handler | None = None    # sees every received frame (recording)
        self.on_open: list[Callable[[can.BusABC], None]] = []   # e.g. (re)arm a periodic SYNC
        self._send_lock = threading.Lock()

    # BusPort -------------------------------------------------------------------------------
    def register(self, arbitration_id: int, handler: Handler) -> None:
        if arbitration_id in self.handlers:
            raise ValueError(f"bus {self.name}: 0x{arbitration_id:03X} has two handlers")
        self.handlers[arbitration_id] = handler

    def send(self, msg: can.Message) -> None:
        bus = self.bus
        if bus is None:
            raise can.CanOperationError(f"bus {self.name} is not open")
        with self._send_lock:
            bus.send(msg, timeout=0.01)

    # lifecycle -----------------------------------------------------------------------------
    def open(self) -> None:
        self.bus = self._opener()
        self.io = frame_io(self.bus)
        self._apply_filters()
        self.state = "up"
        for hook in self.on_open:
            try:
                hook(self.bus)
            except Exception as e:
                log.error("bus %s: start-up hook failed: %s", self.name, e)

    def _apply_filters(self) -> None:
        # Only where the filter runs below Python (SocketCAN kernel filters, adapter hardware):
        # on virtual and udp_multicast python-can would match every frame in Python, which the
        # dispatch table already does for free (unknown ids are counted as `unhandled`).
        if type(self.bus).__name__ in _PYTHON_FILTERED:
            return
        if self.bus is not None and self.handlers:
            self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                  for i in sorted(self.handlers)])

    def start(self) -> None:
        """Run the receive loop (which opens, and reopens, the bus as needed)."""
        if self._own_loop:
            self._thread = threading.Thread(target=self._loop, name=f"gatewayd-rx-{self.name}",
                                            daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self._close()
        self.state = "closed"

    def _close(self) -> None:
        bus, self.bus = self.bus, None
        io, self.io = self.io, None
        if io is not None:
            self.malformed += io.malformed
            io.close()
        if bus is not None:
            try:
                bus.shutdown()
            except Exception as e:  # pragma: no cover
                log.debug("shutdown of %s: %s", self.name, e)

    def dispatch(self, msg: can.Message) -> None:
        """Hand one frame to its handler (log replay; the receive loop hands batches)."""
        self.dispatch_batch((msg,))

    def _loop(self) -> None:
        set_realtime(self.rt_priority)
        backoff = 0.05
        while not self._stop.is_set():
            bus = self.bus
            if bus is None:
                try:
                    self.open()
                    self.reconnects += 1
                    log.warning("bus %s reopened", self.name)
                    backoff = 0.05
                except Exception as e:
                    self.state = "reconnecting"
                    self.last_error = str(e)
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, 2.0)
                    continue
                bus = self.bus
            try:
                batch = self.io.read(0.05)
            except can.CanOperationError as e:
                self.bus_errors += 1
                self.last_error = str(e)
                code = getattr(e, "error_code", None)
                if code == errno.ENETDOWN:
                    self.state = "down"      # socket stays bound; wait for link up
                    self._stop.wait(0.05)
                    continue
                log.warning("bus %s failed (%s); recreating", self.name, e)
                self._close()
                self.state = "reconnecting"
                continue
            except Exception as e:   # adapter gone, decode error in the interface, …
                self.bus_errors += 1
                self.last_error = str(e)
                log.warning("bus %s failed (%s); recreating", self.name, e)
                self._close()
                self.state = "reconnecting"
                self._stop.wait(backoff)
                continue
            if batch:
                self.state = "up"
                self.dispatch_batch(batch)

    def dispatch_batch(self, frames: Sequence[Any]) -> None:
        """Hand each frame to its handler by arbitration id (the hot path: lookups hoisted out of
        the loop). Error frames and unknown or extended ids are counted; a handler that raises
        is counted in ``bus_errors`` and never kills the bus."""
        handlers, tap = self.handlers, self.tap
        self.frames += len(frames)
        for f in frames:
            if tap is not None:
                tap(f)
            h = handlers.get(f.arbitration_id)
            if h is None or f.is_extended_id or f.is_error_frame:
                if f.is_error_frame:
                    self.error_frames += 1
                else:
                    self.unhandled += 1
                continue
            try:
                h(f)
            except Exception:      # a handler bug must not kill the bus
                self.bus_errors += 1
                log.exception("handler for 0x%03X failed", f.arbitration_id)

    def health(self) -> dict[str, Any]:
        return {"state": self.state, "frames": self.frames, "unhandled": self.unhandled,
                "error_frames": self.error_frames, "bus_errors": self.bus_errors,
                "malformed": self.malformed + (self.io.malformed if self.io is not None else 0),
                "reconnects": self.reconnects, "last_error": self.last_error}
