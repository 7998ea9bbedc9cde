"""Every payload wire format of gatewayd, in one place.

Streams (SPEC §4, byte-by-byte layouts in ``docs/topics.md``):

==============  =========================  ==========================================
stream          binary schema              codec
==============  =========================  ==========================================
wrench          ``gatewayd.wrench.v1``     :class:`WrenchCodec`
joints          ``gatewayd.joints.v1``     :class:`JointsCodec`
pressures       ``gatewayd.pressures.v1``  :class:`PressuresCodec`
fbg/peaks       ``gatewayd.peaks.v1``      :class:`PeaksCodec`
fbg/shape       ``gatewayd.shape.v1``      :class:`ShapeCodec`
contact         ``gatewayd.contact.v1``    :class:`ContactCodec`
health, meta    JSON only                  :func:`encode_json`
==============  =========================  ==========================================

The Zenoh encoding of a binary sample is ``application/octet-stream;<schema>``, of a JSON
sample ``application/json`` (:func:`encoding_string`). :func:`decode` turns any sample back into
a dict whose field names are those of the JSON form.

Rules shared by every binary layout: little-endian; byte 0 is the layout version (1); byte 1 is
a flag byte whose bit 0 is ``valid``; ``seq`` is a u32 that wraps at 2**32 (the JSON form carries
the same wrapped value); the source time is an i64 of nanoseconds since the Unix epoch (the
float ``t`` rounded to the nanosecond; the JSON ``t`` is that same integer divided by 10**9, so
both encodings carry the identical timestamp, and for epoch times it is exactly the ``t`` that
was passed in); NaN means "not available" in binary and becomes ``null`` in JSON,
which is always strict (no NaN/Infinity tokens).

Decoding is pure Python (``struct`` and ``json`` only): a consumer needs nothing but this
module. Encoders accept numpy arrays or plain sequences; they never import numpy themselves.
Binary encoders use precompiled :class:`struct.Struct` objects and ``Struct.pack`` (one
allocation straight into the returned ``bytes``; measured faster than ``pack_into`` into a
preallocated ``bytearray`` followed by the ``bytes()`` copy, and safe to share between threads).
"""
from __future__ import annotations

import json
import math
import os
import struct
from functools import lru_cache
from operator import itemgetter
from typing import Any, Callable, Iterable, Sequence

try:                   # compiled encoders of the cycle-rate streams (gatewayd/_codec.c)
    from ._codec import contact_v1 as _contact_v1, joints_v1 as _joints_v1, wrench_v1 as _wrench_v1
except ImportError:    # not built: the Python encoders below (the reference) do all the work
    _contact_v1 = _joints_v1 = _wrench_v1 = None
# gatewayd.compiled.PURE_PYTHON, read here itself: codec.py must also load as a file of its own,
# outside the package (a consumer's decoder; test_decoder_needs_no_numpy)
if os.environ.get("GATEWAYD_PURE_PYTHON", "").strip() not in ("", "0"):
    _contact_v1 = _joints_v1 = _wrench_v1 = None

try:
    from .errors import DecodeError
except ImportError:      # codec.py loaded on its own, as a dependency-free decoder (one file)
    class DecodeError(ValueError):  # type: ignore[no-redef]
        """A payload that is not a well-formed sample of the encoding it claims."""

__all__ = [
    "VERSION", "SCHEMAS", "JSON_ENCODING", "BINARY_MIME", "ON_ROBOT", "BY_ROBOT", "MAX_JOINTS",
    "DecodeError",
    "WrenchCodec", "JointsCodec", "PressuresCodec", "PeaksCodec", "ShapeCodec", "ContactCodec",
    "encode_json", "encoding_string", "decode", "DECODERS",
    "decode_wrench", "decode_joints", "decode_pressures", "decode_peaks", "decode_shape",
    "decode_contact",
    "WRENCH_STAMPED_TYPE_HASH", "TYPE_HASH_NOT_SUPPORTED", "WRENCH_STAMPED_DDS_TYPE",
    "wrench_stamped_cdr", "decode_wrench_stamped_cdr", "rmw_zenoh_attachment",
    "PROVENANCE_MAGIC", "provenance_attachment", "provenance_of", "zid_hex",
    "decode_rmw_zenoh_attachment", "rmw_zenoh_key",
    "JOINT_STATE_TYPE_HASH", "JOINT_STATE_DDS_TYPE", "JointStateCdr", "decode_joint_state_cdr",
]

VERSION = 1
JSON_ENCODING = "application/json"
BINARY_MIME = "application/octet-stream"
ON_ROBOT = "on_robot"
BY_ROBOT = "by_robot"
MAX_JOINTS = 64          # the joints valid_mask is a u64

SCHEMAS: tuple[str, ...] = (
    "gatewayd.wrench.v1",
    "gatewayd.joints.v1",
    "gatewayd.pressures.v1",
    "gatewayd.peaks.v1",
    "gatewayd.shape.v1",
    "gatewayd.contact.v1",
)

# flag bits
F_VALID = 0x01
F_HAS_TORQUE = 0x02      # wrench
F_CONTACT = 0x04         # wrench
F_BY_ROBOT = 0x08        # wrench
F_CONTACT_CONTACT = 0x02  # contact.v1: bit1 contact

_NAN = float("nan")
_U32 = 0xFFFFFFFF
_NS = 1_000_000_000   # int: ns / _NS is a correctly rounded int/int division
_JSON_KW = dict(separators=(",", ":"), ensure_ascii=False, allow_nan=False)


# --------------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------------

def _json_default(o: Any) -> Any:
    tolist = getattr(o, "tolist", None)          # numpy arrays and scalars
    if tolist is not None:
        return tolist()
    if isinstance(o, (bytes, bytearray, memoryview)):
        return bytes(o).hex()
    raise TypeError(f"object of type {type(o).__name__} is not JSON serializable")


