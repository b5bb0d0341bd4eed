"""Report figures (matplotlib, Agg): Fig.4-style traces per case, the Fig.4 overlay of
the three volumes and the Fig.6 flow comparison. Units on every axis.

Drawn for a page about 60 em wide: 1000 px figures at 11-12 pt, each quantity on its
own panel (p2V, p1, spool displacements), measured in colour and the twin as a black
dashed line drawn on top, so it stays visible where the two agree.
"""

from __future__ import annotations

import threading
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure  # no pyplot: no GUI backend, a faster import
from matplotlib.transforms import Bbox

from analysis.knock import KnockAnalysis, by_valve

COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")
DPI = 100
FONT = {"font.size": 11, "axes.titlesize": 12, "axes.labelsize": 11, "legend.fontsize": 10,
        "xtick.labelsize": 10, "ytick.labelsize": 10}
TWIN_STYLE = {"color": "black", "ls": (0, (4, 2)), "lw": 1.4, "zorder": 5}
# signal, label (one spelling: p2V), panel, colour
SIGNALS = (("p2v_bar", "p2V", 0, COLORS[0]), ("p1_bar", "p1", 1, COLORS[1]),
           ("x_mm", "x (PRV spool)", 2, COLORS[2]), ("x_rv_mm", "x_rv (relief valve)", 2,
                                                     COLORS[3]))
PANELS = ("p2V (bar)", "p1 (bar)", "displacement (mm)")
VALVE_STYLES = ("solid", (0, (1, 1.5)), (0, (6, 1.5, 1, 1.5)))   # a case's valves apart
# fixed margins (fractions of the figure) for 10 in wide figures with 11 pt labels
CASE_MARGINS = {"left": 0.075, "right": 0.985, "top": 0.955, "bottom": 0.065, "hspace": 0.1}
OVERLAY_MARGINS = {"left": 0.075, "right": 0.985, "top": 0.92, "bottom": 0.11}


def figure(*, margins: dict | None = None, **kw) -> Figure:
    """A figure drawn straight to Agg (no pyplot state to leak between figures).

    With ``margins`` (``subplots_adjust`` fractions) the layout is fixed instead of
    constrained: constrained layout measures every tick label's extent and was half the
    report's rendering time, so the report's own figures, whose labels are known, use
    fixed margins."""
    if margins is None:
        return Figure(layout="constrained", **kw)
    fig = Figure(**kw)
    fig.subplots_adjust(**margins)
    return fig


def _save(fig, path: Path) -> Path:
    # zlib level 1: a third of the PNG time for files ~10 % larger
    fig.savefig(path, dpi=DPI, pil_kwargs={"compress_level": 1})
    return path


class _Canvas:
    """A report figure's figure and axes, kept and redrawn rather than made anew.

    Making the case figure's three panels and, at its first draw, their ~55 tick objects
    (each a deep copy of a prototype, with its marker paths) was over a quarter of each
    case figure's time (277 -> 199 ms here; the report of 12 recordings on one worker
    0.94 -> 0.76 s); a report draws one per case, and the runs of a campaign one report
    each. The axes keep their fixed parts (labels, grid, ticks); :meth:`clear` removes
    what a figure drew and returns the limits to those of new axes, so a figure is
    pixel for pixel the one drawn alone (tested). One per thread (a Dask worker's
    threads draw at once); a forked worker has its own copy."""

    def __init__(self, make):
        with matplotlib.rc_context(FONT):
            self.fig, self.axes = make()

    def clear(self) -> None:
        """What a figure drew removed, the limits those of new axes."""
        for ax in self.axes:
            for artist in (*ax.collections, *ax.lines):
                artist.remove()
            if ax.legend_ is not None:
                ax.legend_.remove()
            ax.dataLim.set_points(Bbox.null().get_points())
            ax.viewLim.set_points(Bbox.unit().get_points())
            ax.set_autoscale_on(True)


_canvases = threading.local()


def _canvas(kind: str, make) -> _Canvas:
    """This thread's canvas of ``kind``, cleared for the next figure."""
    canvas = getattr(_canvases, kind, None)
    if canvas is None:
        canvas = _Canvas(make)
        setattr(_canvases, kind, canvas)
    else:
        canvas.clear()        # cleared after its last figure too; a figure cut short
    return canvas


def _saved(canvas: _Canvas, path: Path) -> Path:
    """The canvas's figure written to ``path``, then cleared: a kept canvas holds no
    report's traces after it (a case of a long campaign's knocks is tens of MB)."""
    try:
        return _save(canvas.fig, path)
    finally:
        canvas.clear()


