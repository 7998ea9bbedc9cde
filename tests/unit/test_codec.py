"""Wire formats of gatewayd.codec: layouts, round trips, error handling, ROS 2 mirror."""
from __future__ import annotations

import json
import math
import struct
import subprocess
from fractions import Fraction
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gatewayd import codec
from gatewayd.codec import (
    ContactCodec, DecodeError, JointsCodec, PeaksCodec, PressuresCodec, ShapeCodec, WrenchCodec,
    decode, encode_json, encoding_string,
)

T0 = 1_734_567_890.123456789          # some source time, s since epoch


def ns_of(t: float) -> int:
    """Reference: the float's exact value, rounded to the nanosecond."""
    return round(Fraction(t) * 10**9)


T0_NS = ns_of(T0)
NAN = float("nan")


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------

def same(a, b, path="$"):
    """Recursive numeric equality; JSON null and NaN are the same 'not available'."""
    a_na = a is None or (isinstance(a, float) and math.isnan(a))
    b_na = b is None or (isinstance(b, float) and math.isnan(b))
    if a_na or b_na:
        assert a_na and b_na, f"{path}: {a!r} != {b!r}"
        return
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{path}: keys {set(a)} != {set(b)}"
        for k in a:
            same(a[k], b[k], f"{path}.{k}")
        return
    if isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), f"{path}: {a!r} != {b!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{path}[{i}]")
        return
    if isinstance(a, bool) or isinstance(b, bool):
        assert type(a) is bool and type(b) is bool and a == b, f"{path}: {a!r} != {b!r}"
        return
    assert a == b, f"{path}: {a!r} != {b!r}"


def both(c, **kw):
    """Encode with both encodings and decode both; returns (binary dict, json dict)."""
    b = c.binary(**kw)
    j = c.json(**kw)
    db = decode(c.encoding, b)
    dj = decode(codec.JSON_ENCODING, j)
    return b, j, db, dj


def assert_binary_matches_json(db, dj, json_only=()):
    for k in json_only:
        dj = dict(dj)
        del dj[k]
    same(db, dj)


def strict_json(raw: bytes):
    def bad(tok):
        raise AssertionError(f"non-strict JSON token {tok}")
    return json.loads(raw, parse_constant=bad)


def sym_distinct6():
    """Symmetric 6×6 whose 21 upper-triangle entries are all different."""
    c = np.zeros((6, 6))
    for i in range(6):
        for j in range(i, 6):
            c[i, j] = c[j, i] = 10.0 * (i + 1) + (j + 1) + 0.5
    return c


# --------------------------------------------------------------------------------------------
# wrench.v1
# --------------------------------------------------------------------------------------------

def test_wrench_size_and_offsets():
    w = WrenchCodec("kf", "tool0")
    cov = sym_distinct6()
    b = w.binary(seq=123456, t=T0, force=[1.5, -2.5, 3.5], torque=[0.1, -0.2, 0.3], cov=cov,
                 p_contact=0.875, contact=True, valid=True)
    assert len(b) == 240 == WrenchCodec.size
    assert struct.unpack_from("<B", b, 0) == (1,)
    assert struct.unpack_from("<B", b, 1) == (0b0111,)
    assert struct.unpack_from("<H", b, 2) == (0,)
    assert struct.unpack_from("<I", b, 4) == (123456,)
    assert struct.unpack_from("<q", b, 8) == (T0_NS,)
    assert struct.unpack_from("<6d", b, 16) == (1.5, -2.5, 3.5, 0.1, -0.2, 0.3)
    assert struct.unpack_from("<d", b, 64) == (cov[0, 0],)
    assert struct.unpack_from("<d", b, 232) == (0.875,)


def test_wrench_covariance_upper_triangle_row_by_row():
    cov = sym_distinct6()
    b = WrenchCodec().binary(seq=0, t=T0, force=[0, 0, 0], torque=[0, 0, 0], cov=cov)
    ut = struct.unpack_from("<21d", b, 64)
    assert list(ut) == [cov[i, j] for i in range(6) for j in range(i, 6)]
    assert len(set(ut)) == 21
    # the lower triangle is ignored: the decoded matrix is the symmetric one from the upper part
    skew = cov.copy()
    skew[np.tril_indices(6, -1)] = -1.0
    b2 = WrenchCodec().binary(seq=0, t=T0, force=[0, 0, 0], torque=[0, 0, 0], cov=skew)
    assert b2 == b
    assert decode(WrenchCodec().encoding, b2)["cov"] == cov.tolist()


