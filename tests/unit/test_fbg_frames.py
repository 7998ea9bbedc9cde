"""FBG interrogator wire formats (drivers.fbg_frames): round trips, bad input, stream decoders
under arbitrary splits and garbage (hypothesis), and peak → grating assignment."""
from __future__ import annotations

import math
import os
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gatewayd.drivers.fbg import frames as f
from gatewayd.drivers.fbg.emulator import DEFAULT_GARBAGE
from gatewayd.drivers.fbg.frames import ParseError

T0 = 1_700_000_000.0
FUZZ = settings(max_examples=int(os.environ.get("FBG_FUZZ_EXAMPLES", "150")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow])      # FBG_FUZZ_EXAMPLES=5000: soak

wavelength = st.floats(1500.0, 1600.0, allow_nan=False, allow_infinity=False)
channel_peaks = st.lists(wavelength, max_size=12)
scan_peaks = st.lists(channel_peaks, min_size=4, max_size=4)


def _splits(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    out, prev = [], 0
    for p in points + [len(data)]:
        out.append(data[prev:p])
        prev = p
    return out


# -------------------------------------------------------------------------------------------
# Hyperion: requests, headers, frames
# -------------------------------------------------------------------------------------------

def test_request_layout_and_round_trip():
    b = f.encode_request("#SetLaserScanSpeed", "1000", options=2)
    assert b[:8] == struct.pack("<BBHI", 2, 0, 18, 4)
    assert b[8:] == b"#SetLaserScanSpeed1000"
    req, n = f.parse_request(b)
    assert (req.command, req.argument, req.options, n) == ("#SetLaserScanSpeed", "1000", 2, len(b))
    assert f.parse_request(b[:-1]) is None            # incomplete
    assert f.parse_request(b[:7]) is None
    two = f.encode_request("#GetDutChannelCount") + b
    dec = f.RequestDecoder()
    got = [r.command for part in _splits(two, [3, 9, 20, 31]) for r in dec.feed(part)]
    assert got == ["#GetDutChannelCount", "#SetLaserScanSpeed"]


@pytest.mark.parametrize("bad", [
    struct.pack("<BBHI", 0, 1, 4, 0) + b"#abc",       # byte 1 not 0
    struct.pack("<BBHI", 0, 0, 0, 0),                 # empty command
    struct.pack("<BBHI", 0, 0, 3, 0) + b"abc",        # no '#'
    struct.pack("<BBHI", 0, 0, 3, 0) + b"#\xffa",     # not ASCII
])
def test_request_rejects(bad):
    with pytest.raises(ParseError):
        f.parse_request(bad)


def test_encode_request_refuses():
    with pytest.raises(ValueError):
        f.encode_request("GetPeaks")
    with pytest.raises(ValueError):
        f.encode_request("#x", options=256)


def test_header_and_frame_round_trip():
    fr = f.encode_frame(b"\x04\x00\x00\x00", message="ok", status=0, response_type=3)
    assert fr[:8] == struct.pack("<BBHI", 0, 3, 2, 4)
    h = f.parse_header(fr)
    assert (h.status, h.response_type, h.message_length, h.content_length, h.frame_length) == (0, 3, 2, 4, 14)
    r = f.parse_frame(fr)
    assert (r.status, r.response_type, r.message, r.content) == (0, 3, "ok", b"\x04\x00\x00\x00")
    err = f.parse_frame(f.encode_frame(message="Unknown command", status=f.STATUS_ERROR))
    assert err.status == 1 and err.message == "Unknown command" and err.content == b""
    assert f.encode_header(1, 2, 3, 4) == struct.pack("<BBHI", 1, 2, 3, 4)
    with pytest.raises(ParseError):
        f.parse_header(fr[:7])
    with pytest.raises(ParseError):
        f.parse_frame(fr + b"x")
    with pytest.raises(ParseError):
        f.parse_frame(fr[:-1])
    with pytest.raises(ValueError):
        f.encode_header(256, 0, 0, 0)


# -------------------------------------------------------------------------------------------
# Hyperion: peaks content
# -------------------------------------------------------------------------------------------

def test_peaks_layout_byte_by_byte():
    c = f.encode_peaks(0x0102030405, T0 + 0.25, [[1530.5, 1540.25], [], [1550.0]], buffer_available=7)
    length, bav, ver, res, serial, ts, tf = struct.unpack_from("<HBBIQII", c)
    assert (length, bav, ver, res, serial, ts, tf) == (24 + 6, 7, 1, 0, 0x0102030405, int(T0), 250_000_000)
    assert struct.unpack_from("<3h", c, 24) == (2, 0, 1)
    assert struct.unpack_from("<3d", c, 30) == (1530.5, 1540.25, 1550.0)
    assert len(c) == 30 + 24


@given(serial=st.integers(0, 2**64 - 1), t=st.floats(0, 2**32 - 1, allow_nan=False),
       peaks=st.lists(channel_peaks, min_size=1, max_size=16))
@FUZZ
def test_peaks_round_trip(serial, t, peaks):
    s = f.parse_peaks(f.encode_peaks(serial, t, peaks))
    assert s.serial == serial
    assert s.peaks == [list(map(float, c)) for c in peaks]
    assert s.counts == [len(c) for c in peaks]
    assert abs(s.timestamp - t) <= 1e-9 + abs(t) * 2**-52 * 2


def test_peaks_timestamp_carry():
    s = f.parse_peaks(f.encode_peaks(1, 10.9999999999, [[]]))
    assert s.timestamp == 11.0


@pytest.mark.parametrize("mutate, why", [
    (lambda b: b[:23], "short"),
    (lambda b: struct.pack("<H", 25) + b[2:], "odd length"),
    (lambda b: struct.pack("<H", 200) + b[2:], "length beyond content"),
    (lambda b: b[:24] + struct.pack("<h", -1) + b[26:], "negative count"),
    (lambda b: b + b"\x00" * 8, "trailing peak"),
    (lambda b: b[:-1], "truncated peak"),
    (lambda b: b[:20] + struct.pack("<I", 1_000_000_000) + b[24:], "fraction ≥ 1 s"),
])
def test_peaks_rejects(mutate, why):
    good = f.encode_peaks(3, T0, [[1530.0], [1540.0, 1541.0], [], []])
    f.parse_peaks(good)
    with pytest.raises(ParseError):
        f.parse_peaks(mutate(good))


def test_encode_peaks_refuses():
    with pytest.raises(ValueError):
        f.encode_peaks(1, T0, [])
    with pytest.raises(ValueError):
        f.encode_peaks(-1, T0, [[]])
    with pytest.raises(ValueError):
        f.encode_peaks(1, math.nan, [[]])


# -------------------------------------------------------------------------------------------
# Hyperion: incremental peak stream decoder
# -------------------------------------------------------------------------------------------

def _frames(scans):
    return [f.encode_frame(f.encode_peaks(k + 1, T0 + k * 1e-3, p)) for k, p in enumerate(scans)]


@given(scans=st.lists(scan_peaks, min_size=1, max_size=8), cuts=st.lists(st.integers(0, 10**6), max_size=30))
@FUZZ
def test_stream_decoder_any_split(scans, cuts):
    data = b"".join(_frames(scans))
    dec = f.PeakStreamDecoder(channels=4)
    out = [s for part in _splits(data, cuts) for s in dec.feed(part)]
    assert [s.serial for s in out] == list(range(1, len(scans) + 1))
    assert [s.peaks for s in out] == [[list(map(float, c)) for c in p] for p in scans]
    assert dec.garbage_bytes == 0 and dec.resyncs == 0 and dec.buffered == 0
    assert dec.frames == len(scans) and dec.frame_bytes == len(data)


@given(scans=st.lists(scan_peaks, min_size=2, max_size=6),
       junk=st.lists(st.integers(1, 40), min_size=1, max_size=6),
       where=st.lists(st.integers(0, 100), min_size=6, max_size=6),
       cuts=st.lists(st.integers(0, 10**6), max_size=20))
@FUZZ
def test_stream_decoder_resyncs_over_garbage(scans, junk, where, cuts):
    frames = _frames(scans)
    inserted = [0] * (len(frames) + 1)
    for j, n in enumerate(junk):
        inserted[where[j] % (len(frames) + 1)] += n
    pieces = []
    for k in range(len(frames) + 1):
        pieces.append(b"\xff" * inserted[k])           # garbage without a 0 status byte
        if k < len(frames):
            pieces.append(frames[k])
    data = b"".join(pieces)
    dec = f.PeakStreamDecoder(channels=4)
    out = [s for part in _splits(data, cuts) for s in dec.feed(part)]
    assert [s.serial for s in out] == list(range(1, len(scans) + 1))
    tail = inserted[-1]
    # garbage after the last frame may still wait in the buffer (fewer than 8 bytes: no header)
    assert dec.garbage_bytes + dec.buffered == sum(inserted)
    assert dec.buffered <= tail and dec.buffered < 8
    skipped_tail = tail - dec.buffered
    assert dec.resyncs == sum(1 for n in inserted[:-1] if n) + (1 if skipped_tail else 0)
    assert dec.bytes == dec.frame_bytes + dec.garbage_bytes + dec.buffered


@given(junk=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 10**6), max_size=40),
       channels=st.sampled_from([None, 4]))
