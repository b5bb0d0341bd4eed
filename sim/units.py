"""Unit conversion for parameter files: every value in a file carries its unit.

The model works in SI internally; files and the CLI speak the bench's units (bar, mm,
l/min, cm3). A unit is accepted only if it has the dimension the parameter expects.
"""

from __future__ import annotations

# unit -> (SI dimension key, factor to SI)
UNITS: dict[str, tuple[str, float]] = {
    "Pa": ("Pa", 1.0),
    "bar": ("Pa", 1e5),
    "MPa": ("Pa", 1e6),
    "m": ("m", 1.0),
    "mm": ("m", 1e-3),
    "um": ("m", 1e-6),
    "m3": ("m3", 1.0),
    "cm3": ("m3", 1e-6),
    "l": ("m3", 1e-3),
    "m3/s": ("m3/s", 1.0),
    "l/min": ("m3/s", 1e-3 / 60.0),
    "cm3/min": ("m3/s", 1e-6 / 60.0),
    "kg": ("kg", 1.0),
    "g": ("kg", 1e-3),
    "kg/m3": ("kg/m3", 1.0),
    "Pa s": ("Pa s", 1.0),
    "N": ("N", 1.0),
    "N/m": ("N/m", 1.0),
    "N/mm": ("N/m", 1e3),
    "N s/m": ("N s/m", 1.0),
    "Pa s/m3": ("Pa s/m3", 1.0),
    "N s/m5": ("Pa s/m3", 1.0),
    "kg/m4": ("kg/m4", 1.0),
    "s": ("s", 1.0),
    "ms": ("s", 1e-3),
    "deg": ("rad", 3.141592653589793 / 180.0),
    "rad": ("rad", 1.0),
    "1": ("1", 1.0),
}

BAR = 1e5
MM = 1e-3
CM3 = 1e-6
LPM = 1e-3 / 60.0


def to_si(value: float, unit: str) -> float:
    """Convert ``value`` in ``unit`` to SI; raises KeyError for an unknown unit."""
    return value * UNITS[unit][1]


def from_si(value: float, unit: str) -> float:
    """``value`` (SI) in ``unit``, as a parameter file writes it; KeyError if unknown."""
    return value / UNITS[unit][1]


def dimension(unit: str) -> str:
    """The SI dimension key of ``unit`` (KeyError if unknown)."""
    return UNITS[unit][0]