@pytest.mark.parametrize("valid", [False, True])
@pytest.mark.parametrize("has_torque", [False, True])
@pytest.mark.parametrize("contact", [False, True])
@pytest.mark.parametrize("convention", ["on_robot", "by_robot"])
def test_wrench_flags(valid, has_torque, contact, convention):
    w = WrenchCodec("e", "f", convention=convention)
    kw = dict(seq=7, t=T0, force=[1, 2, 3], p_contact=0.5, contact=contact, valid=valid)
    if has_torque:
        kw.update(torque=[4, 5, 6], cov=np.eye(6))
    else:
        kw.update(cov=np.eye(3))
    b, j, db, dj = both(w, **kw)
    flags = b[1]
    assert flags & 1 == valid
    assert (flags >> 1) & 1 == has_torque
    assert (flags >> 2) & 1 == contact
    assert (flags >> 3) & 1 == (convention == "by_robot")
    assert flags >> 4 == 0
    assert db["valid"] is valid and db["contact"] is contact and db["convention"] == convention
    assert_binary_matches_json(db, dj, ("estimator", "frame"))


def test_wrench_force_only_nan_torque_and_embedded_cov():
    c3 = np.array([[1.0, 0.2, 0.3], [0.2, 2.0, 0.4], [0.3, 0.4, 3.0]])
    w = WrenchCodec("qs", "tcp")
    b, j, db, dj = both(w, seq=1, t=T0, force=[1, 2, 3], cov=c3, p_contact=0.9, contact=True)
    assert b[1] & 0b10 == 0
    assert all(math.isnan(x) for x in struct.unpack_from("<3d", b, 40))
    ut = struct.unpack_from("<21d", b, 64)
    full = np.zeros((6, 6))
    full[:3, :3] = c3
    assert list(ut) == [full[i, j] for i in range(6) for j in range(i, 6)]
    assert db["torque"] is None and dj["torque"] is None
    assert db["cov"] == c3.tolist() == dj["cov"]
    assert_binary_matches_json(db, dj, ("estimator", "frame"))


def test_wrench_round_trip_numpy_and_lists():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(6, 6))
    cov = a @ a.T
    force, torque = rng.normal(size=3), rng.normal(size=3)
    w = WrenchCodec("kalman", "tool0", "by_robot")
    for conv in (np.asarray, lambda x: x.tolist()):
        b, j, db, dj = both(w, seq=2**32 + 5, t=T0, force=conv(force), torque=conv(torque),
                            cov=conv(cov), p_contact=0.25, contact=False, valid=True)
        assert db["seq"] == 5 == dj["seq"]                          # u32 wrap, both encodings
        assert db["t"] == T0 == dj["t"]          # ns round trip is exact for a float t
        assert db["force"] == force.tolist() and db["torque"] == torque.tolist()
        np.testing.assert_array_equal(np.array(db["cov"]), (np.triu(cov) + np.triu(cov, 1).T))
        assert dj["estimator"] == "kalman" and dj["frame"] == "tool0"
        assert_binary_matches_json(db, dj, ("estimator", "frame"))
        strict_json(j)


def test_wrench_json_fields_and_nan_p_contact():
    w = WrenchCodec("kf", "tool0")
    j = w.json(seq=3, t=T0, force=[1, 2, 3], torque=[NAN, 0, 0], cov=np.eye(6))
    obj = strict_json(j)
    assert list(obj) == ["t", "seq", "estimator", "frame", "convention", "force", "torque",
                         "cov", "p_contact", "contact", "valid"]
    assert obj["p_contact"] is None and obj["torque"][0] is None
    assert all(isinstance(x, float) for x in obj["force"])


def test_wrench_bad_inputs():
    w = WrenchCodec()
    with pytest.raises(ValueError):
        w.binary(seq=0, t=T0, force=[1, 2], cov=np.eye(3))
    with pytest.raises(ValueError):
        w.binary(seq=0, t=T0, force=[1, 2, 3], torque=[1, 2, 3], cov=np.eye(3))
    with pytest.raises(ValueError):
        w.json(seq=0, t=T0, force=[1, 2, 3], cov=np.eye(6))
    with pytest.raises(ValueError):
        w.binary(seq=0, t=NAN, force=[1, 2, 3], cov=np.eye(3))
    with pytest.raises(ValueError):
        w.binary(seq=0, t=T0, force=["a", 2, 3], cov=np.eye(3))
    with pytest.raises(ValueError):
        WrenchCodec(convention="sideways")


