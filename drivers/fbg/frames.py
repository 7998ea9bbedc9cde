"""Wire formats of FBG interrogators, as pure functions of bytes (docs/fbg.md).

Shared by the drivers (drivers.hyperion, drivers.sm130) and their emulators (drivers.fbg_emulator).
Every layout is explicitly little-endian (``<``). Parsers check lengths and consistency and raise
:class:`ParseError` on bad input; encoders raise ``ValueError`` on values that do not fit.

Luna / Micron Optics **Hyperion** (si155, x55):

- command request (port 51971): ``<BBHI`` = (request_options, 0, len(command), len(argument)),
  then the ASCII command (``#...``), then the ASCII argument;
- every response and every peak-stream frame (port 51972): ``<BBHI`` = (status, response_type,
  message_length, content_length), then the ASCII message, then the content;
- peaks content: ``<HBBIQII`` = (length, buffer_available, version, reserved, serial,
  timestamp_int s, timestamp_frac ns), 24 bytes; bytes 24 … ``length``: one int16 peak count per
  channel; then float64 peak wavelengths (nm), channel after channel.

Micron Optics **sm125/sm130** (ENLIGHT protocol, port 1852):

- commands: ASCII lines ``#COMMAND [args]\\n``;
- replies: 10 ASCII bytes giving the payload length in decimal, then the payload;
- peak payload (``#GET_DATA``): 88-byte header of 22 little-endian 32-bit words, then one u32 per
  peak (÷ granularity → nm) in channel order. Word 4/5: u16 peak counts of CH1–CH4; word 7: scan
  serial; word 8: µs; word 9: s; word 11: error code in bits 24–31; word 12: buffer fill %
  (u8), header version (u8), header length (u16); word 18: granularity.

Peak → grating assignment (:class:`PeakAssigner`, :func:`assign_peaks`): each detected peak goes
to the grating of its channel whose nominal wavelength is nearest, if within ``window_nm``.
"""
from __future__ import annotations

import math
import struct
from abc import ABC, abstractmethod
from bisect import bisect_left
from math import isfinite
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Sequence

import numpy as np

from gatewayd.errors import DecodeError

__all__ = [
    "ParseError",
    # Hyperion
    "HYPERION_COMMAND_PORT", "HYPERION_PEAKS_PORT", "HYPERION_HEADER", "HYPERION_PEAKS_HEADER",
    "STATUS_OK", "STATUS_ERROR", "HyperionRequest", "HyperionFrame", "FrameHeader",
    "encode_request", "parse_request", "encode_header", "parse_header", "encode_frame",
    "parse_frame", "encode_peaks", "parse_peaks", "PeakStreamDecoder", "RequestDecoder",
    # sm130
    "SM130_PORT", "SM130_HEADER_SIZE", "SM130_LENGTH_SIZE", "SM130_CHANNELS",
    "SM130_DEFAULT_GRANULARITY", "encode_command", "parse_command", "CommandDecoder",
    "encode_reply", "parse_reply", "ReplyDecoder", "encode_sm130_peaks", "parse_sm130_peaks",
    # both
    "Scan", "AssignCounts", "PeakAssigner", "assign_peaks",
]


class ParseError(DecodeError):
    """Bytes that are not a well-formed frame / payload of the layout they were parsed as."""


@dataclass(slots=True)
class Scan:
    """One interrogator scan: ``peaks[k]`` are the wavelengths (nm) of channel k + 1."""

    serial: int
    timestamp: float                    # s since the epoch, as the interrogator stamped it
    peaks: list[list[float]]
    error: int = 0                      # sm130: error code (word 11, bits 24–31)
    buffer: int = 0                     # buffer fill / availability, % (Hyperion byte 2, sm130 w12)
    granularity: int = 0                # sm130: counts per nm (0 for Hyperion: float64 peaks)
    version: int = 0                    # layout version the interrogator reports

    @property
    def counts(self) -> list[int]:
        return [len(c) for c in self.peaks]