def _sanitize(o: Any) -> Any:
    """Copy of ``o`` with every non-finite float replaced by None (strict JSON)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, (str, int)) or o is None:
        return o
    if isinstance(o, dict):
        return {k: _sanitize(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_sanitize(v) for v in o]
    tolist = getattr(o, "tolist", None)
    if tolist is not None:
        return _sanitize(tolist())
    return o


def encode_json(obj: Any) -> bytes:
    """Compact, strict JSON (UTF-8 bytes). NaN and ±Infinity become ``null``; numpy arrays
    and scalars are converted to lists and numbers. Used for every JSON stream, health and meta."""
    try:
        s = json.dumps(obj, default=_json_default, **_JSON_KW)
    except ValueError:                     # a non-finite float somewhere: slow path
        s = json.dumps(_sanitize(obj), default=_json_default, **_JSON_KW)
    return s.encode("utf-8")


# --------------------------------------------------------------------------------------------
# encoder helpers (sequences or numpy arrays -> lists of Python numbers)
# --------------------------------------------------------------------------------------------

def _vec(x: Any, n: int, name: str) -> list:
    tolist = getattr(x, "tolist", None)
    v = tolist() if tolist is not None else list(x)
    if type(v) is not list or len(v) != n:
        got = len(v) if type(v) is list else "a scalar"
        raise ValueError(f"{name}: expected {n} values, got {got}")
    return v


def _vec_or_nan(x: Any, n: int, name: str) -> list:
    return [_NAN] * n if x is None else _vec(x, n, name)


def _mat(x: Any, rows: int, cols: int, name: str) -> list:
    """Flat row-major list of a rows×cols matrix (nested sequences or a 2-D array)."""
    shape = getattr(x, "shape", None)
    if shape is not None and hasattr(x, "ravel"):
        if tuple(shape) != (rows, cols):
            raise ValueError(f"{name}: expected shape ({rows}, {cols}), got {tuple(shape)}")
        return x.ravel().tolist()
    rs = list(x)
    if len(rs) != rows:
        raise ValueError(f"{name}: expected {rows} rows, got {len(rs)}")
    out: list = []
    for r in rs:
        r = list(r)
        if len(r) != cols:
            raise ValueError(f"{name}: expected rows of {cols} values, got {len(r)}")
        out.extend(r)
    return out


def _rows(flat: Sequence, cols: int) -> list[list]:
    return [list(flat[i:i + cols]) for i in range(0, len(flat), cols)]


def _fl(v: Iterable) -> list[float]:
    """Python floats, so that JSON arrays always hold numbers with a decimal point."""
    return [float(x) for x in v]


def _frows(flat: Sequence, cols: int) -> list[list[float]]:
    return [_fl(flat[i:i + cols]) for i in range(0, len(flat), cols)]


def _t_ns(t: float) -> int:
    """Seconds (float) → integer ns, rounded. Whole and fractional seconds are converted apart
    (``t - floor(t)`` is exact), so the result is the float's exact value rounded to the
    nanosecond, and ``ns / 10**9`` (int/int division, correctly rounded) gives ``t`` back."""
    try:
        s = math.floor(t)
        return s * 1_000_000_000 + round((t - s) * 1e9)
    except (ValueError, OverflowError, TypeError) as e:
        raise ValueError(f"t: not a finite time in seconds: {t!r}") from e


def _pack(st: struct.Struct, schema: str, *values: Any) -> bytes:
    try:
        return st.pack(*values)
    except struct.error as e:
        raise ValueError(f"{schema}: cannot encode: {e}") from None


def _isnan(x: Any) -> bool:
    return x != x


# covariance index maps: upper triangle of 6×6 row by row (21 entries)
_UT6_IDX = [(i, j) for i in range(6) for j in range(i, 6)]
_UT6_FROM_FLAT36 = itemgetter(*[6 * i + j for i, j in _UT6_IDX])
_UTK = {ij: k for k, ij in enumerate(_UT6_IDX)}


def _ut_k(i: int, j: int) -> int:
    return _UTK[(i, j) if i <= j else (j, i)]


_FULL6_FROM_UT = itemgetter(*[_ut_k(i, j) for i in range(6) for j in range(6)])
_FULL3_FROM_UT = itemgetter(*[_ut_k(i, j) for i in range(3) for j in range(3)])
_UT3_FROM_FLAT9 = itemgetter(0, 1, 2, 4, 5, 8)   # (0,0) (0,1) (0,2) (1,1) (1,2) (2,2)


def _ut21_from_3x3(c9: Sequence) -> tuple:
    """3×3 force covariance embedded in the top-left block of the 6×6, all else 0."""
    a, b, c, d, e, f = _UT3_FROM_FLAT9(c9)
    return (a, b, c, 0.0, 0.0, 0.0,
            d, e, 0.0, 0.0, 0.0,
            f, 0.0, 0.0, 0.0,
            0.0, 0.0, 0.0,
            0.0, 0.0,
            0.0)


def _names(names: Iterable[str] | None, n: int, what: str) -> list[str] | None:
    if names is None:
        return None
    out = [str(s) for s in names]
    if len(out) != n:
        raise ValueError(f"{what}: expected {n} names, got {len(out)}")
    return out


def _need_names(names: list[str] | None, cls: str) -> list[str]:
    if names is None:
        raise ValueError(f"{cls}: names are required for the JSON encoding (pass names=...)")
    return names


def _check_count(n: int, what: str, hi: int = 0xFFFF) -> int:
    n = int(n)
    if not 0 <= n <= hi:
        raise ValueError(f"{what}: must be in 0..{hi}, got {n}")
    return n


class _Codec:
    stream: str = ""
    schema: str = ""

    @property
    def encoding(self) -> str:
        """Zenoh encoding string of the binary form."""
        return f"{BINARY_MIME};{self.schema}"

    json_encoding = JSON_ENCODING


# --------------------------------------------------------------------------------------------
# wrench.v1 (SPEC §4, exact)
# --------------------------------------------------------------------------------------------

_WRENCH = struct.Struct("<BBHIq6d21dd")
assert _WRENCH.size == 240


class WrenchCodec(_Codec):
    """``gatewayd.wrench.v1``: a Gaussian wrench estimate, 240 bytes.

    ``torque=None`` is a force-only estimate: flag has_torque = 0, torques NaN, ``cov`` must be
    3×3 and is stored in the top-left block of the 6×6 with every other entry 0 (decoders
    return the 3×3 block again). With a torque, ``cov`` is 6×6 (fx fy fz tx ty tz order). Only
    the upper triangle of ``cov`` is read; the matrix is taken to be symmetric.
    """

    stream = "wrench"
    schema = "gatewayd.wrench.v1"
    size = _WRENCH.size

    def __init__(self, estimator: str = "", frame: str = "", convention: str = ON_ROBOT):
        if convention not in (ON_ROBOT, BY_ROBOT):
            raise ValueError(f"convention must be {ON_ROBOT!r} or {BY_ROBOT!r}, got {convention!r}")
        self.estimator = str(estimator)
        self.frame = str(frame)
        self.convention = convention
        self._conv_flag = F_BY_ROBOT if convention == BY_ROBOT else 0

    def _prep(self, force, torque, cov):
        f = _vec(force, 3, "force")
        if torque is None:
            return f, None, _ut21_from_3x3(_mat(cov, 3, 3, "cov (force-only)"))
        return f, _vec(torque, 3, "torque"), _UT6_FROM_FLAT36(_mat(cov, 6, 6, "cov"))

    def binary(self, *, seq: int, t: float, force, torque=None, cov, p_contact: float = _NAN,
               contact: bool = False, valid: bool = True) -> bytes:
        if _wrench_v1 is not None:       # float64 arrays of the right shapes: packed in C
            b = _wrench_v1((F_VALID if valid else 0) | (F_CONTACT if contact else 0) | self._conv_flag
                           | (F_HAS_TORQUE if torque is not None else 0), seq, t, force, torque, cov,
                           p_contact)
            if b is not None:
                return b
        return self.binary_reference(seq=seq, t=t, force=force, torque=torque, cov=cov,
                                     p_contact=p_contact, contact=contact, valid=valid)

    def binary_reference(self, *, seq: int, t: float, force, torque=None, cov,
                         p_contact: float = _NAN, contact: bool = False, valid: bool = True) -> bytes:
        """:meth:`binary` in Python, for any input (the reference of the compiled encoder)."""
        f, tq, ut = self._prep(force, torque, cov)
        flags = ((F_VALID if valid else 0) | (F_CONTACT if contact else 0) | self._conv_flag
                 | (F_HAS_TORQUE if tq is not None else 0))
        if tq is None:
            tq = (_NAN, _NAN, _NAN)
        return _pack(_WRENCH, self.schema, VERSION, flags, 0, seq & _U32, _t_ns(t),
                     *f, *tq, *ut, p_contact)

    def json(self, *, seq: int, t: float, force, torque=None, cov, p_contact: float = _NAN,
             contact: bool = False, valid: bool = True) -> bytes:
        f, tq, ut = self._prep(force, torque, cov)
        full = _frows(_FULL6_FROM_UT(ut), 6) if tq is not None else _frows(_FULL3_FROM_UT(ut), 3)
        return encode_json({
            "t": _t_ns(t) / _NS, "seq": seq & _U32, "estimator": self.estimator,
            "frame": self.frame, "convention": self.convention, "force": _fl(f),
            "torque": None if tq is None else _fl(tq),
            "cov": full, "p_contact": float(p_contact), "contact": bool(contact),
            "valid": bool(valid)})


def decode_wrench(payload) -> dict:
    _check_len_exact(payload, _WRENCH.size, "gatewayd.wrench.v1")
    v = _WRENCH.unpack_from(payload)
    flags = v[1]
    has_torque = bool(flags & F_HAS_TORQUE)
    ut = v[11:32]
    if has_torque:
        torque = list(v[8:11])
        cov = _rows(_FULL6_FROM_UT(ut), 6)
    else:
        torque = None
        cov = _rows(_FULL3_FROM_UT(ut), 3)
    return {"t": v[4] / _NS, "seq": v[3],
            "convention": BY_ROBOT if flags & F_BY_ROBOT else ON_ROBOT,
            "force": list(v[5:8]), "torque": torque, "cov": cov, "p_contact": v[32],
            "contact": bool(flags & F_CONTACT), "valid": bool(flags & F_VALID)}


# --------------------------------------------------------------------------------------------
# common 16-byte header for the other streams: u8 version, u8 flags, u16 n, u32 seq, i64 t_ns
# --------------------------------------------------------------------------------------------

_HDR = struct.Struct("<BBHIq")
assert _HDR.size == 16


def _check_header(payload, minlen: int, schema: str) -> None:
    n = len(payload)
    if n < minlen:
        raise DecodeError(f"{schema}: payload is {n} bytes, shorter than the {minlen}-byte header")
    if payload[0] != VERSION:
        raise DecodeError(f"{schema}: version {payload[0]}, this decoder reads version {VERSION}")


def _check_len_exact(payload, size: int, schema: str) -> None:
    _check_header(payload, min(size, 16), schema)
    if len(payload) != size:
        raise DecodeError(f"{schema}: payload is {len(payload)} bytes, expected {size}")


@lru_cache(maxsize=256)
def _f64s(n: int) -> struct.Struct:
    return struct.Struct(f"<{n}d")


# --------------------------------------------------------------------------------------------
# joints.v1
# --------------------------------------------------------------------------------------------

_JHDR = struct.Struct("<BBHIqQ")
assert _JHDR.size == 24


class JointsCodec(_Codec):
    """``gatewayd.joints.v1``: q (rad), dq (rad/s), tau (N·m), current (A) of n ≤ 64 joints,
    24 + 32·n bytes. ``tau``/``current`` may be None (all NaN: not measured).
    ``valid_mask`` bit i = joint i's inputs are fresh; default all n bits if ``valid`` else 0."""

    stream = "joints"
    schema = "gatewayd.joints.v1"

    def __init__(self, n: int, names: Iterable[str] | None = None):
        self.n = _check_count(n, "JointsCodec n", MAX_JOINTS)
        self.names = _names(names, self.n, "JointsCodec")
        self.size = _JHDR.size + 32 * self.n
        self._st = struct.Struct(f"<BBHIqQ{4 * self.n}d")
        self._all = (1 << self.n) - 1

    def _mask(self, valid, valid_mask) -> int:
        if valid_mask is None:
            return self._all if valid else 0
        m = int(valid_mask)
        if m < 0 or m & ~self._all:
            raise ValueError(f"valid_mask {m:#x} has bits outside the {self.n} joints")
        return m

    def binary(self, *, seq: int, t: float, q, dq, tau=None, current=None, valid: bool = True,
               valid_mask: int | None = None) -> bytes:
        if _joints_v1 is not None:       # float64 arrays of n values: packed in C
            b = _joints_v1(F_VALID if valid else 0, self.n, seq, t, self._mask(valid, valid_mask),
                           q, dq, tau, current)
            if b is not None:
                return b
        return self.binary_reference(seq=seq, t=t, q=q, dq=dq, tau=tau, current=current,
                                     valid=valid, valid_mask=valid_mask)

    def binary_reference(self, *, seq: int, t: float, q, dq, tau=None, current=None,
                         valid: bool = True, valid_mask: int | None = None) -> bytes:
        """:meth:`binary` in Python, for any input (the reference of the compiled encoder)."""
        n = self.n
        return _pack(self._st, self.schema, VERSION, F_VALID if valid else 0, n, seq & _U32,
                     _t_ns(t), self._mask(valid, valid_mask), *_vec(q, n, "q"),
                     *_vec(dq, n, "dq"), *_vec_or_nan(tau, n, "tau"),
                     *_vec_or_nan(current, n, "current"))

    def json(self, *, seq: int, t: float, q, dq, tau=None, current=None, valid: bool = True,
             valid_mask: int | None = None) -> bytes:
        n = self.n
        return encode_json({
            "t": _t_ns(t) / _NS, "seq": seq & _U32,
            "names": _need_names(self.names, "JointsCodec"),
            "q": _fl(_vec(q, n, "q")), "dq": _fl(_vec(dq, n, "dq")),
            "tau": _fl(_vec_or_nan(tau, n, "tau")),
            "current": _fl(_vec_or_nan(current, n, "current")), "valid": bool(valid),
            "valid_mask": self._mask(valid, valid_mask)})