# --------------------------------------------------------------------------------------------
# joints, pressures, peaks, shape, contact
# --------------------------------------------------------------------------------------------

def test_joints_round_trip_and_layout():
    n = 7
    names = [f"j{i + 1}" for i in range(n)]
    c = JointsCodec(n, names=names)
    assert c.schema == "gatewayd.joints.v1" and c.size == 24 + 32 * n
    q = np.linspace(-1, 1, n)
    dq, tau, cur = q * 2, q * 3, q * 4
    b, j, db, dj = both(c, seq=42, t=T0, q=q, dq=dq, tau=tau, current=cur, valid=False,
                        valid_mask=0b1011011)
    assert len(b) == c.size
    assert struct.unpack_from("<BBHIqQ", b, 0) == (1, 0, n, 42, T0_NS, 0b1011011)
    assert struct.unpack_from(f"<{n}d", b, 24) == tuple(q.tolist())
    assert struct.unpack_from(f"<{n}d", b, 24 + 8 * n) == tuple(dq.tolist())
    assert struct.unpack_from(f"<{n}d", b, 24 + 16 * n) == tuple(tau.tolist())
    assert struct.unpack_from(f"<{n}d", b, 24 + 24 * n) == tuple(cur.tolist())
    assert db["q"] == q.tolist() and db["current"] == cur.tolist()
    assert db["valid"] is False and db["valid_mask"] == 0b1011011
    assert dj["names"] == names
    assert_binary_matches_json(db, dj, ("names",))


def test_joints_defaults_nan_and_mask():
    c = JointsCodec(3, names=["a", "b", "c"])
    b, j, db, dj = both(c, seq=1, t=T0, q=[1, 2, 3], dq=[0, 0, 0])
    assert db["valid_mask"] == 0b111 == dj["valid_mask"]
    assert all(math.isnan(x) for x in db["tau"] + db["current"])
    assert dj["tau"] == [None] * 3
    assert_binary_matches_json(db, dj, ("names",))
    assert decode(c.encoding, c.binary(seq=1, t=T0, q=[1, 2, 3], dq=[0, 0, 0],
                                       valid=False))["valid_mask"] == 0
    with pytest.raises(ValueError):
        c.binary(seq=1, t=T0, q=[1, 2, 3], dq=[0, 0, 0], valid_mask=0b1000)
    with pytest.raises(ValueError):
        c.binary(seq=1, t=T0, q=[1, 2], dq=[0, 0, 0])
    with pytest.raises(ValueError):
        JointsCodec(3).json(seq=1, t=T0, q=[1, 2, 3], dq=[0, 0, 0])     # no names
    with pytest.raises(ValueError):
        JointsCodec(3, names=["a"])
    with pytest.raises(ValueError):
        JointsCodec(65)


def test_pressures_round_trip():
    names = [f"chamber{i}" for i in range(7)]
    c = PressuresCodec(7, names=names)
    p = np.linspace(1e5, 3e5, 7)
    b, j, db, dj = both(c, seq=9, t=T0, p=p, valid=True)
    assert len(b) == 16 + 8 * 7 == c.size
    assert struct.unpack_from("<BBHIq", b) == (1, 1, 7, 9, T0_NS)
    assert db["p"] == p.tolist() and dj["names"] == names
    assert_binary_matches_json(db, dj, ("names",))


def test_peaks_round_trip_variable_counts_and_alignment():
    c = PeaksCodec()
    peaks = [np.linspace(1520, 1580, 8), [], [1550.125], np.linspace(1530, 1570, 8)]
    b, j, db, dj = both(c, seq=3, t=T0, serial=0xDEADBEEF12345678, peaks=peaks)
    nch = 4
    off = 24 + 2 * nch + ((-2 * nch) % 8)
    assert off % 8 == 0
    assert len(b) == off + 8 * 17
    assert struct.unpack_from("<BBHIqQ", b) == (1, 1, nch, 3, T0_NS, 0xDEADBEEF12345678)
    assert struct.unpack_from("<4H", b, 24) == (8, 0, 1, 8)
    assert struct.unpack_from("<d", b, off + 8 * 8) == (1550.125,)
    assert db["peaks"] == [list(map(float, np.asarray(x, float).tolist())) for x in peaks]
    assert db["serial"] == 0xDEADBEEF12345678 == dj["serial"]
    assert_binary_matches_json(db, dj)
    # odd channel count: padding is still to 8 bytes
    b3 = c.binary(seq=0, t=T0, serial=1, peaks=[[1.0], [2.0], [3.0]])
    assert len(b3) == 24 + 6 + 2 + 24
    assert decode(c.encoding, b3)["peaks"] == [[1.0], [2.0], [3.0]]
    assert decode(c.encoding, c.binary(seq=0, t=T0, serial=1, peaks=[]))["peaks"] == []
    with pytest.raises(ValueError):
        c.binary(seq=0, t=T0, serial=-1, peaks=[])


