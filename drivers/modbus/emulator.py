"""Simulated Modbus RTU pressure transmitters on a pseudo-terminal pair.

:func:`open_pty` creates the pair (``os.openpty()``, the slave side in raw mode) and returns its
device path (``/dev/pts/N``), optionally behind a symlink at a fixed path. The daemon opens that
path like any serial device; the emulator answers on the master side. ``gatewayd sim`` therefore
needs no fixed tty name: the source's ``port`` names the symlink (e.g.
``/tmp/gatewayd-soft_arm-pressure``), the emulator creates it and prints the pty path. If
``port`` is an existing device (a real ``/dev/ttyUSB0``), or a pyserial URL, nothing is linked
and the printed pty path must be given to the daemon instead.

Plant contract: after every plant step (:meth:`SerialPressureEmulator.on_step`) the emulator
takes a copy of ``plant.pressures`` (Pa): element ``k`` for the config's ``channels[k]``, or, when
the plant's ``pressure_names`` hold every channel name, the element named like the channel
(drivers.emulator_util). Requests are answered from
the newest copy (register values encoded with the channel's format, word order, scale, offset
and unit, exactly inverted from the driver's conversion).

Slave behaviour: one slave per configured address; requests to other addresses get no answer
(RS-485 multi-drop); a read within the span of a slave's configured registers is answered
(unconfigured registers in between read 0); outside it, exception 0x02 (illegal data address); a
function the slave's channels do not use, exception 0x01. Fault injection for tests:
:meth:`inject` (``garbage``, ``crc``, ``partial``, ``silence``, ``split``, ``exception``) and
:attr:`silent`.
"""
from __future__ import annotations

import logging
import os
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import frames as mb
from ..emulator_util import plant_indices
from ..sensor_units import pressure_factor

log = logging.getLogger("gatewayd.sim.serial_pressure")


