"""Automated model-vs-measurement reports: ``index.html`` (self-contained, figures
embedded), ``summary.json`` for automation, and the figures as files.

The verdict (``analysis.verdict``) heads both: PASS only when every planned knock ran
to completion and met the plan's measured-vs-twin tolerances. The planned knocks come
from the plan given, else from the run record (``run.json``) in a source folder, else
from the recordings' own metadata, so a run an interlock stopped is reported as such
even when only its recordings are at hand.

Recordings are analysed, and figures drawn, on warm local processes (``workers``; 0:
one per core, up to 4; ``analysis.pool`` uses them only for a batch that pays for them)
or analysed on an existing Dask cluster (``dask="tcp://host:port"``).
"""

from __future__ import annotations

import base64
import contextlib
import datetime as dt
import functools
import html
import itertools
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from analysis.can_path import can_path_line, can_path_warning, summed
from analysis.dask_client import connect as connect_dask
from analysis.feature_specs import FEATURES, UNITS, tolerance_unit
from analysis.features import aggregate
from analysis.figures import SIGNALS as FIGURE_SIGNALS
from analysis.figures import case_figure, overlay_figure
from analysis.junit import write_junit
from analysis.knock import KnockAnalysis, analyse, by_valve
from analysis.pool import WorkerPool, frozen_heap
from analysis.run_record import (
    RUN_RECORD,
    listed_knocks,
    read_run_records,
    record_folders,
    resolved,
    run_end_of,
    run_record_at,
)
from analysis.verdict import (
    MEANING,
    Judgement,
    Verdict,
    copies_of,
    judge,
    knock_judgements,
)
from prvbench.files import ensure_writable_dir
from prvbench.names import file_part
from sim.paper import cross_case_figures, paper_note, paper_values

CMP_FEATURES = ("p2v_max_bar", "t_p2v_max_s", "p2e_bar", "settled_s", "t_x_zero_s",
                "t_relief_end_s", "x_max_mm", "p1_swing_bar")
AUTO_WORKERS_MAX = 4


def collect(sources: Iterable[str | Path] | str | Path) -> list[Path]:
    """The recordings of ``sources`` (files, and each folder's .mcap files), each file
    once: one given twice, or as a file and in its folder, is one recording, not a copy
    of itself (a copy is another file; ``copies_of`` judges those). A file given that is
    no recording (``not_recordings``: a shell glob's run.json or .rrd) is left out: it
    read as a recording that cannot be read, an INCOMPLETE knock."""
    from recordings.errors import not_a_recording

    items = [sources] if isinstance(sources, str | Path) else list(sources)
    out: list[Path] = []
    seen: set[tuple[int, int] | Path] = set()
    for s in items:
        p = Path(s)
        if not_a_recording(p):
            continue
        for f in sorted(p.glob("*.mcap")) if p.is_dir() else [p]:
            try:
                st = f.stat()
                key: tuple[int, int] | Path = (st.st_dev, st.st_ino)
            except OSError:          # missing or unreadable: reported where it is read
                key = f.absolute()
            if key not in seen:
                seen.add(key)
                out.append(f)
    return out


def not_recordings(sources: Iterable[str | Path] | str | Path) -> list[Path]:
    """The files among ``sources`` that ``collect`` leaves out: no recordings."""
    from recordings.errors import not_a_recording

    items = [sources] if isinstance(sources, str | Path) else list(sources)
    return [Path(s) for s in items if not_a_recording(Path(s))]


def run_record(sources: Iterable[str | Path] | str | Path) -> dict | None:
    """The run record (run.json) of the first source folder that has one."""
    found = run_record_at(sources)
    return None if found is None else found[1]


def recorded_knocks(results: list[KnockAnalysis], found: tuple[Path, dict] | None
                    ) -> list[KnockAnalysis]:
    """Ties each knock the run record lists to its recording in the record's folder, so
    a knock that ran is never reported as one that did not. A recording that cannot be
    read takes its case and repetition from the record (its case's verdict then names
    the file and its damage); a recording missing from the folder is returned as a knock
    of its own whose problem says so (for the verdict, not as a recording). A knock that
    a readable recording already holds is left as it is."""
    listed = listed_knocks(found)
    if not listed:
        return []
    folder, record = found
    uid = str(record.get("run_uid", "") or "")
    by_path = {resolved(a.path): a for a in results}
    held = {(a.run_uid, a.case_id, a.repetition) for a in results if a.case_id}
    missing = []
    for path, (cid, rep) in listed.items():
        if (uid, cid, rep) in held:
            continue
        a = by_path.get(path)
        if a is None:
            a = KnockAnalysis(str(folder / path.name), problems=[
                f"the recording is missing: {RUN_RECORD} lists {path.name} for case {cid} "
                f"r{rep} (a knock the run recorded), and {folder} has no such file"])
            missing.append(a)
        elif a.case_id:
            continue        # readable: its own metadata says what it is
        a.case_id, a.repetition, a.run_uid = cid, rep, uid
        held.add((uid, cid, rep))
    return missing