def decode_joints(payload) -> dict:
    schema = "gatewayd.joints.v1"
    _check_header(payload, _JHDR.size, schema)
    _, flags, n, seq, tns, mask = _JHDR.unpack_from(payload)
    if n > MAX_JOINTS:
        raise DecodeError(f"{schema}: n = {n} joints, at most {MAX_JOINTS}")
    size = _JHDR.size + 32 * n
    if len(payload) != size:
        raise DecodeError(f"{schema}: payload is {len(payload)} bytes, expected {size} for n = {n}")
    v = _f64s(4 * n).unpack_from(payload, _JHDR.size)
    return {"t": tns / _NS, "seq": seq, "q": list(v[0:n]), "dq": list(v[n:2 * n]),
            "tau": list(v[2 * n:3 * n]), "current": list(v[3 * n:4 * n]),
            "valid": bool(flags & F_VALID), "valid_mask": mask}


# --------------------------------------------------------------------------------------------
# pressures.v1
# --------------------------------------------------------------------------------------------

class PressuresCodec(_Codec):
    """``gatewayd.pressures.v1``: n chamber pressures in Pa, 16 + 8·n bytes."""

    stream = "pressures"
    schema = "gatewayd.pressures.v1"

    def __init__(self, n: int, names: Iterable[str] | None = None):
        self.n = _check_count(n, "PressuresCodec n")
        self.names = _names(names, self.n, "PressuresCodec")
        self.size = _HDR.size + 8 * self.n
        self._st = struct.Struct(f"<BBHIq{self.n}d")

    def binary(self, *, seq: int, t: float, p, valid: bool = True) -> bytes:
        return _pack(self._st, self.schema, VERSION, F_VALID if valid else 0, self.n, seq & _U32,
                     _t_ns(t), *_vec(p, self.n, "p"))

    def json(self, *, seq: int, t: float, p, valid: bool = True) -> bytes:
        return encode_json({
            "t": _t_ns(t) / _NS, "seq": seq & _U32,
            "names": _need_names(self.names, "PressuresCodec"), "p": _fl(_vec(p, self.n, "p")),
            "valid": bool(valid)})


