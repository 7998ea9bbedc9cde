"""Plugin registry: drivers and estimators are discovered through entry points.

A third-party package adds a driver by declaring, in its own pyproject.toml::

    [project.entry-points."gatewayd.drivers"]
    mydrive = "mypkg.mydrive:MyDriver"

where ``MyDriver`` subclasses :class:`gatewayd.drivers.base.Driver` (estimators likewise under
``gatewayd.estimators`` with :class:`gatewayd.estimators.base.Estimator`).
"""
from __future__ import annotations

from functools import lru_cache
from importlib.metadata import entry_points
from typing import Any

DRIVER_GROUP = "gatewayd.drivers"
ESTIMATOR_GROUP = "gatewayd.estimators"


@lru_cache(maxsize=None)
def available(group: str) -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=group)}


@lru_cache(maxsize=None)
def load(group: str, name: str) -> type:
    eps = available(group)
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none installed"
        raise KeyError(f"unknown {group.rsplit('.', 1)[-1][:-1]} {name!r} (installed: {known})")
    return eps[name].load()


def driver(name: str) -> type:
    return load(DRIVER_GROUP, name)


def estimator(name: str) -> type:
    return load(ESTIMATOR_GROUP, name)
