"""How a case stops short of its end: a signal or the operator, a procedure that could
not go on, a knock the predictive interlock did not fire. Apart from the loop so the
stop's own checks (bench.safe_stop) raise them without importing the loop."""

from __future__ import annotations


class RunAbortedError(RuntimeError):
    """Stopped by a signal (SIGINT/SIGTERM) or the operator."""

    def __init__(self, reason: str, code: int):
        self.code = code
        super().__init__(reason)


class RunFailedError(RuntimeError):
    """The procedure could not go on (no steady state, no knock, consumer failure)."""


class CaseRefusedError(RuntimeError):
    """The predictive interlock did not fire the knock: the twin's predicted peak plus
    its margin exceeds what the plan says the clamped part or the cylinder can take."""

    def __init__(self, message: str, prediction):
        self.prediction = prediction
        super().__init__(message)


__all__ = ["CaseRefusedError", "RunAbortedError", "RunFailedError"]