def decode_pressures(payload) -> dict:
    schema = "gatewayd.pressures.v1"
    _check_header(payload, _HDR.size, schema)
    _, flags, n, seq, tns = _HDR.unpack_from(payload)
    size = _HDR.size + 8 * n
    if len(payload) != size:
        raise DecodeError(f"{schema}: payload is {len(payload)} bytes, expected {size} for n = {n}")
    return {"t": tns / _NS, "seq": seq, "p": list(_f64s(n).unpack_from(payload, _HDR.size)),
            "valid": bool(flags & F_VALID)}


# --------------------------------------------------------------------------------------------
# peaks.v1
# --------------------------------------------------------------------------------------------

_PHDR = struct.Struct("<BBHIqQ")


def _peaks_pad(nch: int) -> int:
    return (-2 * nch) % 8          # pad the u16 counts so the f64 peaks start 8-byte aligned


@lru_cache(maxsize=128)
def _peaks_struct(nch: int, total: int) -> struct.Struct:
    return struct.Struct(f"<BBHIqQ{nch}H{_peaks_pad(nch)}x{total}d")


class PeaksCodec(_Codec):
    """``gatewayd.peaks.v1``: FBG interrogator peak wavelengths (nm) per channel; the number of
    peaks may change from scan to scan. 24 + 2·n_ch + pad + 8·Σcounts bytes."""

    stream = "peaks"
    schema = "gatewayd.peaks.v1"

    def _prep(self, serial, peaks):
        serial = int(serial)
        if not 0 <= serial <= 0xFFFFFFFFFFFFFFFF:
            raise ValueError(f"serial must fit a u64, got {serial}")
        chans = []
        for i, ch in enumerate(peaks):
            tolist = getattr(ch, "tolist", None)
            c = tolist() if tolist is not None else list(ch)
            if type(c) is not list:
                raise ValueError(f"peaks[{i}]: expected a sequence of wavelengths")
            if len(c) > 0xFFFF:
                raise ValueError(f"peaks[{i}]: {len(c)} peaks, at most 65535")
            chans.append(c)
        _check_count(len(chans), "number of channels")
        return serial, chans

    def binary(self, *, seq: int, t: float, serial: int, peaks, valid: bool = True) -> bytes:
        serial, chans = self._prep(serial, peaks)
        counts = [len(c) for c in chans]
        flat = [x for c in chans for x in c]
        st = _peaks_struct(len(chans), len(flat))
        return _pack(st, self.schema, VERSION, F_VALID if valid else 0, len(chans), seq & _U32,
                     _t_ns(t), serial, *counts, *flat)

    def json(self, *, seq: int, t: float, serial: int, peaks, valid: bool = True) -> bytes:
        serial, chans = self._prep(serial, peaks)
        return encode_json({"t": _t_ns(t) / _NS, "seq": seq & _U32, "serial": serial,
                            "peaks": [_fl(c) for c in chans], "valid": bool(valid)})


