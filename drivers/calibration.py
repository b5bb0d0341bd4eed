"""Per-sensor calibration: volts at the DAQ input to the engineering unit.

Two kinds, as on a calibration certificate: ``linear`` from two points (V, unit), or
``polynomial`` with coefficients c0 + c1 v + c2 v^2 + ... The inverse (unit -> volts),
which the simulated rig needs to produce realistic voltages, is exact for linear and
uses a dense monotonic table for polynomials.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers.errors import ConfigError

# An input within this of either end of its range is at the rail: clipped by the ADC (a
# value beyond what the transducer and range can read) or an open wire. One definition
# for the live health check, the plan's limits and the analysis of a recording.
RAIL_MARGIN_V = 0.05


@dataclass(frozen=True)
class Calibration:
    coeffs: tuple[float, ...]          # eng = sum(c_i v^i)
    unit: str
    serial: str = ""
    date: str = ""
    kind: str = "linear"
    range_v: tuple[float, float] = (-10.0, 10.0)
    due: str = ""                      # the certificate's due date ("": not stated)
    _table: tuple = field(default=(), compare=False, repr=False)

    @staticmethod
    def two_point(v1: float, e1: float, v2: float, e2: float, unit: str, serial: str = "",
                  date: str = "", range_v: tuple[float, float] = (-10.0, 10.0),
                  due: str = "") -> Calibration:
        if v1 == v2:
            raise ConfigError(f"two-point calibration needs two different voltages, got {v1} V")
        gain = (e2 - e1) / (v2 - v1)         # floats: overflow gives inf, never raises
        offset = e1 - gain * v1
        if gain == 0 or not (math.isfinite(gain) and math.isfinite(offset)):
            raise ConfigError(f"two-point calibration [[{v1!r}, {e1!r}], [{v2!r}, {e2!r}]]: "
                              f"the slope is not a finite, non-zero number (voltages too "
                              f"close, or the same value twice)")
        return Calibration((offset, gain), unit, serial, date, "linear", range_v, due)

    @staticmethod
    def polynomial(coeffs: tuple[float, ...], unit: str, serial: str = "", date: str = "",
                   range_v: tuple[float, float] = (-10.0, 10.0), due: str = "") -> Calibration:
        if len(coeffs) < 2:
            raise ConfigError("a polynomial calibration needs at least c0 and c1")
        v = np.linspace(range_v[0], range_v[1], 4001)
        e = np.polynomial.polynomial.polyval(v, coeffs)
        d = np.diff(e)
        if not (np.all(d > 0) or np.all(d < 0)):
            raise ConfigError(f"polynomial calibration {coeffs} is not monotonic over "
                              f"{range_v[0]} .. {range_v[1]} V")
        return Calibration(tuple(float(c) for c in coeffs), unit, serial, date, "polynomial",
                           range_v, due, _table=(v, e))

    def to_eng(self, volts: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Volts to the engineering unit (vectorised, in place if ``out`` is given)."""
        if self.kind == "linear":
            c0, c1 = self.coeffs
            if out is None:
                return c0 + c1 * volts
            np.multiply(volts, c1, out=out)
            out += c0
            return out
        res = np.polynomial.polynomial.polyval(volts, self.coeffs)
        if out is not None:
            out[...] = res
            return out
        return res

    def readable_range(self) -> tuple[float, float]:
        """(low, high) in the engineering unit that the input reads without being at its
        rail (``range_v`` less RAIL_MARGIN_V at each end)."""
        return readable_range(self.coeffs, self.range_v)

    def to_volts(self, eng: np.ndarray) -> np.ndarray:
        """Engineering unit to volts (the sensor's ideal output)."""
        if self.kind == "linear":
            c0, c1 = self.coeffs
            return (np.asarray(eng) - c0) / c1
        v, e = self._table
        if e[0] > e[-1]:
            return np.interp(eng, e[::-1], v[::-1])
        return np.interp(eng, e, v)


def level_u95(value: float, gain_u95: float, offset_u95: float) -> float:
    """A reading's expanded uncertainty (95 %) at ``value``: its transducer's gain
    (relative) and offset (in the reading's unit) uncertainties, root-sum-square (one
    definition: the features' guard bands and the test conditions' use it)."""
    return math.hypot(gain_u95 * value, offset_u95)


def slope_at(coeffs, volts: float) -> float:
    """|d eng / d V| of a calibration's polynomial ``coeffs`` (c0 + c1 v + ...) at ``volts``."""
    return abs(sum(i * c * volts ** (i - 1) for i, c in enumerate(coeffs) if i))


def readable_range(coeffs, range_v, margin_v: float = RAIL_MARGIN_V) -> tuple[float, float]:
    """(low, high) engineering values of a calibration (``coeffs``: c0 + c1 v + ...) over
    ``range_v`` less ``margin_v`` at each end: beyond them a reading is at the rail, not a
    measurement. Also for a recording's metadata, which keeps coeffs and range_v."""
    lo_v, hi_v = float(range_v[0]) + margin_v, float(range_v[1]) - margin_v
    e = np.polynomial.polynomial.polyval(np.array([lo_v, hi_v]), [float(c) for c in coeffs])
    return float(e.min()), float(e.max())
