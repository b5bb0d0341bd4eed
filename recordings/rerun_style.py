"""How the bench looks in Rerun, defined once: timelines, the capture window, each
signal's label, unit and colours, and the blueprints of a knock, of the Fig.4/Fig.6
overlay and of the live view. The replay, the run's .rrd and the live view all use it.

Measured and twin of a signal share a hue (the twin lighter), events have their own
colour and sit on the time axis, every series is named with its unit, bar and mm never
share an axis, and every view of a knock opens on the same knock-relative time range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.components import LinkAxis

from recordings.schemas import SAMPLE_SOURCES

TIMELINE = "time"          # s since acquisition start (the sample clock)
SAMPLE_ROOTS = tuple(f"/{src}" for src in SAMPLE_SOURCES)   # /daq, /twin, /residual
KNOCK_TIMELINE = "t_knock"  # s from the detected knock of the recording's repetition
CAPTURE_S = (-0.05, 0.25)  # the window a knock view opens on, s from the knock
APP = "prvbench"           # one knock per recording
OVERLAY_APP = "prvbench-fig4"  # the run's side-by-side comparison (its own blueprint)
LIVE_APP = "prvbench-live"

Rgb = tuple[int, int, int]


def lighter(c: Rgb, f: float = 0.5) -> Rgb:
    """``c`` mixed with white: the same hue, paler."""
    return tuple(round(v + (255 - v) * f) for v in c)  # type: ignore[return-value]


def darker(c: Rgb, f: float = 0.4) -> Rgb:
    """``c`` mixed with black: the same hue, deeper."""
    return tuple(round(v * (1.0 - f)) for v in c)  # type: ignore[return-value]


# the CAN gateway's redundant readings of the DAQ's signals (/can/<signal>), drawn in the
# measured signal's view: a drift trip ("DAQ 22.1 vs CAN 20.0 bar") is seen, not told
CAN_ROOT = "/can"


@dataclass(frozen=True)
class SignalStyle:
    label: str      # the one spelling used everywhere (p2V, not p2v)
    unit: str
    measured: Rgb

    @property
    def twin(self) -> Rgb:
        return lighter(self.measured, 0.55)


SIGNALS: dict[str, SignalStyle] = {
    "p2v_bar": SignalStyle("p2V", "bar", (31, 119, 180)),
    "p1_bar": SignalStyle("p1", "bar", (214, 39, 40)),
    "x_mm": SignalStyle("x", "mm", (44, 160, 44)),
    "x_rv_mm": SignalStyle("x_rv", "mm", (148, 103, 189)),
    "knock_line_v": SignalStyle("knock line", "V", (80, 80, 80)),
}
EVENT_COLOUR: Rgb = (255, 127, 14)        # orange: no signal uses it
KNOCK_MARK_COLOUR: Rgb = (0, 0, 0)
CASE_COLOURS: tuple[Rgb, ...] = ((31, 119, 180), (214, 39, 40), (44, 160, 44),
                                 (148, 103, 189), (255, 127, 14), (140, 86, 75))
MEASURED_WIDTH, TWIN_WIDTH = 1.5, 2.5
# Zoomed out, the viewer averages the points that share a pixel: a 50 bar spike drawn
# from its envelope showed ~43 bar live. MinMax keeps what a knock is about: its peaks.
AGGREGATION = "minmax"


UNIT_LABELS = {"lpm": "l/min", "bar": "bar", "mm": "mm", "v": "V", "s": "s"}


def unit_label(suffix: str) -> str:
    """A channel name's unit suffix as written on axes ("lpm" -> "l/min")."""
    return UNIT_LABELS.get(suffix.lower(), suffix)


def series_name(name: str, source: str) -> str:
    """"p2V measured [bar]", "p2V twin [bar]", "p2V residual [bar]"."""
    st = SIGNALS.get(name)
    if st:
        label, unit = st.label, st.unit
    elif "_" in name:
        label, suffix = name.rsplit("_", 1)
        unit = unit_label(suffix)
    else:
        label, unit = name, ""
    kind = {"daq": "measured", "can": "CAN gateway"}.get(source, source)
    return f"{label} {kind} [{unit}]" if unit else f"{label} {kind}"


def series_style(name: str, source: str) -> rr.SeriesLines:
    st = SIGNALS.get(name)
    colour = ({"twin": st.twin, "can": darker(st.measured)}.get(source, st.measured)
              if st else (120, 120, 120))
    width = TWIN_WIDTH if source == "twin" else MEASURED_WIDTH
    return rr.SeriesLines(names=series_name(name, source), colors=[colour], widths=[width],
                          aggregation_policy=AGGREGATION)