def test_shape_round_trip():
    n = 5
    c = ShapeCodec(n)
    s = np.linspace(0, 0.21, n)
    pts = np.column_stack([np.zeros(n), 0.01 * s, s])
    kap = np.column_stack([s * 2, -s])
    b, j, db, dj = both(c, seq=11, t=T0, s=s, points=pts, kappa=kap)
    assert len(b) == 16 + 48 * n == c.size
    assert struct.unpack_from(f"<{n}d", b, 16) == tuple(s.tolist())
    assert struct.unpack_from("<3d", b, 16 + 8 * n) == tuple(pts[0].tolist())
    assert struct.unpack_from("<2d", b, 16 + 32 * n) == tuple(kap[0].tolist())
    assert db["points"] == pts.tolist() and db["kappa"] == kap.tolist()
    assert_binary_matches_json(db, dj)
    with pytest.raises(ValueError):
        c.binary(seq=0, t=T0, s=s, points=pts[:, :2], kappa=kap)


@pytest.mark.parametrize("direction", [None, [0.0, 0.0, -1.0], [NAN, NAN, NAN]])
def test_contact_round_trip(direction):
    c = ContactCodec("qs")
    b, j, db, dj = both(c, seq=4, t=T0, p_contact=0.9973, contact=True, threshold=0.9973,
                        direction=direction, valid=True)
    assert len(b) == 56 == c.size
    assert struct.unpack_from("<BBHIqdd", b) == (1, 0b11, 0, 4, T0_NS, 0.9973, 0.9973)
    if direction is None or math.isnan(direction[0]):
        assert all(math.isnan(x) for x in struct.unpack_from("<3d", b, 32))
        assert db["direction"] is None and dj["direction"] is None
    else:
        assert db["direction"] == direction == dj["direction"]
    assert dj["estimator"] == "qs"
    assert_binary_matches_json(db, dj, ("estimator",))


# --------------------------------------------------------------------------------------------
# decode(): dispatch and errors
# --------------------------------------------------------------------------------------------

def samples():
    """One valid binary payload per schema."""
    return {
        "gatewayd.wrench.v1": WrenchCodec().binary(seq=1, t=T0, force=[1, 2, 3], torque=[4, 5, 6],
                                                   cov=np.eye(6)),
        "gatewayd.joints.v1": JointsCodec(2).binary(seq=1, t=T0, q=[1, 2], dq=[3, 4]),
        "gatewayd.pressures.v1": PressuresCodec(3).binary(seq=1, t=T0, p=[1, 2, 3]),
        "gatewayd.peaks.v1": PeaksCodec().binary(seq=1, t=T0, serial=5, peaks=[[1, 2], [3]]),
        "gatewayd.shape.v1": ShapeCodec(2).binary(seq=1, t=T0, s=[0, 1], points=np.zeros((2, 3)),
                                                  kappa=np.zeros((2, 2))),
        "gatewayd.contact.v1": ContactCodec().binary(seq=1, t=T0, p_contact=0.1, contact=False,
                                                     threshold=0.5),
    }


def test_schemas_cover_all_decoders():
    assert set(samples()) == set(codec.SCHEMAS) == set(codec.DECODERS)


