"""Emulated FBG interrogators (Hyperion and sm130) serving on TCP, for tests, `sim` and `demo`.

Plant contract: the plant has an attribute ``wavelengths_nm``: an array (or sequence) with one
Bragg wavelength in nm per configured grating, **in the order of the source's ``gratings``
list**; NaN means the grating shows no peak. The emulator reads it at each of its own scans
(``scan_rate_hz``, absolute deadlines, in its own thread) and reports, per channel, the finite
wavelengths of that channel's gratings in ascending order, as the instruments do. The emulator
never steps the plant (``steps_plant = False``): the simulator steps it, and :meth:`on_step`
only counts the steps (``plant_steps``).

Servers listen on ``host`` (127.0.0.1 by default) at the configured ports; port 0 takes an
ephemeral port, readable after :meth:`start` (``command_port`` / ``stream_port`` / ``port``).

Fault injection (thread-safe, for tests): :meth:`drop_scans` (the serial advances without the
scan being delivered: a serial gap), :meth:`inject_garbage` (bytes sent once, before the next
stream frame to every Hyperion stream client / before the next sm130 reply),
:meth:`disconnect_all` (closes every client connection; the servers go on listening),
:meth:`pause` / :meth:`resume` (no scans, and the sm130 answers nothing, while paused),
:meth:`set_accepting` (False: new connections are closed at once). Each scan's (serial, time)
is kept in ``history`` (last 10 000) so that tests can check sample times.
"""
from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections import deque
from typing import Any, Callable, Sequence

import numpy as np

from gatewayd.supervision import Ticker

from .driver import close_socket
from .frames import (
    HYPERION_COMMAND_PORT, HYPERION_PEAKS_PORT, SM130_CHANNELS, SM130_DEFAULT_GRANULARITY,
    SM130_PORT, STATUS_ERROR, CommandDecoder, ParseError, RequestDecoder, encode_frame,
    encode_peaks, encode_reply, encode_sm130_peaks, parse_command,
)

log = logging.getLogger("gatewayd.sim.fbg")

#: garbage sent by :meth:`inject_garbage` by default: no 0x00 (a Hyperion frame starts with
#: status 0), no ASCII digit or space (an sm130 length prefix), so that a decoder skips exactly it
DEFAULT_GARBAGE = b"\xa5GARBAGE\x5a" * 4
_U32 = struct.Struct("<I")


class _Server:
    """A listening TCP socket with an accept thread and one handler thread per connection."""

    def __init__(self, host: str, port: int, handler: Callable[[socket.socket], None], name: str):
        self.host, self.requested_port, self.handler, self.name = host, port, handler, name
        self.sock: socket.socket | None = None
        self.accepting = True
        self.clients: set[socket.socket] = set()
        self.lock = threading.Lock()
        self.connections = 0
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1] if self.sock is not None else self.requested_port

    def start(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.requested_port))
        s.listen(16)
        s.settimeout(0.1)
        self.sock = s
        t = threading.Thread(target=self._accept_loop, name=f"emu-{self.name}-accept", daemon=True)
        t.start()
        self._threads.append(t)

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                break
            if not self.accepting or self._stop.is_set():
                close_socket(conn)
                continue
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self.lock:
                self.clients.add(conn)
                self.connections += 1
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True,
                                 name=f"emu-{self.name}-conn")
            t.start()
            self._threads = [x for x in self._threads if x.is_alive()] + [t]

    def _serve(self, conn: socket.socket) -> None:
        try:
            self.handler(conn)
        except OSError:
            pass
        except Exception:
            log.exception("emulator %s: connection handler", self.name)
        finally:
            self.drop(conn)

    def drop(self, conn: socket.socket) -> None:
        with self.lock:
            self.clients.discard(conn)
        close_socket(conn)

    def snapshot(self) -> list[socket.socket]:
        with self.lock:
            return list(self.clients)

    def disconnect_all(self) -> None:
        for c in self.snapshot():
            self.drop(c)

    def stop(self) -> None:
        self._stop.set()
        if self.sock is not None:
            close_socket(self.sock)
        self.disconnect_all()
        for t in self._threads:
            t.join(timeout=1.0)