def analyse_all(paths: list[Path], tolerances: dict | None = None, workers: int = 0,
                dask: str | None = None, pool: WorkerPool | None = None
                ) -> list[KnockAnalysis]:
    """Every recording analysed: on ``dask``, else on ``pool`` (kept open by the caller
    for its next phase), else on a pool of ``workers`` for this call alone."""
    if dask:
        with connect_dask(dask) as client:
            futs = client.map(analyse, [str(p) for p in paths], tolerances=tolerances,
                              pure=False)
            return client.gather(futs)
    fn = functools.partial(analyse, tolerances=tolerances)
    if pool is not None:
        return pool.map(fn, [str(p) for p in paths])
    with WorkerPool(resolve_workers(workers), fork_only=workers == 0) as own:
        return own.map(fn, [str(p) for p in paths])


def resolve_workers(workers: int) -> int:
    """``workers`` as asked; 0 means one per core, up to ``AUTO_WORKERS_MAX``."""
    if workers < 0:
        raise ValueError(f"workers must be >= 0 (0: one per core), not {workers}")
    return workers or min(AUTO_WORKERS_MAX, os.cpu_count() or 1)


def _fmt(v, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "&ndash;"
    if unit == "s":
        return f"{v * 1e3:.2f} ms"
    if isinstance(v, float):
        return f"{v:.3f} {unit}".strip()
    return html.escape(str(v))


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return (f'<img alt="{html.escape(alt)}" title="{html.escape(path.stem)}" '
            f'src="data:image/png;base64,{data}">')


def _jsonable(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


def _badge(v: Verdict | None) -> str:
    if v is None:
        return "&ndash;"
    cls = "pass" if v is Verdict.PASS else "fail"
    return f'<span class="{cls}">{v.value}</span>'


def _planned(plan, records: list[dict], results: list[KnockAnalysis]
             ) -> dict[str, int] | None:
    """Knocks planned per case over every run the recordings come from (a folder may hold
    several): each run's own plan (its run.json, else its recordings' metadata;
    a run that does not say: ``plan`` if given, else the knocks it recorded), summed,
    so one run's missing knock is never covered by another run's. ``plan`` (``report
    --plan``) brings tolerances, never fewer knocks: a run stopped between knocks
    reported against a plan of one knock a case read PASS. None: no run."""
    runs: dict[str, dict[str, int]] = {}
    present: dict[str, dict[str, set[int]]] = {}     # distinct repetitions recorded
    for a in results:
        if a.case_id:
            if not runs.get(a.run_uid):
                runs[a.run_uid] = dict(a.planned)
            present.setdefault(a.run_uid, {}).setdefault(a.case_id, set()).add(a.repetition)
    for record in records:
        if isinstance(record.get("planned"), dict):
            runs[str(record.get("run_uid", ""))] = {str(k): int(v)
                                                   for k, v in record["planned"].items()}
    given = {c.id: c.repetitions for c in plan.cases} if plan is not None else {}
    runs = {uid: planned or given or {cid: len(reps) for cid, reps in
                                      present.get(uid, {}).items()}
            for uid, planned in (runs or ({"": {}} if given else {})).items()}
    total: dict[str, int] = {}
    for per_case in runs.values():
        for cid, n in per_case.items():
            total[cid] = total.get(cid, 0) + n
    return total or None


def verdicts_by_valve(knocks: list, judgements: list[Judgement], plan,
                      found: list[tuple[Path, dict]]) -> dict[str, dict[str, Judgement]]:
    """{case: {valve: its verdict}} for each case whose knocks come from more than one
    valve: the case verdict over both said which case failed, not which valve. Each
    valve's is judged on all its knocks of the case (a knock without features, a copy,
    a missing one among them) against the knocks its own runs planned, so a valve short
    of a knock is never a PASS because the other valve made up the count."""
    out: dict[str, dict[str, Judgement]] = {}
    judged = {id(k): j for k, j in zip(knocks, judgements, strict=True)}
    cases: dict[str, list] = {}
    for k in knocks:
        if k.case_id:
            cases.setdefault(k.case_id, []).append(k)
    # a knock that says no valve (a recording that cannot be read, one missing from
    # its folder) is its run's: the valve a readable recording of the run names
    run_valve = {k.run_uid: v for v, kv in by_valve([k for k in knocks if k.source]).items()
                 for k in kv}
    for cid, ks in cases.items():
        valves = by_valve([k for k in ks if k.source])
        for k in ks:
            if not k.source:
                valves.setdefault(run_valve.get(k.run_uid, "not named"), []).append(k)
        if len(valves) < 2:
            continue
        for v, kv in valves.items():
            uids = {k.run_uid for k in kv}
            own = [r for _, r in found if str(r.get("run_uid", "")) in uids]
            planned = (_planned(plan, own, kv) or {}).get(cid)
            _, per_case = judge(kv, {cid: planned} if planned else None,
                                judgements=[judged[id(k)] for k in kv])
            out.setdefault(cid, {})[v] = per_case[cid]
    return out


def _runs_end(found: list[tuple[Path, dict]]) -> Judgement | None:
    """How the runs ended, from their records: the worst end (None: all complete), named
    by its run's folder when there are several."""
    ends = [(folder, j) for folder, r in found if (j := run_end_of(r)) is not None]
    if not ends:
        return None
    folder, j = max(ends, key=lambda fj: fj[1].verdict.rank)
    return j if len(found) == 1 else Judgement(j.verdict, f"run {folder}: {j.cause}")


def data_sources(results: list[KnockAnalysis]) -> list[dict]:
    """One entry per run the recordings come from (what made them, see
    :func:`analysis.knock.data_source`), in the order first met."""
    out: dict[str, dict] = {}
    for a in results:
        if a.source and a.case_id:
            out.setdefault(a.source["run_uid"], a.source)
    return list(out.values())


def source_line(src: dict) -> str:
    """``rig (backend): what its data are; valve ...; run ...``, for the page and the CLI."""
    what = src["data_source"] + (f" ({src['replay_file']})" if src.get("replay_file") else "")
    valve = " ".join(v for v in (src["valve_serial"], f"({src['valve_type']})"
                                 if src["valve_type"] else "") if v) or "not named"
    certs = "; transducers: " + ", ".join(
        f"{c['channel']} {c['serial'] or '(no serial)'} due {c['due'] or '?'}"
        for c in src["certificates"]) if src.get("certificates") else ""
    dbc = src.get("can_database")
    can = f"; CAN database {dbc['name']} (SHA-256 {dbc['sha256'][:12]})" if dbc else ""
    return (f"{src['rig'] or 'rig not named'} ({src['backend'] or 'backend not named'}): "
            f"{what}; valve {valve}; run {src['run_uid'] or '-'}, operator "
            f"{src['operator'] or '-'}, started {src['started'] or '-'}{certs}{can}")


def tolerance_changes(applied: dict, results: list[KnockAnalysis]) -> list[dict]:
    """Each tolerance the report applies that differs from the one a recording was
    planned with (a plan given to the report): against a looser one a PASS is the
    report's, not the run's, and the report says so."""
    out: dict[str, dict] = {}
    for a in results:
        for name, planned in a.recorded_tolerances.items():
            now = applied.get(name)
            if name in out or now is None or not isinstance(planned, int | float):
                continue
            if float(now) != float(planned):
                out[name] = {"name": name, "planned": float(planned), "applied": float(now),
                             "looser": float(now) > float(planned)}
    return list(out.values())


def cases_not_in_plan(plan, results: list[KnockAnalysis]) -> str:
    """``report --plan`` brings tolerances and the case order, never the knocks; the
    recordings of cases it does not have were judged on it in silence (a plan of other
    cases, a misspelt id: PASS, no word). Said; '' when every recorded case is its."""
    ids = [c.id for c in plan.cases]
    outside = sorted({a.case_id for a in results if a.case_id} - set(ids))
    if not outside:
        return ""
    return (f"the recordings' case(s) {', '.join(outside)} are not in this plan (its "
            f"cases: {', '.join(ids)}): judged on its tolerances all the same; is it their "
            "plan?")


def tolerance_note(changes: list[dict], plan_file: str) -> str:
    """One line naming the changed tolerances, the looser ones first ('' if none)."""
    if not changes:
        return ""
    parts = [f"{c['name']} {c['applied']:g} {tolerance_unit(c['name'])} (the run's plan: "
             f"{c['planned']:g}, {'looser' if c['looser'] else 'tighter'})"
             for c in sorted(changes, key=lambda c: not c["looser"])]
    return f"judged against the tolerances of {plan_file}, not the run's plan: " + \
        "; ".join(parts)


def own_tolerances_note(own: list[dict]) -> str:
    """'' when every knock's own run planned the same tolerances; else a line naming
    those that differ (each knock is judged against its own run's)."""
    names = dict.fromkeys(n for t in own for n in t)
    spread = {n: sorted({float(t[n]) for t in own if isinstance(t.get(n), int | float)})
              for n in names}
    differ = [f"{n} {' / '.join(f'{v:g}' for v in vs)} {tolerance_unit(n)}"
              for n, vs in spread.items() if len(vs) > 1 or any(n not in t for t in own)]
    if not differ:
        return ""
    return ("each knock judged against its own run's plan, and the runs' plans differ: "
            + "; ".join(differ) + " (the table shows the first run's)")


def _tolerance_table(tol: dict) -> str:
    if not tol:
        return "<p>none: no knock can PASS without a tolerance</p>"
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{_fmt(v, UNITS.get(k, ''))}"
                   f"{'' if k in UNITS else ' ' + html.escape(k.rsplit('_', 1)[-1])}</td></tr>"
                   for k, v in tol.items())
    return ("<table class=\"tolerances\"><tr><th>quantity</th><th>tolerance "
            f"(|measured &minus; twin|)</th></tr>{rows}</table>")


def write_report(sources, out_dir: str | Path, *, plan=None, workers: int = 0,
                 dask: str | None = None, tolerances: dict | None = None,
                 end: Judgement | None = None, history=None) -> Path:
    """Analyse ``sources`` (files or folders), write the report, return index.html.

    ``end`` says how the run ended when the caller knows (bench.run); otherwise the run
    record in a source folder says it. ``history``: (catalogue, valve serial, run uid)
    adds the valve's history section."""
    with frozen_heap(), WorkerPool(resolve_workers(workers), fork_only=workers == 0) as pool:
        return _write_report(sources, out_dir, plan, pool, dask, tolerances, end, history)


def _write_report(sources, out_dir, plan, pool, dask, tolerances, end, history) -> Path:
    out = ensure_writable_dir(Path(out_dir))
    ensure_writable_dir(out / "figures")
    _clear_earlier_report(out, out / "figures")
    with staged_report(out) as stage:
        _compose(stage, sources, plan, pool, dask, tolerances, end, history)
    return out / "index.html"


def _case_figure(figs: Path, case_id: str) -> Path:
    """A case's figure: its id read from a recording is anyone's text (``../x``), made
    into a file name inside ``figs``."""
    return figs / f"case_{file_part(case_id)}.png"


def _compose(out: Path, sources, plan, pool, dask, tolerances, end, history) -> None:
    """The report's files, written into ``out`` (the staging folder)."""
    figs = ensure_writable_dir(out / "figures")
    paths = collect(sources)
    given_folders, beside = record_folders(sources)
    found_all, damaged = read_run_records(given_folders)
    record = found_all[0][1] if found_all else None     # the first run's: its plan's name
    # a plan given (``report --plan``, the bench's own) applies to every knock; else each
    # knock is judged on its own run's plan, which its recording carries (two runs'
    # folders: the first run's tolerances judged the second's knocks, a tighter plan's
    # FAIL read PASS)
    given = dict(plan.tolerances) if plan is not None else {}
    given.update(tolerances or {})
    results = analyse_all(paths, given or None, dask=dask, pool=pool)
    own = [a.tolerances for a in results if a.tolerances]
    tol = given or next(iter(own), {})             # the page's table: the first's
    # the record beside recordings given as files: how their run ended and what it
    # planned, if it is theirs (its run_uid); the files it lists are not all given
    uids = {a.run_uid for a in results if a.run_uid}
    near = read_run_records(beside)
    theirs = [(f, r) for f, r in near.found if str(r.get("run_uid", "")) in uids]
    damaged = damaged + near.damaged
    if end is None and not damaged:
        end = _runs_end(found_all + theirs)
    if damaged and (end is None or end.passed):
        # the bench's own end (``end`` given) is known; a record damaged since is not
        path, why = damaged[0]
        end = Judgement(Verdict.INCOMPLETE, f"{path}: {why}: how that run ended is not "
                                            "known, so its recordings cannot pass for it")
    missing = [a for found in found_all for a in recorded_knocks(results, found)]
    planned = _planned(plan, [r for _, r in found_all + theirs], results)
    originals = copies_of(results)     # once: it reads every file's age
    judged = knock_judgements(results, originals)
    knocks, judgements = results + missing, judged + [a.judgement for a in missing]
    verdict, case_verdicts = judge(knocks, planned, end, judgements=judgements)
    valve_verdicts = verdicts_by_valve(knocks, judgements, plan, found_all + theirs)
    order = list(planned or {}) + ([c.id for c in plan.cases] if plan is not None else [])
    copies = {id(a): orig for a, orig in zip(results, originals, strict=True)
              if orig is not None}
    groups: dict[str, list[KnockAnalysis]] = {}   # a copy is not a repetition of its own
    for a in sorted(results, key=lambda a: (a.case_id, a.repetition)):
        if a.features and id(a) not in copies:
            groups.setdefault(a.case_id, []).append(a)
    case_ids = list(dict.fromkeys([c for c in order if c in groups] + sorted(groups)))
    problems = [{"recording": a.path, "problem": p} for a in results + missing
                for p in a.problems]
    problems += [{"recording": a.path, "problem": f"the same knock as {Path(o.path).name} "
                  "(a copy): counted once, left out of the case's features"}
                 for a in results if (o := copies.get(id(a))) is not None]
    problems += [{"recording": str(path), "problem": f"{why}: how that run ended is not "
                  "known"} for path, why in damaged]
    problems += [{"recording": a.path, "problem": f"ended early: {a.end.get('cause')}"}
                 for a in results if a.end and a.end.get("status") not in (None, "complete")]
    events = [{"recording": a.path, **e} for a in results for e in a.events
              if e["kind"] != "safe_state"]
    # what does not change a verdict but a technician must see (analysis.can_path)
    warnings = [{"recording": a.path, "warning": w} for a in results
                if (w := can_path_warning(a.can_path))]
    if plan is not None and (w := cases_not_in_plan(plan, results)):
        warnings.append({"recording": plan.origin, "warning": w})

    # every figure first, drawn together (in parallel when it pays), then the HTML
    drawings: list[tuple] = [(case_figure, (cid, groups[cid], _case_figure(figs, cid)), {})
                             for cid in case_ids]
    cross = []
    for fig, labels in cross_case_figures({cid: ks[0].case for cid, ks in groups.items()}):
        sel = {cid: groups[cid] for cid in labels}
        f = figs / f"{fig.name}.png"
        drawings.append((overlay_figure, (sel, fig.title, f), {"labels": labels}))
        cross.append((fig.name, fig.title, f, _cross_reference(fig.name, sel)))
    pool.run(drawings, min_per_worker=2)
    pool.release()         # the workers exit while the HTML is written

    cases_json = {}
    sections = []
    for cid in case_ids:
        ks = groups[cid]
        case = ks[0].case
        cv = case_verdicts.get(cid)
        paper = paper_values(case.get("volume_cm3"), case.get("q20_lpm"))
        notes = paper_note(case.get("volume_cm3"), case.get("q20_lpm"))
        meas = aggregate([k.features for k in ks])
        twin = aggregate([k.twin_features for k in ks if k.twin_features])
        # two valves' knocks of one case are two measurements: a mean and spread over
        # both would read valve-to-valve scatter as one valve's repeatability
        valves = by_valve(ks)
        per_valve = {v: aggregate([k.features for k in kv]) for v, kv in valves.items()} \
            if len(valves) > 1 else {}
        fig = _case_figure(figs, cid)
        cmp = {}
        for name in CMP_FEATURES:
            errs = [k.feature_errors.get(name, {}) for k in ks]
            flags = [e.get("passed") for e in errs if e.get("passed") is not None]
            u95 = [e["u95"] for e in errs if e.get("u95")]
            cmp[name] = {"measured_mean": meas[name]["mean"], "measured_std": meas[name]["std"],
                         "twin_mean": twin.get(name, {}).get("mean"),
                         "tolerance": tol.get(name), "paper": paper.get(name),
                         # the guard band each knock was judged with (analysis.uncertainty)
                         "u95": max(u95) if u95 else None,
                         "passed": None if not flags else all(flags)}
        rmse = {s: [k.metrics[s]["rmse"] for k in ks if s in k.metrics]
                for s in ("p1_bar", "p2v_bar", "x_mm", "x_rv_mm")}
        vv = valve_verdicts.get(cid, {})
        cases_json[cid] = {"case": case, "repetitions": len(ks), "features": meas,
                           **({"features_pooled_over_valves": sorted(per_valve)}
                              if per_valve else {}),
                           **({"by_valve": {v: {"repetitions": len(valves.get(v, [])),
                                                "features": per_valve.get(v),
                                                **({"verdict": vv[v].verdict.value,
                                                    "verdict_cause": vv[v].cause}
                                                   if v in vv else {})}
                                            for v in dict.fromkeys([*per_valve, *vv])}}
                              if per_valve or vv else {}),
                           "twin_features": twin, "comparison": cmp,
                           "rmse": {s: (sum(v) / len(v) if v else None)
                                    for s, v in rmse.items()},
                           "verdict": cv.verdict.value if cv else None,
                           "verdict_cause": cv.cause if cv else "",
                           "passed": bool(cv and cv.passed), "figure": f"figures/{fig.name}"}
        rows = []
        for spec in FEATURES:
            c = cmp.get(spec.name, {})
            flag = c.get("passed")
            mark = {True: '<td class="pass">pass</td>', False: '<td class="fail">FAIL</td>',
                    None: "<td>&ndash;</td>"}[flag]
            measured = "".join(f"<td>{_mean_std(a[spec.name], spec.unit)}</td>"
                               for a in (per_valve or {"": meas}).values())
            ref = _fmt(paper.get(spec.name), spec.unit) if spec.name in paper else \
                html.escape(notes.get(spec.name, "")) or "&ndash;"
            rows.append(
                f"<tr><td>{html.escape(spec.description)}</td><td><code>{spec.name}</code></td>"
                f"{measured}"
                f"<td>{_fmt(twin.get(spec.name, {}).get('mean'), spec.unit)}</td>"
                f"<td>{_fmt(tol.get(spec.name), spec.unit)}</td>"
                f"<td>{_fmt(c.get('u95'), spec.unit)}</td>{mark}<td>{ref}</td></tr>")
        rm = ", ".join(f"{s.rsplit('_', 1)[0]} {_fmt(v, s.rsplit('_', 1)[-1])}"
                       for s, v in cases_json[cid]["rmse"].items() if v is not None)
        pk = cmp["p2v_max_bar"]
        peak_err = (pk["measured_mean"] - pk["twin_mean"]) if pk["twin_mean"] is not None \
            else None
        cases_json[cid]["model_error"] = {"p2v_rmse_bar": cases_json[cid]["rmse"]["p2v_bar"],
                                          "p2v_peak_error_bar": peak_err}
        agree = _daq_vs_can_range(ks)
        cases_json[cid]["daq_vs_can"] = agree
        can_path = summed([k.can_path for k in ks if k.can_path])
        cases_json[cid]["can_path"] = can_path
        oil = [k.oil_temp_degc for k in ks if k.oil_temp_degc is not None]
        cases_json[cid]["oil_temp_degc"] = [min(oil), max(oil)] if oil else None
        sections.append(
            f'<section class="case" id="case-{html.escape(cid)}"><h2>Case {html.escape(cid)}: '
            f"V = {case.get('volume_cm3')} cm3, q20 = {case.get('q20_lpm')} l/min, "
            f"{len(ks)} knock(s) {_badge(cv.verdict if cv else None)}</h2>"
            f"<p class=\"cause\">{html.escape(cv.line()) if cv else ''}</p>"
            + "".join(f'<p class="cause">valve {html.escape(v)}: {_badge(j.verdict)} '
                      f"{html.escape(j.line())}</p>" for v, j in vv.items())
            + f"{_img(fig, f'Case {cid}: measured and twin traces')}"
            f"<p>Model error (measured &minus; twin): p2V RMSE "
            f"{_fmt(cases_json[cid]['rmse']['p2v_bar'], 'bar')}, p2V,max error "
            f"{_fmt(peak_err, 'bar')}; RMSE of every signal: {rm or '&ndash;'}</p>"
            f"{_daq_vs_can_line(agree)}"
            + (f"<p>Oil at the knocks (when armed; the twin ran in it): {min(oil):.1f} "
               f"&ndash; {max(oil):.1f} &deg;C</p>" if oil else "")
            + (f"<p class=\"can-path\">CAN path over the case's recordings: "
               f"{html.escape(can_path_line(can_path))}</p>" if can_path else "")
            + "<table><tr><th>feature</th><th>name</th>"
            + ("".join(f"<th>measured, valve {html.escape(v)} (mean &plusmn; std)</th>"
                       for v in per_valve) if per_valve else
               "<th>measured (mean &plusmn; std)</th>")
            + "<th>twin</th><th>tolerance (measured vs twin)</th>"
            "<th>measurement uncertainty U95 (|error| + U within the tolerance)</th>"
            "<th>result</th>"
            "<th>paper (reference value, not a pass criterion)</th></tr>"
            + "".join(rows) + "</table></section>")
    # a planned case with no knock to show (refused, cut by a trip, never run) keeps its
    # verdict and cause in summary.json (the page's case table lists every case)
    for cid, cv in case_verdicts.items():
        if cid and cid not in cases_json:
            cases_json[cid] = {"case": {}, "repetitions": 0, "verdict": cv.verdict.value,
                               "verdict_cause": cv.cause, "passed": cv.passed}

    from prvbench import version

    twin_sets = sorted({f"{a.twin_parameters} (content {a.twin_parameters_hash})"
                        for a in results if a.twin_parameters})
    meta = {"generated": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "software_version": version(),
            "plan": None if plan is None else {"name": plan.name, "file": Path(plan.origin).name},
            "twin_parameters": twin_sets, "calibration": _calibration_summary(),
            "tolerances": tol}
    sources = data_sources(results)
    meta["data"] = sources
    # the verdict is about a valve only if every run measured one (not simulated, not
    # a replay, not a recording that does not say)
    meta["measures_a_valve"] = bool(sources) and all(x["measures_a_valve"] for x in sources)
    changes = tolerance_changes(given, results) if given else []
    meta["tolerances_changed"] = changes
    meta["tolerances_note"] = tolerance_note(
        changes, (meta["plan"] or {}).get("file", "the report's plan")) or \
        own_tolerances_note(own)
    summary = {**meta, "verdict": verdict.verdict.value, "verdict_cause": verdict.cause,
               "verdict_meaning": MEANING, "overall_pass": verdict.passed,
               "knocks_done": verdict.done, "knocks_planned": verdict.planned,
               "n_recordings": len(paths),
               "n_knocks_analysed": sum(len(v) for v in groups.values()),
               "cases": cases_json,
               "recordings": [{"path": a.path, "sha256": a.sha256,
                               "size_bytes": a.size_bytes, "case_id": a.case_id,
                               "repetition": a.repetition, "passed": j.passed,
                               "verdict": j.verdict.value, "verdict_cause": j.cause,
                               "ended": (a.end or {}).get("status"),
                               "problems": a.problems, "daq_vs_can": a.daq_vs_can,
                               "can_path": a.can_path,
                               "oil_temp_degc": a.oil_temp_degc,
                               "oil_temp_u95_degc": a.oil_temp_u95_degc}
                              for a, j in zip(results, judged, strict=True)],
               "figures": [f"figures/{p.name}" for p in sorted(figs.glob("*.png"))],
               "problems": problems, "warnings": warnings, "events": events}
    preds = [{"recording": Path(a.path).name, "case_id": a.case_id,
              "repetition": a.repetition, **{k: a.prediction.get(k) for k in (
                  "p2v_max_bar", "measured_p2v_max_bar", "error_bar", "wall_s")},
              "refused": a.judgement.verdict is Verdict.REFUSED}
             for a in sorted(results, key=lambda a: (a.case_id, a.repetition))
             if a.prediction]
    summary["predictions"] = preds
    errs = [p["error_bar"] for p in preds if p["error_bar"] is not None]
    pred_html = "" if not preds else (
        "<h2>The twin ahead of the rig: predicted before each knock</h2>"
        f"<p>Prediction error of p2V,max (measured &minus; predicted) over {len(errs)} "
        f"knock(s): mean {_fmt(float(sum(errs) / len(errs)) if errs else None, 'bar')}, "
        f"largest {_fmt(max(errs, key=abs) if errs else None, 'bar')}.</p>"
        "<table><tr><th>recording</th><th>predicted p2V,max</th><th>measured</th>"
        "<th>error</th><th>prediction took</th></tr>" + "".join(
            f"<tr><td><code>{html.escape(p['recording'])}</code></td>"
            f"<td>{_fmt(p['p2v_max_bar'], 'bar')}</td>"
            f"<td>{'REFUSED' if p['refused'] else _fmt(p['measured_p2v_max_bar'], 'bar')}"
            f"</td><td>{_fmt(p['error_bar'], 'bar')}</td><td>{_fmt(p['wall_s'], 's')}</td>"
            "</tr>" for p in preds) + "</table>")
    history_html = ""
    if history is not None:
        from analysis.history import history_section

        cat, serial, run_uid = history
        history_html, summary["history"] = history_section(cat, serial, run_uid, figs)
        summary["figures"] = [f"figures/{p.name}" for p in sorted(figs.glob("*.png"))]
    (out / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2),
                                      encoding="utf-8")
    # the plan's name: given, else the run record's, else the recordings' own
    named = [plan.name if plan is not None else None, (record or {}).get("plan"),
             *(x.get("plan") for x in sources)]
    write_junit(out / "junit.xml", next((n for n in named if isinstance(n, str) and n),
                                        "prvbench"),
                results, judged, planned or {}, case_verdicts, verdict,
                meta["measures_a_valve"], "; ".join(source_line(x) for x in sources),
                valve_verdicts)

    source_html = "".join(f"<p class=\"source\">Data: {html.escape(source_line(x))}</p>"
                          for x in sources)
    if not meta["measures_a_valve"]:
        source_html += ("<p class=\"source-note fail\">Not a measurement of a valve (a "
                        "simulated rig, a replay or an unknown source): this verdict is "
                        "about the software and the twin, not a valve's acceptance.</p>")
    case_rows = "".join(
        f"<tr><td>{html.escape(cid)}</td><td>{j.done}/{j.planned}</td><td>{_badge(j.verdict)}"
        f"</td><td>{html.escape(j.cause) or '&ndash;'}</td></tr>"
        for cid, j in case_verdicts.items())
    prob_html = "".join(f"<li><code>{html.escape(Path(p['recording']).name)}</code>: "
                        f"{html.escape(p['problem'])}</li>" for p in problems) or \
        "<li>none</li>"
    warn_html = "".join(f"<li><code>{html.escape(Path(w['recording']).name)}</code>: "
                        f"{html.escape(w['warning'])}</li>" for w in warnings) or \
        "<li>none</li>"
    ev_html = "".join(f"<li><code>{html.escape(Path(e['recording']).name)}</code> "
                      f"t = {e['t_s']:.4f} s <b>{html.escape(e['kind'])}</b>: "
                      f"{html.escape(e['message'])}</li>" for e in events) or "<li>none</li>"
    cross_html = "".join(f'<section id="{n}"><h2>{html.escape(title)}</h2>{_img(f, title)}'
                         f"<p>{html.escape(ref)}</p></section>" for n, title, f, ref in cross)
    page = f"""<!doctype html><html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>prvbench report: {verdict.verdict.value}</title><style>
body{{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:62em;padding:0 1em;
color:#222;font-size:16px;line-height:1.4}}
table{{border-collapse:collapse;font-size:0.95em;margin:0.5em 0}}
td,th{{border:1px solid #ccc;padding:0.3em 0.6em;text-align:left;vertical-align:top}}
th{{background:#f0f0f0}} .pass{{color:#1a7f37;font-weight:bold}}
.fail{{color:#c0261d;font-weight:bold}} img{{width:100%;height:auto;border:1px solid #ddd}}
section{{margin-bottom:2em}} code{{font-size:0.9em}}
.verdict{{font-size:1.3em;padding:0.5em 0.8em;border-radius:4px;
background:{'#e8f5ec' if verdict.passed else '#fbeaea'}}}
.meaning{{color:#555}}
</style></head><body>
<h1>prvbench report: model vs measurement {_badge(verdict.verdict)}</h1>
<p class="verdict">{html.escape(verdict.line())}</p>
{f'<p class="tolerance-note fail">{html.escape(meta["tolerances_note"])}</p>'
 if meta["tolerances_note"] else ''}
<p class="meaning">{html.escape(MEANING)}</p>
{source_html}
<p>{summary['n_recordings']} recording(s), {summary['n_knocks_analysed']} knock(s) analysed,
{len(case_ids)} case(s). Plan: {html.escape(str((meta['plan'] or {}).get('name', '-')))}.
Generated {meta['generated']} by prvbench {html.escape(meta['software_version'])}.</p>
<h2>Verdict by case</h2>
<table class="cases"><tr><th>case</th><th>knocks run / planned</th><th>verdict</th>
<th>cause</th></tr>{case_rows}</table>
<h2>Problems</h2><ul class="problems">{prob_html}</ul>
<h2>Warnings (not part of the verdict)</h2><ul class="warnings">{warn_html}</ul>
<h2>Faults and interlock events</h2><ul class="events">{ev_html}</ul>
<h2>Tolerances of the plan</h2>{_tolerance_table(tol)}
<h2>Twin and calibration</h2><ul>
<li>twin parameters: {html.escape(', '.join(twin_sets) or '-')}</li>
<li>calibration used: {html.escape(meta['calibration'])}</li></ul>
{cross_html}
{pred_html}
{history_html}
{''.join(sections)}
</body></html>"""
    (out / "index.html").write_text(page, encoding="utf-8")


