"""The exit status of ``prvbench run`` and ``prvbench report``: one table for the code
that sets them and the ``--help`` that tells automation what they mean (a script that
reads any non-zero as FAIL would read a crash or a Ctrl-C as a measurement). Light: the
CLI's help imports it."""

from __future__ import annotations

from prvbench.errors import EXIT_INTERNAL, PrvbenchError

EXIT_NOT_PASS = 1
EXIT_USAGE = PrvbenchError.exit_code      # bad input: a plan, rig, file or option
# how a run ended (bench.run.RunResult.outcome, or the signal that cut it short) -> code
EXIT = {"done": 0, "interlock": 3, "refused": 3, "failed": 4, "error": EXIT_INTERNAL,
        "SIGHUP": 129, "SIGINT": 130, "SIGTERM": 143}

RUN_EXIT_HELP = (
    f"exit status: {EXIT['done']} PASS; {EXIT_NOT_PASS} the run ended but is not PASS "
    "(FAIL, or INCOMPLETE where its analysis found a knock missing or cut short); "
    f"{EXIT_USAGE} bad input (plan, rig, options), nothing run; {EXIT['interlock']} an "
    "interlock stopped it or the predictive interlock refused a case; "
    f"{EXIT['failed']} a procedure failure stopped it; {EXIT_INTERNAL} an error no check "
    f"foresaw (OUT/error.txt); {EXIT['SIGINT']}, {EXIT['SIGTERM']}, {EXIT['SIGHUP']} "
    "stopped by SIGINT (Ctrl-C), SIGTERM, SIGHUP (ABORTED). run.json says the same as "
    "its 'verdict' and 'exit_code'.")
REPORT_EXIT_HELP = (
    f"exit status: 0 PASS; {EXIT_NOT_PASS} not PASS (FAIL, INCOMPLETE, REFUSED or "
    f"ABORTED: summary.json's 'verdict' says which); {EXIT_USAGE} bad input (no "
    f"recordings, a bad plan or folder), no report written; {EXIT_INTERNAL} an error no "
    "check foresaw.")

__all__ = ["EXIT", "EXIT_NOT_PASS", "EXIT_USAGE", "REPORT_EXIT_HELP", "RUN_EXIT_HELP"]
