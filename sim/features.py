"""Transient features of one simulated knock, in the paper's terms (t = 0 at the knock).

These are exact-signal features for the twin (no filtering); analysis/ computes the same
quantities robustly on noisy measurements.
"""

from __future__ import annotations

import numpy as np

SETTLE_BAND_BAR = 1.5  # MODEL-NOTES: settled = last time |p2V - p2e| > 1.5 bar
# Hysteresis of the settling criterion, as a fraction of the band: an excursion counts
# only beyond (1 + h) band, and settling is the return inside (1 - h) band after the last
# one, so a refill overshoot grazing the band's edge cannot flip the time by a whole
# oscillation (the knife edge of H4).
SETTLE_HYSTERESIS = 0.2


def crossing_time(t: np.ndarray, y: np.ndarray, level: float, rising: bool = True,
                  last: bool = False) -> float:
    """Linearly interpolated time where ``y`` crosses ``level`` (nan if it never does)."""
    above = y >= level
    if rising:
        idx = np.flatnonzero(~above[:-1] & above[1:])
    else:
        idx = np.flatnonzero(above[:-1] & ~above[1:])
    if idx.size == 0:
        return float("nan")
    i = idx[-1] if last else idx[0]
    y0, y1 = y[i], y[i + 1]
    frac = 0.0 if y1 == y0 else (level - y0) / (y1 - y0)
    return float(t[i] + frac * (t[i + 1] - t[i]))


def settling_time(t_s: np.ndarray, y: np.ndarray, final: float, band: float,
                  hysteresis: float = SETTLE_HYSTERESIS,
                  final_from_s: float | None = None,
                  final_spread_max: float | None = None) -> float:
    """Time after t = 0 from which ``y`` stays near ``final``, with hysteresis: after the
    last sample beyond (1 + h) band, the first one inside (1 - h) band (0.0 if never
    out; nan if it never returns). ``final_from_s``: where the window ``final`` was
    averaged over begins. If ``y`` settles only after it, or still moves there by more
    than ``final_spread_max`` (peak to peak), the result is nan: ``final`` was taken on
    the transient itself (a window too short for it), and a time against it is none."""
    post = t_s >= 0
    if final_from_s is not None and final_spread_max is not None:
        tail = y[t_s >= final_from_s]
        if tail.size and float(np.ptp(tail)) > final_spread_max:
            return float("nan")
    err = np.abs(y - final)
    out = np.flatnonzero(post & (err > band * (1 + hysteresis)))
    if out.size == 0:
        return 0.0
    back = np.flatnonzero(err[out[-1]:] < band * (1 - hysteresis))
    if back.size == 0:
        return float("nan")
    settled = float(t_s[out[-1] + back[0]])
    return float("nan") if final_from_s is not None and settled > final_from_s else settled


def relief_episode(t_s: np.ndarray, x: np.ndarray, l0: float) -> tuple[float, float]:
    """(start, end) of the first relief episode (x >= l0) after t = 0: the first upward
    crossing of l0 and the first downward one after it (a later creep back into relief
    is a second episode, not a moved end: the knife edge of H6)."""
    post = t_s >= 0
    tp, xp = t_s[post], x[post]
    start = crossing_time(tp, xp, l0, rising=True)
    if not np.isfinite(start):
        return float("nan"), float("nan")
    after = tp >= start
    return start, crossing_time(tp[after], xp[after], l0, rising=False)


def knock_features(t_s: np.ndarray, p1_bar: np.ndarray, p2v_bar: np.ndarray,
                   x_mm: np.ndarray, l0_mm: float, final_window_s: float = 0.01) -> dict:
    """p2V before/max/final, settling, spool timings, p1 before/final/swing."""
    pre = t_s < 0
    post = t_s >= 0
    fin = t_s >= t_s[-1] - final_window_s
    p2e = float(np.mean(p2v_bar[fin]))
    i_max = int(np.argmax(np.where(post, p2v_bar, -np.inf)))
    # exact signals: a settled twin moves by < 0.01 bar over its final window, one still
    # in its transient by far more than a quarter of the band (a simulation too short)
    settled = settling_time(t_s, p2v_bar, p2e, SETTLE_BAND_BAR,
                            final_from_s=t_s[-1] - final_window_s,
                            final_spread_max=SETTLE_BAND_BAR / 4)
    tp, xp = t_s[post], x_mm[post]
    _, relief_end = relief_episode(t_s, x_mm, l0_mm)
    return {
        "p2v_before_bar": float(np.mean(p2v_bar[pre])) if pre.any() else float(p2v_bar[0]),
        "p2v_max_bar": float(p2v_bar[i_max]),
        "t_p2v_max_s": float(t_s[i_max]),
        "p2v_final_bar": p2e,
        "settled_s": settled,
        "t_x_zero_s": crossing_time(tp, xp, 0.0, rising=True),
        "t_relief_end_s": relief_end,
        "x_max_mm": float(np.max(xp)),
        "p1_before_bar": float(np.mean(p1_bar[pre])) if pre.any() else float(p1_bar[0]),
        "p1_final_bar": float(np.mean(p1_bar[fin])),
        "p1_swing_bar": float(np.max(p1_bar[post]) - np.min(p1_bar[post])),
    }


def decay_time(t_s: np.ndarray, p2v_bar: np.ndarray, p_from: float = 63.0,
               p_to: float = 30.0, fit_floor_bar: float = 32.0) -> float:
    """Section 4's decay time t10 = tau ln(p_from / p_to) of the two-way PRV.

    tau is the time constant of the simulated p2V decay after its peak, from a
    least-squares line through ln(p2V) where 1.02 p_to < p2V < 0.95 p2V,max; this
    measures the exponential the paper's estimate assumes, whatever the peak height.
    """
    i = int(np.argmax(p2v_bar))
    t, p = t_s[i:], p2v_bar[i:]
    sel = (p > fit_floor_bar) & (p < 0.95 * p2v_bar[i])
    end = np.flatnonzero(p <= fit_floor_bar)
    if end.size:
        sel[end[0]:] = False
    if sel.sum() < 10:
        return float("nan")
    slope = np.polyfit(t[sel], np.log(p[sel]), 1)[0]
    if slope >= 0:
        return float("nan")
    return float(-1.0 / slope * np.log(p_from / p_to))
