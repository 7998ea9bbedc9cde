"""Wire format of DBC-described CAN sensor nodes: pure functions shared by the ``dbc`` driver and
its emulator.

The DBC file is the single source of truth for layouts and scaling (decoded and encoded with
cantools). On top of plain DBC signals, gatewayd understands two user-defined attributes
(declared in ``config/soft_arm.dbc``; any DBC may declare them the same way):

``BA_DEF_ SG_ "SignalRole" ENUM "Data","Counter","Checksum","Status";``
    ``Counter``: a rolling counter, incremented by 1 (mod 2^length) with every frame of the
    message. ``Checksum``: the frame's checksum byte (8 bits, byte aligned). ``Status``: the
    node's status; 0 means OK, any other value (named by the signal's ``VAL_`` table) makes the
    message's signals invalid. Signals without the attribute are ``Data``.

``BA_DEF_ BO_ "ChecksumAlgorithm" ENUM "None","CRC8_SAE_J1850","XOR8";``
    how the ``Checksum`` signal is computed. ``CRC8_SAE_J1850``: CRC-8 with polynomial 0x1D,
    initial value 0xFF, final XOR 0xFF, not reflected (check value of ``b"123456789"`` is
    0x4B). ``XOR8``: XOR of the bytes. Both run over the two bytes of the 11-bit frame id, low
    byte first, followed by every data byte except the checksum byte itself, in order (so a
    frame received on the wrong id fails the check, as in AUTOSAR E2E profile 1).

``GenMsgCycleTime`` (the standard Vector attribute, ms) gives a message's nominal period.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import cantools
from cantools.database.can import Message, Signal

import gatewayd.resources as resources

ROLE_ATTRIBUTE = "SignalRole"
ROLES = ("Data", "Counter", "Checksum", "Status")
CHECKSUM_ATTRIBUTE = "ChecksumAlgorithm"
CHECKSUM_ALGORITHMS = ("None", "CRC8_SAE_J1850", "XOR8")


# -- checksums ------------------------------------------------------------------------------
def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


_J1850 = _crc8_table(0x1D)


def crc8_sae_j1850(data: bytes | bytearray, crc: int = 0xFF) -> int:
    """CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF); ``crc8_sae_j1850(b"123456789") == 0x4B``."""
    t = _J1850
    for b in data:
        crc = t[crc ^ b]
    return crc ^ 0xFF


def checksum(algorithm: str, frame_id: int, data: bytes | bytearray, pos: int) -> int:
    """The checksum byte of ``data`` (sent on ``frame_id``) whose checksum sits at byte ``pos``."""
    covered = bytes((frame_id & 0xFF, (frame_id >> 8) & 0xFF)) + bytes(data[:pos]) + bytes(data[pos + 1:])
    if algorithm == "CRC8_SAE_J1850":
        return crc8_sae_j1850(covered)
    if algorithm == "XOR8":
        x = 0
        for b in covered:
            x ^= b
        return x
    raise ValueError(f"unknown checksum algorithm {algorithm!r}")


# -- loading --------------------------------------------------------------------------------
_CACHE: dict[tuple, cantools.database.can.Database] = {}


def resolve_dbc(spec: str, config_dir: str) -> str:
    """``package:NAME`` (a DBC shipped in gatewayd.setups) or a path, relative to ``config_dir``."""
    if resources.is_packaged(spec):
        return spec
    return os.path.normpath(resources.resolve(spec, config_dir))


def load_dbc(spec: str, config_dir: str = ".") -> cantools.database.can.Database:
    """The database of ``spec`` (see :func:`resolve_dbc`), parsed once per file version.

    Raises OSError (missing file) or ValueError (not a valid DBC), with the reason.
    """
    where = resolve_dbc(spec, config_dir)
    packaged = resources.is_packaged(where)
    if packaged:
        res = resources.resolve(where)
        if not res.is_file():
            raise FileNotFoundError(f"no DBC {where[len(resources.PACKAGE_PREFIX):]!r} shipped in "
                                    f"{resources.SETUPS_PACKAGE}")
        key: tuple = (where,)
    else:
        st = os.stat(where)
        key = (where, st.st_mtime_ns, st.st_size)
    db = _CACHE.get(key)
    if db is not None:
        return db
    try:
        if packaged:
            text = res.read_text(encoding="utf-8")
        else:
            with open(where, encoding="cp1252", errors="strict") as f:   # DBC files are cp1252
                text = f.read()
        db = cantools.database.load_string(text, database_format="dbc", strict=True)
    except (UnicodeDecodeError, cantools.database.UnsupportedDatabaseFormatError,
            cantools.database.errors.Error, ValueError) as e:
        raise ValueError(" ".join(str(e).split()) or type(e).__name__) from None
    if not isinstance(db, cantools.database.can.Database):     # pragma: no cover
        raise ValueError("not a CAN database")
    _CACHE[key] = db
    return db


# -- attributes -----------------------------------------------------------------------------
def _attribute(obj: Any, db: Any, name: str) -> Any:
    """Value of a DBC attribute of a message/signal (ENUM values as their names), or its default."""
    dbc = getattr(obj, "dbc", None)
    attr = dbc.attributes.get(name) if dbc is not None else None
    definition = None
    if attr is not None:
        value, definition = attr.value, attr.definition
    else:
        defs = db.dbc.attribute_definitions if db is not None and db.dbc is not None else {}
        definition = defs.get(name)
        if definition is None:
            return None
        value = definition.default_value
    if definition is not None and definition.type_name == "ENUM" and definition.choices:
        if isinstance(value, int) and 0 <= value < len(definition.choices):
            return definition.choices[value]
        if isinstance(value, str) and value.strip('"').isdigit():
            i = int(value.strip('"'))
            return definition.choices[i] if i < len(definition.choices) else value
        return value.strip('"') if isinstance(value, str) else value
    return value


def signal_role(sig: Signal, db: Any) -> str:
    role = _attribute(sig, db, ROLE_ATTRIBUTE)
    return role if role in ROLES else "Data"


def _byte_position(sig: Signal) -> int | None:
    """Byte index of an 8-bit, byte-aligned signal (either byte order), else None."""
    if sig.length != 8:
        return None
    if sig.byte_order == "little_endian" and sig.start % 8 == 0:
        return sig.start // 8
    if sig.byte_order == "big_endian" and sig.start % 8 == 7:
        return sig.start // 8
    return None


# -- per-message layout ---------------------------------------------------------------------
@dataclass
class MessageSpec:
    """What the driver and emulator need of one DBC message, computed once."""

    message: Message
    frame_id: int
    name: str
    length: int
    node: str                   # transmitter (first sender), or the message name
    period_s: float | None      # GenMsgCycleTime
    counter: str | None
    counter_mod: int
    checksum: str | None
    checksum_algorithm: str
    checksum_pos: int
    status: str | None
    status_choices: dict[int, str]
    limits: tuple[tuple[str, float, float, float], ...] = ()   # (signal, min, max, initial), physical

    def __post_init__(self) -> None:
        lim = []
        for sig in self.message.signals:
            lo, hi = clamp_physical(sig, -float("inf")), clamp_physical(sig, float("inf"))
            init = clamp_physical(sig, sig.initial if sig.initial is not None else 0)
            lim.append((sig.name, lo, hi, init))
        self.limits = tuple(lim)

    def decode_raw(self, data: bytes | bytearray) -> dict[str, int | float]:
        """Raw (unscaled) signal values of a frame; raises on a frame the layout cannot hold."""
        return self.message.decode_simple(bytes(data), decode_choices=False, scaling=False)

    def checksum_ok(self, data: bytes | bytearray) -> bool:
        if self.checksum is None:
            return True
        return checksum(self.checksum_algorithm, self.frame_id, data, self.checksum_pos) == data[self.checksum_pos]

    def encode(self, physical: dict[str, float], counter: int = 0, *, status: int = 0) -> bytes:
        """A frame with the given physical values (others: the signal's initial value or 0),
        ``counter`` and ``status`` set, and the checksum computed. Values are clamped to the
        signals' ranges; NaN becomes the initial value."""
        vals: dict[str, float] = {}
        for name, lo, hi, initial in self.limits:
            v = physical.get(name)
            if v is None or v != v:
                v = initial
            vals[name] = lo if v < lo else hi if v > hi else v
        if self.counter is not None:
            vals[self.counter] = counter % self.counter_mod
        if self.status is not None:
            vals[self.status] = status
        if self.checksum is not None:
            vals[self.checksum] = 0
        data = bytearray(self.message.encode(vals, scaling=True, padding=False, strict=False))
        if self.checksum is not None:
            data[self.checksum_pos] = checksum(self.checksum_algorithm, self.frame_id, data, self.checksum_pos)
        return bytes(data)


def raw_limits(sig: Signal) -> tuple[float, float]:
    if sig.is_float:
        return -float("inf"), float("inf")
    if sig.is_signed:
        return -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    return 0, (1 << sig.length) - 1


def clamp_physical(sig: Signal, value: float) -> float:
    """``value`` limited to what the signal can carry: its DBC [min|max], else its raw range."""
    lo_raw, hi_raw = raw_limits(sig)
    a, b = sorted((sig.raw_to_scaled(lo_raw, decode_choices=False) if lo_raw != -float("inf") else lo_raw,
                   sig.raw_to_scaled(hi_raw, decode_choices=False) if hi_raw != float("inf") else hi_raw))
    if sig.minimum is not None:
        a = max(a, sig.minimum)
    if sig.maximum is not None:
        b = min(b, sig.maximum)
    if a > b:                                   # inconsistent DBC range: trust the raw range
        a, b = b, a
    return min(b, max(a, float(value)))


def message_spec(message: Message, db: Any) -> MessageSpec:
    """Counter/checksum/status roles and period of ``message``; ValueError if unusable."""
    roles: dict[str, list[Signal]] = {r: [] for r in ROLES}
    for sig in message.signals:
        roles[signal_role(sig, db)].append(sig)
    for r in ("Counter", "Checksum", "Status"):
        if len(roles[r]) > 1:
            raise ValueError(f"message {message.name} has {len(roles[r])} {r} signals "
                             f"({', '.join(s.name for s in roles[r])}); at most one is supported")
    counter = roles["Counter"][0] if roles["Counter"] else None
    if counter is not None and (counter.is_float or counter.is_signed or counter.length > 16
                                or counter.multiplexer_ids):
        raise ValueError(f"counter {counter.name} of {message.name} must be an unsigned integer of "
                         "at most 16 bits, outside any multiplexer")
    alg = _attribute(message, db, CHECKSUM_ATTRIBUTE) or "None"
    chk = roles["Checksum"][0] if roles["Checksum"] else None
    pos = -1
    if chk is not None:
        if alg not in CHECKSUM_ALGORITHMS or alg == "None":
            raise ValueError(f"message {message.name} has a Checksum signal ({chk.name}) but "
                             f"ChecksumAlgorithm is {alg!r} (supported: "
                             f"{', '.join(CHECKSUM_ALGORITHMS[1:])})")
        p = _byte_position(chk)
        if p is None or chk.multiplexer_ids:
            raise ValueError(f"checksum {chk.name} of {message.name} must be one byte-aligned byte")
        pos = p
    status = roles["Status"][0] if roles["Status"] else None
    ct = message.cycle_time
    return MessageSpec(
        message=message, frame_id=message.frame_id, name=message.name, length=message.length,
        node=message.senders[0] if message.senders else message.name,
        period_s=ct * 1e-3 if ct else None,
        counter=counter.name if counter is not None else None,
        counter_mod=1 << counter.length if counter is not None else 1,
        checksum=chk.name if chk is not None else None,
        checksum_algorithm=alg if chk is not None else "None", checksum_pos=pos,
        status=status.name if status is not None else None,
        status_choices={int(k): str(v) for k, v in (status.choices or {}).items()} if status is not None else {},
    )