class _FbgEmulator:
    """Scan clock, plant sampling and faults shared by both emulators."""

    steps_plant = False

    def __init__(self, grating_channels: Sequence[int], plant: Any, *, scan_rate_hz: float,
                 channels: int, clock: Callable[[], float] = time.time, clock_offset_s: float = 0.0,
                 serial_start: int = 1):
        if not hasattr(plant, "wavelengths_nm"):
            raise ValueError(f"plant {type(plant).__name__} has no attribute wavelengths_nm "
                             "(one Bragg wavelength in nm per configured grating)")
        if not scan_rate_hz > 0:
            raise ValueError(f"scan_rate_hz must be > 0, got {scan_rate_hz}")
        self.grating_channels = [int(c) for c in grating_channels]
        if min(self.grating_channels, default=1) < 1 or max(self.grating_channels, default=1) > channels:
            raise ValueError(f"grating channels must be within 1..{channels}")
        self.plant = plant
        self.scan_rate_hz = float(scan_rate_hz)
        self.channels = channels
        self.clock = clock
        self.clock_offset_s = clock_offset_s
        self.serial = serial_start - 1
        self.scans = 0               # scans delivered (not dropped)
        self.dropped = 0
        self.plant_errors = 0
        self.plant_steps = 0
        self.latest: tuple[int, float, list[list[float]]] | None = None
        self.history: deque[tuple[int, float]] = deque(maxlen=10000)   # (serial, scan time)
        self._drop = 0
        self._garbage: bytes = b""
        self._lock = threading.Lock()
        self._paused = threading.Event()
        self._resumed = threading.Event()
        self._resumed.set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._servers: list[_Server] = []
        self._n = len(self.grating_channels)
        ch = np.asarray(self.grating_channels)
        self._by_channel = [np.flatnonzero(ch == k + 1) for k in range(channels)]

    # -- simulator interface -----------------------------------------------------------------
    def on_step(self, t: float, plant: Any) -> None:
        """The emulator samples the plant at its own scan rate: only count the steps."""
        self.plant_steps += 1

    def start(self) -> None:
        self._scan_once()                # a first scan exists before any client connects
        for s in self._servers:
            s.start()
        self._thread = threading.Thread(target=self._scan_loop, daemon=True,
                                        name=f"emu-{type(self).__name__}-scan")
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._resumed.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        for s in self._servers:
            s.stop()

    # -- faults --------------------------------------------------------------------------------
    def drop_scans(self, n: int = 1) -> None:
        """The next ``n`` scans advance the serial but are not delivered (a serial gap)."""
        with self._lock:
            self._drop += n

    def inject_garbage(self, data: bytes | None = None) -> None:
        """Send ``data`` (default :data:`DEFAULT_GARBAGE`) once: to every Hyperion stream client
        before the next frame, or before the next sm130 reply."""
        with self._lock:
            self._garbage += DEFAULT_GARBAGE if data is None else bytes(data)

    def disconnect_all(self) -> None:
        """Close every client connection (the servers keep listening)."""
        for s in self._servers:
            s.disconnect_all()

    def pause(self) -> None:
        """Stop scanning (and, sm130, answering) until :meth:`resume`."""
        self._resumed.clear()
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()
        self._resumed.set()

    @property
    def paused(self) -> bool:
        return self._paused.is_set()

    def set_accepting(self, accepting: bool) -> None:
        """False: connections are accepted and closed at once (a refusing instrument)."""
        for s in self._servers:
            s.accepting = accepting

    def clients(self) -> int:
        return sum(len(s.snapshot()) for s in self._servers)

    def connections(self) -> int:
        return sum(s.connections for s in self._servers)

    # -- scanning ------------------------------------------------------------------------------
    def _sample(self) -> list[list[float]] | None:
        try:
            wl = np.asarray(self.plant.wavelengths_nm, dtype=float).ravel()
        except Exception:
            wl = None
        if wl is None or wl.size != self._n:
            self.plant_errors += 1
            if self.plant_errors == 1:
                log.error("plant.wavelengths_nm: expected %d wavelengths, got %s", self._n,
                          None if wl is None else wl.size)
            return None
        out = []
        for idx in self._by_channel:
            v = wl[idx]
            out.append(sorted(v[np.isfinite(v)].tolist()))
        return out

    def _take_garbage(self) -> bytes:
        with self._lock:
            g, self._garbage = self._garbage, b""
        return g

    def _scan_once(self) -> None:
        peaks = self._sample()
        if peaks is None:
            return
        with self._lock:
            self.serial += 1
            if self._drop > 0:
                self._drop -= 1
                self.dropped += 1
                return
        t = self.clock() + self.clock_offset_s
        self.latest = (self.serial, t, peaks)
        self.history.append((self.serial, t))
        self.scans += 1
        self._deliver(self.serial, t, peaks)

    def _deliver(self, serial: int, t: float, peaks: list[list[float]]) -> None:
        raise TypeError(f"{type(self).__name__} must implement _deliver (one per protocol)")

    def _scan_loop(self) -> None:
        ticker = Ticker(1.0 / self.scan_rate_hz, max_lag=10.0, clock=time.perf_counter)
        while not self._stop.is_set():
            if self._paused.is_set():
                self._resumed.wait(0.1)
                ticker.restart()
                continue
            ticker.period_s = 1.0 / self.scan_rate_hz      # (a test may change the rate)
            if ticker.wait(self._stop):                     # far behind (stall): no burst
                break
            if not self._paused.is_set():
                try:
                    self._scan_once()
                except Exception:
                    log.exception("emulator scan")


