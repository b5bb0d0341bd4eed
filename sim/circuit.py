"""The Fig.2 circuit: one right-hand side, compiled with numba, shared by every solver.

State vector (SI units), index constants below:
  P1   inlet pressure at V1, Pa           XRV, VRV  relief poppet position m, velocity m/s
  X, V PRV spool position m, velocity m/s (x < 0: P->A open; x >= l0: A->T open)
  P2   pressure at PRV port A, Pa         QA  flow in the outlet pipe (eq. 4), m3/s
  P2V  pressure in the cylinder volume V  P3  pressure at PRV port T, Pa
  QT   flow in the tank pipe (eq. 6), m3/s

How regime changes, edges and seats are handled (no chatter, no stall):
  * The three PRV regimes (eqs. 1-3) are one continuous law: each edge's area is zero
    while covered (the overlap -l0 <= x < l0) and grows as h^(3/2) (C1 at h = 0), so
    q and the jet forces are continuous in x and no event is needed.
  * Orifice flows use the regularised root dp / (dp^2 + dp_lam^2)^(1/4) (Hopsan and
    Simscape use the same form): finite slope at dp = 0, no infinite Jacobian.
  * The relief seat and the spool stop are penalty contacts (stiff spring + damper that
    can only push): no impact events, a bounded Jacobian; penetration is microns.
  * The directional-valve ramp q_d(t) (eq. 5) has kinks at known times; the reference
    solver stops at them, the fixed-step solver takes its analytic time derivative.
    q_d is the ramp times the flow regulator's pressure factor (1 above dp_regulator).
  * Cavitation: below 0 bar (gauge) a node's effective bulk modulus falls smoothly
    (as s^2) to a floor at the vapour pressure (-0.95 bar gauge), and below it decays
    exponentially (scale 0.01 bar), so a pressure cannot fall through vacuum: the vapour
    cavity absorbs the outflow (the tank line rings when the A->T edge closes). No
    pressure goes below -1.0 bar gauge (tested in every Fig.4/Fig.6 case); nothing is
    clamped, and the twin reports each pressure's minimum.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# --- state indices ---------------------------------------------------------------
P1, XRV, VRV, X, V, P2, QA, P2V, P3, QT = range(10)
N_STATE = 10
STATE_NAMES = ("p1", "x_rv", "v_rv", "x", "v", "p2", "q_a", "p2v", "p3", "q_t")
STATE_UNITS = ("Pa", "m", "m/s", "m", "m/s", "Pa", "m3/s", "Pa", "Pa", "m3/s")
# Typical magnitudes: Jacobian perturbations and tolerances scale by these.
STATE_SCALE = np.array([1e6, 1e-4, 1e-2, 1e-4, 1e-2, 1e6, 1e-4, 1e6, 1e5, 1e-4])

# --- auxiliary outputs (computed from the state) ---------------------------------
Q1, Q3, QRV, QD = range(4)
N_AUX = 4
AUX_NAMES = ("q1", "q3", "q_rv", "q_d")

# --- parameter vector indices (all SI) --------------------------------------------
(K_OIL, DP_LAM, V1, V2, V2V, V3,
 A_K, C_SPRING, S0, M_EFF, R_D_AK2, L0, A_SEG_A, A_SEG_B, SEG_H_A, SEG_H_B, PERIM,
 KQ1, KJ1, KQ2, KJ2, X_STOP,
 A_RV, KQ_RV, K_RV, X_PRE_RV, M_RV, B_RV, K_CONTACT, B_CONTACT,
 R_AL, R_AM, L_A, R_TL, R_TM, L_T,
 TWO_WAY, R_THROTTLE, P1_CONST, DP_REGULATOR, K_TANK,
 F_COULOMB, B_FRICTION, AIR) = range(44)
N_PARAM = 44
V_STICK = 5e-3      # m/s: Coulomb friction is smoothed as F_c tanh(v / V_STICK)
P_ATM = 1.0e5       # Pa absolute at 0 bar gauge

# --- input vector indices (may change between chunks) -----------------------------
# q_d(t) = QD_FROM + (QD_TO - QD_FROM) * clip((t - T_CHANGE) / T1_RAMP, 0, 1)
U_Q0, U_QD_FROM, U_QD_TO, U_T_CHANGE, U_T1 = range(5)
N_INPUT = 5


@njit(cache=True, inline="always")
def reg_root(dp: float, dp_lam: float) -> float:
    """sqrt(|dp|) sign(dp), laminar-regularised below dp_lam."""
    return dp / np.sqrt(np.sqrt(dp * dp + dp_lam * dp_lam))


@njit(cache=True, inline="always")
def segment_area(h: float, h_max: float, a_full: float, perimeter: float) -> float:
    """Section 3.1 area law: notch segments ~h^(3/2) up to h_max, then full periphery."""
    if h <= 0.0:
        return 0.0
    if h < h_max:
        r = h / h_max
        return a_full * r * np.sqrt(r)
    return a_full + perimeter * (h - h_max)


@njit(cache=True, inline="always")
def q_demand(t: float, u: np.ndarray) -> float:
    """Flow through directional valve 3 (eq. 5): a linear ramp over t1 from a change time."""
    s = (t - u[U_T_CHANGE]) / u[U_T1]
    if s <= 0.0:
        return u[U_QD_FROM]
    if s >= 1.0:
        return u[U_QD_TO]
    return u[U_QD_FROM] + (u[U_QD_TO] - u[U_QD_FROM]) * s


@njit(cache=True, inline="always")
def dq_demand_dt(t: float, u: np.ndarray) -> float:
    s = (t - u[U_T_CHANGE]) / u[U_T1]
    if s < 0.0 or s >= 1.0:
        return 0.0
    return (u[U_QD_TO] - u[U_QD_FROM]) / u[U_T1]


P_VAPOUR = -0.95e5  # Pa gauge
P_GAS = 0.0        # Pa gauge: below this, released air softens the oil
K_FLOOR = 0.05     # stiffness left at the vapour pressure ...
VAPOUR_SCALE = 5e3  # ... and its exponential decay below it, Pa (a vapour cavity)
# where the s^2 law meets the floor: s^2 = K_FLOOR
P_V_FLOOR = P_VAPOUR + (P_GAS - P_VAPOUR) * K_FLOOR ** 0.5


@njit(cache=True, inline="always")
def log_modulus_slope(p: float) -> float:
    """d ln(K_eff) / dp of :func:`node_modulus` (1/Pa): 0 outside the cavitation band."""
    if p >= P_GAS:
        return 0.0
    if p <= P_V_FLOOR:
        return 1.0 / VAPOUR_SCALE
    return 2.0 / (p - P_VAPOUR)


@njit(cache=True, inline="always")
def regulator_factor(p2v: float, dp_min: float, dp_lam: float) -> float:
    """Flow regulator 4: it holds its set flow while its pressure drop exceeds dp_min and
    acts as an orifice below, so a drained cylinder cannot be pumped below vacuum."""
    f = reg_root(p2v, dp_lam) / np.sqrt(dp_min)
    return f if f < 1.0 else 1.0


@njit(cache=True, inline="always")
def with_air(p: float, k_oil: float, air: float) -> float:
    """Bulk modulus of oil carrying entrained air: volume fraction ``air`` at 0 bar gauge,
    compressed isothermally (1/K_eff = 1/K + air p_atm / (p + p_atm)^2); 0: the oil's K."""
    if air <= 0.0:
        return k_oil
    pa = (p if p > 0.0 else 0.0) + P_ATM
    return 1.0 / (1.0 / k_oil + air * P_ATM / (pa * pa))


