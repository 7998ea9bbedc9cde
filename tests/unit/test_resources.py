"""gatewayd.resources: file specs of a config and the velocity limits of a URDF."""
from __future__ import annotations

from pathlib import Path

import pytest

from gatewayd.resources import resolve, urdf_velocity_limits


def test_package_and_relative_specs():
    p = resolve("package:robots/arm7.urdf", "/nowhere")
    assert p.is_file() and p == resolve("package://robots/arm7.urdf")
    assert resolve("a/b.urdf", "/cfg") == Path("/cfg/a/b.urdf")
    assert resolve("/abs/b.urdf", "/cfg") == Path("/abs/b.urdf")


def test_velocity_limits_of_the_shipped_arm(tmp_path):
    v = urdf_velocity_limits("package:robots/arm7.urdf")
    assert v["joint1"] == pytest.approx(1.7104) and v["joint7"] == pytest.approx(3.1416)
    assert sorted(v) == [f"joint{i}" for i in range(1, 8)]        # the fixed TCP joint has none
    (tmp_path / "x.urdf").write_text("<model/>")
    with pytest.raises(ValueError, match="not <robot>"):
        urdf_velocity_limits("x.urdf", tmp_path)
    (tmp_path / "y.urdf").write_text("<robot")
    with pytest.raises(ValueError, match="y.urdf"):
        urdf_velocity_limits(str(tmp_path / "y.urdf"))
    with pytest.raises(FileNotFoundError):
        urdf_velocity_limits("missing.urdf", tmp_path)