def event_style() -> rr.SeriesPoints:
    return rr.SeriesPoints(names="events", colors=[EVENT_COLOUR], marker_sizes=[5.0],
                           markers=["down"])


def knock_style() -> rr.SeriesPoints:
    return rr.SeriesPoints(names="detected knock", colors=[KNOCK_MARK_COLOUR],
                           marker_sizes=[6.0], markers=["diamond"])


def capture_range(window: tuple[float, float], timeline: str = KNOCK_TIMELINE
                  ) -> rrb.VisibleTimeRange:
    """A fixed window of ``timeline`` (s), e.g. a knock's capture window."""
    return rrb.VisibleTimeRange(timeline,
                                start=rrb.TimeRangeBoundary.absolute(seconds=window[0]),
                                end=rrb.TimeRangeBoundary.absolute(seconds=window[1]))


def _window(time_range: rrb.VisibleTimeRange | None) -> dict:
    """Every view on one time range: linked to the global axis, opening on ``time_range``
    (the whole timeline when None)."""
    linked = {"axis_x": rrb.TimeAxis(link=LinkAxis.LinkToGlobal)}
    return linked if time_range is None else {"time_ranges": [time_range], **linked}


def _axis(rng: tuple[float, float] | None) -> dict:
    return {} if rng is None else {"axis_y": rrb.ScalarAxis(range=rng, zoom_lock=False)}


def _legend(corner: rrb.Corner2D | None) -> dict:
    return {} if corner is None else {"plot_legend": rrb.PlotLegend(corner=corner)}


def readable_range(lo: float, hi: float) -> tuple[float, float]:
    """``lo .. hi`` widened to whole steps of a power of ten at most three to the span, so
    the viewer (which labels power-of-ten grid lines that have room) labels at least both
    ends: on its own range a short view labelled one tick ("0" on the mm view, "80" on
    p1)."""
    span = hi - lo if hi > lo else max(abs(hi), 1.0) * 0.1
    step = 10.0 ** math.floor(math.log10(span))
    if span / step > 3:
        step *= 10
    slack = 0.02 * span      # a hair past a step (noise around 0 V) does not add a step
    a, b = math.floor((lo + slack) / step) * step, math.ceil((hi - slack) / step) * step
    return (round(a, 12), round(b if b > a else a + step, 12))


def padded_range(lo: float, hi: float) -> tuple[float, float]:
    """``lo .. hi`` with a tenth of the span either side (a marker on the edge was half
    drawn)."""
    pad = 0.1 * max(hi - lo, 1e-3)
    return (round(lo - pad, 6), round(hi + pad, 6))


P2V_VIEW = "p2V [bar]: measured vs twin"
P1_VIEW = "p1 [bar]: measured vs twin"
MM_VIEW = "x (PRV spool), x_rv (relief valve) [mm]"
KNOCK_VIEW = "knock line [V] and the detected knock"
KNOCK_VIEWS: tuple[tuple[str, tuple[str, ...]], ...] = (
    # (title, entity paths): bar and mm never share a view
    (P2V_VIEW, ("/daq/p2v_bar", "/twin/p2v_bar", "/can/p2v_bar", "/markers/events")),
    (P1_VIEW, ("/daq/p1_bar", "/twin/p1_bar", "/can/p1_bar")),
    (MM_VIEW, ("/daq/x_mm", "/twin/x_mm", "/can/x_mm", "/daq/x_rv_mm", "/twin/x_rv_mm",
               "/can/x_rv_mm")),
    ("residual p1, p2V [bar] (measured - twin)", ("/residual/p1_bar", "/residual/p2v_bar")),
    ("residual x, x_rv [mm] (measured - twin)", ("/residual/x_mm", "/residual/x_rv_mm")),
    (KNOCK_VIEW, ("/daq/knock_line_v", "/markers/knock")),
)
# Where a view's legend hides nothing (seen in headless-Chromium screenshots): the
# viewer's default, bottom left, covered the dip after the p2V peak, the pre-knock p1 at
# the bottom edge and the detected-knock marker. After a knock p2V and p1 settle low on
# the right, and the knock line high. The overlay views (p2V) take the top right too.
LEGEND_CORNERS = {P2V_VIEW: rrb.Corner2D.RightTop, P1_VIEW: rrb.Corner2D.RightTop,
                  KNOCK_VIEW: rrb.Corner2D.RightBottom}
