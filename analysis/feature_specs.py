"""What each knock feature is: name (unit in it), unit and description. Kept apart from
the computation (scipy) so plans can name features in their tolerances cheaply."""

from __future__ import annotations

from dataclasses import dataclass

# the knock window the features and the comparison are computed on (s around the
# knock): a recording must cover it, so a plan captures at least its end after a knock
KNOCK_WINDOW_S = (-0.02, 0.25)


@dataclass(frozen=True)
class FeatureSpec:
    name: str
    unit: str
    description: str
    signal: str           # the signal it is computed from: without it, it cannot be judged
    # how its transducer's uncertainty enters it (analysis.uncertainty): "level" (a value
    # of the signal: gain and offset), "span" (a difference of two values of it: the
    # offset cancels) or "time" (sampling and the transducer's delay)
    kind: str = "level"
    level_of: str = ""    # a level's magnitude for the gain term, when not its own


FEATURES = (
    FeatureSpec("p2v_before_bar", "bar", "p2V before the knock", "p2v_bar"),
    FeatureSpec("p2v_max_bar", "bar", "p2V,max (filtered)", "p2v_bar"),
    FeatureSpec("t_p2v_max_s", "s", "time of p2V,max", "p2v_bar", "time"),
    FeatureSpec("overshoot_bar", "bar", "p2V,max - p2e", "p2v_bar", "span"),
    FeatureSpec("p2e_bar", "bar", "final reduced pressure p2e", "p2v_bar"),
    FeatureSpec("static_error_bar", "bar", "p2e - p20", "p2v_bar", "level", "p2e_bar"),
    FeatureSpec("settled_s", "s", "settling time (p2V within the band around p2e)",
                "p2v_bar", "time"),
    FeatureSpec("t_x_zero_s", "s", "x reaches 0", "x_mm", "time"),
    FeatureSpec("t_relief_start_s", "s", "relief mode (x >= l0) starts", "x_mm", "time"),
    FeatureSpec("t_relief_end_s", "s", "relief mode ends", "x_mm", "time"),
    FeatureSpec("relief_span_s", "s", "duration of relief mode", "x_mm", "time"),
    FeatureSpec("x_max_mm", "mm", "x_max in relief", "x_mm"),
    FeatureSpec("p1_before_bar", "bar", "p1 before the knock", "p1_bar"),
    FeatureSpec("p1_after_bar", "bar", "p1 after the transient", "p1_bar"),
    FeatureSpec("p1_swing_bar", "bar", "p1 swing during the transient", "p1_bar", "span"),
)
UNITS = {f.name: f.unit for f in FEATURES}
SIGNAL_OF = {f.name: f.signal for f in FEATURES}
# Signals compared sample by sample with the twin; a plan's tolerance rmse_<signal>
# bounds the RMSE of one of them.
COMPARED_SIGNALS = ("p1_bar", "p2v_bar", "x_mm", "x_rv_mm")
TOLERANCE_NAMES = tuple(f.name for f in FEATURES) + tuple(f"rmse_{s}" for s in
                                                          COMPARED_SIGNALS)


def tolerance_signal(name: str) -> str:
    """The signal a tolerance is judged on: its feature's, or rmse_<signal>'s."""
    return SIGNAL_OF.get(name) or name[len("rmse_"):]


def tolerance_unit(name: str) -> str:
    """The unit of a tolerance: its feature's, or for rmse_<signal> the signal's."""
    return UNITS.get(name) or name.rsplit("_", 1)[-1]


# Every time feature is read inside the knock window on both sides (measured and twin),
# so no two differ by more than the window's length.
TIME_REACH_S = KNOCK_WINDOW_S[1] - KNOCK_WINDOW_S[0]
_KIND = {f.name: f.kind for f in FEATURES}


def reading_reach(name: str, lo: float, hi: float, unit: str, where: str
                  ) -> tuple[float, str]:
    """A channel's reach for unfailable_tolerances: the span it reads (``lo .. hi``,
    its calibration short of the rails), with ``where`` that is stated."""
    return hi - lo, (f"{name} reads {lo:.4g} .. {hi:.4g} {unit} ({where}), so no knock is "
                     "measured that far from the twin")


def unfailable_tolerances(tolerances: dict[str, float],
                          reach: dict[str, tuple[float, str]]) -> list[str]:
    """The tolerances no knock could fail, a line each saying why: a time as long as the
    knock window, a signal's as wide as the most it can be measured apart from the twin
    (``reach``: per signal, that bound and what sets it, for example its interlock or
    its transducer's readable range). Such a tolerance judges nothing, and a knock
    "passed" on it is a false PASS."""
    out = []
    for name, tol in tolerances.items():
        if _KIND.get(name) == "time":
            bound, why = TIME_REACH_S, (f"every time is read inside the knock window "
                                        f"({KNOCK_WINDOW_S[0]:g} .. {KNOCK_WINDOW_S[1]:g} "
                                        f"s), so no time is measured {TIME_REACH_S:g} s from the "
                                        "twin's")
        elif (r := reach.get(tolerance_signal(name))) is not None:
            bound, why = r
        else:
            continue
        if tol >= bound:
            out.append(f"{name}: {tol:g} {tolerance_unit(name)} could never fail: {why}")
    return out
