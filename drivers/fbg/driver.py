"""What the FBG interrogator drivers share (drivers.hyperion, drivers.sm130; docs/fbg.md).

Config model (gratings, window, ages, timeouts, backoff), the I/O thread with reconnection and
exponential backoff, scan bookkeeping (serial gaps, time source, peak → grating assignment,
counters) and the cycle side (``update``, ``health``, the ``fbg/peaks`` stream). A subclass
implements :meth:`FbgDriver._session`: connect, set-up queries, then receive scans and hand
each to :meth:`FbgDriver._on_scan` until the link fails (raise) or the driver stops (return).

Threading: the I/O thread is the only writer of the counters and of ``_latest`` (a new
immutable record per scan, swapped in by one reference assignment); the cycle and health
threads only read. Nothing here blocks the cycle.
"""
from __future__ import annotations

import json
import logging
import math
import socket
import threading
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Sequence

import numpy as np

from gatewayd.errors import DeviceError, LinkDown
from gatewayd.state import is_fresh, sample_age
from gatewayd.streams import StreamSpec
from gatewayd.supervision import Backoff, supervise

from ..base import Arrived, Driver, DriverContext, HealthBuilder, SignalSpec, SourceHealth
from .frames import ParseError, PeakAssigner, Scan
from .params import FbgParams

log = logging.getLogger("gatewayd.fbg")

GROUP = "gratings"
FIELDS = ("wavelength",)



def close_socket(s: socket.socket) -> None:
    """Shut down and close, ignoring a peer that is already gone (driver and emulators)."""
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass

@dataclass(frozen=True, slots=True)
class LatestScan:
    """The newest scan, as the cycle sees it (immutable; replaced as a whole)."""

    serial: int
    stamp: float                 # sample time (s since epoch)
    t_rx: float                  # receive time
    peaks: list[list[float]]     # raw peaks per channel (nm)
    wavelength: np.ndarray       # per grating, NaN where missing
    found: np.ndarray            # per grating: a peak was assigned
    missing: int
    error: int


COUNTERS = ("scans", "frames", "dropped", "duplicates", "serial_resets", "malformed",
            "garbage_bytes", "reconnects", "connect_failures", "timeouts", "missing_peaks",
            "extra_peaks", "ambiguous_peaks", "clock_fallbacks", "device_errors", "frame_timeouts")


def recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise LinkDown("connection closed by the interrogator")
        buf += chunk
    return bytes(buf)