def decode_peaks(payload) -> dict:
    schema = "gatewayd.peaks.v1"
    _check_header(payload, _PHDR.size, schema)
    _, flags, nch, seq, tns, serial = _PHDR.unpack_from(payload)
    off = _PHDR.size + 2 * nch + _peaks_pad(nch)
    if len(payload) < off:
        raise DecodeError(f"{schema}: payload is {len(payload)} bytes, too short for the "
                          f"{nch} channel counts ({off} bytes)")
    counts = struct.unpack_from(f"<{nch}H", payload, _PHDR.size)
    total = sum(counts)
    size = off + 8 * total
    if len(payload) != size:
        raise DecodeError(f"{schema}: payload is {len(payload)} bytes, expected {size} for "
                          f"{nch} channels with {total} peaks")
    v = _f64s(total).unpack_from(payload, off)
    peaks, i = [], 0
    for c in counts:
        peaks.append(list(v[i:i + c]))
        i += c
    return {"t": tns / _NS, "seq": seq, "serial": serial, "peaks": peaks,
            "valid": bool(flags & F_VALID)}


# --------------------------------------------------------------------------------------------
# shape.v1
# --------------------------------------------------------------------------------------------

class ShapeCodec(_Codec):
    """``gatewayd.shape.v1``: n shape samples: arc length s (m), points (m, n×3), curvature
    kappa (1/m, n×2), 16 + 48·n bytes."""

    stream = "shape"
    schema = "gatewayd.shape.v1"

    def __init__(self, n: int):
        self.n = _check_count(n, "ShapeCodec n")
        self.size = _HDR.size + 48 * self.n
        self._st = struct.Struct(f"<BBHIq{6 * self.n}d")

    def _prep(self, s, points, kappa):
        n = self.n
        return _vec(s, n, "s"), _mat(points, n, 3, "points"), _mat(kappa, n, 2, "kappa")

    def binary(self, *, seq: int, t: float, s, points, kappa, valid: bool = True) -> bytes:
        sv, pv, kv = self._prep(s, points, kappa)
        return _pack(self._st, self.schema, VERSION, F_VALID if valid else 0, self.n,
                     seq & _U32, _t_ns(t), *sv, *pv, *kv)

    def json(self, *, seq: int, t: float, s, points, kappa, valid: bool = True) -> bytes:
        sv, pv, kv = self._prep(s, points, kappa)
        return encode_json({"t": _t_ns(t) / _NS, "seq": seq & _U32, "s": _fl(sv),
                            "points": _frows(pv, 3), "kappa": _frows(kv, 2),
                            "valid": bool(valid)})


def decode_shape(payload) -> dict:
    schema = "gatewayd.shape.v1"
    _check_header(payload, _HDR.size, schema)
    _, flags, n, seq, tns = _HDR.unpack_from(payload)
    size = _HDR.size + 48 * n
    if len(payload) != size:
        raise DecodeError(f"{schema}: payload is {len(payload)} bytes, expected {size} for n = {n}")
    v = _f64s(6 * n).unpack_from(payload, _HDR.size)
    return {"t": tns / _NS, "seq": seq, "s": list(v[0:n]), "points": _rows(v[n:4 * n], 3),
            "kappa": _rows(v[4 * n:6 * n], 2), "valid": bool(flags & F_VALID)}


# --------------------------------------------------------------------------------------------
# contact.v1
# --------------------------------------------------------------------------------------------

_CONTACT = struct.Struct("<BBHIqdd3d")
assert _CONTACT.size == 56


