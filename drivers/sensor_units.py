"""Physical units of sensor signals (DBC signal units, serial transmitter units) → SI.

The one place where the ``dbc`` and ``serial_pressure`` drivers (and their emulators) turn a
device's unit into SI: pressures into Pa, angles into rad. A unit that is not listed here is
refused when the config is loaded, never guessed.

Matching is exact first, then case-insensitive, except that ``mPa``/``MPa`` (milli/mega) are
only accepted as written.
"""
from __future__ import annotations

import math

#: Pa per unit
PRESSURE_UNITS: dict[str, float] = {
    "Pa": 1.0,
    "hPa": 100.0,
    "kPa": 1e3,
    "MPa": 1e6,
    "mbar": 100.0,
    "bar": 1e5,
    "psi": 6894.757293168361,       # lbf/in²
    "mmHg": 133.322387415,
    "Torr": 101325.0 / 760.0,
    "inH2O": 249.08891,             # at 4 °C
    "mmH2O": 9.80665,
    "atm": 101325.0,
}

#: rad per unit
ANGLE_UNITS: dict[str, float] = {
    "rad": 1.0,
    "mrad": 1e-3,
    "urad": 1e-6,
    "deg": math.pi / 180.0,
    "°": math.pi / 180.0,
    "degree": math.pi / 180.0,
    "degrees": math.pi / 180.0,
}

_CASE_SENSITIVE = {"mpa"}           # milli- vs mega-pascal: no guessing


def _lookup(table: dict[str, float], unit: str | None, kind: str) -> float:
    u = (unit or "").strip()
    if u in table:
        return table[u]
    low = u.lower()
    if low not in _CASE_SENSITIVE:
        for k, v in table.items():
            if k.lower() == low:
                return v
    shown = repr(unit) if unit else "no unit"
    raise ValueError(f"{shown} is not a known {kind} unit (known: {', '.join(table)})")


def pressure_factor(unit: str | None) -> float:
    """Pa per ``unit``; ValueError for anything not in :data:`PRESSURE_UNITS`."""
    return _lookup(PRESSURE_UNITS, unit, "pressure")


def angle_factor(unit: str | None) -> float:
    """rad per ``unit``; ValueError for anything not in :data:`ANGLE_UNITS`."""
    return _lookup(ANGLE_UNITS, unit, "angle")
