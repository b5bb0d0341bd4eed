"""The report's verdicts as JUnit XML (``junit.xml``), the format CI servers read
(Jenkins, GitLab, GitHub Actions' test reporters), so automation that runs a plan per
build shows each knock as a test case without parsing prvbench's own files.

Mapping, the same judgement as the report's (never more lenient): a testsuite per case,
a testcase per planned repetition (``r1`` ...) and one for the run itself (how it ended,
what did not run), and for a case of several valves one per valve (its own verdict).
PASS is a passing case; FAIL a ``failure`` with its cause; INCOMPLETE
and ABORTED an ``error``; a REFUSED knock or one that never ran ``skipped`` with why, and
then the run's own testcase an ``error`` (never skipped), so a CI server that counts
failures and errors never reads "all green" for a plan that did not run whole. Data
that are not a measurement of a valve say so in each suite's properties.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from analysis.verdict import Judgement, Verdict
from prvbench.files import written_then_renamed

_ELEMENT = {Verdict.FAIL: "failure", Verdict.INCOMPLETE: "error",
            Verdict.ABORTED: "error", Verdict.REFUSED: "skipped"}
_COUNT = {"failure": "failures", "error": "errors", "skipped": "skipped"}   # attributes


def _case(parent: ET.Element, classname: str, name: str, j: Judgement | None,
          missing: str = "", never_skipped: bool = False) -> str:
    """One testcase; returns its outcome (pass, failure, error, skipped).
    ``never_skipped``: anything but PASS is a failure or an error (the run's own case: a
    CI server that counts only failures and errors must not see a refused run green)."""
    tc = ET.SubElement(parent, "testcase", classname=classname, name=name, time="0")
    if j is None:
        ET.SubElement(tc, "skipped", message=missing)
        return "skipped"
    if j.passed:
        return "pass"
    kind = _ELEMENT[j.verdict]
    if never_skipped and kind == "skipped":
        kind = "error"
    el = ET.SubElement(tc, kind, message=f"{j.verdict.value}: {j.cause}"[:2000],
                       type=j.verdict.value)
    el.text = j.line()
    return kind


def write_junit(path: Path, plan_name: str, knocks: list, judgements: list[Judgement],
                planned: dict[str, int], cases: dict[str, Judgement], run: Judgement,
                measures_a_valve: bool, data: str,
                valves: dict[str, dict[str, Judgement]] | None = None) -> Path:
    """``knocks``: analysed recordings (case_id, repetition) with their ``judgements``
    (in order); ``planned``: case -> repetitions; ``cases``, ``run``: the report's;
    ``valves``: case -> {valve: its verdict} for a case of several valves (a testcase
    ``valve SERIAL`` each, never skipped: which valve failed or is short of a knock)."""
    pairs = sorted(((k, j) for k, j in zip(knocks, judgements, strict=True)),
                   key=lambda kj: (kj[0].case_id, kj[0].run_uid, kj[0].repetition))
    several_runs = len({k.run_uid for k in knocks}) > 1
    root = ET.Element("testsuites", name=f"prvbench {plan_name}")
    totals = {"tests": 0, "failures": 0, "errors": 0, "skipped": 0}
    suites = list(dict.fromkeys([*planned, *(k.case_id for k in knocks)]))
    for cid in suites:
        label = cid or "unreadable"            # recordings that could not be read
        suite = ET.SubElement(root, "testsuite", name=f"{plan_name}.{label}")
        props = ET.SubElement(suite, "properties")
        cv = cases.get(cid)
        for key, value in (("verdict", cv.line() if cv else ""), ("data", data),
                           ("measures_a_valve", str(measures_a_valve).lower())):
            ET.SubElement(props, "property", name=key, value=value)
        counts = {"tests": 0, "failures": 0, "errors": 0, "skipped": 0}
        mine = [(k, j) for k, j in pairs if k.case_id == cid]
        outcomes = [_case(suite, f"prvbench.{plan_name}.{label}",
                          (f"r{k.repetition}" if cid else Path(k.path).name)
                          + (f" (run {k.run_uid})" if several_runs else ""), j)
                    for k, j in mine]
        why = ("refused: " + cv.cause) if cv is not None and cv.verdict is \
            Verdict.REFUSED else "a planned knock that did not run"
        for i in range(max(0, planned.get(cid, 0) - len(mine))):
            outcomes.append(_case(suite, f"prvbench.{plan_name}.{label}",
                                  f"not run {i + 1}", None, why))
        outcomes += [_case(suite, f"prvbench.{plan_name}.{label}", f"valve {serial}", j,
                           never_skipped=True)
                     for serial, j in (valves or {}).get(cid, {}).items()]
        for outcome in outcomes:
            counts["tests"] += 1
            if outcome in _COUNT:
                counts[_COUNT[outcome]] += 1
        for k, v in counts.items():
            suite.set(k, str(v))
            totals[k] += v
    suite = ET.SubElement(root, "testsuite", name=f"{plan_name}.run")
    outcome = _case(suite, f"prvbench.{plan_name}", "run", run, never_skipped=True)
    for k in totals:
        n = 1 if k in ("tests", _COUNT.get(outcome)) else 0
        suite.set(k, str(n))
        totals[k] += n
    for k, v in totals.items():
        root.set(k, str(v))
    ET.indent(root)
    with written_then_renamed(path) as part:    # never half a file a CI server reads
        ET.ElementTree(root).write(part, encoding="utf-8", xml_declaration=True)
    return path


__all__ = ["write_junit"]