@FUZZ
def test_stream_decoder_random_bytes_never_raise(junk, cuts, channels):
    dec = f.PeakStreamDecoder(channels=channels, max_content=2048, max_message=64)
    for part in _splits(junk, cuts):
        for s in dec.feed(part):
            assert isinstance(s, f.Scan)
    assert dec.bytes == len(junk) == dec.frame_bytes + dec.garbage_bytes + dec.buffered
    # then a healthy stream: once past the longest frame the junk could pretend, frames decode
    frames = _frames([[[1530.0 + k], [], [1550.0], []] for k in range(40)])
    out = [s for fr in frames for s in dec.feed(fr)]
    assert out and out[-1].serial == 40
    assert dec.bytes == dec.frame_bytes + dec.garbage_bytes + dec.buffered


def test_stream_decoder_skips_default_garbage_exactly():
    frames = _frames([[[1530.0], [], [], []]] * 3)
    dec = f.PeakStreamDecoder(channels=4)
    out = dec.feed(DEFAULT_GARBAGE + frames[0] + DEFAULT_GARBAGE + DEFAULT_GARBAGE + frames[1] + frames[2])
    assert len(out) == 3
    assert (dec.garbage_bytes, dec.resyncs) == (3 * len(DEFAULT_GARBAGE), 2)