@lru_cache(maxsize=256)
def _st(fmt: str) -> struct.Struct:
    return struct.Struct(fmt)


def _ascii(b: bytes | bytearray | memoryview, what: str) -> str:
    try:
        return bytes(b).decode("ascii")
    except UnicodeDecodeError:
        raise ParseError(f"{what}: not ASCII: {bytes(b)[:32]!r}") from None


def _split_time(t: float, unit: int) -> tuple[int, int]:
    """Seconds (float) → (whole seconds, fraction in 1/unit), rounded, carry handled."""
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"timestamp must be a finite time ≥ 0 in seconds, got {t!r}")
    s = math.floor(t)
    f = round((t - s) * unit)
    if f >= unit:
        s, f = s + 1, f - unit
    if s > 0xFFFFFFFF:
        raise ValueError(f"timestamp {t!r} s does not fit a u32 of seconds")
    return int(s), int(f)


# ============================================================================================
# Hyperion
# ============================================================================================

HYPERION_COMMAND_PORT = 51971
HYPERION_PEAKS_PORT = 51972
HYPERION_HEADER = struct.Struct("<BBHI")          # 8 bytes, requests, responses, stream frames
HYPERION_PEAKS_HEADER = struct.Struct("<HBBIQII")  # 24 bytes, start of the peaks content
STATUS_OK = 0
STATUS_ERROR = 1
_HDR = HYPERION_HEADER
_PHDR = HYPERION_PEAKS_HEADER
MAX_COMMAND_CONTENT = 16 << 20      # a response larger than this is refused (garbage protection)


@dataclass(frozen=True, slots=True)
class HyperionRequest:
    command: str
    argument: str = ""
    options: int = 0


@dataclass(frozen=True, slots=True)
class FrameHeader:
    status: int
    response_type: int
    message_length: int
    content_length: int

    @property
    def frame_length(self) -> int:
        return _HDR.size + self.message_length + self.content_length


@dataclass(frozen=True, slots=True)
class HyperionFrame:
    """A response or stream frame: ``status`` 0 is success; ``message`` is ASCII text."""

    status: int
    response_type: int
    message: str
    content: bytes


def encode_request(command: str, argument: str = "", options: int = 0) -> bytes:
    """A command request: 8-byte header, the command (``#...``), the argument."""
    if not command.startswith("#"):
        raise ValueError(f"Hyperion commands start with '#': {command!r}")
    c = command.encode("ascii")
    a = argument.encode("ascii")
    if len(c) > 0xFFFF:
        raise ValueError("command longer than 65535 bytes")
    if not 0 <= options <= 0xFF:
        raise ValueError(f"request options must fit a u8, got {options}")
    return _HDR.pack(options, 0, len(c), len(a)) + c + a


def parse_request(buf: bytes | bytearray | memoryview, offset: int = 0,
                  max_argument: int = 1 << 20) -> tuple[HyperionRequest, int] | None:
    """The request starting at ``offset`` and its length in bytes, or None while incomplete."""
    n = len(buf) - offset
    if n < _HDR.size:
        return None
    options, zero, clen, alen = _HDR.unpack_from(buf, offset)
    if zero != 0:
        raise ParseError(f"request: byte 1 must be 0, got {zero}")
    if clen == 0:
        raise ParseError("request: empty command")
    if alen > max_argument:
        raise ParseError(f"request: argument of {alen} bytes (at most {max_argument})")
    size = _HDR.size + clen + alen
    if n < size:
        return None
    p = offset + _HDR.size
    command = _ascii(buf[p:p + clen], "request command")
    if not command.startswith("#"):
        raise ParseError(f"request: command does not start with '#': {command[:32]!r}")
    argument = _ascii(buf[p + clen:p + clen + alen], "request argument")
    return HyperionRequest(command, argument, options), size


