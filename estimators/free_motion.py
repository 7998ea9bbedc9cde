"""Calibration of a momentum estimator from free-motion runs: the dynamic model, then its noise.

This is the one calibration ``gatewayd calibrate`` runs on recorded logs and
``bench/kalman_vs_gmo.py`` runs on simulated ones:

1. **Model identification** (``identification.identify``): the link parameters with pinocchio's
   joint-torque regressor, physically consistent, the armature and the eq. (15) friction, with
   the configured model as the prior. Skipped with ``identify=False`` (the URDF model is kept).
2. **Noise calibration** (``calibration.calibrate``, Wahrburg eqs. 13, 14, 16) of every run with
   the identified model; β per joint = the median of the runs' change points; then every run
   again with that β, and the variances, means and correlation times pooled over the runs by
   their sample counts.
3. **Plausibility**: outcomes that make no sense are warnings, not silence — a β far from the
   other joints' (a model error that grows with speed looks like a late change point), a mean
   error left in the noise model (which eq. 16 treats as zero-mean), and the identification's
   own warnings (no improvement, a bias left, a coefficient at its bound).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import pinocchio as pin

from .calibration import NoiseCalibration, calibrate
from .friction import FrictionModel, FrictionParams
from .identification import ModelIdentification, Run, identify

BETA_SPREAD = 5.0          # β more than this factor above the other joints' median is flagged …
BETA_FLOOR = 0.01          # … (rad/s; a median below it counts as this: encoder-count-level β's vary)
MEAN_ERROR_SHARE = 0.5     # a noise-model mean above this share of its σ is flagged


@dataclass
class FreeMotionCalibration:
    noise: NoiseCalibration
    identification: ModelIdentification | None
    model: pin.Model                      # the model the noise refers to (identified or configured)
    per_run_beta: np.ndarray              # (runs, n) change points of the first pass
    warnings: list[str] = field(default_factory=list)

    def to_config(self) -> dict[str, Any]:
        """Params fragment for the momentum estimators: the model (if identified) and the noise."""
        out = {}
        if self.identification is not None:
            out = self.identification.to_config() if self.identification.fit_inertia else {
                "friction": self.identification.friction.to_params().model_dump()}
        out.update(self.noise.to_config())          # friction: the one the noise refers to (same)
        return out

    def report(self) -> str:
        parts = [self.identification.report()] if self.identification is not None else []
        parts.append(self.noise.report())
        parts += [f"warning: {w}" for w in self.warnings if self.identification is None
                  or w not in self.identification.warnings]
        return "\n".join(parts)


def pooled_noise(runs: Sequence[Run], model: pin.Model, friction: FrictionModel,
                 names: Sequence[str]) -> tuple[NoiseCalibration, np.ndarray]:
    """Calibrate each run; β = median change point; variances pooled by counts (step 2 above)."""
    first = [calibrate(r["t"], r["q"], r["dq"], r["tau"], model, friction, joint_names=names) for r in runs]
    per_run = np.array([c.beta for c in first])
    beta = np.median(per_run, axis=0)
    cals = [calibrate(r["t"], r["q"], r["dq"], r["tau"], model, friction, beta=beta, joint_names=names)
            for r in runs]
    n_st = np.array([c.n_standstill for c in cals], float)
    n_mv = np.array([c.n_moving for c in cals], float)
    w_run = np.broadcast_to(np.array([np.asarray(r["t"]).size for r in runs], float)[:, None], n_st.shape)

    def pool(vals, w):
        w = np.asarray(w, float)
        tot = w.sum(axis=0)
        return np.where(tot > 0, (np.asarray(vals) * w).sum(axis=0) / np.where(tot > 0, tot, 1), 0.0)

    Q_qdot = pool([c.Q_qdot for c in cals], w_run)
    v_st = pool([c.Q_p_standstill for c in cals], n_st)
    v_mv = pool([c.Q_p_moving for c in cals], n_mv)
    # a joint with no standstill samples anywhere gets the moving variance (and vice versa)
    v_st = np.where(n_st.sum(0) > 0, v_st, v_mv)
    v_mv = np.where(n_mv.sum(0) > 0, v_mv, v_st)
    m_st = pool([c.mean_standstill for c in cals], n_st)
    m_mv = pool([c.mean_moving for c in cals], n_mv)
    T0 = cals[0].sample_period_s
    c_st = np.where(n_st.sum(0) > 0, pool([c.corr_standstill for c in cals], n_st), T0)
    c_mv = np.where(n_mv.sum(0) > 0, pool([c.corr_moving for c in cals], n_mv), T0)
    cal = NoiseCalibration(Q_qdot, v_st, v_mv, beta, T0, friction, False, m_st, m_mv,
                           n_st.sum(0).astype(int), n_mv.sum(0).astype(int), tuple(names), c_st, c_mv)
    return cal, per_run


def noise_warnings(cal: NoiseCalibration) -> list[str]:
    """Noise-model outcomes that make no sense (step 3 above)."""
    out = []
    names = cal.joint_names or tuple(f"j{i + 1}" for i in range(len(cal.beta)))
    b = np.asarray(cal.beta, float)
    for i, n in enumerate(names):
        others = np.delete(b, i)
        ref = float(np.median(others[others > 0])) if np.any(others > 0) else 0.0
        if b[i] > BETA_SPREAD * max(ref, BETA_FLOOR):
            out.append(f"{n}: change point β = {b[i]:.3g} rad/s is {b[i] / max(ref, 1e-12):.0f}× the other joints' median "
                       f"({ref:.3g}): a model error that grows with speed, not stiction?")
        for what, mean, var in (("standstill", cal.mean_standstill, cal.Q_p_standstill),
                                ("moving", cal.mean_moving, cal.Q_p_moving)):
            if mean.size and abs(mean[i]) > MEAN_ERROR_SHARE * np.sqrt(var[i]):
                out.append(f"{n}: the {what} friction-model error has a mean of {mean[i]:+.3g} N·m "
                           f"({abs(mean[i]) / np.sqrt(var[i]):.0%} of its σ); eq. 16 assumes zero mean — "
                           "identify the model (calibrate without --no-identify) or check the payload")
    return out


def calibrate_free_motion(runs: Sequence[Run], model: pin.Model,
                          friction: FrictionModel | FrictionParams | None = None, *,
                          joint_names: Sequence[str] = (), identify_model: bool = True,
                          refit_friction: bool = False, **identify_kw: Any) -> FreeMotionCalibration:
    """Steps 1–3 of the module docstring on free-motion ``runs`` (``t``, ``q``, ``dq``, ``tau``).
    ``identify_model=False`` keeps the configured model; with ``refit_friction`` the eq. (15)
    friction is still fitted (alone)."""
    n = model.nv
    if isinstance(friction, FrictionParams) or friction is None:
        friction = FrictionModel.from_params(friction, n)
    names = tuple(joint_names) or tuple(model.names[i] for i in range(1, n + 1))
    ident = None
    if identify_model or refit_friction:
        ident = identify(runs, model, friction, fit_inertia=identify_model, **identify_kw)
        model, friction = ident.apply(model), ident.friction
    noise, per_run = pooled_noise(runs, model, friction, names)
    warnings = (list(ident.warnings) if ident is not None else []) + noise_warnings(noise)
    return FreeMotionCalibration(noise, ident, model, per_run, warnings)
