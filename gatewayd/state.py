"""The state store: the latest value of every signal, with the source time it was measured at.

Signals are grouped (``joints``, ``pressures``, …). A group holds one preallocated float64 array
per field (e.g. ``q``, ``dq``, ``tau``, ``current`` for joints), one source timestamp per signal,
and each signal's max age. Drivers write into :class:`Block` views of a group; the cycle reads
whole groups. Validity (SPEC §5) is computed here and nowhere else: a signal is fresh if its
source time is younger than its max age at the time of the cycle.
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .compiled import PURE_PYTHON

try:                                     # the compiled group summary (gatewayd/_state.c)
    from ._state import summary as _summary
except ImportError:                      # not built: SignalGroup.summary_reference
    _summary = None
if PURE_PYTHON:
    _summary = None

_WEIGHTS = np.array([1 << i for i in range(64)], dtype=np.uint64)


def sample_age(stamp: float, now: float) -> float | None:
    """Age at ``now`` of a sample measured at source time ``stamp``; None: never measured."""
    return now - stamp if math.isfinite(stamp) else None


def is_fresh(age: float | None, max_age: float) -> bool:
    """The validity rule (SPEC §5) for one signal: measured, and not older than its max age.
    ``SignalGroup.fresh`` applies the same rule to a whole group per cycle; drivers' health
    reports use this one, so both say the same."""
    return age is not None and age <= max_age


@dataclass
class Block:
    """A contiguous slice of a group that one driver fills.

    Typed by its group: the group's declared fields are attributes (``blk.q``, ``blk.p``; also
    ``blk.field("q")``), each a float64 view of this block's signals, plus ``stamp`` (source
    times) and ``ok`` (driver-side health); a field the group does not declare is an
    AttributeError, not a new array."""

    group: "SignalGroup"
    start: int
    stop: int

    def field(self, name: str) -> np.ndarray:
        if name not in self.group.fields:
            raise KeyError(f"group {self.group.name!r} has no field {name!r} "
                           f"(fields: {', '.join(self.group.fields)})")
        return self.group.values[name][self.start:self.stop]

    def __getattr__(self, name: str) -> np.ndarray:
        group = self.__dict__.get("group")
        if group is not None and name in group.fields:
            return group.values[name][self.start:self.stop]
        raise AttributeError(f"block of group {getattr(group, 'name', '?')!r} has no field {name!r}")

    @property
    def names(self) -> list[str]:
        """The names of this block's signals."""
        return self.group.names[self.start:self.stop]

    @property
    def stamp(self) -> np.ndarray:
        return self.group.stamp[self.start:self.stop]

    @property
    def ok(self) -> np.ndarray:
        """Driver-side health per signal (e.g. heartbeat alive); ANDed into validity."""
        return self.group.ok[self.start:self.stop]


class SignalGroup:
    def __init__(self, name: str, fields: tuple[str, ...]):
        self.name = name
        self.fields = fields
        self.names: list[str] = []
        self._max_age: list[float] = []
        self.values: dict[str, np.ndarray] = {}
        self.stamp = np.empty(0)
        self.ok = np.empty(0, dtype=bool)
        self.max_age = np.empty(0)
        self.seq = 0
        self._fresh = np.empty(0, dtype=bool)
        self._age = np.empty(0)

    def add(self, names: list[str], max_age_s: float) -> tuple[int, int]:
        start = len(self.names)
        self.names.extend(names)
        self._max_age.extend([max_age_s] * len(names))
        return start, len(self.names)

    def freeze(self) -> None:
        n = len(self.names)
        self.values = {f: np.full(n, np.nan) for f in self.fields}
        self.stamp = np.full(n, -np.inf)        # never measured
        self.ok = np.ones(n, dtype=bool)
        self.max_age = np.asarray(self._max_age, dtype=float)
        self._fresh = np.zeros(n, dtype=bool)
        self._age = np.zeros(n)

    def __len__(self) -> int:
        return len(self.names)

    def age(self, now: float) -> np.ndarray:
        np.subtract(now, self.stamp, out=self._age)
        return self._age

    def fresh(self, now: float) -> np.ndarray:
        """Per-signal validity at ``now``: measured, not older than max age (:func:`is_fresh`),
        and driver-ok."""
        np.less_equal(self.age(now), self.max_age, out=self._fresh)
        np.logical_and(self._fresh, self.ok, out=self._fresh)
        return self._fresh

    def newest(self) -> float:
        """Source time of the newest input of the group (the time a sample carries)."""
        return float(self.stamp.max()) if len(self.stamp) else float("nan")

    def summary(self, now: float) -> tuple[bool, float, int]:
        """What a cycle needs of the group at ``now``: (all signals fresh, :meth:`newest`, the
        valid_mask: bit i set when signal i < 64 is fresh); :meth:`fresh` is updated too. The
        compiled ``_state.summary`` where it is built, else :meth:`summary_reference`."""
        if _summary is not None:
            r = _summary(now, self.stamp, self.max_age, self.ok, self._age, self._fresh)
            if r is not None:
                return r
        return self.summary_reference(now)

    def summary_reference(self, now: float) -> tuple[bool, float, int]:
        """:meth:`summary` with numpy: the reference of the compiled path."""
        fresh = self.fresh(now)
        return bool(fresh.all()), self.newest(), int(np.dot(fresh[:64], _WEIGHTS[:min(len(fresh), 64)]))


class StateStore:
    def __init__(self) -> None:
        self.groups: dict[str, SignalGroup] = {}

    def block(self, group: str, fields: tuple[str, ...], names: list[str], max_age_s: float) -> Block:
        g = self.groups.get(group)
        if g is None:
            g = self.groups[group] = SignalGroup(group, fields)
        elif g.fields != fields:
            raise ValueError(f"group {group!r} has fields {g.fields}, a driver asked for {fields}")
        start, stop = g.add(names, max_age_s)
        return Block(g, start, stop)

    def blocks_for(self, signals: Iterable[Any]) -> list[Block]:
        """One block per SignalSpec of a driver's ``signals()``, in that order."""
        return [self.block(sp.group, sp.fields, sp.names, sp.max_age_s) for sp in signals]

    def freeze(self) -> None:
        for g in self.groups.values():
            g.freeze()