class ContactCodec(_Codec):
    """``gatewayd.contact.v1``: contact probability, decision, threshold and (optional) the unit
    force direction the probability refers to (NaN×3 in binary, ``null`` in JSON when none),
    56 bytes."""

    stream = "contact"
    schema = "gatewayd.contact.v1"
    size = _CONTACT.size

    def __init__(self, estimator: str = ""):
        self.estimator = str(estimator)

    def binary(self, *, seq: int, t: float, p_contact: float, contact: bool, threshold: float,
               direction=None, valid: bool = True) -> bytes:
        if _contact_v1 is not None:      # a float64 direction (or None): packed in C
            b = _contact_v1((F_VALID if valid else 0) | (F_CONTACT_CONTACT if contact else 0), seq, t,
                            p_contact, threshold, direction)
            if b is not None:
                return b
        return self.binary_reference(seq=seq, t=t, p_contact=p_contact, contact=contact,
                                     threshold=threshold, direction=direction, valid=valid)

    def binary_reference(self, *, seq: int, t: float, p_contact: float, contact: bool,
                         threshold: float, direction=None, valid: bool = True) -> bytes:
        """:meth:`binary` in Python, for any input (the reference of the compiled encoder)."""
        d = (_NAN, _NAN, _NAN) if direction is None else _vec(direction, 3, "direction")
        flags = (F_VALID if valid else 0) | (F_CONTACT_CONTACT if contact else 0)
        return _pack(_CONTACT, self.schema, VERSION, flags, 0, seq & _U32, _t_ns(t),
                     p_contact, threshold, *d)

    def json(self, *, seq: int, t: float, p_contact: float, contact: bool, threshold: float,
             direction=None, valid: bool = True) -> bytes:
        d = None if direction is None else _fl(_vec(direction, 3, "direction"))
        if d is not None and all(map(_isnan, d)):
            d = None
        return encode_json({"t": _t_ns(t) / _NS, "seq": seq & _U32, "estimator": self.estimator,
                            "p_contact": float(p_contact), "contact": bool(contact),
                            "threshold": float(threshold), "direction": d, "valid": bool(valid)})


def decode_contact(payload) -> dict:
    _check_len_exact(payload, _CONTACT.size, "gatewayd.contact.v1")
    _, flags, _, seq, tns, p, thr, dx, dy, dz = _CONTACT.unpack_from(payload)
    d = None if (dx != dx and dy != dy and dz != dz) else [dx, dy, dz]
    return {"t": tns / _NS, "seq": seq, "p_contact": p, "contact": bool(flags & F_CONTACT_CONTACT),
            "threshold": thr, "direction": d, "valid": bool(flags & F_VALID)}


# --------------------------------------------------------------------------------------------
# dispatch
# --------------------------------------------------------------------------------------------

DECODERS: dict[str, Callable[[Any], dict]] = {
    "gatewayd.wrench.v1": decode_wrench,
    "gatewayd.joints.v1": decode_joints,
    "gatewayd.pressures.v1": decode_pressures,
    "gatewayd.peaks.v1": decode_peaks,
    "gatewayd.shape.v1": decode_shape,
    "gatewayd.contact.v1": decode_contact,
}


def encoding_string(schema_or_json: str) -> str:
    """Zenoh encoding string: ``"json"`` → ``application/json``; a schema (``gatewayd.wrench.v1``,
    ``wrench.v1`` or ``wrench``) → ``application/octet-stream;gatewayd.wrench.v1``."""
    s = str(schema_or_json).strip()
    if s.lower() in ("json", JSON_ENCODING):
        return JSON_ENCODING
    if s.startswith(BINARY_MIME + ";"):
        s = s[len(BINARY_MIME) + 1:]
    if not s.startswith("gatewayd."):
        s = "gatewayd." + s
    if not s.endswith(".v1") and s.count(".") == 1:
        s += ".v1"
    if s not in DECODERS:
        raise ValueError(
            f"unknown schema {schema_or_json!r}; known: {', '.join(SCHEMAS)} or 'json'")
    return f"{BINARY_MIME};{s}"


def _as_buffer(payload) -> bytes | bytearray | memoryview:
    if isinstance(payload, (bytes, bytearray)):
        return payload
    if isinstance(payload, memoryview):
        return payload.cast("B") if payload.format != "B" or payload.ndim != 1 else payload
    to_bytes = getattr(payload, "to_bytes", None)       # zenoh.ZBytes
    if to_bytes is not None:
        return to_bytes()
    try:
        return bytes(payload)
    except TypeError as e:
        raise DecodeError(f"payload of type {type(payload).__name__} is not bytes") from e


def decode(encoding, payload) -> dict:
    """Decode a sample: ``decode(sample.encoding, sample.payload)``.

    ``application/json`` (any schema suffix) → the JSON object; ``application/octet-stream;
    gatewayd.X.v1`` → the X decoder, returning the same field names as the JSON form (minus
    names/estimator/frame, which binary samples do not carry), times as float seconds, NaN
    where JSON has null. Anything else, or a malformed payload, raises :class:`DecodeError`.
    """
    enc = str(encoding).strip()
    mime, _, schema = enc.partition(";")
    mime = mime.strip().lower()
    schema = schema.strip()
    buf = _as_buffer(payload)
    if mime == JSON_ENCODING:
        try:
            obj = json.loads(bytes(buf))
        except (ValueError, UnicodeDecodeError, RecursionError) as e:
            raise DecodeError(f"{enc}: invalid JSON: {e}") from None
        if not isinstance(obj, dict):
            raise DecodeError(f"{enc}: expected a JSON object, got {type(obj).__name__}")
        return obj
    if not schema and mime in DECODERS:       # a bare schema name
        schema, mime = mime, BINARY_MIME
    if mime != BINARY_MIME or schema not in DECODERS:
        raise DecodeError(f"unknown encoding {enc!r}; expected {JSON_ENCODING} or "
                          f"{BINARY_MIME};<one of {', '.join(SCHEMAS)}>")
    return DECODERS[schema](buf)


# --------------------------------------------------------------------------------------------
# ROS 2 mirror: geometry_msgs/msg/WrenchStamped over rmw_zenoh
# --------------------------------------------------------------------------------------------

WRENCH_STAMPED_TYPE_HASH = (
    "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77")
TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"        # what Humble's rmw_zenoh puts instead
WRENCH_STAMPED_DDS_TYPE = "geometry_msgs::msg::dds_::WrenchStamped_"
_CDR_LE = b"\x00\x01\x00\x00"
_ATTACH = struct.Struct("<qqB16s")
assert _ATTACH.size == 33


