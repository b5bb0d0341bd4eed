"""Measurement against the twin, aligned on the knock: per-signal RMSE, NRMSE and maximum
error, the error of every feature, and pass/fail against the plan's tolerances.

``residual`` is the one definition of "measured minus twin": the live twin records it
with this function, and the report computes its metrics from the same.
"""

from __future__ import annotations

import math

import numpy as np


def residual(measured: np.ndarray, twin: np.ndarray) -> np.ndarray:
    """Measured minus twin, sample by sample (same sample instants)."""
    return np.asarray(measured, dtype=float) - np.asarray(twin, dtype=float)


def on_twin_clock(t_meas: np.ndarray, y_meas: np.ndarray, t_twin: np.ndarray) -> np.ndarray:
    """Measured values at the twin's sample instants (linear interpolation)."""
    return np.interp(t_twin, t_meas, y_meas)


def signal_metrics(measured: np.ndarray, twin: np.ndarray) -> dict[str, float]:
    r = residual(measured, twin)
    if r.size == 0:
        return {"rmse": math.nan, "nrmse": math.nan, "max_error": math.nan, "n": 0}
    rmse = float(np.sqrt(np.mean(r * r)))
    span = float(np.ptp(measured))
    return {"rmse": rmse, "nrmse": rmse / span if span > 0 else math.nan,
            "max_error": float(np.max(np.abs(r))), "n": int(r.size)}


def feature_errors(measured: dict[str, float], twin: dict[str, float],
                   tolerances: dict[str, float], u95: dict[str, float] | None = None
                   ) -> dict[str, dict]:
    """error = measured - twin per feature; pass if |error| + u95 <= tolerance (when
    given): the measurement's expanded uncertainty ``u95`` (analysis.uncertainty) is a
    guard band, so conformity is proven, not merely not disproven. A feature neither
    side has (no relief episode in measurement or twin) agrees: passed; one that only
    one side has cannot be evaluated: passed None, which a verdict never reads as a
    pass."""
    out = {}
    for name, m in measured.items():
        tw = twin.get(name, math.nan)
        err = m - tw if math.isfinite(m) and math.isfinite(tw) else math.nan
        tol = tolerances.get(name)
        u = (u95 or {}).get(name, 0.0)
        if tol is None:
            passed = None
        elif math.isfinite(err):
            passed = abs(err) + u <= tol
        else:
            passed = True if math.isnan(m) and math.isnan(tw) else None
        out[name] = {"measured": m, "twin": tw, "error": err, "tolerance": tol,
                     "u95": u, "passed": passed}
    return out


def metric_checks(metrics: dict[str, dict], tolerances: dict[str, float]) -> dict[str, dict]:
    """Tolerances named rmse_<signal> (for example rmse_p2v_bar) against the metrics."""
    out = {}
    for key, tol in tolerances.items():
        if not key.startswith("rmse_"):
            continue
        sig = key[len("rmse_"):]
        v = metrics.get(sig, {}).get("rmse", math.nan)
        out[key] = {"value": v, "tolerance": tol,
                    "passed": None if not math.isfinite(v) else v <= tol}
    return out
