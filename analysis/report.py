"""Automated model-vs-measurement reports: ``index.html`` (self-contained, figures
embedded), ``summary.json`` for automation, and the figures as files.

Recordings are analysed in parallel on local processes (``workers``) or on an existing
Dask cluster (``dask="tcp://host:port"``).
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import json
import math
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from analysis.features import FEATURES, aggregate
from analysis.figures import case_figure, overlay_figure
from analysis.knock import KnockAnalysis, analyse
from sim.paper import paper_values

CMP_FEATURES = ("p2v_max_bar", "t_p2v_max_s", "p2e_bar", "settled_s", "t_x_zero_s",
                "t_relief_end_s", "x_max_mm", "p1_swing_bar")


def collect(sources: Iterable[str | Path] | str | Path) -> list[Path]:
    items = [sources] if isinstance(sources, str | Path) else list(sources)
    out: list[Path] = []
    for s in items:
        p = Path(s)
        out += sorted(p.glob("*.mcap")) if p.is_dir() else [p]
    return out


def analyse_all(paths: list[Path], tolerances: dict | None = None, workers: int = 1,
                dask: str | None = None) -> list[KnockAnalysis]:
    if dask:
        from distributed import Client

        with Client(dask) as client:
            futs = client.map(analyse, [str(p) for p in paths], tolerances=tolerances,
                              pure=False)
            return client.gather(futs)
    if workers > 1 and len(paths) > 1:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
            return list(ex.map(analyse, [str(p) for p in paths],
                               [tolerances] * len(paths)))
    return [analyse(p, tolerances) for p in paths]


def _fmt(v, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "&ndash;"
    if unit == "s":
        return f"{v * 1e3:.2f} ms"
    if isinstance(v, float):
        return f"{v:.3f} {unit}".strip()
    return html.escape(str(v))


def _img(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{html.escape(path.stem)}" src="data:image/png;base64,{data}">'


def _jsonable(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


def write_report(sources, out_dir: str | Path, *, plan=None, workers: int = 1,
                 dask: str | None = None, tolerances: dict | None = None) -> Path:
    out = Path(out_dir)
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    paths = collect(sources)
    tol = dict(plan.tolerances) if plan is not None else {}
    tol.update(tolerances or {})
    results = analyse_all(paths, tol or None, workers=workers, dask=dask)
    order = [c.id for c in plan.cases] if plan is not None else []
    groups: dict[str, list[KnockAnalysis]] = {}
    for a in sorted(results, key=lambda a: (a.case_id, a.repetition)):
        if a.ok:
            groups.setdefault(a.case_id, []).append(a)
    case_ids = [c for c in order if c in groups] + sorted(set(groups) - set(order))
    problems = [{"recording": a.path, "problem": p} for a in results for p in a.problems]
    events = [{"recording": a.path, **e} for a in results for e in a.events
              if e["kind"] != "safe_state"]

    cases_json = {}
    sections = []
    for cid in case_ids:
        ks = groups[cid]
        case = ks[0].case
        paper = paper_values(case.get("volume_cm3"), case.get("q20_lpm"))
        meas = aggregate([k.features for k in ks])
        twin = aggregate([k.twin_features for k in ks if k.twin_features])
        passed_rows = [k.passed for k in ks if k.passed is not None]
        case_pass = None if not passed_rows else all(passed_rows)
        fig = case_figure(cid, ks, figs / f"case_{cid}.png")
        cmp = {}
        for name in CMP_FEATURES:
            errs = [k.feature_errors.get(name, {}) for k in ks]
            flags = [e.get("passed") for e in errs if e.get("passed") is not None]
            cmp[name] = {"measured_mean": meas[name]["mean"], "measured_std": meas[name]["std"],
                         "twin_mean": twin.get(name, {}).get("mean"),
                         "tolerance": tol.get(name), "paper": paper.get(name),
                         "passed": None if not flags else all(flags)}
        rmse = {s: [k.metrics[s]["rmse"] for k in ks if s in k.metrics]
                for s in ("p1_bar", "p2v_bar", "x_mm", "x_rv_mm")}
        cases_json[cid] = {"case": case, "repetitions": len(ks), "features": meas,
                           "twin_features": twin, "comparison": cmp,
                           "rmse": {s: (sum(v) / len(v) if v else None)
                                    for s, v in rmse.items()},
                           "passed": case_pass, "figure": f"figures/{fig.name}"}
        rows = []
        for spec in FEATURES:
            m = meas[spec.name]
            c = cmp.get(spec.name, {})
            flag = c.get("passed")
            mark = {True: '<td class="pass">pass</td>', False: '<td class="fail">FAIL</td>',
                    None: "<td>&ndash;</td>"}[flag]
            std = "" if not math.isfinite(m["std"]) else f" &plusmn; {_fmt(m['std'], spec.unit)}"
            rows.append(
                f"<tr><td>{html.escape(spec.description)}</td><td><code>{spec.name}</code></td>"
                f"<td>{_fmt(m['mean'], spec.unit)}{std}</td>"
                f"<td>{_fmt(twin.get(spec.name, {}).get('mean'), spec.unit)}</td>"
                f"<td>{_fmt(tol.get(spec.name), spec.unit)}</td>{mark}"
                f"<td>{_fmt(paper.get(spec.name), spec.unit)}</td></tr>")
        rm = ", ".join(f"{s}: {_fmt(v, s.split('_')[-1] if s != 'p2v_bar' else 'bar')}"
                       for s, v in cases_json[cid]["rmse"].items() if v is not None)
        verdict = {True: '<span class="pass">PASS</span>', False: '<span class="fail">FAIL'
                   '</span>', None: "&ndash;"}[case_pass]
        sections.append(
            f'<section class="case" id="case-{html.escape(cid)}"><h2>Case {html.escape(cid)} '
            f"&mdash; V = {case.get('volume_cm3')} cm3, q20 = {case.get('q20_lpm')} l/min, "
            f"{len(ks)} knock(s): {verdict}</h2>{_img(fig)}"
            f"<p>RMSE measured vs twin: {rm}</p>"
            "<table><tr><th>feature</th><th>name</th><th>measured (mean &plusmn; std)</th>"
            "<th>twin</th><th>tolerance</th><th>result</th><th>paper</th></tr>"
            + "".join(rows) + "</table></section>")

    cross = []
    # Fig.4: every volume at q20 = 10 l/min; Fig.6: both flows at V = 105 cm3.
    for name, key, value, title, label in (
            ("fig4_volumes", "q20_lpm", 10.0,
             "Fig.4: p2V after the knock for each volume V (q20 = 10 l/min)",
             lambda ks: f"V = {ks[0].case.get('volume_cm3'):g} cm3"),
            ("fig6_flow", "volume_cm3", 105.0, "Fig.6: p2V at q20 = 10 and 5 l/min (V = 105 cm3)",
             lambda ks: f"q20 = {ks[0].case.get('q20_lpm'):g} l/min")):
        sel = {cid: ks for cid, ks in groups.items()
               if float(ks[0].case.get(key) or 0) == value}
        if len(sel) >= 2:
            f = overlay_figure(sel, title, figs / f"{name}.png",
                               label=lambda cid, ks, lab=label: lab(ks))
            cross.append((name, f))

    flags = [c["passed"] for c in cases_json.values() if c["passed"] is not None]
    overall = bool(flags) and all(flags) and not problems
    from recordings.writer import software_version

    meta = {"generated": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "software_version": software_version(),
            "plan": None if plan is None else {"name": plan.name, "file": plan.origin},
            "twin_parameters": sorted({a.twin_parameters for a in results if a.twin_parameters}),
            "calibration": _calibration_summary(),
            "tolerances": tol}
    summary = {**meta, "overall_pass": overall, "n_recordings": len(paths),
               "n_knocks_analysed": sum(len(v) for v in groups.values()),
               "cases": cases_json,
               "recordings": [{"path": a.path, "case_id": a.case_id,
                               "repetition": a.repetition, "passed": a.passed,
                               "problems": a.problems} for a in results],
               "figures": [f"figures/{p.name}" for p in sorted(figs.glob("*.png"))],
               "problems": problems, "events": events}
    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))

    prob_html = "".join(f"<li><code>{html.escape(Path(p['recording']).name)}</code>: "
                        f"{html.escape(p['problem'])}</li>" for p in problems) or \
        "<li>none</li>"
    ev_html = "".join(f"<li><code>{html.escape(Path(e['recording']).name)}</code> "
                      f"t = {e['t_s']:.4f} s <b>{html.escape(e['kind'])}</b>: "
                      f"{html.escape(e['message'])}</li>" for e in events) or "<li>none</li>"
    cross_html = "".join(f'<section><h2>{html.escape(n)}</h2>{_img(f)}</section>'
                         for n, f in cross)
    verdict = '<span class="pass">PASS</span>' if overall else '<span class="fail">FAIL</span>'
    cal = meta["calibration"]
    page = f"""<!doctype html><html lang="en"><head><meta charset="utf-8">