@pytest.mark.parametrize("schema", codec.SCHEMAS)
def test_truncated_extended_wrong_version(schema):
    enc = encoding_string(schema)
    good = samples()[schema]
    assert isinstance(decode(enc, good), dict)
    assert isinstance(decode(enc, bytearray(good)), dict)
    assert isinstance(decode(enc, memoryview(good)), dict)
    for cut in (0, 1, len(good) // 2, len(good) - 1):
        with pytest.raises(DecodeError):
            decode(enc, good[:cut])
    with pytest.raises(DecodeError, match="bytes"):
        decode(enc, good + b"\x00")
    with pytest.raises(DecodeError, match="version"):
        decode(enc, bytes([2]) + good[1:])
    with pytest.raises(DecodeError, match="version"):
        decode(enc, bytes([0]) + good[1:])


def test_unknown_encodings():
    for enc in ("application/octet-stream;gatewayd.nope.v1", "application/octet-stream",
                "text/plain", "application/octet-stream;gatewayd.wrench.v2", "zenoh/bytes"):
        with pytest.raises(DecodeError):
            decode(enc, b"\x01" * 240)
    with pytest.raises(DecodeError):
        decode("application/json", b"{not json")
    with pytest.raises(DecodeError):
        decode("application/json", b"[1, 2]")
    with pytest.raises(DecodeError):
        decode("application/json", b"\xff\xfe")
    assert issubclass(DecodeError, ValueError)


def test_encoding_string():
    assert encoding_string("json") == "application/json"
    assert encoding_string("application/json") == "application/json"
    for s in ("gatewayd.wrench.v1", "wrench.v1", "wrench"):
        assert encoding_string(s) == "application/octet-stream;gatewayd.wrench.v1"
    assert encoding_string("peaks") == "application/octet-stream;gatewayd.peaks.v1"
    for cls, args in ((WrenchCodec, ()), (JointsCodec, (1,)), (PressuresCodec, (1,)),
                      (PeaksCodec, ()), (ShapeCodec, (1,)), (ContactCodec, ())):
        c = cls(*args)
        assert c.encoding == encoding_string(c.schema) == f"application/octet-stream;{c.schema}"
    with pytest.raises(ValueError):
        encoding_string("gatewayd.bogus.v1")


def test_decode_accepts_zenoh_types():
    zenoh = pytest.importorskip("zenoh")
    b = samples()["gatewayd.wrench.v1"]
    enc = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("gatewayd.wrench.v1")
    same(decode(enc, zenoh.ZBytes(b)), decode(encoding_string("wrench"), b))
    j = encode_json({"t": 1.0, "state": "ok"})
    assert decode(zenoh.Encoding.APPLICATION_JSON, zenoh.ZBytes(j)) == {"t": 1.0, "state": "ok"}


# --------------------------------------------------------------------------------------------
# fuzz: decode never raises anything but DecodeError
# --------------------------------------------------------------------------------------------

def _decode_or_error(enc, data):
    try:
        out = decode(enc, data)
    except DecodeError:
        return
    assert isinstance(out, dict)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(schema=st.sampled_from(codec.SCHEMAS), data=st.binary(max_size=600))
def test_fuzz_random_bytes(schema, data):
    _decode_or_error(encoding_string(schema), data)
    _decode_or_error(encoding_string(schema), b"\x01" + data)     # past the version check


@settings(max_examples=300, deadline=None)
@given(schema=st.sampled_from(codec.SCHEMAS), pos=st.integers(0, 10_000),
       val=st.integers(0, 255), cut=st.integers(-8, 8))
def test_fuzz_mutated_valid_payloads(schema, pos, val, cut):
    good = bytearray(samples()[schema])
    good[pos % len(good)] = val
    data = bytes(good[:len(good) + cut]) if cut < 0 else bytes(good) + bytes(cut)
    _decode_or_error(encoding_string(schema), data)


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=300))
def test_fuzz_json_and_cdr(data):
    _decode_or_error("application/json", data)
    try:
        codec.decode_wrench_stamped_cdr(data)
    except DecodeError:
        pass


@settings(max_examples=100, deadline=None)
@given(n=st.integers(0, 64), seq=st.integers(0, 2**40), t=st.floats(0, 4e9),
       valid=st.booleans(), data=st.data())
def test_fuzz_joints_round_trip(n, seq, t, valid, data):
    fl = st.floats(allow_nan=True, allow_infinity=True, width=64)
    vals = [data.draw(st.lists(fl, min_size=n, max_size=n)) for _ in range(4)]
    c = JointsCodec(n, names=[f"j{i}" for i in range(n)])
    kw = dict(seq=seq, t=t, q=vals[0], dq=vals[1], tau=vals[2], current=vals[3], valid=valid)
    b, j, db, dj = both(c, **kw)
    strict_json(j)
    # infinities are null in JSON: map them before comparing
    for k in ("q", "dq", "tau", "current"):
        db[k] = [x if math.isfinite(x) else None for x in db[k]]
    assert_binary_matches_json(db, dj, ("names",))
    assert db["seq"] == seq % 2**32


