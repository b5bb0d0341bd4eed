"""Verdicts: the one definition of PASS for a knock, a case and a run.

PASS means every planned knock ran to completion and every measured-vs-twin tolerance
of the plan that applies to it was evaluated and met. Anything else is not PASS:

| verdict    | when                                                                     |
| ABORTED    | stopped by a signal (SIGINT, SIGTERM, SIGHUP) or by the operator           |
| INCOMPLETE | stopped by an interlock or a procedure failure, a recording that ended     |
|            | early or cannot be read, or fewer knocks than planned                      |
| REFUSED    | the predictive interlock did not fire a knock: the twin's predicted peak   |
|            | plus its margin exceeded what the clamped part or the cylinder can take    |
| FAIL       | every planned knock ran, but a tolerance failed, could not be evaluated,   |
|            | or the analysis found a problem (no knock, no twin)                        |
| PASS       | none of the above                                                          |

A worse verdict always wins when knocks are combined into a case and cases into a run.
Each verdict carries its cause in words (the interlock's kind and channel, the signal,
the failed tolerance), so a technician never has to guess why a run is not PASS.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import StrEnum

from analysis.feature_specs import tolerance_unit


class Verdict(StrEnum):
    PASS = "PASS"
    FAIL = "FAIL"
    REFUSED = "REFUSED"        # the predictive interlock did not fire the knock
    INCOMPLETE = "INCOMPLETE"
    ABORTED = "ABORTED"

    @property
    def rank(self) -> int:
        return list(Verdict).index(self)


MEANING = ("PASS means every planned knock ran to completion and met every measured-vs-"
           "twin tolerance of the plan, its error plus the measurement's uncertainty "
           "inside it; a run stopped early (interlock, procedure failure, "
           "operator or signal) is never PASS. The paper's values are shown for reference, "
           "not as a pass criterion.")

# how a recording or a run ended (metadata prvbench.end "status") -> verdict
END_VERDICT = {"complete": None, "interlock": Verdict.INCOMPLETE,
               "failed": Verdict.INCOMPLETE, "aborted": Verdict.ABORTED,
               "refused": Verdict.REFUSED}


@dataclass(frozen=True)
class Judgement:
    verdict: Verdict
    cause: str = ""
    done: int = 0          # knocks that ran to completion
    planned: int = 0

    @property
    def passed(self) -> bool:
        return self.verdict is Verdict.PASS

    def line(self) -> str:
        """``PASS: 12/12 knocks`` or ``INCOMPLETE: 2/12 knocks: interlock ...``."""
        count = f"{self.done}/{self.planned} knocks" if self.planned else f"{self.done} knocks"
        return f"{self.verdict.value}: {count}" + (f"; {self.cause}" if self.cause else "")

    def as_dict(self) -> dict:
        d = asdict(self)
        d["verdict"] = self.verdict.value
        return d


def tolerance_failures(checks: dict[str, dict]) -> list[str]:
    """One line per failed check, in the unit its name ends with: for a feature, what
    was measured and what the twin predicted, so a technician sees how far off it was
    without opening the report (``settled_s error -0.01365 exceeds 0.01 s (measured
    0.02036, twin 0.03401)``); for an rmse, its value."""
    out = []
    for name, c in checks.items():
        if c.get("passed") is False:
            unit = tolerance_unit(name)
            err = c.get("error", c.get("value"))
            u = c.get("u95") or 0.0
            guard = f" + uncertainty {_num(u)}" if u and abs(err) <= c["tolerance"] else ""
            line = (f"{name} {'error ' if 'error' in c else ''}{_num(err)}{guard} exceeds "
                    f"{_num(c.get('tolerance'))} {unit}")
            if "measured" in c and "twin" in c:
                line += f" (measured {_num(c['measured'])}, twin {_num(c['twin'])})"
            out.append(line)
    return out


def _num(v) -> str:
    return "nan" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.4g}"


# the problem of a recording the reader refused, in part or whole (analysis.knock): its
# knock is INCOMPLETE and records nothing (analysis.catalogue)
UNREADABLE = "cannot read the recording"


def knock_verdict(end: dict | None, problems: list[str], checks: dict[str, dict]) -> Judgement:
    """One recording's knock: how the recording ended, what analysis found, the checks.
    A recording that cannot be read is INCOMPLETE wherever the reader refused it: at
    its opening (no end record read) or in its samples after an end record that said
    complete (a channel's samples recorded twice with other values was a FAIL)."""
    end = end or {}
    status = end.get("status")
    if status is None:
        return Judgement(Verdict.INCOMPLETE, problems[0] if problems else
                         "the recording has no end record (it did not finish, or it "
                         "predates verdicts)")
    bad_end = END_VERDICT.get(status, Verdict.INCOMPLETE)
    if bad_end is not None:
        why = end.get("cause") or status
        if end.get("knock_complete") is True:     # the stop after its knock went wrong
            return Judgement(bad_end, f"recording ended after its knock: {why}", 1)
        return Judgement(bad_end, f"recording ended early: {why}")
    if unreadable := [p for p in problems if p.startswith(UNREADABLE)]:
        return Judgement(Verdict.INCOMPLETE, unreadable[0], 1)
    if problems:
        return Judgement(Verdict.FAIL, problems[0], 1)
    evaluated = [c for c in checks.values() if c.get("passed") is not None]
    if not evaluated:
        return Judgement(Verdict.FAIL, "no tolerance could be evaluated", 1)
    failed = tolerance_failures(checks)
    # a tolerance of the plan that could not be evaluated is not met (one side of a
    # feature absent, an rmse over no samples): a PASS on the others would hide it
    unevaluated = not_evaluated(checks)
    if failed:
        return Judgement(Verdict.FAIL, "tolerance failed: " + "; ".join(failed) + (
            "; not evaluated: " + "; ".join(unevaluated) if unevaluated else ""), 1)
    if unevaluated:
        return Judgement(Verdict.FAIL, "tolerance not evaluated: " + "; ".join(unevaluated),
                         1)
    return Judgement(Verdict.PASS, "", 1)


def not_evaluated(checks: dict[str, dict]) -> list[str]:
    """One line per check with a tolerance whose value could not be computed, saying which
    side is missing (``t_x_zero_s (measured nan, twin 0.009591 s)``)."""
    out = []
    for name, c in checks.items():
        if c.get("tolerance") is None or c.get("passed") is not None:
            continue
        if "measured" in c and "twin" in c:
            out.append(f"{name} (measured {_num(c['measured'])}, twin {_num(c['twin'])} "
                       f"{tolerance_unit(name)})")
        else:
            out.append(f"{name} ({_num(c.get('value'))} {tolerance_unit(name)})")
    return out


def combine(label: str, parts: list[tuple[str, Judgement]], planned: int,
            end: Judgement | None = None, accounted: int = 0) -> Judgement:
    """A case (from its knocks) or a run (from its cases). The worst verdict wins; its
    first cause is kept, in this order: how the run itself ended (``end``, which applies
    even when no recording carries it), the parts, then knocks that never ran (less
    ``accounted``: those a part already explains, e.g. a refused case's)."""
    done = sum(j.done for _, j in parts)
    found: list[tuple[str, Verdict]] = []
    if end is not None and not end.passed:
        found.append((end.cause, end.verdict))
    found += [(f"{name}: {j.cause}" if name else j.cause, j.verdict)
              for name, j in parts if not j.passed]
    if done + accounted < planned:
        found.append((f"{planned - done - accounted} of {planned} planned knocks of {label} "
                       "did not run",
                      Verdict.INCOMPLETE))
    if not found:
        return Judgement(Verdict.PASS, "", done, planned)
    v = max((verdict for _, verdict in found), key=lambda x: x.rank)
    return Judgement(v, next(c for c, vv in found if vv is v), done, planned)


def run_end(status: str, cause: str = "") -> Judgement | None:
    """How a whole run ended (bench.run's outcome) as a judgement, or None if complete."""
    v = END_VERDICT.get(status, Verdict.INCOMPLETE)
    return None if v is None else Judgement(v, cause or status)


__all__ = ["END_VERDICT", "MEANING", "Judgement", "Verdict", "combine", "copies_of", "judge",
           "knock_judgements", "knock_verdict", "not_evaluated", "run_end",
           "tolerance_failures"]


def copies_of(knocks: list) -> list:
    """For each knock, the original recording of the same knock (same run, case and
    repetition: a copied file) if this one is a copy, else None: one knock is one knock,
    however many files. The original is the oldest file (a copy is written later), the
    first in order among equals."""
    import os

    def age(k) -> float:
        try:
            return os.stat(k.path).st_mtime
        except (OSError, TypeError, ValueError):
            return float("inf")

    first: dict[tuple, object] = {}
    for k in sorted((k for k in knocks if k.case_id), key=age):   # stable: order kept
        first.setdefault((getattr(k, "run_uid", ""), k.case_id, k.repetition), k)
    out = []
    for k in knocks:
        orig = first.get((getattr(k, "run_uid", ""), k.case_id, k.repetition), k) \
            if k.case_id else k
        out.append(None if orig is k else orig)
    return out


def knock_judgements(knocks: list, copies: list | None = None) -> list[Judgement]:
    """Each knock's judgement, in order; a copy (:func:`copies_of`, computed here unless
    given) counts for nothing and is a FAIL naming the first, so it can never stand in
    for a knock that did not run."""
    from pathlib import Path

    copies = copies_of(knocks) if copies is None else copies
    return [k.judgement if orig is None else Judgement(
        Verdict.FAIL, f"{Path(k.path).name} is the same knock as {Path(orig.path).name} "
                      "(a copy): counted once", 0)
        for k, orig in zip(knocks, copies, strict=True)]


def judge(knocks: list, planned: dict[str, int] | None = None,
          end: Judgement | None = None, refused: dict[str, str] | None = None,
          judgements: list[Judgement] | None = None
          ) -> tuple[Judgement, dict[str, Judgement]]:
    """(run, {case id: case}) from analysed knocks (anything with ``case_id``,
    ``repetition`` and ``judgement``). ``planned`` maps case id to repetitions (None:
    what is present); ``end`` is how the run itself ended; ``refused`` maps the cases the
    predictive interlock refused to its cause; ``judgements``: the knocks' own, from
    :func:`knock_judgements`, when the caller has them already."""
    refused = refused or {}
    by_case: dict[str, list] = {}
    for k in knocks:
        by_case.setdefault(k.case_id, []).append(k)
    judgements = knock_judgements(knocks) if judgements is None else judgements
    judged = {id(k): j for k, j in zip(knocks, judgements, strict=True)}
    plan = dict(planned or {})
    for cid, ks in by_case.items():
        # a recording that could not be read (no case) is not a planned knock of its own:
        # its verdict counts, and its knock is missing from the case it was
        plan.setdefault(cid, len(ks) if cid else 0)
    cases = {}
    for cid, reps in plan.items():
        # a recording that could not be read has no case: its cause names the file
        parts = [(f"r{k.repetition}" if cid else "", judged[id(k)])
                 for k in sorted(by_case.get(cid, []), key=lambda k: k.repetition)]
        done = sum(j.done for _, j in parts)
        if cid in refused:       # its knocks were not fired, and that is its verdict
            cases[cid] = combine(f"case {cid}", parts, reps,
                                 Judgement(Verdict.REFUSED, refused[cid]), reps - done)
        else:
            # a recording of a refused knock explains the case's knocks not fired (the
            # bench ends a case at its refusal): REFUSED with its cause, as the run said,
            # not "did not run" (the report of the recordings alone read INCOMPLETE and
            # lost the refusal's cause)
            was_refused = any(j.verdict is Verdict.REFUSED for _, j in parts)
            cases[cid] = combine(f"case {cid}", parts, reps,
                                 accounted=reps - done if was_refused else 0)
    accounted = sum(plan[c] - cases[c].done for c in cases
                    if c in refused or cases[c].verdict is Verdict.REFUSED)
    run = combine("the plan", [(f"case {cid}" if cid else "", j) for cid, j in cases.items()],
                  sum(plan.values()), end, accounted)
    return run, cases
