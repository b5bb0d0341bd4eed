"""Report figures (matplotlib, Agg): Fig.4-style traces per case, the Fig.4 overlay of
the three volumes and the Fig.6 flow comparison. Units on every axis."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from analysis.knock import KnockAnalysis

COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def case_figure(case_id: str, knocks: list[KnockAnalysis], path: Path) -> Path:
    """p2V and p1 (top), x and x_rv (bottom): repetitions overlaid, twin dashed."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8.5, 6.2), sharex=True)
    ax1b = ax1.twinx()
    # signal, axis, measured colour, twin colour, twin line width
    lines = (("p2v_bar", ax1, COLORS[0], "k", 1.0), ("p1_bar", ax1b, COLORS[1], "grey", 1.0),
             ("x_mm", ax2, COLORS[2], "k", 0.8), ("x_rv_mm", ax2, COLORS[3], "k", 0.8))
    for i, k in enumerate(knocks):
        for name, ax, color, twin_color, twin_lw in lines:
            short = name.rsplit("_", 1)[0]
            if name in k.traces:
                t, y = k.traces[name]
                ax.plot(t * 1e3, y, color=color, lw=1.0, alpha=0.85,
                        label=f"{short} measured" if i == 0 else None)
            if name in k.twin_traces:
                t, y = k.twin_traces[name]
                ax.plot(t * 1e3, y, color=twin_color, lw=twin_lw, ls="--",
                        label=f"{short} twin" if i == 0 else None)
    ax1.set_ylabel("p2V (bar)")
    ax1b.set_ylabel("p1 (bar)")
    ax2.set_ylabel("x, x_rv (mm)")
    ax2.set_xlabel("t from the knock (ms)")
    ax1.set_title(f"{case_id}: {len(knocks)} knock(s), measured vs twin")
    h1, l1 = ax1.get_legend_handles_labels()
    h2, l2 = ax1b.get_legend_handles_labels()
    ax1.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper right")
    ax2.legend(fontsize=7, loc="upper right")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    return _save(fig, path)


def _mean_trace(knocks: list[KnockAnalysis], name: str, twin: bool = False):
    traces = [(k.twin_traces if twin else k.traces).get(name) for k in knocks]
    traces = [t for t in traces if t is not None]
    if not traces:
        return None
    t0 = traces[0][0]
    return t0, np.mean([np.interp(t0, t, y) for t, y in traces], axis=0)


def overlay_figure(groups: dict[str, list[KnockAnalysis]], title: str, path: Path,
                   label=lambda cid, ks: cid) -> Path:
    fig, ax = plt.subplots(figsize=(8.5, 4.2))
    for i, (cid, ks) in enumerate(groups.items()):
        m = _mean_trace(ks, "p2v_bar")
        tw = _mean_trace(ks, "p2v_bar", twin=True)
        c = COLORS[i % len(COLORS)]
        if m is not None:
            ax.plot(m[0] * 1e3, m[1], color=c, lw=1.3, label=f"{label(cid, ks)} measured")
        if tw is not None:
            ax.plot(tw[0] * 1e3, tw[1], color=c, lw=1.0, ls="--", label=f"{label(cid, ks)} twin")
    ax.set_xlabel("t from the knock (ms)")
    ax.set_ylabel("p2V (bar)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)
