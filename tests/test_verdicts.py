"""No false PASS: a run an interlock, a failure, the operator or a signal stopped is never
PASS, in the run result, run.json, the recordings, the report, summary.json and the
exit codes; and the verdict rules themselves."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import pytest

import recordings
from analysis.report import write_report
from analysis.verdict import Judgement, Verdict, combine, knock_verdict
from bench.plan import load_plan
from bench.run import run
from drivers.config import FaultConfig, load_rig_config
from tests.cli_helpers import cli_in_process
from tests.cli_process import cli_run
from tests.rig_helpers import rig_config as sim_rig


def two_cases(reps: int = 2):
    plan = load_plan()
    return replace(plan, cases=tuple(replace(c, repetitions=reps) for c in plan.cases[:2]))


@pytest.fixture(scope="module")
def tripped(tmp_path_factory):
    """The issue's scenario: an open wire on p2v_bar 1 s into each case (the rig's clock
    restarts per case), so the first case's second knock trips."""
    out = tmp_path_factory.mktemp("tripped")
    r = run(two_cases(), sim_rig([FaultConfig("open_wire", start_s=1.0, channel="p2v_bar")]),
            out, rrd=False)
    return r


def test_a_tripped_run_is_incomplete_everywhere(tripped):
    r = tripped
    assert r.outcome == "interlock" and r.exit_code == 3
    assert r.verdict.verdict is Verdict.INCOMPLETE and not r.verdict.passed
    assert r.verdict.done == 1 and r.verdict.planned == 4
    assert "interlock sensor_fault on p2v_bar" in r.verdict.cause
    assert r.verdict.line().startswith("INCOMPLETE: 1/4 knocks; interlock sensor_fault")
    assert r.cases["V105_q10"].verdict is Verdict.INCOMPLETE
    assert r.cases["V250_q10"].verdict is Verdict.INCOMPLETE and r.cases["V250_q10"].done == 0
    rec = json.loads((r.out_dir / "run.json").read_text())
    assert rec["verdict"]["verdict"] == "INCOMPLETE" and rec["exit_code"] == 3
    assert rec["end"]["status"] == "interlock"
    # the tripped recording says it ended early; the complete one says complete
    ends = [recordings.open(p).metadata["prvbench.end"] for p in r.recordings]
    assert [e["status"] for e in ends] == ["complete", "interlock"]
    assert ends[1]["trip"]["channel"] == "p2v_bar"


def test_a_tripped_runs_report_is_not_pass(tripped):
    s = json.loads((tripped.report.parent / "summary.json").read_text())
    assert s["verdict"] == "INCOMPLETE" and s["overall_pass"] is False
    assert s["knocks_done"] == 1 and s["knocks_planned"] == 4
    by_name = {r["path"].rsplit("/", 1)[-1]: r for r in s["recordings"]}
    assert by_name["fig4_V105_q10_r1.mcap"]["verdict"] == "PASS"
    assert by_name["fig4_V105_q10_r2.mcap"]["verdict"] == "INCOMPLETE"
    assert by_name["fig4_V105_q10_r2.mcap"]["ended"] == "interlock"
    assert any("ended early: interlock sensor_fault" in p["problem"] for p in s["problems"])
    page = tripped.report.read_text()
    assert "<title>prvbench report: INCOMPLETE</title>" in page
    assert "INCOMPLETE: 1/4 knocks; interlock sensor_fault on p2v_bar" in page
    assert "PASS means every planned knock ran to completion" in page
    assert "Problems</h2><ul class=\"problems\"><li>none" not in page


def test_a_report_of_the_recordings_alone_still_knows_the_plan(tmp_path, tripped):
    """No plan and no run.json given: the recordings' own metadata says 4 were planned."""
    index = write_report(tripped.recordings, tmp_path / "rep")
    s = json.loads((index.parent / "summary.json").read_text())
    assert s["verdict"] == "INCOMPLETE" and s["knocks_planned"] == 4


def test_cli_report_exits_1_and_prints_the_verdict_and_each_problem(tmp_path, tripped):
    r = cli_run("report", str(tripped.out_dir),
                "-o", str(tmp_path / "cli"), capture_output=True, text=True,
                timeout=300)
    assert r.returncode == 1, r.stderr
    assert "verdict: INCOMPLETE: 1/4 knocks; interlock sensor_fault on p2v_bar" in r.stdout
    assert "problem: fig4_V105_q10_r2.mcap: ended early: interlock sensor_fault" in r.stdout


