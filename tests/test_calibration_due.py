"""A transducer past its calibration's due date makes no PASS: a real rig is refused
before any prompt, and a recording measured with one is FAIL naming the channel. Dates
here are relative to today, so the tests mean the same on any day."""

from __future__ import annotations

import datetime as dt
import json
import re
from pathlib import Path

import pytest

import recordings
from analysis.knock import analyse
from analysis.verdict import Verdict
from bench.run import PreflightError, preflight, run
from drivers.calibration_due import INTERVAL_DAYS, Certificate, traceability_problems
from drivers.config import load_rig_config
from drivers.devices import check_calibrations
from drivers.errors import ConfigError
from tests.plan_helpers import first_case
from tests.recording_helpers import rewrite
from tests.rig_helpers import days, ni_rig

TODAY = dt.date.today()


def test_the_rule_names_each_transducer_and_why():
    on = TODAY
    certs = [Certificate("p1_bar", "bar", "A-1", days(-30)),                  # valid
             Certificate("p2v_bar", "bar", "B-2", days(-100), days(-1)),      # past due
             Certificate("x_mm", "mm", "C-3", days(-INTERVAL_DAYS - 1)),      # a year old
             Certificate("x_rv_mm", "mm", "D-4", ""),                         # no date
             Certificate("q_lpm", "l/min", "E-5", days(3)),                   # not issued yet
             Certificate("knock_line_v", "V", "DO-LOOP", "")]                 # a voltage
    problems = traceability_problems(certs, on)
    assert len(problems) == 4, problems
    past, old, none, future = problems
    assert past.startswith("p2v_bar (B-2): its calibration was due " + days(-1))
    assert "not traceable" in past and "days after" not in past
    assert old.startswith(f"x_mm (C-3): its calibration was due {days(-1)} ({INTERVAL_DAYS} "
                          "days after its certificate's date, none being stated)")
    assert none.startswith("x_rv_mm (D-4): its calibration has no date")
    assert future.startswith(f"q_lpm (E-5): its calibration is dated {days(3)}, after")
    assert traceability_problems(certs[:1] + certs[-1:], on) == []
    # due today is still valid; the day after it is not
    assert traceability_problems([Certificate("p", "bar", "", days(-9), days(0))], on) == []
    assert traceability_problems([Certificate("p", "bar", "", days(-9), days(-1))], on)


def test_bad_certificate_dates_are_refused_at_load_naming_the_field(tmp_path):
    with pytest.raises(ConfigError) as e:
        ni_rig(tmp_path, f'date = "{days(-5)}", due = "{days(-6)}"')
    assert re.search(r"rig\.toml: daq\.channels\[1\]\.calibration\.due: .* is not after the "
                     r"certificate's date", str(e.value)), e.value
    with pytest.raises(ConfigError, match=r"daq\.channels\[1\]\.calibration\.date: "
                                          r"'2026-13-01' is not a date \(YYYY-MM-DD\)"):
        ni_rig(tmp_path, 'date = "2026-13-01"')


def test_a_real_rig_past_due_is_refused_before_any_prompt(tmp_path, monkeypatch):
    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    ok = ni_rig(tmp_path, f'date = "{days(-30)}", due = "{days(10)}"', "ok.toml")
    assert "USB-6009" in preflight(ok)
    c = check_calibrations(ok, TODAY)
    assert c.ok and not c.info and f"p2v_bar on {days(10)}, in 10 days" in c.detail
    late = ni_rig(tmp_path, f'date = "{days(-400)}", due = "{days(-2)}"')
    with pytest.raises(PreflightError) as e:
        preflight(late)
    msg = str(e.value)
    for part in (str(late.origin), "p2v_bar (HM20-100-1187)", f"was due {days(-2)}",
                 "not traceable"):
        assert part in msg, (part, msg)
    with pytest.raises(PreflightError):        # run() refuses before any output
        run(first_case(), late, tmp_path / "out", report=False, rrd=False)
    assert not (tmp_path / "out").exists()
    assert not check_calibrations(late, TODAY).ok


def test_plan_check_says_so_off_the_bench(tmp_path):
    """No hardware needed: the technician planning a test learns it from the rig file."""
    from tests.cli_helpers import cli_in_process

    ni_rig(tmp_path, f'date = "{days(-400)}", due = "{days(-2)}"')
    r = cli_in_process("plan", "check", "fig4", "--rig", str(tmp_path / "rig.toml"))
    assert r.returncode == 2 and "ok" not in r.stdout.splitlines()
    assert f"p2v_bar (HM20-100-1187): its calibration was due {days(-2)}" in r.stderr
    ni_rig(tmp_path, f'date = "{days(-30)}"', "ok.toml")
    r = cli_in_process("plan", "check", "fig4", "--rig", str(tmp_path / "ok.toml"))
    assert r.returncode == 0 and r.stdout.splitlines()[-1] == "ok", r.stderr


def test_the_simulated_rig_keeps_no_certificate():
    c = check_calibrations(load_rig_config("sim"), TODAY + dt.timedelta(days=10_000))
    assert c.ok and c.info and "simulated" in c.detail


def test_a_recording_measured_past_due_is_never_pass(tmp_path):
    r = run(first_case(1), load_rig_config("sim").with_sim(speed="max"), tmp_path / "sim",
            report=False, rrd=False, catalogue=False)
    [rec] = r.recordings
    with recordings.open(rec) as f:
        md = dict(f.metadata["prvbench.run"])
    cals = md["calibrations"]
    assert cals["p2v_bar"]["unit"] == "bar" and "due" in cals["p2v_bar"]
    assert analyse(rec).judgement.verdict is Verdict.PASS    # the simulated rig's own

    def measured(name: str, p2v: dict) -> Path:
        out = tmp_path / name
        out.mkdir()
        valid = {k: {**v, "date": days(-30), "due": ""} for k, v in cals.items()}
        rewrite(rec, out / rec.name, run_metadata={
            **md, "backend": "nidaqmx",
            "calibrations": {**valid, "p2v_bar": {**valid["p2v_bar"], **p2v}}})
        return out / rec.name

    good = analyse(measured("good", {}))
    assert good.judgement.verdict is Verdict.PASS, good.problems
    late = analyse(measured("late", {"date": days(-400), "due": days(-1)}))
    assert late.judgement.verdict is Verdict.FAIL
    assert any(p.startswith(f"p2v_bar (HM20-100-1187): its calibration was due {days(-1)}")
               for p in late.problems), late.problems
    # the report says which certificates the data rest on, and FAILs the late one
    from analysis.report import write_report

    index = write_report([tmp_path / "late"], tmp_path / "rep")
    page = index.read_text()
    assert f"transducers: p1_bar HM20-250-0412 due {days(INTERVAL_DAYS - 30)}" in page
    assert f"p2v_bar HM20-100-1187 due {days(-1)}" in page
    summary = json.loads((index.parent / "summary.json").read_text())
    assert summary["verdict"] == "FAIL" and "was due" in json.dumps(summary["problems"])
    none = analyse(measured("undated", {"date": "", "due": ""}))
    assert none.judgement.verdict is Verdict.FAIL
    assert any("has no date" in p for p in none.problems)
