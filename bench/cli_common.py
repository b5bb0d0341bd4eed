"""What every ``prvbench`` subcommand shares: the error line and a wide console."""

from __future__ import annotations

import sys

from rich.console import Console

EXIT_USAGE = 2


def error(msg: str) -> int:
    """Print ``prvbench: error: msg`` to stderr; returns the exit code for bad input."""
    print(f"prvbench: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def wide_console(min_width: int = 120) -> Console:
    """A console wide enough for the tables even when piped (CI logs, notes)."""
    return Console(width=max(Console().width, min_width))
