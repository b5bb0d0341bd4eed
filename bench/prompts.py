"""Operator prompts: manual steps on a real rig, answered by the technician, or by
``--yes`` / the simulated rig; every prompt and answer becomes an event."""

from __future__ import annotations

import sys
from collections.abc import Callable


class PromptDeclinedError(RuntimeError):
    """The operator answered no: the run stops safely."""


class Prompter:
    def __init__(self, auto: str | None = None, ask: Callable[[str], str] | None = None):
        self.auto = auto                # answer given without asking, or None
        self.ask = ask or (lambda q: input(q))
        self.log: list[tuple[str, str]] = []

    def confirm(self, text: str, record: Callable[[str, str], None] | None = None) -> None:
        if self.auto is not None:
            answer = self.auto
        else:
            if not sys.stdin or not sys.stdin.isatty():
                raise PromptDeclinedError(f"operator step needs an answer but stdin is not a "
                                     f"terminal: {text!r} (use --yes to confirm it)")
            try:
                answer = self.ask(f"{text} Done? [y/N] ").strip().lower() or "n"
            except EOFError:         # stdin closed before an answer: no one said yes
                raise PromptDeclinedError(f"no answer (stdin closed): {text}") from None
        self.log.append((text, answer))
        if record is not None:
            record(text, answer)
        if not answer.startswith("y"):
            raise PromptDeclinedError(f"operator declined: {text}")