class FbgDriver(Driver):
    """Base of the interrogator drivers: I/O thread, bookkeeping, state, health, stream."""

    params_model: ClassVar[type[FbgParams]] = FbgParams
    #: serial numbers wrap at 2**serial_bits
    serial_bits: ClassVar[int] = 64
    protocol: ClassVar[str] = "fbg"
    #: raw-input recording (gatewayd.rawio): ``raw_tap(event, t, payload)`` sees every read of
    #: the link and its opening and end; None when not recording
    raw_tap: Callable[[int, float, bytes], None] | None = None
    #: replay: start() opens nothing, the recorded input comes through replay_raw()
    offline: bool = False

    def __init__(self, name: str, params: FbgParams, ctx: DriverContext):
        super().__init__(name, params, ctx)
        p = params
        self.clock: Callable[[], float] = ctx.clock
        self.grating_names = [g.name for g in p.gratings]
        self.assigner = PeakAssigner([(g.channel, g.nominal_nm) for g in p.gratings], p.window_nm)
        self.max_age_s = p.max_age_s
        self.period_s = 1.0 / p.nominal_rate_hz
        self.timeout_s = p.timeout_ms * 1e-3
        # one frame may take at most this long from its first byte to its last: a partial frame
        # older than a sample may be is dropped and the decoder resyncs (frame_timeouts)
        self.max_frame_s = max(2.0 * self.max_age_s, 0.01)
        self.tolerance_s = p.clock_tolerance_ms * 1e-3
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._latest: LatestScan | None = None
        self._written: LatestScan | None = None
        self._published: LatestScan | None = None
        self._every_cycle = p.peaks_stream == "cycle"
        self._last_serial: int | None = None
        self._last_stamp = -math.inf
        self.clock_offset_s: float | None = None
        self.time_source: str | None = None
        self.connected = False
        self._scans_before = 0
        self.connects = 0
        self.last_error: str | None = None
        self.device: dict[str, Any] = {}
        self.setup_problems: list[str] = []
        self._arrived: Arrived | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._socks: set[socket.socket] = set()
        self._socks_lock = threading.Lock()

    # -- plugin interface --------------------------------------------------------------------
    def signals(self) -> list[SignalSpec]:
        return [SignalSpec(GROUP, list(self.grating_names), FIELDS, self.max_age_s)]

    def cycle_inputs(self) -> list[str]:
        return [f"{self.name}/scan"] if self.params.cycle else []

    def bind(self, arrived: Sequence[Arrived]) -> None:
        if self.params.cycle:
            self._arrived = arrived[0]

    def start(self) -> None:
        """Start the I/O thread (returns at once; connecting happens there). ``offline``
        (replay): no thread, the input comes from :meth:`replay_raw`."""
        if self.offline or (self._thread is not None and self._thread.is_alive()):
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"gatewayd-{self.protocol}-{self.name}")
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._close_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def update(self, blocks: list[Any], now: float) -> None:
        lt = self._latest
        if lt is None or lt is self._written:
            return
        (blk,) = blocks
        blk.field("wavelength")[:] = lt.wavelength
        blk.stamp[:] = lt.stamp
        blk.ok[:] = lt.found
        self._written = lt

    def has_data(self) -> bool:
        return self._latest is not None

    def streams(self) -> dict[str, StreamSpec]:
        return {self.params.stream: StreamSpec("peaks")}

    def stream_values(self, now: float) -> dict[str, dict[str, Any]]:
        lt = self._latest
        if lt is None or (lt is self._published and not self._every_cycle):
            return {}
        self._published = lt
        return {self.params.stream: {"t": lt.stamp, "serial": lt.serial, "peaks": lt.peaks,
                                     "valid": is_fresh(sample_age(lt.stamp, now), self.max_age_s)}}

    def health(self, now: float) -> SourceHealth:
        lt = self._latest
        age = None if lt is None else sample_age(lt.stamp, now)
        hb = HealthBuilder()
        if not self.connected:
            hb.error("disconnected" + (f": {self.last_error}" if self.last_error else ""))
        if lt is None:
            hb.error("no data")
        elif not is_fresh(age, self.max_age_s):
            hb.error(f"stale ({age * 1e3:.1f} ms > {self.max_age_s * 1e3:g} ms)")
        for note in self.setup_problems:
            hb.degraded(note)
        missing: list[str] = []
        if lt is not None:
            if lt.missing:
                missing = [n for n, f in zip(self.grating_names, lt.found) if not f]
                hb.degraded(f"{len(missing)} grating(s) without a peak")
            if lt.error:
                hb.degraded(f"interrogator error code {lt.error}")
        return hb.build(
            dict(self.counters), nodes_key=None,
            connected=self.connected, last_error=self.last_error,
            age_s=age, serial=None if lt is None else lt.serial,
            missing_gratings=missing, device=dict(self.device),
            time_source=self.time_source,
            clock_offset_ms=None if self.clock_offset_s is None else self.clock_offset_s * 1e3,
            endpoint=self.endpoint(),
        )

    # -- for subclasses ----------------------------------------------------------------------
    def endpoint(self) -> str:
        return self.params.host

    def _session(self) -> None:
        """Connect, query, receive until the link fails (raise) or ``_stop`` is set (return)."""
        raise TypeError(f"{type(self).__name__} must implement _session (one per protocol)")

    def _open(self, port: int) -> socket.socket:
        """A TCP connection to host:port with the driver's timeout, registered for stop()."""
        s = socket.create_connection((self.params.host, port), timeout=self.timeout_s)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.settimeout(self.timeout_s)
        with self._socks_lock:
            self._socks.add(s)
        if self._stop.is_set():
            self._close(s)
            raise LinkDown("stopping")
        return s

    def _close(self, s: socket.socket) -> None:
        with self._socks_lock:
            self._socks.discard(s)
        close_socket(s)

    def _close_all(self) -> None:
        with self._socks_lock:
            socks = list(self._socks)
        for s in socks:
            self._close(s)

    def _connected(self) -> None:
        """The link is up and set up: count a reconnection after the first connection."""
        if self.connects:
            self.counters["reconnects"] += 1
        self.connects += 1
        self._last_serial = None           # an outage is a reconnection, not dropped scans
        self._last_stamp = -math.inf
        self.connected = True
        self.last_error = None
        log.info("%s: connected to %s", self.name, self.endpoint())

    # -- I/O thread ----------------------------------------------------------------------------
    def _run(self) -> None:
        b = self.params.reconnect_backoff_ms
        supervise(self._stop, self._one_session, Backoff(b.min * 1e-3, b.max * 1e-3), self._session_ended)

    def _one_session(self) -> None:
        self._scans_before = self.counters["scans"]
        try:
            self._session()
        finally:
            self._close_all()
            if self._stop.is_set():
                self.connected = False              # (stopped: no end of session is booked)

    def _session_ended(self, e: BaseException | None) -> bool:
        """Book a session's end; True when it delivered scans (the backoff starts over)."""
        timeout = isinstance(e, (TimeoutError, socket.timeout))
        if timeout:
            err: str | None = f"timeout ({e or 'no reply'})"
        elif isinstance(e, (OSError, ParseError, ValueError, DeviceError)):   # LinkDown: OSError
            err = f"{type(e).__name__}: {e}"
        elif e is not None:                                     # a bug: keep the thread alive
            log.error("%s: I/O thread", self.name, exc_info=e)
            err = f"{type(e).__name__}: {e}"
        else:
            err = None
        tap = self.raw_tap
        if tap is not None:
            from gatewayd.rawio import END, json_payload
            tap(END, self.clock(), json_payload({"error": err, "timeout": timeout, "was_up": self.connected}))
        return self._book_end(err, timeout, self.connected)

    def _book_end(self, err: str | None, timeout: bool, was_up: bool) -> bool:
        if timeout:
            self.counters["timeouts"] += 1
        self.connected = False
        if not was_up:
            self.counters["connect_failures"] += 1
        self.last_error = err
        if was_up:
            log.warning("%s: link to %s lost: %s", self.name, self.endpoint(), err)
        else:
            log.debug("%s: connecting to %s failed: %s", self.name, self.endpoint(), err)
        return self.counters["scans"] > self._scans_before

    def _serial_delta(self, serial: int, last: int) -> int:
        bits = self.serial_bits
        d = (serial - last) & ((1 << bits) - 1)
        return d - (1 << bits) if d >= 1 << (bits - 1) else d

    def _on_scan(self, scan: Scan, t_rx: float) -> bool:
        """Book-keep one scan; False when it repeats the last serial (not a new scan)."""
        c = self.counters
        last = self._last_serial
        if last is not None:
            d = self._serial_delta(scan.serial, last)
            if d == 0:
                c["duplicates"] += 1
                return False
            if d < 0:
                c["serial_resets"] += 1
            elif d > 1:
                c["dropped"] += d - 1
        self._last_serial = scan.serial
        t_dev = scan.timestamp
        self.clock_offset_s = t_rx - t_dev
        mode = self.params.timestamp
        if mode == "receive":
            stamp, src = t_rx, "receive"
        elif mode == "device":
            stamp, src = t_dev, "device"
        elif abs(t_rx - t_dev) <= self.tolerance_s:
            stamp, src = min(t_dev, t_rx), "device"      # never later than it was received
            if stamp < self._last_stamp:                # monotonic within a connection
                stamp = self._last_stamp
        else:
            stamp, src = t_rx, "receive"
            c["clock_fallbacks"] += 1
            if stamp < self._last_stamp:
                stamp = self._last_stamp
        self._last_stamp = stamp
        self.time_source = src
        wl, ac = self.assigner.assign(scan.peaks)
        c["missing_peaks"] += ac.missing
        c["extra_peaks"] += ac.extra
        c["ambiguous_peaks"] += ac.ambiguous
        if scan.error:
            c["device_errors"] += 1
        self._latest = LatestScan(scan.serial, stamp, t_rx, scan.peaks, wl, ~np.isnan(wl),
                                  ac.missing, scan.error)
        c["scans"] += 1
        c["frames"] = c["scans"]               # the runtime's rate_hz counts "frames"
        arrived = self._arrived
        if arrived is not None:
            arrived(stamp)
        return True

    # -- replay (gatewayd.rawio) ------------------------------------------------------------
    def replay_raw(self, event: int, t: float, payload: bytes) -> None:
        """One recorded event of this source's link, handled as the I/O thread handled it live."""
        from gatewayd.rawio import END, OPEN, RX
        if event == END:
            d = json.loads(payload)
            self._book_end(d.get("error"), bool(d.get("timeout")), bool(d.get("was_up")))
        elif event == OPEN:
            self._scans_before = self.counters["scans"]
            self._replay_open(json.loads(payload) if payload else {}, t)
        elif event == RX:
            self._replay_rx(payload, t)

    def _replay_open(self, info: dict[str, Any], t: float) -> None:
        raise TypeError(f"{type(self).__name__} cannot replay a recording")

    def _replay_rx(self, data: bytes, t: float) -> None:
        raise TypeError(f"{type(self).__name__} cannot replay a recording")

    def _replay_feed(self, data: bytes, t: float) -> list:
        """Replayed bytes through the link's decoder (``self.decoder``, reset by ``_replay_open``),
        its garbage and frame time-outs counted as live; returns what it decoded."""
        dec = self.decoder
        if dec is None:                      # bytes before any OPEN: a recording cut at its start
            self.counters["garbage_bytes"] += len(data)
            return []
        prev = self._replay_prev
        out = dec.feed(data, t)
        if dec.garbage_bytes != prev[0] or dec.frame_timeouts != self.counters["frame_timeouts"]:
            self._decoder_counts(dec, prev)
        return out

    def _decoder_counts(self, dec: Any, prev: list[int]) -> None:
        """Add a decoder's new garbage bytes / resyncs (one malformed each) / frame timeouts
        to the counters."""
        g, r = dec.garbage_bytes, dec.resyncs
        self.counters["garbage_bytes"] += g - prev[0]
        self.counters["malformed"] += r - prev[1]
        self.counters["frame_timeouts"] = dec.frame_timeouts
        prev[0], prev[1] = g, r