class HyperionEmulator(_FbgEmulator):
    """A Hyperion: command server (``command_port``) and peak stream server (``stream_port``)
    pushing one frame per scan to every connected stream client."""

    def __init__(self, grating_channels: Sequence[int], plant: Any, *, host: str = "127.0.0.1",
                 command_port: int = HYPERION_COMMAND_PORT, stream_port: int = HYPERION_PEAKS_PORT,
                 scan_rate_hz: float = 1000.0, channels: int | None = None,
                 max_peaks_per_channel: int = 100, **kw: Any):
        channels = channels or max(4, max(grating_channels, default=1))
        super().__init__(grating_channels, plant, scan_rate_hz=scan_rate_hz, channels=channels, **kw)
        self.max_peaks_per_channel = max_peaks_per_channel
        self.commands: list[tuple[str, str]] = []
        self.frames_sent = 0
        self.cmd_server = _Server(host, command_port, self._serve_commands, "hyperion-cmd")
        self.stream_server = _Server(host, stream_port, self._serve_stream, "hyperion-peaks")
        self._servers = [self.cmd_server, self.stream_server]

    @property
    def command_port(self) -> int:
        return self.cmd_server.port

    @property
    def stream_port(self) -> int:
        return self.stream_server.port

    def peaks_content(self) -> bytes:
        serial, t, peaks = self.latest or (0, self.clock(), [[] for _ in range(self.channels)])
        return encode_peaks(serial, t, peaks)

    def _deliver(self, serial: int, t: float, peaks: list[list[float]]) -> None:
        clients = self.stream_server.snapshot()
        if not clients:
            return
        frame = encode_frame(encode_peaks(serial, t, peaks))
        garbage = self._take_garbage()
        for c in clients:
            try:
                c.sendall(garbage + frame)
                self.frames_sent += 1
            except OSError:
                self.stream_server.drop(c)

    def _serve_stream(self, conn: socket.socket) -> None:
        """Stream clients send nothing: wait for the client to close."""
        while not self._stop.is_set():
            if not conn.recv(4096):
                return

    def answer(self, command: str, argument: str) -> bytes:
        """The response frame to one command (the emulator's command set)."""
        c = command.lower()
        if c == "#getdutchannelcount":
            return encode_frame(_U32.pack(self.channels))
        if c == "#getmaximumpeakcountperdutchannel":
            return encode_frame(_U32.pack(self.max_peaks_per_channel))
        if c == "#getlaserscanspeed":
            return encode_frame(_U32.pack(int(round(self.scan_rate_hz))))
        if c == "#setlaserscanspeed":
            try:
                v = int(argument.strip())
            except ValueError:
                v = 0
            if not 1 <= v <= 10000:
                return encode_frame(message=f"Invalid laser scan speed {argument!r}", status=STATUS_ERROR)
            self.scan_rate_hz = float(v)
            return encode_frame(message=f"Laser scan speed set to {v} Hz")
        if c == "#getpeaks":
            return encode_frame(self.peaks_content())
        if c == "#getserialnumber":
            return encode_frame(b"HYP-EMU-0001")
        if c == "#isready":
            return encode_frame(b"\x01")
        return encode_frame(message=f"Unknown command {command}", status=STATUS_ERROR)

    def _serve_commands(self, conn: socket.socket) -> None:
        dec = RequestDecoder()
        while not self._stop.is_set():
            data = conn.recv(4096)
            if not data:
                return
            try:
                reqs = dec.feed(data)
            except ParseError as e:
                log.warning("hyperion emulator: bad request: %s", e)
                return
            for r in reqs:
                self.commands.append((r.command, r.argument))
                conn.sendall(self.answer(r.command, r.argument))


