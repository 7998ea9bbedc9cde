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
import heapq
import logging
import socket
import select
import threading
import time
from typing import Any, Callable, Sequence

import can

from .canio import FrameIO, frame_io
from .realtime import set_realtime
from .supervision import Backoff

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
    """A named bus: handler table, receive loop, reconnects, counters.

    ``own_loop``: a receive thread of its own; otherwise a :class:`ReceiveLoop` (all of a
    daemon's pollable buses in one thread) or the caller (replay: ``dispatch``) drives it.
    """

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
        self.retry_at = 0.0                # monotonic time of the next reopen try
        self._backoff = Backoff(0.05, 2.0)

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

    # receive ---------------------------------------------------------------------------------
    def _try_open(self) -> bool:
        """(Re)open a closed bus; on failure schedule the next try with exponential backoff."""
        try:
            self.open()
        except Exception as e:
            self.state = "reconnecting"
            self.last_error = str(e)
            self.retry_at = time.monotonic() + self._backoff.failed()
            return False
        self.reconnects += 1
        log.warning("bus %s reopened", self.name)
        self._backoff.reset()
        return True

    def fileno(self) -> int | None:
        """The open bus's pollable descriptor (None: closed, or a bus without one)."""
        return self.io.fileno() if self.io is not None else None

    def receive(self, timeout: float, *, ready: bool = False) -> float:
        """Read what has arrived (waiting up to ``timeout`` s) and dispatch it; ``ready``: the
        descriptor was reported readable, read without waiting again. Returns how long to leave
        the bus alone: 0, or a pause after a failure (the link is down, or the bus was closed
        and is reopened after the backoff)."""
        batch, pause = self.read(timeout, ready=ready)
        if batch:
            self.dispatch_batch(batch)
        return pause

    def read(self, timeout: float, *, ready: bool = False) -> tuple[Sequence[Any], float]:
        """(frames, pause) of :meth:`receive`, without dispatching them."""
        try:
            batch = self.io.read_ready() if ready else self.io.read(timeout)
        except can.CanOperationError as e:
            self.bus_errors += 1
            self.last_error = str(e)
            if getattr(e, "error_code", None) == errno.ENETDOWN:
                self.state = "down"          # socket stays bound; wait for link up
                return (), 0.05
            log.warning("bus %s failed (%s); recreating", self.name, e)
            self._close()
            self.state = "reconnecting"
            self.retry_at = 0.0              # reopen at once
            return (), 0.0
        except Exception as e:   # adapter gone, decode error in the interface, …
            self.bus_errors += 1
            self.last_error = str(e)
            log.warning("bus %s failed (%s); recreating", self.name, e)
            self._close()
            self.state = "reconnecting"
            self.retry_at = time.monotonic() + self._backoff.delay
            return (), self._backoff.delay
        if batch:
            self.state = "up"
        return batch, 0.0

    def _loop(self) -> None:
        set_realtime(self.rt_priority)
        while not self._stop.is_set():
            if self.bus is None:
                if time.monotonic() < self.retry_at or not self._try_open():
                    self._stop.wait(max(0.0, self.retry_at - time.monotonic()))
                    continue
            pause = self.receive(0.05)
            if pause:
                self._stop.wait(pause)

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


class ReceiveLoop:
    """One receive thread for several buses with pollable descriptors (SocketCAN, udp_multicast).

    One ``select`` over every open bus, then each ready bus drained and dispatched in turn: the
    cycle's frames are handled by one thread holding the GIL, in the order the buses delivered
    them, instead of one thread per bus handing the GIL back and forth (every switch costs, and
    a thread that keeps the GIL for its 5 ms switch interval runs its bus rounds ahead of the
    others). Closed buses are reopened with each runner's own backoff; a bus whose link is down
    is left alone for the pause its runner asks for.
    """

    def __init__(self, runners: Sequence[BusRunner], *, rt_priority: int | None = None):
        self.runners = list(runners)
        self.rt_priority = rt_priority
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="gatewayd-rx", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)

    def _plan(self, now: float, pause_until: dict[str, float]):
        """What to poll until something changes: {fd: runner}, its fd list, the runners without
        a descriptor, and the time at which the plan must be made again (a reopen or a pause
        ends; at most 50 ms)."""
        wake = now + 0.05
        fds: dict[int, BusRunner] = {}
        unpollable: list[BusRunner] = []
        for r in self.runners:
            if r.bus is None and (now < r.retry_at or not r._try_open()):
                wake = min(wake, r.retry_at)
                continue
            if now < pause_until[r.name]:
                wake = min(wake, pause_until[r.name])
                continue
            fd = r.fileno()
            if fd is None:
                unpollable.append(r)     # (not expected for these interfaces) polled below
            else:
                fds[fd] = r
        return fds, list(fds), unpollable, wake

    def _loop(self) -> None:
        set_realtime(self.rt_priority)
        pause_until = {r.name: 0.0 for r in self.runners}
        runners = self.runners
        ios: tuple = ()
        fds: dict[int, BusRunner] = {}
        fd_list: list[int] = []
        unpollable: list[BusRunner] = []
        valid_until = -1.0
        stop, monotonic, sel = self._stop, time.monotonic, select.select
        while not stop.is_set():
            now = monotonic()
            cur = tuple([r.io for r in runners])
            if now >= valid_until or cur != ios:       # (io objects compare by identity)
                fds, fd_list, unpollable, valid_until = self._plan(now, pause_until)
                ios = tuple([r.io for r in runners])
            timeout = max(0.0, valid_until - now)
            if unpollable:
                timeout = min(timeout, 1e-3)
            if not fd_list:
                stop.wait(timeout)
                ready: list[int] = []
            else:
                try:
                    ready = sel(fd_list, (), (), timeout)[0]
                except (OSError, ValueError):
                    ready = fd_list          # a descriptor went bad: each read reports its bus
            if len(ready) == 1 and not unpollable:          # the common case: one bus had frames
                r = fds[ready[0]]
                batch, pause = r.read(0.0, ready=True)
                if pause:
                    pause_until[r.name] = monotonic() + pause
                    valid_until = -1.0
                if batch:
                    r.dispatch_batch(batch)
                continue
            batches = []
            for r, ready_fd in [(fds[fd], True) for fd in ready] + [(r, False) for r in unpollable]:
                batch, pause = r.read(0.0, ready=ready_fd)
                if pause:
                    pause_until[r.name] = monotonic() + pause
                    valid_until = -1.0
                if batch:
                    batches.append((r, batch))
            if len(batches) == 1:
                batches[0][0].dispatch_batch(batches[0][1])
            elif batches:
                self._dispatch_in_time_order(batches)

    @staticmethod
    def _dispatch_in_time_order(batches: list[tuple[BusRunner, Sequence[Any]]]) -> None:
        """Several buses had frames: hand them on in receive-time order (each bus's own order
        kept), so that a bus drained first cannot run whole cycles ahead of the others — the
        cycle trigger would see its repeated inputs as missed cycles."""
        merged = heapq.merge(*([(f.timestamp, i, k, f) for k, f in enumerate(b)]
                               for i, (_, b) in enumerate(batches)))
        run_i, run = -1, []
        for _, i, _, f in merged:
            if i != run_i:
                if run:
                    batches[run_i][0].dispatch_batch(run)
                run_i, run = i, []
            run.append(f)
        if run:
            batches[run_i][0].dispatch_batch(run)