@settings(max_examples=300, deadline=None)
@given(t=st.floats(-4e9, 4e9) | st.floats(0, 2.0) | st.integers(0, 2**32).map(float))
def test_time_to_ns_is_exact_and_round_trips(t):
    c = ContactCodec()
    b = c.binary(seq=0, t=t, p_contact=0.0, contact=False, threshold=0.5)
    assert struct.unpack_from("<q", b, 8)[0] == ns_of(t)
    tb = decode(c.encoding, b)["t"]
    tj = strict_json(c.json(seq=0, t=t, p_contact=0.0, contact=False, threshold=0.5))["t"]
    assert tb == tj
    if abs(t) >= 2**23:        # float spacing > 1 ns (every epoch time): exact round trip
        assert tb == t
    else:                      # ns rounding, then the float nearest to ns / 1e9 (half an ulp)
        assert abs(tb - t) <= 0.5e-9 + math.ulp(t) / 2 + 1e-15


# --------------------------------------------------------------------------------------------
# JSON helper and dependency-free decoding
# --------------------------------------------------------------------------------------------

def test_encode_json_strict_compact_numpy():
    raw = encode_json({"a": NAN, "b": [1.0, float("inf"), -float("inf")], "c": np.float32(0.5),
                       "d": np.arange(3), "e": np.bool_(True), "f": {"g": np.array([NAN, 1.0])},
                       "h": "µ"})
    obj = strict_json(raw)
    assert obj == {"a": None, "b": [1.0, None, None], "c": 0.5, "d": [0, 1, 2], "e": True,
                   "f": {"g": [None, 1.0]}, "h": "µ"}
    assert b" " not in raw
    assert encode_json({"x": 1}) == b'{"x":1}'


def test_decoder_needs_no_numpy():
    """codec.py loaded on its own, with numpy made unimportable, still encodes lists and decodes."""
    path = Path(codec.__file__)
    prog = f"""
import importlib.util, sys
sys.modules['numpy'] = None
spec = importlib.util.spec_from_file_location('codec_standalone', {str(path)!r})
m = importlib.util.module_from_spec(spec); spec.loader.exec_module(m)
w = m.WrenchCodec()
b = w.binary(seq=1, t=1.0, force=[1, 2, 3], cov=[[1, 0, 0], [0, 1, 0], [0, 0, 1]])
d = m.decode(w.encoding, b)
assert d['force'] == [1.0, 2.0, 3.0] and d['torque'] is None, d
print('ok')
"""
    r = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


# --------------------------------------------------------------------------------------------
# ROS 2 mirror
# --------------------------------------------------------------------------------------------

