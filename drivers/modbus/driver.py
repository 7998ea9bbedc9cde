"""Serial pressure transmitters polled over Modbus RTU (e.g. KELLER Series 30 X-line, RS-485).

Protocol (byte by byte in drivers.serial_pressure_frames and docs/drivers.md): gatewayd is the
Modbus master. Every poll round it reads, slave by slave, the registers of the configured
channels with function 0x03 (read holding registers, the KELLER default) or 0x04 (read input
registers): one request per run of adjacent registers of one slave and function (at most 125
registers), waits for the response up to ``timeout_ms``, then keeps the RTU inter-frame silence
(3.5 character times, 1.75 ms above 19200 baud) before the next request. A channel's value is a
``float32``, ``int32``, ``uint32``, ``int16`` or ``uint16`` register value (32-bit values high word
first unless ``word_order: little``); p = (value · scale + offset) · Pa-per-unit
(drivers.sensor_units). A KELLER Series 30 transmitter gives P1 as float32 in bar at register
0x0002 and as int32 in 1/100 mbar (= Pa) at 0x0012.

I/O thread (started by :meth:`SerialPressureDriver.start`; the cycle only copies the newest
values under a short lock): opens the port with pyserial ``serial_for_url`` (a device path such as
``/dev/ttyUSB0`` or a pseudo-terminal, or any pyserial URL). Per request:

* bytes waiting before the request are discarded and counted as ``garbage_bytes``;
* no valid response within ``timeout_ms`` → ``timeouts`` (+ ``partial`` if part of a frame had
  arrived); bytes that cannot belong to the response → ``garbage_bytes``;
* a frame-shaped response whose CRC fails (followed by line silence) → ``crc_errors``;
* an exception response → ``exceptions`` (the code is reported in health);
* a NaN/infinite float (KELLER: channel error) → ``invalid_values``, the channel is not ok.

A port error (device unplugged, pty closed) closes the port; it is reopened with exponential
backoff (50 ms … 2 s), and every successful reopen counts in ``reconnects``.

Samples are stamped with the time their response was complete. Cycle inputs: none by default (the
pressures are used by whatever cycle the other sources drive); with ``cycle: true`` one input,
marked when a poll round got every response.

The emulator (drivers.serial_pressure_emulator) is a Modbus slave on a pseudo-terminal pair.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any, Callable, Sequence

import numpy as np


from gatewayd.state import is_fresh, sample_age
from gatewayd.supervision import Backoff, Ticker, supervise

from . import frames as mb
from ..base import Arrived, Driver, DriverContext, HealthBuilder, SignalSpec, SourceHealth
from ..sensor_units import pressure_factor
from .params import ReadBlock, SerialPressureParams

log = logging.getLogger("gatewayd.serial_pressure")


class _Device:
    """Counters and state of one slave."""

    def __init__(self, address: int):
        self.address = address
        self.requests = 0
        self.responses = 0
        self.timeouts = 0
        self.partial = 0
        self.crc_errors = 0
        self.exceptions = 0
        self.invalid_values = 0
        self.last_exception: int | None = None
        self.last_result = ""                # newest request: ok | timeout | crc | exception


class SerialPressureDriver(Driver):
    params_model = SerialPressureParams
    #: raw-input recording (gatewayd.rawio): ``raw_tap(event, t, payload)`` sees every
    #: exchange (request and the bytes read for it) and the port's opening and failure
    raw_tap: Callable[[int, float, bytes], None] | None = None
    #: replay: start() opens no port, the recorded exchanges come through replay_raw()
    offline: bool = False

    def __init__(self, name: str, params: SerialPressureParams, ctx: DriverContext):
        super().__init__(name, params, ctx)
        p = params
        self.blocks = p.plan()
        self.period_s = 1.0 / p.rate_hz
        self.timeout_s = p.timeout_ms * 1e-3
        self.max_age_s = (p.max_age_ms * 1e-3 if p.max_age_ms is not None
                          else 3 * self.period_s + self.timeout_s)
        n = len(p.channels)
        self._k = np.array([ch.scale * pressure_factor(ch.unit) for ch in p.channels])
        self._o = np.array([ch.offset * pressure_factor(ch.unit) for ch in p.channels])
        self._p = np.full(n, np.nan)
        self._stamp = np.full(n, -math.inf)
        self._ok = np.zeros(n, bool)
        self._seen = np.zeros(n, bool)
        self._lock = threading.Lock()
        self.devices = {a: _Device(a) for a in sorted({ch.address for ch in p.channels})}
        self.port_state = "closed"           # closed | up | reconnecting
        self.last_error = ""
        self.reconnects = 0
        self.port_errors = 0
        self.garbage_bytes = 0
        self.rounds = 0
        self._ticker = Ticker(self.period_s, max_lag=1.0)
        self._opened_once = False
        self._ser: Any = None
        self._arrived: Arrived | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @classmethod
    def make_emulator(cls, params: SerialPressureParams, bus: Any, plant: Any, sim: Any,
                      cycle_period_s: float, *, joint_offset: int = 0, may_step: bool = True):
        from .emulator import SerialPressureEmulator
        return SerialPressureEmulator(params, plant, link=params.port, announce=True)

    # -- set-up ----------------------------------------------------------------------------
    def signals(self) -> list[SignalSpec]:
        return [SignalSpec("pressures", [ch.name for ch in self.params.channels], ("p",), self.max_age_s)]

    def cycle_inputs(self) -> list[str]:
        return [f"{self.name}/round"] if self.params.cycle else []

    def bind(self, arrived: Sequence[Arrived]) -> None:
        if self.params.cycle:
            self._arrived = arrived[0]

    def start(self) -> None:
        if self._thread is None and not self.offline:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name=f"gatewayd-serial-{self.name}", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close()
        self.port_state = "closed"

    # -- I/O thread ------------------------------------------------------------------------
    def _open(self) -> None:
        import serial
        p = self.params
        ser = serial.serial_for_url(p.port, do_not_open=True, baudrate=p.baudrate, bytesize=8,
                                    parity=p.parity, stopbits=p.stopbits, timeout=self.timeout_s,
                                    write_timeout=max(1.0, self.timeout_s))
        if "://" not in p.port:
            ser.exclusive = True            # no second process on the same RS-485 line
        ser.open()
        self._ser = ser

    def _close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:              # pragma: no cover - closing a vanished device
                pass

    def _run(self) -> None:
        supervise(self._stop, self._serve, Backoff(0.05, 2.0), self._port_ended)

    def _serve(self) -> None:
        """Open the port, then poll rounds at the configured rate until it fails (raises)."""
        self._open()                        # SerialException, OSError, ValueError (bad URL)
        if self._opened_once:
            self.reconnects += 1
            log.warning("%s: serial port %s reopened", self.name, self.params.port)
        self._opened_once = True
        self.port_state = "up"
        if self.raw_tap is not None:
            from gatewayd.rawio import OPEN, json_payload
            self.raw_tap(OPEN, self.ctx.clock(), json_payload({"port": self.params.port}))
        ticker = self._ticker
        ticker.restart()
        while not self._stop.is_set():
            self._round()
            ticker.wait(self._stop)         # a round past its deadline counts as an overrun

    def _port_ended(self, e: BaseException | None) -> bool:
        """Book the end of a port session; True when the port had been open (backoff from min)."""
        was_open = self._ser is not None
        err = str(e) if e is not None else ""
        if self.raw_tap is not None:
            from gatewayd.rawio import END, json_payload
            self.raw_tap(END, self.ctx.clock(), json_payload({"error": err, "timeout": False,
                                                              "was_up": was_open}))
        self._book_end(err, was_open)
        if was_open:
            self._close()
        return was_open

    def _book_end(self, err: str, was_open: bool) -> None:
        self.port_state = "reconnecting"
        self.last_error = err
        if was_open:                        # the port vanished mid-round
            self.port_errors += 1
            log.warning("%s: serial port %s failed (%s); reopening", self.name, self.params.port, err)

    def _round(self) -> None:
        ser = self._ser
        complete = True
        t_last = -math.inf
        for blk in self.blocks:
            if self._stop.is_set():
                return
            dev = self.devices[blk.address]
            waiting = ser.in_waiting
            discarded = len(ser.read(waiting)) if waiting else 0
            self.garbage_bytes += discarded
            dev.requests += 1
            request = blk.request()
            ser.write(request)
            buf, sc = self._read_response(ser, blk)
            t = self.ctx.clock()
            if self.raw_tap is not None:
                from gatewayd.rawio import REPLY, reply_payload
                self.raw_tap(REPLY, t, reply_payload(discarded, request, buf))
            res = self._conclude(blk, dev, buf, sc)
            if res is None:
                complete = False
            else:
                dev.last_result = "ok"
                self._store(blk, res, t, dev)
                t_last = max(t_last, t)
            time.sleep(self.params.silence_s)
        self.rounds += 1
        if complete and self._arrived is not None and math.isfinite(t_last):
            self._arrived(t_last)

    def _read_response(self, ser: Any, blk: ReadBlock) -> tuple[bytearray, Any]:
        """Read until a valid response, a CRC failure followed by silence, or the timeout: the
        bytes read and their scan (:meth:`_conclude` books the outcome)."""
        need = mb.response_length(blk.count)
        buf = bytearray()
        deadline = time.monotonic() + self.timeout_s
        silence = max(self.params.silence_s, 2e-3)
        while True:
            sc = mb.scan_response(buf, blk.address, blk.function, blk.count)
            if sc.kind in ("data", "exception"):
                return buf, sc
            if sc.kind == "bad_crc":
                ser.timeout = silence
                more = ser.read(need)
                if more:
                    buf += more
                    continue
                return buf, sc
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return buf, sc
            have = len(buf) - sc.start if sc.kind == "incomplete" else 0
            ser.timeout = remaining
            chunk = ser.read(max(1, need - have))
            if chunk:
                buf += chunk

    def _conclude(self, blk: ReadBlock, dev: _Device, buf: bytearray, sc: Any) -> tuple[int, ...] | None:
        """Book one exchange from the bytes read and their final scan: the register values of a
        valid response, else None (exception, CRC error followed by silence, or a timeout)."""
        if sc.kind == "data":
            self.garbage_bytes += sc.start + (len(buf) - sc.end)
            dev.responses += 1
            return sc.value
        if sc.kind == "exception":
            self.garbage_bytes += sc.start + (len(buf) - sc.end)
            dev.exceptions += 1
            dev.last_exception = int(sc.value)
            dev.last_result = "exception"
            return None
        if sc.kind == "bad_crc":
            dev.crc_errors += 1
            dev.last_result = "crc"
            self.garbage_bytes += len(buf) - (sc.end - sc.start)
            return None
        dev.timeouts += 1
        dev.last_result = "timeout"
        if sc.kind == "incomplete":
            dev.partial += 1
            self.garbage_bytes += sc.start
        else:
            self.garbage_bytes += len(buf)
        return None

    # -- replay (gatewayd.rawio) ---------------------------------------------------------
    def replay_raw(self, event: int, t: float, payload: bytes) -> None:
        """One recorded event of the serial line, booked as the I/O thread booked it live."""
        import json

        from gatewayd.rawio import END, OPEN, REPLY, split_reply
        if event == OPEN:
            if self._opened_once:
                self.reconnects += 1
            self._opened_once = True
            self.port_state = "up"
            self._replay_round = None
        elif event == END:
            d = json.loads(payload)
            self._book_end(d.get("error") or "", bool(d.get("was_up")))
        elif event == REPLY:
            discarded, request, buf = split_reply(payload)
            if not hasattr(self, "_replay_blocks"):
                self._replay_blocks = {b.request(): i for i, b in enumerate(self.blocks)}
            i = self._replay_blocks.get(request)
            if i is None:                   # a request this config does not make
                self.garbage_bytes += discarded + len(buf)
                return
            blk = self.blocks[i]
            if i == 0 or getattr(self, "_replay_round", None) is None:
                self._replay_round = [True, -math.inf]        # a round starts: complete, t_last
            rnd = self._replay_round
            dev = self.devices[blk.address]
            self.garbage_bytes += discarded
            dev.requests += 1
            buf = bytearray(buf)
            res = self._conclude(blk, dev, buf, mb.scan_response(buf, blk.address, blk.function, blk.count))
            if res is None:
                rnd[0] = False
            else:
                dev.last_result = "ok"
                self._store(blk, res, t, dev)
                rnd[1] = max(rnd[1], t)
            if i == len(self.blocks) - 1:
                self.rounds += 1
                self._replay_round = None
                if rnd[0] and self._arrived is not None and math.isfinite(rnd[1]):
                    self._arrived(rnd[1])

    def _store(self, blk: ReadBlock, regs: tuple[int, ...], t: float, dev: _Device) -> None:
        chans = self.params.channels
        vals = []
        for i, off in blk.channels:
            ch = chans[i]
            v = mb.decode_value(regs[off:off + ch.count], ch.format, ch.word_order)
            ok = math.isfinite(v)
            if not ok:
                dev.invalid_values += 1
            vals.append((i, v * self._k[i] + self._o[i] if ok else math.nan, ok))
        with self._lock:
            for i, p, ok in vals:
                self._p[i] = p
                self._stamp[i] = t
                self._ok[i] = ok
                self._seen[i] = True

    # -- cycle -----------------------------------------------------------------------------
    def update(self, blocks: list[Any], now: float) -> None:
        (blk,) = blocks
        with self._lock:
            blk.field("p")[:] = self._p
            blk.stamp[:] = self._stamp
            blk.ok[:] = self._ok

    # -- supervision -----------------------------------------------------------------------
    def has_data(self) -> bool:
        return bool(self._seen.all())

    def health(self, now: float) -> SourceHealth:
        with self._lock:
            stamp = self._stamp.copy()
            ok = self._ok.copy()
        chans = self.params.channels
        hb = HealthBuilder()
        port_up = self.port_state == "up"
        for a, dev in self.devices.items():
            idx = [i for i, ch in enumerate(chans) if ch.address == a]
            ages = [a for a in (sample_age(float(stamp[i]), now) for i in idx) if a is not None]
            problems = []
            if not port_up:
                problems.append(f"port {self.port_state}" + (f": {self.last_error}" if self.last_error else ""))
            if len(ages) < len(idx):
                problems.append("no data")
            elif not all(is_fresh(a, self.max_age_s) for a in ages):
                problems.append("stale")
            if port_up and dev.last_result == "timeout":
                problems.append("no response")
            elif port_up and dev.last_result == "crc":
                problems.append("CRC error")
            elif port_up and dev.last_result == "exception":
                problems.append(f"exception 0x{dev.last_exception:02X} "
                                f"({mb.EXCEPTION_NAMES.get(dev.last_exception, 'unknown')})")
            bad = [chans[i].name for i in idx if math.isfinite(stamp[i]) and not ok[i]]
            if bad:
                problems.append(f"invalid value: {', '.join(bad)}")
            hb.node(f"slave{a}", problems, address=a, age_s=max(ages) if ages else None,
                    requests=dev.requests, responses=dev.responses, timeouts=dev.timeouts,
                    partial=dev.partial, crc_errors=dev.crc_errors, exceptions=dev.exceptions,
                    last_exception=dev.last_exception, invalid_values=dev.invalid_values)
        if not port_up:
            hb.error(f"port {self.port_state}")        # (the port record below says why)
        d = self.devices.values()
        counters = {
            "frames": sum(x.responses for x in d),
            "requests": sum(x.requests for x in d),
            "timeouts": sum(x.timeouts for x in d),
            "partial": sum(x.partial for x in d),
            "crc_errors": sum(x.crc_errors for x in d),
            "exceptions": sum(x.exceptions for x in d),
            "invalid_values": sum(x.invalid_values for x in d),
            "malformed": sum(x.crc_errors + x.partial for x in d),
            "garbage_bytes": self.garbage_bytes,
            "reconnects": self.reconnects,
            "port_errors": self.port_errors,
            "rounds": self.rounds,
            "overruns": self._ticker.overruns,
        }
        return hb.build(counters, nodes_key="devices", problems=False,
                        port={"path": self.params.port, "state": self.port_state,
                              "last_error": self.last_error})
