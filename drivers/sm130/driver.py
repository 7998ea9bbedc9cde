"""Micron Optics sm125 / sm130 FBG interrogators (ENLIGHT protocol, TCP port 1852).

The I/O thread (started by :meth:`Sm130Driver.start`) connects, asks ``#IDN?``, then polls
``#GET_DATA`` (or ``#GET_UNBUFFERED_DATA``, ``data_command``) at ``scan_rate_hz`` with absolute
deadlines. Every reply is a 10-byte ASCII length and a payload (drivers.fbg_frames.ReplyDecoder:
partial reads, resync over garbage); a data payload is the 88-byte header and u32 peaks ÷
granularity (nm). ``#GET_DATA`` reads the instrument's scan buffer: when a reply says the buffer
still holds scans (word 12, fill %), the driver asks again at once (at most 64 times per period)
so that it never lags behind; a reply repeating the last serial is counted as a duplicate and
ignored. A closed connection or a reply missing for ``timeout_ms`` ends the session:
reconnection with exponential backoff. docs/fbg.md has the details.
"""
from __future__ import annotations

import time
from collections import deque
from typing import Any


from ..base import DriverContext
from gatewayd.errors import LinkDown
from gatewayd.supervision import Ticker

from ..fbg.driver import FbgDriver
from .params import Sm130Params
from ..fbg.frames import (
    ParseError, ReplyDecoder, encode_command, parse_sm130_peaks,
)

MAX_DRAIN = 64


class Sm130Driver(FbgDriver):
    params_model = Sm130Params
    serial_bits = 32
    protocol = "sm130"

    def __init__(self, name: str, params: Sm130Params, ctx: DriverContext):
        super().__init__(name, params, ctx)
        self.decoder: ReplyDecoder | None = None
        self.polls = 0

    @classmethod
    def make_emulator(cls, params: Sm130Params, bus: Any, plant: Any, sim: Any,
                      cycle_period_s: float, *, joint_offset: int = 0, may_step: bool = True):
        """An sm130 on params.host:port scanning ``plant.wavelengths_nm`` at ``scan_rate_hz``;
        never steps the plant."""
        from ..fbg.emulator import Sm130Emulator
        return Sm130Emulator([g.channel for g in params.gratings], plant, host=params.host,
                             port=params.port, scan_rate_hz=params.scan_rate_hz)

    def endpoint(self) -> str:
        return f"{self.params.host}:{self.params.port}"

    def _session(self) -> None:
        p = self.params
        sock = self._open(p.port)
        dec = ReplyDecoder()
        dec.max_frame_s = self.max_frame_s
        self.decoder = dec
        prev = [0, 0]
        pending: deque[bytes] = deque()
        clock = self.clock
        tap = self.raw_tap
        if tap is not None:                  # recording: a new connection (its first reply: #IDN?)
            from gatewayd.rawio import OPEN, RX
            tap(OPEN, clock(), b"")

        def request(command: str) -> bytes:
            sock.sendall(encode_command(command))
            deadline = time.monotonic() + self.timeout_s      # a trickling reply ends too
            while not pending:
                if time.monotonic() > deadline:
                    raise LinkDown(f"no complete reply to {command} within {self.timeout_s:g} s")
                data = sock.recv(1 << 16)
                if not data:
                    raise LinkDown("connection closed by the interrogator")
                t = clock()
                if tap is not None:
                    tap(RX, t, data)
                pending.extend(dec.feed(data, t))
                if dec.garbage_bytes != prev[0] or dec.frame_timeouts != self.counters["frame_timeouts"]:
                    self._decoder_counts(dec, prev)
            return pending.popleft()

        idn = request("#IDN?").decode("ascii", "replace").strip()
        self.device = {"idn": idn}
        self._connected()
        cmd, stop = p.data_command, self._stop
        ticker = Ticker(1.0 / p.scan_rate_hz, max_lag=10.0)     # (far behind, a stall: no burst)
        drains = 0
        while not stop.is_set():
            payload = request(cmd)
            t_rx = clock()
            self.polls += 1
            scan = self._data_reply(payload, t_rx)
            if scan is not None and scan.buffer > 0 and drains < MAX_DRAIN:
                drains += 1
                continue                           # the instrument holds more scans: read on
            drains = 0
            if ticker.wait(stop):
                break

    def _data_reply(self, payload: bytes, t: float) -> Any:
        """One reply to the data command, live or replayed: parsed and handed on (a bad one is
        counted and skipped); the scan if it was a new one, else None."""
        try:
            scan = parse_sm130_peaks(payload)
        except ParseError as e:
            self.counters["malformed"] += 1
            self.last_error = f"bad data reply: {e}"
            return None
        return scan if self._on_scan(scan, t) else None

    # -- replay (gatewayd.rawio) --------------------------------------------------------------
    def _replay_open(self, info: dict[str, Any], t: float) -> None:
        dec = ReplyDecoder()
        dec.max_frame_s = self.max_frame_s
        self.decoder = dec
        self._replay_prev = [0, 0]
        self._replay_idn = True              # the first reply of a connection answers #IDN?

    def _replay_rx(self, data: bytes, t: float) -> None:
        for payload in self._replay_feed(data, t):
            if self._replay_idn:
                self._replay_idn = False
                self.device = {"idn": payload.decode("ascii", "replace").strip()}
                self._connected()
                continue
            self.polls += 1
            self._data_reply(payload, t)
