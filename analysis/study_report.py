"""A design study's ``index.html``: per grid block, line plots of each metric over its
first varied input (one line per value of the second), a heat map where a block varies
two inputs over more than two values each; for a sampled study, each metric against each
input and its distribution; the sensitivity table (SRC, R^2), the share of cases over
each limit, and the failed cases."""

from __future__ import annotations

import html
import math
from pathlib import Path

import numpy as np

from analysis.study import UNITS, Study, sensitivity

SHOWN = ("p2v_max_bar", "settled_s", "p2v_final_bar", "x_max_mm")


def _label(name: str) -> str:
    unit = UNITS.get(name) or {"volume_cm3": "cm3", "q20_lpm": "l/min", "p10_bar": "bar",
                               "p20_bar": "bar", "t1_ms": "ms"}.get(name, "x file value")
    return f"{name} ({unit})"


def write_study_report(study: Study, rows: list[dict], out: Path) -> Path:
    import matplotlib

    from analysis.figures import COLORS, DPI, FONT, figure
    from analysis.report import _img

    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    parts: list[str] = []
    with matplotlib.rc_context(FONT):
        blocks = study.blocks or [list(range(len(rows)))]
        for b, idx in enumerate(blocks):
            rs = [rows[i] for i in idx if rows[i]["status"] == "ok"]
            varied = [k for k in study.inputs if len({rows[i].get(k) for i in idx}) > 1]
            if not rs or not varied:
                continue
            fig = figure(figsize=(10, 7))
            axes = fig.subplots(2, 2)
            x_key = varied[-1] if study.method == "grid" else varied[0]
            groups = varied[0] if study.method == "grid" and len(varied) > 1 else None
            for ax, m in zip(axes.flat, SHOWN, strict=True):
                if study.method != "grid":
                    ax.scatter([r[x_key] for r in rs], [r[m] for r in rs], s=6,
                               color=COLORS[0])
                else:
                    keys = sorted({r[groups] for r in rs}) if groups else [None]
                    for k, g in enumerate(keys):
                        sel = sorted((r for r in rs if groups is None or r[groups] == g),
                                     key=lambda r: r[x_key])
                        ax.plot([r[x_key] for r in sel], [r[m] for r in sel], "o-", ms=3,
                                color=COLORS[k % len(COLORS)],
                                label=f"{groups} = {g:g}" if groups else None)
                    if groups:
                        ax.legend(fontsize=8)
                ax.set_xlabel(_label(x_key))
                ax.set_ylabel(_label(m))
                ax.grid(alpha=0.3)
            title = f"{study.name}: block {b + 1}" if study.method == "grid" else study.name
            fig.suptitle(title)
            p = figs / f"block_{b + 1}.png"
            fig.savefig(p, dpi=DPI)
            parts.append(f"<h2>{html.escape(title)}: metrics over {html.escape(x_key)}</h2>"
                         + _img(p, title))
            trade = _tradeoff(rs, x_key, figs / f"tradeoff_{b + 1}.png", DPI)
            if trade is not None:
                parts.append("<h3>Trade-off: peak against settling time</h3>"
                             + _img(trade, "trade-off"))
            heat = _heatmap(study, rs, varied, figs / f"heat_{b + 1}.png", DPI)
            if heat is not None:
                parts.append(_img(heat, "heat map"))
        if study.method != "grid":
            fig = figure(figsize=(10, 3.5))
            axes = fig.subplots(1, 2)
            ok = [r for r in rows if r["status"] == "ok"]
            for ax, m in zip(axes, ("p2v_max_bar", "settled_s"), strict=True):
                ax.hist([r[m] for r in ok if r[m] is not None], bins=30, color=COLORS[0])
                if m in study.limits:
                    ax.axvline(study.limits[m], color="red", ls="--", label="limit")
                    ax.legend()
                ax.set_xlabel(_label(m))
                ax.set_ylabel("cases")
            p = figs / "distributions.png"
            fig.savefig(p, dpi=DPI)
            parts.append("<h2>Distributions</h2>" + _img(p, "distributions"))
    sens = sensitivity(rows, study.inputs)
    head = "".join(f"<th>{html.escape(k)}</th>" for k in study.inputs)
    srows = "".join(
        f"<tr><td>{m}</td>" + "".join(f"<td>{s['src'][k]:+.3f}</td>" for k in study.inputs)
        + f"<td>{s['r2']:.3f}</td></tr>" for m, s in sens.items())
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] != "ok"]
    limits = "".join(f"<li>{html.escape(limit_line(ok, m, v, study.duration_s, len(failed)))}"
                     "</li>" for m, v in study.limits.items())
    fail_html = "".join(f"<li>case {r['case']}: {html.escape(r['status'])}: "
                        f"{html.escape(r['message'])}</li>" for r in failed) or "<li>none</li>"
    page = f"""<!doctype html><html lang="en"><head><meta charset="utf-8">
<title>prvbench study: {html.escape(study.name)}</title><style>
body{{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:62em;padding:0 1em}}
table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;padding:0.2em 0.5em}}
img{{width:100%;height:auto}}</style></head><body>
<h1>prvbench study: {html.escape(study.name)}</h1>
<p>{html.escape(study.description)}</p>
<p>{len(rows)} cases ({study.method}, seed {study.seed}), {len(ok)} ok, {len(failed)} failed
or diverged; each case from its own steady state, {study.duration_s:g} s after the knock.</p>
<h2>Sensitivity (standardised regression coefficients, with R&sup2;)</h2>
<table><tr><th>metric</th>{head}<th>R&sup2;</th></tr>{srows}</table>
<h2>Limits</h2><ul>{limits or '<li>none given</li>'}</ul>
{''.join(parts)}
<h2>Failed or diverged cases</h2><ul>{fail_html}</ul>
</body></html>"""
    index = out / "index.html"
    index.write_text(page, encoding="utf-8")
    return index


