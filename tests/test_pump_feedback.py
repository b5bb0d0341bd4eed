"""The safe state confirmed on the plant: after pump off is written (the DO line and the
CAN command), the gateway's pump feedback (GW_Aux.PumpRunning, the contactor's
auxiliary contact) must say the pump stopped. Welded contacts kept the pump running
while the bench said "outputs are in the safe state" and the run read PASS."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import recordings
from analysis.knock import analyse
from analysis.verdict import Verdict, knock_judgements
from bench.run import SAFE_STATE_SAID, outputs_line, run
from drivers.config import FaultConfig, load_rig_config
from tests.plan_helpers import first_case
from tests.rig_helpers import rig_config


def pump_signal(path: Path) -> list[tuple[float, float]]:
    """(t_s, PumpRunning) of every GW_Aux frame in a recording's /can/signals."""
    with recordings.open(path) as rec:
        return [(d["t_s"], d["signals"]["PumpRunning"]) for d in rec.can_signals
                if d["message"] == "GW_Aux"]


def test_a_healthy_stop_is_confirmed_by_the_feedback_in_the_case_recording(tmp_path):
    r = run(first_case(2), rig_config(channel="t_pump_ok"), tmp_path, report=False,
            rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.PASS and r.safe_state_error is None
    assert not any("pump" in w for w in r.warnings), r.warnings
    assert r.pump_stop_seen and outputs_line(r) == (
        f"{SAFE_STATE_SAID}; the pump's feedback says it stopped; the circuit reads "
        f"relieved ({r.relieved})")
    with recordings.open(r.recordings[-1]) as rec:     # the case's last recording
        kinds = [e.kind for e in rec.events]
        safe = next(e for e in rec.events if e.kind == "safe_state")
        stopped = next(e for e in rec.events if e.kind == "pump_stopped")
    assert kinds.index("safe_state") < kinds.index("pump_stopped")
    fb = pump_signal(r.recordings[-1])
    assert fb[0][1] == 1 and fb[-1][1] == 0          # running through the knock, then off
    first_off = next(t for t, v in fb if v == 0)
    assert safe.t_s <= first_off <= stopped.t_s + 1e-9 and stopped.t_s - safe.t_s < 0.5
    with recordings.open(r.recordings[0]) as rec:     # an earlier knock: pump on throughout
        assert "safe_state" not in [e.kind for e in rec.events]


def test_welded_contacts_are_never_called_safe_and_stop_the_run(tmp_path):
    plan = first_case(1)
    plan = replace(plan, cases=(plan.cases[0], load_plan_case(1)))
    r = run(plan, rig_config([FaultConfig("pump_welded", start_s=0.5)], "t_pump_weld"),
            tmp_path, rrd=False, catalogue=False)
    assert r.outcome == "failed" and r.exit_code == 4
    assert r.verdict.verdict is Verdict.INCOMPLETE and not r.verdict.passed
    assert r.safe_state_error.startswith("the pump still runs: GW_Aux.PumpRunning says "
                                         "running 0.85 s after pump off was written")
    line = outputs_line(r)
    assert line.startswith("the outputs could NOT be put in the safe state: the pump "
                           "still runs") and SAFE_STATE_SAID not in line
    # the run went no further than the case whose pump would not stop
    assert {k.case_id for k in r.knocks} == {plan.cases[0].id}
    record = json.loads((tmp_path / "run.json").read_text())
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert record["verdict"]["verdict"] == summary["verdict"] == "INCOMPLETE"
    assert record["safe_state_error"] == r.safe_state_error and not summary["overall_pass"]
    # the fault acted (at the stop): not warned as one that never did
    assert not any("never acted" in w for w in r.warnings), r.warnings
    with recordings.open(r.recordings[-1]) as rec:
        failed = [e for e in rec.events if e.kind == "safe_state_failed"]
        assert failed and failed[0].message == r.safe_state_error
        assert "pump_stopped" not in [e.kind for e in rec.events]
    assert pump_signal(r.recordings[-1])[-1][1] == 1     # it said so to the end
    # its knock ran to completion before the stop failed: counted done, as the terminal
    # said ("after 1 complete knocks"), under INCOMPLETE all the same
    assert r.verdict.done == len(r.knocks) == 1 and record["verdict"]["done"] == 1
    last = analyse(r.recordings[-1], plan.tolerances)
    assert last.end["status"] == "failed" and last.end["knock_complete"] is True
    alone, = knock_judgements([last])     # the recording judged by itself: never PASS
    assert alone.verdict is Verdict.INCOMPLETE and alone.done == 1
    assert alone.cause.startswith("recording ended after its knock: procedure failure: "
                                  "the pump still runs")


def load_plan_case(i: int):
    from bench.plan import load_plan

    return replace(load_plan().cases[i], repetitions=1)


def test_a_feedback_that_says_stopped_with_the_pump_on_is_not_believed(tmp_path):
    """A broken auxiliary contact reads 0 always: it would confirm every stop."""
    r = run(first_case(1), rig_config([FaultConfig("pump_feedback_lost", start_s=0.0)],
                                      "t_pump_fbl"), tmp_path, report=False, rrd=False,
            catalogue=False)
    assert r.outcome == "failed" and r.verdict.verdict is Verdict.INCOMPLETE
    assert "the rig is steady, pump on, but GW_Aux.PumpRunning says the pump stopped" in \
        r.message and not r.knocks
    assert any("the pump's stop is not confirmed: its feedback is wrong" in w
               for w in r.warnings), r.warnings
    with recordings.open(r.recordings[-1]) as rec:
        assert "pump_stopped" not in [e.kind for e in rec.events]


def test_a_stop_the_silent_gateway_cannot_confirm_is_said(tmp_path):
    """Its heartbeat lost, the gateway's feedback cannot come: the trip stands, and the
    pump's stop is said unconfirmed, never confirmed."""
    r = run(first_case(1), rig_config([FaultConfig("can_silence", start_s=0.5)],
                                      "t_pump_sil"), tmp_path, report=False, rrd=False,
            catalogue=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "heartbeat_lost"
    # the message silent already: not waited for
    assert any(re.fullmatch(r"case V105_q10: the pump's stop is not confirmed: "
                            r"GW_Aux\.PumpRunning silent for 0\.3\d s; see that the pump "
                            r"has stopped before touching the bench", w)
               for w in r.warnings), r.warnings
    assert r.safe_state_error is None          # the outputs were written: that is said
    # ... and no more (the pressures' reading is the transducers', not the feedback's)
    assert outputs_line(r) == f"{SAFE_STATE_SAID}; the circuit reads relieved ({r.relieved})"
    with recordings.open(r.recordings[-1]) as rec:
        assert "pump_stopped" not in [e.kind for e in rec.events]


def test_a_dbc_without_the_pump_feedback_says_the_stop_is_unconfirmed(tmp_path):
    shipped = load_rig_config("sim")
    dbc = Path(shipped.can.dbc).read_text()
    (tmp_path / "gw.dbc").write_text(re.sub(r" SG_ PumpRunning .*\n", "", dbc).replace(
        "BO_ 386 GW_Aux: 5 GW", "BO_ 386 GW_Aux: 4 GW"))
    text = Path(shipped.origin).read_text().replace('dbc = "fig2_gateway.dbc"',
                                                    'dbc = "gw.dbc"')
    (tmp_path / "rig.toml").write_text(text)
    rig = load_rig_config(tmp_path / "rig.toml").with_sim(speed="max")
    rig = replace(rig, can=replace(rig.can, channel="t_pump_nodbc"))
    out = tmp_path / "out"
    r = run(first_case(1), rig, out, report=False, rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.PASS      # the knocks are judged as before ...
    assert ("the pump's stop is not confirmed: the CAN database has no GW_Aux.PumpRunning "
            "(the pump's feedback)") in r.warnings     # ... and the stop is not claimed


def test_a_rig_without_a_gateway_says_the_stop_is_unconfirmed(tmp_path):
    rig = replace(rig_config(), can=None)
    plan = first_case(1)      # no oil condition: the oil is read through the gateway
    plan = replace(plan, conditions=replace(plan.conditions, oil_temp_degc=None))
    r = run(plan, rig, tmp_path, report=False, rrd=False, catalogue=False)
    assert r.outcome == "done" and not r.pump_stop_seen
    assert r.warnings.count("the pump's stop is not confirmed: the rig has no CAN gateway "
                            "to read the pump's feedback from") == 1, r.warnings
    assert outputs_line(r) == f"{SAFE_STATE_SAID}; the circuit reads relieved ({r.relieved})"


def test_a_pump_running_before_pump_on_is_no_case_to_start(tmp_path):
    """Welded before the case (the motor runs with the safe state written): refused
    before pump on, and never called safe."""
    r = run(first_case(1), rig_config([FaultConfig("pump_welded", start_s=0.0)],
                                      "t_pump_before"), tmp_path, report=False, rrd=False,
            catalogue=False)
    assert r.outcome == "failed" and r.exit_code == 4 and not r.knocks
    assert r.verdict.verdict is Verdict.INCOMPLETE
    assert r.safe_state_error.startswith("the pump runs before the bench switched it on: "
                                         "GW_Aux.PumpRunning says running 0.85 s into the "
                                         "case with pump off written"), r.safe_state_error
    assert outputs_line(r).startswith("the outputs could NOT be put in the safe state")
    assert not r.recordings            # no knock was begun


def test_a_feedback_that_stops_coming_at_the_case_end_fails_the_case(tmp_path):
    """GW_Aux silent from just before the stop (no interlock could see it yet): the case
    waits its 0.85 s for the feedback, then fails; never a confirmed stop."""
    healthy = run(first_case(1), rig_config(channel="t_pump_end0", noise_run=7),
                  tmp_path / "a", report=False, rrd=False, catalogue=False)
    with recordings.open(healthy.recordings[-1]) as rec:
        t_stop = next(e.t_s for e in rec.events if e.kind == "safe_state")
    fault = FaultConfig("can_data_silence", start_s=t_stop - 0.05, channel="oil_temp_degc")
    r = run(first_case(1), rig_config([fault], "t_pump_end1", noise_run=7), tmp_path / "b",
            report=False, rrd=False, catalogue=False)
    assert r.outcome == "failed" and r.verdict.verdict is Verdict.INCOMPLETE, r.message
    assert r.message == ("procedure failure: the pump's stop is not confirmed: no "
                         "GW_Aux.PumpRunning came within 0.85 s of pump off; see that the "
                         "pump has stopped before touching the bench"), r.message
    assert r.safe_state_error is None and not r.pump_stop_seen
