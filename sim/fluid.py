"""Oil properties against temperature: ISO VG 46 mineral oil (the paper's bench).

Viscosity follows Walther's equation (ASTM D341), log10 log10(nu + 0.7) = A - B log10(T),
through the grade's two catalogue points, 46 cSt at 40 C and 6.8 cSt at 100 C (viscosity
index ~100). The twin's parameter file holds the value at 40 C; the simulated rig runs
at its own oil temperature, so its damping orifice and pipes are stiffer when cold.
"""

from __future__ import annotations

import math

NU40_CST, NU100_CST = 46.0, 6.8
RHO_KG_M3 = 870.0


def _walther(nu_cst: float) -> float:
    return math.log10(math.log10(nu_cst + 0.7))


_B = (_walther(NU40_CST) - _walther(NU100_CST)) / (math.log10(373.15) - math.log10(313.15))
_A = _walther(NU40_CST) + _B * math.log10(313.15)


def kinematic_viscosity_cst(t_degc: float) -> float:
    """ISO VG 46 kinematic viscosity, cSt (mm2/s)."""
    return 10 ** (10 ** (_A - _B * math.log10(t_degc + 273.15))) - 0.7


def viscosity_ratio(t_degc: float, t_ref_degc: float = 40.0) -> float:
    """mu(t) / mu(t_ref): what laminar resistances and damping scale with."""
    return kinematic_viscosity_cst(t_degc) / kinematic_viscosity_cst(t_ref_degc)


__all__ = ["kinematic_viscosity_cst", "viscosity_ratio"]
