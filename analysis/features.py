"""Transient features of one knock, computed robustly on measured (noisy) signals.

Signals are low-pass filtered with a zero-phase 4th-order Butterworth response before any
extremum or crossing is taken, so a feature never rests on a single noisy sample. Times
are from the knock (t = 0). Units are in the names. The filter is applied in the
frequency domain (|H|^2 of the Butterworth, as a forward-backward pass gives, on an
odd-reflected extension of the signal): numpy only, within a few mbar of scipy's
sosfiltfilt, and it spares every report the import of scipy.signal (a second).
"""

from __future__ import annotations

import math

import numpy as np

from analysis.feature_specs import FEATURES, UNITS, FeatureSpec
from sim.features import crossing_time, relief_episode, settling_time

FILTER_HZ = 1000.0          # keeps the ~6 ms pressure rise, removes sensor noise
FINAL_WINDOW_S = 0.02       # p2e, p1 after: mean over the last 20 ms of the window
PRE_WINDOW_S = 0.02
# p1's swing is an extreme-to-extreme of a slow transient (~10 bar over ~20 ms): taken on
# p1 averaged over this window as well (a moving average never overshoots the signal,
# unlike a sharper low-pass), so sensor noise does not add its own peak-to-peak to it
P1_SWING_AVERAGE_S = 0.002

__all__ = ["FEATURES", "UNITS", "FeatureSpec", "aggregate", "knock_features", "lowpass"]


def lowpass(y: np.ndarray, rate_hz: float, cutoff_hz: float = FILTER_HZ,
            order: int = 4) -> np.ndarray:
    """Zero-phase low-pass with the magnitude of a forward-backward Butterworth of
    ``order``; returned unchanged if the rate is too low."""
    y = np.asarray(y, dtype=float)
    n = len(y)
    if n < 30 or cutoff_hz >= 0.45 * rate_hz:
        return y
    pad = min(n - 1, round(3 * rate_hz / cutoff_hz))     # edges: odd reflection
    ext = np.concatenate([2 * y[0] - y[pad:0:-1], y, 2 * y[-1] - y[-2:-pad - 2:-1]])
    nfft = 1 << (len(ext) - 1).bit_length()
    f = np.fft.rfftfreq(nfft, 1.0 / rate_hz)
    h2 = 1.0 / (1.0 + (f / cutoff_hz) ** (2 * order))
    return np.fft.irfft(np.fft.rfft(ext, nfft) * h2, nfft)[pad:pad + n]


def knock_features(t_s: np.ndarray, p1_bar: np.ndarray, p2v_bar: np.ndarray,
                   x_mm: np.ndarray | None, *, rate_hz: float, l0_mm: float = 0.1,
                   p20_bar: float | None = None, settle_band: float = 0.05,
                   filtered: bool = True, x_after_s: float = 0.0) -> dict[str, float]:
    """Features of one knock; ``t_s`` is 0 at the knock (p2V's sample times). NaN where a
    feature is absent. ``x_after_s``: how much later than p2V's each x sample was taken
    (a multiplexed ADC's scan), so x's times are its own."""
    f = (lambda y: lowpass(y, rate_hz)) if filtered else (lambda y: np.asarray(y, float))
    p2v = f(p2v_bar)
    p1 = f(p1_bar)
    pre = (t_s < 0) & (t_s >= -PRE_WINDOW_S)
    if not pre.any():
        pre = t_s < 0
    post = t_s >= 0
    fin = t_s >= t_s[-1] - FINAL_WINDOW_S
    out = {k.name: math.nan for k in FEATURES}
    if not post.any():
        return out
    p2e = float(np.mean(p2v[fin]))
    i_max = int(np.argmax(np.where(post, p2v, -np.inf)))
    before = float(np.median(p2v[pre])) if pre.any() else math.nan
    p20 = before if p20_bar is None else p20_bar
    band = settle_band * abs(p2e)
    out.update({
        "p2v_before_bar": before, "p2v_max_bar": float(p2v[i_max]),
        "t_p2v_max_s": float(t_s[i_max]), "overshoot_bar": float(p2v[i_max] - p2e),
        "p2e_bar": p2e, "static_error_bar": p2e - p20,
        # the twin's own definition, with hysteresis (no jump on a grazing overshoot)
        # measured: noise and pump ripple stay well inside the band over the final
        # window; moving by more than the band there, p2V is still in its transient
        "settled_s": settling_time(t_s, p2v, p2e, band,
                                   final_from_s=t_s[-1] - FINAL_WINDOW_S,
                                   final_spread_max=band),
        "p1_before_bar": float(np.median(p1[pre])) if pre.any() else math.nan,
        "p1_after_bar": float(np.mean(p1[fin])),
        "p1_swing_bar": _swing(p1, post, rate_hz, filtered),
    })
    if x_mm is not None:
        x = f(x_mm)
        tx = t_s + x_after_s if x_after_s else t_s
        tp, xp = tx[post], x[post]
        start, end = relief_episode(tx, x, l0_mm)     # the first relief episode
        out.update({
            "t_x_zero_s": crossing_time(tp, xp, 0.0, rising=True),
            "t_relief_start_s": start, "t_relief_end_s": end,
            "relief_span_s": end - start if math.isfinite(start + end) else math.nan,
            "x_max_mm": float(np.max(xp)),
        })
    return out


def _swing(p1: np.ndarray, post: np.ndarray, rate_hz: float, filtered: bool) -> float:
    n = round(P1_SWING_AVERAGE_S * rate_hz)
    if filtered and n > 1 and len(p1) > 3 * n:
        p1 = np.convolve(np.pad(p1, (n // 2, n - 1 - n // 2), mode="edge"),
                         np.full(n, 1.0 / n), mode="valid")
    return float(np.max(p1[post]) - np.min(p1[post]))


def aggregate(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Mean, standard deviation (ddof=1) and count of each feature over repetitions."""
    out = {}
    for spec in FEATURES:
        v = np.array([r.get(spec.name, math.nan) for r in rows], dtype=float)
        v = v[np.isfinite(v)]
        out[spec.name] = {"mean": float(v.mean()) if v.size else math.nan,
                          "std": float(v.std(ddof=1)) if v.size > 1 else math.nan,
                          "n": int(v.size), "unit": spec.unit}
    return out