@lru_cache(maxsize=64)
def _cdr_struct(frame_id: str) -> tuple[struct.Struct, bytes]:
    fb = frame_id.encode("utf-8")
    if b"\x00" in fb:
        raise ValueError("frame_id must not contain NUL")
    fb += b"\x00"
    pad = (-(12 + len(fb))) % 8          # CDR alignment counts from the end of the 4-byte header
    return struct.Struct(f"<4siII{len(fb)}s{pad}x6d"), fb


def wrench_stamped_cdr(t: float, frame_id: str, force, torque) -> bytes:
    """``geometry_msgs/msg/WrenchStamped`` as little-endian CDR with its encapsulation header
    (76 bytes for frame_id "tool0"). ``torque=None`` (force-only estimate) is sent as NaN×3."""
    st, fb = _cdr_struct(str(frame_id))
    sec, nsec = divmod(_t_ns(t), 1_000_000_000)
    if not -2**31 <= sec < 2**31:
        raise ValueError(f"t = {t!r} does not fit builtin_interfaces/Time (int32 seconds)")
    tq = (_NAN, _NAN, _NAN) if torque is None else _vec(torque, 3, "torque")
    return _pack(st, "WrenchStamped", _CDR_LE, sec, nsec, len(fb), fb, *_vec(force, 3, "force"),
                 *tq)


def decode_wrench_stamped_cdr(payload) -> dict:
    """Inverse of :func:`wrench_stamped_cdr`: ``{"t", "frame", "force", "torque"}``."""
    b = _as_buffer(payload)
    what = "WrenchStamped CDR"
    if len(b) < 16:
        raise DecodeError(f"{what}: payload is {len(b)} bytes, shorter than 16")
    if bytes(b[0:2]) != b"\x00\x01":
        raise DecodeError(f"{what}: encapsulation {bytes(b[0:2]).hex()} is not CDR_LE (0001)")
    sec, nsec, slen = struct.unpack_from("<iII", b, 4)
    if slen < 1 or nsec >= 1_000_000_000:
        raise DecodeError(f"{what}: bad header (string length {slen}, nanosec {nsec})")
    end = 16 + slen
    off = 4 + 12 + slen + ((-(12 + slen)) % 8)
    if len(b) != off + 48:
        raise DecodeError(f"{what}: payload is {len(b)} bytes, expected {off + 48}")
    raw = bytes(b[16:end])
    if raw[-1:] != b"\x00":
        raise DecodeError(f"{what}: frame_id is not NUL-terminated")
    try:
        frame = raw[:-1].decode("utf-8")
    except UnicodeDecodeError as e:
        raise DecodeError(f"{what}: frame_id is not UTF-8: {e}") from None
    v = struct.unpack_from("<6d", b, off)
    return {"t": (sec * 1_000_000_000 + nsec) / _NS, "frame": frame, "force": list(v[0:3]),
            "torque": list(v[3:6])}


# sensor_msgs/msg/JointState (REP-2011 hash of its type description: test_ros2_hashes.py
# recomputes it from the .msg definitions)
JOINT_STATE_TYPE_HASH = (
    "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e")
JOINT_STATE_DDS_TYPE = "sensor_msgs::msg::dds_::JointState_"


def _cdr_string(s: str, at: int) -> tuple[bytes, int]:
    """A CDR string (u32 length with the NUL, bytes, NUL) starting at body offset ``at``,
    with the padding before its length; returns ``(bytes, offset after it)``."""
    b = str(s).encode("utf-8")
    if b"\x00" in b:
        raise ValueError(f"{s!r}: a CDR string must not contain NUL")
    pad = (-at) % 4
    out = b"\x00" * pad + struct.pack("<I", len(b) + 1) + b + b"\x00"
    return out, at + len(out)


class JointStateCdr:
    """``sensor_msgs/msg/JointState`` as little-endian CDR with its encapsulation header, for a
    fixed set of joint names: ``header`` (stamp, frame_id), ``name``, then ``position``,
    ``velocity``, ``effort`` (one f64 per joint each). Everything but the stamp and the
    values is laid out once here; :meth:`encode` is one ``Struct.pack``. Alignment counts from
    the end of the 4-byte header, as in :func:`wrench_stamped_cdr`."""

    def __init__(self, names: Iterable[str], frame_id: str = ""):
        self.names = [str(s) for s in names]
        self.n = n = len(self.names)
        # after the stamp (8 bytes): header.frame_id, then name (count and strings)
        mid, at = _cdr_string(frame_id, 8)
        pad = (-at) % 4
        mid += b"\x00" * pad + struct.pack("<I", n)
        at += pad + 4
        for s in self.names:
            b, at = _cdr_string(s, at)
            mid += b
        self._mid = mid
        fmt = ["<4siI", f"{len(mid)}s"]
        for _ in range(3):                            # position, velocity, effort
            pad = (-at) % 4
            fmt.append(f"{pad}xI")
            at += pad + 4
            if n:                                     # (no padding before an empty sequence)
                pad = (-at) % 8
                fmt.append(f"{pad}x{n}d")
                at += pad + 8 * n
        self._st = struct.Struct("".join(fmt))
        self.size = self._st.size
        assert self.size == 4 + at

    def encode(self, t: float, position, velocity, effort=None) -> bytes:
        """One JointState sample at ``t`` (s since epoch); ``effort=None`` is sent as NaN."""
        sec, nsec = divmod(_t_ns(t), 1_000_000_000)
        if not -2**31 <= sec < 2**31:
            raise ValueError(f"t = {t!r} does not fit builtin_interfaces/Time (int32 seconds)")
        n = self.n
        return _pack(self._st, "JointState", _CDR_LE, sec, nsec, self._mid,
                     n, *_vec(position, n, "position"), n, *_vec(velocity, n, "velocity"),
                     n, *_vec_or_nan(effort, n, "effort"))


