"""How emulators find a configured signal in a plant's arrays (shared by the DBC and serial
pressure emulators).

A plant array (``pressures``, ``q_meas``) is read by name when the plant gives the names
(``pressure_names``, ``joint_names``) and every configured name is among them; by position when
the plant gives no names or none of the configured names is among them (a config that names its
signals differently from the plant, in the plant's order). A config whose names are only partly
among the plant's is refused: a silent positional mapping would mix signals up.
"""
from __future__ import annotations

from typing import Any, Sequence


def plant_indices(names: Sequence[str], plant: Any, names_attr: str, default: Sequence[int]) -> list[int]:
    """Indices into the plant array for ``names``; ``default`` (positional) if not by name."""
    have = getattr(plant, names_attr, None)
    if have is None:
        return list(default)
    have = list(have)
    found = [n in have for n in names]
    if all(found):
        return [have.index(n) for n in names]
    if not any(found):
        return list(default)
    missing = [n for n, f in zip(names, found) if not f]
    raise ValueError(f"plant.{names_attr} lacks {', '.join(missing)} (has: {', '.join(have)})")
