"""The report's "history" section: where this run stands in its valve's history and in
its type's population, from the run catalogue (analysis.catalogue).

One figure per report: a panel per headline feature, each case's run means of its error
against the twin (what the drift charts hold) over the valve's runs with the chart's
centre and 3-sigma limits, this run marked; and a table of
this run's value against the type's population (the latest run of every other valve of
the type): its percentile and the population's median.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from analysis.catalogue.drift import SIGMA_FLOOR, drift, series
from analysis.catalogue.store import HEADLINE, Catalogue

BASELINE = 5
# what the drift charts hold: each feature's error against the twin in the knock's oil
LABELS = {"p2v_max_bar": "p2V,max - twin (bar)", "p2e_bar": "p2e - twin (bar)",
          "settled_s": "settled - twin (s)", "t_x_zero_s": "x reaches 0 - twin (s)",
          "relief_span_s": "relief span - twin (s)"}


def history_section(cat: Catalogue, valve: str, run_uid: str | None, figs: Path) -> tuple[
        str, dict]:
    """(html, summary dict) of the valve's history; empty html if it has no history."""
    import matplotlib

    from analysis.figures import COLORS, DPI, FONT, figure

    ser = series(cat, valve)
    if not ser:
        return "", {}
    signals, charts = drift(cat, valve, BASELINE)
    valves = cat.valves()
    vtype = next((v["valve_type"] for v in valves if v["serial"] == valve), "")
    peers = [v["serial"] for v in valves if v["valve_type"] == vtype and v["serial"] != valve]
    peer_last: dict[tuple[str, str], list[float]] = {}
    for p in peers:
        for key, s in series(cat, p).items():
            peer_last.setdefault(key, []).append(s[-1][1])
    cases = sorted({c for c, _ in ser})
    rows, summary = [], {"valve": valve, "valve_type": vtype, "signals": [
        s.line() for s in signals], "charted": bool(charts), "features": {}}
    with matplotlib.rc_context(FONT):
        fig = figure(figsize=(10, 2.0 * len(HEADLINE)))
        axes = fig.subplots(len(HEADLINE), 1, sharex=True)
        for ax, f in zip(axes, HEADLINE, strict=True):
            for k, case in enumerate(cases):
                s = ser.get((case, f))
                if not s:
                    continue
                x = np.arange(1, len(s) + 1)
                y = np.array([v for _, v in s])
                c = COLORS[k % len(COLORS)]
                ax.plot(x, y, "o-", color=c, ms=3, lw=1, label=case)
                base = y[:BASELINE]
                centre = float(base.mean())
                sd = max(float(base.std(ddof=1)) if base.size > 1 else 0.0,
                         SIGMA_FLOOR.get(f, 0.0))
                for lim in (centre - 3 * sd, centre + 3 * sd):
                    ax.axhline(lim, color=c, lw=0.6, ls=":")
                mine = [i for i, (uid, _) in enumerate(s) if uid == run_uid]
                if mine:
                    ax.plot(x[mine], y[mine], "s", color="black", ms=7, zorder=6,
                            label="this run" if k == 0 else None)
                    value = float(y[mine[-1]])
                    pop = peer_last.get((case, f), [])
                    pct = 100.0 * np.mean([p <= value for p in pop]) if pop else None
                    rows.append((case, f, value, centre, sd, len(pop),
                                 float(np.median(pop)) if pop else None, pct))
                    summary["features"][f"{case}/{f}"] = {
                        "value": value, "centre": centre, "sigma": sd,
                        "population_n": len(pop), "population_percentile": pct}
            ax.set_ylabel(LABELS.get(f, f))
            ax.grid(alpha=0.3)
        axes[0].legend(ncols=min(5, len(cases) + 1), loc="upper left")
        axes[-1].set_xlabel(f"run of valve {valve} (1 = oldest); dotted: 3-sigma limits "
                            f"from the first {BASELINE} runs")
        axes[0].set_title(f"History of valve {valve} ({vtype})")
        path = figs / "history.png"
        fig.savefig(path, dpi=DPI)

    def fmt(v, unit=""):
        return "&ndash;" if v is None else f"{v:.4g}{unit}"

    table = "".join(
        f"<tr><td>{html.escape(c)}</td><td>{f}</td><td>{fmt(v)}</td><td>{fmt(m)} &plusmn; "
        f"{fmt(3 * s)}</td><td>{n}</td><td>{fmt(med)}</td><td>{fmt(p, ' %')}</td></tr>"
        for c, f, v, m, s, n, med, p in rows)
    runs = max(len(s) for s in ser.values())
    drift_html = "".join(f"<li>{html.escape(s.line())}</li>" for s in signals) or (
        "<li>no drift</li>" if charts else   # no chart: not judged, never "no drift"
        f"<li>not charted yet: a chart starts after {BASELINE} judged runs of a case "
        f"({runs} so far)</li>")
    from analysis.report import _img

    page = (f'<section id="history"><h2>History of valve {html.escape(valve)}</h2>'
            f"{_img(path, f'History of valve {valve}')}"
            "<table><tr><th>case</th><th>feature</th><th>this run</th><th>valve's centre "
            "&plusmn; 3 sigma</th><th>valves of the type</th><th>their median</th>"
            "<th>this run's percentile</th></tr>" + table + "</table>"
            f"<h3>Drift of this valve</h3><ul>{drift_html}</ul></section>")
    return page, summary


__all__ = ["history_section"]
