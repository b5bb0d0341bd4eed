"""The project's error base class (python-can's CanError pattern).

Every mistake a user can make (a bad plan, rig config or parameter file, a damaged
recording, an unwritable output) raises a subclass of :class:`PrvbenchError` whose
message names the file, the key or frame, and the reason. The CLI catches this one
class in one place and prints it without a traceback.
"""

from __future__ import annotations

# the exit of a defect or an error no check foresaw (EX_SOFTWARE): never a verdict's code,
# so no script reads a crash as a FAIL (1)
EXIT_INTERNAL = 70


class PrvbenchError(Exception):
    """Base of every prvbench error a user can cause; ``exit_code`` is the CLI's."""

    exit_code = 2


class OutputError(PrvbenchError):
    """An output file or folder cannot be written (checked before long work starts)."""


class StopSignal(KeyboardInterrupt):
    """A stop signal (SIGINT, SIGTERM, SIGHUP) that cuts short work that was not the
    acquisition (which stops itself safely at the next chunk): raised like Ctrl-C's
    KeyboardInterrupt, so ``finally`` blocks clean up and no ``except Exception`` hides
    it; ``exit_code`` is the signal's (128 + its number)."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message, exit_code)    # both in args: it pickles (a worker's)
        self.exit_code = exit_code

    def __str__(self) -> str:
        return str(self.args[0])


__all__ = ["EXIT_INTERNAL", "OutputError", "PrvbenchError", "StopSignal"]