<title>prvbench report</title><style>
body{{font-family:system-ui,sans-serif;margin:2em;max-width:70em;color:#222}}
table{{border-collapse:collapse;font-size:0.9em;margin:0.5em 0}}
td,th{{border:1px solid #ccc;padding:0.25em 0.6em;text-align:left}}
th{{background:#f0f0f0}} .pass{{color:#1a7f37;font-weight:bold}}
.fail{{color:#c0261d;font-weight:bold}} img{{max-width:100%;border:1px solid #ddd}}
section{{margin-bottom:2em}} code{{font-size:0.9em}}
</style></head><body>
<h1>prvbench report: model vs measurement {verdict}</h1>
<p>{summary['n_recordings']} recording(s), {summary['n_knocks_analysed']} knock(s) analysed,
{len(case_ids)} case(s). Plan: {html.escape(str((meta['plan'] or {}).get('name', '-')))}.
Generated {meta['generated']} by prvbench {html.escape(meta['software_version'])}.</p>
<h2>Metadata</h2><ul>
<li>twin parameters: {html.escape(', '.join(meta['twin_parameters']) or '-')}</li>
<li>calibration used: {html.escape(cal)}</li>
<li>tolerances: {html.escape(json.dumps(tol))}</li></ul>
<h2>Problems</h2><ul class="problems">{prob_html}</ul>
<h2>Faults and interlock events</h2><ul class="events">{ev_html}</ul>
{cross_html}
{''.join(sections)}
</body></html>"""
    index = out / "index.html"
    index.write_text(page, encoding="utf-8")
    return index


def _calibration_summary() -> str:
    from sim import load_parameters

    p = load_parameters()
    fit = p.meta.get("fit", {})
    fitted = [n for n, v in p.items() if v.source == "fitted"]
    return (f"{p.origin}: {len(fitted)} fitted parameters ({', '.join(fitted)}) by "
            f"`{fit.get('command', '?')}` on {fit.get('date', '?')}")


__all__ = ["collect", "write_report"]