def test_stream_decoder_wrong_channel_count_is_garbage():
    fr = _frames([[[1530.0], [1540.0]]])[0]             # 2 channels, 4 expected
    dec = f.PeakStreamDecoder(channels=4)
    assert dec.feed(fr) == []
    assert dec.resyncs == 1 and dec.garbage_bytes + dec.buffered == len(fr)


# -------------------------------------------------------------------------------------------
# sm130: commands, replies
# -------------------------------------------------------------------------------------------

def test_sm130_commands():
    assert f.encode_command("#GET_DATA") == b"#GET_DATA\n"
    assert f.encode_command("#SET_CH_GAIN_DB", 1, 3.5) == b"#SET_CH_GAIN_DB 1 3.5\n"
    assert f.parse_command(b"#SET_CH_GAIN_DB 1 3.5\r\n") == ("#SET_CH_GAIN_DB", ["1", "3.5"])
    assert f.parse_command(b"#IDN?") == ("#IDN?", [])
    with pytest.raises(ParseError):
        f.parse_command(b"GET_DATA")
    with pytest.raises(ParseError):
        f.parse_command(b"#\xff")
    with pytest.raises(ValueError):
        f.encode_command("IDN?")
    with pytest.raises(ValueError):
        f.encode_command("#A\nB")
    dec = f.CommandDecoder(max_line=64)
    assert dec.feed(b"#IDN?\n#GET_") == [b"#IDN?"]
    assert dec.feed(b"DATA\r\n") == [b"#GET_DATA"]
    with pytest.raises(ParseError):
        dec.feed(b"#" * 65)


