"""The circuit relieved after every stop, read on its pressure transducers: a dump valve
that does not open with a pump that still delivers kept the working pressure in the
lines while the bench said the outputs were safe (and, on a rig without the pump's
feedback, the run read PASS)."""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest

import recordings
from analysis.verdict import Verdict
from bench.plan import PlanError, parse_plan
from bench.relief import read_until_relieved
from bench.run import SAFE_STATE_SAID, outputs_line, run
from drivers.config import FaultConfig
from drivers.daq import Chunk
from drivers.errors import ConfigError
from tests.plan_helpers import first_case
from tests.rig_helpers import rig_config

STUCK_AND_WELDED = [FaultConfig("pump_welded", start_s=0.5),
                    FaultConfig("dump_stuck", start_s=0.5)]


def no_oil(plan):
    """Without the oil condition: a rig without its gateway reads no oil temperature."""
    return replace(plan, conditions=replace(plan.conditions, oil_temp_degc=None))


def events(path, kind):
    with recordings.open(path) as rec:
        return [e for e in rec.events if e.kind == kind]


def test_a_healthy_stop_reads_relieved_in_the_case_recording(tmp_path):
    r = run(first_case(1), rig_config(channel="t_relief_ok"), tmp_path, report=False,
            rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.PASS and r.safe_state_error is None
    relieved, = events(r.recordings[-1], "relieved")
    safe, = events(r.recordings[-1], "safe_state")
    assert relieved.t_s > safe.t_s
    assert relieved.data["p1_bar"] < 2.0 and relieved.data["p2v_bar"] < 2.0
    said = re.fullmatch(r"p1_bar (\d+\.\d\d) bar, p2v_bar (\d+\.\d\d) bar", r.relieved)
    assert said and all(float(v) < 2.0 for v in said.groups()), r.relieved
    assert outputs_line(r) == (f"{SAFE_STATE_SAID}; the pump's feedback says it stopped; "
                               f"the circuit reads relieved ({r.relieved})")
    record = json.loads((tmp_path / "run.json").read_text())     # for automation too
    assert record["relieved"] == r.relieved and record["pump_stop_seen"] is True


def test_a_stuck_dump_with_a_pump_that_delivers_is_never_called_safe(tmp_path):
    """No gateway, so no pump feedback: only the transducers can tell."""
    rig = replace(rig_config(STUCK_AND_WELDED), can=None)
    r = run(no_oil(first_case(2)), rig, tmp_path, rrd=False, catalogue=False)
    assert r.outcome == "failed" and r.exit_code == 4
    assert r.verdict.verdict is Verdict.INCOMPLETE and r.verdict.done == 2
    assert r.safe_state_error.startswith("the circuit is still under pressure: p1_bar 8")
    assert ("s after the safe state (relieved: below 2 bar less each reading's U95, p1_bar "
            "1.75, p2v_bar 1.90 bar): the dump valve did not open") in r.safe_state_error
    assert outputs_line(r).startswith("the outputs could NOT be put in the safe state: the "
                                      "circuit is still under pressure") and \
        SAFE_STATE_SAID not in outputs_line(r) and r.relieved is None
    failed, = events(r.recordings[-1], "safe_state_failed")
    assert failed.message == r.safe_state_error and failed.data["p1_bar"] > 70
    assert not events(r.recordings[-1], "relieved")
    record = json.loads((tmp_path / "run.json").read_text())
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert record["verdict"]["verdict"] == summary["verdict"] == "INCOMPLETE"
    assert record["safe_state_error"] == r.safe_state_error
    assert record["relieved"] is None and record["pump_stop_seen"] is False


def test_with_the_gateway_both_the_pump_and_the_pressure_are_said(tmp_path):
    r = run(first_case(1), rig_config(STUCK_AND_WELDED, "t_relief_both"), tmp_path,
            report=False, rrd=False, catalogue=False)
    assert r.exit_code == 4
    assert r.safe_state_error.startswith("the pump still runs: GW_Aux.PumpRunning")
    assert "; and the circuit is still under pressure: p1_bar 8" in r.safe_state_error
    assert r.safe_state_error.count("isolate the pump at its supply") == 1    # said once
    assert r.safe_state_error.endswith("do not open the circuit: relieve it by the dump "
                                       "valve's manual override")


def test_a_stuck_dump_alone_bleeds_down_through_the_valves(tmp_path):
    """The pump stopped: the circuit empties through the PRV and the open directional
    valve, so the dump that did not open is not seen, and said so (a fault that acted
    unseen), never a trip."""
    r = run(first_case(1), rig_config([FaultConfig("dump_stuck", start_s=0.5)],
                                      "t_relief_dump"), tmp_path, report=False, rrd=False,
            catalogue=False)
    assert r.outcome == "done" and r.relieved is not None and r.safe_state_error is None
    assert any("injected fault dump_stuck" in w and "acted" in w for w in r.warnings), \
        r.warnings


def test_after_a_broken_wire_the_relief_is_read_on_the_other_pressure(tmp_path):
    r = run(first_case(1), rig_config([FaultConfig("open_wire", start_s=0.5,
                                                   channel="p1_bar")], "t_relief_wire"),
            tmp_path, report=False, rrd=False, catalogue=False)
    assert r.outcome == "interlock" and r.exit_code == 3
    assert re.fullmatch(r"p2v_bar \d+\.\d\d bar; not read on p1_bar: its transducer "
                        r"faulted", r.relieved), r.relieved
    assert ("case V105_q10: the circuit's relief after the stop is not read on every "
            "pressure (p1_bar: its transducer faulted); see that it reads 0 before "
            "opening it") in r.warnings, r.warnings


def chunk(t0_s: float, p1: list[float], p2v: list[float], rate_hz: float = 1000.0) -> Chunk:
    values = np.array([p1, p2v], dtype=float)
    return Chunk(("p1_bar", "p2v_bar"), ("bar", "bar"), rate_hz, values.copy(), values,
                 round(t0_s * rate_hz), values.shape[1])


def test_only_whole_chunks_after_the_stop_read_relieved_and_nan_never():
    limits = {"p1_bar": 2.0, "p2v_bar": 2.0}
    feed = iter([chunk(0.102, [0.5, 0.4], [0.1, 0.1])])
    # the chunk in hand began before the safe state: it is not the stopped circuit
    got = read_until_relieved(chunk(0.098, [0.5] * 4, [0.1] * 4), lambda: next(feed),
                              limits, 0.1, 1.0)
    assert got.relieved and got.peak_bar == {"p1_bar": 0.5, "p2v_bar": 0.1}
    nan = iter(chunk(0.1 + 0.1 * k, [math.nan, 0.1], [0.1, 0.1]) for k in range(1, 20))
    got = read_until_relieved(chunk(0.1, [0.1, 0.1], [math.nan, 0.1]), lambda: next(nan),
                              limits, 0.1, 0.5)
    assert not got.relieved and got.after_s >= 0.5 and "p1_bar nan (not a number)" in \
        got.readings()


def test_relieved_is_read_less_each_reading_s_uncertainty(tmp_path):
    """p1's transducer stated with a 0.06 V offset U95 (1.5 bar at 25 bar/V): p1 must
    read below 0.5 bar; one of 0.09 V (2.25 bar) could never show 2 bar: refused."""
    rig = rig_config(channel="t_relief_u95")
    p1 = rig.channel("p1_bar")
    sloppy = replace(p1, transducer=replace(p1.transducer, offset_u95_v=0.06))
    rig = replace(rig, channels=tuple(sloppy if c is p1 else c for c in rig.channels))
    r = run(first_case(1), rig, tmp_path / "a", report=False, rrd=False, catalogue=False)
    assert r.outcome == "done", r.message
    said = re.fullmatch(r"p1_bar (\d+\.\d\d) bar, p2v_bar (\d+\.\d\d) bar", r.relieved)
    assert said and float(said[1]) < 2.0 - 1.5, r.relieved
    worse = replace(p1, transducer=replace(p1.transducer, offset_u95_v=0.09))
    rig = replace(rig, channels=tuple(worse if c.name == "p1_bar" else c
                                      for c in rig.channels))
    with pytest.raises(ConfigError, match=r"daq\.channels p1_bar \[transducer\]: the "
                       r"reading's uncertainty \(2\.25 bar at 2 bar\) is no smaller than "
                       r"the plan's interlocks\.relieved_bar"):
        run(first_case(1), rig, tmp_path / "b", report=False, rrd=False, catalogue=False)


@pytest.mark.parametrize(("line", "edit", "expected"), [
    ("relieved_bar = 2.0", "relieved_bar = nan", "interlocks.relieved_bar"),
    ("relieve_within_s = 1.5", "relieve_within_s = 0", "interlocks.relieve_within_s"),
    ("relieved_bar = 2.0", "relived_bar = 2.0", "interlocks.relived_bar: unknown key"),
])
def test_a_plan_s_relief_settings_are_checked(line, edit, expected):
    import tomllib
    from importlib.resources import files

    text = files("bench").joinpath("data/fig4.toml").read_text()
    assert text.count(line) == 1
    data = tomllib.loads(text.replace(line, edit))
    with pytest.raises(PlanError, match=expected.replace(".", r"\.")):
        parse_plan(data, "plan.toml")


def test_plan_check_on_a_rig_says_what_a_stop_s_relief_must_read():
    from tests.cli_helpers import cli_in_process

    r = cli_in_process("plan", "check", "fig4", "--rig", "sim")
    assert r.returncode == 0, r.stderr
    assert "  relief on this rig: after every stop the circuit reads relieved with p1_bar " \
        "below 1.75 bar and p2v_bar below 1.90 bar (2 bar less each reading's U95) within " \
        "1.5 s" in r.stdout.splitlines(), r.stdout
