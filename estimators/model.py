"""Robot models for the estimators: URDF resolution and a small programmatic arm.

``load_model(spec, config_dir)`` is the one place a model spec from a config becomes a
``pin.Model``; every estimator that needs rigid-body dynamics calls it.

Spec forms: those of every file a config names (``gatewayd.resources``: ``package:…``, an
absolute path, or a path relative to the config's directory).

``build_serial_arm`` builds a 7-DOF revolute arm in code, for tests and benchmarks that must not
depend on a URDF.
"""
from __future__ import annotations

import os

import numpy as np
import pinocchio as pin

from gatewayd.resources import resolve as resolve_model_path  # (one home for file specs)


def load_model(spec: str, config_dir: str | os.PathLike[str] | None = None) -> pin.Model:
    """Build a ``pin.Model`` from a URDF spec (see module docstring); meshes are not loaded."""
    path = resolve_model_path(spec, config_dir)
    if not path.is_file():
        raise FileNotFoundError(f"robot model {spec!r}: no such file {str(path)!r}")
    try:
        return pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as exc:  # pinocchio raises RuntimeError on bad URDF
        raise ValueError(f"robot model {spec!r} ({path}): {exc}") from exc


def frame_id(model: pin.Model, frame: str) -> int:
    """Index of ``frame`` in ``model``, with a readable error listing the frames."""
    if not model.existFrame(frame):
        names = ", ".join(f.name for f in model.frames)
        raise ValueError(f"frame {frame!r} is not in the robot model (frames: {names})")
    return int(model.getFrameId(frame))


def build_serial_arm(
    n: int = 7,
    *,
    link_length: float = 0.3,
    masses: tuple[float, ...] | None = None,
    tcp_offset: float = 0.12,
    tcp_frame: str = "tcp",
) -> pin.Model:
    """A programmatic n-DOF revolute arm (axes z, y, z, y, …), links as cylinders.

    Roughly the size of a 7-DOF collaborative arm (≈ 1.1 m reach, ≈ 15 kg), with a frame
    ``tcp_frame`` ``tcp_offset`` beyond the last joint and rotated off the joint axes so that no
    Jacobian column is trivially aligned with the base axes.
    """
    if masses is None:
        masses = tuple(np.linspace(4.0, 0.8, n))
    model = pin.Model()
    model.name = f"serial_arm{n}"
    parent = 0
    for i in range(n):
        joint = pin.JointModelRZ() if i % 2 == 0 else pin.JointModelRY()
        offset = np.array([0.0, 0.0, 0.15 if i == 0 else link_length])
        jid = model.addJoint(parent, joint, pin.SE3(np.eye(3), offset), f"joint{i + 1}")
        length = link_length if i + 1 < n else 0.08
        radius = 0.06 - 0.004 * i
        inertia = pin.Inertia.FromCylinder(float(masses[i]), radius, length)
        # centre of mass slightly off axis so the Coriolis/gravity terms are non-trivial
        com = pin.SE3(np.eye(3), np.array([0.01 * (i % 3), -0.005 * (i % 2), length / 2]))
        model.appendBodyToJoint(jid, inertia, com)
        model.addFrame(pin.Frame(f"link{i + 1}", jid, 0, pin.SE3.Identity(), pin.FrameType.BODY))
        parent = jid
    rot = pin.utils.rpyToMatrix(0.3, -0.2, 0.5)
    tcp = pin.SE3(rot, np.array([0.02, -0.01, tcp_offset]))
    model.addFrame(pin.Frame(tcp_frame, parent, 0, tcp, pin.FrameType.OP_FRAME))
    return model
