"""``prvbench catalogue ...``: the run catalogue and per-valve history."""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import io
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from rich.table import Table

from bench.cli_common import error, wide_console


def add_catalogue_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--catalogue", default=None, metavar="URL",
                   help="catalogue: a sqlite:/// or postgresql:// URL or a file (default: "
                        "PRVBENCH_CATALOGUE, else the user's data folder; see `prvbench "
                        "catalogue where`)")


def add_commands(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("catalogue", help="the run catalogue: runs, knocks, valves, drift")
    cs = c.add_subparsers(dest="cat_command", required=True, metavar="ACTION")

    w = cs.add_parser("where", help="print where the catalogue is")
    add_catalogue_option(w)
    w.set_defaults(func=run_where)

    i = cs.add_parser("ingest", help="add recordings (files or run folders); idempotent; "
                          "exit 1 if a recording cannot be read")
    i.add_argument("sources", nargs="+", type=Path, metavar="DIR_OR_FILE")
    add_catalogue_option(i)
    i.set_defaults(func=run_ingest)

    for name, helptext, func in (("runs", "runs, oldest first", run_runs),
                                 ("knocks", "a valve's knocks with their features",
                                  run_knocks),
                                 ("valves", "every valve: type, runs, last verdict, drift",
                                  run_valves),
                                 ("calibrations", "the twin parameters `prvbench calibrate "
                                  "--catalogue` fitted, per valve, oldest first",
                                  run_calibrations),
                                 ("events", "interlock trips, faults, aborts and refusals "
                                  "of the knocks, oldest first", run_events)):
        q = cs.add_parser(name, help=helptext)
        add_catalogue_option(q)
        fmt = q.add_mutually_exclusive_group()
        fmt.add_argument("--json", action="store_true", help="JSON on stdout")
        fmt.add_argument("--csv", action="store_true", help="CSV on stdout")
        if name in ("runs", "knocks", "calibrations", "events"):
            q.add_argument("--valve", required=name == "knocks", metavar="SERIAL")
        if name == "runs":
            q.add_argument("--since", type=_date, metavar="DATE",
                           help="runs started on or after (YYYY-MM-DD)")
        if name == "events":
            q.add_argument("--kind", metavar="KIND",
                           help="one kind only (interlock_trip, fault, abort, refused, ...)")
        if name == "knocks":
            q.add_argument("--case", metavar="ID")
            q.add_argument("--feature", nargs="+", metavar="NAME",
                           help="features to show (default: the headline ones)")
        q.set_defaults(func=func)

    d = cs.add_parser("drift", help="control charts per valve; exit 1 if a valve drifts")
    d.add_argument("--valve", metavar="SERIAL")
    d.add_argument("--baseline", type=int, default=5, metavar="N",
                   help="runs that set each chart's centre and sigma (default 5)")
    d.add_argument("--population", action="store_true",
                   help="limits from every valve of the type (first N runs each)")
    add_catalogue_option(d)
    fmt = d.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true")
    fmt.add_argument("--csv", action="store_true")
    d.set_defaults(func=run_drift)


def _date(text: str) -> float:
    try:
        return dt.datetime.fromisoformat(text).replace(tzinfo=dt.UTC).timestamp() if \
            "T" in text else dt.datetime.strptime(text, "%Y-%m-%d").replace(
                tzinfo=dt.UTC).timestamp()
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a date (YYYY-MM-DD): {text!r}") from None


def open_catalogue(url: str | None, create: bool = False):
    """The catalogue ``--catalogue`` names; only a command that adds to it (``create``)
    makes one that is not there."""
    from analysis.catalogue import Catalogue

    if url and "://" not in url:
        url = f"sqlite:///{Path(url).expanduser().resolve()}"
    return Catalogue(url, create=create)


def known_valve(cat, serial: str | None, also: Sequence[str] = ()) -> None:
    """Refuse a ``--valve`` the catalogue does not hold (its valves, and ``also``: the
    serials of its calibrations), naming the closest ones: a misspelt serial must not
    read as "no drift" (exit 0) or an empty table."""
    import difflib

    from analysis.catalogue import CatalogueError

    if serial is None:
        return
    serials = sorted({v["serial"] for v in cat.valves()} | set(also))
    if serial in serials:
        return
    near = [s for s in serials if s.split(":", 1)[-1] == serial] or \
        difflib.get_close_matches(serial, serials, n=3, cutoff=0.6)
    raise CatalogueError(f"--valve {serial!r}: no such valve in {cat.display_url}"
                         f"{_did_you_mean(near)} (valves: {_listed(serials)})")


def known_names(option: str, asked: list[str], known: list[str], where: str) -> None:
    """Refuse ``asked`` names (``--case``, ``--feature``) that ``where`` does not hold,
    naming the closest: a misspelt one read as an empty table or an empty column, exit
    0, which automation took as data."""
    from analysis.catalogue import CatalogueError
    from prvbench.schema import closest

    for name in asked:
        if name in known:
            continue
        near = closest(name, known, n=3)
        raise CatalogueError(f"{option} {name!r}: not in {where}{_did_you_mean(near)} "
                             f"({_listed(known, 30)})")


def _did_you_mean(near: list[str]) -> str:
    return f"; did you mean {', '.join(repr(n) for n in near)}?" if near else ""


def _listed(names: list[str], most: int = 8) -> str:
    return ", ".join(names[:most]) + (" ..." if len(names) > most else "") or "none"


def _emit(args, rows: list[dict], columns: list[str], title: str) -> None:
    if args.json:
        print(json.dumps(rows, indent=2, default=str))
        return
    if args.csv:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        sys.stdout.write(buf.getvalue())
        return
    t = Table(title=title)
    for c in columns:
        t.add_column(c)
    for r in rows:
        t.add_row(*[_cell(r.get(c)) for c in columns])
    wide_console(140).print(t)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.5g}"
    return str(v)