def limit_line(ok: list[dict], metric: str, limit: float, duration_s: float,
               n_failed: int = 0) -> str:
    """The share of cases over a limit. A case without the metric's value (it did not
    settle, or reach the event, within the simulated time) counts over it: never within
    a limit it was not seen to meet. Failed or diverged cases are said, not counted."""
    over = sum(1 for r in ok if r[metric] is not None and r[metric] > limit)
    unseen = sum(1 for r in ok if r[metric] is None)
    n = over + unseen
    line = (f"{metric} > {limit:g}: {n} of {len(ok)} cases "
            f"({100 * n / len(ok) if ok else math.nan:.1f} %)")
    if unseen:
        line += (f", of which {unseen} without a value within the {duration_s:g} s "
                 "simulated (counted over)")
    if n_failed:
        line += f"; {n_failed} failed or diverged cases not counted (listed below)"
    return line


def _tradeoff(rs, x_key, path: Path, dpi) -> Path | None:
    """Where a block sweeps a valve parameter (r_d): the peak against the settling time."""
    if "." not in x_key:
        return None
    from analysis.figures import figure

    # a case without a settling time (not settled within the simulated time) has no
    # point here; the limits say how many
    sel = sorted((r for r in rs if r["settled_s"] is not None and
                  r["p2v_max_bar"] is not None), key=lambda r: r[x_key])
    if not sel:
        return None
    fig = figure(figsize=(7, 4.5))
    ax = fig.subplots()
    ax.plot([r["settled_s"] * 1e3 for r in sel], [r["p2v_max_bar"] for r in sel], "o-")
    for r in sel:
        ax.annotate(f"{r[x_key]:g}", (r["settled_s"] * 1e3, r["p2v_max_bar"]), fontsize=8)
    ax.set_xlabel("settling time (ms)")
    ax.set_ylabel("p2V,max (bar)")
    ax.set_title(f"{x_key} factor: lower peak against longer settling")
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=dpi)
    return path


def _heatmap(study: Study, rs, varied, path: Path, dpi) -> Path | None:
    if study.method != "grid" or len(varied) != 2:
        return None
    a, b = varied
    xs, ys = sorted({r[b] for r in rs}), sorted({r[a] for r in rs})
    if len(xs) < 3 or len(ys) < 3:
        return None
    grid = np.full((len(ys), len(xs)), np.nan)
    for r in rs:
        grid[ys.index(r[a]), xs.index(r[b])] = r["p2v_max_bar"]
    from analysis.figures import figure

    fig = figure(figsize=(7, 4.5))
    ax = fig.subplots()
    im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
    ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
    ax.set_xlabel(_label(b))
    ax.set_ylabel(_label(a))
    fig.colorbar(im, label="p2V,max (bar)")
    fig.savefig(path, dpi=dpi)
    return path


__all__ = ["write_study_report"]