def _mean_std(m: dict, unit: str) -> str:
    std = "" if not math.isfinite(m["std"]) else f" &plusmn; {_fmt(m['std'], unit)}"
    return f"{_fmt(m['mean'], unit)}{std}"


def _daq_vs_can_range(ks: list[KnockAnalysis]) -> dict[str, dict[str, float]]:
    """Per redundant signal, the smallest and largest DAQ - CAN difference over a case's
    knocks (analysis.redundancy), first knock's and last knock's too: a drift shows."""
    out: dict[str, dict[str, float]] = {}
    for s in dict.fromkeys(n for k in ks for n in k.daq_vs_can):
        d = [k.daq_vs_can[s]["difference"] for k in ks if s in k.daq_vs_can]
        out[s] = {"min": min(d), "max": max(d), "first": d[0], "last": d[-1]}
        shares = [k.daq_vs_can[s]["share"] for k in ks if "share" in k.daq_vs_can.get(s, {})]
        if shares:        # how far toward the interlock's trip the worst knock came
            out[s] |= {"max_share": max(shares),
                       "tolerance": next(k.daq_vs_can[s]["tolerance"] for k in ks
                                         if "tolerance" in k.daq_vs_can.get(s, {}))}
    return out


def _daq_vs_can_line(agree: dict[str, dict[str, float]]) -> str:
    """``p1 +0.254 (first knock) .. +0.26 (last) bar, ...`` for the case's section."""
    if not agree:
        return ""
    labels = {name: label for name, label, *_ in FIGURE_SIGNALS}
    parts = []
    for s, r in agree.items():
        unit = s.rsplit("_", 1)[-1]
        span = (f"{r['first']:+.3g} {unit}" if r["first"] == r["last"] else
                f"{r['first']:+.3g} (first knock) .. {r['last']:+.3g} (last) {unit}")
        if "max_share" in r:
            span += f" (at most {100 * r['max_share']:.0f} % of its {r['tolerance']:g} {unit})"
        parts.append(f"{html.escape(labels.get(s, s))} {span}")
    return ("<p>DAQ &minus; CAN gateway before each knock (steady state; the interlock "
            "trips at 100 % of its drift tolerance, this shows the way there): "
            + ", ".join(parts) + "</p>")