def test_cli_run_ends_with_the_verdict_line(tmp_path):
    rig = tmp_path / "rig.toml"
    text = Path(load_rig_config("sim").origin).read_text().replace(
        "faults = []", 'faults = [{kind = "open_wire", start_s = 1.0, channel = "p2v_bar"}]')
    rig.write_text(text.replace('speed = "realtime"', 'speed = "max"'))
    r = cli_run("run", "--rig", str(rig),
                "--out", str(tmp_path / "out"), "--no-report",
                capture_output=True, text=True, timeout=300)
    assert r.returncode == 3, r.stdout + r.stderr
    # the verdict is the last line, whole (never broken at the console's width)
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith("verdict: INCOMPLETE: 1/12 knocks; interlock sensor_fault on "
                           "p2v_bar") and last.endswith("what the transducer and range can "
                                                        "read"), last
    # a log (not a terminal) gets one line per phase change, none skipped by the
    # terminal's redraw throttle, and no carriage returns or blanking runs of spaces
    assert "\r" not in r.stdout and not any(ln.startswith(" ") for ln in r.stdout.splitlines())
    phases = [ln.split("|")[1].strip() for ln in r.stdout.splitlines()
              if ln.startswith("case 1/4 V105_q10 knock 1/3 |")]
    # (bring-up: the pump's feedback read before pump on)
    assert phases == ["bring-up", "wait-steady", "armed", "knock", "capture", "release"], \
        phases
    # the oil as the bench last read it, once it has a reading (the gateway's first
    # GW_Aux frame comes within 0.1 s)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("case 1/4 V105_q10 knock")]
    # (from the line after wait-steady's first: the oil is read there)
    assert all(re.search(r"\| oil 4\d\.\d C \| load", ln) for ln in lines[2:]), lines


def test_a_failed_tolerance_is_fail_with_exit_1(tmp_path):
    plan = two_cases(1)
    plan = replace(plan, tolerances={**plan.tolerances, "p2v_max_bar": 1e-6})
    r = run(plan, sim_rig(), tmp_path, report=False, rrd=False)
    assert r.outcome == "done" and r.exit_code == 1
    assert r.verdict.verdict is Verdict.FAIL and r.verdict.done == 2
    assert "tolerance failed: p2v_max_bar error" in r.verdict.cause


def test_no_tolerance_at_all_is_not_pass(tmp_path):
    plan = replace(two_cases(1), cases=two_cases(1).cases[:1], tolerances={})
    r = run(plan, sim_rig(), tmp_path, report=False, rrd=False)
    assert r.verdict.verdict is Verdict.FAIL and "no tolerance could be evaluated" in \
        r.verdict.cause


def test_an_operator_abort_is_aborted(tmp_path, monkeypatch):
    from bench import prompts

    monkeypatch.setattr(prompts.sys.stdin, "isatty", lambda: True, raising=False)
    rig = replace(sim_rig(), backend="sim")
    plan = replace(two_cases(1), cases=two_cases(1).cases[:1])
    import bench.run as br

    class No(prompts.Prompter):
        def __init__(self, auto=None):
            super().__init__(None, ask=lambda q: "n")

    monkeypatch.setattr(br, "Prompter", No)
    r = run(plan, rig, tmp_path, report=False, rrd=False)
    assert r.exit_code == 4 and r.verdict.verdict is Verdict.ABORTED
    assert "operator abort" in r.verdict.cause and r.verdict.done == 0


def test_a_fault_that_never_acts_is_warned_and_recorded(tmp_path):
    plan = replace(two_cases(1), cases=two_cases(1).cases[:1])
    r = run(plan, sim_rig([FaultConfig("open_wire", start_s=500.0, channel="p1_bar")]),
            tmp_path, report=False, rrd=False)
    assert r.outcome == "done"
    assert len(r.warnings) == 1 and "open_wire on p1_bar at start_s = 500 s never acted" in \
        r.warnings[0]
    ev = [e for e in recordings.open(r.recordings[-1]).events if e.kind == "fault_not_fired"]
    assert ev and "never acted" in ev[0].message
    assert json.loads((tmp_path / "run.json").read_text())["warnings"] == r.warnings


