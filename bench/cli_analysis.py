"""``prvbench report`` and ``prvbench calibrate``."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from bench.cli_common import (
    add_output,
    dask_address,
    error,
    given_recordings,
    int_in,
    label,
    wide_console,
)
from bench.exit_codes import EXIT_NOT_PASS, REPORT_EXIT_HELP


def add_commands(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("report", help="model-vs-measurement report of recordings",
                       description="Write OUTDIR/index.html (self-contained), "
                                   "OUTDIR/summary.json and the figures.",
                       epilog=REPORT_EXIT_HELP)
    r.add_argument("sources", nargs="+", type=Path, metavar="RECORDING_OR_DIR")
    add_output(r, "OUTDIR", "report folder (index.html, summary.json, figures/)",
               required=True)
    r.add_argument("--plan", default=None, help="plan (name or TOML) for case order and "
                                                "tolerances (default: from the recordings)")
    r.add_argument("--workers", type=int_in(0, 256), default=0, metavar="N",
                   help="analyse recordings and draw figures on N local processes "
                        "(default 0: one per core, up to 4; a batch too small to gain "
                        "runs in one process)")
    r.add_argument("--dask", type=dask_address, default=None, metavar="tcp://HOST:PORT",
                   help="analyse on an existing Dask cluster")
    r.set_defaults(func=run_report)

    c = sub.add_parser("calibrate", help="fit twin parameters to recordings",
                       description="Fit chosen twin parameters to one or more recordings "
                                   "(scipy.optimize.least_squares), with each knock's delay "
                                   "and pre-knock state and each transducer's gain, offset "
                                   "and bandwidth within its datasheet, and write a "
                                   "parameter file with source 'fitted' and its provenance. "
                                   "95 % intervals widen with the model error the residuals "
                                   "show; a twin that does not explain the recordings is "
                                   "flagged.")
    c.add_argument("recordings", nargs="+", type=Path, metavar="RECORDING_OR_DIR",
                   help="recordings, or folders of them (a run's output folder)")
    c.add_argument("--params", default=None, metavar="NAME,...",
                   help="parameters to fit (default: fluid.K,prv.r_d,prv.Cd2,"
                        "prv.V_A,relief.b)")
    c.add_argument("--base", type=Path, default=None, metavar="TOML",
                   help="parameter file to start from (default: the shipped one)")
    from bench.cli_catalogue import add_catalogue_option

    add_catalogue_option(c)
    c.add_argument("--valve", metavar="SERIAL", type=label("serial"),
                   help="valve the calibration belongs to (for --catalogue; default: the "
                        "recordings' own)")
    add_output(c, "TOML", "parameter file to write", required=True)
    c.add_argument("--overwrite", action="store_true",
                   help="replace TOML if it exists (an earlier calibration, or --base)")
    c.set_defaults(func=run_calibrate)


def run_report(args: argparse.Namespace) -> int:
    """Exit 0 only for a PASS verdict (1 otherwise), so automation can gate on it."""
    import json

    from analysis.report import write_report
    from bench.plan import load_plan
    from prvbench.files import ensure_writable_dir

    plan = load_plan(args.plan) if args.plan else None
    _, problem = given_recordings(args.sources)
    if problem:
        return error(problem)
    ensure_writable_dir(args.out)
    index = write_report(args.sources, args.out, plan=plan, workers=args.workers,
                         dask=args.dask)
    s = json.loads((args.out / "summary.json").read_text())
    print(f"wrote {index} ({s['n_knocks_analysed']} knocks, {len(s['cases'])} cases, "
          f"{len(s['problems'])} problems)")
    for p in s["problems"]:
        print(f"  problem: {Path(p['recording']).name}: {p['problem']}")
    for w in s["warnings"][:5]:
        print(f"  warning: {Path(w['recording']).name}: {w['warning']}")
    if len(s["warnings"]) > 5:
        print(f"  warning: ... and {len(s['warnings']) - 5} more (summary.json: warnings)")
    from analysis.report import source_line

    for src in s["data"][:3]:
        print(f"data: {source_line(src)}")
    if len(s["data"]) > 3:
        print(f"data: ... and {len(s['data']) - 3} more runs (summary.json: data)")
    if not s["measures_a_valve"]:
        print("note: not a measurement of a valve (simulated, replayed or unknown "
              "source): this verdict is about the software and the twin")
    if s.get("tolerances_note"):
        print(f"warning: {s['tolerances_note']}")
    done = f"{s['knocks_done']}/{s['knocks_planned']} knocks"
    print(f"verdict: {s['verdict']}: {done}" + (f"; {s['verdict_cause']}"
                                                 if s["verdict_cause"] else ""))
    return 0 if s["verdict"] == "PASS" else EXIT_NOT_PASS


def run_calibrate(args: argparse.Namespace) -> int:
    from rich.table import Table

    from analysis.calibrate import DEFAULT_PARAMS, calibrate, write_calibrated
    from prvbench.files import ensure_writable_file, refuse_existing, refuse_input_as_output
    from recordings.errors import require_mcap_file
    from sim import load_parameters
    from sim.units import from_si

    # given empty, it names nothing to fit (it silently fitted the default set)
    names = DEFAULT_PARAMS if args.params is None else \
        tuple(args.params.split(",")) if args.params.strip() else ()
    base = load_parameters(args.base)
    given = args.recordings
    args.recordings, problem = given_recordings(given)    # a run's folder: its recordings
    if problem:
        return error(problem)
    for p in args.recordings:
        require_mcap_file(p)
    refuse_input_as_output(args.out, [*given, *args.recordings], "calibrate")
    ensure_writable_file(args.out)
    refuse_existing(args.out, args.overwrite)   # before the work: it may be yesterday's
    from rich.console import Console

    with Console(stderr=True).status("calibrate: reading the recordings") as status:
        res = calibrate([str(p) for p in args.recordings], names, base,
                        progress=lambda msg: status.update(f"calibrate: {msg}"),
                        valve=args.valve or "")
    named = [v for v in res.valves if v]
    serial = named[0] if len(named) == 1 else ""
    write_calibrated(args.out, base, res, [str(p) for p in args.recordings])
    if len(named) > 1:
        print(f"note: the recordings measured {len(named)} valves ({', '.join(named)}): the "
              "fitted twin is theirs together, and `prvbench run --params` takes it for "
              "each of them", file=sys.stderr)
    if args.catalogue is not None or args.valve:
        from bench.cli_catalogue import open_catalogue

        with open_catalogue(args.catalogue, create=True) as cat:
            cat.add_calibration(serial, res, [str(p) for p in args.recordings], base)
            print(f"catalogued the calibration of valve {serial or '-'} in "
                  f"{cat.display_url}")
    t = Table(title=f"calibrate: {len(args.recordings)} recording(s), {res.nfev} evaluations, "
                    f"rms residual {res.rms:.3g} x the white noise")
    for col in ("parameter", "estimate", "95 % interval", "unit", "start"):
        t.add_column(col)
    for n in names:
        u = base[n].unit
        t.add_row(n, f"{from_si(res.values[n], u):.5g}", f"+- {from_si(res.ci95[n], u):.3g}",
                  u, f"{base[n].file_value:.5g}")
    wide_console(110).print(t)
    print("residual rms = white noise + model error, by signal: " + ", ".join(
        f"{k} {v:.3g} ({res.noise_by_signal.get(k, float('nan')):.3g} + "
        f"{res.model_error_by_signal.get(k, float('nan')):.3g})"
        for k, v in res.residual_by_signal.items())
        + f"; intervals widened x{res.inflation:.2f} by "
          "the residuals' correlation")
    for path, st in res.pre_knock.items():
        print(f"pre-knock state {Path(path).name}: p10 {st['p10_bar']:.3f} +- "
              f"{st['p10_ci95_bar']:.3f} bar, p20 {st['p20_bar']:.3f} +- "
              f"{st['p20_ci95_bar']:.3f} bar, knock delay "
              f"{res.delays_s[path] * 1e3:.3f} ms")
    for key, est in res.transducers.items():
        unit = key.split()[0].rsplit("_", 1)[-1]
        parts = []
        if "gain" in est:
            parts.append(f"gain error {est['gain'] * 100:+.3f} +- {est['gain_ci95'] * 100:.3f} %")
        if "offset" in est:
            parts.append(f"offset {est['offset']:+.4g} +- {est['offset_ci95']:.2g} {unit}")
        if "bandwidth" in est:
            parts.append(f"bandwidth x{math.exp(est['bandwidth']):.3f} of its datasheet")
        print(f"transducer {key}: " + ", ".join(parts))
    if res.model_error:
        print(f"warning: {res.model_error}")
    print(f"wrote {args.out}")
    return 0
