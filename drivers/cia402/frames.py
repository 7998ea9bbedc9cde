"""CiA 301/402 wire formats: object vocabulary, TPDO layouts, NMT/heartbeat/EMCY frames.

Pure functions of bytes, shared by the driver (parsing) and the emulator (encoding). A TPDO
layout is compiled once into a ``struct.Struct`` from its mapped objects; decoding a frame is one
``unpack_from``.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from gatewayd.canio import SYNC_ID as SYNC_ID  # CiA 301 SYNC; the core owns the cycle clock

EMCY_BASE = 0x080
HEARTBEAT_BASE = 0x700
NMT_ID = 0x000
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)
SDO_RESPONSE_BASE = 0x580      # server → client (0x580 + node)
SDO_REQUEST_BASE = 0x600       # client → server (0x600 + node)

# PDO communication / mapping objects (CiA 301)
TPDO_COMM_BASE = 0x1800        # 0x1800 + k: :01 COB-ID, :02 transmission type, :03 inhibit, :05 event timer
TPDO_MAP_BASE = 0x1A00         # 0x1A00 + k: :00 number of entries, :01.. index<<16 | sub<<8 | bits
PDO_COB_INVALID = 1 << 31      # bit 31 of 0x18xx:01: PDO does not exist / is not valid
PDO_COB_NO_RTR = 1 << 30       # bit 30: no RTR allowed on this PDO
HEARTBEAT_PRODUCER = 0x1017    # u16, ms

# NMT commands and heartbeat states (CiA 301)
NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82
HB_BOOTUP, HB_STOPPED, HB_OPERATIONAL, HB_PREOPERATIONAL = 0x00, 0x04, 0x05, 0x7F
HB_STATE_NAMES = {HB_BOOTUP: "boot-up", HB_STOPPED: "stopped", HB_OPERATIONAL: "operational",
                  HB_PREOPERATIONAL: "pre-operational"}

EMCY = struct.Struct("<HB5s")
ERROR_REGISTER_BITS = ("generic", "current", "voltage", "temperature", "communication",
                       "profile", "reserved", "manufacturer")

_FMT_BITS = {"b": 8, "B": 8, "h": 16, "H": 16, "i": 32, "I": 32}
_BITS_FMT = {8: "b", 16: "h", 32: "i"}     # objects outside the vocabulary: signed, by size


@dataclass(frozen=True)
class OdObject:
    """A mappable object: index, sub-index, struct code and the quantity it carries."""

    name: str
    index: int
    sub: int
    fmt: str
    quantity: str      # statusword | mode | position | velocity | current | torque

    @property
    def bits(self) -> int:
        return _FMT_BITS[self.fmt]

    @property
    def mapping_entry(self) -> int:
        """The 32-bit PDO mapping entry: index << 16 | sub << 8 | bit length."""
        return self.index << 16 | self.sub << 8 | self.bits


# Object vocabulary per drive profile (../shared/notes/canopen.md). EPOS4 has no 0x6075/0x6078:
# its current lives in 0x30D1 (mA, i32); Elmo's 0x6078 is per-thousand of 0x6075 rated current.
_COMMON = {
    "statusword": OdObject("statusword", 0x6041, 0, "H", "statusword"),
    "modes_display": OdObject("modes_display", 0x6061, 0, "b", "mode"),
    "position_actual": OdObject("position_actual", 0x6064, 0, "i", "position"),
    "velocity_actual": OdObject("velocity_actual", 0x606C, 0, "i", "velocity"),
    "torque_actual": OdObject("torque_actual", 0x6077, 0, "h", "torque"),
}
PROFILES: dict[str, dict[str, OdObject]] = {
    "generic": {**_COMMON,
                "current_actual": OdObject("current_actual", 0x6078, 0, "h", "current")},
    "elmo": {**_COMMON,
             "current_actual": OdObject("current_actual", 0x6078, 0, "h", "current")},
    "epos4": {**_COMMON,
              "current_actual": OdObject("current_actual", 0x30D1, 2, "i", "current"),
              "current_actual_avg": OdObject("current_actual_avg", 0x30D1, 1, "i", "current"),
              "velocity_actual_avg": OdObject("velocity_actual_avg", 0x30D3, 1, "i", "velocity"),
              "torque_actual_avg": OdObject("torque_actual_avg", 0x30D2, 1, "h", "torque")},
}
#: unit of each profile's current object (see gatewayd.units.current_scale)
CURRENT_UNIT = {"generic": "per_thousand", "elmo": "per_thousand", "epos4": "mA"}
#: default velocity unit (EPOS4: rpm per 0x60A9 default; Elmo: increments/s)
VELOCITY_UNIT = {"generic": "counts_per_s", "elmo": "counts_per_s", "epos4": "rpm"}
#: unit of 0x6076 motor rated torque
RATED_TORQUE_UNIT = {"generic": "mNm", "elmo": "mNm", "epos4": "uNm"}
#: TPDO transmission types a profile accepts (absent: any CiA 301 type)
TRANSMISSION_TYPES = {"elmo": (1, 254, 255)}


def lookup_object(profile: str, name: str) -> OdObject:
    """Find a mappable object by name or by ``0xINDEX`` / ``0xINDEX:SUB`` in a profile."""
    objs = PROFILES[profile]
    if name in objs:
        return objs[name]
    try:
        idx_s, _, sub_s = name.partition(":")
        index, sub = int(idx_s, 16), int(sub_s, 16) if sub_s else 0
    except ValueError:
        raise KeyError(f"unknown object {name!r} for profile {profile}; known: "
                       f"{', '.join(sorted(objs))}") from None
    for o in objs.values():
        if (o.index, o.sub) == (index, sub):
            return o
    raise KeyError(f"object {name} is not mappable in profile {profile}")


@dataclass(frozen=True)
class PdoLayout:
    """A compiled PDO layout: objects in mapping order and their struct."""

    cob_id: int
    objects: tuple[OdObject, ...]
    struct: struct.Struct

    @property
    def size(self) -> int:
        return self.struct.size


def compile_layout(cob_id: int, objects: list[OdObject]) -> PdoLayout:
    st = struct.Struct("<" + "".join(o.fmt for o in objects))
    if st.size > 8:
        raise ValueError(f"PDO 0x{cob_id:03X} maps {st.size} bytes; a classic CAN frame holds 8")
    return PdoLayout(cob_id, tuple(objects), st)


def tpdo_cob_id(number: int, node_id: int) -> int:
    return TPDO_BASE[number - 1] + node_id


def split_mapping_entry(entry: int) -> tuple[int, int, int]:
    """(index, sub-index, bit length) of a 32-bit PDO mapping entry."""
    return entry >> 16 & 0xFFFF, entry >> 8 & 0xFF, entry & 0xFF


def object_for_entry(profile: str, entry: int) -> OdObject:
    """The mapped object of a PDO mapping entry: the profile's vocabulary entry when it is one
    (same index, sub-index and size), else an ``other`` object of the entry's size (8/16/32 bit,
    decoded signed). Raises ValueError for sizes a byte-aligned layout cannot hold."""
    index, sub, bits = split_mapping_entry(entry)
    for o in PROFILES[profile].values():
        if (o.index, o.sub) == (index, sub) and o.bits == bits:
            return o
    fmt = _BITS_FMT.get(bits)
    if fmt is None:
        raise ValueError(f"mapping entry 0x{entry:08X}: {bits}-bit objects are not supported")
    return OdObject(f"0x{index:04X}:{sub:02X}", index, sub, fmt, "other")


def layout_from_mapping(profile: str, cob_id: int, entries: list[int]) -> PdoLayout:
    """Compile the layout of a PDO from its mapping entries (as read from 0x1Axx)."""
    return compile_layout(cob_id, [object_for_entry(profile, e) for e in entries])


# -- statusword (CiA 402 state machine) ------------------------------------------------------
def statusword_state(sw: int) -> str:
    if sw & 0x4F == 0x08:
        return "fault"
    if sw & 0x4F == 0x0F:
        return "fault_reaction_active"
    if sw & 0x6F == 0x27:
        return "operation_enabled"
    if sw & 0x6F == 0x23:
        return "switched_on"
    if sw & 0x6F == 0x21:
        return "ready_to_switch_on"
    if sw & 0x4F == 0x40:
        return "switch_on_disabled"
    if sw & 0x6F == 0x07:
        return "quick_stop_active"
    return "not_ready_to_switch_on"


# -- small frames -------------------------------------------------------------------------------
def parse_emcy(data: bytes) -> tuple[int, int, bytes]:
    """(error code, error register, manufacturer bytes); raises ValueError on a bad length."""
    if len(data) != 8:
        raise ValueError(f"EMCY must be 8 bytes, got {len(data)}")
    return EMCY.unpack(data)


def encode_emcy(code: int, register: int, manufacturer: bytes = b"\0" * 5) -> bytes:
    return EMCY.pack(code, register, manufacturer)


#: CiA 301 emergency error code classes: (code, mask, description), most specific first
EMCY_CLASSES = (
    (0x0000, 0xFF00, "error reset / no error"), (0x1000, 0xFF00, "generic error"),
    (0x2000, 0xF000, "current"), (0x3000, 0xF000, "voltage"), (0x4000, 0xF000, "temperature"),
    (0x5000, 0xFF00, "device hardware"), (0x6000, 0xF000, "device software"),
    (0x7000, 0xFF00, "additional modules"), (0x8110, 0xFFFF, "CAN overrun"),
    (0x8120, 0xFFFF, "CAN error passive"), (0x8130, 0xFFFF, "life guard / heartbeat error"),
    (0x8140, 0xFFFF, "recovered from bus off"), (0x8200, 0xFF00, "protocol error"),
    (0x8000, 0xF000, "monitoring"), (0x9000, 0xFF00, "external error"),
    (0xF000, 0xFF00, "additional functions"), (0xFF00, 0xFF00, "device specific"),
)


def emcy_description(code: int) -> str:
    """The CiA 301 class of an emergency error code (e.g. 0x2310 → "current")."""
    for c, mask, text in EMCY_CLASSES:
        if code & mask == c:
            return text
    return "unknown"


def error_register_names(register: int) -> list[str]:
    return [n for i, n in enumerate(ERROR_REGISTER_BITS) if register >> i & 1 and n != "reserved"]


def parse_heartbeat(data: bytes) -> int:
    if len(data) != 1:
        raise ValueError(f"heartbeat must be 1 byte, got {len(data)}")
    return data[0] & 0x7F


def encode_nmt(command: int, node_id: int) -> bytes:
    return bytes((command, node_id))
