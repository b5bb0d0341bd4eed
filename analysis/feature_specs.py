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


FEATURES = (
    FeatureSpec("p2v_before_bar", "bar", "p2V before the knock"),
    FeatureSpec("p2v_max_bar", "bar", "p2V,max (filtered)"),
    FeatureSpec("t_p2v_max_s", "s", "time of p2V,max"),
    FeatureSpec("overshoot_bar", "bar", "p2V,max - p2e"),
    FeatureSpec("p2e_bar", "bar", "final reduced pressure p2e"),
    FeatureSpec("static_error_bar", "bar", "p2e - p20"),
    FeatureSpec("settled_s", "s", "settling time (p2V within the band around p2e)"),
    FeatureSpec("t_x_zero_s", "s", "x reaches 0"),
    FeatureSpec("t_relief_start_s", "s", "relief mode (x >= l0) starts"),
    FeatureSpec("t_relief_end_s", "s", "relief mode ends"),
    FeatureSpec("relief_span_s", "s", "duration of relief mode"),
    FeatureSpec("x_max_mm", "mm", "x_max in relief"),
    FeatureSpec("p1_before_bar", "bar", "p1 before the knock"),
    FeatureSpec("p1_after_bar", "bar", "p1 after the transient"),
    FeatureSpec("p1_swing_bar", "bar", "p1 swing during the transient"),
)
UNITS = {f.name: f.unit for f in FEATURES}
# Signals compared sample by sample with the twin; a plan's tolerance rmse_<signal>
# bounds the RMSE of one of them.
COMPARED_SIGNALS = ("p1_bar", "p2v_bar", "x_mm", "x_rv_mm")
TOLERANCE_NAMES = tuple(f.name for f in FEATURES) + tuple(f"rmse_{s}" for s in
                                                          COMPARED_SIGNALS)


def tolerance_unit(name: str) -> str:
    """The unit of a tolerance: its feature's, or for rmse_<signal> the signal's."""
    return UNITS.get(name) or name.rsplit("_", 1)[-1]
