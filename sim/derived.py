"""Quantities derived from the parameter file and a case, and the kernel's parameter vector.

Every derived value is computed here, once, with the paper's symbol in its name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from sim import circuit as c
from sim.case import Case
from sim.parameters import ParameterError, Parameters
from sim.units import BAR, CM3, LPM


def reg_root(dp: float, dp_lam: float) -> float:
    """Same regularised root as the kernel (sim.circuit.reg_root)."""
    return dp / (dp * dp + dp_lam * dp_lam) ** 0.25


def segment_full_area(coeff: float, n: float, r0: float, h: float) -> float:
    """Section 3.1: n notches, each a circle segment ~ coeff sqrt(2 r0) h^(3/2), m2."""
    return n * coeff * math.sqrt(2.0 * r0) * h**1.5


@dataclass(frozen=True)
class Derived:
    """Derived quantities (SI).  Setpoints p10, p20 and q20 are those of the case."""

    K: float
    K_tank: float      # effective bulk modulus of the low-pressure tank line, Pa
    dp_lam: float
    q0: float
    V1: float
    V2: float          # port A node: V_A + half the outlet pipe's oil, m3
    V2V: float         # cylinder node: V + half the outlet pipe's oil, m3
    V3: float          # port T node: V_T + half the tank pipe's oil, m3
    A_k: float         # pi d_k^2 / 4, m2
    c: float
    s0_nominal: float  # A_k p2e / c, m (the paper's definition)
    m_eff: float       # m + L_d A_k^2 (damping-line inertance adds mass), kg
    r_d_ak2: float     # r_d A_k^2, N s/m
    l0: float
    A_a: float         # full segment area of the inlet notches (height a), m2
    A_b: float         # full segment area of the tank notches (height b), m2
    h_a: float
    h_b: float
    perimeter: float   # pi d_k, m
    A1_x0: float       # inlet area at the reference point x0, m2
    p2_ref: float      # valve-side p2 at the reference point (p20 + pipe loss), Pa
    Cd1: float         # inlet discharge coefficient from the reference point
    kq1: float         # Cd1 sqrt(2/rho), m/s/sqrt(Pa)
    A_h0: float        # jet-force area at x0 (section 3.1), m2
    kJ1: float         # A_h1(x) = kJ1 A1(x)
    kq2: float         # Cd2 sqrt(2/rho)
    kJ2: float         # A_h2(x) = 2 Cd2 cos(theta2) A2(x)
    x_stop: float
    A_rv: float        # relief seat area, m2
    kq_rv: float       # Cd_rv pi d_seat sqrt(2/rho)
    k_rv: float        # relief spring rate from the two static points, N/m
    x_pre_rv_nominal: float
    m_rv: float
    b_rv: float
    k_contact: float
    b_contact: float
    r_al: float        # 128 mu l / (pi d^4), Pa s/m3
    r_am: float        # zeta rho / (2 A^2), Pa s2/m6
    L_a: float         # rho l / A, kg/m4
    r_tl: float
    r_tm: float
    L_t: float
    two_way: bool
    r_throttle: float
    p1_constant: bool
    dp_regulator: float  # flow regulator 4's minimum pressure drop, Pa
    p10: float
    p20: float
    q20: float
    t1: float
    F_coulomb: float = 0.0   # spool friction (the twin's are zero: the paper neglects F_f)
    b_friction: float = 0.0
    air: float = 0.0         # entrained air, volume fraction at 0 bar gauge

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    def vector(self, s0: float, x_pre_rv: float) -> np.ndarray:
        """The kernel's parameter vector, with the two adjustment screws given."""
        p = np.zeros(c.N_PARAM)
        p[c.K_OIL] = self.K
        p[c.K_TANK] = self.K_tank
        p[c.F_COULOMB] = self.F_coulomb
        p[c.B_FRICTION] = self.b_friction
        p[c.AIR] = self.air
        p[c.DP_LAM] = self.dp_lam
        p[c.V1] = self.V1
        p[c.V2] = self.V2
        p[c.V2V] = self.V2V
        p[c.V3] = self.V3
        p[c.A_K] = self.A_k
        p[c.C_SPRING] = self.c
        p[c.S0] = s0
        p[c.M_EFF] = self.m_eff
        p[c.R_D_AK2] = self.r_d_ak2
        p[c.L0] = self.l0
        p[c.A_SEG_A] = self.A_a
        p[c.A_SEG_B] = self.A_b
        p[c.SEG_H_A] = self.h_a
        p[c.SEG_H_B] = self.h_b
        p[c.PERIM] = self.perimeter
        p[c.KQ1] = self.kq1
        p[c.KJ1] = self.kJ1
        p[c.KQ2] = self.kq2
        p[c.KJ2] = self.kJ2
        p[c.X_STOP] = self.x_stop
        p[c.A_RV] = self.A_rv
        p[c.KQ_RV] = self.kq_rv
        p[c.K_RV] = self.k_rv
        p[c.X_PRE_RV] = x_pre_rv
        p[c.M_RV] = self.m_rv
        p[c.B_RV] = self.b_rv
        p[c.K_CONTACT] = self.k_contact
        p[c.B_CONTACT] = self.b_contact
        p[c.R_AL] = self.r_al
        p[c.R_AM] = self.r_am
        p[c.L_A] = self.L_a
        p[c.R_TL] = self.r_tl
        p[c.R_TM] = self.r_tm
        p[c.L_T] = self.L_t
        p[c.TWO_WAY] = 1.0 if self.two_way else 0.0
        p[c.R_THROTTLE] = self.r_throttle
        p[c.P1_CONST] = 1.0 if self.p1_constant else 0.0
        p[c.DP_REGULATOR] = self.dp_regulator
        return p


