"""The knock output read back after it is released, and after every stop: a knock relay
whose contacts weld keeps the line high and the directional valve closed whatever the
bench writes. The simulated knock output always obeyed, so nothing looked: the next
knock waited 10 s for a steady state it could never reach ("p2v_bar = 30 bar"), and a
stop during a knock's capture called the outputs safe with the knock still on."""

from __future__ import annotations

from dataclasses import replace

import recordings
from analysis.knock import analyse
from analysis.verdict import Verdict
from bench.run import SAFE_STATE_SAID, outputs_line, run
from drivers.config import FaultConfig
from tests.plan_helpers import first_case
from tests.rig_helpers import rig_config

STUCK_ON = [FaultConfig("knock_stuck_on", start_s=0.0)]


def events(path, kind):
    with recordings.open(path) as rec:
        return [e for e in rec.events if e.kind == kind]


def test_a_knock_output_that_does_not_release_stops_the_case_after_its_knock(tmp_path):
    r = run(first_case(2), rig_config(STUCK_ON, "t_knock_stuck"), tmp_path, rrd=False,
            catalogue=False)
    assert r.outcome == "failed" and r.exit_code == 4
    assert r.message.startswith("procedure failure: the knock line knock_line_v still reads "
                                "5.00 V 0.3 s after the knock's release was written: the "
                                "knock output is stuck on"), r.message
    # the knock it captured counts, under the case's failure; the second never ran
    assert r.verdict.verdict is Verdict.INCOMPLETE and r.verdict.done == 1
    assert len(r.recordings) == 1 and not events(r.recordings[0], "released")
    assert analyse(r.recordings[0]).judgement.verdict is Verdict.INCOMPLETE
    # the stop that follows wrote the knock low; the loop-back says it did not go
    assert r.safe_state_error.startswith("the knock output is still on: knock_line_v reads "
                                         "5.00 V after the safe state wrote it low")
    assert outputs_line(r).startswith("the outputs could NOT be put in the safe state")
    failed, = events(r.recordings[0], "safe_state_failed")
    assert failed.data["knock_line_v"] > 4.5


def tripped_in_capture(plan):
    """A knock whose peak (58 bar) passes the plan's p2V limit: the interlock trips in
    its capture, the knock line high."""
    return replace(plan, interlocks=replace(plan.interlocks, p2v_max_bar=45.0))


def test_a_stop_in_a_knock_never_calls_a_knock_output_still_on_safe(tmp_path):
    r = run(tripped_in_capture(first_case(1)), rig_config(STUCK_ON, "t_knock_trip"),
            tmp_path / "stuck", report=False, rrd=False, catalogue=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "over_pressure", r.message
    assert r.safe_state_error is not None and "the knock output is still on" in \
        r.safe_state_error
    assert outputs_line(r).startswith("the outputs could NOT be put in the safe state")
    assert events(r.recordings[-1], "safe_state_failed")


def test_the_same_stop_with_a_healthy_knock_output_is_safe(tmp_path):
    """The control: the same trip in the same capture; the safe state releases the knock
    and its loop-back reads low."""
    r = run(tripped_in_capture(first_case(1)), rig_config(channel="t_knock_ok"),
            tmp_path, report=False, rrd=False, catalogue=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "over_pressure", r.message
    assert r.safe_state_error is None
    assert outputs_line(r).startswith(SAFE_STATE_SAID)
    assert not events(r.recordings[-1], "safe_state_failed")
    with recordings.open(r.recordings[-1]) as rec:
        safe = next(e for e in rec.events if e.kind == "safe_state")
        window = rec.read_window(safe.t_s + 0.05, safe.t_s + 0.2)
    line = window["daq/knock_line_v"].values
    assert len(line) and line.max() < 0.5       # read after the stop, and low


def test_a_stop_check_is_one_function_in_the_list(tmp_path, monkeypatch):
    """The stop's confirmations are a list (bench.safe_stop.STOP_CHECKS): one added there
    runs after the stop, after the shipped ones, and what it finds unsafe is never
    called safe."""
    import bench.safe_stop as ss
    from bench.case_errors import RunFailedError

    seen = []

    def clamp_released(case, after_abort):      # a check the bench does not have
        seen.append((case.pump_stop_seen, case.relieved is not None, after_abort))
        case.safe_state_error = "the clamp is still closed (a test's check)"
        raise RunFailedError(case.safe_state_error)

    monkeypatch.setattr(ss, "STOP_CHECKS", (*ss.STOP_CHECKS, clamp_released))
    r = run(first_case(1), rig_config(channel="t_stop_check"), tmp_path, report=False,
            rrd=False, catalogue=False)
    assert seen == [(True, True, False)]       # after the pump's and the relief's
    assert r.outcome == "failed" and r.exit_code == 4
    assert outputs_line(r) == ("the outputs could NOT be put in the safe state: the clamp "
                               "is still closed (a test's check); check the bench before "
                               "touching it")


BEHIND = [FaultConfig("daq_backlog", start_s=0.0, magnitude=0.5)]


def test_a_loop_behind_its_daq_reads_the_release_where_it_acts(tmp_path):
    """A host 0.5 s behind its device (a slow machine at the rig's pace: the suite saw
    it) wrote the release 0.5 s of samples ahead of its reads; the release check read
    0.3 s from its reads, saw the line high and failed a healthy knock output."""
    r = run(first_case(2), rig_config(BEHIND, "t_knock_behind"), tmp_path, rrd=False,
            catalogue=False)
    assert r.verdict.verdict is Verdict.PASS, r.message
    assert all(len(events(p, "released")) == 1 for p in r.recordings)
    assert r.relieved is not None and r.safe_state_error is None


def test_a_stop_behind_the_daq_is_read_from_where_it_acted(tmp_path):
    """The same trip in a capture, the loop 0.5 s behind: the relief and the knock line
    are read from the sample the safe state acted at, not from the reads' position."""
    r = run(tripped_in_capture(first_case(1)), rig_config(BEHIND, "t_knock_behind_trip"),
            tmp_path, report=False, rrd=False, catalogue=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "over_pressure", r.message
    assert r.safe_state_error is None and r.relieved is not None
    assert outputs_line(r).startswith(SAFE_STATE_SAID)


def test_a_backlog_longer_than_the_buffer_is_an_overflow(tmp_path):
    r = run(first_case(1), rig_config([FaultConfig("daq_backlog", start_s=0.5,
                                                   magnitude=2.0)], "t_knock_overflow"),
            tmp_path, report=False, rrd=False, catalogue=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "daq_overflow", r.message
    assert "the loop fell 2 s behind the device" in r.message
