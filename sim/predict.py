"""The twin ahead of the rig: what the next knock will do, from the measured state.

Before a knock the bench hands over the case and the steady state it measured (p1, p2V);
:func:`predict` solves the operating point there, runs the fast solver through the
transient and returns p2V,max and its time, p1's maximum and the settling time, in a few
milliseconds (under one chunk period), so the bench can refuse a knock the clamped part
or the cylinder could not take.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from sim.case import Case
from sim.features import knock_features
from sim.parameters import Parameters
from sim.simulation import prepare, signals_from
from sim.solvers.fast import FastSolver

HORIZON_S = 0.15
RATE_HZ = 2000.0       # the features need no more; the solver steps at <= 55 us anyway


@dataclass(frozen=True)
class Prediction:
    p2v_max_bar: float
    t_p2v_max_s: float
    p1_max_bar: float
    settled_s: float
    wall_s: float

    def as_dict(self) -> dict:
        return asdict(self)

    def line(self) -> str:
        return (f"predicted p2V,max {self.p2v_max_bar:.1f} bar at {1e3 * self.t_p2v_max_s:.1f}"
                f" ms, p1 max {self.p1_max_bar:.1f} bar, settled {1e3 * self.settled_s:.1f} "
                "ms")


def predicted_traces(case: Case, params: Parameters, p1_bar: float, p2v_bar: float,
                     knock_delay_s: float = 0.0015, horizon_s: float = HORIZON_S
                     ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The knock's transient from the measured p1 and p2V: times (s, 0 at the knock
    line, at RATE_HZ) and the twin's signals (p1_bar, p2v_bar, x_mm, ...)."""
    c = Case(volume_cm3=case.volume_cm3, q20_lpm=case.q20_lpm, p10_bar=p1_bar,
             p20_bar=p2v_bar, t1_ms=case.t1_ms)
    _, ss, p, u = prepare(c, params)
    s = FastSolver(p, ss.y, u, -0.002, RATE_HZ)
    s.knock(knock_delay_s)
    out = s.advance(round((horizon_s + 0.002) * RATE_HZ))
    return out.t, signals_from(out.y, out.aux, p)


def predict(case: Case, params: Parameters, p1_bar: float, p2v_bar: float,
            knock_delay_s: float = 0.0015, horizon_s: float = HORIZON_S) -> Prediction:
    """The knock's transient from the measured p1 and p2V (t = 0 at the knock line)."""
    t0 = time.perf_counter()
    t, sig = predicted_traces(case, params, p1_bar, p2v_bar, knock_delay_s, horizon_s)
    f = knock_features(t, sig["p1_bar"], sig["p2v_bar"], sig["x_mm"],
                       params.si("prv.l0") * 1e3)
    return Prediction(f["p2v_max_bar"], f["t_p2v_max_s"], float(sig["p1_bar"].max()),
                      f["settled_s"], time.perf_counter() - t0)


__all__ = ["RATE_HZ", "Prediction", "predict", "predicted_traces"]