def _pipe(rho: float, mu: float, d: float, length: float, zeta: float
          ) -> tuple[float, float, float, float]:
    """Eq. 4/6 coefficients: laminar r, local r_m, inertance L, oil volume."""
    area = math.pi * d * d / 4.0
    r_l = 128.0 * mu * length / (math.pi * d**4)
    r_m = zeta * rho / (2.0 * area * area)
    inert = rho * length / area
    return r_l, r_m, inert, area * length


def derive(params: Parameters, case: Case | None = None) -> Derived:
    """Derive the model constants for ``case`` (default: the reference case)."""
    case = case or Case()
    g = params.si
    rho, mu, K = g("fluid.rho"), g("fluid.mu"), g("fluid.K")
    dp_lam = g("fluid.dp_lam")
    sqrt2rho = math.sqrt(2.0 / rho)

    r_al, r_am, L_a, vol_a = _pipe(rho, mu, g("pipe_A.d"), g("pipe_A.l"), g("pipe_A.zeta"))
    r_tl, r_tm, L_t, vol_t = _pipe(rho, mu, g("pipe_T.d"), g("pipe_T.l"), g("pipe_T.zeta"))
    r_tl += g("pipe_T.r_return")  # return filter and fittings into the tank (linear)

    V = case.volume_cm3 * CM3 if case.volume_cm3 is not None else g("load.V")
    q20 = case.q20_lpm * LPM if case.q20_lpm is not None else g("prv.q20")
    p10 = case.p10_bar * BAR if case.p10_bar is not None else g("relief.p10")
    p20 = case.p20_bar * BAR if case.p20_bar is not None else g("prv.p20")
    t1 = case.t1_ms * 1e-3 if case.t1_ms is not None else g("load.t1")
    r_thr = case.r_throttle if case.r_throttle is not None else g("load.r_throttle")

    # PRV geometry (section 3.1).
    d_k = g("prv.d_k")
    A_k = math.pi * d_k * d_k / 4.0
    c_spring = g("prv.c")
    l0 = g("prv.l0")
    coeff, n_notch, r0 = g("prv.segment_coeff"), g("prv.n_notches"), g("prv.r0")
    h_a, h_b = g("prv.a"), g("prv.b")
    A_a = segment_full_area(coeff, n_notch, r0, h_a)
    A_b = segment_full_area(coeff, n_notch, r0, h_b)
    s0_nom = A_k * g("prv.p2e") / c_spring

    # Reference point of the inlet laws: the file's x0, q20, p10, p20 (section 3.1).
    x0 = g("prv.x0")
    h0 = -x0 - l0
    if h0 <= 0.0:
        raise ParameterError(f"{params.origin}: prv.x0: must open the inlet edge (x0 < -l0)")
    A1_x0 = A_a * (h0 / h_a) ** 1.5 if h0 < h_a else A_a + math.pi * d_k * (h0 - h_a)
    q20_ref = g("prv.q20")
    p2_ref = g("prv.p20") + r_al * q20_ref + r_am * q20_ref * q20_ref
    dp_ref = g("relief.p10") - p2_ref
    if dp_ref <= 0.0:
        raise ParameterError(f"{params.origin}: relief.p10: must exceed prv.p20 plus pipe loss")
    kq1 = q20_ref / (A1_x0 * reg_root(dp_ref, dp_lam))
    # A_h0 = (c (s0 + x0) - A_k p20) / (p10 - p20), with p20 taken at the valve.
    A_h0 = (c_spring * (s0_nom + x0) - A_k * p2_ref) / dp_ref
    if A_h0 < 0.0:
        raise ParameterError(
            f"{params.origin}: prv.p2e/prv.x0/prv.c: the reference point needs a negative "
            f"jet-force area ({A_h0:.3g} m2): spring force below the pressure force at x0")
    Cd2 = g("prv.Cd2")

    # Relief valve: spring rate and preload from the two static points of ref. [5]:
    # p1 = p10 at q_rv = q0 - q20 and p1 = p1e at q_rv = q0.
    q0 = g("pump.q0")
    d_seat = g("relief.d_seat")
    A_rv = math.pi * d_seat * d_seat / 4.0
    kq_rv = g("relief.Cd") * sqrt2rho * math.pi * d_seat
    p1e = g("relief.p1e")
    h_rv_a = (q0 - q20_ref) / (kq_rv * reg_root(g("relief.p10"), dp_lam))
    h_rv_b = q0 / (kq_rv * reg_root(p1e, dp_lam))
    if not (p1e > g("relief.p10") and h_rv_b > h_rv_a):
        raise ParameterError(f"{params.origin}: relief.p1e: must exceed relief.p10")
    k_rv = A_rv * (p1e - g("relief.p10")) / (h_rv_b - h_rv_a)
    x_pre_nom = A_rv * g("relief.p10") / k_rv - h_rv_a

    return Derived(
        K=K, K_tank=g("fluid.K_tank"), dp_lam=dp_lam, q0=q0, V1=g("inlet.V1"),
        V2=g("prv.V_A") + vol_a / 2.0, V2V=V + vol_a / 2.0, V3=g("prv.V_T") + vol_t / 2.0,
        A_k=A_k, c=c_spring, s0_nominal=s0_nom,
        m_eff=g("prv.m") + g("prv.L_d") * A_k * A_k, r_d_ak2=g("prv.r_d") * A_k * A_k,
        l0=l0, A_a=A_a, A_b=A_b, h_a=h_a, h_b=h_b, perimeter=math.pi * d_k,
        A1_x0=A1_x0, p2_ref=p2_ref, Cd1=kq1 / sqrt2rho, kq1=kq1, A_h0=A_h0,
        kJ1=A_h0 / A1_x0, kq2=Cd2 * sqrt2rho, kJ2=2.0 * Cd2 * math.cos(g("prv.theta2")),
        x_stop=g("prv.x_stop"),
        A_rv=A_rv, kq_rv=kq_rv, k_rv=k_rv, x_pre_rv_nominal=x_pre_nom,
        m_rv=g("relief.m"), b_rv=g("relief.b"),
        k_contact=g("contact.k"), b_contact=g("contact.b"),
        r_al=r_al, r_am=r_am, L_a=L_a, r_tl=r_tl, r_tm=r_tm, L_t=L_t,
        two_way=case.two_way, r_throttle=r_thr, p1_constant=case.p1_constant,
        dp_regulator=g("load.dp_regulator"),
        p10=p10, p20=p20, q20=q20, t1=t1, F_coulomb=g("prv.F_coulomb"),
        b_friction=g("prv.b_friction"), air=g("fluid.air_fraction"),
    )


__all__ = ["Derived", "derive"]
