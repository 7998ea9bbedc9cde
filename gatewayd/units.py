"""Unit conversions, in one place.

Drives report integers in their own units; everything past the driver is SI at the joint:
rad, rad/s, A (motor current) and N·m (joint torque). The CiA 402 driver decodes frames into raw
registers and converts a whole cycle at once with the scale factors computed here, so this module
holds both the factor construction and the vectorised conversions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class DriveScales:
    """Raw-register → SI factors of one drive/joint (see :func:`drive_scales`)."""

    position: float      # rad per position increment (joint side)
    velocity: float      # rad/s per velocity unit (joint side)
    current: float       # A per current unit
    torque: float        # joint N·m per torque unit (0x6077 per-thousand of rated torque)
    current_to_torque: float   # joint N·m per motor A: gear · k_t
    offset: float        # rad added to the joint position


def position_scale(counts_per_turn: float, gear_ratio: float) -> float:
    """rad (joint) per encoder increment: q = counts / (counts_per_turn · gear) · 2π."""
    return TWO_PI / (counts_per_turn * gear_ratio)


def velocity_scale(unit: str, counts_per_turn: float, gear_ratio: float) -> float:
    """rad/s (joint) per velocity unit: ``rpm`` (EPOS4 default 0x60A9) or ``counts_per_s`` (Elmo)."""
    if unit == "rpm":
        return TWO_PI / 60.0 / gear_ratio
    if unit == "counts_per_s":
        return TWO_PI / (counts_per_turn * gear_ratio)
    if unit == "milli_rpm":
        return TWO_PI / 60.0e3 / gear_ratio
    raise ValueError(f"unknown velocity unit {unit!r}")


def current_scale(unit: str, rated_current_ma: float | None = None) -> float:
    """A per current unit: ``mA`` (EPOS4 0x30D1) or ``per_thousand`` of 0x6075 rated mA (Elmo 0x6078)."""
    if unit == "mA":
        return 1e-3
    if unit == "per_thousand":
        if not rated_current_ma:
            raise ValueError("per-thousand current needs the rated current (0x6075, mA)")
        return rated_current_ma * 1e-3 * 1e-3
    raise ValueError(f"unknown current unit {unit!r}")


def torque_scale(rated_torque_nm: float | None, gear_ratio: float) -> float:
    """joint N·m per 0x6077 unit: per-thousand of the motor rated torque, times the gear."""
    if not rated_torque_nm:
        return math.nan
    return rated_torque_nm * 1e-3 * gear_ratio


def rated_torque_from_object(raw_0x6076: int, vendor_unit: str) -> float:
    """0x6076 motor rated torque in N·m: Elmo reports mN·m, EPOS4 µN·m."""
    return raw_0x6076 * {"mNm": 1e-3, "uNm": 1e-6}[vendor_unit]


def drive_scales(*, counts_per_turn: float, gear_ratio: float, velocity_unit: str,
                 current_unit: str, torque_constant: float, rated_current_ma: float | None,
                 rated_torque_nm: float | None, direction: int = 1,
                 offset_rad: float = 0.0) -> DriveScales:
    """All factors of one drive; ``direction`` (±1) flips the joint's sign convention."""
    s = float(direction)
    return DriveScales(
        position=s * position_scale(counts_per_turn, gear_ratio),
        velocity=s * velocity_scale(velocity_unit, counts_per_turn, gear_ratio),
        current=s * current_scale(current_unit, rated_current_ma),
        torque=s * torque_scale(rated_torque_nm, gear_ratio),
        current_to_torque=gear_ratio * torque_constant,
        offset=offset_rad,
    )