def encode_header(status: int, response_type: int, message_length: int, content_length: int) -> bytes:
    try:
        return _HDR.pack(status, response_type, message_length, content_length)
    except struct.error as e:
        raise ValueError(f"Hyperion header: {e}") from None


def parse_header(buf: bytes | bytearray | memoryview, offset: int = 0) -> FrameHeader:
    if len(buf) - offset < _HDR.size:
        raise ParseError(f"Hyperion header: {len(buf) - offset} bytes, need {_HDR.size}")
    return FrameHeader(*_HDR.unpack_from(buf, offset))


def encode_frame(content: bytes = b"", message: str = "", status: int = STATUS_OK,
                 response_type: int = 0) -> bytes:
    """A response or stream frame: header, ASCII message, content."""
    m = message.encode("ascii")
    return encode_header(status, response_type, len(m), len(content)) + m + bytes(content)


def parse_frame(buf: bytes | bytearray | memoryview) -> HyperionFrame:
    """A whole response / stream frame (exact length)."""
    h = parse_header(buf)
    if len(buf) != h.frame_length:
        raise ParseError(f"Hyperion frame: {len(buf)} bytes, header says {h.frame_length}")
    p = _HDR.size
    message = _ascii(buf[p:p + h.message_length], "Hyperion message")
    return HyperionFrame(h.status, h.response_type, message, bytes(buf[p + h.message_length:]))


def encode_peaks(serial: int, timestamp: float, peaks: Sequence[Sequence[float]], *,
                 buffer_available: int = 0, version: int = 1) -> bytes:
    """Peaks content: 24-byte header, int16 counts per channel, float64 peaks (nm)."""
    chans = [list(map(float, c)) for c in peaks]
    nch = len(chans)
    if nch == 0:
        raise ValueError("peaks: at least one channel")
    counts = [len(c) for c in chans]
    if max(counts) > 0x7FFF:
        raise ValueError("peaks: at most 32767 per channel (int16 counts)")
    length = _PHDR.size + 2 * nch
    if length > 0xFFFF:
        raise ValueError(f"peaks: {nch} channels do not fit the u16 header length")
    if not 0 <= serial <= 0xFFFFFFFFFFFFFFFF:
        raise ValueError(f"serial must fit a u64, got {serial}")
    ts, tf = _split_time(timestamp, 1_000_000_000)
    flat = [x for c in chans for x in c]
    return (_PHDR.pack(length, buffer_available, version, 0, serial, ts, tf)
            + _st(f"<{nch}h{len(flat)}d").pack(*counts, *flat))


def parse_peaks(content: bytes | bytearray | memoryview, offset: int = 0,
                size: int | None = None) -> Scan:
    """Peaks content (of a stream frame or a ``#GetPeaks`` response) → :class:`Scan`.
    ``size`` (default: to the end of ``content``) is the content length."""
    n = (len(content) - offset) if size is None else size
    if n < _PHDR.size or len(content) - offset < n:
        raise ParseError(f"Hyperion peaks: {n} bytes, need at least {_PHDR.size}")
    length, buf_av, version, _res, serial, ts, tf = _PHDR.unpack_from(content, offset)
    if length < _PHDR.size or (length - _PHDR.size) & 1:
        raise ParseError(f"Hyperion peaks: header length {length} (24 + 2 per channel)")
    if length > n:
        raise ParseError(f"Hyperion peaks: header length {length} > content of {n} bytes")
    if tf >= 1_000_000_000:
        raise ParseError(f"Hyperion peaks: timestamp fraction {tf} ns ≥ 1 s")
    nch = (length - _PHDR.size) >> 1
    counts = _st(f"<{nch}h").unpack_from(content, offset + _PHDR.size)
    total = 0
    for c in counts:
        if c < 0:
            raise ParseError(f"Hyperion peaks: negative peak count {c}")
        total += c
    if n != length + 8 * total:
        raise ParseError(f"Hyperion peaks: {n} bytes, counts {list(counts)} need {length + 8 * total}")
    flat = _st(f"<{total}d").unpack_from(content, offset + length)
    chans, i = [], 0
    for c in counts:
        chans.append(list(flat[i:i + c]))
        i += c
    return Scan(serial, ts + tf * 1e-9, chans, buffer=buf_av, version=version)


