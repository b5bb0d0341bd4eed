"""The operating point before the knock, solved by root finding on the circuit equations.

Unknowns: the ten states and the two adjustment screws a technician turns when setting
up a case: the PRV spring pre-deformation s0 (so that p2V = p20) and the relief valve's
preload (so that p1 = p10). For the paper's reference case the solved s0 equals the
paper's s0 = A_k p2e / c, because the inlet laws are anchored at that point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from prvbench.errors import PrvbenchError
from sim import circuit as c
from sim.derived import Derived, reg_root

NEVER = 1e30  # change time of an input that has not changed
NEWTON_TOL = 1e-12      # max |scaled residual| taken as solved (the check below: 1e-6)
NEWTON_ITERATIONS = 60


class SteadyStateError(PrvbenchError, RuntimeError):
    """No operating point satisfies the case's set points."""


@dataclass(frozen=True)
class SteadyState:
    y: np.ndarray          # state vector, SI
    s0: float              # PRV spring pre-deformation, m
    x_pre_rv: float        # relief spring pre-deformation, m
    q_rv: float            # relief flow, m3/s
    q2: float              # flow leaving the PRV towards the pipe, m3/s
    balance_error: float   # |q0 - q_rv - q2| / q0 (pump flow balance)
    residual: float        # max scaled |dy/dt| at the solution


def inputs_before_knock(d: Derived) -> np.ndarray:
    u = np.zeros(c.N_INPUT)
    u[c.U_Q0] = d.q0
    u[c.U_QD_FROM] = d.q20
    u[c.U_QD_TO] = d.q20
    u[c.U_T_CHANGE] = NEVER
    u[c.U_T1] = d.t1
    return u


def solve_steady_state(d: Derived) -> SteadyState:
    """Solve f(y) = 0 with p2V = p20 and p1 = p10 for y, s0 and the relief preload."""
    u = inputs_before_knock(d)
    hold_p1 = d.p1_constant
    # Unknowns in scaled units; in Fig.5 mode p1 is imposed and the relief valve idles.
    y0 = np.zeros(c.N_STATE)
    y0[c.P1] = d.p10
    q_rv0 = max(d.q0 - d.q20, 1e-9)
    y0[c.XRV] = q_rv0 / (d.kq_rv * reg_root(d.p10, d.dp_lam))
    h_in = (d.q20 / max(d.kq1 * d.A1_x0 * reg_root(d.p10 - d.p20, d.dp_lam), 1e-30)) ** (2 / 3)
    y0[c.X] = -d.l0 - d.h_a * min(h_in * (d.A1_x0 / d.A_a) ** (2 / 3), 1.0)
    y0[c.P2] = d.p20 + d.r_al * d.q20 + d.r_am * d.q20**2
    y0[c.QA] = d.q20
    y0[c.P2V] = d.p20
    idx = [i for i in range(c.N_STATE)
           if not (hold_p1 and i in (c.P1, c.XRV, c.VRV))]
    scale = c.STATE_SCALE
    x_pre0 = d.x_pre_rv_nominal
    if hold_p1:
        y0[c.XRV] = 0.0
    z0 = np.concatenate([y0[idx] / scale[idx], [d.s0_nominal / 1e-3],
                         [] if hold_p1 else [x_pre0 / 1e-3]])

    # The paper fit solves ~2x10^4 operating points: a damped Newton iteration compiled
    # with the circuit (a forward-difference Jacobian, 13 right-hand sides an iteration)
    # takes ~45 us where MINPACK's hybr calling back into Python took ~450 us. hybr
    # stays as the fallback for a start Newton cannot bring in.
    n = len(idx)
    sel = np.array(idx, dtype=np.int64)
    y_try = y0.copy()
    p_try = d.vector(d.s0_nominal, x_pre0)
    dy = np.empty(c.N_STATE)
    aux = np.empty(c.N_AUX)
    m = n + (1 if hold_p1 else 2)
    r = np.empty(m)
    args = (sel, scale[sel], y_try, p_try, u, hold_p1, d.p20, d.p10, dy, aux)
    z = z0.copy()
    how = "Newton"
    try:
        solved = _newton(z, *args, r)
    except np.linalg.LinAlgError:    # a singular Jacobian: no Newton step from here
        solved = False
    if not solved:
        from scipy.optimize import root

        def residual(zz: np.ndarray) -> np.ndarray:
            _residual(zz, *args, r)
            return r.copy()

        sol = root(residual, z0, method="hybr", options={"xtol": 1e-13})
        z, how = sol.x, f"hybr: {' '.join(sol.message.split())}"   # scipy wraps it
    _residual(z, *args, r)            # leaves the kept arrays at the solution
    res = float(np.max(np.abs(r)))
    if not np.isfinite(res) or res > 1e-6:
        raise SteadyStateError(
            f"no operating point for p10={d.p10 / 1e5:g} bar, p20={d.p20 / 1e5:g} bar, "
            f"q20={d.q20 * 6e4:g} l/min (root finder: {how}; residual {res:.2g})")
    y, s0, x_pre = y_try.copy(), float(p_try[c.S0]), float(p_try[c.X_PRE_RV])
    q_rv = 0.0 if hold_p1 else float(aux[c.QRV])
    q2 = float(aux[c.Q1] - aux[c.Q3])
    balance = abs(d.q0 - q_rv - q2) / d.q0 if not hold_p1 else 0.0
    return SteadyState(y=y, s0=s0, x_pre_rv=x_pre, q_rv=q_rv, q2=q2,
                       balance_error=balance, residual=res)