def test_wrench_stamped_cdr_layout():
    t = 1_700_000_000.25
    b = codec.wrench_stamped_cdr(t, "tool0", [1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert len(b) == 76
    assert b[:4] == b"\x00\x01\x00\x00"
    body = b[4:]
    assert struct.unpack_from("<iI", body, 0) == (1_700_000_000, 250_000_000)
    assert struct.unpack_from("<I", body, 8) == (6,)
    assert body[12:18] == b"tool0\x00" and body[18:24] == b"\x00" * 6
    assert struct.unpack_from("<6d", body, 24) == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    d = codec.decode_wrench_stamped_cdr(b)
    assert d == {"t": t, "frame": "tool0", "force": [1.0, 2.0, 3.0],
                 "torque": [4.0, 5.0, 6.0]}
    # other frame lengths: the doubles always start 8-aligned after the header
    for frame in ("", "a", "base_link", "tool0_1", "x" * 20):
        b = codec.wrench_stamped_cdr(t, frame, np.ones(3), None)
        strlen = len(frame) + 1
        off = 12 + strlen + (-(12 + strlen)) % 8
        assert len(b) == 4 + off + 48 and off % 8 == 0
        d = codec.decode_wrench_stamped_cdr(b)
        assert d["frame"] == frame and all(math.isnan(x) for x in d["torque"])
    with pytest.raises(ValueError):
        codec.wrench_stamped_cdr(t, "a\x00b", [0, 0, 0], [0, 0, 0])
    with pytest.raises(DecodeError):
        codec.decode_wrench_stamped_cdr(codec.wrench_stamped_cdr(t, "tool0", [0] * 3, [0] * 3)[:-1])


def test_rmw_zenoh_attachment_and_key():
    gid = bytes(range(16))
    a = codec.rmw_zenoh_attachment(77, 1.5, gid)
    assert len(a) == 33
    assert struct.unpack_from("<qqB", a) == (77, 1_500_000_000, 16) and a[17:] == gid
    assert codec.decode_rmw_zenoh_attachment(a) == {"seq": 77, "t": 1.5, "gid": gid}
    with pytest.raises(ValueError):
        codec.rmw_zenoh_attachment(1, 1.0, b"short")
    assert codec.rmw_zenoh_key(0, "/robot1/wrench/", codec.WRENCH_STAMPED_TYPE_HASH) == (
        "0/robot1/wrench/geometry_msgs::msg::dds_::WrenchStamped_/"
        "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77")
    assert codec.rmw_zenoh_key(3, "w", codec.TYPE_HASH_NOT_SUPPORTED) == (
        "3/w/geometry_msgs::msg::dds_::WrenchStamped_/TypeHashNotSupported")
    with pytest.raises(ValueError):
        codec.rmw_zenoh_key(0, "/")


def _typestore():
    pytest.importorskip("rosbags")
    from rosbags.typesys import Stores, get_typestore
    for name in ("ROS2_JAZZY", "ROS2_HUMBLE", "LATEST"):
        store = getattr(Stores, name, None)
        if store is not None:
            return get_typestore(store)
    pytest.skip("rosbags has no ROS 2 type store")


def test_wrench_stamped_cdr_against_rosbags():
    ts = _typestore()
    t = 1_700_000_123.000000456
    b = codec.wrench_stamped_cdr(t, "tool0", [1.0, -2.0, 3.25], [0.5, -0.125, 7.0])
    msg = ts.deserialize_cdr(b, "geometry_msgs/msg/WrenchStamped")
    ns = ns_of(t)
    assert msg.header.stamp.sec == ns // 10**9 and msg.header.stamp.nanosec == ns % 10**9
    assert msg.header.frame_id == "tool0"
    assert (msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z) == (1.0, -2.0, 3.25)
    assert (msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z) == (0.5, -0.125, 7.0)
    # byte-identical to rosbags' own serializer
    assert bytes(ts.serialize_cdr(msg, "geometry_msgs/msg/WrenchStamped")) == b
    hash_rihs01 = getattr(ts, "hash_rihs01", None)
    if hash_rihs01 is not None:
        assert hash_rihs01("geometry_msgs/msg/WrenchStamped") == codec.WRENCH_STAMPED_TYPE_HASH


def test_provenance_attachment_round_trip():
    import zenoh
    from gatewayd.codec import provenance_attachment, provenance_of, zid_hex
    s = zenoh.open(zenoh.Config())
    try:
        zid = s.zid()
        att = provenance_attachment(bytes(zid))
        assert len(att) == 20 and provenance_of(att) == str(zid) == zid_hex(bytes(zid))
    finally:
        s.close()
    assert provenance_of(None) is None and provenance_of(b"gwd1" + bytes(15)) is None
    assert provenance_of(b"xxxx" + bytes(16)) is None
    with pytest.raises(ValueError):
        provenance_attachment(b"")
    with pytest.raises(ValueError):
        provenance_attachment(bytes(17))


@pytest.mark.parametrize("zid_config", ["12ab", "1" + "0" * 29, "f" * 32])
def test_provenance_attachment_of_ids_shorter_than_16_bytes(zid_config):
    """``bytes(session.zid())`` leaves the id's high zero bytes off: a random id is 15 bytes once
    in 256 (a daemon failed to start on one), a configured ``id`` may be 2. The attachment is
    still 20 bytes and names the id as ``str(session.zid())`` does."""
    import zenoh
    from gatewayd.codec import provenance_attachment, provenance_of
    c = zenoh.Config()
    c.insert_json5("id", json.dumps(zid_config))
    s = zenoh.open(c)
    try:
        zid = s.zid()
        assert len(bytes(zid)) == (len(zid_config) + 1) // 2
        att = provenance_attachment(bytes(zid))
        assert len(att) == 20 and provenance_of(att) == str(zid) == zid_config
    finally:
        s.close()