class RequestDecoder:
    """Incremental decoder of Hyperion command requests (the emulator's side of port 51971).
    Raises :class:`ParseError` on a malformed request (the connection is then unusable)."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[HyperionRequest]:
        buf = self._buf
        buf += data
        out, pos = [], 0
        try:
            while True:
                r = parse_request(buf, pos)
                if r is None:
                    break
                out.append(r[0])
                pos += r[1]
        finally:
            del buf[:pos]
        return out


class _ResyncingDecoder(ABC):
    """Bookkeeping of an incremental decoder of a stream without sync word (the Hyperion peak
    stream, sm130 replies): the byte buffer, ``bytes`` fed, ``garbage_bytes`` dropped and
    ``resyncs`` (losses of synchronisation, each counted once). A subclass finds the next
    candidate frame start in ``_next_start`` and calls ``_synced()`` on every accepted frame."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.garbage_bytes = 0
        self.resyncs = 0
        self.bytes = 0
        self._lost = False
        #: s a frame may take from its first buffered byte to its last (None: unbounded); a
        #: partial frame older than this is dropped like garbage (``frame_timeouts``), so a
        #: trickle of bytes or an absurd claimed length cannot hold the stream for ever
        self.max_frame_s: float | None = None
        self.frame_timeouts = 0
        self._since: float | None = None          # when the buffered partial frame began

    def _expire(self, now: float | None) -> int:
        """Before new bytes: when the buffered partial frame has waited longer than
        ``max_frame_s``, count a frame time-out and return the length of the buffered (stale)
        bytes — a frame that begins among them and is still incomplete after this feed is
        dropped too; else 0."""
        if now is None or self.max_frame_s is None or not self._buf or self._since is None:
            return 0
        if now - self._since <= self.max_frame_s:
            return 0
        self.frame_timeouts += 1
        return len(self._buf)

    def _consume(self, pos: int, now: float | None) -> None:
        """After a feed: drop the ``pos`` bytes decoded or skipped; the partial frame left in the
        buffer began now if bytes were consumed (or the buffer was empty), else earlier."""
        if pos:
            del self._buf[:pos]
        if not self._buf:
            self._since = None
        elif pos or self._since is None:
            self._since = now

    @property
    def buffered(self) -> int:
        return len(self._buf)

    @abstractmethod
    def _next_start(self, buf: bytearray, pos: int) -> int:
        """The next position after ``pos`` where a frame may start (``len(buf)``: none)."""

    def _skip(self, buf: bytearray, pos: int) -> int:
        """Drop the bytes from ``pos`` up to the next possible frame start; returns it."""
        nxt = self._next_start(buf, pos)
        self.garbage_bytes += nxt - pos
        if not self._lost:
            self._lost = True
            self.resyncs += 1
        return nxt

    def _synced(self) -> None:
        self._lost = False


