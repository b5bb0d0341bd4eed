"""prvbench's CLI called in the test's own process.

For tests of what a command prints and returns: no interpreter start-up and no repeated
imports per call (1-3 s of CPU each as a subprocess). Tests of signals, of the process
exiting, of tracebacks never reaching the user, or of environments the process starts
with run it in a process of its own (``tests.cli_process``).
"""

from __future__ import annotations

import contextlib
import io
import os
import subprocess


def cli_in_process(*args: str, env: dict[str, str] | None = None
                   ) -> subprocess.CompletedProcess:
    """``prvbench ARGS`` through ``bench.cli.main``, its output captured; ``env``
    replaces the environment for the call, as it would for a subprocess."""
    from bench.cli import main

    out, err = io.StringIO(), io.StringIO()
    saved = dict(os.environ) if env is not None else None
    if env is not None:
        os.environ.clear()
        os.environ.update(env)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main([str(a) for a in args])
            except SystemExit as e:        # argparse's usage errors and --help
                code = e.code if isinstance(e.code, int) else int(e.code is not None)
    finally:
        if saved is not None:
            os.environ.clear()
            os.environ.update(saved)
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())
