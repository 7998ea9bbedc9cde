"""What every estimator returns, and the plugin interface estimators implement.

Estimators are pure numerics: arrays in, a Gaussian wrench out. They see no sockets, threads or
clocks; time arrives as an argument. Like Pinocchio's Model/Data split, an estimator keeps its
immutable description (model, parameters) apart from a preallocated workspace that each
``step`` mutates, so the hot path allocates as little as possible.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import numpy as np

ON_ROBOT = "on_robot"   # wrench the environment applies to the robot
BY_ROBOT = "by_robot"   # wrench the robot applies to the environment (= -on_robot)


@dataclass(slots=True)
class GaussianWrench:
    """A wrench estimate N(mean, cov) at a frame, with the time of its newest input.

    ``force`` is (3,), ``torque`` is (3,) or None for force-only estimators; ``cov`` is 6×6
    (force, torque order) or 3×3 when ``torque`` is None.
    """

    t: float                     # source time of the newest input, s since epoch
    frame: str                   # frame whose origin and axes the wrench is expressed in
    convention: str              # ON_ROBOT or BY_ROBOT
    force: np.ndarray
    torque: np.ndarray | None
    cov: np.ndarray
    valid: bool

    @property
    def mean(self) -> np.ndarray:
        return self.force if self.torque is None else np.concatenate((self.force, self.torque))


@dataclass(slots=True)
class ContactEstimate:
    """Contact probability derived from a GaussianWrench (see estimators.contact)."""

    p_contact: float
    contact: bool
    threshold: float
    direction: np.ndarray | None = None   # unit force direction the probability refers to
    valid: bool = True


@dataclass(slots=True)
class EstimatorOutput:
    wrench: GaussianWrench
    contact: ContactEstimate
    extra: dict[str, Any] = field(default_factory=dict)


class Estimator(ABC):
    """Plugin base class, registered under the ``gatewayd.estimators`` entry-point group.

    ``inputs`` names the signal groups the estimator reads from the state store (e.g. ``joints``);
    the runtime hands it the latest values of those groups and their validity on every cycle.
    """

    #: signal groups this estimator consumes
    inputs: ClassVar[tuple[str, ...]] = ()
    #: frame whose origin and axes the wrench is expressed in (instances may set their own)
    frame: str = "tcp"
    #: ON_ROBOT (the environment's wrench on the robot) or BY_ROBOT
    convention: str = ON_ROBOT
    #: pydantic model (extra="forbid") that validates the ``params`` mapping of the config; the
    #: config loader reports its errors as FILE:LINE like every other config error
    params_model: ClassVar[type[Any] | None] = None

    def __init__(self, name: str):
        self.name = name

    @classmethod
    @abstractmethod
    def from_config(cls, name: str, params: Any, setup: "SetupContext") -> "Estimator":
        """Build from ``params`` (an instance of ``params_model``, already validated)."""

    @abstractmethod
    def step(self, t: float, inputs: Mapping[str, Any], valid: bool) -> EstimatorOutput:
        """Advance by one cycle with the inputs of time ``t``; ``valid`` is False if any input is stale."""

    def extra_streams(self) -> dict[str, Any]:
        """Streams besides wrench/contact: ``{name: StreamSpec}`` (gatewayd.streams); ``step``
        puts their codec keyword arguments (all but ``seq``) in
        ``EstimatorOutput.extra["streams"][name]``; the publisher builds the codecs."""
        return {}

    def reset(self) -> None:  # pragma: no cover - optional
        """Forget the filter state (called after an input outage)."""


@dataclass
class SetupContext:
    """What the runtime tells an estimator about the setup it runs in."""

    robot: str
    config_dir: str
    joint_names: tuple[str, ...] = ()
    cycle_period_s: float = 1e-3
    extra: dict[str, Any] = field(default_factory=dict)
    #: a cache handed to every estimator of one configuration, so that estimators of the same
    #: robot model share one workspace computed once per sample (the runtime passes one; None:
    #: nothing is shared, every estimator computes its own)
    shared: dict[str, Any] | None = None