class PeakStreamDecoder(_ResyncingDecoder):
    """Incremental decoder of the Hyperion peak stream: ``feed(bytes) → list[Scan]``.

    Handles frames split over any number of reads. A frame is accepted only if its header and
    peaks content are consistent (status 0, message ≤ ``max_message``, content ≤ ``max_content``,
    peaks header length = 24 + 2·channels with ``channels`` as expected when known, timestamp
    fraction < 1 s, counts ≥ 0 and content length = length + 8·Σcounts); otherwise the decoder
    drops one byte and tries again at the next candidate position (resynchronisation; the
    stream has no sync word). It never raises: dropped bytes are counted in ``garbage_bytes``,
    each loss of synchronisation once in ``resyncs``; ``frames`` / ``frame_bytes`` count accepted
    frames. Always ``bytes == frame_bytes + garbage_bytes + buffered``.
    """

    def __init__(self, channels: int | None = None, *, max_content: int = 1 << 20,
                 max_message: int = 4096, max_channels: int = 256):
        super().__init__()
        self.channels = channels
        self.max_content = max_content
        self.max_message = max_message
        self.max_channels = max_channels
        self.frames = 0
        self.frame_bytes = 0

    def _next_start(self, buf: bytearray, pos: int) -> int:
        """The next possible frame start: a 0 status byte."""
        nxt = buf.find(b"\x00", pos + 1)
        return len(buf) if nxt < 0 else nxt

    def feed(self, data: bytes | bytearray | memoryview, now: float | None = None) -> list[Scan]:
        """Scans completed by ``data``; ``now`` (s, any clock) bounds a frame's time
        (``max_frame_s``)."""
        stale = self._expire(now)
        buf = self._buf
        buf += data
        self.bytes += len(data)
        out: list[Scan] = []
        pos = 0
        n = len(buf)
        hsz, psz = _HDR.size, _PHDR.size
        hunpack, punpack = _HDR.unpack_from, _PHDR.unpack_from
        want_ch = self.channels
        while n - pos >= hsz:
            status, _rtype, mlen, clen = hunpack(buf, pos)
            if status != STATUS_OK or mlen > self.max_message or clen < psz or clen > self.max_content:
                pos = self._skip(buf, pos)
                continue
            body = pos + hsz + mlen
            if n - body < psz:
                if pos < stale:                    # timed out: resync past it
                    pos = self._skip(buf, pos)
                    continue
                break
            length, _bav, _ver, _res, _serial, _ts, tf = punpack(buf, body)
            nch2 = length - psz
            if (length < psz or nch2 & 1 or length > clen or (clen - length) & 7 or tf >= 1_000_000_000
                    or (want_ch is not None and nch2 != 2 * want_ch) or nch2 > 2 * self.max_channels):
                pos = self._skip(buf, pos)
                continue
            end = body + clen
            if n < end:
                if pos < stale:
                    pos = self._skip(buf, pos)
                    continue
                break
            try:
                scan = parse_peaks(buf, body, clen)
            except ParseError:
                pos = self._skip(buf, pos)
                continue
            out.append(scan)
            self.frames += 1
            self.frame_bytes += end - pos
            self._synced()
            pos = end
        self._consume(pos, now)
        return out


# ============================================================================================
# sm125 / sm130
# ============================================================================================

SM130_PORT = 1852
SM130_HEADER_SIZE = 88
SM130_LENGTH_SIZE = 10
SM130_CHANNELS = 4
SM130_DEFAULT_GRANULARITY = 20000          # counts per nm (0.05 pm)
_SM_HDR = struct.Struct("<22I")
_DIGITS = frozenset(b"0123456789")
_LEN_CHARS = frozenset(b"0123456789 ")


def encode_command(command: str, *args: object) -> bytes:
    """An ASCII command line: ``#COMMAND arg …\\n``."""
    if not command.startswith("#"):
        raise ValueError(f"sm130 commands start with '#': {command!r}")
    line = " ".join([command, *map(str, args)])
    if "\n" in line or "\r" in line:
        raise ValueError("sm130 command contains a line break")
    return line.encode("ascii") + b"\n"


def parse_command(line: bytes | bytearray) -> tuple[str, list[str]]:
    """One command line (with or without its ``\\n``) → (command, arguments)."""
    text = _ascii(line, "sm130 command").strip()
    if not text.startswith("#"):
        raise ParseError(f"sm130 command does not start with '#': {text[:32]!r}")
    parts = text.split()
    return parts[0], parts[1:]


