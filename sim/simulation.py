"""One simulated knock: the Python API the rest of prvbench uses (``sim.simulate``)."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim import circuit as c
from sim.case import Case
from sim.derived import Derived, derive
from sim.parameters import Parameters, load_parameters
from sim.solvers import FastSolver, ReferenceSolver, Samples, Solver
from sim.steady_state import SteadyState, inputs_before_knock, solve_steady_state
from sim.units import BAR, LPM, MM

# Columns of a result: name -> (unit, function of (y, aux)) in bench units.
SIGNALS: dict[str, str] = {
    "p1_bar": "bar", "p2_bar": "bar", "p2v_bar": "bar", "p3_bar": "bar",
    "x_mm": "mm", "x_rv_mm": "mm", "v_mm_s": "mm/s",
    "q1_lpm": "l/min", "q2_lpm": "l/min", "q3_lpm": "l/min", "q_pipe_lpm": "l/min",
    "q_rv_lpm": "l/min", "q_d_lpm": "l/min",
}
CSV_COLUMNS = ("t_s", "p1_bar", "p2v_bar", "x_mm", "x_rv_mm", "p2_bar", "p3_bar",
               "q2_lpm", "q_rv_lpm", "q_d_lpm")


def signals_from(y: np.ndarray, aux: np.ndarray, p: np.ndarray) -> dict[str, np.ndarray]:
    """Bench-unit signals from solver states (vectorised over rows)."""
    return {
        "p1_bar": y[:, c.P1] / BAR,
        "p2_bar": y[:, c.P2] / BAR,
        "p2v_bar": y[:, c.P2V] / BAR,
        "p3_bar": y[:, c.P3] / BAR,
        "x_mm": y[:, c.X] / MM,
        "x_rv_mm": y[:, c.XRV] / MM,
        "v_mm_s": y[:, c.V] / MM,
        "q1_lpm": aux[:, c.Q1] / LPM,
        "q2_lpm": (aux[:, c.Q1] - aux[:, c.Q3] - p[c.A_K] * y[:, c.V]) / LPM,
        "q3_lpm": aux[:, c.Q3] / LPM,
        "q_pipe_lpm": y[:, c.QA] / LPM,
        "q_rv_lpm": aux[:, c.QRV] / LPM,
        "q_d_lpm": aux[:, c.QD] / LPM,
    }


@dataclass
class SimResult:
    """A simulated knock on the sample clock; t = 0 s at the knock (start of the q_d ramp)."""

    case: Case
    t_s: np.ndarray
    signals: dict[str, np.ndarray]
    steady: SteadyState
    derived: Derived
    params: Parameters
    solver: str
    rate_hz: float
    units: dict[str, str] = field(default_factory=lambda: dict(SIGNALS))

    def __getitem__(self, name: str) -> np.ndarray:
        if name == "t_s":
            return self.t_s
        return self.signals[name]

    def write_csv(self, path: str | Path) -> None:
        """Time series with a header of unit-carrying column names."""
        cols = [self.t_s] + [self.signals[n] for n in CSV_COLUMNS[1:]]
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(CSV_COLUMNS)
            for row in np.column_stack(cols):
                w.writerow([f"{row[0]:.6f}"] + [f"{v:.6g}" for v in row[1:]])


def make_solver(kind: str, p: np.ndarray, y0: np.ndarray, u: np.ndarray, t_start: float,
                rate_hz: float, **kw) -> Solver:
    if kind == "fast":
        return FastSolver(p, y0, u, t_start, rate_hz, **kw)
    if kind == "reference":
        return ReferenceSolver(p, y0, u, t_start, rate_hz, **kw)
    raise ValueError(f"solver must be 'fast' or 'reference', got {kind!r}")


def prepare(case: Case | None = None, params: Parameters | None = None
            ) -> tuple[Derived, SteadyState, np.ndarray, np.ndarray]:
    """Derived constants, operating point, parameter vector and inputs before the knock."""
    params = params or load_parameters()
    d = derive(params, case)
    ss = solve_steady_state(d)
    return d, ss, d.vector(ss.s0, ss.x_pre_rv), inputs_before_knock(d)


def samples_after_knock(pre_s: float, duration_s: float, rate_hz: float) -> int:
    """How many output samples :func:`simulate` gives at or after the knock (t >= 0): its
    grid starts at -pre_s and holds round((pre_s + duration_s) rate_hz) steps."""
    n = round((pre_s + duration_s) * rate_hz)
    first = math.ceil(pre_s * rate_hz - 1e-9)
    return max(0, n - first + 1)


def simulate(case: Case | None = None, params: Parameters | None = None, *,
             duration_s: float = 0.2, pre_s: float = 0.01, rate_hz: float = 10_000.0,
             solver: str = "fast", **solver_kw) -> SimResult:
    """Simulate one knock of ``case``: ``pre_s`` before it, ``duration_s`` after it."""
    if not duration_s > 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    if pre_s < 0:
        raise ValueError(f"pre_s must be >= 0, got {pre_s!r}")
    if not samples_after_knock(pre_s, duration_s, rate_hz):
        raise ValueError(f"duration_s {duration_s:g} s at rate_hz {rate_hz:g} holds no sample "
                         "after the knock")
    case = case or Case()
    params = params or load_parameters()
    d, ss, p, u = prepare(case, params)
    s = make_solver(solver, p, ss.y, u, -pre_s, rate_hz, **solver_kw)
    s.knock(0.0)
    n = round((pre_s + duration_s) * rate_hz)
    out = s.advance(n)
    _, aux0 = c.evaluate(-pre_s, ss.y, p, u)
    first = Samples(np.zeros(1, dtype=np.int64), np.array([-pre_s]), ss.y[None, :],
                    aux0[None, :])
    allv = Samples.concat([first, out])
    return SimResult(case=case, t_s=allv.t, signals=signals_from(allv.y, allv.aux, p),
                     steady=ss, derived=d, params=params, solver=solver, rate_hz=rate_hz)