def _when(ts: float | None) -> str:
    return "" if ts is None else dt.datetime.fromtimestamp(ts, dt.UTC).isoformat(
        timespec="seconds")


def run_where(args) -> int:
    from analysis.catalogue import default_url

    print(args.catalogue or default_url())
    return 0


def run_ingest(args) -> int:
    from bench.cli_common import error, given_recordings

    _, problem = given_recordings(args.sources)
    if problem:
        return error(problem)
    cat = open_catalogue(args.catalogue, create=True)
    added, skipped, unreadable, damaged, changing = cat.ingest(args.sources)
    print(f"ingested {added} knock(s) into {cat.display_url} ({skipped} already there)")
    for path in changing:
        print(f"warning: {path}: could not be read and changed while it was read (a run "
              "still writing it?): not catalogued; ingest it again once it is whole",
              file=sys.stderr)
    for path, why in unreadable:
        print(f"warning: {why if path in why else f'{path}: {why}'}; catalogued as an "
              "INCOMPLETE knock without features", file=sys.stderr)
    for path, why in damaged:
        print(f"warning: {path}: {why}; its run is catalogued INCOMPLETE (how it ended is "
              "not known)", file=sys.stderr)
    if unreadable or changing:
        print(f"{len(unreadable) + len(changing)} recording(s) could not be read (exit 1)",
              file=sys.stderr)
    if damaged:
        print(f"{len(damaged)} run record(s) could not be read or say their run never "
              "ended (exit 1)", file=sys.stderr)
    return 1 if unreadable or damaged or changing else 0


def run_runs(args) -> int:
    cat = open_catalogue(args.catalogue)
    known_valve(cat, args.valve)
    rows = cat.runs(args.valve, args.since)
    for r in rows:
        r["started_utc"] = _when(r["started"])
    _emit(args, rows, ["run_uid", "started_utc", "plan", "valve_serial", "operator",
                       "status", "verdict", "knocks_done", "knocks_planned", "cause"],
          f"runs in {cat.display_url}")
    return 0


