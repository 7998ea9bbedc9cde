"""``gatewayd fbg-calibrate radii|stiffness|free DATA.json -c CONFIG``: the FBG calibrations of
the paper (Table I radii from slots of known curvature; stiffness by bounded linear least squares
from load experiments) and the radii self-calibration from free tendon motion, from recorded data,
writing the config fragment and a report.

DATA.json (wavelengths in the grating order of the config's FBG source, f1_s1 … f3_s8):

* radii: ``{"curvature_1pm": [κ_j…], "aligned_fibre": [0|1|2 …], "wavelengths_nm": [[24]…],
  "reference_nm": [[24]…] (straight rod, optional)}`` — one row per slot placement;
* stiffness: ``{"wavelengths_nm": [[24]…], "tensions_N": [[4]…] | null, "forces_N": [[3]…]}`` —
  one row per sample of a load experiment (known tip force ON the robot, base axes);
* free: ``{"wavelengths_nm": [[24]…], "tensions_N": [[4]…]}`` — self-calibration of the radii
  from free tendon motion (tip free, tensions measured; ``fbg_calibration.calibrate_free``), one
  row per sample; the tendons should bend the rod in several directions.
"""
from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np

from .yamlconf import write_estimators_fragment

FBG_TYPES = ("fbg_rigid", "fbg_cosserat")


def _fbg_nominal(settings: Any) -> list[float] | None:
    for src in settings.sources:
        gr = getattr(src.params, "gratings", None)
        if gr:
            return [g.nominal_nm for g in gr]
    return None


def cmd_fbg_calibrate(settings: Any, what: str, data_path: str, out: str | None) -> int:
    from .estimators.fbg_calibration import calibrate_free, calibrate_radii, calibrate_stiffness
    ests = [e for e in settings.estimators if e.type in FBG_TYPES]
    if not ests:
        print(f"{settings.path}: no FBG estimator ({', '.join(FBG_TYPES)}) to calibrate", file=sys.stderr)
        return 2
    try:
        with open(data_path) as fh:
            data = json.load(fh)
        if what == "radii":
            cal = calibrate_radii(data["curvature_1pm"], data["aligned_fibre"],
                                  wavelengths_nm=np.asarray(data["wavelengths_nm"], float),
                                  nominal_nm=_fbg_nominal(settings),
                                  reference_nm=data.get("reference_nm"))
            per_type = {t: cal.to_config() for t in FBG_TYPES}
        elif what == "free":
            base = ests[0].params.model_dump(mode="json", exclude_none=True)
            cal = calibrate_free(np.asarray(data["wavelengths_nm"], float),
                                 np.asarray(data["tensions_N"], float), params=base)
            per_type = {t: cal.to_config() for t in FBG_TYPES}
        else:
            base = ests[0].params.model_dump(mode="json", exclude_none=True)
            T = data.get("tensions_N")
            cal = calibrate_stiffness(np.asarray(data["wavelengths_nm"], float),
                                      None if T is None else np.asarray(T, float),
                                      np.asarray(data["forces_N"], float), params=base)
            frag = cal.to_config()
            per_type = {"fbg_rigid": frag.get("rigid", {}), "fbg_cosserat": frag.get("cosserat", {})}
    except (OSError, KeyError, ValueError, TypeError) as e:
        print(f"{data_path}: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    print(cal.report(), file=sys.stderr)
    entries = []
    for e in ests:
        params = e.params.model_dump(mode="json", exclude_none=True)
        params.update(per_type.get(e.type, {}))
        entries.append({"name": e.name, "type": e.type, **params})
    write_estimators_fragment(entries, f"# gatewayd fbg-calibrate {what}: {data_path}\n", out)
    return 0
