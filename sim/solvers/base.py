"""The advance protocol shared by the twin's solvers.

A solver owns the state and a sample clock (``t_start + k / rate_hz``). ``advance(n)``
integrates to the next ``n`` sample instants and returns them; inputs (pump flow, the
directional valve) may be changed between calls, at or after the current time, which
is how the knock enters: its time is only known when it happens. Splitting a run into
chunks must not change the result, so a solver's internal grid is tied to the sample
clock, never to chunk boundaries.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from sim import circuit as c


@dataclass
class Samples:
    """States and auxiliary flows at sample instants (SI units, columns per circuit)."""

    index: np.ndarray   # sample index on the solver's clock (int64)
    t: np.ndarray       # s
    y: np.ndarray       # (n, N_STATE)
    aux: np.ndarray     # (n, N_AUX)

    def __len__(self) -> int:
        return len(self.t)

    @staticmethod
    def concat(parts: list[Samples]) -> Samples:
        return Samples(np.concatenate([p.index for p in parts]),
                       np.concatenate([p.t for p in parts]),
                       np.concatenate([p.y for p in parts]),
                       np.concatenate([p.aux for p in parts]))


class Solver(ABC):
    """Public stepping contract; subclasses implement ``_advance_impl``."""

    def __init__(self, p: np.ndarray, y0: np.ndarray, u: np.ndarray, t_start: float,
                 rate_hz: float):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if y0.shape != (c.N_STATE,):
            raise ValueError(f"y0 must have shape ({c.N_STATE},), got {y0.shape}")
        self.p = np.ascontiguousarray(p, dtype=np.float64)
        self.y = np.array(y0, dtype=np.float64)
        self.u = np.array(u, dtype=np.float64)
        self.t_start = float(t_start)
        self.rate_hz = float(rate_hz)
        self.k = 0  # samples produced so far; current time is t_start + k / rate
        self.t1 = float(self.u[c.U_T1])  # the directional valve's closing time (knock)

    @property
    def t(self) -> float:
        return self.t_start + self.k / self.rate_hz

    def set_pump_flow(self, q0: float) -> None:
        self.u[c.U_Q0] = q0

    def set_valve(self, q_target: float, t_change: float, t_ramp: float | None = None) -> None:
        """Ramp the directional valve's flow to ``q_target`` from ``t_change``, over
        ``t_ramp`` (default: the case's closing time t1).

        ``t_change`` must not lie before the current time (the past is already computed).
        """
        if t_change < self.t - 1e-12:
            raise ValueError(
                f"t_change {t_change:.6f} s lies before the solver time {self.t:.6f} s")
        now = self.current_demand(t_change)
        self.u[c.U_QD_FROM] = now
        self.u[c.U_QD_TO] = q_target
        self.u[c.U_T_CHANGE] = t_change
        ramp = self.t1 if t_ramp is None else float(t_ramp)
        if not ramp > 0:
            raise ValueError(f"t_ramp must be > 0 s, got {t_ramp!r}")
        self.u[c.U_T1] = ramp

    def knock(self, t_knock: float) -> None:
        """Close the directional valve (eq. 5 ramp to zero over t1) from ``t_knock``."""
        self.set_valve(0.0, t_knock, t_ramp=self.t1)

    def current_demand(self, t: float) -> float:
        s = (t - self.u[c.U_T_CHANGE]) / self.u[c.U_T1]
        s = min(max(s, 0.0), 1.0)
        return float(self.u[c.U_QD_FROM] + (self.u[c.U_QD_TO] - self.u[c.U_QD_FROM]) * s)

    def advance(self, n_samples: int) -> Samples:
        """Integrate to the next ``n_samples`` sample instants and return them."""
        if n_samples < 0:
            raise ValueError(f"n_samples must be >= 0, got {n_samples}")
        out = self._advance_impl(int(n_samples))
        self.k += int(n_samples)
        return out

    def advance_until(self, t_until: float) -> Samples:
        """Advance through every sample instant <= ``t_until``."""
        n = int(np.floor((t_until - self.t_start) * self.rate_hz + 1e-9)) - self.k
        return self.advance(max(n, 0))

    @abstractmethod
    def _advance_impl(self, n_samples: int) -> Samples:
        """Integrate from sample k to k + n_samples, updating self.y; k is updated by advance."""