def run_knocks(args) -> int:
    from analysis.catalogue.store import HEADLINE

    cat = open_catalogue(args.catalogue)
    names = args.feature or list(HEADLINE)
    known_valve(cat, args.valve)
    cases, features = cat.names_of(args.valve)
    known_names("--case", [args.case] if args.case else [], cases,
                f"the cases of valve {args.valve}'s knocks")
    known_names("--feature", args.feature or [], features,
                f"the features of valve {args.valve}'s knocks")
    rows = cat.knocks(args.valve, args.case, names)
    _emit(args, rows, ["run_uid", "case_id", "repetition", "verdict", *names],
          f"knocks of valve {args.valve}")
    return 0


def run_events(args) -> int:
    cat = open_catalogue(args.catalogue)
    known_valve(cat, args.valve)
    from analysis.knock import NOTABLE_EVENTS

    # a kind that can be filed and was not (no trip yet) is an empty table, not an error
    known_names("--kind", [args.kind] if args.kind else [], list(NOTABLE_EVENTS),
                "the kinds of event the catalogue files")
    rows = cat.events(args.valve, args.kind)
    for r in rows:
        r["run_started_utc"] = _when(r["run_started"])
    _emit(args, rows, ["run_uid", "run_started_utc", "valve_serial", "case_id", "repetition",
                       "kind", "t_s", "message"],
          f"events in {cat.display_url}" + (f" of valve {args.valve}" if args.valve else ""))
    return 0


def run_calibrations(args) -> int:
    cat = open_catalogue(args.catalogue)
    known_valve(cat, args.valve, cat.valves_with_calibrations())
    rows = cat.calibrations(args.valve)
    for r in rows:
        r["created_utc"] = _when(r["created"])
        r["n_recordings"] = len(r["recordings"] or [])
    _emit(args, rows, ["valve_serial", "created_utc", "parameter", "value", "ci95", "unit",
                       "explained", "n_recordings"],
          f"calibrations in {cat.display_url}" + (f" of valve {args.valve}" if args.valve
                                                  else ""))
    return 0


def run_valves(args) -> int:
    from analysis.catalogue.drift import drift

    cat = open_catalogue(args.catalogue)
    rows = cat.valves()
    signals, charts = drift(cat)
    drifting = {s.valve for s in signals}
    charted = {key[0] for key in charts}
    for r in rows:      # "no" only where a chart says so: a valve without one is not judged
        r["drift"] = "DRIFT" if r["serial"] in drifting else "no" if r["serial"] in charted \
            else "not charted yet"
    _emit(args, rows, ["serial", "valve_type", "runs", "last_verdict", "drift"],
          f"valves in {cat.display_url}")
    return 0


def run_drift(args) -> int:
    """Exit 1 if any valve drifts (automation can gate on it)."""
    from analysis.catalogue.drift import drift

    cat = open_catalogue(args.catalogue)
    known_valve(cat, args.valve)
    try:
        signals, charts = drift(cat, args.valve, args.baseline, args.population)
    except ValueError as e:          # the library's own bounds, one definition
        return error(f"--{e}")
    rows = [s.__dict__ for s in signals]
    if args.json or args.csv:
        _emit(args, rows, ["valve", "case_id", "feature", "rule", "run_index", "run_uid",
                           "value", "centre", "sigma"], "drift")
    else:
        print(f"{len(charts)} control charts ({args.baseline}-run baseline"
              f"{', type population' if args.population else ''}) in {cat.display_url}")
        for s in signals:
            print(f"DRIFT {s.line()}")
        charted = {key[0] for key in charts}
        for v in cat.valves():
            if (args.valve is None or v["serial"] == args.valve) and v["serial"] not in charted:
                print(f"not charted yet: {v['serial']} ({v['runs']} run(s); a chart starts "
                      f"after {args.baseline} judged runs of a case)")
        if not signals:
            print("no drift" if charts else "no drift judged: no chart yet")
    return 1 if signals else 0
