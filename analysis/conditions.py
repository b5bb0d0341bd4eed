"""Test conditions a knock must be fired in (a plan's ``[conditions]``): the oil's
temperature. One definition of the check, for the bench (it waits until the oil is in
band before it arms) and the analysis (a knock the recording shows outside the band, or
without a reading, is never a PASS).

A recording keeps the plan's conditions (metadata ``prvbench.run``, ``conditions``) and
what was measured when the knock was armed (metadata :data:`CONDITIONS_METADATA`).
"""

from __future__ import annotations

import math

CONDITIONS_METADATA = "prvbench.conditions"
OIL = "oil_temp_degc"          # the rig's channel (DAQ) or can.map name of the reading
OIL_U95 = "oil_temp_u95_degc"  # its expanded uncertainty (95 %), K, as the rig states it
# A temperature the tank's mineral oil can have on a test bench (assumed: HLP oils pour
# near -30 C and are not run above ~100 C; a margin each side). A reading outside it is
# the sensor's, not the oil's: an open Pt100 or a broken wire reads far above, a short
# far below, and no waiting for the oil to warm or cool brings it into a band.
OIL_PLAUSIBLE_DEGC = (-40.0, 150.0)


def oil_implausible(value_degc: float | None) -> str | None:
    """Why a reading is no temperature the oil can have (None: it may be, or none came)."""
    lo, hi = OIL_PLAUSIBLE_DEGC
    if value_degc is None or lo <= value_degc <= hi:
        return None
    return (f"{value_degc:.1f} C is no temperature the tank's oil can have ({lo:g} .. "
            f"{hi:g} C): the sensor or its wiring has failed (an open Pt100 reads far above "
            "its range, a short far below)")


def oil_band(conditions: dict | None) -> tuple[float, float] | None:
    """(temperature, half-band), degC, that a plan's conditions ask for; None: none asked."""
    if not isinstance(conditions, dict):
        return None
    t, band = conditions.get(OIL), conditions.get("oil_temp_band_degc")
    if not isinstance(t, int | float) or not isinstance(band, int | float):
        return None
    return float(t), float(band)


def oil_at_arm(measured: dict | None) -> float | None:
    """The oil's temperature a recording holds for its knock (metadata
    :data:`CONDITIONS_METADATA`, as recorded), or None without a number there."""
    value = measured.get(OIL) if isinstance(measured, dict) else None
    return float(value) if isinstance(value, int | float) else None


def oil_u95(measured: dict | None) -> float:
    """The expanded uncertainty (K) of the oil reading a recording holds; 0.0 where the
    rig stated none (a recording from before it kept one: judged on the reading)."""
    value = measured.get(OIL_U95) if isinstance(measured, dict) else None
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else 0.0


def oil_outside(value_degc: float | None, band: tuple[float, float],
                u95_degc: float = 0.0) -> str | None:
    """Why ``value_degc`` does not meet ``band`` (None: it does). A missing or non-finite
    reading does not meet it: a condition not shown met is not met. With the reading's
    expanded uncertainty ``u95_degc`` it must lie that far inside the band (a guard
    band, as for the features: analysis.uncertainty): a reading within its sensor's
    uncertainty of the edge does not show the oil inside."""
    t, half = band
    asked = f"the plan asks {t:g} +- {half:g} C"
    if value_degc is None or not math.isfinite(value_degc):
        return f"no oil temperature reading; {asked}"
    if abs(value_degc - t) > half:
        return f"oil at {value_degc:.1f} C; {asked}"
    if abs(value_degc - t) > half - u95_degc:
        return (f"oil at {value_degc:.2f} C, within its reading's uncertainty "
                f"({u95_degc:g} K) of the band's edge; {asked}")
    return None


def oil_problem(conditions: dict | None, measured: dict | None) -> str | None:
    """The problem a recording's knock has with its plan's oil condition, or None.

    ``conditions``: the plan's, as recorded; ``measured``: metadata
    :data:`CONDITIONS_METADATA` (None for a recording without it)."""
    band = oil_band(conditions)
    if band is None:
        return None
    if (why := oil_outside(oil_at_arm(measured), band, oil_u95(measured))) is None:
        return None
    if not isinstance(measured, dict):
        return (f"test condition not shown met: the recording holds no oil temperature "
                f"at the knock ({why.split('; ', 1)[1]})")
    return f"test condition not met at the knock: {why}"


__all__ = ["CONDITIONS_METADATA", "OIL", "OIL_PLAUSIBLE_DEGC", "OIL_U95", "oil_at_arm",
           "oil_band", "oil_implausible", "oil_outside", "oil_problem", "oil_u95"]