def test_sm130_reply_framing():
    r = f.encode_reply(b"hello")
    assert r == b"0000000005hello"
    assert f.parse_reply(r) == b"hello"
    assert f.parse_reply(b"         5hello") == b"hello"       # space-padded lengths too
    assert f.parse_reply(b"5         hello") == b"hello"
    for bad in (b"000000005", b"00000000x5hello", b"0000000006hello", b"          ", b"00 00000005hello"[:15]):
        with pytest.raises(ParseError):
            f.parse_reply(bad)


@given(payloads=st.lists(st.binary(max_size=200), min_size=1, max_size=6),
       gaps=st.lists(st.sampled_from([b"", DEFAULT_GARBAGE, b"\xff\xfe", b"xyz!"]), min_size=6, max_size=6),
       cuts=st.lists(st.integers(0, 10**6), max_size=20))
@FUZZ
def test_reply_decoder_splits_and_garbage(payloads, gaps, cuts):
    data = b"".join(gaps[k] + f.encode_reply(p) for k, p in enumerate(payloads))
    dec = f.ReplyDecoder()
    out = [r for part in _splits(data, cuts) for r in dec.feed(part)]
    assert out == payloads
    assert dec.garbage_bytes == sum(len(gaps[k]) for k in range(len(payloads)))
    assert dec.resyncs == sum(1 for k in range(len(payloads)) if gaps[k])
    assert dec.bytes == dec.reply_bytes + dec.garbage_bytes + dec.buffered


@given(junk=st.binary(max_size=2000), cuts=st.lists(st.integers(0, 10**6), max_size=40))
@FUZZ
def test_reply_decoder_random_bytes_never_raise(junk, cuts):
    dec = f.ReplyDecoder(max_payload=4096)
    for part in _splits(junk, cuts):
        for r in dec.feed(part):
            assert isinstance(r, bytes)
    assert dec.bytes == dec.reply_bytes + dec.garbage_bytes + dec.buffered


# -------------------------------------------------------------------------------------------
# sm130: data payload
# -------------------------------------------------------------------------------------------

def test_sm130_header_layout_word_by_word():
    p = f.encode_sm130_peaks(0xDEADBEEF, T0 + 0.123456, [[1530.5], [1540.0, 1541.0], [], [1560.0]],
                             granularity=20000, error=7, buffer=42, header_version=3)
    assert len(p) == 88 + 4 * 4
    w = struct.unpack_from("<22I", p)
    assert w[4] == 1 | 2 << 16 and w[5] == 0 | 1 << 16
    assert (w[7], w[8], w[9]) == (0xDEADBEEF, 123456, int(T0))
    assert w[11] >> 24 == 7
    assert (w[12] & 0xFF, (w[12] >> 8) & 0xFF, w[12] >> 16) == (42, 3, 88)
    assert w[18] == 20000
    assert struct.unpack_from("<4I", p, 88) == (1530.5 * 20000, 1540 * 20000, 1541 * 20000, 1560 * 20000)
    s = f.parse_sm130_peaks(p)
    assert (s.serial, s.error, s.buffer, s.granularity, s.version) == (0xDEADBEEF, 7, 42, 20000, 3)
    assert s.peaks == [[1530.5], [1540.0, 1541.0], [], [1560.0]]
    assert s.timestamp == pytest.approx(T0 + 0.123456, abs=1e-6)


@given(serial=st.integers(0, 2**32 - 1), t=st.floats(0, 2**32 - 2, allow_nan=False),
       peaks=st.lists(channel_peaks, max_size=4), gran=st.sampled_from([1000, 20000, 100000]))
@FUZZ
def test_sm130_round_trip(serial, t, peaks, gran):
    s = f.parse_sm130_peaks(f.encode_sm130_peaks(serial, t, peaks, granularity=gran))
    assert s.serial == serial and s.granularity == gran
    want = peaks + [[] for _ in range(4 - len(peaks))]
    assert s.counts == [len(c) for c in want]
    for got, exp in zip(s.peaks, want):
        assert np.all(np.abs(np.asarray(got) - np.asarray(exp)) <= 0.5 / gran + 1e-9)
    assert abs(s.timestamp - t) <= 0.5e-6 + abs(t) * 2**-52 * 2


