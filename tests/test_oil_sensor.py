"""A reading no oil can have is the sensor's fault, not the oil's: an open Pt100 made the
gateway send its range's top (6513.5 C), and the bench waited out the plan's 600 s "for
the oil" before failing (10 minutes of a technician's time at the rig's pace); without an
oil condition the twin was set up in it. Refused at the first reading now, and a twin
that cannot be set up in the oil measured says why instead of raising mid-case."""

from __future__ import annotations

from dataclasses import replace

import pytest

import recordings
from bench.run import PreflightError, run
from drivers.config import FaultConfig
from sim import load_parameters
from tests.plan_helpers import first_case
from tests.rig_helpers import rig_config

OPEN_PT100 = [FaultConfig("oil_sensor_open", start_s=0.0)]
SAID = ("the oil temperature reading from can GW_Aux.OilTemp: 6513.5 C is no temperature "
        "the tank's oil can have (-40 .. 150 C): the sensor or its wiring has failed")


def no_oil(plan):
    return replace(plan, conditions=replace(plan.conditions, oil_temp_degc=None))


def last_event_s(path) -> float:
    with recordings.open(path) as rec:
        return max(e.t_s for e in rec.events)


def test_an_open_oil_sensor_fails_the_case_at_once(tmp_path):
    r = run(first_case(1), rig_config(OPEN_PT100, "t_oil_open"), tmp_path, report=False,
            rrd=False, catalogue=False)
    assert r.outcome == "failed" and r.exit_code == 4
    assert SAID in r.message, r.message
    assert last_event_s(r.recordings[-1]) < 5.0       # not the plan's 600 s of waiting
    assert r.safe_state_error is None                 # a stop on a sensor, made safe


def test_without_an_oil_condition_the_twin_is_never_set_up_in_such_a_reading(tmp_path):
    r = run(no_oil(first_case(1)), rig_config(OPEN_PT100, "t_oil_open_nc"), tmp_path,
            report=False, rrd=False, catalogue=False)
    assert r.outcome == "failed" and r.exit_code == 4 and SAID in r.message, r.message


def test_oil_the_twin_cannot_model_fails_the_case_naming_why(tmp_path):
    """Cool oil (20 C: plausible, and the rig runs in it) and a twin whose viscosity at
    40 C is 0.05 Pa s (the shipped 0.04): taken to 20 C its viscous losses leave no
    reference point. That was "twin failed: ParameterError: ... negative jet-force area"
    from the twin's thread, saying nothing of the oil."""
    thick = load_parameters().with_values("assumed", fluid__mu=0.05)
    r = run(no_oil(first_case(1)), rig_config(channel="t_oil_cool", oil_temp_degc=20.0,
                                              oil_cooler_degc=20.0), tmp_path,
            params=thick, report=False, rrd=False, catalogue=False)
    assert r.outcome == "failed" and r.exit_code == 4, r.message
    assert r.message.startswith("procedure failure: the twin cannot be set up in the oil the "
                                "knock would be fired in (20."), r.message
    assert "negative jet-force area" in r.message and "case V105_q10" in r.message
    assert r.safe_state_error is None


def test_a_simulated_rig_too_cold_for_its_own_valve_is_refused_naming_its_field(tmp_path):
    """The rig config takes sim.oil_temp_degc from 5 C, and below ~19 C the simulated
    valve has no operating point: the preflight said only "ParameterError: ... negative
    jet-force area"."""
    with pytest.raises(PreflightError) as e:
        run(first_case(1), rig_config(oil_temp_degc=10.0), tmp_path, report=False,
            rrd=False, catalogue=False)
    assert "the rig is not ready: ConfigError: " in str(e.value)
    assert "sim.oil_temp_degc: the simulated valve cannot be modelled in oil at 10.0 C" in \
        str(e.value) and "start the simulated rig's oil warmer" in str(e.value)
    assert not list(tmp_path.rglob("*.mcap"))


def test_a_plan_asking_for_oil_the_twin_cannot_model_is_refused_before_the_run(tmp_path):
    """`plan check` said "ok" of oil at 15 +- 4 C, and the run warmed (or cooled) the
    oil to it only to stop at the first arm (the twin has no operating point below ~18
    C): refused by `plan check` and by `run` before the output folder, naming the edge."""
    from pathlib import Path

    from bench.plan import load_plan
    from tests.cli_helpers import cli_in_process

    shipped = Path(load_plan().origin).read_text()
    assert shipped.count("oil_temp_degc = 40.0") == 1
    cold = tmp_path / "cold.toml"
    cold.write_text(shipped.replace("oil_temp_degc = 40.0", "oil_temp_degc = 15.0"))
    said = (f"{cold}: conditions.oil_temp_degc: the twin ({load_parameters().origin}) "
            "cannot be set up in oil at 11 C, an edge of the plan's band (15 +- 4 C), for "
            "case V105_q10: ")
    r = cli_in_process("plan", "check", cold)
    assert r.returncode == 2 and said in r.stderr, r.stderr
    out = tmp_path / "out"
    r = cli_in_process("run", cold, "--speed", "max", "--yes", "--no-catalogue", "-o", out)
    assert r.returncode == 2 and said in r.stderr, r.stderr
    assert not out.exists()
    with pytest.raises(Exception, match="an edge of the plan's band"):   # the library too
        run(cold, rig_config(), out, report=False, rrd=False, catalogue=False)
    assert not out.exists()
