"""Calibrate the parameters the paper leaves open against its headline table (H1-H13).

``prvbench fit-paper`` runs :func:`fit_paper` and writes the fitted values back into the
parameter file with source "fitted" and a ``[fit]`` table recording the command, date and
residuals. Each residual is (twin - paper) / (half the accepted band), so 1.0 is the
band's edge; the fit aims at every row within 0.5 (half of its half-band).

Why differential evolution, then Nelder-Mead: the table's rows are step-like in the
parameters (a crossing appears or vanishes, a settling time jumps by an oscillation), so
finite-difference gradients stall (scipy least_squares did). Differential evolution is
derivative-free and global; with a fixed seed and start it reproduces to the last digit;
a Nelder-Mead polish (also derivative-free) refines its best point.

What the table cannot identify is not fitted: the spool is heavily overdamped (zeta ~
15), so its mass moves H2 by 0.1 bar over 10-35 g and the tank-edge jet angle moves H7
by 0.004 mm over 40-75 deg; both are fixed from geometry in the parameter file.
:func:`identifiability` reports, from the Jacobian at the optimum, each fitted
parameter's interval and correlations, and names the directions the table leaves free.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.acceptance import case_features, headline_rows
from sim.parameters import ParameterError, Parameters, write_fitted_values

# Plausible bounds (SI) of every parameter a fit may move: the paper fit and the
# calibration against recordings share them.
FIT_BOUNDS: dict[str, tuple[float, float]] = {
    "fluid.K": (1.0e9, 2.0e9),
    "prv.r_d": (2e10, 6e11),
    "prv.Cd2": (0.55, 0.80),
    "prv.V_A": (1e-6, 8e-6),          # a few cm3: the NG6 body and its fittings
    "relief.b": (50.0, 600.0),
    "fluid.K_tank": (5e7, 1e9),
    "pipe_T.r_return": (1e8, 2e10),
    "prv.V_T": (1e-6, 10e-6),
    "prv.m": (0.015, 0.040),          # not in the paper fit: the table cannot see it
    "prv.theta2": (math.radians(40), math.radians(80)),   # likewise
}
DEFAULT_FIT = ("fluid.K", "prv.r_d", "prv.Cd2", "prv.V_A", "relief.b", "fluid.K_tank",
               "pipe_T.r_return", "prv.V_T")
# The fit always starts here (MODEL-NOTES.md's first guess, K from section 4's
# estimate), whatever the file holds, so `prvbench fit-paper` reproduces the committed
# values.
FIT_START: dict[str, float] = {
    "fluid.K": 1.5e9, "prv.r_d": 2.0e11, "prv.Cd2": 0.66, "prv.V_A": 4e-6,
    "relief.b": 150.0, "fluid.K_tank": 2e8, "pipe_T.r_return": 3e9, "prv.V_T": 5e-6,
    "prv.m": 0.025, "prv.theta2": math.radians(69.0),
}
GOAL = 0.5            # every row within half of its half-band
SEED = 1
DE_ITERATIONS = 30
POLISH_EVALUATIONS = 600
# A half-band is read as two standard deviations of the paper's value (its figures are
# read off plots): a residual unit of 1 half-band is sigma = 0.5.
SIGMA_HALF_BANDS = 0.5


@dataclass
class FitResult:
    names: tuple[str, ...]
    values: dict[str, float]      # SI
    residuals: dict[str, float]   # per H row, in half-bands
    cost: float
    nfev: int
    message: str


@dataclass
class Identifiability:
    names: tuple[str, ...]
    values: dict[str, float]          # SI
    ci95: dict[str, float]            # SI half-width; inf where not identified
    correlation: np.ndarray
    unidentified: list[str]           # parameters the table leaves (nearly) free
    singular_values: np.ndarray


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


class _Problem:
    """The normalised fit problem: z in [0, 1]^n maps onto the bounds."""

    def __init__(self, params: Parameters, names: tuple[str, ...]):
        for n in names:
            if n not in FIT_BOUNDS:
                raise ParameterError(f"{params.origin}: {n}: not a fittable parameter "
                                     f"(choose from {', '.join(FIT_BOUNDS)})")
        self.params, self.names = params, names
        self.lo = np.array([FIT_BOUNDS[n][0] for n in names])
        self.hi = np.array([FIT_BOUNDS[n][1] for n in names])
        self.nfev = 0

    def z0(self) -> np.ndarray:
        return np.array([(FIT_START[n] - self.lo[i]) / (self.hi[i] - self.lo[i])
                         for i, n in enumerate(self.names)])

    def at(self, z: np.ndarray) -> Parameters:
        v = self.lo + np.clip(z, 0.0, 1.0) * (self.hi - self.lo)
        return self.params.with_values("fitted", **{
            n.replace(".", "__"): float(x) for n, x in zip(self.names, v, strict=True)})

    def residuals(self, z: np.ndarray) -> np.ndarray | None:
        self.nfev += 1
        try:
            r = paper_residuals(case_features(self.at(z), with_two_way=False))
        except Exception:  # a failed operating point is a bad region, not a crash
            return None
        arr = np.array(list(r.values()))
        return np.where(np.isfinite(arr), arr, 10.0)

    def cost(self, z: np.ndarray) -> float:
        a = self.residuals(z)
        if a is None:
            return 1e6
        # Inside the goal a row costs its distance to the paper value; past GOAL a steep
        # wall: every row within half of its half-band is the aim, not a tie-break.
        a = a + 10.0 * np.sign(a) * np.maximum(np.abs(a) - GOAL, 0.0)
        return float(np.sum(a * a))


def fit_paper(params: Parameters, names: tuple[str, ...] = DEFAULT_FIT,
              iterations: int = DE_ITERATIONS) -> FitResult:
    from scipy.optimize import differential_evolution, minimize

    prob = _Problem(params, tuple(names))
    z0 = prob.z0()
    de = differential_evolution(prob.cost, [(0.0, 1.0)] * len(names), seed=SEED,
                                popsize=10, maxiter=iterations, x0=z0, polish=False,
                                tol=1e-8, init="sobol")
    nm = minimize(prob.cost, de.x, method="Nelder-Mead",
                  options={"maxfev": POLISH_EVALUATIONS, "xatol": 1e-4, "fatol": 1e-6})
    z = nm.x if nm.fun <= de.fun else de.x
    z = z if prob.cost(z) <= prob.cost(z0) else z0    # never worse than the start
    best = prob.at(np.clip(z, 0.0, 1.0))
    res = paper_residuals(case_features(best, with_two_way=False))
    return FitResult(names=tuple(names), values={n: best.si(n) for n in names},
                     residuals=res, cost=float(prob.cost(z)), nfev=prob.nfev,
                     message=f"differential evolution ({de.nit} generations, seed {SEED}) "
                             f"+ Nelder-Mead polish")


def identifiability(params: Parameters, names: tuple[str, ...] = DEFAULT_FIT,
                    step: float = 0.02) -> Identifiability:
    """Intervals and correlations of the fitted parameters from the Jacobian of the
    residuals (half-bands, sigma = SIGMA_HALF_BANDS) at ``params`` (central differences
    over ``step`` of each bound range). A direction with a singular value below 1e-3 of
    the largest, or an interval wider than the bounds, is not identified by the table."""
    prob = _Problem(params, tuple(names))
    z = np.array([(params.si(n) - prob.lo[i]) / (prob.hi[i] - prob.lo[i])
                  for i, n in enumerate(names)])
    cols = []
    for i in range(len(names)):
        dz = np.zeros(len(names))
        dz[i] = step
        up, dn = prob.residuals(z + dz), prob.residuals(z - dz)
        if up is None or dn is None:
            cols.append(np.zeros(len(paper_residuals(case_features(params,
                                                                   with_two_way=False)))))
            continue
        cols.append((up - dn) / (2 * step))
    J = np.array(cols).T / SIGMA_HALF_BANDS          # residuals per unit z, in sigmas
    sv = np.linalg.svd(J, compute_uv=False)
    cov_z = np.linalg.pinv(J.T @ J, rcond=1e-10)
    sd_z = np.sqrt(np.clip(np.diag(cov_z), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_z / np.outer(sd_z, sd_z)
    span = prob.hi - prob.lo
    ci = {n: (1.96 * sd_z[i] * span[i] if sd_z[i] < 1.0 else math.inf)
          for i, n in enumerate(names)}
    weak = [n for n in names if not math.isfinite(ci[n])]
    if sv.size and sv[-1] < 1e-3 * sv[0]:
        # the parameters that carry the weakest direction
        _, _, vt = np.linalg.svd(J)
        weak += [names[i] for i in np.flatnonzero(np.abs(vt[-1]) > 0.5) if names[i] not in weak]
    return Identifiability(tuple(names), {n: params.si(n) for n in names}, ci,
                           np.nan_to_num(corr), weak, sv)


def write_fitted(path: str | Path, params: Parameters, fit: FitResult, command: str) -> None:
    """Write the fitted values into ``path`` with their provenance (see
    :func:`sim.parameters.write_fitted_values`)."""
    write_fitted_values(path, params, fit.values, {
        "command": command, "date": _dt.date.today().isoformat(),
        "method": fit.message, "parameters": list(fit.names), "cost": fit.cost,
        "nfev": fit.nfev,
        "residuals_half_bands": {k: round(v, 3) + 0.0 for k, v in fit.residuals.items()}})