def test_sm130_header_length_word_is_honoured():
    p = bytearray(f.encode_sm130_peaks(1, T0, [[1530.0]]))
    w = list(struct.unpack_from("<22I", p))
    w[12] = (w[12] & 0xFFFF) | 92 << 16                  # a 92-byte header: 4 bytes more
    q = struct.pack("<22I", *w) + b"\x00" * 4 + bytes(p[88:])
    assert f.parse_sm130_peaks(q).peaks[0] == [1530.0]


@pytest.mark.parametrize("mutate", [
    lambda b: b[:87],                                              # short header
    lambda b: b[:-1],                                              # truncated peak
    lambda b: b + b"\x00" * 4,                                     # one peak too many
    lambda b: b[:72] + b"\x00" * 4 + b[76:],                       # granularity 0
    lambda b: b[:32] + struct.pack("<I", 1_000_000) + b[36:],      # µs ≥ 1 s
])
def test_sm130_rejects(mutate):
    good = f.encode_sm130_peaks(5, T0, [[1530.0], [1540.0]])
    f.parse_sm130_peaks(good)
    with pytest.raises(ParseError):
        f.parse_sm130_peaks(mutate(good))


def test_sm130_encode_refuses():
    with pytest.raises(ValueError):
        f.encode_sm130_peaks(1, T0, [[]] * 5)
    with pytest.raises(ValueError):
        f.encode_sm130_peaks(1, T0, [[-1.0]])
    with pytest.raises(ValueError):
        f.encode_sm130_peaks(1, T0, [[1530.0]], granularity=0)


@given(data=st.binary(max_size=400))
@FUZZ
def test_parsers_raise_only_parse_error(data):
    for fn in (f.parse_peaks, f.parse_sm130_peaks, f.parse_frame, f.parse_reply, f.parse_command,
               f.parse_request, f.parse_header):
        try:
            fn(data)
        except ParseError:
            pass


# -------------------------------------------------------------------------------------------
# peak → grating assignment
# -------------------------------------------------------------------------------------------

NOMINAL = [(fi + 1, 1520.0 + 5.0 * k) for fi in range(3) for k in range(8)]   # 3 fibres × 8


def _peaks_of(wl, present, channels=4):
    out = [[] for _ in range(channels)]
    for (ch, _), w, p in zip(NOMINAL, wl, present):
        if p:
            out[ch - 1].append(w)
    return [sorted(c) for c in out]


def test_assign_exact():
    wl = np.array([n for _, n in NOMINAL]) + 0.3
    got, c = f.assign_peaks(_peaks_of(wl, [True] * 24), NOMINAL, 1.5)
    assert np.array_equal(got, wl)
    assert (c.missing, c.extra, c.ambiguous) == (0, 0, 0)


@given(present=st.lists(st.booleans(), min_size=24, max_size=24),
       shift=st.lists(st.floats(-1.4, 1.4), min_size=24, max_size=24),
       extra=st.lists(st.tuples(st.integers(1, 3), st.floats(1400, 1510)), max_size=5),
       unused=st.lists(wavelength, max_size=4))
@FUZZ
def test_assign_varying_peak_counts(present, shift, extra, unused):
    wl = np.array([n for _, n in NOMINAL]) + np.array(shift)
    peaks = _peaks_of(wl, present)
    for ch, nm in extra:                               # far outside every window
        peaks[ch - 1].append(nm)
    peaks[3] = list(unused)                             # channel 4 has no gratings: ignored
    got, c = f.assign_peaks(peaks, NOMINAL, 1.5)
    mask = np.array(present)
    assert np.array_equal(got[mask], wl[mask])
    assert np.isnan(got[~mask]).all()
    assert c.missing == 24 - sum(present)
    assert c.extra == len(extra)
    assert c.ambiguous == 0


def test_assign_two_peaks_in_one_window_keeps_nearest():
    got, c = f.assign_peaks([[1519.0, 1520.2, 1525.0]], [(1, 1520.0), (1, 1525.0)], 1.5)
    assert got.tolist() == [1520.2, 1525.0]
    assert (c.missing, c.extra, c.ambiguous) == (0, 1, 1)


def test_assign_overlapping_windows_count_ambiguous():
    got, c = f.assign_peaks([[1521.0]], [(1, 1520.0), (1, 1522.5)], 1.5)
    assert got[0] == 1521.0 and math.isnan(got[1])
    assert (c.missing, c.extra, c.ambiguous) == (1, 0, 1)


