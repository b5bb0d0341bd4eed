"""The operating point before the knock, solved by root finding on the circuit equations.

Unknowns: the ten states and the two adjustment screws a technician turns when setting
up a case: the PRV spring pre-deformation s0 (so that p2V = p20) and the relief valve's
preload (so that p1 = p10). For the paper's reference case the solved s0 equals the
paper's s0 = A_k p2e / c, because the inlet laws are anchored at that point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import root

from prvbench.errors import PrvbenchError
from sim import circuit as c
from sim.derived import Derived, reg_root

NEVER = 1e30  # change time of an input that has not changed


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

    # The root finder calls this ~20 times per case (the paper fit: ~10^5 times), so
    # the parameter vector is built once with only the two screws set per call, and
    # the kernel writes into kept arrays: the same arithmetic, a third of the time.
    n = len(idx)
    sel = np.array(idx)
    scale_sel = scale[sel]
    y_try = y0.copy()
    p_try = d.vector(d.s0_nominal, x_pre0)
    dy = np.empty(c.N_STATE)
    aux = np.empty(c.N_AUX)

    def residual(z: np.ndarray) -> np.ndarray:
        y_try[sel] = z[:n] * scale_sel
        p_try[c.S0] = z[n] * 1e-3
        if not hold_p1:
            p_try[c.X_PRE_RV] = z[n + 1] * 1e-3
        c.rhs(-1.0, y_try, p_try, u, dy, aux)
        r = np.empty(n + (1 if hold_p1 else 2))
        r[:n] = dy[sel] * 1e-3 / scale_sel
        r[n] = (y_try[c.P2V] - d.p20) / 1e5
        if not hold_p1:
            r[n + 1] = (y_try[c.P1] - d.p10) / 1e5
        return r

    sol = root(residual, z0, method="hybr", options={"xtol": 1e-13})
    res = float(np.max(np.abs(residual(sol.x))))  # leaves the kept arrays at the solution
    if not np.isfinite(res) or res > 1e-6:
        raise SteadyStateError(
            f"no operating point for p10={d.p10 / 1e5:g} bar, p20={d.p20 / 1e5:g} bar, "
            f"q20={d.q20 * 6e4:g} l/min (root finder: {sol.message.strip()}; "
            f"residual {res:.2g})")
    y, s0, x_pre = y_try.copy(), float(p_try[c.S0]), float(p_try[c.X_PRE_RV])
    q_rv = 0.0 if hold_p1 else float(aux[c.QRV])
    q2 = float(aux[c.Q1] - aux[c.Q3])
    balance = abs(d.q0 - q_rv - q2) / d.q0 if not hold_p1 else 0.0
    return SteadyState(y=y, s0=s0, x_pre_rv=x_pre, q_rv=q_rv, q2=q2,
                       balance_error=balance, residual=res)
