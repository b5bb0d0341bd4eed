"""Reference solver: scipy's Radau (implicit, order 5) at tight tolerance.

Used to validate the fast solver, never in the real-time path. The integration is
restarted at the kinks of the directional-valve ramp so the error control never
straddles a discontinuity of the derivative.
"""

from __future__ import annotations

import itertools

import numpy as np

from sim import circuit as c
from sim.solvers.base import Samples, Solver


class ReferenceSolverError(RuntimeError):
    """The reference integration failed (its status message is kept)."""


class ReferenceSolver(Solver):
    def __init__(self, p: np.ndarray, y0: np.ndarray, u: np.ndarray, t_start: float,
                 rate_hz: float, rtol: float = 1e-9):
        super().__init__(p, y0, u, t_start, rate_hz)
        if not 0 < rtol <= 1e-8:
            raise ValueError(f"rtol must be in (0, 1e-8] for a reference, got {rtol!r}")
        self.rtol = rtol
        self.atol = rtol * c.STATE_SCALE
        self.nfev = 0

    def _fun(self, t: float, y: np.ndarray) -> np.ndarray:
        dy = np.empty(c.N_STATE)
        aux = np.empty(c.N_AUX)
        c.rhs(t, y, self.p, self.u, dy, aux)
        self.nfev += 1
        return dy

    def _jac(self, t: float, y: np.ndarray) -> np.ndarray:
        f0 = self._fun(t, y)
        jac = np.empty((c.N_STATE, c.N_STATE))
        c.jacobian(t, np.ascontiguousarray(y), self.p, self.u, f0, jac, c.STATE_SCALE)
        return jac

    def _advance_impl(self, n_samples: int) -> Samples:
        idx = np.arange(self.k + 1, self.k + 1 + n_samples, dtype=np.int64)
        t_out = self.t_start + idx / self.rate_hz
        out_y = np.empty((n_samples, c.N_STATE))
        out_aux = np.empty((n_samples, c.N_AUX))
        if n_samples == 0:
            return Samples(idx, t_out, out_y, out_aux)
        from scipy.integrate import solve_ivp  # 0.3 s to import: only the reference pays it

        t0 = self.t
        kinks = [self.u[c.U_T_CHANGE], self.u[c.U_T_CHANGE] + self.u[c.U_T1]]
        edges = [t0] + [k for k in kinks if t0 < k < t_out[-1]] + [t_out[-1]]
        y = self.y.copy()
        for a, b in itertools.pairwise(edges):
            sel = (t_out > a) & (t_out <= b)
            sol = solve_ivp(self._fun, (a, b), y, method="Radau", rtol=self.rtol,
                            atol=self.atol, jac=self._jac, dense_output=True)
            if not sol.success:
                raise ReferenceSolverError(f"Radau failed at t={sol.t[-1]:.6g} s: {sol.message}")
            out_y[sel] = sol.sol(t_out[sel]).T
            y = sol.y[:, -1].copy()
        dy = np.empty(c.N_STATE)
        aux = np.empty(c.N_AUX)
        for i in range(n_samples):
            c.rhs(t_out[i], np.ascontiguousarray(out_y[i]), self.p, self.u, dy, aux)
            out_aux[i] = aux
        self.y = y
        return Samples(idx, t_out, out_y, out_aux)
