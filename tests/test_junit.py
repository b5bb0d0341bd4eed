"""The report's junit.xml, read back by junitparser (a JUnit consumer, as a CI server
reads it): each knock a test case judged as the report judges it, a planned knock that
did not run a skipped case, and the run its own case, so CI never shows a partial run
as all green."""

from __future__ import annotations

import json

import junitparser

from analysis.report import write_report
from bench.run import run
from drivers.config import FaultConfig
from tests.plan_helpers import first_case
from tests.rig_helpers import rig_config


def cases(path) -> dict[str, tuple[str, str]]:
    """'suite/case' -> (outcome, message) as the consumer reads them."""
    out = {}
    for suite in junitparser.JUnitXml.fromfile(str(path)):
        for case in suite:
            res = case.result
            kind = type(res[0]).__name__.lower() if res else "passed"
            out[f"{suite.name}/{case.name}"] = (kind, res[0].message if res else "")
    return out


def test_a_complete_run_is_a_passing_case_per_knock_and_one_for_the_run(tmp_path):
    r = run(first_case(2), rig_config(), tmp_path / "out", rrd=False, catalogue=False)
    assert r.verdict.passed
    xml = junitparser.JUnitXml.fromfile(str(tmp_path / "out" / "report" / "junit.xml"))
    assert (xml.tests, xml.failures, xml.errors, xml.skipped) == (3, 0, 0, 0)
    assert cases(tmp_path / "out" / "report" / "junit.xml") == {
        "fig4.V105_q10/r1": ("passed", ""), "fig4.V105_q10/r2": ("passed", ""),
        "fig4.run/run": ("passed", "")}
    suite = next(iter(xml))
    props = {p.name: p.value for p in suite.properties()}
    assert props["verdict"] == "PASS: 2/2 knocks" and props["measures_a_valve"] == "false"


def test_a_tripped_run_is_errors_and_skips_never_green(tmp_path):
    r = run(first_case(3), rig_config([FaultConfig("can_silence", start_s=0.3)]),
            tmp_path / "out", rrd=False, catalogue=False)
    assert r.outcome == "interlock"
    got = cases(tmp_path / "out" / "report" / "junit.xml")
    kinds = {k: v[0] for k, v in got.items()}
    assert kinds["fig4.run/run"] == "error"
    assert "INCOMPLETE" in got["fig4.run/run"][1] and "heartbeat" in got["fig4.run/run"][1]
    cut = [k for k, v in kinds.items() if k.startswith("fig4.V105_q10/r") and v == "error"]
    assert len(cut) == 1, got                     # the knock the trip cut
    skipped = [k for k, v in kinds.items() if v == "skipped"]
    assert skipped and all("/not run" in k for k in skipped), got
    assert got[skipped[0]][1] == "a planned knock that did not run"
    assert "passed" not in {v for k, v in kinds.items() if k.endswith("/run")}


def test_a_failed_tolerance_is_a_failure_with_its_cause(tmp_path):
    r = run(first_case(1), rig_config(), tmp_path / "out", report=False, rrd=False,
            catalogue=False)
    write_report(r.recordings, tmp_path / "rep", tolerances={"p2v_max_bar": 1e-6})
    got = cases(tmp_path / "rep" / "junit.xml")      # named after the recordings' plan
    assert got["fig4.V105_q10/r1"][0] == "failure", got
    assert "p2v_max_bar error" in got["fig4.V105_q10/r1"][1]
    assert got["fig4.run/run"][0] == "failure"


def test_a_refused_case_is_skipped_with_the_refusal(tmp_path):
    from tests.test_predictive import plan_with_limit

    plan = plan_with_limit(52.0)                  # V105 refused, V700 runs
    r = run(plan, rig_config(), tmp_path / "out", rrd=False, catalogue=False)
    assert r.outcome == "refused"
    got = cases(tmp_path / "out" / "report" / "junit.xml")
    refused = [v for k, v in got.items() if k.startswith("fig4.V105_q10/")]
    assert refused and all(kind == "skipped" and msg.startswith("REFUSED: ") and
                           "knock refused: predicted p2V,max" in msg
                           for kind, msg in refused), got
    assert got["fig4.V700_q10/r1"][0] == "passed"
    # the run: REFUSED as the bench said (not "did not run"), an error: never green
    assert got["fig4.run/run"][0] == "error"
    xml = junitparser.JUnitXml.fromfile(str(tmp_path / "out" / "report" / "junit.xml"))
    assert xml.errors + xml.failures >= 1
    assert got["fig4.run/run"][1].startswith("REFUSED: case V105_q10: ")
    summary = json.loads((tmp_path / "out" / "report" / "summary.json").read_text())
    assert summary["verdict"] == "REFUSED" == r.verdict.verdict.value
    assert summary["cases"]["V105_q10"]["verdict"] == "REFUSED"
