"""A transducer's discrete response, the one the simulated rig applies and calibration fits:
first order at its bandwidth, or second order with a natural frequency and damping
(bilinear transform, pre-warped), run in direct form II transposed from a settled state.

Written out rather than taken from scipy.signal (``bilinear``, ``lfilter``,
``lfilter_zi``; the tests hold these to it) because importing scipy.signal costs every
``prvbench run`` about a second before the first sample.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


def transducer_filter(sensor, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Discrete (b, a) of a transducer, ``len(b) == len(a)``, ``a[0] == 1``: first order at
    ``bandwidth_hz``, or second order with natural frequency ``bandwidth_hz`` and
    ``damping``; (1, 1) for an ideal one (``bandwidth_hz <= 0``)."""
    f = sensor.bandwidth_hz
    if f <= 0:
        return np.array([1.0]), np.array([1.0])
    if sensor.order == 1:
        a = math.exp(-2 * math.pi * f / rate_hz)
        return np.array([1 - a, 0.0]), np.array([1.0, -a])
    # H(s) = w^2 / (s^2 + 2 zeta w s + w^2), s = k (z - 1) / (z + 1), k = 2 fs
    k = 2.0 * rate_hz
    w = k * math.tan(math.pi * min(f, 0.45 * rate_hz) / rate_hz)
    zw = 2.0 * sensor.damping * w
    d = k * k + zw * k + w * w
    b = np.array([1.0, 2.0, 1.0]) * (w * w / d)
    return b, np.array([1.0, 2.0 * (w * w - k * k) / d, (k * k - zw * k + w * w) / d])


def settled_state(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The filter's state settled on a unit input (scipy's ``lfilter_zi``): scaled by the
    first sample, the response starts without a transient."""
    m = len(a)
    gain = float(np.sum(b) / np.sum(a))
    z = np.zeros(m - 1)
    for i in range(m - 2, -1, -1):
        z[i] = b[i + 1] - a[i + 1] * gain + (z[i + 1] if i + 1 < m - 1 else 0.0)
    return z


@njit(cache=True)
def _df2t(b: np.ndarray, a: np.ndarray, x: np.ndarray, zi: np.ndarray):
    m = len(a)
    y = np.empty(len(x))
    z = zi.copy()
    for n in range(len(x)):
        xn = x[n]
        yn = b[0] * xn + (z[0] if m > 1 else 0.0)
        for i in range(m - 2):
            z[i] = b[i + 1] * xn - a[i + 1] * yn + z[i + 1]
        if m > 1:
            z[m - 2] = b[m - 1] * xn - a[m - 1] * yn
        y[n] = yn
    return y, z


def respond(b: np.ndarray, a: np.ndarray, x: np.ndarray, zi: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """``x`` through the filter from state ``zi``: (output, final state), as scipy's
    ``lfilter(b, a, x, zi=zi)`` for ``len(b) == len(a)``."""
    return _df2t(np.asarray(b, float), np.asarray(a, float),
                 np.ascontiguousarray(x, dtype=float), np.asarray(zi, float))