# -- the rules -------------------------------------------------------------------------
OK_CHECK = {"p2v_max_bar": {"error": 0.1, "tolerance": 5.0, "passed": True}}


def test_knock_verdict_rules():
    done = {"status": "complete"}
    assert knock_verdict(done, [], OK_CHECK).verdict is Verdict.PASS
    assert knock_verdict(None, [], OK_CHECK).verdict is Verdict.INCOMPLETE
    assert knock_verdict({"status": "interlock", "cause": "x"}, [], OK_CHECK).verdict is \
        Verdict.INCOMPLETE
    assert knock_verdict({"status": "aborted"}, [], OK_CHECK).verdict is Verdict.ABORTED
    assert knock_verdict(done, ["no twin"], OK_CHECK).verdict is Verdict.FAIL
    assert knock_verdict(done, [], {"a": {"passed": None}}).verdict is Verdict.FAIL
    bad = {"p2v_max_bar": {"error": 6.0, "tolerance": 5.0, "passed": False}}
    j = knock_verdict(done, [], bad)
    assert j.verdict is Verdict.FAIL and "p2v_max_bar error 6 exceeds 5 bar" in j.cause
    # a feature's line says what was measured and what the twin predicted
    bad = {"settled_s": {"measured": 0.02036, "twin": 0.03401, "error": -0.01365,
                         "tolerance": 0.01, "passed": False},
           "rmse_p2v_bar": {"value": 3.5, "tolerance": 3.0, "passed": False}}
    j = knock_verdict(done, [], bad)
    assert j.cause == ("tolerance failed: settled_s error -0.01365 exceeds 0.01 s "
                       "(measured 0.02036, twin 0.03401); rmse_p2v_bar 3.5 exceeds 3 bar")


def test_worse_verdicts_win_and_missing_knocks_are_incomplete():
    p, f = Judgement(Verdict.PASS, "", 1), Judgement(Verdict.FAIL, "tol", 1)
    assert combine("c", [("r1", p), ("r2", p)], 2).verdict is Verdict.PASS
    assert combine("c", [("r1", p), ("r2", f)], 2).verdict is Verdict.FAIL
    j = combine("c", [("r1", p)], 2)
    assert j.verdict is Verdict.INCOMPLETE and "1 of 2 planned knocks of c did not run" in \
        j.cause
    a = Judgement(Verdict.ABORTED, "stopped by SIGTERM")
    j = combine("c", [("r1", p), ("r2", f)], 3, end=a)
    assert j.verdict is Verdict.ABORTED and j.cause == "stopped by SIGTERM"


# -- a defect mid-run ------------------------------------------------------------------
def test_a_defect_mid_run_is_a_safe_incomplete_run_with_its_record_never_a_fail(
        tmp_path, monkeypatch):
    """An exception no check foresaw (a defect, a library's surprise) in the second knock:
    before, it escaped as a traceback with exit 1 (a FAIL's code) and no run.json."""
    from bench.live_twin import LiveTwin

    feed, calls = LiveTwin.feed, []

    def failing_feed(self, first_index, values):
        calls.append(first_index)
        if len(calls) == 90:         # into the second of three knocks (~63 chunks each)
            raise RuntimeError("boom in the twin's feed")
        feed(self, first_index, values)
    monkeypatch.setattr(LiveTwin, "feed", failing_feed)
    from tests.plan_helpers import first_case

    r = run(first_case(repetitions=3), sim_rig(), tmp_path, report=False, rrd=False,
            catalogue=False)
    assert (r.outcome, r.exit_code) == ("error", 70)
    assert r.verdict.verdict is Verdict.INCOMPLETE
    log = tmp_path / "error.txt"
    assert r.verdict.cause == (f"internal error in case V105_q10: RuntimeError: boom in the "
                               f"twin's feed (a defect, not the valve: traceback in {log})")
    assert "Traceback" in log.read_text() and "failing_feed" in log.read_text()
    record = json.loads((tmp_path / "run.json").read_text())
    assert record["exit_code"] == 70 and record["end"]["status"] == "failed"
    assert record["verdict"]["verdict"] == "INCOMPLETE"
    # the knock the defect cut is closed, says how it ended, and went safe
    with recordings.open(r.recordings[-1]) as rec:
        assert rec.metadata["prvbench.end"]["status"] == "failed"
        assert any(e.kind == "safe_state" for e in rec.events)
    assert 1 <= r.verdict.done < 3