class CommandDecoder:
    """Incremental splitter of sm130 command lines (the emulator's side of port 1852);
    ``feed`` → complete lines without the line end. Lines longer than ``max_line`` raise."""

    def __init__(self, max_line: int = 4096):
        self._buf = bytearray()
        self.max_line = max_line

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        out = []
        start = 0
        while True:
            i = buf.find(b"\n", start)
            if i < 0:
                break
            out.append(bytes(buf[start:i]).rstrip(b"\r"))
            start = i + 1
        del buf[:start]
        if len(buf) > self.max_line:
            buf.clear()
            raise ParseError(f"sm130 command line longer than {self.max_line} bytes")
        return out


def encode_reply(payload: bytes) -> bytes:
    """10 ASCII decimal digits (zero-padded) giving the payload length, then the payload."""
    if len(payload) >= 10 ** SM130_LENGTH_SIZE:
        raise ValueError("sm130 reply too long")
    return b"%010d" % len(payload) + bytes(payload)


def _reply_length(prefix: bytes | bytearray | memoryview) -> int | None:
    """The length in a 10-byte prefix: decimal digits, optionally space-padded; None if not."""
    b = bytes(prefix)
    if not all(c in _LEN_CHARS for c in b):
        return None
    s = b.strip(b" ")
    if not s or not all(c in _DIGITS for c in s):
        return None
    return int(s)


def parse_reply(buf: bytes | bytearray | memoryview) -> bytes:
    """A whole reply (exact length) → its payload."""
    if len(buf) < SM130_LENGTH_SIZE:
        raise ParseError(f"sm130 reply: {len(buf)} bytes, need the 10-byte length")
    n = _reply_length(buf[:SM130_LENGTH_SIZE])
    if n is None:
        raise ParseError(f"sm130 reply: bad length prefix {bytes(buf[:SM130_LENGTH_SIZE])!r}")
    if len(buf) != SM130_LENGTH_SIZE + n:
        raise ParseError(f"sm130 reply: {len(buf)} bytes, prefix says {SM130_LENGTH_SIZE + n}")
    return bytes(buf[SM130_LENGTH_SIZE:])


class ReplyDecoder(_ResyncingDecoder):
    """Incremental decoder of sm130 replies: ``feed(bytes) → list[payload]``.

    A length prefix must be ten ASCII digits (or digits padded with spaces) giving at most
    ``max_payload``; otherwise the decoder drops bytes up to the next digit or space and tries
    again. Never raises; ``garbage_bytes``, ``resyncs``, ``replies`` and ``reply_bytes`` count
    what happened: ``bytes == reply_bytes + garbage_bytes + buffered``.
    """

    def __init__(self, max_payload: int = 1 << 20):
        super().__init__()
        self.max_payload = max_payload
        self.replies = 0
        self.reply_bytes = 0

    def _next_start(self, buf: bytearray, pos: int) -> int:
        """The next possible length prefix: a digit or a space."""
        nxt, n = pos + 1, len(buf)
        while nxt < n and buf[nxt] not in _LEN_CHARS:
            nxt += 1
        return nxt

    def feed(self, data: bytes | bytearray | memoryview, now: float | None = None) -> list[bytes]:
        """Reply payloads completed by ``data``; ``now`` bounds a reply's time (``max_frame_s``)."""
        stale = self._expire(now)
        buf = self._buf
        buf += data
        self.bytes += len(data)
        out: list[bytes] = []
        pos, n, L = 0, len(buf), SM130_LENGTH_SIZE
        while n - pos >= L:
            size = _reply_length(buf[pos:pos + L])
            if size is None or size > self.max_payload:
                pos = self._skip(buf, pos)
                continue
            end = pos + L + size
            if n < end:
                if pos < stale:                    # timed out: resync past it
                    pos = self._skip(buf, pos)
                    continue
                break
            out.append(bytes(buf[pos + L:end]))
            self.replies += 1
            self.reply_bytes += end - pos
            self._synced()
            pos = end
        self._consume(pos, now)
        return out