class Sm130Emulator(_FbgEmulator):
    """An sm130 on ``port``: ``#IDN?``, ``#GET_DATA`` (buffered: the oldest scan this client
    has not read yet, else the latest again), ``#GET_UNBUFFERED_DATA`` (the latest scan)."""

    IDN = "Micron Optics,sm130-700 (gatewayd emulator),EMU0001,1.0"

    def __init__(self, grating_channels: Sequence[int], plant: Any, *, host: str = "127.0.0.1",
                 port: int = SM130_PORT, scan_rate_hz: float = 100.0,
                 granularity: int = SM130_DEFAULT_GRANULARITY, buffer_scans: int = 1000, **kw: Any):
        super().__init__(grating_channels, plant, scan_rate_hz=scan_rate_hz, channels=SM130_CHANNELS, **kw)
        self.granularity = granularity
        self.buffer_scans = buffer_scans
        self.error_code = 0            # reported in word 11 of every data reply
        self.commands: list[str] = []
        self.replies = 0
        self.server = _Server(host, port, self._serve, "sm130")
        self._servers = [self.server]
        self._fifos: dict[socket.socket, deque] = {}

    @property
    def port(self) -> int:
        return self.server.port

    def _deliver(self, serial: int, t: float, peaks: list[list[float]]) -> None:
        with self._lock:
            for q in self._fifos.values():
                q.append((serial, t, peaks))

    def data_payload(self, scan: tuple[int, float, list[list[float]]] | None, buffered: int) -> bytes:
        serial, t, peaks = scan or (0, self.clock(), [[] for _ in range(SM130_CHANNELS)])
        fill = math.ceil(100 * buffered / self.buffer_scans) if buffered else 0
        return encode_sm130_peaks(serial, t, peaks, granularity=self.granularity,
                                  error=self.error_code, buffer=min(fill, 100))

    def answer(self, conn: socket.socket, line: bytes) -> bytes:
        try:
            cmd, _args = parse_command(line)
        except ParseError:
            return encode_reply(b"ERROR: not a command\n")
        self.commands.append(cmd)
        c = cmd.upper()
        if c == "#IDN?":
            return encode_reply((self.IDN + "\n").encode())
        if c == "#GET_DATA":
            with self._lock:
                q = self._fifos.get(conn)
                scan = q.popleft() if q else self.latest
                left = len(q) if q is not None else 0
            return encode_reply(self.data_payload(scan, left))
        if c == "#GET_UNBUFFERED_DATA":
            return encode_reply(self.data_payload(self.latest, 0))
        if c == "#GET_SN":
            return encode_reply(b"EMU0001\n")
        return encode_reply(f"ERROR: unknown command {cmd}\n".encode())

    def _serve(self, conn: socket.socket) -> None:
        with self._lock:
            self._fifos[conn] = deque(maxlen=self.buffer_scans)
        try:
            dec = CommandDecoder()
            while not self._stop.is_set():
                data = conn.recv(4096)
                if not data:
                    return
                try:
                    lines = dec.feed(data)
                except ParseError:
                    return
                for line in lines:
                    while self._paused.is_set() and not self._stop.is_set():
                        self._resumed.wait(0.1)          # a hung instrument answers nothing
                    reply = self.answer(conn, line)
                    conn.sendall(self._take_garbage() + reply)
                    self.replies += 1
        finally:
            with self._lock:
                self._fifos.pop(conn, None)