def test_the_cli_exits_70_with_the_traceback_for_a_defect(tmp_path, monkeypatch):
    import analysis.report

    def broken(*a, **k):
        raise KeyError("a defect")
    monkeypatch.setattr(analysis.report, "write_report", broken)
    from tests.recording_helpers import write_synthetic

    (tmp_path / "recs").mkdir()
    write_synthetic(tmp_path / "recs" / "one.mcap")
    r = cli_in_process("report", tmp_path / "recs", "-o", tmp_path / "rep")
    assert r.returncode == 70
    assert "Traceback" in r.stderr and "KeyError: 'a defect'" in r.stderr
    assert r.stderr.strip().splitlines()[-1] == (
        "prvbench: internal error (a defect in prvbench, not in your input): please report "
        "it with the traceback above; exit 70")


def test_a_fault_that_acts_unseen_is_warned_and_recorded(tmp_path):
    """A drift still inside the DAQ-vs-CAN tolerance when the case ends: nothing could
    see it, and the run says so, so a test of that interlock never reads its PASS as the
    interlock having caught the fault."""
    from drivers.config import FaultConfig
    from tests.plan_helpers import first_case
    from tests.rig_helpers import rig_config

    r = run(first_case(1), rig_config([FaultConfig("drift", start_s=0.5, channel="p2v_bar",
                                                   magnitude=0.05)]),
            tmp_path, report=False, rrd=False, catalogue=False)
    assert r.outcome == "done"
    [w] = [w for w in r.warnings if "acted and no interlock tripped" in w]
    assert w.startswith("case V105_q10: injected fault drift on p2v_bar from 0.5 s acted")
    with recordings.open(r.recordings[-1]) as rec:
        assert [e.message for e in rec.events if e.kind == "fault_unseen"] == [w]
    from analysis.knock import analyse  # and the report lists it among the events

    assert [e["message"] for e in analyse(r.recordings[-1]).events
            if e["kind"] == "fault_unseen"] == [w]


@pytest.mark.parametrize("kind", sorted(__import__("drivers.fault_kinds").fault_kinds
                                        .FAULT_KINDS))
def test_every_fault_kind_gets_one_verdict_everywhere_and_never_a_silent_pass(
        kind, tmp_path):
    """From the registry, so a new fault kind is covered: the bench's verdict, run.json's
    and the report's agree (for a refused run: tests/test_junit.py), and a PASS only ever
    comes with the run saying the fault did not act or acted unseen."""
    from drivers.config import FaultConfig
    from drivers.fault_kinds import FAULT_KINDS
    from tests.plan_helpers import first_case
    from tests.rig_helpers import rig_config

    f = FaultConfig(kind, start_s=0.5, **({"channel": "p2v_bar"}
                                          if FAULT_KINDS[kind].on_channel else {}))
    r = run(first_case(1), rig_config([f], channel=f"every_{kind}"), tmp_path, rrd=False,
            catalogue=False)
    record = json.loads((tmp_path / "run.json").read_text())
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert r.verdict.verdict.value == record["verdict"]["verdict"] == summary["verdict"], \
        (r.verdict.line(), summary["verdict_cause"])
    if r.verdict.passed:
        assert any(f"injected fault {kind}" in w for w in r.warnings), r.warnings


