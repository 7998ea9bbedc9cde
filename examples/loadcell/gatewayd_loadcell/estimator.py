"""``loadcell_wrench``: the load cell's force as a Gaussian contact wrench along a fixed axis.

F = f·d (d the cell's unit axis in the TCP frame), Σ_F = σ² d dᵀ + ε I (ε keeps the other axes
uncertain but not singular), no torque; P_C = P(dᵀF > F₀) = Φ((f − F₀)/σ_C) along the known
axis d, σ_C² = dᵀ Σ_F d.
"""
from __future__ import annotations

import math
from typing import Any, ClassVar, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from gatewayd.estimators.base import (ON_ROBOT, ContactEstimate, Estimator, EstimatorOutput,
                                      GaussianWrench, SetupContext)


class LoadCellWrenchParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cell: str = Field(description="name of the loadcell source")
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    sigma_n: float = Field(0.05, gt=0, description="N, force noise of the cell (1σ)")
    force_level: float = Field(1.0, ge=0, description="N: P_C = P(F along the axis > this)")
    threshold: float = Field(0.9973, gt=0, lt=1)


class LoadCellWrench(Estimator):
    inputs: ClassVar[tuple[str, ...]] = ("loadcell",)
    params_model = LoadCellWrenchParams

    def __init__(self, name: str, params: LoadCellWrenchParams):
        super().__init__(name)
        self.p = params
        d = np.asarray(params.axis, dtype=float)
        self.d = d / np.linalg.norm(d)
        self.cov = params.sigma_n ** 2 * np.outer(self.d, self.d) + 1e-6 * np.eye(3)
        self.sigma_c = math.sqrt(float(self.d @ self.cov @ self.d))
        self.index: int | None = None

    @classmethod
    def from_config(cls, name: str, params: Any, setup: SetupContext) -> "LoadCellWrench":
        return cls(name, params)

    def step(self, t: float, inputs: Mapping[str, Any], valid: bool) -> EstimatorOutput:
        cells = inputs["loadcell"]
        if self.index is None:
            self.index = list(cells.names).index(self.p.cell)
        f = float(cells["f"][self.index])
        force = f * self.d if valid and np.isfinite(f) else np.zeros(3)
        ok = valid and bool(np.isfinite(f))
        f_c = float(self.d @ force)
        p_c = 0.5 * math.erfc(-(f_c - self.p.force_level) / (self.sigma_c * math.sqrt(2.0)))
        wrench = GaussianWrench(t, self.frame, ON_ROBOT, force, None, self.cov.copy(), ok)
        contact = ContactEstimate(p_c, ok and p_c >= self.p.threshold, self.p.threshold,
                                  self.d.copy(), ok)
        return EstimatorOutput(wrench, contact)