def encode_sm130_peaks(serial: int, timestamp: float, peaks: Sequence[Sequence[float]], *,
                       granularity: int = SM130_DEFAULT_GRANULARITY, error: int = 0,
                       buffer: int = 0, header_version: int = 3,
                       start_nm: float = 1510.0, end_nm: float = 1590.0) -> bytes:
    """A ``#GET_DATA`` payload: 88-byte header + u32 peaks (nm × granularity, rounded)."""
    chans = [list(map(float, c)) for c in peaks]
    if len(chans) > SM130_CHANNELS:
        raise ValueError(f"sm130: at most {SM130_CHANNELS} channels, got {len(chans)}")
    chans += [[] for _ in range(SM130_CHANNELS - len(chans))]
    counts = [len(c) for c in chans]
    if max(counts) > 0xFFFF:
        raise ValueError("sm130: at most 65535 peaks per channel")
    if not 0 < granularity <= 0xFFFFFFFF:
        raise ValueError(f"sm130: granularity must be a positive u32, got {granularity}")
    if not 0 <= error <= 0xFF:
        raise ValueError(f"sm130: error code must fit a u8, got {error}")
    ts, tus = _split_time(timestamp, 1_000_000)
    raw = []
    for c in chans:
        for nm in c:
            v = round(nm * granularity) if math.isfinite(nm) else -1
            if not 0 <= v <= 0xFFFFFFFF:
                raise ValueError(f"sm130: wavelength {nm} nm does not fit a u32 at granularity {granularity}")
            raw.append(v)
    w = [0] * 22
    w[4] = counts[0] | counts[1] << 16
    w[5] = counts[2] | counts[3] << 16
    w[7] = serial & 0xFFFFFFFF
    w[8] = tus
    w[9] = ts
    w[11] = error << 24
    w[12] = (min(max(int(buffer), 0), 255)) | (header_version & 0xFF) << 8 | SM130_HEADER_SIZE << 16
    w[18] = granularity
    w[20] = round(start_nm * 1000) & 0xFFFFFFFF       # pm
    w[21] = round(end_nm * 1000) & 0xFFFFFFFF
    return _SM_HDR.pack(*w) + _st(f"<{len(raw)}I").pack(*raw)


def parse_sm130_peaks(payload: bytes | bytearray | memoryview) -> Scan:
    """A ``#GET_DATA`` payload → :class:`Scan` (peaks in nm, ``error``, ``granularity``).

    The peaks start after the header length of word 12 when that says ≥ 88, else at byte 88."""
    n = len(payload)
    if n < SM130_HEADER_SIZE:
        raise ParseError(f"sm130 data: {n} bytes, shorter than the {SM130_HEADER_SIZE}-byte header")
    w = _SM_HDR.unpack_from(payload)
    counts = (w[4] & 0xFFFF, w[4] >> 16, w[5] & 0xFFFF, w[5] >> 16)
    total = sum(counts)
    hlen = w[12] >> 16
    off = hlen if hlen >= SM130_HEADER_SIZE else SM130_HEADER_SIZE
    if n != off + 4 * total:
        raise ParseError(f"sm130 data: {n} bytes, header ({off} bytes) and counts {list(counts)} "
                         f"need {off + 4 * total}")
    gran = w[18]
    if gran == 0:
        raise ParseError("sm130 data: granularity 0")
    tus = w[8]
    if tus >= 1_000_000:
        raise ParseError(f"sm130 data: timestamp µs {tus} ≥ 1 s")
    raw = _st(f"<{total}I").unpack_from(payload, off)
    chans, i = [], 0
    for c in counts:
        chans.append([r / gran for r in raw[i:i + c]])
        i += c
    return Scan(w[7], w[9] + tus * 1e-6, chans, error=w[11] >> 24, buffer=w[12] & 0xFF,
                granularity=gran, version=(w[12] >> 8) & 0xFF)


