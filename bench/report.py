"""The target table of a benchmark: rows of (metric, value, unit, target, met), printed as a table
and written as the ``summary`` list that ``bench/run_all.py`` reads (see its docstring)."""
from __future__ import annotations

from typing import Any

import numpy as np


class TargetTable:
    """``row(...)`` collects; ``print(unit_width)`` prints; ``summary()`` is JSON-ready."""

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []

    def row(self, metric: str, value: Any, unit: str, target: str, met: Any, fmt: str = "{:.2f}") -> None:
        """``value`` a number (shown with ``fmt``) or a ready string; ``met`` None when the row has
        no target, else whether it is met."""
        self.rows.append({"metric": metric, "value": value, "unit": unit, "target": target, "met": met,
                          "_fmt": fmt})

    def print(self, unit_width: int = 7) -> None:
        w = max(len(r["metric"]) for r in self.rows)
        print(f"\n{'metric':{w}s} {'value':>14s}  {'unit':{unit_width}s} {'target':24s} verdict")
        for r in self.rows:
            v = r["value"]
            vs = v if isinstance(v, str) else r["_fmt"].format(v)
            verdict = "" if r["met"] is None else ("PASS" if r["met"] else "MISS")
            print(f"{r['metric']:{w}s} {vs:>14s}  {r['unit']:{unit_width}s} {r['target']:24s} {verdict}")

    def summary(self) -> list[dict[str, Any]]:
        """The rows without their format, numbers as float and verdicts as bool (or None)."""
        def plain(k: str, v: Any) -> Any:
            if k == "met":
                return None if v is None else bool(v)
            if isinstance(v, (np.floating, np.integer, float, int)) and not isinstance(v, bool):
                return float(v)
            return v
        return [{k: plain(k, v) for k, v in r.items() if k != "_fmt"} for r in self.rows]
