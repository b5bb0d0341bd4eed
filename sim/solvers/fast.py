"""Fast fixed-step solver: the two-stage Rosenbrock-W method ROS2 (Verwer et al. 1999).

Why this scheme: it is linearly implicit (one LU of W = I - gamma h J per Jacobian
refresh, no Newton iteration), L-stable for the stiff parts (bulk modulus over cm3
volumes, penalty contacts) and second order for *any* W, so the Jacobian can be
refreshed only every few steps while staying accurate. Step size and Jacobian refresh
are tied to the global step index, so chunked advance equals one long advance.
The whole loop runs compiled (numba): per step two right-hand sides and two products
with W's inverse, which is kept from each factorisation (a matrix-vector product is
cheaper than two triangular solves with pivoting).

Accuracy envelope: validated against the Radau reference on the knock transients
(tests/test_solvers.py, tests/benchmarks/twin.py). Violent cavitation (the directional
valve reopened within a few ms, draining V to vacuum) changes the effective bulk
modulus twentyfold within one step; the solver stays bounded there but does not follow
the reference closely. Reopen the valve over tens of ms (``set_valve(..., t_ramp=)``).

    W k1 = f(t_n, y_n) + gamma h f_t
    W k2 = f(t_n + h, y_n + h k1) - 2 k1 - gamma h f_t
    y_{n+1} = y_n + 3/2 h k1 + 1/2 h k2,    gamma = 1 + 1/sqrt(2)
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim import circuit as c
from sim.solvers.base import Samples, Solver
from sim.solvers.linalg import lu_factor, lu_inverse, mat_vec

GAMMA = 1.0 + 1.0 / math.sqrt(2.0)
CAVITATION_WATCH_PA = 2e5


@njit(cache=True)
def _build_w(w: np.ndarray, jac: np.ndarray, gh: float, factor: float, diag: float,
             diag_ref: float) -> None:
    """W = I - gamma h J, with row P3 of J scaled by ``factor`` and its diagonal
    d ln K/dp term replaced (``diag`` now, ``diag_ref`` when J was taken)."""
    n = w.shape[0]
    for i in range(n):
        f = factor if i == c.P3 else 1.0
        for k in range(n):
            w[i, k] = -gh * jac[i, k] * f
        w[i, i] += 1.0
    w[c.P3, c.P3] -= gh * (diag - diag_ref * factor)


@njit(cache=True, nogil=True)  # the live twin's thread must not hold the loop's GIL
def _ros2_run(y: np.ndarray, t_start: float, step0: int, n_samples: int, n_sub: int,
              h: float, p: np.ndarray, u: np.ndarray, jac_every: int,
              w: np.ndarray, piv: np.ndarray, jac: np.ndarray, scale: np.ndarray,
              ref: np.ndarray, winv: np.ndarray, out_y: np.ndarray,
              out_aux: np.ndarray) -> None:
    n = y.shape[0]
    f0 = np.empty(n)
    f1 = np.empty(n)
    k1 = np.empty(n)
    k2 = np.empty(n)
    y1 = np.empty(n)
    tmp = np.empty(n)
    aux = np.empty(c.N_AUX)
    gh = GAMMA * h
    step = step0
    for s in range(n_samples):
        for _j in range(n_sub):
            t = t_start + step * h
            c.rhs(t, y, p, u, f0, aux)
            if _j == 0 and s > 0:
                # f0 was just evaluated at the previous sample's state: its flows are
                # that sample's auxiliary outputs (saves one right-hand side per sample).
                for i in range(c.N_AUX):
                    out_aux[s - 1, i] = aux[i]
            # Refresh J every jac_every steps, and every step while a main node is near
            # cavitation, where the effective bulk modulus changes by orders of magnitude.
            low = min(y[c.P1], min(y[c.P2], y[c.P2V])) < CAVITATION_WATCH_PA
            if low or step % jac_every == 0:
                c.jacobian(t, y, p, u, f0, jac, scale)
                ref[0] = c.node_modulus(y[c.P3], p[c.K_TANK])
                ref[1] = c.log_modulus_slope(y[c.P3]) * f0[c.P3]
                ref[2] = ref[0]
                _build_w(w, jac, gh, 1.0, 0.0, ref[1])
                lu_factor(w, piv)
                lu_inverse(w, piv, winv)
            elif y[c.P3] < c.P_GAS or ref[0] < p[c.K_TANK]:
                # The port-T node cavitates: its row of J scales with the effective bulk
                # modulus, which changes by orders of magnitude within a few steps. Rescale
                # that row (and its d ln K / dp term) instead of a full refresh, whenever
                # the modulus moved by more than 10 % since W was last factored.
                k_now = c.node_modulus(y[c.P3], p[c.K_TANK])
                if abs(k_now - ref[2]) > 0.1 * ref[2]:
                    diag = c.log_modulus_slope(y[c.P3]) * f0[c.P3]
                    _build_w(w, jac, gh, k_now / ref[0], diag, ref[1])
                    lu_factor(w, piv)
                    lu_inverse(w, piv, winv)
                    ref[2] = k_now
            # Explicit time dependence: only q_d(t) in the cylinder equation (eq. 5).
            ft = (-c.node_modulus(y[c.P2V], p[c.K_OIL]) / p[c.V2V] * c.dq_demand_dt(t, u)
                  * c.regulator_factor(y[c.P2V], p[c.DP_REGULATOR], p[c.DP_LAM]))
            for i in range(n):
                k1[i] = f0[i]
            k1[c.P2V] += gh * ft
            mat_vec(winv, k1, tmp)          # k1 <- W^-1 k1
            for i in range(n):
                k1[i] = tmp[i]
            for i in range(n):
                y1[i] = y[i] + h * k1[i]
            c.rhs(t + h, y1, p, u, f1, aux)
            for i in range(n):
                k2[i] = f1[i] - 2.0 * k1[i]
            k2[c.P2V] -= gh * ft
            mat_vec(winv, k2, tmp)
            for i in range(n):
                k2[i] = tmp[i]
            for i in range(n):
                y[i] += h * (1.5 * k1[i] + 0.5 * k2[i])
            step += 1
        for i in range(n):
            out_y[s, i] = y[i]
    if n_samples > 0:
        c.rhs(t_start + step * h, y, p, u, f0, aux)
        for i in range(c.N_AUX):
            out_aux[n_samples - 1, i] = aux[i]


class FastSolver(Solver):
    """ROS2 at a fixed internal step of ``1 / (rate_hz * substeps)``.

    ``substeps`` internal steps per output sample (default: as many as keep the step at
    or below ``max_step`` s); ``jac_every`` steps between Jacobian refreshes.
    """

    def __init__(self, p: np.ndarray, y0: np.ndarray, u: np.ndarray, t_start: float,
                 rate_hz: float, max_step: float = 55e-6, substeps: int | None = None,
                 jac_every: int = 32):
        super().__init__(p, y0, u, t_start, rate_hz)
        if substeps is None:
            substeps = max(1, math.ceil(1.0 / (rate_hz * max_step) - 1e-9))
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if jac_every < 1:
            raise ValueError(f"jac_every must be >= 1, got {jac_every}")
        self.substeps = int(substeps)
        self.h = 1.0 / (rate_hz * self.substeps)
        self.jac_every = int(jac_every)
        self._w = np.eye(c.N_STATE)
        self._piv = np.zeros(c.N_STATE, dtype=np.int64)
        self._jac = np.zeros((c.N_STATE, c.N_STATE))
        self._scale = c.STATE_SCALE.copy()
        # port-T modulus and d lnK/dp term at the last J, modulus at the last factorisation
        self._ref = np.array([p[c.K_TANK], 0.0, p[c.K_TANK]])
        self._winv = np.eye(c.N_STATE)     # W^-1, kept from each factorisation

    def _advance_impl(self, n_samples: int) -> Samples:
        out_y = np.empty((n_samples, c.N_STATE))
        out_aux = np.empty((n_samples, c.N_AUX))
        step0 = self.k * self.substeps
        if n_samples:
            _ros2_run(self.y, self.t_start, step0, n_samples, self.substeps, self.h, self.p,
                      self.u, self.jac_every, self._w, self._piv, self._jac, self._scale,
                      self._ref, self._winv, out_y, out_aux)
        idx = np.arange(self.k + 1, self.k + 1 + n_samples, dtype=np.int64)
        return Samples(idx, self.t_start + idx / self.rate_hz, out_y, out_aux)


_warm = False


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel of the fast solver now, once
    per process.

    The first call in a fresh environment compiles for several seconds; a real-time
    loop must do it before its clock starts, never inside a read."""
    global _warm
    if _warm:
        return
    from sim.simulation import prepare

    _, ss, p, u = prepare()
    s = FastSolver(p, ss.y, u, 0.0, 10_000.0)
    s.knock(0.0)
    s.advance(2)
    _warm = True
