"""Each measured feature's expanded uncertainty (95 %), from its transducer's datasheet,
and the conformity rule that uses it.

A tolerance is proven met only when the error plus the measurement's uncertainty stays
inside it (a guard band, as ISO 14253-1 asks of a proof of conformity): a knock whose
error sits within the uncertainty of the tolerance's edge is not a PASS, since the
transducer alone could have put it there. When in doubt, not PASS.

What enters, per feature kind (analysis.feature_specs): a level (p2V,max, p2e, x_max):
the gain and the offset uncertainty, root-sum-square; a span (the p1 swing, the
overshoot: two values of one transducer): the gain only, the offset cancels; a time
(settling, x reaching 0): a sample period and the uncertainty of the transducer's delay
(its bandwidth's uncertainty). The datasheets are the recording's own metadata
(``transducers``, from the rig config's ``[...transducer]``); a recording without them
gets no guard band, as before. The twin is exact here: its numerical error is far below
these (tests/test_solvers.py).
"""

from __future__ import annotations

import math

from analysis.feature_specs import FEATURES
from drivers.calibration import level_u95, slope_at

_SPECS = {f.name: f for f in FEATURES}


def datasheet(md: dict, signal: str) -> dict[str, float]:
    """The transducer of ``signal`` as the recording states it: gain_u95 (relative),
    offset_u95 (in the signal's unit: the datasheet's volts through the calibration's
    slope), bandwidth_hz, bandwidth_u95 (relative), order, damping; zeros when absent."""
    sheets = md.get("transducers") if isinstance(md.get("transducers"), dict) else {}
    cals = md.get("calibrations") if isinstance(md.get("calibrations"), dict) else {}
    sheet = sheets.get(signal) if isinstance(sheets.get(signal), dict) else {}
    cal = cals.get(signal) if isinstance(cals.get(signal), dict) else {}
    coeffs = cal.get("coeffs") or [0.0, 1.0]
    slope = slope_at([float(c) for c in coeffs], 0.0) if len(coeffs) > 1 else 1.0  # at 0 V
    return {"gain_u95": float(sheet.get("gain_u95", 0.0) or 0.0),
            "offset_u95": float(sheet.get("offset_u95_v", 0.0) or 0.0) * slope,
            "bandwidth_hz": float(sheet.get("bandwidth_hz", 0.0) or 0.0),
            "bandwidth_u95": float(sheet.get("bandwidth_u95", 0.0) or 0.0),
            "order": int(sheet.get("order", 1) or 1),
            "damping": float(sheet.get("damping", 0.7) or 0.7)}


def feature_u95(name: str, features: dict[str, float], md: dict, rate_hz: float) -> float:
    """Expanded uncertainty (95 %) of measured feature ``name``; 0.0 where nothing is
    known (no datasheet, a feature not measured)."""
    spec = _SPECS.get(name)
    value = features.get(name, math.nan)
    if spec is None or not math.isfinite(value):
        return 0.0
    t = datasheet(md, spec.signal)
    if spec.kind == "time":
        delay = 0.0
        if t["bandwidth_hz"] > 0:
            w = 2 * math.pi * t["bandwidth_hz"]
            delay = (2 * t["damping"] / w) if t["order"] == 2 else 1.0 / w
        sample = 1.0 / rate_hz if rate_hz > 0 else 0.0
        return math.hypot(sample, delay * t["bandwidth_u95"]) if (
            t["bandwidth_hz"] > 0 or t["gain_u95"] > 0 or t["offset_u95"] > 0) else 0.0
    level = features.get(spec.level_of, math.nan) if spec.level_of else value
    level = abs(level) if math.isfinite(level) else abs(value)
    if spec.kind == "span":
        return t["gain_u95"] * abs(value)
    return level_u95(level, t["gain_u95"], t["offset_u95"])


def features_u95(features: dict[str, float], md: dict, rate_hz: float) -> dict[str, float]:
    return {n: feature_u95(n, features, md, rate_hz) for n in features}


__all__ = ["datasheet", "feature_u95", "features_u95"]