@njit(cache=True)
def _residual(z: np.ndarray, sel: np.ndarray, scale_sel: np.ndarray, y_try: np.ndarray,
              p_try: np.ndarray, u: np.ndarray, hold_p1: bool, p20: float, p10: float,
              dy: np.ndarray, aux: np.ndarray, r: np.ndarray) -> None:
    """r <- the scaled steady-state equations at z (states, then the two screws, in
    mm); y_try and p_try are left at z."""
    n = sel.shape[0]
    for i in range(n):
        y_try[sel[i]] = z[i] * scale_sel[i]
    p_try[c.S0] = z[n] * 1e-3
    if not hold_p1:
        p_try[c.X_PRE_RV] = z[n + 1] * 1e-3
    c.rhs(-1.0, y_try, p_try, u, dy, aux)
    for i in range(n):
        r[i] = dy[sel[i]] * 1e-3 / scale_sel[i]
    r[n] = (y_try[c.P2V] - p20) / 1e5
    if not hold_p1:
        r[n + 1] = (y_try[c.P1] - p10) / 1e5


@njit(cache=True)
def _newton(z: np.ndarray, sel: np.ndarray, scale_sel: np.ndarray, y_try: np.ndarray,
            p_try: np.ndarray, u: np.ndarray, hold_p1: bool, p20: float, p10: float,
            dy: np.ndarray, aux: np.ndarray, r: np.ndarray) -> bool:
    """Damped Newton on :func:`_residual` from z (updated in place): the full step
    while it lowers max |r|, else halved up to 30 times. True once max |r| <=
    NEWTON_TOL; False when it stalls, leaves the finite, or runs out of iterations."""
    m = z.shape[0]
    jac = np.empty((m, m))
    r1 = np.empty(m)
    zt = np.empty(m)
    _residual(z, sel, scale_sel, y_try, p_try, u, hold_p1, p20, p10, dy, aux, r)
    norm = np.max(np.abs(r))
    for _ in range(NEWTON_ITERATIONS):
        if not np.isfinite(norm):
            return False
        if norm <= NEWTON_TOL:
            return True
        for j in range(m):
            h = 1e-7 * max(abs(z[j]), 1.0)
            for i in range(m):
                zt[i] = z[i]
            zt[j] += h
            _residual(zt, sel, scale_sel, y_try, p_try, u, hold_p1, p20, p10, dy, aux, r1)
            for i in range(m):
                jac[i, j] = (r1[i] - r[i]) / h
        step = np.linalg.solve(jac, -r)
        if not np.all(np.isfinite(step)):
            return False
        lam = 1.0
        for _ in range(30):
            for i in range(m):
                zt[i] = z[i] + lam * step[i]
            _residual(zt, sel, scale_sel, y_try, p_try, u, hold_p1, p20, p10, dy, aux, r1)
            trial = np.max(np.abs(r1))
            if trial < norm:
                break
            lam *= 0.5
        else:
            return False
        for i in range(m):
            z[i] = zt[i]
            r[i] = r1[i]
        norm = trial
    return norm <= NEWTON_TOL
