"""What every ``prvbench`` subcommand shares: the error line, a wide console and the
one spelling of the output option."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rich.console import Console

from bench.exit_codes import EXIT_USAGE


def error(msg: str, code: int = EXIT_USAGE) -> int:
    """Print ``prvbench: error: msg`` to stderr; returns the exit code (bad input: 2)."""
    lines = str(msg).splitlines() or [""]
    print(f"prvbench: error: {lines[0]}", file=sys.stderr)
    for line in lines[1:]:
        print(f"prvbench: error: {line}", file=sys.stderr)
    return code


def wide_console(min_width: int = 120) -> Console:
    """A console wide enough for the tables even when piped (CI logs, notes). Lines of
    text are never broken (soft wrap): a log's verdict line is one line to grep."""
    return Console(width=max(Console().width, min_width), soft_wrap=True)


def int_in(lo: int, hi: int):
    """An argparse type: an integer from ``lo`` to ``hi``, else the usage error naming the
    option (--workers -3 was a traceback; fit-paper --iterations 0 wrote a fitted file)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be from {lo} to {hi}, got {v}")
        return v
    parse.__name__ = "integer"        # argparse names the type in its messages
    return parse


PORT = int_in(1, 65535)      # a TCP port on 127.0.0.1 (the viewer's link names it)


def dask_address(text: str) -> str:
    """An argparse type: a Dask scheduler's address (``--dask garbage`` was a traceback
    from dask's own parser)."""
    from analysis.dask_client import address_problem

    problem = address_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


dask_address.__name__ = "address"

LIVE_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def live_mode(text: str) -> str:
    """An argparse type: ``--live`` serve, spawn, or a Rerun viewer's URL (a mistyped mode
    failed in the live sender's process, and the run waited 60 s for it to start)."""
    if text in ("serve", "spawn") or (text.startswith(LIVE_URL_SCHEMES)
                                      and len(text) > text.index("://") + 3):
        return text
    raise argparse.ArgumentTypeError(
        f"expected serve, spawn or a viewer URL ({', '.join(s + '...' for s in LIVE_URL_SCHEMES)}"
        f"), got {text!r}")


live_mode.__name__ = "mode"


def label(what: str):
    """An argparse type: a valve's serial or type as ``prvbench.names.check_label`` takes
    it (``--valve ""`` filed a valve 'sim:', 300 characters were filed whole)."""
    def parse(text: str) -> str:
        from prvbench.names import check_label

        try:
            return check_label(text, what)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    parse.__name__ = what
    return parse


def add_output(p: argparse.ArgumentParser, metavar: str, help: str, *,
               required: bool = False, default: Path | None = None) -> None:
    """``-o/--out`` on every command that writes (``--output`` kept as an alias)."""
    p.add_argument("-o", "--out", "--output", dest="out", type=Path, metavar=metavar,
                   required=required, default=default, help=help)


def given_recordings(sources: list) -> tuple[list[Path], str | None]:
    """The recordings of ``sources`` for a command that reads them (``report``,
    ``catalogue ingest``), files that are none said on stderr; with what is wrong if a
    source is not there or none holds a recording (a misspelt folder must not read as
    nothing to do)."""
    from analysis.report import collect, not_recordings

    paths = collect(sources)
    left_out_note(not_recordings(sources))
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        return paths, f"not found: {', '.join(missing)}"
    if not paths:
        return paths, "no recordings (*.mcap) " + (
            f"in {', '.join(map(str, sources))}" if any(Path(s).is_dir() for s in sources)
            else f"given: {', '.join(map(str, sources))} (not .mcap recordings)")
    return paths, None


def left_out_note(others: list[Path]) -> None:
    """Say which given files were left out as no recordings (a glob of a run's folder);
    a run.json among them is read as its run's record, and said so."""
    from analysis.run_record import RUN_RECORD

    records = [p for p in others if p.name == RUN_RECORD]
    others = [p for p in others if p.name != RUN_RECORD]
    said = [f"left out, not recordings: {', '.join(map(str, others[:6]))}"
            + (f" and {len(others) - 6} more" if len(others) > 6 else "")] if others else []
    said += [f"read as the run's record: {', '.join(map(str, records))}"] if records else []
    if said:
        print(f"note: {'; '.join(said)}", file=sys.stderr)
