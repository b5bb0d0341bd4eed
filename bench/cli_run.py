"""``prvbench run``: a test plan on the rig, recorded, with the twin alongside."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rich.console import Console

from bench.cli_common import PORT, add_output, label, live_mode, wide_console
from bench.exit_codes import RUN_EXIT_HELP


def add_commands(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("run", help="run a test plan (default: the paper's Fig.4 campaign)",
                       description="Run a test plan on the rig: bring it up, knock, capture, "
                                   "record, run the twin alongside, write the report. Ends "
                                   "with the verdict (PASS only when every planned knock ran "
                                   "and met its tolerances).", epilog=RUN_EXIT_HELP)
    r.add_argument("plan", nargs="?", default="fig4",
                   help="shipped plan name (fig4) or a plan TOML (default: fig4)")
    r.add_argument("--rig", default="sim", help="shipped rig (sim, ni) or a rig TOML")
    add_output(r, "DIR", "output folder (default: prvbench-out)", default=Path("prvbench-out"))
    r.add_argument("--overwrite", action="store_true",
                   help="replace an earlier run in the output folder (else it is refused)")
    r.add_argument("--live", nargs="?", const="serve", default=None, metavar="MODE",
                   type=live_mode,
                   help="stream to Rerun: serve (web viewer on 127.0.0.1, default), spawn, "
                        "or a rerun+http:// URL")
    r.add_argument("--web-port", type=PORT, default=9090, help="--live serve: the web viewer")
    r.add_argument("--grpc-port", type=PORT, default=9876,
                   help="--live serve/spawn: the viewer's data port")
    r.add_argument("--yes", action="store_true", help="confirm every operator prompt")
    r.add_argument("--speed", choices=("realtime", "max"), default=None,
                   help="simulated rig only: paced to the wall clock or as fast as possible")
    r.add_argument("--no-report", action="store_true", help="skip the report")
    # the codecs' one definition is recordings.encoding.SAMPLE_CODECS (checked there, not
    # imported here: it would put numpy into every --help)
    r.add_argument("--sample-codec", metavar="CODEC", default=None,
                   help="how the recordings store samples (default: the rig config's "
                        "[recording] sample_codec): float32 (any protobuf decoder reads "
                        "it) or f32delta (lossless, samples ~1.5x smaller, read by prvbench)")
    r.add_argument("--rrd-per-knock", action="store_true",
                   help="also write each recording's full .rrd beside it (the run's .rrd "
                        "holds each knock's capture window; `prvbench replay` makes any "
                        "recording's full .rrd later)")
    r.add_argument("--valve", metavar="SERIAL", type=label("serial"),
                   help="serial number of the valve under test (asked when omitted on a "
                        "real rig at a terminal; the simulated rig's default otherwise)")
    r.add_argument("--valve-type", metavar="TYPE", type=label("type"),
                   help="its type (default: the plan's)")
    from bench.cli_catalogue import add_catalogue_option

    add_catalogue_option(r)
    r.add_argument("--force", action="store_true",
                   help="fire a knock the predictive interlock refuses, after the operator "
                        "confirms (recorded)")
    r.add_argument("--no-catalogue", action="store_true",
                   help="do not write the run to the catalogue")
    r.add_argument("--params", type=Path, default=None, metavar="TOML",
                   help="the twin's parameter file (default: the shipped one), e.g. one "
                        "`prvbench calibrate` fitted to this valve")
    r.set_defaults(func=run_cli)


class StatusLine:
    """Phase, case k of n, pressures, the oil and loop load, refreshed at most 10 times a
    second."""

    def __init__(self, console: Console, n_knocks: int):
        self.console = console
        self.n = n_knocks
        self.last = 0.0
        self.live = console.is_terminal
        self._phase: str | None = None    # the last phase printed

    def __call__(self, run, c) -> None:
        now = time.monotonic()
        # on a terminal the line is redrawn at most 10 times a second; in a log every
        # phase change is a line of its own (none skipped by the throttle)
        if self.live and now - self.last < 0.1:
            return
        if not self.live and run.phase == self._phase:
            return
        self.last = now
        s = run.stats.summary()
        done = len(run.outcomes)
        msg = (f"case {run.case_no}/{run.n_cases} {run.pcase.id} knock {done + 1}/"
               f"{run.pcase.repetitions} | {run.phase:<11s} | p1 {c['p1_bar'][-1]:6.2f} bar "
               f"p2V {c['p2v_bar'][-1]:6.2f} bar"
               + (f" | oil {oil:4.1f} C" if (oil := run.oil_temp_degc) is not None else "")
               + f" | load {100 * s['utilisation_p99']:4.1f}%")
        self.console.print(msg, end="\r" if self.live else "\n", highlight=False)
        self._phase = run.phase

    def clear(self) -> None:
        """Blank the redrawn line before a final line (nothing to blank in a log)."""
        if self.live:
            self.console.print(" " * 120, end="\r")

    def note(self, text: str) -> None:
        """A line that stays (the twin's prediction before a knock, the check after)."""
        self.clear()
        self.console.print(text, highlight=False)


def run_cli(args: argparse.Namespace) -> int:
    from bench.plan import load_plan
    from bench.plan_on_rig import check_plan_on_rig
    from bench.run import prepare_output
    from drivers.config import load_rig_config
    from drivers.rig_lock import holding

    console = wide_console(120)
    # Everything a user can get wrong is checked before any hardware or operator step.
    plan = load_plan(args.plan)
    rig = load_rig_config(args.rig)
    params = None
    if args.params is not None:          # refused, naming file and key, before any prompt
        from sim import load_parameters

        params = load_parameters(args.params)
    if args.sample_codec is not None:
        rig = rig.with_sample_codec(args.sample_codec)   # refused before any prompt
    check_plan_on_rig(plan, rig)
    # a valve's own twin, checked before the output folder is touched: on a real rig it
    # needs --valve (the serial asked at the prompt comes after the folder is cleared,
    # and a refusal then left an --overwrite folder emptied)
    from bench.run import check_twin_for_valve, check_twin_in_conditions, run_valve

    check_twin_for_valve(params, run_valve(rig, args.valve or ""), rig)
    check_twin_in_conditions(plan, params)
    # the twin ahead of the bench: a case whose predicted peak is over a limit is said
    # before the first prompt (its first knock would trip the run, or be refused)
    from bench.plan_outlook import outlook_warnings

    outlook = outlook_warnings(plan, params, rig.knock_delay_s, rig)
    for w in outlook:
        console.print(f"[yellow]warning:[/] {w}", highlight=False)
    # the rig's hardware held from before anything is touched to the run's end: a second
    # run is refused before it clears an output folder or sends a frame
    with holding(rig, args.out):
        prepare_output(args.out, args.overwrite)
        return _run_held(args, console, plan, rig, params, outlook)


def _run_held(args: argparse.Namespace, console, plan, rig, params,
              outlook: list[str]) -> int:
    from bench.run import outputs_line, preflight, run

    console.print(f"preflight: {preflight(rig)}", highlight=False)
    serial = args.valve or _ask_valve(rig)
    catalogue = False if args.no_catalogue else _catalogue_url(args.catalogue)
    live = None
    if args.live:
        from bench.live_view import LiveView

        # the viewer is stopped (finally below) whenever we stop: SIGTERM and SIGHUP
        # unwind as Ctrl-C does (bench.cli.stop_signals_unwind)
        live = LiveView(args.live, web_port=args.web_port, grpc_port=args.grpc_port)
        console.print(f"live view: {live.link}")
    console.print(f"prvbench run: plan {plan.name} ({plan.knocks()} knocks in "
                  f"{len(plan.cases)} cases) on {rig.name} -> {args.out}")
    t0 = time.monotonic()
    status = StatusLine(console, plan.knocks())
    try:
        res = run(plan, rig, args.out, speed=args.speed, yes=args.yes, live=live,
                  params=params, status=status, report=not args.no_report,
                  overwrite=True, check=False, valve=(serial or "", args.valve_type),
                  catalogue=catalogue, force=args.force, rrd_per_knock=args.rrd_per_knock,
                  outlook=outlook)
    finally:
        if live is not None:
            live.close()
            st = live.stats
            note = (f"live view: {st['samples_sent']} samples in {st['sends']} sends, "
                    f"{st['samples_dropped'] + st['queue_dropped']} dropped for the viewer "
                    f"(the recordings keep every sample)")
            if live.flush_error:
                note += f"; the viewer missed the end: {live.flush_error}"
            console.print(note, highlight=False)
    status.clear()
    took = f"({time.monotonic() - t0:.1f} s)"
    console.print(f"done: {res.message} {took}" if res.outcome == "done" else
                  f"stopped ({res.outcome}) after {len(res.knocks)} complete knocks {took}",
                  highlight=False)
    for w in res.warnings:
        console.print(f"[yellow]warning:[/] {w}", highlight=False)
    console.print(f"recordings: {len(res.recordings)} in {res.out_dir}")
    if res.rrd:
        console.print(f"rerun: {res.rrd}  (prvbench replay or: rerun {res.rrd})")
    if res.report:
        console.print(f"report: {res.report}")
    if res.safe_state_error or res.outcome != "done":   # red when they could not be written
        console.print(f"[bold{' red' if res.safe_state_error else ''}]{outputs_line(res)}[/]",
                      highlight=False)
    if res.catalogue:
        console.print(f"catalogue: {res.catalogue} (valve {res.catalogue_valve or '-'})",
                      highlight=False)
    colour = "green" if res.verdict.passed else "red"
    console.print(f"[bold {colour}]verdict: {res.verdict.line()}[/]", highlight=False)
    return res.exit_code


def _ask_valve(rig) -> str:
    """The operator names the valve on a real rig at a terminal; elsewhere: none (the
    simulated rig uses its own)."""
    import sys

    from drivers.backends import BACKENDS

    if not BACKENDS[rig.backend].physical or not sys.stdin or not sys.stdin.isatty():
        return ""
    from prvbench.names import check_label

    while True:
        try:
            text = input("Serial number of the valve under test (blank: not recorded): ")
        except EOFError:       # input closed: the first set-up prompt reads it closed too
            return ""          # and the run stops there, declined, before any hardware
        if not text.strip():
            return ""
        try:
            return check_label(text, "serial")
        except ValueError as e:
            print(f"  {e}")


def _catalogue_url(text: str | None) -> str | None:
    if text and "://" not in text:
        return f"sqlite:///{Path(text).expanduser().resolve()}"
    return text
