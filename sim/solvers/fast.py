"""Fast fixed-step solver: the two-stage Rosenbrock-W method ROS2 (Verwer et al. 1999).

Why this scheme: it is linearly implicit (one inversion of W = I - gamma h J per
Jacobian refresh, no Newton iteration), L-stable for the stiff parts (bulk modulus over cm3
volumes, penalty contacts) and second order for *any* W, so the Jacobian can be
refreshed only every few steps while staying accurate. The whole loop runs compiled
(numba): per step two right-hand sides and two products with W's inverse, which is kept
(transposed, see sim.solvers.linalg) from each factorisation.

Two step sizes on the output grid: the fine step (<= 55 us) and, where the solution is
smooth, one coarse step per sample (<= 110 us), accepted only while its local error
estimate h/2 |k1 + k2| (the distance to the embedded first-order solution), scaled by
each state's typical magnitude, stays below ``tol``; a rejected sample is redone on the
fine step. The estimate is first order, so pessimistic: ``tol`` 3e-3 (30 mbar, 0.3 um
of spool travel per step) leaves the deviation from Radau where 1e-4 had it, set by the
fine steps through the knock, with 86 % of samples coarse instead of 72 %. A J older
than 32 steps is refreshed before a fine step, one older than 128 before a coarse step:
in the quiet stretches J ages slowly, and a rejected coarse sample brings the fine step
back with a fresh J. W's inverse is kept for each step size and refactored only when a
step needs it. Every decision depends on the state carried between calls, so chunked
advance equals one long advance.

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
from collections.abc import Mapping
from types import MappingProxyType

import numpy as np
from numba import njit

from sim import circuit as c
from sim.solvers.base import Samples, Solver
from sim.solvers.linalg import invert, mat_vec_t

GAMMA = 1.0 + 1.0 / math.sqrt(2.0)
# Settings where the solver's own error must stay far below the noise it is compared
# with: the simulated rig's plant (the world must not share the twin's shortcuts) and
# calibration (its intervals are only honest if the model's numerical error is not in
# the residual). The quiet stretches' coarse steps as the twin had them before its
# looser defaults: local error 1e-4, J every 32 steps on either step.
PRECISE: Mapping[str, float] = MappingProxyType({"tol": 1e-4, "jac_every_coarse": 32})
CAVITATION_WATCH_PA = 2e5


@njit(cache=True)
def _build_w_t(w_t: np.ndarray, jac: np.ndarray, gh: float, factor: float, diag: float,
               diag_ref: float) -> None:
    """W's transpose, W = I - gamma h J, with row P3 of J scaled by ``factor`` and its
    diagonal d ln K/dp term replaced (``diag`` now, ``diag_ref`` when J was taken)."""
    for i in range(c.N_STATE):
        f = factor if i == c.P3 else 1.0
        for k in range(c.N_STATE):
            w_t[k, i] = -gh * jac[i, k] * f
        w_t[i, i] += 1.0
    w_t[c.P3, c.P3] -= gh * (diag - diag_ref * factor)


# integer solver state kept between chunks (chunked advance equals one long advance)
ST_SINCE_J, ST_HOLD, ST_FINE, ST_COARSE, ST_REJECTED, ST_OK_F, ST_OK_C, ST_NJ, ST_NRHS = range(9)
N_ST = 9
# samples taken on the fine step after a coarse step was rejected before trying again
FINE_HOLD_SAMPLES = 20


@njit(cache=True)
def _factor(w: np.ndarray, jac: np.ndarray, ref: np.ndarray, gh: float,
            winv_t: np.ndarray) -> None:
    """winv_t <- ((I - gh J)^-1)^T with the port-T row's current scaling (ref[3], ref[4]);
    ``w`` is scratch."""
    _build_w_t(w, jac, gh, ref[3], ref[4], ref[1])
    invert(w, winv_t)


@njit(cache=True, nogil=True)  # the live twin's thread must not hold the loop's GIL
def _ros2_run(y: np.ndarray, t_start: float, k0: int, n_samples: int, n_fine: int,
              n_coarse: int, rate_hz: float, tol: float, p: np.ndarray, u: np.ndarray,
              jac_every: int, jac_every_coarse: int, w: np.ndarray,
              jac: np.ndarray, scale: np.ndarray, ref: np.ndarray, winv_f: np.ndarray,
              winv_c: np.ndarray, st: np.ndarray, out_y: np.ndarray, out_aux: np.ndarray) -> None:
    n = y.shape[0]
    f0 = np.empty(n)
    f1 = np.empty(n)
    k1 = np.empty(n)
    k2 = np.empty(n)
    y1 = np.empty(n)
    tmp = np.empty(n)
    y_save = np.empty(n)
    inv_scale = 1.0 / c.STATE_SCALE
    aux = np.empty(c.N_AUX)
    period = 1.0 / rate_hz
    since_j = st[ST_SINCE_J]
    hold = st[ST_HOLD]
    ok_f = st[ST_OK_F]
    ok_c = st[ST_OK_C]
    s = 0
    coarse = False
    j = 0                     # step within the sample
    n_sub = n_fine
    while s < n_samples:
        if j == 0:
            coarse = n_coarse < n_fine and hold <= 0
            n_sub = n_coarse if coarse else n_fine
            if coarse:
                for i in range(n):
                    y_save[i] = y[i]
        h = period / n_sub
        gh = GAMMA * h
        t = t_start + (k0 + s) * period + j * h
        c.rhs(t, y, p, u, f0, aux)
        st[ST_NRHS] += 1
        if j == 0 and s > 0:
            # f0 at the previous sample's state: its flows are that sample's auxiliary
            # outputs (saves one right-hand side per sample)
            for i in range(c.N_AUX):
                out_aux[s - 1, i] = aux[i]
        # Refresh J once it is jac_every steps old before a fine step (jac_every_coarse
        # before a coarse one), and every step while a main node is near cavitation,
        # where the effective bulk modulus changes by orders of magnitude.
        low = min(y[c.P1], min(y[c.P2], y[c.P2V])) < CAVITATION_WATCH_PA
        if low or since_j >= (jac_every_coarse if coarse else jac_every):
            c.jacobian(t, y, p, u, f0, jac, scale)
            ref[0] = c.node_modulus(y[c.P3], p[c.K_TANK])
            ref[1] = c.log_modulus_slope(y[c.P3]) * f0[c.P3]
            ref[2] = ref[0]
            ref[3] = 1.0
            ref[4] = 0.0
            since_j = 0
            ok_f = 0
            ok_c = 0
            st[ST_NJ] += 1
            st[ST_NRHS] += n
        elif y[c.P3] < c.P_GAS or ref[0] < p[c.K_TANK]:
            # The port-T node cavitates: its row of J scales with the effective bulk
            # modulus, which changes by orders of magnitude within a few steps. Rescale
            # that row (and its d ln K / dp term) instead of a full refresh, whenever
            # the modulus moved by more than 10 % since W was last factored.
            k_now = c.node_modulus(y[c.P3], p[c.K_TANK])
            if abs(k_now - ref[2]) > 0.1 * ref[2]:
                ref[3] = k_now / ref[0]
                ref[4] = c.log_modulus_slope(y[c.P3]) * f0[c.P3]
                ref[2] = k_now
                ok_f = 0
                ok_c = 0
        if coarse:
            if ok_c == 0:
                _factor(w, jac, ref, gh, winv_c)
                ok_c = 1
            winv = winv_c
        else:
            if ok_f == 0:
                _factor(w, jac, ref, gh, winv_f)
                ok_f = 1
            winv = winv_f
        # Explicit time dependence: only q_d(t) in the cylinder equation (eq. 5).
        ft = (-c.node_modulus(y[c.P2V], p[c.K_OIL]) / p[c.V2V] * c.dq_demand_dt(t, u)
              * c.regulator_factor(y[c.P2V], p[c.DP_REGULATOR], p[c.DP_LAM]))
        for i in range(n):
            tmp[i] = f0[i]
        tmp[c.P2V] += gh * ft
        mat_vec_t(winv, tmp, k1)        # k1 <- W^-1 (f0 + gamma h f_t)
        for i in range(n):
            y1[i] = y[i] + h * k1[i]
        c.rhs(t + h, y1, p, u, f1, aux)
        st[ST_NRHS] += 1
        for i in range(n):
            tmp[i] = f1[i] - 2.0 * k1[i]
        tmp[c.P2V] -= gh * ft
        mat_vec_t(winv, tmp, k2)
        if coarse:
            # local error: the distance to the embedded first-order solution y + h k1
            err = 0.0
            for i in range(n):
                err = max(err, abs(0.5 * h * (k1[i] + k2[i])) * inv_scale[i])
            if err > tol:     # redo this sample on the fine step, and hold it a while
                for i in range(n):
                    y[i] = y_save[i]
                st[ST_REJECTED] += 1
                hold = FINE_HOLD_SAMPLES
                j = 0
                continue
        for i in range(n):
            y[i] += h * (1.5 * k1[i] + 0.5 * k2[i])
        since_j += 1          # accepted steps only: a rejection does not shift J's schedule
        j += 1
        if j == n_sub:
            j = 0
            for i in range(n):
                out_y[s, i] = y[i]
            if coarse:
                st[ST_COARSE] += 1
            else:
                st[ST_FINE] += 1
                hold -= 1
            s += 1
    st[ST_SINCE_J] = since_j
    st[ST_HOLD] = hold
    st[ST_OK_F] = ok_f
    st[ST_OK_C] = ok_c
    if n_samples > 0:
        c.rhs(t_start + (k0 + n_samples) * period, y, p, u, f0, aux)
        st[ST_NRHS] += 1
        for i in range(c.N_AUX):
            out_aux[n_samples - 1, i] = aux[i]


class FastSolver(Solver):
    """ROS2 on a fixed grid of ``substeps`` internal steps per output sample (as many as
    keep the step at or below ``max_step`` s), and, where the solution is smooth, one
    coarse step per sample (``coarse_max_step``).

    The coarse step is taken only while its local error estimate, scaled by each state's
    typical magnitude, stays below ``tol``; a rejected sample is redone on the fine grid,
    which then holds for ``FINE_HOLD_SAMPLES``. Knocks and valve changes run on the fine
    step, the quiet stretches between them at half the cost. ``jac_every`` fine steps, or
    ``jac_every_coarse`` coarse ones, between Jacobian refreshes. ``coarse_max_step=None``
    keeps every sample on the fine grid.
    """

    def __init__(self, p: np.ndarray, y0: np.ndarray, u: np.ndarray, t_start: float,
                 rate_hz: float, max_step: float = 55e-6, substeps: int | None = None,
                 jac_every: int = 32, coarse_max_step: float | None = 110e-6,
                 tol: float = 3e-3, jac_every_coarse: int = 128):
        super().__init__(p, y0, u, t_start, rate_hz)
        if substeps is None:
            substeps = max(1, math.ceil(1.0 / (rate_hz * max_step) - 1e-9))
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if jac_every < 1 or jac_every_coarse < 1:
            raise ValueError(f"jac_every and jac_every_coarse must be >= 1, got {jac_every} "
                             f"and {jac_every_coarse}")
        if not tol > 0:
            raise ValueError(f"tol must be > 0, got {tol}")
        self.substeps = int(substeps)
        self.coarse_substeps = self.substeps if coarse_max_step is None else min(
            self.substeps, max(1, math.ceil(1.0 / (rate_hz * coarse_max_step) - 1e-9)))
        self.h = 1.0 / (rate_hz * self.substeps)
        self.jac_every = int(jac_every)
        self.jac_every_coarse = int(jac_every_coarse)
        self.tol = float(tol)
        self._w = np.eye(c.N_STATE)
        self._jac = np.zeros((c.N_STATE, c.N_STATE))
        self._scale = c.STATE_SCALE.copy()
        # port-T modulus and d lnK/dp term at the last J, modulus at the last scaling,
        # the row's scale factor and d lnK/dp term now
        self._ref = np.array([p[c.K_TANK], 0.0, p[c.K_TANK], 1.0, 0.0])
        self._winv_f = np.eye(c.N_STATE)     # W^-1 (transposed) for each step size, kept
        self._winv_c = np.eye(c.N_STATE)     # from each factorisation
        self._st = np.zeros(N_ST, dtype=np.int64)
        self._st[ST_SINCE_J] = 1 << 40       # the first step takes a Jacobian

    @property
    def stats(self) -> dict[str, int]:
        """Work so far: samples on the fine and coarse step, rejected coarse samples,
        Jacobians and right-hand-side evaluations (those of the Jacobians included)."""
        st = self._st
        return {"fine_samples": int(st[ST_FINE]), "coarse_samples": int(st[ST_COARSE]),
                "rejected_samples": int(st[ST_REJECTED]), "jacobians": int(st[ST_NJ]),
                "rhs_evaluations": int(st[ST_NRHS])}

    def _advance_impl(self, n_samples: int) -> Samples:
        out_y = np.empty((n_samples, c.N_STATE))
        out_aux = np.empty((n_samples, c.N_AUX))
        if n_samples:
            _ros2_run(self.y, self.t_start, self.k, n_samples, self.substeps,
                      self.coarse_substeps, self.rate_hz, self.tol, self.p, self.u,
                      self.jac_every, self.jac_every_coarse, self._w, self._jac,
                      self._scale, self._ref, self._winv_f, self._winv_c, self._st, out_y, out_aux)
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