# ============================================================================================
# peak → grating assignment
# ============================================================================================

@dataclass(slots=True)
class AssignCounts:
    """Per scan: ``missing`` gratings without a peak in their window; ``extra`` peaks (on
    channels that have gratings) not assigned to any grating; ``ambiguous`` gratings with more
    than one peak in their window plus peaks inside the windows of two gratings."""

    missing: int = 0
    extra: int = 0
    ambiguous: int = 0


@dataclass
class PeakAssigner:
    """Nearest-nominal assignment, precomputed for a fixed set of gratings.

    ``nominal[i] = (channel, λ0_nm)`` of grating i (channels are 1-based: ``peaks[0]`` is
    channel 1). :meth:`assign` returns the wavelength of every grating (NaN where no peak was
    within ``window_nm``) and the scan's :class:`AssignCounts`. A peak goes to the grating of its
    channel with the nearest λ0 if ``|λ − λ0| ≤ window_nm``; when several peaks fall to one
    grating the nearest to λ0 is kept and the others count as extra (and the grating as
    ambiguous). Peaks on channels without gratings, and non-finite peaks, are ignored.
    """

    nominal: Sequence[tuple[int, float]]
    window_nm: float
    _by_ch: dict[int, tuple[list[float], list[int]]] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.window_nm > 0:
            raise ValueError(f"window_nm must be > 0, got {self.window_nm}")
        by: dict[int, list[tuple[float, int]]] = {}
        for i, (ch, nm) in enumerate(self.nominal):
            if int(ch) < 1:
                raise ValueError(f"grating {i}: channel {ch} (channels start at 1)")
            by.setdefault(int(ch), []).append((float(nm), i))
        self._by_ch = {}
        for ch, lst in by.items():
            lst.sort()
            self._by_ch[ch] = ([nm for nm, _ in lst], [i for _, i in lst])
        self._chans = [(ch, noms, idx, len(noms)) for ch, (noms, idx) in sorted(self._by_ch.items())]
        self.n = len(self.nominal)

    def assign(self, peaks_per_channel: Sequence[Sequence[float]]) -> tuple[np.ndarray, AssignCounts]:
        w = self.window_nm
        out = [math.nan] * self.n
        missing = extra = ambiguous = 0
        nch = len(peaks_per_channel)
        for ch, noms, idx, m in self._chans:
            if ch > nch:
                missing += m
                continue
            best: dict[int, float] = {}          # grating k → distance of the peak kept
            multi: set[int] = set()              # gratings with several peaks in the window
            for p in peaks_per_channel[ch - 1]:
                if not isfinite(p):
                    continue
                k = bisect_left(noms, p)
                # nearest of noms[k-1] < p <= noms[k]
                if k == m or (k and p - noms[k - 1] <= noms[k] - p):
                    k -= 1
                d = p - noms[k]
                if d < 0:
                    d = -d
                if d > w:
                    extra += 1
                    continue
                if (k and p - noms[k - 1] <= w) or (k + 1 < m and noms[k + 1] - p <= w):
                    ambiguous += 1
                b = best.get(k)
                if b is None:
                    best[k] = d
                    out[idx[k]] = p
                    continue
                extra += 1                       # a second (third …) peak for grating k
                if k not in multi:
                    multi.add(k)
                    ambiguous += 1
                if d < b:
                    best[k] = d
                    out[idx[k]] = p
            missing += m - len(best)
        return np.array(out, dtype=float), AssignCounts(missing, extra, ambiguous)


def assign_peaks(peaks_per_channel: Sequence[Sequence[float]], nominal_nm: Sequence[tuple[int, float]],
                 window_nm: float) -> tuple[np.ndarray, AssignCounts]:
    """Wavelength of each grating (NaN where missing) and the counters, see :class:`PeakAssigner`."""
    return PeakAssigner(nominal_nm, window_nm).assign(peaks_per_channel)
