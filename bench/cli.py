"""The ``prvbench`` command line.

Every user mistake raises a :class:`prvbench.errors.PrvbenchError` naming the file,
key or frame; :func:`main` catches that one class and prints it without a traceback.
Anything else is a defect: its traceback is printed and the exit is 70 (EX_SOFTWARE), so
no script reads it as a FAIL (1).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from collections.abc import Iterator, Sequence

from bench import (
    cli_analysis,
    cli_catalogue,
    cli_devices,
    cli_plan,
    cli_recordings,
    cli_run,
    cli_simulate,
    cli_study,
)
from bench.cli_common import error
from prvbench import version
from prvbench.errors import EXIT_INTERNAL, PrvbenchError, StopSignal


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="prvbench",
        description="Fig.2 three-way pressure reducing valve test bench: digital twin, "
                    "rig driver, recordings and reports.")
    ap.add_argument("--version", action="version", version=f"prvbench {version()}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    cli_run.add_commands(sub)
    cli_plan.add_commands(sub)
    cli_simulate.add_commands(sub)
    cli_recordings.add_commands(sub)
    cli_devices.add_commands(sub)
    cli_analysis.add_commands(sub)
    cli_catalogue.add_commands(sub)
    cli_study.add_commands(sub)
    return ap


@contextlib.contextmanager
def stop_signals_unwind() -> Iterator[None]:
    """SIGTERM and SIGHUP end a command as Ctrl-C does: a :class:`StopSignal` with the
    signal's exit code, through every ``finally`` (a report's staging folder, a file's
    ``.partial``, a live viewer cleaned up) where their default ended the process on the
    spot. A run's acquisition and end hold their own handlers (``bench.run``). Given
    back when the command returns (main thread only: signals reach no other)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, _frame):
        name = signal.Signals(signum).name
        raise StopSignal(f"stopped by {name}", 128 + signum)

    old = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def main(argv: Sequence[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        with stop_signals_unwind():
            return int(args.func(args) or 0)
    except PrvbenchError as e:
        return error(str(e), e.exit_code)
    except StopSignal as e:
        print(f"prvbench: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("prvbench: interrupted", file=sys.stderr)
        return 130
    except Exception:      # a defect: its traceback, and an exit no script reads as FAIL
        import traceback

        traceback.print_exc()
        print(f"prvbench: internal error (a defect in prvbench, not in your input): please "
              f"report it with the traceback above; exit {EXIT_INTERNAL}", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