# A view's y range from what it draws in the capture window (lo, hi) -> range; the
# others keep the viewer's own (they label well).
Y_RANGES = {P1_VIEW: readable_range, MM_VIEW: readable_range, KNOCK_VIEW: padded_range}


def knock_blueprint(present: set[str] | None = None, *, knock: bool = True,
                    y_ranges: dict[str, tuple[float, float]] | None = None,
                    window: tuple[float, float] = CAPTURE_S,
                    extra: dict[str, list[str]] | None = None,
                    time_range: rrb.VisibleTimeRange | None = None) -> rrb.Blueprint:
    """One knock: p2V, p1, the displacements, residuals in bar and in mm, the knock line
    with the detected knock, and the event log; all on t_knock over the capture window
    (on acquisition time, whole, when the recording has no knock; ``time_range`` instead
    when given). ``present``: the entity paths the recording has (views with none of them
    are left out); ``y_ranges``: view title -> its y range; ``extra``: further views
    (title -> paths), e.g. a simulation's internal pressures and flows."""
    timeline = KNOCK_TIMELINE if knock else TIMELINE
    if time_range is None and knock:
        time_range = capture_range(window)
    w = _window(time_range)
    views = []
    for title, paths in list(KNOCK_VIEWS) + list((extra or {}).items()):
        have = [p for p in paths if present is None or p in present]
        if not [p for p in have if not p.startswith("/markers")]:
            continue
        views.append(rrb.TimeSeriesView(name=title, origin="/", contents=have, **w,
                                        **_axis((y_ranges or {}).get(title)),
                                        **_legend(LEGEND_CORNERS.get(title))))
    if present is None or "/events" in present:
        views.append(rrb.TextLogView(name="Events", origin="/events"))
    head, tail = views[:3], views[3:]
    rows = head + [rrb.Horizontal(*tail[i:i + 2]) if i + 1 < len(tail) else tail[i]
                   for i in range(0, len(tail), 2)]
    shares = [3] + [2] * (len(rows) - 1)
    if len(shares) > 2:
        shares[2] = 3               # the mm view: room for its tick labels
    return rrb.Blueprint(rrb.Vertical(*rows, row_shares=shares), rrb.TimePanel(timeline=timeline),
                         collapse_panels=True)


def overlay_blueprint(cases: list[str], figures: dict[str, str],
                      window: tuple[float, float] = CAPTURE_S) -> rrb.Blueprint:
    """The run side by side: one view per case (every repetition and the twin) and the
    Fig.4 / Fig.6 overlays (``figures``: entity root -> title), like the report."""
    w = _window(capture_range(window))
    legend = _legend(LEGEND_CORNERS[P2V_VIEW])
    overlays = [rrb.TimeSeriesView(name=f"{title} [bar]", origin=f"/{root}", **w, **legend)
                for root, title in figures.items()]
    per_case = [rrb.TimeSeriesView(name=f"Case {c}: p2V [bar], repetitions and twin",
                                   origin=f"/fig4/{c}", **w, **legend) for c in cases]
    parts = []
    if overlays:
        parts.append(rrb.Horizontal(*overlays))
    if per_case:
        parts.append(rrb.Grid(*per_case))
    return rrb.Blueprint(rrb.Vertical(*parts) if parts else rrb.Vertical(),
                         rrb.TimePanel(timeline=KNOCK_TIMELINE), collapse_panels=True)


LIVE_FOLLOW_S = 3.0


def live_blueprint() -> rrb.Blueprint:
    """The live view: the knock's views on run time, following the run (its last
    LIVE_FOLLOW_S seconds); the t_knock timeline shows each knock's capture window."""
    follow = rrb.VisibleTimeRange(TIMELINE,
                                  start=rrb.TimeRangeBoundary.cursor_relative(
                                      seconds=-LIVE_FOLLOW_S),
                                  end=rrb.TimeRangeBoundary.cursor_relative(seconds=0.0))
    return knock_blueprint(None, knock=False, time_range=follow)


__all__ = [
    "APP",
    "CAPTURE_S",
    "EVENT_COLOUR",
    "KNOCK_TIMELINE",
    "KNOCK_VIEWS",
    "LIVE_APP",
    "OVERLAY_APP",
    "SIGNALS",
    "TIMELINE",
    "event_style",
    "knock_blueprint",
    "knock_style",
    "lighter",
    "live_blueprint",
    "overlay_blueprint",
    "series_name",
    "series_style",
    "unit_label",
]
