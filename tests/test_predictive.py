"""The twin ahead of the rig: a predictive interlock refuses a knock the clamped part could
not take, the run goes on and is not PASS, --force fires it after a recorded
confirmation, and every knock's prediction error is kept."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import recordings
from analysis.verdict import Verdict
from bench.plan import PlanError, load_plan, parse_plan
from bench.run import run
from drivers.config import SAFE_STATE, load_rig_config
from tests.test_strict_inputs import PLAN, edited


def plan_with_limit(limit: float | None, reps: int = 1):
    plan = load_plan()
    plan = replace(plan, cases=tuple(replace(c, repetitions=reps) for c in
                                     (plan.cases[0], plan.cases[2])))      # V105, V700
    return replace(plan, interlocks=replace(plan.interlocks, p2v_peak_limit_bar=limit))


def sim():
    return load_rig_config("sim").with_sim(speed="max")


@pytest.fixture(scope="module")
def refused(tmp_path_factory):
    out = tmp_path_factory.mktemp("refused")
    return run(plan_with_limit(52.0), sim(), out, rrd=False,
               catalogue=f"sqlite:///{out / 'cat.sqlite'}")


def test_a_knock_over_the_limit_is_refused_and_the_run_goes_on(refused):
    r = refused
    assert r.outcome == "refused" and r.exit_code == 3
    assert list(r.refused) == ["V105_q10"]
    said = re.search(r"predicted p2V,max (\d+\.\d) bar", r.refused["V105_q10"])
    assert said and float(said[1]) + 2.0 > 52.0, r.refused["V105_q10"]
    assert "exceeds the p2V limit 52 bar" in r.refused["V105_q10"]
    assert r.cases["V105_q10"].verdict is Verdict.REFUSED
    assert r.cases["V700_q10"].verdict is Verdict.PASS     # the next case ran
    assert r.verdict.verdict is Verdict.REFUSED and not r.verdict.passed
    rec = recordings.open(r.recordings[0])
    kinds = [e.kind for e in rec.events]
    assert "refused" in kinds and "knock_fired" not in kinds
    ev = next(e for e in rec.events if e.kind == "refused")
    assert ev.data["p2v_max_bar"] > 52.0
    assert f"{ev.data['p2v_max_bar']:.1f}" == said[1]      # the terminal's figure is it
    assert rec.metadata["prvbench.end"]["status"] == "refused"
    safe = [e for e in rec.events if e.kind == "safe_state"]
    assert safe and safe[-1].data["lines"] == {"knock": False, "dump": True, "pump": False}
    assert json.loads((r.out_dir / "run.json").read_text())["refused"] == r.refused


def test_plan_check_says_beforehand_which_cases_the_bench_refuses_or_trips_on(refused,
                                                                              tmp_path):
    """`plan check` said "ok" for a plan whose limits the twin knows a case's peak is
    over: the run refused the case, or tripped at its first knock. It now says which,
    from the same twin; here exactly the case the run refused."""
    from bench.plan_outlook import plan_outlook
    from tests.cli_helpers import cli_in_process

    said = {o.case_id: o.warnings for o in plan_outlook(plan_with_limit(52.0))}
    assert [c for c, w in said.items() if any("will be refused" in x for x in w)] == \
        list(refused.refused)
    plan = plan_with_limit(None)            # an over-pressure interlock under the spike
    plan = replace(plan, interlocks=replace(plan.interlocks, p2v_max_bar=50.0))
    (v105, v700) = plan_outlook(plan)
    assert v105.p2v_max_bar > 52.0 and "will trip the run" in v105.warnings[0]
    assert v700.warnings == () and v700.p2v_max_bar < 48.0
    # from the CLI: the lines and warnings, still exit 0 (the plan itself is valid); the
    # run says it before its first prompt, and trips where it said
    toml = tmp_path / "p.toml"
    text = Path(load_plan().origin).read_text()
    toml.write_text(text.replace("\np2v_max_bar = 90.0", "\np2v_max_bar = 50.0"))
    assert toml.read_text() != text
    r = cli_in_process("run", str(toml), "--speed", "max", "--yes", "--no-catalogue",
                       "--no-report", "--out", str(tmp_path / "tripped"))
    assert r.returncode == 3 and "interlock over_pressure on p2v_bar" in r.stdout, r.stdout
    said = r.stdout.index("warning: case V105_q10: the predicted p2V peak")
    assert said < r.stdout.index("preflight:")
    assert sorted(p.name for p in (tmp_path / "tripped").glob("*.mcap")) == \
        ["fig4_V105_q10_r1.mcap"]
    c = cli_in_process("plan", "check", str(toml))
    assert c.returncode == 0 and "case V105_q10: the twin predicts p2V,max" in c.stdout
    assert "warning: case V105_q10: the predicted p2V peak" in c.stdout, c.stdout
    assert c.stdout.rstrip().endswith("warning(s): the plan is valid, but see above)")
    assert "warning" not in cli_in_process("plan", "check", "fig4").stdout
    # and the run keeps what it said: automation reads run.json, not the terminal
    kept = json.loads((tmp_path / "tripped" / "run.json").read_text())["warnings"]
    from bench.plan_outlook import outlook_warnings

    said = outlook_warnings(load_plan(toml))
    assert any("V105_q10: the predicted p2V peak" in w for w in said)
    assert [w for w in kept if "the predicted" in w] == said      # once each, in order


def test_the_outlook_predicts_in_the_plans_oil_not_the_files(tmp_path):
    """The outlook predicted every case in the parameter file's 40 C oil: a plan at
    28 +- 4 C with its over-pressure interlock at 68 bar was "ok", while its knocks may
    arm in oil at 24 C, where the twin's p2V,max is ~72 bar (and the valve's too: the run
    trips at its first knock). Each edge of the band is predicted; the highest peak
    decides, and its oil is said."""
    from bench.plan_outlook import plan_outlook
    from tests.cli_helpers import cli_in_process

    plan = load_plan()
    plan = replace(plan, conditions=replace(plan.conditions, oil_temp_degc=28.0),
                   interlocks=replace(plan.interlocks, p2v_max_bar=68.0))
    v105 = plan_outlook(plan)[0]
    assert v105.oil_degc == (24.0, 32.0)
    assert v105.p2v_bar[0] > v105.p2v_bar[1]         # colder oil, higher spike
    assert v105.p2v_max_bar == max(v105.p2v_bar) > 70.0
    assert v105.p1_max_bar == max(v105.p1_bar)
    assert any(w.startswith("case V105_q10: the predicted p2V peak") and
               " bar in oil at 24 C is over the interlock's p2V limit 68 bar" in w and
               w.endswith("will trip the run") for w in v105.warnings), v105.warnings
    at40 = replace(plan, conditions=replace(plan.conditions, oil_temp_degc=40.0))
    assert plan_outlook(at40)[0].warnings == ()     # what the file's oil alone said
    toml = tmp_path / "cold.toml"
    text = Path(load_plan().origin).read_text()
    toml.write_text(text.replace("oil_temp_degc = 40.0", "oil_temp_degc = 28.0")
                    .replace("\np2v_max_bar = 90.0", "\np2v_max_bar = 68.0"))
    c = cli_in_process("plan", "check", str(toml))
    assert c.returncode == 0, c.stdout + c.stderr
    line = f"case V105_q10: the twin predicts p2V,max {min(v105.p2v_bar):.1f} .. " \
           f"{max(v105.p2v_bar):.1f} bar"
    assert line in c.stdout and "in the plan's oil (24 .. 32 C)" in c.stdout, c.stdout
    assert "warning: case V105_q10: the predicted p2V peak" in c.stdout
    free = replace(plan, conditions=replace(plan.conditions, oil_temp_degc=None))
    assert "(in its parameter file's oil, 40 C: the plan asks for none)" in \
        plan_outlook(free)[0].line()


def test_a_run_keeps_the_plan_outlook_among_its_warnings(refused):
    """The warnings `plan check` and the CLI print before the preflight were in no
    record: run.json (and the API's result) now carry them, once each."""
    from bench.plan_outlook import outlook_warnings

    said = outlook_warnings(plan_with_limit(52.0))
    assert said and any("will be refused" in w for w in said)
    kept = json.loads((refused.out_dir / "run.json").read_text())["warnings"]
    assert kept[:len(said)] == said and refused.warnings[:len(said)] == said
    assert all(kept.count(w) == 1 for w in said)


def test_the_prediction_error_is_kept_in_the_report_and_the_catalogue(refused):
    s = json.loads((refused.report.parent / "summary.json").read_text())
    preds = {p["case_id"]: p for p in s["predictions"]}
    assert preds["V105_q10"]["refused"] and preds["V105_q10"]["measured_p2v_max_bar"] is None
    v700 = preds["V700_q10"]
    # how fast the twin predicts is a speed figure (tests/benchmarks/study.py), not asserted
    assert abs(v700["error_bar"]) < 3.0 and 0.0 < v700["wall_s"] < 60.0
    assert "The twin ahead of the rig" in refused.report.read_text()
    from analysis.catalogue import Catalogue

    with Catalogue(f"sqlite:///{refused.out_dir / 'cat.sqlite'}") as cat:
        rows = cat.knocks(refused.catalogue_valve, names=["prediction.p2v_max_bar"])
    assert any(r["prediction.p2v_max_bar"] is not None for r in rows)


def test_force_fires_a_refused_knock_after_a_recorded_confirmation(tmp_path):
    r = run(plan_with_limit(52.0), sim(), tmp_path, report=False, rrd=False,
            catalogue=False, force=True)
    assert r.outcome == "done" and not r.refused
    rec = recordings.open(r.recordings[0])
    kinds = [e.kind for e in rec.events]
    assert "prediction_override" in kinds and "knock_fired" in kinds
    assert any(e.kind == "operator_prompt" and "Fire it anyway" in e.message
               for e in rec.events)


def test_every_knock_is_predicted_before_it_is_fired(tmp_path):
    r = run(plan_with_limit(None), sim(), tmp_path, report=False, rrd=False,
            catalogue=False)
    assert r.outcome == "done"
    rec = recordings.open(r.recordings[0])
    order = [e.kind for e in rec.events if e.kind in ("prediction", "knock_fired",
                                                      "prediction_check")]
    assert order == ["prediction", "knock_fired", "prediction_check"]


def test_a_limit_below_the_steady_pressure_is_refused_at_load():
    with pytest.raises(PlanError, match=r"interlocks\.p2v_peak_limit_bar: 15 bar is below "
                                        r"case V105_q10's steady pressure \(20 bar\)"):
        parse_plan(edited(PLAN, lambda d: d["interlocks"].update(p2v_peak_limit_bar=15.0)),
                   "p.toml")


def _diverged(case, params, p1, p2v, knock_delay_s=0.0015, horizon_s=0.15):
    from sim.predict import Prediction

    return Prediction(float("nan"), float("nan"), float("nan"), float("nan"), 0.001)


def _no_operating_point(case, params, p1, p2v, knock_delay_s=0.0015, horizon_s=0.15):
    raise ValueError(f"no operating point at p1 {p1:.1f} bar, p2V {p2v:.1f} bar")


@pytest.mark.parametrize(("twin", "why"), [
    (_diverged, "predicted p2V peak not finite"),
    (_no_operating_point, "ValueError: no operating point at p1 ")])
def test_a_knock_the_twin_cannot_predict_is_refused_under_a_limit(tmp_path, monkeypatch,
                                                                   twin, why):
    """A NaN peak compared as 'not over the limit' and fired; a prediction that raised
    stopped the run as a defect. Under a predictive limit, neither is a safe knock."""
    import importlib

    # the module (the package exports a function of its name)
    monkeypatch.setattr(importlib.import_module("sim.predict"), "predict", twin)
    r = run(plan_with_limit(80.0), sim(), tmp_path / "limited", report=False, rrd=False,
            catalogue=False)
    assert r.outcome == "refused" and r.exit_code == 3
    assert r.verdict.verdict is Verdict.REFUSED
    assert set(r.refused) == {"V105_q10", "V700_q10"}
    msg = r.refused["V105_q10"]
    assert msg.startswith("knock refused: the twin could not predict it (") and why in msg
    assert msg.endswith("so nothing shows it stays under the p2V limit 80 bar (case "
                        "V105_q10)"), msg
    with recordings.open(r.recordings[0]) as rec:
        kinds = [e.kind for e in rec.events]
    assert "refused" in kinds and "knock_fired" not in kinds
    # the outlook before the run said so (a NaN peak read as under every limit: "ok"),
    # and a twin that raised is a warning of the run, never a run that does not start
    ahead = {"_diverged": "the twin predicts no finite p2V or p1 peak",
             "_no_operating_point": "the twin could not predict its knocks (ValueError"}
    said = [w for w in r.warnings if ahead[twin.__name__] in w]
    assert [w.split(":")[0] for w in said] == ["case V105_q10", "case V700_q10"], r.warnings
    assert all("under the predictive peak limit they will be refused" in w for w in said)
    # ... and so does `plan check`, exit 0 (the plan is valid), never a traceback
    from tests.cli_helpers import cli_in_process

    toml = tmp_path / "limited.toml"
    text = Path(load_plan().origin).read_text()
    toml.write_text(text.replace("[interlocks]", "[interlocks]\np2v_peak_limit_bar = 80.0", 1))
    assert "p2v_peak_limit_bar = 80.0" in toml.read_text()
    c = cli_in_process("plan", "check", str(toml))
    assert c.returncode == 0, c.stdout + c.stderr
    assert "case V105_q10: the twin gives no prediction (see its warning)" in c.stdout
    assert f"warning: case V105_q10: {ahead[twin.__name__]}" in c.stdout, c.stdout
    # without a predictive limit the prediction is a note: the knocks run and are judged
    free = run(plan_with_limit(None), sim(), tmp_path / "free", report=False, rrd=False,
               catalogue=False)
    assert free.outcome == "done" and free.verdict.verdict is Verdict.PASS, \
        free.verdict.line()


def technician_taking(monkeypatch, seconds: float) -> None:
    """Every run's operator at a terminal who takes ``seconds`` to answer the --force
    question with yes (the other prompts at once)."""
    import time

    import bench.run as br
    from bench import prompts

    monkeypatch.setattr(prompts.sys.stdin, "isatty", lambda: True, raising=False)

    class Technician(prompts.Prompter):
        def __init__(self, auto=None):
            super().__init__(None, ask=self.answer)

        @staticmethod
        def answer(question: str) -> str:
            time.sleep(seconds if "Fire it anyway" in question else 0.0)
            return "y"
    monkeypatch.setattr(br, "Prompter", Technician)


def test_a_technician_taking_seconds_to_confirm_a_forced_knock_trips_nothing(
        tmp_path, monkeypatch):
    """--force asks at the knock, pump on, in real time. The loop used to stop reading
    while it waited: 1.5 s of thought overflowed the DAQ's 1 s buffer (a daq_overflow
    trip the moment they answered) and starved the watchdog relay."""


    technician_taking(monkeypatch, 1.5)
    plan = replace(plan_with_limit(52.0), cases=plan_with_limit(52.0).cases[:1])
    r = run(plan, load_rig_config("sim"), tmp_path, report=False, rrd=False,
            catalogue=False, force=True)
    assert r.outcome == "done", r.message
    assert r.verdict.verdict is Verdict.PASS, r.verdict.line()
    with recordings.open(r.recordings[0]) as rec:
        ev = rec.events
        p2v = rec.read_window(-1e9, 1e9)["daq/p2v_bar"]
    kinds = [e.kind for e in ev]
    armed = next(e for e in ev if e.kind == "armed")
    fired = next(e for e in ev if e.kind == "knock_fired")
    assert fired.t_s - armed.t_s > 1.4              # the technician's 1.5 s ...
    assert np.all(np.diff(p2v.index) == 1)          # ... recorded without a gap
    assert "prediction_override" in kinds and "interlock_trip" not in kinds
    assert kinds.index("operator_answer") < kinds.index("knock_fired")


def test_a_forced_knock_nobody_confirms_is_not_fired_and_the_rig_not_left_armed(
        tmp_path, monkeypatch):
    """The question --force asks with the pump on waits a bounded time: unanswered, the
    knock is not fired, the run ends as an operator abort (never PASS), the outputs safe."""
    import time

    import bench.loop as bl

    monkeypatch.setattr(bl, "LIVE_ANSWER_TIMEOUT_S", 0.6)
    technician_taking(monkeypatch, 30.0)          # gone from the bench
    plan = replace(plan_with_limit(52.0), cases=plan_with_limit(52.0).cases[:1])
    t0 = time.monotonic()
    r = run(plan, load_rig_config("sim"), tmp_path, report=False, rrd=False,
            catalogue=False, force=True)
    assert time.monotonic() - t0 < 15
    assert r.outcome == "failed" and r.verdict.verdict is not Verdict.PASS, r.verdict.line()
    assert "no answer within 0.6 s" in r.message and "(not fired)" in r.message
    with recordings.open(r.recordings[0]) as rec:
        ev = rec.events
    kinds = [e.kind for e in ev]
    assert "knock_fired" not in kinds and "prediction_override" not in kinds
    answer = next(e for e in ev if e.kind == "operator_answer" and "Fire it" in
                  e.data.get("prompt", ""))
    assert answer.message == "(no answer within 0.6 s)"
    safe = [e for e in ev if e.kind == "safe_state"]
    assert safe and safe[-1].data["lines"] == SAFE_STATE


def test_a_tolerance_the_rigs_transducers_cannot_prove_met_is_said_before_the_run(tmp_path):
    """A plan's p2e tolerance of 0.15 bar on a rig whose p2V transducer reads p2e with
    an expanded uncertainty of ~0.18 bar: every knock FAILs it, error or none (a knock
    passes only when |error| + U stays inside), found at the report after the campaign.
    The outlook says so per case before the run (plan check --rig, the run and run.json),
    with the U the knock's own analysis then uses; a tolerance above it, or no rig to
    know it by, says nothing."""
    from analysis.knock import analyse
    from bench.plan_outlook import outlook_warnings
    from tests.cli_helpers import cli_in_process
    from tests.plan_helpers import first_case
    from tests.rig_helpers import rig_config

    rig, plan = rig_config(), first_case(1)
    tight = replace(plan, tolerances={**plan.tolerances, "p2e_bar": 0.15})
    said = [w for w in outlook_warnings(tight, rig=rig) if "cannot be proven met" in w]
    assert len(said) == 1 and said[0].startswith(
        "case V105_q10: the tolerance p2e_bar = 0.15 bar cannot be proven met on this rig: "
        "the measured final reduced pressure p2e carries an expanded uncertainty of "), said
    assert said[0].endswith("so every knock will FAIL it") and rig.origin in said[0]
    u_said = float(re.search(r"uncertainty of ([\d.]+) bar", said[0]).group(1))
    assert not any("cannot be proven" in w for w in outlook_warnings(tight))   # no rig
    assert not any("cannot be proven" in w for w in outlook_warnings(plan, rig=rig))
    above = replace(plan, tolerances={**plan.tolerances, "p2e_bar": 1.2 * u_said})
    assert not any("cannot be proven" in w for w in outlook_warnings(above, rig=rig))
    r = run(tight, rig, tmp_path / "run", rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.FAIL and "p2e_bar error" in r.verdict.cause, \
        r.verdict.cause
    assert said[0] in json.loads((tmp_path / "run" / "run.json").read_text())["warnings"]
    u_knock = analyse(r.recordings[0]).feature_errors["p2e_bar"]["u95"]
    assert abs(u_knock - u_said) < 0.01, (u_knock, u_said)
    toml = tmp_path / "tight.toml"
    toml.write_text(Path(load_plan().origin).read_text().replace("p2e_bar = 1.5",
                                                                 "p2e_bar = 0.15"))
    c = cli_in_process("plan", "check", str(toml), "--rig", "sim")
    assert c.returncode == 0 and c.stdout.count("cannot be proven met on this rig") == 4, \
        c.stdout
    assert "cannot be proven" not in cli_in_process("plan", "check", str(toml)).stdout