def _case_axes():
    fig = figure(figsize=(10, 8.5), margins=CASE_MARGINS)
    axes = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2, 2]})
    for ax, ylabel in zip(axes, PANELS, strict=True):
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t from the knock (ms)")
    return fig, tuple(axes)


def _overlay_axes():
    fig = figure(figsize=(10, 5), margins=OVERLAY_MARGINS)
    ax = fig.subplots()
    ax.set_xlabel("t from the knock (ms)")
    ax.set_ylabel("p2V (bar)")
    ax.grid(alpha=0.3)
    return fig, (ax,)


def case_figure(case_id: str, knocks: list[KnockAnalysis], path: Path) -> Path:
    """p2V, p1 and the spool displacements on three panels: repetitions overlaid,
    the twin dashed on top."""
    with matplotlib.rc_context(FONT):
        canvas = _canvas("case", _case_axes)
        axes = canvas.axes
        # one collection per signal and kind, not a line per repetition: a case of 30
        # knocks is 8 artists, not 240 (half the drawing time); a line style per valve
        # when the knocks come from more than one (two valves' bundles told apart)
        valves = _per_valve(knocks)
        for name, label, panel, color in SIGNALS:
            ax = axes[panel]
            for which, ks, ls in valves:
                meas = [_ms(k.traces[name]) for k in ks if name in k.traces]
                if meas:
                    ax.add_collection(LineCollection(meas, colors=color, linewidths=1.2,
                                                     linestyles=[ls], alpha=0.8,
                                                     label=f"{label} measured{which}"))
            twin = [_ms(k.twin_traces[name]) for k in knocks if name in k.twin_traces]
            if twin:
                style = dict(TWIN_STYLE, color="black" if name != "x_rv_mm" else "dimgrey")
                ax.add_collection(LineCollection(
                    twin, colors=style["color"], linestyles=[style["ls"]],
                    linewidths=style["lw"], zorder=style["zorder"], label=f"{label} twin"))
        for ax in axes:
            ax.autoscale_view()
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="upper right", ncols=2)
        of = f" of {len(valves)} valves" if len(valves) > 1 else ""
        axes[0].set_title(f"Case {case_id}: {len(knocks)} knock(s){of}, measured (colour) "
                          "vs twin (black dashed)", y=1.0)  # fixed y: no title auto-layout
        return _saved(canvas, path)


def _per_valve(knocks: list[KnockAnalysis]) -> list[tuple[str, list[KnockAnalysis], object]]:
    """(label suffix, knocks, line style) per valve measured: one group, unlabelled and
    solid, when the knocks come from one valve."""
    valves = by_valve(knocks)
    which = (lambda v: f", valve {v}") if len(valves) > 1 else (lambda _v: "")
    return [(which(v), ks, VALVE_STYLES[i % len(VALVE_STYLES)])
            for i, (v, ks) in enumerate(valves.items())]


def _ms(trace: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """A trace as an (n, 2) polyline with time in ms."""
    t, y = trace
    return np.column_stack((t * 1e3, y))


def _mean_trace(knocks: list[KnockAnalysis], name: str, twin: bool = False):
    traces = [(k.twin_traces if twin else k.traces).get(name) for k in knocks]
    traces = [t for t in traces if t is not None]
    if not traces:
        return None
    t0 = traces[0][0]
    return t0, np.mean([np.interp(t0, t, y) for t, y in traces], axis=0)


def overlay_figure(groups: dict[str, list[KnockAnalysis]], title: str, path: Path,
                   labels: dict[str, str] | None = None) -> Path:
    """Mean p2V of each case, measured solid and twin dashed in the same colour (the
    measured mean per valve, dotted or dash-dotted for the second and third, when a
    case's knocks come from more than one)."""
    labels = labels or {}
    with matplotlib.rc_context(FONT):
        canvas = _canvas("overlay", _overlay_axes)
        (ax,) = canvas.axes
        for i, (cid, ks) in enumerate(groups.items()):
            tw = _mean_trace(ks, "p2v_bar", twin=True)
            c = COLORS[i % len(COLORS)]
            # a mean per valve: one mean over two valves is neither valve's transient
            for which, kv, ls in _per_valve(ks):
                m = _mean_trace(kv, "p2v_bar")
                if m is not None:
                    ax.plot(m[0] * 1e3, m[1], color=c, lw=1.6, ls=ls,
                            label=f"{labels.get(cid, cid)} measured{which}")
            if tw is not None:
                ax.plot(tw[0] * 1e3, tw[1], color=c, lw=1.4, ls=(0, (4, 2)), zorder=5,
                        label=f"{labels.get(cid, cid)} twin")
        ax.set_title(title, y=1.0)
        ax.legend(ncols=2)
        return _saved(canvas, path)