def decode_joint_state_cdr(payload) -> dict:
    """Inverse of :meth:`JointStateCdr.encode`: ``{"t", "frame", "name", "position",
    "velocity", "effort"}`` (any JointState in little-endian CDR)."""
    b = bytes(_as_buffer(payload))
    what = "JointState CDR"
    if len(b) < 16 or b[0:2] != b"\x00\x01":
        raise DecodeError(f"{what}: not CDR_LE or shorter than 16 bytes")
    body = memoryview(b)[4:]
    at = 0

    def u32() -> int:
        nonlocal at
        at += (-at) % 4
        if at + 4 > len(body):
            raise DecodeError(f"{what}: truncated at body offset {at}")
        v = struct.unpack_from("<I", body, at)[0]
        at += 4
        return v

    def string() -> str:
        nonlocal at
        n = u32()
        if n < 1 or at + n > len(body) or body[at + n - 1] != 0:
            raise DecodeError(f"{what}: bad string at body offset {at}")
        try:
            s = bytes(body[at:at + n - 1]).decode("utf-8")
        except UnicodeDecodeError as e:
            raise DecodeError(f"{what}: string is not UTF-8: {e}") from None
        at += n
        return s

    def doubles() -> list[float]:
        nonlocal at
        n = u32()
        if n:
            at += (-at) % 8
        if at + 8 * n > len(body):
            raise DecodeError(f"{what}: truncated sequence at body offset {at}")
        v = list(struct.unpack_from(f"<{n}d", body, at))
        at += 8 * n
        return v

    sec, nsec = struct.unpack_from("<iI", body, 0)
    at = 8
    frame = string()
    names = [string() for _ in range(u32())]
    out = {"t": (sec * 1_000_000_000 + nsec) / _NS, "frame": frame, "name": names,
           "position": doubles(), "velocity": doubles(), "effort": doubles()}
    if at != len(body):
        raise DecodeError(f"{what}: {len(body) - at} bytes after the message")
    return out


def rmw_zenoh_attachment(seq: int, t: float, gid: bytes) -> bytes:
    """rmw_zenoh sample attachment (33 bytes): i64 LE sequence number, i64 LE source time (ns
    since epoch), u8 16, 16-byte publisher GID. Samples without it are dropped by rmw_zenoh."""
    gid = bytes(gid)
    if len(gid) != 16:
        raise ValueError(f"gid must be 16 bytes, got {len(gid)}")
    return _pack(_ATTACH, "rmw_zenoh attachment", int(seq), _t_ns(t), 16, gid)


def decode_rmw_zenoh_attachment(attachment) -> dict:
    """``{"seq", "t", "gid"}`` of an rmw_zenoh attachment."""
    b = _as_buffer(attachment)
    if len(b) != _ATTACH.size:
        raise DecodeError(f"rmw_zenoh attachment is {len(b)} bytes, expected {_ATTACH.size}")
    seq, tns, n, gid = _ATTACH.unpack_from(b)
    if n != 16:
        raise DecodeError(f"rmw_zenoh attachment: gid length byte is {n}, expected 16")
    return {"seq": seq, "t": tns / _NS, "gid": gid}


#: every sample of a gatewayd stream carries this attachment: b"gwd1" + the publishing daemon's
#: 16-byte Zenoh id (the one its ``meta`` reply names as ``zid``). Attribution, not
#: authentication: whoever can put on the key can copy it (the secure profile's access
#: control is what keeps others from putting at all; docs/topics.md)
PROVENANCE_MAGIC = b"gwd1"


def provenance_attachment(zid: bytes) -> bytes:
    """The attachment of the daemon with Zenoh id ``zid``: ``bytes(session.zid())``, the id's
    little-endian bytes with its high zero bytes left off (1 to 16 of them: a random id is
    15 bytes long once in 256, a configured ``id: "12ab"`` is 2), padded back to 16."""
    zid = bytes(zid)
    if not 1 <= len(zid) <= 16:
        raise ValueError(f"a Zenoh id is 1 to 16 bytes, got {len(zid)}")
    return PROVENANCE_MAGIC + zid.ljust(16, b"\0")


def provenance_of(attachment) -> str | None:
    """The publishing daemon's Zenoh id (hex, as ``meta`` gives it) of a sample's attachment,
    None when the sample carries no gatewayd attachment."""
    if attachment is None:
        return None
    b = bytes(_as_buffer(attachment))
    if len(b) != 20 or not b.startswith(PROVENANCE_MAGIC):
        return None
    return zid_hex(b[4:])


def zid_hex(zid: bytes) -> str:
    """A Zenoh id as ``str(session.zid())`` prints it (little-endian hex, leading zeros off)."""
    return format(int.from_bytes(bytes(zid), "little"), "x")


def rmw_zenoh_key(domain_id: int, topic: str, type_hash: str = WRENCH_STAMPED_TYPE_HASH,
                  dds_type: str = WRENCH_STAMPED_DDS_TYPE) -> str:
    """rmw_zenoh data key of a topic: ``<domain>/<topic without leading/trailing
    '/'>/<dds type>/<hash>``, by default of a WrenchStamped topic
    (``geometry_msgs::msg::dds_::WrenchStamped_``; ``JOINT_STATE_DDS_TYPE`` with
    ``JOINT_STATE_TYPE_HASH`` for a JointState one). Pass ``TYPE_HASH_NOT_SUPPORTED`` for ROS 2
    Humble."""
    domain = int(domain_id)
    if domain < 0:
        raise ValueError(f"domain_id must be >= 0, got {domain_id!r}")
    name = str(topic).strip("/")
    if not name or "//" in name:
        raise ValueError(f"invalid ROS topic {topic!r}")
    return f"{domain}/{name}/{dds_type}/{type_hash}"


_CODECS: dict[str, Any] = {"joints": JointsCodec, "pressures": PressuresCodec, "peaks": PeaksCodec,
                           "shape": ShapeCodec, "wrench": WrenchCodec, "contact": ContactCodec}


def codec_for(spec: Any) -> Any:
    """The codec of a plugin's stream declaration (``gatewayd.streams.StreamSpec``)."""
    return _CODECS[spec.schema](**spec.options)