STAGE_PREFIX = ".report-partial-"
# published in this order, the page last: whoever finds index.html finds all of it
REPORT_FILES = ("summary.json", "junit.xml", "index.html")


@contextlib.contextmanager
def staged_report(out: Path) -> Iterator[Path]:
    """A folder inside ``out`` to write the whole report into; its figures, then
    summary.json, junit.xml and index.html moved into ``out`` when the block ends
    without error, the folder removed however it ends. A report stopped half-way (an
    error, Ctrl-C) leaves no part of itself: no figures without the page that explains
    them. A folder left by a killed report is removed by the next."""
    for old in out.glob(STAGE_PREFIX + "*"):
        shutil.rmtree(old, ignore_errors=True)
    stage = Path(tempfile.mkdtemp(prefix=STAGE_PREFIX, dir=out))
    try:
        yield stage
        for png in sorted((stage / "figures").glob("*.png")):
            os.replace(png, out / "figures" / png.name)
        for name in REPORT_FILES:
            if (stage / name).exists():
                os.replace(stage / name, out / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _clear_earlier_report(out: Path, figs: Path) -> None:
    """An earlier report in ``out`` is removed before this one is written: if this one
    fails or is stopped, no earlier verdict (summary.json, index.html) or figure is left
    to be read as this one's."""
    if not any((out / n).exists() for n in REPORT_FILES):
        return
    for p in (*(out / n for n in REPORT_FILES), *figs.glob("*.png")):
        p.unlink(missing_ok=True)


def _cross_reference(name: str, sel: dict[str, list[KnockAnalysis]]) -> str:
    """The paper's statement for a cross-case figure, and what was measured."""
    def peak(ks):
        v = [k.features.get("p2v_max_bar", math.nan) for k in ks]
        v = [x for x in v if math.isfinite(x)]
        return sum(v) / len(v) if v else math.nan

    if name == "fig4_volumes":
        order = sorted(sel.values(), key=lambda ks: float(ks[0].case.get("volume_cm3") or 0))
        peaks = [peak(ks) for ks in order]
        falling = all(a > b for a, b in itertools.pairwise(peaks))
        shown = " > ".join(f"{p:.1f}" for p in peaks)
        return (f"Paper (reference): the peak p2V,max falls as V grows (60 bar at V = 105 "
                f"cm3). Measured peaks by rising V: {shown} bar "
                f"({'falling, as in the paper' if falling else 'NOT falling with V'}).")
    peaks = {float(ks[0].case.get("q20_lpm") or 0): peak(ks) for ks in sel.values()}
    shown = ", ".join(f"q20 = {q:g} l/min: {p:.1f} bar" for q, p in sorted(peaks.items()))
    return (f"Paper (reference): p2V,max = 60 bar at q20 = 10 l/min and 42 bar at 5 l/min. "
            f"Measured: {shown}.")


def _calibration_summary() -> str:
    from sim import load_parameters

    p = load_parameters()
    fit = p.meta.get("fit", {})
    fitted = [n for n, v in p.items() if v.source == "fitted"]
    return (f"{Path(p.origin).name}: {len(fitted)} fitted parameters ({', '.join(fitted)}) by "
            f"`{fit.get('command', '?')}` on {fit.get('date', '?')}")


__all__ = ["collect", "run_record", "write_report"]
