"""Files a config names: ``package:`` resources shipped with gatewayd, and paths.

Spec forms (every key that names a file: ``urdf``, ``dbc``, ``limits_urdf``, …):

- ``package:robots/arm7.urdf`` (also ``package://robots/arm7.urdf``): a file shipped in the
  ``gatewayd.setups`` package (the ``config/`` directory), found with ``importlib.resources``;
- an absolute path (``~`` expanded);
- a relative path, resolved against ``config_dir`` (the directory of the config file).

Also the joint velocity limits of a URDF, for plugins that check plausibility but do not load
robot models (drivers must not import the estimators' pinocchio).
"""
from __future__ import annotations

import importlib.resources
import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path

PACKAGE_PREFIX = "package:"
SETUPS_PACKAGE = "gatewayd.setups"


def is_packaged(spec: str) -> bool:
    return spec.startswith(PACKAGE_PREFIX)


def resolve(spec: str, config_dir: str | os.PathLike[str] | None = None) -> Path:
    """Turn a config's file spec into a filesystem path (it is not checked to exist)."""
    if is_packaged(spec):
        rel = spec[len(PACKAGE_PREFIX):].lstrip("/")
        return Path(str(importlib.resources.files(SETUPS_PACKAGE).joinpath(rel)))
    path = Path(spec).expanduser()
    if not path.is_absolute() and config_dir is not None:
        path = Path(config_dir) / path
    return path


def urdf_velocity_limits(spec: str, config_dir: str | os.PathLike[str] | None = None) -> dict[str, float]:
    """{joint name: velocity limit (rad/s or m/s)} of the URDF's joints that declare one (> 0).

    Raises FileNotFoundError / ValueError (not a URDF) with the file named."""
    path = resolve(spec, config_dir)
    if not path.is_file():
        raise FileNotFoundError(f"URDF {spec!r}: no such file {str(path)!r}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ValueError(f"URDF {spec!r} ({path}): {e}") from None
    if root.tag != "robot":
        raise ValueError(f"URDF {spec!r} ({path}): root element is <{root.tag}>, not <robot>")
    out = {}
    for j in root.iter("joint"):
        lim = j.find("limit")
        if lim is None or j.get("name") is None:
            continue
        try:
            v = float(lim.get("velocity", "nan"))
        except ValueError:
            continue
        if v > 0 and math.isfinite(v):
            out[j.get("name")] = v
    return out