def test_assign_missing_channel_nan_and_bad_peaks():
    got, c = f.assign_peaks([[math.nan, math.inf, 1520.1]], [(1, 1520.0), (2, 1530.0)], 1.0)
    assert got[0] == 1520.1 and math.isnan(got[1])
    assert (c.missing, c.extra, c.ambiguous) == (1, 0, 0)
    got, c = f.assign_peaks([], [(1, 1520.0)], 1.0)
    assert math.isnan(got[0]) and c.missing == 1
    with pytest.raises(ValueError):
        f.PeakAssigner([(0, 1520.0)], 1.0)
    with pytest.raises(ValueError):
        f.PeakAssigner([(1, 1520.0)], 0.0)


def test_assigner_is_reusable_across_scans():
    a = f.PeakAssigner(NOMINAL, 1.5)
    wl = np.array([n for _, n in NOMINAL])
    for k in range(5):
        present = [(i + k) % 3 != 0 for i in range(24)]
        got, c = a.assign(_peaks_of(wl, present))
        assert c.missing == 24 - sum(present)
        assert np.array_equal(np.isnan(got), ~np.array(present))


# --------------------------------------------------------------------------------------------
# a frame's time is bounded (max_frame_s): a trickle or an absurd claimed length cannot hold
# the stream for ever
# --------------------------------------------------------------------------------------------

def _good_frame(k: int) -> bytes:
    return f.encode_frame(f.encode_peaks(k, T0 + k * 1e-3, [[1530.0], [1540.0], [1550.0], [1560.0]]))


def test_peak_stream_drops_a_partial_frame_that_takes_too_long():
    dec = f.PeakStreamDecoder(channels=4, max_content=1 << 16)
    dec.max_frame_s = 0.1
    # a header claiming 64 KiB of content, then real scans: without the bound they are swallowed
    start = f.encode_peaks(9, T0, [[1530.0]] * 4)[:32]            # a consistent peaks header
    claim = f.encode_header(f.STATUS_OK, 0, 0, (1 << 16) - 8) + start
    assert dec.feed(claim + _good_frame(1)[:10], now=0.0) == []
    assert dec.feed(_good_frame(1)[10:], now=0.05) == []          # still within the bound
    got = dec.feed(_good_frame(2) + _good_frame(3), now=0.3)
    assert dec.frame_timeouts == 1 and dec.resyncs >= 1
    assert [s.serial for s in got] == [1, 2, 3]                   # resynced onto the real frames
    assert dec.bytes == dec.frame_bytes + dec.garbage_bytes + dec.buffered


def test_peak_stream_trickle_never_accumulates():
    dec = f.PeakStreamDecoder(channels=4)
    dec.max_frame_s = 0.1
    frame = _good_frame(1)
    for i, byte in enumerate(frame[:-1]):                         # one byte every 0.4 s
        dec.feed(bytes([byte]), now=0.4 * i)
    assert dec.frame_timeouts >= len(frame) // 2 and dec.buffered < f.HYPERION_HEADER.size   # never more than a header
    assert [s.serial for s in dec.feed(_good_frame(2), now=0.4 * len(frame))] == [2]


def test_without_a_bound_or_a_clock_nothing_expires():
    dec = f.PeakStreamDecoder(channels=4)
    frame = _good_frame(1)
    dec.feed(frame[:20], now=0.0)
    assert [s.serial for s in dec.feed(frame[20:], now=100.0)] == [1] and dec.frame_timeouts == 0
    dec.max_frame_s = 0.1
    dec.feed(frame[:20])                                          # no `now`: no expiry either
    assert [s.serial for s in dec.feed(frame[20:])] == [1] and dec.frame_timeouts == 0


def test_sm130_reply_decoder_drops_a_reply_that_takes_too_long():
    dec = f.ReplyDecoder()
    dec.max_frame_s = 0.1
    assert dec.feed(b"0000060000" + b"x" * 10, now=0.0) == []     # claims 60 kB
    assert dec.feed(f.encode_reply(b"hello"), now=0.5) == [b"hello"]
    assert dec.frame_timeouts == 1
