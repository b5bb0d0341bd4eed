"""Calibrate the parameters the paper leaves open against its headline table (H1-H13).

``prvbench fit-paper`` runs :func:`fit_paper` (scipy.optimize.least_squares, bounded,
in normalised coordinates) and writes the fitted values back into the parameter file
with source "fitted" and a ``[fit]`` table recording the command, date and residuals.
Each residual is (twin - paper) / (half the accepted band), so 1.0 is the band's edge.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from sim.acceptance import case_features, headline_rows
from sim.parameters import ParameterError, Parameters, write_fitted_values

# name -> (lower, upper) bound in SI for the fit.
FIT_BOUNDS: dict[str, tuple[float, float]] = {
    "fluid.K": (1.0e9, 2.2e9),
    "prv.m": (0.015, 0.040),
    "prv.r_d": (2e10, 6e11),
    "prv.Cd2": (0.55, 0.80),
    "prv.theta2": (math.radians(40), math.radians(80)),
    "prv.V_A": (2e-6, 60e-6),
    "relief.b": (100.0, 600.0),
}
DEFAULT_FIT = tuple(FIT_BOUNDS)
# The fit always starts here (MODEL-NOTES.md's first guess, K from section 4's
# estimate), whatever the file holds, so `prvbench fit-paper` reproduces the committed
# values.
FIT_START: dict[str, float] = {
    "fluid.K": 1.5e9, "prv.m": 0.020, "prv.r_d": 2.0e11, "prv.Cd2": 0.66,
    "prv.theta2": math.radians(69.0), "prv.V_A": 20e-6, "relief.b": 150.0,
}


@dataclass
class FitResult:
    names: tuple[str, ...]
    values: dict[str, float]      # SI
    residuals: dict[str, float]   # per H row, in half-bands
    cost: float
    nfev: int
    message: str


def paper_residuals(feats: dict[str, dict]) -> dict[str, float]:
    """(twin - band centre) / half-band per row of the acceptance table (one source of
    the bands); H8 steers p1's final value, H10 is a hinge on the volume ordering."""
    rows = {r.id: r for r in headline_rows(feats)}
    f = feats["ref"]
    p105, p250, p700 = (feats[k]["p2v_max_bar"] for k in ("ref", "V250", "V700"))

    def centred(rid: str) -> float:
        r = rows[rid]
        return (r.twin - (r.lo + r.hi) / 2) / ((r.hi - r.lo) / 2)

    out = {rid: centred(rid) for rid in ("H2", "H3", "H4", "H5", "H6", "H7")}
    out["H8"] = (f["p1_final_bar"] - 88.0) / 2.0
    out["H9"] = centred("H9")
    out["H10"] = max(0.0, p250 - p105 + 2.0) / 2.0 + max(0.0, p700 - p250 + 2.0) / 2.0
    out.update({rid: centred(rid) for rid in ("H11", "H12", "H13")})
    return out


def fit_paper(params: Parameters, names: tuple[str, ...] = DEFAULT_FIT,
              max_nfev: int = 200) -> FitResult:
    for n in names:
        if n not in FIT_BOUNDS:
            raise ParameterError(f"{params.origin}: {n}: not a fittable parameter "
                                 f"(choose from {', '.join(FIT_BOUNDS)})")
    lo = np.array([FIT_BOUNDS[n][0] for n in names])
    hi = np.array([FIT_BOUNDS[n][1] for n in names])
    x0 = np.array([(FIT_START[n] - lo[i]) / (hi[i] - lo[i]) for i, n in enumerate(names)])

    def at(z: np.ndarray) -> Parameters:
        v = lo + np.clip(z, 0.0, 1.0) * (hi - lo)
        return params.with_values("fitted", **{n.replace(".", "__"): float(x)
                                               for n, x in zip(names, v, strict=True)})

    def resid(z: np.ndarray) -> np.ndarray:
        try:
            r = paper_residuals(case_features(at(z), with_two_way=False))
        except Exception:  # a failed operating point is a bad region, not a crash
            return np.full(12, 1e3)
        arr = np.array(list(r.values()))
        arr = np.where(np.isfinite(arr), arr, 1e2)
        # Inside the band a row costs its distance to the paper value; past 0.8 of the
        # half-band a steep wall keeps every row in its band.
        return arr + 10.0 * np.sign(arr) * np.maximum(np.abs(arr) - 0.8, 0.0)

    sol = least_squares(resid, x0, bounds=(0.0, 1.0), diff_step=0.01, x_scale=1.0,
                        max_nfev=max_nfev)
    # The table's rows are piecewise in the parameters (a crossing appears or vanishes);
    # never hand back a point worse than the start.
    z = sol.x if np.sum(resid(sol.x) ** 2) <= np.sum(resid(x0) ** 2) else x0
    best = at(z)
    res = paper_residuals(case_features(best, with_two_way=False))
    return FitResult(names=tuple(names), values={n: best.si(n) for n in names},
                     residuals=res, cost=float(sol.cost), nfev=int(sol.nfev),
                     message=str(sol.message))


def write_fitted(path: str | Path, params: Parameters, fit: FitResult, command: str) -> None:
    """Write the fitted values into ``path`` with their provenance (see
    :func:`sim.parameters.write_fitted_values`)."""
    write_fitted_values(path, params, fit.values, {
        "command": command, "date": _dt.date.today().isoformat(),
        "parameters": list(fit.names), "cost": fit.cost, "nfev": fit.nfev,
        "residuals_half_bands": {k: round(v, 3) for k, v in fit.residuals.items()}})
