"""Oil properties against temperature: ISO VG 46 mineral oil (the paper's bench).

Viscosity follows Walther's equation (ASTM D341), log10 log10(nu + 0.7) = A - B log10(T),
through the grade's two catalogue points, 46 cSt at 40 C and 6.8 cSt at 100 C (viscosity
index ~100). The twin's parameter file holds the values at REFERENCE_DEGC (40 C, the
grade's); :func:`in_oil` takes them to the oil a knock was fired in (the bench's twin at
the temperature measured when it arms, the calibration at each recording's), and the
simulated rig runs at its own oil's, so its damping orifice and pipes are stiffer cold.
"""

from __future__ import annotations

import math

NU40_CST, NU100_CST = 46.0, 6.8
REFERENCE_DEGC = 40.0     # the parameter file's oil (ISO VG 46's grade temperature)
# the parameters that scale with the oil's dynamic viscosity: laminar resistance (the
# spool's damping channel) and viscous friction, beside the viscosity itself
VISCOUS_PARAMETERS = ("fluid.mu", "prv.r_d", "prv.b_friction")
RHO_KG_M3 = 870.0


def _walther(nu_cst: float) -> float:
    return math.log10(math.log10(nu_cst + 0.7))


_B = (_walther(NU40_CST) - _walther(NU100_CST)) / (math.log10(373.15) - math.log10(313.15))
_A = _walther(NU40_CST) + _B * math.log10(313.15)


def kinematic_viscosity_cst(t_degc: float) -> float:
    """ISO VG 46 kinematic viscosity, cSt (mm2/s)."""
    return 10 ** (10 ** (_A - _B * math.log10(t_degc + 273.15))) - 0.7


def viscosity_ratio(t_degc: float, t_ref_degc: float = REFERENCE_DEGC) -> float:
    """mu(t) / mu(t_ref): what laminar resistances and damping scale with."""
    return kinematic_viscosity_cst(t_degc) / kinematic_viscosity_cst(t_ref_degc)


def in_oil(params, oil_temp_degc: float, source: str = "derived"):
    """``params`` (a :class:`sim.Parameters` at REFERENCE_DEGC) in oil at
    ``oil_temp_degc``: each of VISCOUS_PARAMETERS times the viscosity ratio."""
    ratio = viscosity_ratio(oil_temp_degc)
    return params.with_values(source, **{n.replace(".", "__"): params.si(n) * ratio
                                         for n in VISCOUS_PARAMETERS})


__all__ = ["REFERENCE_DEGC", "VISCOUS_PARAMETERS", "in_oil", "kinematic_viscosity_cst",
           "viscosity_ratio"]