@dataclass
class PtyPair:
    """A pseudo-terminal pair: the emulator uses ``master_fd``; the daemon opens ``path``."""

    master_fd: int
    slave_fd: int
    path: str                  # /dev/pts/N
    link: str | None = None    # symlink to ``path`` made by open_pty

    def close(self) -> None:
        for fd in (self.master_fd, self.slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link is not None:
            try:
                if os.path.islink(self.link) and os.readlink(self.link) == self.path:
                    os.unlink(self.link)
            except OSError:
                pass


def can_link(port: str) -> bool:
    """Whether ``port`` is a path where the emulator may place a symlink (free, or a symlink)."""
    return "://" not in port and (os.path.islink(port) or not os.path.exists(port))


def open_pty(link: str | None = None) -> PtyPair:
    """A pty pair in raw mode (no echo, no line editing); with ``link``, a symlink to its slave
    device at that path (replacing an older symlink). Returns the pair; ``pair.path`` is the tty
    the daemon opens. The slave fd stays open in the emulator so that the pty survives the
    daemon closing and reopening it."""
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    made = None
    if link:
        tmp = f"{link}.{os.getpid()}.tmp"
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(path, tmp)
        os.replace(tmp, link)
        made = link
    return PtyPair(master, slave, path, made)


class _Slave:
    def __init__(self, address: int):
        self.address = address
        self.functions: set[int] = set()
        self.lo = 0x10000
        self.hi = -1                         # configured register span [lo, hi]
        self.channels: list[tuple[int, Any, int]] = []   # (channel index, params, plant index)


class SerialPressureEmulator:
    steps_plant = False

    def __init__(self, params: Any, plant: Any, *, link: str | None = None, announce: bool = False):
        self.params = params
        self.plant = plant
        self.announce = announce
        self.link = link if link is not None and can_link(link) else None
        idx = plant_indices([ch.name for ch in params.channels], plant, "pressure_names",
                            range(len(params.channels)))
        self.slaves: dict[int, _Slave] = {}
        self._factor = []
        for k, ch in enumerate(params.channels):
            sl = self.slaves.setdefault(ch.address, _Slave(ch.address))
            sl.functions.add(ch.function)
            sl.lo = min(sl.lo, ch.reg)
            sl.hi = max(sl.hi, ch.reg + ch.count - 1)
            sl.channels.append((k, ch, idx[k]))
            self._factor.append(pressure_factor(ch.unit))
        self._values = np.full(len(params.channels), np.nan)
        self.pty: PtyPair | None = None
        self.silent = False
        self._faults: deque[str] = deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.requests = 0
        self.responses = 0
        self.garbage_bytes = 0
        self.on_step(0.0, plant)

    @property
    def device_path(self) -> str | None:
        return self.pty.path if self.pty is not None else None

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        self.pty = open_pty(self.link)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="emu-modbus", daemon=True)
        self._thread.start()
        if self.announce:
            addrs = ", ".join(str(a) for a in self.slaves)
            where = f" (linked at {self.link})" if self.link else \
                f" (point the source's port at it; {self.params.port} was left alone)"
            print(f"serial_pressure: emulated Modbus RTU slave(s) {addrs} on {self.pty.path}{where}",
                  flush=True)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        if self.pty is not None:
            self.pty.close()
            self.pty = None

    def inject(self, kind: str, count: int = 1) -> None:
        """Next ``count`` answers: ``garbage`` (7 junk bytes first), ``crc`` (CRC flipped),
        ``partial`` (first half only), ``silence`` (no answer), ``split`` (two writes 5 ms
        apart: still valid), ``exception`` (exception 0x04)."""
        if kind not in ("garbage", "crc", "partial", "silence", "split", "exception"):
            raise ValueError(f"unknown fault {kind!r}")
        self._faults.extend([kind] * count)

    # -- plant -----------------------------------------------------------------------------
    def on_step(self, t: float, plant: Any) -> None:
        p = getattr(plant, "pressures", None)
        if p is None:
            return
        vals = np.empty(len(self.params.channels))
        for sl in self.slaves.values():
            for k, _ch, i in sl.channels:
                vals[k] = float(p[i])
        self._values = vals                  # replaced whole: the serve thread sees one step

    def registers(self, sl: _Slave) -> dict[int, int]:
        """Register → value of one slave, from the newest plant values."""
        vals = self._values
        regs: dict[int, int] = {}
        for k, ch, _i in sl.channels:
            raw = (vals[k] / self._factor[k] - ch.offset) / ch.scale
            for j, w in enumerate(mb.encode_value(raw, ch.format, ch.word_order)):
                regs[ch.reg + j] = w
        return regs

    def answer(self, req: mb.Request) -> bytes | None:
        """The slave's response to ``req`` (None: not addressed to an emulated slave)."""
        sl = self.slaves.get(req.address)
        if sl is None:
            return None
        if req.function not in sl.functions:
            return mb.encode_exception(req.address, req.function, 0x01)
        if req.count < 1 or req.count > mb.MAX_READ_COUNT or req.start < sl.lo \
                or req.start + req.count - 1 > sl.hi:
            return mb.encode_exception(req.address, req.function, 0x02)
        regs = self.registers(sl)
        return mb.encode_read_response(req.address, req.function,
                                       [regs.get(r, 0) for r in range(req.start, req.start + req.count)])

    # -- serving ---------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        fd = self.pty.master_fd
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]

    def _serve(self) -> None:
        fd = self.pty.master_fd
        buf = bytearray()
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([fd], [], [], 0.05)
                if not r:
                    continue
                chunk = os.read(fd, 4096)
            except OSError:                 # closed under us
                return
            if not chunk:
                continue
            buf += chunk
            while True:
                req, garbage, consumed = mb.scan_request(buf)
                self.garbage_bytes += garbage
                del buf[:consumed]
                if req is None:
                    break
                self.requests += 1
                resp = self.answer(req)
                if resp is None or self.silent:
                    continue
                try:
                    self._send(req, resp)
                except OSError:
                    return

    def _send(self, req: mb.Request, resp: bytes) -> None:
        fault = self._faults.popleft() if self._faults else None
        if fault == "silence":
            return
        if fault == "garbage":
            resp = bytes((0x00, 0xFF, 0x13, 0x37, 0x42, 0xA5, 0x5A)) + resp
        elif fault == "crc":
            resp = resp[:-1] + bytes((resp[-1] ^ 0xFF,))
        elif fault == "partial":
            resp = resp[:max(1, len(resp) // 2)]
        elif fault == "exception":
            resp = mb.encode_exception(req.address, req.function, 0x04)
        if fault == "split":
            self._write(resp[:3])
            time.sleep(0.005)
            self._write(resp[3:])
        else:
            self._write(resp)
        self.responses += 1
