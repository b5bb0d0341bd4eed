"""Peak-preserving decimation for plots and viewers (numpy only)."""

from __future__ import annotations

import numpy as np


def envelope(t_s: np.ndarray, values: np.ndarray, points_per_s: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """At most ``points_per_s`` points: each bin's minimum and maximum in time order, so
    peaks and dips survive (plain subsampling would cut a 60 bar spike)."""
    n = len(values)
    if n < 4:
        return t_s, values
    rate = (n - 1) / max(float(t_s[-1] - t_s[0]), 1e-12)
    f = int(2 * rate // points_per_s)
    if f < 3:
        return t_s, values
    m = n // f
    v = values[: m * f].reshape(m, f)
    base = np.arange(m) * f
    i_lo, i_hi = base + np.argmin(v, axis=1), base + np.argmax(v, axis=1)
    idx = np.sort(np.concatenate([i_lo, i_hi, np.arange(m * f, n)[-1:]]))
    idx = idx[np.r_[True, np.diff(idx) > 0]]
    return t_s[idx], values[idx]


__all__ = ["envelope"]