def test_a_report_of_several_runs_is_held_to_how_each_ended(tmp_path):
    """`report runA runB` read the first folder's run.json only: run B stopped by an
    interlock after its last knock (its recordings complete, its run.json saying so) read
    PASS after run A, INCOMPLETE before it; and a recording missing from B's folder was
    known only as a knock that did not run. Every folder's record counts, in any order."""
    import shutil

    from tests.plan_helpers import first_case

    rig = load_rig_config("sim").with_sim(speed="max")
    a, b = tmp_path / "A", tmp_path / "B"
    for out, reps, serial in ((a, 1, "A-1"), (b, 2, "B-1")):
        r = run(first_case(reps), rig, out, report=False, rrd=False, catalogue=False,
                valve=(serial, ""))
        assert r.verdict.verdict is Verdict.PASS, r.verdict.line()

    def report(*folders) -> dict:
        dest = tmp_path / f"rep{len(list(tmp_path.glob('rep*')))}"
        write_report(list(folders), dest)
        return json.loads((dest / "summary.json").read_text())

    assert report(a, b)["verdict"] == "PASS"                 # both runs as they ended
    intact = tmp_path / "B_intact"
    shutil.copytree(b, intact)
    record = json.loads((b / "run.json").read_text())
    record["end"] = {"status": "interlock",
                     "cause": "interlock over_pressure on p1_bar after the last knock"}
    (b / "run.json").write_text(json.dumps(record))
    for order in ((a, b), (b, a)):
        s = report(*order)
        assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("INCOMPLETE", 3, 3)
        assert s["verdict_cause"] == f"run {b}: interlock over_pressure on p1_bar after " \
                                     "the last knock", s["verdict_cause"]
    # its files given as a shell glob gives them (`report B/*`, `report B/*.mcap`), or
    # one of them: the run.json beside them is theirs (its run_uid) and says the same
    for files in (sorted(b.iterdir()), sorted(b.glob("*.mcap")), sorted(b.glob("*.mcap"))[:1]):
        s = report(*files)
        assert s["verdict"] == "INCOMPLETE" and s["verdict_cause"] == \
            "interlock over_pressure on p1_bar after the last knock", (files, s)
    assert report(*a.glob("*.mcap"))["verdict"] == "PASS"
    (intact / "fig4_V105_q10_r2.mcap").unlink()
    s = report(a, intact)
    assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("INCOMPLETE", 2, 3)
    assert "r2: the recording is missing: run.json lists fig4_V105_q10_r2.mcap" in \
        s["verdict_cause"], s["verdict_cause"]


def test_each_runs_knocks_are_judged_against_their_own_runs_plan(tmp_path):
    """Without --plan, the first folder's run.json lent its tolerances to every run: a
    knock its own plan failed (p2V peak within 0.01 bar) read PASS after a run of a
    looser plan, with a warning that blamed a plan nobody gave. Each knock is judged
    against its own run's plan, in any order, and the page says the plans differ."""
    from bench.plan import parse_plan
    from prvbench.files import read_toml
    from tests.plan_helpers import one_case_plan

    rig = load_rig_config("sim").with_sim(speed="max")
    outs = {}
    for name, p2v in (("loose", "5.0"), ("tight", "0.01")):
        f = tmp_path / f"{name}.toml"
        f.write_text(one_case_plan(1, name, name).replace("p2v_max_bar = 5.0",
                                                          f"p2v_max_bar = {p2v}"))
        outs[name] = tmp_path / name
        run(parse_plan(read_toml(f, ValueError, "plan"), str(f)), rig, outs[name],
            report=False, rrd=False, catalogue=False)
    for order in (("loose", "tight"), ("tight", "loose")):
        dest = tmp_path / f"rep_{order[0]}"
        write_report([outs[n] for n in order], dest)
        s = json.loads((dest / "summary.json").read_text())
        assert s["verdict"] == "FAIL" and "exceeds 0.01 bar" in s["verdict_cause"], s
        assert s["tolerances_changed"] == []
        assert s["tolerances_note"].startswith("each knock judged against its own run's "
                                               "plan, and the runs' plans differ: "
                                               "p2v_max_bar 0.01 / 5 bar"), s
    dest = tmp_path / "rep_loose_alone"
    write_report([outs["loose"]], dest)
    s = json.loads((dest / "summary.json").read_text())
    assert s["verdict"] == "PASS" and s["tolerances_note"] == "", s["verdict_cause"]


KILLED_AFTER_LAST_KNOCK = """
import os, signal, sys
from dataclasses import replace
import bench.run
from bench.plan import load_plan
from tests.rig_helpers import rig_config

def killed(*args, **kwargs):   # after the last knock, before the verdict and run.json
    os.kill(os.getpid(), signal.SIGKILL)

bench.run._judge = killed
plan = load_plan()
plan = replace(plan, cases=tuple(replace(c, repetitions=1) for c in plan.cases[:2]))
bench.run.run(plan, rig_config(), sys.argv[1], report=False, rrd=False, catalogue=False,
              yes=True)
"""


