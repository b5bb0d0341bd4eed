"""DAQ against the CAN gateway's redundant reading in the steady state before each knock.

The interlock trips when the two disagree by more than its drift tolerance; below it
nothing was said, so a transducer drifting knock after knock stayed invisible until the
run it tripped. Each knock's difference (DAQ - CAN), in the signal's unit, goes into the
report and summary.json: the trend is seen runs before the trip. Informational: the
verdict rests on the tolerances and the interlocks.
"""

from __future__ import annotations

import numpy as np

from analysis.feature_specs import KNOCK_WINDOW_S

# the steady state before the knock: the knock window's pre-trigger part (no chunk is
# decoded again for it), up to 2 ms before the knock (its line's edge and CAN's latency
# stay out): 18 ms, ~170 DAQ samples and 18 frames of a 1 ms CAN message
STEADY_BEFORE_S = (KNOCK_WINDOW_S[0], -0.002)
MIN_CAN_VALUES = 2          # fewer in the window: no difference stated


def steady_agreement(daq: dict[str, tuple[np.ndarray, np.ndarray]],
                     can: dict[str, tuple[np.ndarray, np.ndarray]], t_knock_s: float,
                     tolerances: dict[str, float] | None = None
                     ) -> dict[str, dict[str, float]]:
    """Per signal measured by both (each as (t_s, values)): the DAQ's mean and the
    gateway's median over the steady window before the knock, DAQ - CAN, and where
    ``tolerances`` has the interlock's drift tolerance, it and the difference's share
    of it (1.0: where the interlock trips)."""
    lo, hi = t_knock_s + STEADY_BEFORE_S[0], t_knock_s + STEADY_BEFORE_S[1]
    out = {}
    for name, (td, vd) in daq.items():          # in the order the DAQ's are given
        if name not in can:
            continue
        tc, vc = can[name]
        d = vd[(td >= lo) & (td <= hi)]
        c = vc[(tc >= lo) & (tc <= hi)]
        d, c = d[np.isfinite(d)], c[np.isfinite(c)]
        if len(c) < MIN_CAN_VALUES or not len(d):
            continue
        m, r = float(np.mean(d)), float(np.median(c))
        out[name] = {"daq": m, "can": r, "difference": m - r}
        tol = (tolerances or {}).get(name)
        if tol:
            out[name] |= {"tolerance": tol, "share": abs(m - r) / tol}
    return out


__all__ = ["STEADY_BEFORE_S", "steady_agreement"]
