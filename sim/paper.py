"""The paper's headline values (MODEL-NOTES.md's table) by case, in feature names with
units: one home for the numbers that the CLI, the acceptance table's cases and the
reports show beside the twin's and the rig's."""

from __future__ import annotations

from typing import NamedTuple

# (V cm3, q20 l/min) -> feature -> value
PAPER_VALUES: dict[tuple[float, float], dict[str, float]] = {
    (105.0, 10.0): {"p2v_before_bar": 20.0, "p2v_max_bar": 60.0, "p2e_bar": 30.0,
                    "p2v_final_bar": 30.0, "static_error_bar": 10.0, "settled_s": 0.035,
                    "t_x_zero_s": 0.008, "t_relief_end_s": 0.0225, "x_max_mm": 0.35,
                    "p1_before_bar": 80.0, "p1_after_bar": 88.0, "p1_final_bar": 88.0,
                    "p1_swing_bar": 10.0},
    (105.0, 5.0): {"p2v_max_bar": 42.0},
}
REFERENCE_CASE = (105.0, 10.0)
# What the paper says without a number (Fig.4: the peak falls as V grows).
PAPER_NOTES: dict[tuple[float, float], dict[str, str]] = {
    (250.0, 10.0): {"p2v_max_bar": "below the V = 105 cm3 peak (Fig.4: falls with V)"},
    (700.0, 10.0): {"p2v_max_bar": "below the V = 250 cm3 peak (Fig.4: falls with V)"},
}


def paper_values(volume_cm3: float | None, q20_lpm: float | None) -> dict[str, float]:
    """The paper's values for a case (empty if the paper gives none for it)."""
    key = (float(volume_cm3 or REFERENCE_CASE[0]), float(q20_lpm or REFERENCE_CASE[1]))
    return PAPER_VALUES.get(key, {})


def paper_note(volume_cm3: float | None, q20_lpm: float | None) -> dict[str, str]:
    """The paper's statements without a number for a case (empty if none)."""
    key = (float(volume_cm3 or REFERENCE_CASE[0]), float(q20_lpm or REFERENCE_CASE[1]))
    return PAPER_NOTES.get(key, {})


class CrossCaseFigure(NamedTuple):
    """A figure of the paper that sets cases side by side: the cases holding ``held`` at
    ``value``, labelled by the quantity they vary."""
    name: str
    held: str
    value: float
    varied_label: str   # format of a case's label, from its case dict
    title: str


# Fig.4: every volume at q20 = 10 l/min; Fig.6: both flows at V = 105 cm3.
CROSS_CASE_FIGURES: tuple[CrossCaseFigure, ...] = (
    CrossCaseFigure("fig4_volumes", "q20_lpm", 10.0, "V = {volume_cm3:g} cm3",
                    "Fig.4: p2V after the knock for each volume V (q20 = 10 l/min)"),
    CrossCaseFigure("fig6_flow", "volume_cm3", 105.0, "q20 = {q20_lpm:g} l/min",
                    "Fig.6: p2V after the knock at q20 = 10 and 5 l/min (V = 105 cm3)"),
)


def cross_case_figures(cases: dict[str, dict]) -> list[tuple[CrossCaseFigure, dict[str, str]]]:
    """The paper's cross-case figures a set of cases (id -> case dict) can draw, each
    with its cases' labels (a figure needs two cases)."""
    out = []
    for fig in CROSS_CASE_FIGURES:
        sel = {cid: fig.varied_label.format(**{k: float(v or 0) for k, v in c.items()
                                                if k in ("volume_cm3", "q20_lpm")})
               for cid, c in cases.items() if float(c.get(fig.held) or 0) == fig.value}
        if len(sel) >= 2:
            out.append((fig, sel))
    return out