@njit(cache=True, inline="always")
def node_modulus(p: float, k_oil: float) -> float:
    """Effective bulk modulus of a node: K above P_GAS, falling as s^2 to 0 at P_VAPOUR."""
    if p >= P_GAS:
        return k_oil
    if p <= P_V_FLOOR:
        return K_FLOOR * k_oil * np.exp((p - P_V_FLOOR) / VAPOUR_SCALE)
    s = (p - P_VAPOUR) / (P_GAS - P_VAPOUR)
    return k_oil * s * s


@njit(cache=True)
def rhs(t: float, y: np.ndarray, p: np.ndarray, u: np.ndarray,
        dy: np.ndarray, aux: np.ndarray) -> None:
    """dy/dt of the Fig.2 circuit; also fills ``aux`` with the flows q1, q3, q_rv, q_d."""
    p1 = y[P1]
    xrv = y[XRV]
    vrv = y[VRV]
    x = y[X]
    v = y[V]
    p2 = y[P2]
    qa = y[QA]
    p2v = y[P2V]
    p3 = y[P3]
    qt = y[QT]
    k_oil = p[K_OIL]
    dpl = p[DP_LAM]

    # Eq. 1 and section 3.1: the two control edges of the three-way PRV.
    a1 = segment_area(-x - p[L0], p[SEG_H_A], p[A_SEG_A], p[PERIM])      # P->A, m2
    a2 = 0.0
    if p[TWO_WAY] == 0.0:
        a2 = segment_area(x - p[L0], p[SEG_H_B], p[A_SEG_B], p[PERIM])   # A->T, m2
    dp12 = p1 - p2
    dp23 = p2 - p3
    q1 = p[KQ1] * a1 * reg_root(dp12, dpl)        # Cd1 A1 sqrt(2 dp12 / rho), m3/s
    q3 = p[KQ2] * a2 * reg_root(dp23, dpl)        # Cd2 A2 sqrt(2 dp23 / rho), m3/s
    # Eq. 3: jet forces, each closing its open edge, N.
    fj1 = p[KJ1] * a1 * dp12                      # A_h1(x) p12, pushes +x
    fj2 = p[KJ2] * a2 * dp23                      # A_h2(x) p23, pushes -x
    # Spool stroke stop (penalty contact, pushes back only).
    f_stop = 0.0
    if x > p[X_STOP]:
        f_stop = -p[K_CONTACT] * (x - p[X_STOP]) - p[B_CONTACT] * v
        if f_stop > 0.0:
            f_stop = 0.0
    # Eq. 2 with p_a = p2 - r_d A_k v - L_d A_k a (L_d A_k^2 folded into M_EFF), N. The
    # spring chamber of this direct-operated valve drains to port T (Fig.1a): its
    # pressure p3 acts on the spool's spring end, A_k p_spring = A_k p3.
    f_spool = (p[A_K] * (p2 - p3) - (p[R_D_AK2] + p[B_FRICTION]) * v
               - p[C_SPRING] * (p[S0] + x) + fj1 - fj2 + f_stop)
    if p[F_COULOMB] != 0.0:   # spool friction: the paper (F_f) and the twin neglect it
        f_spool -= p[F_COULOMB] * np.tanh(v / V_STICK)

    # Relief valve 1 (ref. [5]): poppet on a seat, opening = x_rv, flow to tank.
    hrv = xrv if xrv > 0.0 else 0.0
    qrv = p[KQ_RV] * hrv * reg_root(p1, dpl)
    f_seat = 0.0
    if xrv < 0.0:
        f_seat = -p[K_CONTACT] * xrv - p[B_CONTACT] * vrv
        if f_seat < 0.0:
            f_seat = 0.0
    f_rv = p[A_RV] * p1 - p[K_RV] * (p[X_PRE_RV] + xrv) - p[B_RV] * vrv + f_seat

    qd = q_demand(t, u) * regulator_factor(p2v, p[DP_REGULATOR], dpl)
    q_thr = 0.0
    if p[TWO_WAY] != 0.0:
        q_thr = p2v / p[R_THROTTLE]               # section 4: throttle to tank

    if p[P1_CONST] != 0.0:                        # Fig.5: p1 held at p10
        dy[P1] = 0.0
        dy[XRV] = 0.0
        dy[VRV] = 0.0
    else:
        dy[P1] = node_modulus(p1, with_air(p1, k_oil, p[AIR])) / p[V1] * (
            u[U_Q0] - qrv - q1)                                                  # inlet volume V1
        dy[XRV] = vrv
        dy[VRV] = f_rv / p[M_RV]
    dy[X] = v
    dy[V] = f_spool / p[M_EFF]
    # Port A node: V2/K dp2/dt = q1 - q3 - A_k dx/dt - q_a (eq. 1's q2 = q1 - q3 - A_k x').
    dy[P2] = node_modulus(p2, with_air(p2, k_oil, p[AIR])) / p[V2] * (
        q1 - q3 - p[A_K] * v - qa)
    # Eq. 4: L_p dq/dt = p2 - p2V - r_pl q - r_pm q|q|.
    dy[QA] = (p2 - p2v - p[R_AL] * qa - p[R_AM] * qa * abs(qa)) / p[L_A]
    # Eq. 5: V/K dp2V/dt = q - q_d (V includes half the pipe's own oil).
    dy[P2V] = node_modulus(p2v, with_air(p2v, k_oil, p[AIR])) / p[V2V] * (qa - qd - q_thr)
    # Port T node and eq. 6: p3 = r_pT,l q + r_pT,m q|q| + L_pT dq/dt.
    dy[P3] = node_modulus(p3, p[K_TANK]) / p[V3] * (q3 - qt)   # low-pressure line: K_tank
    dy[QT] = (p3 - p[R_TL] * qt - p[R_TM] * qt * abs(qt)) / p[L_T]

    aux[Q1] = q1
    aux[Q3] = q3
    aux[QRV] = qrv
    aux[QD] = qd


@njit(cache=True)
def jacobian(t: float, y: np.ndarray, p: np.ndarray, u: np.ndarray, f0: np.ndarray,
             jac: np.ndarray, scale: np.ndarray) -> None:
    """Forward-difference Jacobian d f / d y into ``jac`` (f0 = f(t, y) given)."""
    n = y.shape[0]
    yp = y.copy()
    f1 = np.empty(n)
    aux = np.empty(N_AUX)
    for j in range(n):
        d = 1.5e-8 * max(abs(y[j]), scale[j])
        yp[j] = y[j] + d
        rhs(t, yp, p, u, f1, aux)
        for i in range(n):
            jac[i, j] = (f1[i] - f0[i]) / d
        yp[j] = y[j]


def evaluate(t: float, y: np.ndarray, p: np.ndarray, u: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Python-side convenience: (dy/dt, aux) at one point."""
    dy = np.empty(N_STATE)
    aux = np.empty(N_AUX)
    rhs(t, np.ascontiguousarray(y, dtype=np.float64), p, u, dy, aux)
    return dy, aux