def test_a_run_killed_after_its_last_knock_is_never_pass(tmp_path):
    """Killed (or without power) once its last recording is whole, but before its end:
    its stop never confirmed safe. Its folder read PASS (run.json was written only at the
    end); the record written at its start says the run never ended, the report and the
    catalogue say INCOMPLETE, and the knocks of the cases before the last are listed."""
    import subprocess
    import sys

    from analysis.catalogue import Catalogue
    from analysis.run_record import NOT_ENDED

    out = tmp_path / "killed"
    p = subprocess.run([sys.executable, "-c", KILLED_AFTER_LAST_KNOCK, str(out)],
                       capture_output=True, text=True, timeout=300,
                       cwd=Path(__file__).resolve().parents[1])
    assert p.returncode == -9, p.stderr
    assert len(list(out.glob("*.mcap"))) == 2
    record = json.loads((out / "run.json").read_text())
    assert record["outcome"] == "running" and record["end"] is None
    assert "verdict" not in record
    assert [k["case_id"] for k in record["knocks"]] == ["V105_q10"]   # case 1's, kept
    assert record["planned"] == {"V105_q10": 1, "V250_q10": 1}
    s = json.loads((write_report(out, tmp_path / "rep").parent / "summary.json").read_text())
    assert s["verdict"] == "INCOMPLETE" and s["overall_pass"] is False
    assert s["knocks_done"] == 2 and s["knocks_planned"] == 2
    assert NOT_ENDED in s["verdict_cause"]
    assert "how that run ended is not known" in s["verdict_cause"]
    url = f"sqlite:///{tmp_path / 'cat.sqlite'}"
    with Catalogue(url) as cat:
        got = cat.ingest([out])
        assert got.damaged_records == [(str(out / "run.json"), NOT_ENDED)]
        (row,) = cat.runs()
    # listed as a run that never ended, as the run itself leaves its row when killed
    assert row["status"] == "running" and row["verdict"] == "INCOMPLETE"
    assert row["cause"] == "the run did not finish (killed or crashed)"


def test_a_run_whose_record_cannot_be_written_fires_no_knock(tmp_path, monkeypatch):
    """The record a killed run leaves is written before the first knock: a run that
    cannot write it (a full disk) stops there, naming the file, with nothing fired."""
    import errno

    import bench.run
    from prvbench.errors import OutputError

    def full(path):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(bench.run, "written_then_renamed", full)
    out = tmp_path / "full"
    with pytest.raises(OutputError, match=r"run\.json: the run's record cannot be written "
                                          r"\(No space left on device\)"):
        run(two_cases(1), sim_rig(), out, report=False, rrd=False, catalogue=False)
    assert not list(out.glob("*.mcap"))


def test_a_run_whose_record_cannot_be_rewritten_between_cases_stops_there(tmp_path,
                                                                          monkeypatch):
    """After each case the record is rewritten with its knocks (what a killed run
    leaves): a disk that fills there stops the run before the next case's first knock,
    a procedure failure (exit 4) with the first case's knock kept, never PASS."""
    import errno

    import bench.run

    real = bench.run.written_then_renamed
    calls = []

    def full_after_the_first(path):
        calls.append(path)
        if len(calls) == 2:          # the start's record went; the one after case 1 not
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path)

    monkeypatch.setattr(bench.run, "written_then_renamed", full_after_the_first)
    out = tmp_path / "full"
    r = run(two_cases(1), sim_rig(), out, report=False, rrd=False, catalogue=False)
    assert r.outcome == "failed" and r.exit_code == 4 and not r.verdict.passed
    assert "run.json: the run's record cannot be written (No space left on device)" in \
        r.message
    assert [k.case_id for k in r.knocks] == ["V105_q10"]
    assert len(list(out.glob("*.mcap"))) == 1
    record = json.loads((out / "run.json").read_text())    # the end's, written again
    assert record["outcome"] == "failed" and record["verdict"]["verdict"] == "INCOMPLETE"
