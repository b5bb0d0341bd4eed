"""``prvbench simulate`` and ``prvbench fit-paper``: the twin from the command line."""

from __future__ import annotations

import argparse
from pathlib import Path

from bench.cli_common import add_output, error, int_in, wide_console


def add_commands(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("simulate", help="simulate one knock of the Fig.2 bench with the twin",
                       description="Simulate one knock; prints the headline quantities "
                                   "beside the paper's values.")
    s.add_argument("--volume", type=float, metavar="CM3", help="cylinder volume V (105)")
    s.add_argument("--flow", type=float, metavar="LPM", help="q20 before the knock (10)")
    s.add_argument("--p10", type=float, metavar="BAR", help="relief setting p10 (80)")
    s.add_argument("--p20", type=float, metavar="BAR", help="PRV setting p20 (20)")
    s.add_argument("--t1", type=float, metavar="MS", help="valve closing time t1 (3 ms)")
    s.add_argument("--p1-constant", action="store_true", help="hold p1 at p10 (Fig.5)")
    s.add_argument("--two-way", action="store_true",
                   help="two-way PRV with a throttle to tank (section 4)")
    s.add_argument("--duration", type=float, default=0.2, metavar="S",
                   help="time simulated after the knock (default 0.2 s)")
    s.add_argument("--pre", type=float, default=0.01, metavar="S",
                   help="time simulated before the knock (default 0.01 s)")
    s.add_argument("--rate", type=float, default=10_000.0, metavar="HZ",
                   help="output sample rate (default 10000)")
    s.add_argument("--solver", choices=("fast", "reference"), default="fast")
    s.add_argument("--params", type=Path, metavar="TOML", help="parameter file")
    s.add_argument("--csv", type=Path, metavar="FILE", help="write the time series")
    s.add_argument("--mcap", type=Path, metavar="FILE",
                   help="write a prvbench recording of the simulated run")
    s.add_argument("--overwrite", action="store_true",
                   help="replace --csv / --mcap files that exist (else refused: one may be a "
                        "measured recording)")
    s.add_argument("--paper", action="store_true",
                   help="print the whole H1-H13 table; exit 1 if a row fails")
    s.set_defaults(func=run_simulate)

    f = sub.add_parser("fit-paper", help="fit open twin parameters to the paper's table",
                       description="Calibrate the parameters the paper leaves open against "
                                   "H1-H13 and write them with source 'fitted'.")
    f.add_argument("--params", type=Path, metavar="TOML",
                   help="start from this file (default: the shipped one)")
    add_output(f, "TOML", "write here (default: --params / the shipped file itself)")
    f.add_argument("--overwrite", action="store_true",
                   help="replace the output if it exists (always so when it is --params or "
                        "the shipped file): the values it holds are lost")
    f.add_argument("--iterations", type=int_in(1, 100_000), default=None, metavar="N",
                   help="differential-evolution generations (default: the committed fit's)")
    f.add_argument("--no-fit", action="store_true",
                   help="only print the identifiability of the file's fitted parameters")
    f.set_defaults(func=run_fit_paper)


# What `prvbench simulate` takes: a case in the bench's range (sim.case.CASE_RANGES) and
# an output the machine can hold.
CASE_OPTIONS = {"volume": "volume_cm3", "flow": "q20_lpm", "p10": "p10_bar", "p20": "p20_bar",
                "t1": "t1_ms"}
RUN_OPTIONS = {"duration": (1e-4, 60.0, "s"), "pre": (0.0, 10.0, "s"),
               "rate": (1.0, 1e6, "Hz")}
MAX_SAMPLES = 5_000_000      # per signal: ~0.4 GB for the ten signals held as float64
MIN_SAMPLES_AFTER_KNOCK = 2  # a peak and a final value (one sample leaves no transient)


def option_problem(args: argparse.Namespace, p10_file_bar: float, p20_file_bar: float
                   ) -> str | None:
    """What is wrong with the options, naming the option; None when they can be run. A
    typo (``--duration 1e9``, ``--p10 1e9``) is refused, not run out of memory."""
    import math

    from sim.case import CASE_RANGES

    bounds = {o: CASE_RANGES[k] for o, k in CASE_OPTIONS.items()} | RUN_OPTIONS
    for opt, (lo, hi, unit) in bounds.items():
        v = getattr(args, opt)
        if v is not None and not (math.isfinite(v) and lo <= v <= hi):
            return f"--{opt}: must be a number from {lo:g} to {hi:g} {unit}, got {v!r}"
    p10 = p10_file_bar if args.p10 is None else args.p10
    p20 = p20_file_bar if args.p20 is None else args.p20
    if p20 >= p10:
        return (f"--p20/--p10: the PRV setting p20 ({p20:g} bar) must be below the relief "
                f"setting p10 ({p10:g} bar)")
    if args.csv and args.mcap and Path(args.csv).absolute() == Path(args.mcap).absolute():
        return (f"--csv/--mcap: both name {args.csv}: the recording would replace the "
                "table; give each its own file")
    from sim.simulation import samples_after_knock

    after = samples_after_knock(args.pre, args.duration, args.rate)
    if after < MIN_SAMPLES_AFTER_KNOCK:
        return (f"--duration/--rate: {args.duration:g} s at {args.rate:g} Hz holds {after} "
                f"sample{'s' if after != 1 else ''} after the knock; its features need at "
                f"least {MIN_SAMPLES_AFTER_KNOCK} (raise --rate or --duration)")
    n = (args.pre + args.duration) * args.rate
    if n > MAX_SAMPLES:
        return (f"--duration/--pre/--rate: {n:.3g} samples per signal; at most "
                f"{MAX_SAMPLES:,} (shorten --duration or lower --rate)")
    return None


# Below this output rate the features are read off a grid too coarse for the transient
# (the peak comes ~6 ms after the knock, x reaches 0 at ~8 ms): the design study's rate.
RESOLVING_RATE_HZ = 2000.0


def feature_notes(f: dict, duration_s: float, rate_hz: float) -> list[str]:
    """What the table's features cannot say for this window and rate: a --duration too
    short to settle made its "final" values the window's end (p2V's 23 bar after 1 ms
    read as p2e beside the paper's 30), a coarse --rate its peak (30 bar at 10 S/s)."""
    import math

    out = []
    if not math.isfinite(f["settled_s"]):
        out.append(f"p2V did not settle within --duration {duration_s:g} s: p2v_final_bar "
                   "and p1_final_bar are the window's last 10 ms, not settled values (the "
                   "reference case settles in ~35 ms)")
    if rate_hz < RESOLVING_RATE_HZ:
        out.append(f"--rate {rate_hz:g} Hz samples every {1e3 / rate_hz:g} ms: the peak and "
                   f"the times are read off that grid (the peak comes ~6 ms after the "
                   f"knock; {RESOLVING_RATE_HZ:g} Hz or more resolves it)")
    return out


def run_simulate(args: argparse.Namespace) -> int:
    from rich.table import Table

    from prvbench.files import refuse_existing, refuse_input_as_output
    from sim import Case, ParameterError, SteadyStateError, load_parameters, simulate
    from sim.features import knock_features
    from sim.paper import REFERENCE_CASE, paper_values

    console = wide_console(132)
    try:
        params = load_parameters(args.params)
        if args.paper:
            return _print_paper_table(console, params, args.solver)
        problem = option_problem(args, params.si("relief.p10") / 1e5,
                                 params.si("prv.p20") / 1e5)
        if problem:
            return error(problem)
        for path in (args.csv, args.mcap):     # before simulating: a typo's target may be
            if path is not None:               # a measured recording, or --params itself
                if args.params is not None:
                    refuse_input_as_output(Path(path), [args.params], "simulate")
                refuse_existing(path, args.overwrite)
        case = Case(volume_cm3=args.volume, q20_lpm=args.flow, p10_bar=args.p10,
                    p20_bar=args.p20, t1_ms=args.t1, p1_constant=args.p1_constant,
                    two_way=args.two_way)
        r = simulate(case, params, duration_s=args.duration, pre_s=args.pre,
                     rate_hz=args.rate, solver=args.solver)
    except (ParameterError, SteadyStateError, ValueError) as e:
        return error(str(e))
    f = knock_features(r.t_s, r["p1_bar"], r["p2v_bar"], r["x_mm"],
                       params.si("prv.l0") * 1e3)
    t = Table(title=f"prvbench simulate: {case.label()} ({args.solver} solver)")
    # The paper's values of this case, or of the reference case when it gives none.
    ref = (case.volume_cm3 or REFERENCE_CASE[0], case.q20_lpm or REFERENCE_CASE[1])
    ref = ref if paper_values(*ref) else REFERENCE_CASE
    paper = paper_values(*ref)
    for col in ("quantity", "twin", "unit", f"paper (V={ref[0]:g}, q20={ref[1]:g})"):
        t.add_column(col)
    units = {"_bar": "bar", "_s": "s", "_mm": "mm"}
    for k, v in f.items():
        unit = next(u for s, u in units.items() if k.endswith(s))
        t.add_row(k, f"{v:.4g}", unit, f"{paper[k]:g}" if k in paper else "")
    console.print(t)
    for line in feature_notes(f, args.duration, args.rate):
        console.print(f"note: {line}")
    ss = r.steady
    console.print(f"operating point: q_rv = {ss.q_rv * 6e4:.3f} l/min, q2 = {ss.q2 * 6e4:.3f} "
                  f"l/min, pump balance error {ss.balance_error:.1e}")
    if args.csv:
        try:
            r.write_csv(args.csv)
        except OSError as e:
            return error(f"{args.csv}: cannot write CSV ({e.strerror})")
        console.print(f"wrote {args.csv} ({len(r.t_s)} rows at {args.rate:g} S/s)")
    if args.mcap:
        from bench.sim_recording import write_sim_recording
        from recordings import RecordingError

        try:
            write_sim_recording(r, args.mcap)
        except RecordingError as e:
            return error(str(e))
        console.print(f"wrote {args.mcap}")
    return 0


def _print_paper_table(console, params, solver: str) -> int:
    from rich.table import Table

    from sim.acceptance import case_features, headline_rows, informational_rows

    feats = case_features(params, solver=solver)
    rows = headline_rows(feats)
    t = Table(title=f"Twin vs paper: headline table H1-H13 ({solver} solver)")
    for col in ("id", "case", "quantity", "twin", "paper", "accepted", "unit", "result"):
        t.add_column(col)
    for r in rows:
        t.add_row(r.id, r.case, r.quantity, r.shown(), r.paper, r.band, r.unit,
                  "[green]pass[/]" if r.passed else "[red]FAIL[/]")
    console.print(t)
    for name, text in informational_rows(feats, params):
        console.print(f"{name}: {text}")
    failed = [r.id for r in rows if not r.passed]
    console.print(f"{len(rows) - len(failed)}/{len(rows)} rows pass"
                  + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


def run_fit_paper(args: argparse.Namespace) -> int:
    from prvbench.files import refuse_existing, written_then_renamed
    from sim import load_parameters
    from sim.fit_paper import DE_ITERATIONS, fit_paper, write_fitted
    from sim.parameters import default_parameter_path

    src = Path(args.params or default_parameter_path())
    out = Path(args.out or src)
    params = load_parameters(src)
    console = wide_console(132)
    if not args.no_fit:
        from analysis.calibrate import calibrated_valves

        if of := calibrated_valves(params):
            # a paper fit of a valve's calibration kept that valve's values for what it
            # does not fit, under a [fit] that names no valve: taken for any valve
            return error(f"--params {src}: a twin calibrated on valve {', '.join(of)} "
                         "(prvbench calibrate); fit-paper fits the paper's valve: start "
                         "from the shipped file (no --params)")
        # before the fit's minute: the file's values (a calibration of a valve, the
        # committed fit) are replaced only when asked
        refuse_existing(out, args.overwrite)
        fit = fit_paper(params, iterations=args.iterations or DE_ITERATIONS)
        with written_then_renamed(out) as part:    # never half a parameter file
            part.write_text(src.read_text(encoding="utf-8"), encoding="utf-8")
            write_fitted(part, params, fit, command="prvbench fit-paper")
        console.print(f"fit-paper: {fit.nfev} evaluations, cost {fit.cost:.4g} "
                      f"({fit.message})")
        console.print("residuals (half-bands; goal |r| <= 0.5): " + ", ".join(
            f"{k} {v:+.2f}" for k, v in fit.residuals.items()))
        params = load_parameters(out)
        names = fit.names
    else:
        names = tuple(params.meta.get("fit", {}).get("parameters", ()))
    _print_identifiability(console, params, names)
    if not args.no_fit:
        console.print(f"wrote {out}")
    return 0


def _print_identifiability(console, params, names: tuple[str, ...]) -> None:
    import numpy as np
    from rich.table import Table

    from sim.fit_paper import identifiability
    from sim.units import from_si

    idf = identifiability(params, names)
    t = Table(title="fitted parameters: estimate, 95 % interval (from the Jacobian at the "
                    "optimum, residual sigma = half a half-band) and correlations")
    for col in ("parameter", "estimate", "95 % interval", "unit", *[
            f"r({i + 1})" for i in range(len(names))]):
        t.add_column(col)
    for i, n in enumerate(names):
        u = params[n].unit
        ci = idf.ci95[n]
        shown = "not identified" if not np.isfinite(ci) else f"+- {from_si(ci, u):.3g}"
        t.add_row(f"({i + 1}) {n}", f"{from_si(idf.values[n], u):.5g}", shown, u,
                  *[f"{idf.correlation[i, j]:+.2f}" for j in range(len(names))])
    console.print(t)
    fixed = [n for n, p in params.items() if n in ("prv.m", "prv.theta2")]
    console.print("fixed, not fitted (the table cannot identify them): " + ", ".join(
        f"{n} = {params[n].file_value:g} {params[n].unit} ({params[n].source})"
        for n in fixed))
    if idf.unidentified:
        console.print("not identified by the table: " + ", ".join(idf.unidentified))
    else:
        console.print("every fitted parameter is identified by the table (smallest "
                      f"singular value {idf.singular_values[-1]:.3g}, largest "
                      f"{idf.singular_values[0]:.3g})")
