"""Luna / Micron Optics Hyperion (si155, x55) FBG interrogators: peak stream over TCP.

On every connection the I/O thread (started by :meth:`HyperionDriver.start`) first opens the
command port (51971) and asks ``#GetDutChannelCount`` and ``#GetMaximumPeakCountPerDutChannel``,
sends ``#SetLaserScanSpeed <scan_rate_hz>`` when configured and reads ``#GetLaserScanSpeed``;
then it connects to the peak stream port (51972), which sends one frame per scan, and decodes
the stream incrementally (drivers.fbg_frames.PeakStreamDecoder: partial reads, resync over
garbage). Each scan is assigned to the configured gratings (nearest nominal wavelength within
``window_nm``) and becomes the ``gratings`` block's ``wavelength`` (nm), stamped with the scan
time. A closed connection, or ``timeout_ms`` without a byte, ends the session: reconnection with
exponential backoff. docs/fbg.md describes the protocol, parameters and counters.
"""
from __future__ import annotations

import struct
from typing import Any


from gatewayd.errors import DeviceError, LinkDown

from ..base import DriverContext

from ..fbg.driver import FbgDriver, recv_exact
from .params import HyperionParams
from ..fbg.frames import (
    HYPERION_HEADER, HYPERION_PEAKS_HEADER, MAX_COMMAND_CONTENT, STATUS_OK, HyperionFrame, ParseError, PeakStreamDecoder, encode_request,
    parse_frame, parse_header,
)

_U32 = struct.Struct("<I")


class HyperionError(DeviceError):
    """The instrument answered a command with a non-zero status."""


class HyperionDriver(FbgDriver):
    params_model = HyperionParams
    serial_bits = 64
    protocol = "hyperion"

    def __init__(self, name: str, params: HyperionParams, ctx: DriverContext):
        super().__init__(name, params, ctx)
        self.decoder: PeakStreamDecoder | None = None

    @classmethod
    def make_emulator(cls, params: HyperionParams, bus: Any, plant: Any, sim: Any,
                      cycle_period_s: float, *, joint_offset: int = 0, may_step: bool = True):
        """A Hyperion on params.host:command_port/stream_port, scanning ``plant.wavelengths_nm``
        at ``scan_rate_hz`` (1000 Hz when not set); never steps the plant."""
        from ..fbg.emulator import HyperionEmulator
        return HyperionEmulator([g.channel for g in params.gratings], plant, host=params.host,
                                command_port=params.command_port, stream_port=params.stream_port,
                                scan_rate_hz=float(params.nominal_rate_hz))

    def endpoint(self) -> str:
        p = self.params
        return f"{p.host}:{p.command_port}/{p.stream_port}"

    # -- command port ------------------------------------------------------------------------
    @staticmethod
    def command(sock: Any, command: str, argument: str = "") -> HyperionFrame:
        """One request/response exchange on a connected command socket."""
        sock.sendall(encode_request(command, argument))
        head = recv_exact(sock, HYPERION_HEADER.size)
        h = parse_header(head)
        if h.message_length + h.content_length > MAX_COMMAND_CONTENT:
            raise ParseError(f"{command}: response of {h.content_length} bytes (garbage?)")
        return parse_frame(head + recv_exact(sock, h.message_length + h.content_length))

    def _query_u32(self, sock: Any, command: str) -> int:
        r = self.command(sock, command)
        if r.status != STATUS_OK:
            raise HyperionError(f"{command}: status {r.status}: {r.message}")
        if len(r.content) != 4:
            raise ParseError(f"{command}: {len(r.content)} bytes of content, expected a u32")
        return _U32.unpack(r.content)[0]

    def _setup(self) -> tuple[int, int]:
        p = self.params
        cs = self._open(p.command_port)
        problems = []
        try:
            nch = self._query_u32(cs, "#GetDutChannelCount")
            max_peaks = self._query_u32(cs, "#GetMaximumPeakCountPerDutChannel")
            if p.scan_rate_hz is not None:
                r = self.command(cs, "#SetLaserScanSpeed", str(p.scan_rate_hz))
                if r.status != STATUS_OK:
                    problems.append(f"#SetLaserScanSpeed {p.scan_rate_hz} refused: {r.message}")
            try:
                speed: int | None = self._query_u32(cs, "#GetLaserScanSpeed")
            except HyperionError:
                speed = None
        finally:
            self._close(cs)
        if nch < 1:
            raise ParseError(f"#GetDutChannelCount: {nch} channels")
        if p.scan_rate_hz is not None and speed is not None and speed != p.scan_rate_hz:
            problems.append(f"laser scan speed is {speed} Hz, configured {p.scan_rate_hz} Hz")
        for i, g in enumerate(p.gratings):
            if g.channel > nch:
                problems.append(f"grating {g.name} on channel {g.channel}: the instrument has {nch}")
        self.device = {"channels": nch, "max_peaks_per_channel": max_peaks, "scan_speed_hz": speed}
        self.setup_problems = problems
        return nch, max_peaks

    # -- session -------------------------------------------------------------------------------
    def _new_decoder(self, nch: int, max_peaks: int) -> PeakStreamDecoder:
        max_content = HYPERION_PEAKS_HEADER.size + 2 * nch + 8 * nch * max(max_peaks, 1)
        dec = PeakStreamDecoder(channels=nch, max_content=max(max_content, 1 << 16))
        dec.max_frame_s = self.max_frame_s
        self.decoder = dec
        return dec

    def _session(self) -> None:
        nch, max_peaks = self._setup()
        dec = self._new_decoder(nch, max_peaks)
        prev = [0, 0]
        ss = self._open(self.params.stream_port)
        self._connected()
        recv, clock, on_scan, stop = ss.recv, self.clock, self._on_scan, self._stop
        tap = self.raw_tap
        if tap is not None:                  # recording: what replay needs of the set-up
            from gatewayd.rawio import OPEN, RX, json_payload
            tap(OPEN, clock(), json_payload({"channels": nch, "max_peaks_per_channel": max_peaks,
                                             "device": self.device, "setup_problems": self.setup_problems}))
        while not stop.is_set():
            data = recv(1 << 16)
            if not data:
                raise LinkDown("peak stream closed by the interrogator")
            t_rx = clock()
            if tap is not None:
                tap(RX, t_rx, data)
            scans = dec.feed(data, t_rx)
            if dec.garbage_bytes != prev[0] or dec.frame_timeouts != self.counters["frame_timeouts"]:
                self._decoder_counts(dec, prev)
            for s in scans:
                on_scan(s, t_rx)

    # -- replay (gatewayd.rawio) --------------------------------------------------------------
    def _replay_open(self, info: dict[str, Any], t: float) -> None:
        self.device = dict(info.get("device") or {})
        self.setup_problems = list(info.get("setup_problems") or [])
        self._new_decoder(int(info["channels"]), int(info.get("max_peaks_per_channel") or 1))
        self._replay_prev = [0, 0]
        self._connected()

    def _replay_rx(self, data: bytes, t: float) -> None:
        for s in self._replay_feed(data, t):
            self._on_scan(s, t)
