"""Test conditions: the oil's temperature. The plan asks for a band, the bench waits for
it with the pump on, each recording keeps what the oil read when the knock was armed,
and a knock outside the band, or without a reading, is never a PASS. The simulated rig's
oil warms while its pump runs and carries its temperature from case to case, and the
valve's physics follow it."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import pytest

import recordings
from analysis.conditions import CONDITIONS_METADATA, OIL, OIL_U95, oil_problem
from analysis.knock import analyse
from analysis.verdict import Verdict
from bench.plan import PlanError, load_plan, parse_plan
from bench.plan_on_rig import check_plan_on_rig
from bench.run import run
from drivers.daq import open_daq
from drivers.errors import ConfigError
from drivers.rig_model import true_world
from drivers.sim_gateway import READING_ERROR_BOUNDS, READING_NOISE_RMS
from sim import load_parameters
from tests.plan_helpers import first_case
from tests.recording_helpers import rewrite
from tests.rig_helpers import rig_config


def test_the_shipped_plan_asks_for_the_twins_oil_and_says_so():
    plan = load_plan()
    c = plan.conditions
    assert (c.oil_temp_degc, c.oil_temp_band_degc) == (40.0, 4.0)
    assert "  conditions: oil 40 +- 4 C at each knock (waits up to 600 s for it)" in \
        plan.describe()


@pytest.mark.parametrize(("table", "needle"), [
    ({"oil_temp_degc": float("nan")}, "conditions.oil_temp_degc"),
    ({"oil_temp_degc": 40.0, "oil_temp_band_degc": 0.0}, "conditions.oil_temp_band_degc"),
    ({"oil_temp_degc": 40.0, "oil_band_degc": 3.0}, "did you mean 'oil_temp_band_degc'"),
])
def test_a_bad_condition_is_refused_naming_its_key(table, needle):
    data = {"cases": [{"id": "a", "volume_cm3": 105.0, "q20_lpm": 10.0, "p10_bar": 80.0,
                       "p20_bar": 20.0, "repetitions": 1}], "conditions": table}
    with pytest.raises(PlanError, match=r"^plan\.toml: ") as e:
        parse_plan(data, "plan.toml")
    assert needle in str(e.value)


def test_a_rig_that_reads_no_oil_temperature_is_refused_for_a_plan_that_asks():
    rig = rig_config()
    check_plan_on_rig(load_plan(), rig)        # the shipped rig reads it over CAN
    blind = replace(rig, can=replace(rig.can, map={k: v for k, v in rig.can.map.items()
                                                   if k != OIL}))
    with pytest.raises(ConfigError) as e:
        check_plan_on_rig(load_plan(), blind)
    assert str(e.value).startswith(f"{rig.origin}: the plan's conditions.oil_temp_degc")
    assert "a can.map entry named oil_temp_degc" in str(e.value)
    no_cond = replace(load_plan(), conditions=replace(load_plan().conditions,
                                                      oil_temp_degc=None))
    check_plan_on_rig(no_cond, blind)          # a plan that does not ask: no need


def test_a_cold_rig_is_warmed_into_the_band_before_its_knock(tmp_path):
    rig = rig_config(oil_temp_degc=30.0, oil_warming_degc_per_min=300.0)
    r = run(first_case(2), rig, tmp_path / "out", report=False, rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.PASS, r.verdict.cause
    first, second = r.recordings
    with recordings.open(first) as rec:
        oil = rec.metadata[CONDITIONS_METADATA]
        kinds = [e.kind for e in rec.events]
        wait = next(e for e in rec.events if e.kind == "conditions_wait")
        armed = next(e for e in rec.events if e.kind == "armed")
    assert oil["source"] == "can GW_Aux.OilTemp"
    assert 36.0 <= oil[OIL] <= 37.5, oil      # armed as soon as the oil was in band
    assert re.fullmatch(r"oil at 30\.\d C; the plan asks 40 \+- 4 C", wait.message), \
        wait.message                          # the sensor reads within 0.5 K
    assert kinds.index("conditions_wait") < kinds.index("conditions_met") < \
        kinds.index("armed")
    assert armed.data[OIL] == pytest.approx(oil[OIL], abs=0.01)
    # the oil went on warming with the pump on, to the cooler's thermostat
    with recordings.open(second) as rec:
        later = rec.metadata[CONDITIONS_METADATA][OIL]
        assert "conditions_wait" not in [e.kind for e in rec.events]
    assert oil[OIL] < later <= 42.0 + 0.5    # the tank sensor reads within 0.5 K


def test_a_reading_within_its_uncertainty_of_the_edge_does_not_show_the_oil_inside(
        tmp_path):
    """Oil at 43.5 C, read 43.76 (the tank sensor's offset; its noise, 0.05 K rms, and the
    DBC's 0.1 K grid around that), 0.5 K its U95: inside 40 +- 4 C by the reading, not by
    more than its uncertainty (a reading would need to fall 4 sd to 43.5 to arm). The
    bench does not arm; with a sensor of 0.1 K the same oil is shown inside and the knock
    is fired."""
    rig = rig_config(oil_temp_degc=43.5, oil_warming_degc_per_min=0.0, oil_cooler_degc=90.0)
    assert rig.can.u95[OIL] == 0.5                      # the shipped rig states it
    plan = first_case(1)
    plan = replace(plan, conditions=replace(plan.conditions, oil_temp_timeout_s=1.0))
    r = run(plan, rig, tmp_path / "guard", report=False, rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.INCOMPLETE and not r.knocks
    assert re.search(r"oil at 43\.\d\d C, within its reading's uncertainty \(0\.5 K\) of "
                     r"the band's edge; the plan asks 40 \+- 4 C \(case V105_q10\)",
                     r.verdict.cause), r.verdict.cause
    better = replace(rig, can=replace(rig.can, u95={OIL: 0.1}))
    r = run(plan, better, tmp_path / "fine", report=False, rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.PASS, r.verdict.cause
    with recordings.open(r.recordings[0]) as rec:
        cond = rec.metadata[CONDITIONS_METADATA]
    assert cond[OIL_U95] == 0.1 and 43.5 < cond[OIL] <= 43.9 + 1e-9   # armed inside 43.9
    assert analyse(r.recordings[0]).oil_temp_u95_degc == 0.1     # summary.json says it


def test_plan_check_on_a_rig_says_what_the_oil_must_read():
    from tests.cli_helpers import cli_in_process

    r = cli_in_process("plan", "check", "fig4", "--rig", "sim")
    assert r.returncode == 0, r.stderr
    assert "  conditions on this rig: the oil read by can GW_Aux.OilTemp (U95 0.5 K); a " \
        "knock is armed only with it reading 40 +- 3.5 C" in r.stdout.splitlines()


def test_a_sensor_as_uncertain_as_the_band_is_refused_before_any_prompt():
    rig = rig_config()
    vague = replace(rig, can=replace(rig.can, u95={OIL: 4.0}))
    with pytest.raises(ConfigError) as e:
        check_plan_on_rig(load_plan(), vague)
    assert str(e.value).startswith(f"{rig.origin}: can.u95.oil_temp_degc: the oil "
                                   "reading's uncertainty (4 K) is no smaller than the "
                                   "plan's band (conditions.oil_temp_band_degc = 4 C")


def test_oil_that_leaves_the_band_stops_the_run_incomplete_naming_it(tmp_path):
    """No cooler: the oil runs away; the bench waits, then stops; never a PASS."""
    rig = rig_config(oil_warming_degc_per_min=240.0, oil_cooler_degc=90.0)
    plan = first_case(5)
    plan = replace(plan, conditions=replace(plan.conditions, oil_temp_timeout_s=1.0))
    r = run(plan, rig, tmp_path / "out", report=True, rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.INCOMPLETE
    assert "the oil did not come into the plan's band within 1 s: oil at" in \
        r.verdict.cause and "the plan asks 40 +- 4 C (case V105_q10)" in r.verdict.cause
    assert 0 < len(r.knocks) < 5
    run_json = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run_json["verdict"]["verdict"] == "INCOMPLETE"
    summary = json.loads((tmp_path / "out" / "report" / "summary.json").read_text())
    assert summary["verdict"] == "INCOMPLETE" and summary["overall_pass"] is False
    temps = [x["oil_temp_degc"] for x in summary["recordings"] if x["oil_temp_degc"]]
    assert {x["oil_temp_u95_degc"] for x in summary["recordings"] if x["oil_temp_degc"]} \
        == {0.5}
    assert temps == sorted(temps) and all(36.0 <= t <= 44.0 for t in temps), temps
    assert summary["cases"]["V105_q10"]["oil_temp_degc"] == [temps[0], temps[-1]]
    page = (tmp_path / "out" / "report" / "index.html").read_text()
    assert f"Oil at the knocks (when armed; the twin ran in it): {temps[0]:.1f} &ndash; " \
        f"{temps[-1]:.1f} &deg;C" in page


def test_an_oil_reading_that_does_not_come_stops_the_run_at_once(tmp_path):
    """The gateway's aux message silent (its pressures fine): the bench said "waiting for
    the oil: no oil temperature reading" for the plan's whole oil timeout (600 s) before
    it stopped. Warming is waited for; a reading that does not come is not."""
    from drivers.config import FaultConfig

    rig = rig_config([FaultConfig("can_data_silence", start_s=0.0, channel="oil_temp_degc")])
    plan = first_case(1)
    plan = replace(plan, conditions=replace(plan.conditions, oil_temp_timeout_s=30.0))
    r = run(plan, rig, tmp_path / "out", report=False, rrd=False, catalogue=False)
    assert r.outcome == "failed" and r.verdict.verdict is Verdict.INCOMPLETE, r.message
    assert "no oil temperature reading from can GW_Aux.OilTemp after 1.0 s (none came, or " \
           "the last is older than its data timeout): the plan's oil condition cannot be " \
           "shown met (case V105_q10)" in r.verdict.cause, r.verdict.cause
    with recordings.open(r.recordings[-1]) as rec:
        assert rec.metadata["prvbench.end"]["ended_s"] < 2.0     # not the 30 s timeout
        f = rec.can_frames
    assert not (f["arbitration_id"][f["rx"]] == 0x182).any()    # GW_Aux never sent
    assert (f["arbitration_id"][f["rx"]] == 0x180).any()        # GW_Pressures were


@pytest.fixture(scope="module")
def knock(tmp_path_factory):
    out = tmp_path_factory.mktemp("oil")
    r = run(first_case(1), rig_config(noise_run=3), out, report=False, rrd=False,
            catalogue=False)
    return r.recordings[0]


def test_a_knock_recorded_outside_the_band_or_without_a_reading_is_never_pass(
        knock, tmp_path):
    assert analyse(knock).judgement.verdict is Verdict.PASS
    hot = rewrite(knock, tmp_path / "hot.mcap", conditions={
        OIL: 46.3, "source": "can GW_Aux.OilTemp", "t_s": 1.0})
    a = analyse(hot)
    assert a.judgement.verdict is Verdict.FAIL
    assert "test condition not met at the knock: oil at 46.3 C; the plan asks 40 +- 4 C" \
        in a.problems
    with recordings.open(knock) as rec:
        md = dict(rec.metadata["prvbench.run"])
    blind = tmp_path / "blind.mcap"
    rewrite(knock, blind, conditions={OIL: None, "source": "none", "t_s": 1.0})
    assert "test condition not met at the knock: no oil temperature reading; the plan " \
        "asks 40 +- 4 C" in analyse(blind).problems
    # inside the band by the reading, not by more than the reading's uncertainty
    edge = {OIL: 43.7, OIL_U95: 0.5, "source": "can GW_Aux.OilTemp", "t_s": 1.0}
    assert "test condition not met at the knock: oil at 43.70 C, within its reading's " \
        "uncertainty (0.5 K) of the band's edge; the plan asks 40 +- 4 C" in \
        analyse(rewrite(knock, tmp_path / "edge.mcap", conditions=edge)).problems
    sharp = rewrite(knock, tmp_path / "sharp.mcap", conditions={**edge, OIL_U95: 0.2})
    assert analyse(sharp).judgement.verdict is Verdict.PASS
    with recordings.open(knock) as rec:
        assert rec.metadata[CONDITIONS_METADATA][OIL_U95] == 0.5     # the rig's, kept
    # a recording of a plan that asked nothing (an older one) is judged as before
    asked_nothing = rewrite(knock, tmp_path / "free.mcap", run_metadata={
        **md, "conditions": {**md["conditions"], OIL: None}}, conditions={
        OIL: 46.3, "source": "x", "t_s": 1.0})
    assert analyse(asked_nothing).judgement.verdict is Verdict.PASS
    # the plan asked, the recording holds no reading at all
    assert oil_problem(md["conditions"], None) == (
        "test condition not shown met: the recording holds no oil temperature at the "
        "knock (the plan asks 40 +- 4 C)")


def test_the_rigs_oil_carries_over_and_its_valve_follows_it():
    rig = rig_config(oil_temp_degc=30.0, oil_warming_degc_per_min=600.0)
    daq = open_daq(rig, speed="max")
    with daq:
        daq.write_line("dump", False)
        daq.write_line("pump", True)
        for _ in range(200):          # 2 s with the pump on: +20 K, held at 42
            daq.read()
        model = daq.model
        assert model.oil_temp_degc == pytest.approx(42.0)
        # the physics were taken again as the oil moved (within a step of it)
        assert abs(model._params_oil_degc - model.oil_temp_degc) <= 0.5
        want = true_world(load_parameters(), rig, model._params_oil_degc)
        assert model.true_params.si("fluid.mu") == pytest.approx(want.si("fluid.mu"))
        assert model.true_params.si("fluid.mu") < true_world(
            load_parameters(), rig, 30.0).si("fluid.mu") * 0.7
        plant = daq.plant_state()
    assert plant == {OIL: pytest.approx(42.0)}
    nxt = open_daq(rig, speed="max")
    nxt.configure_case(None, plant)       # the next case starts where this one left
    assert nxt.model.oil_temp_degc == pytest.approx(42.0)


def test_in_oil_scales_the_viscous_parameters_from_the_files_40_c():
    from sim.fluid import REFERENCE_DEGC, VISCOUS_PARAMETERS, in_oil, viscosity_ratio

    p = load_parameters()
    same = in_oil(p, REFERENCE_DEGC)
    cold = in_oil(p, 30.0)
    ratio = viscosity_ratio(30.0)
    assert 1.3 < ratio < 1.7          # ISO VG 46: ~46 cSt at 40 C, ~70 at 30 C
    for name in VISCOUS_PARAMETERS:
        assert same.si(name) == pytest.approx(p.si(name))
        assert cold.si(name) == pytest.approx(p.si(name) * ratio)
    assert cold.si("fluid.K") == p.si("fluid.K")     # the rest as in the file


def test_the_twin_runs_in_the_oil_measured_at_arm_and_agrees_better_there(tmp_path):
    """A rig at 36.5 C (12 % thicker oil than the file's): the twin taken to it at arm is
    closer to the measured p2V than the file's twin at 40 C, on the same knock."""
    import numpy as np

    from analysis.calibrate import load_target, simulate_target

    rig = rig_config(oil_temp_degc=36.5, oil_warming_degc_per_min=0.0, noise_run=5)
    r = run(first_case(1), rig, tmp_path / "out", report=False, rrd=False, catalogue=False)
    [rec_path] = r.recordings
    with recordings.open(rec_path) as rec:
        cond = rec.metadata[CONDITIONS_METADATA]
    assert cond[OIL] == pytest.approx(36.5, abs=0.5)     # the tank sensor: 0.5 K
    assert cond["twin_oil_temp_degc"] == pytest.approx(cond[OIL], abs=0.01)
    tg = load_target(str(rec_path))
    assert tg.oil_temp_degc == pytest.approx(cond[OIL], abs=0.01)
    params = load_parameters()
    at_arm = simulate_target(params, tg, tg.delay0)["p2v_bar"]
    at_40 = simulate_target(params, replace(tg, oil_temp_degc=None), tg.delay0)["p2v_bar"]
    meas = tg.meas["p2v_bar"]
    rmse_arm = float(np.sqrt(np.mean((meas - at_arm) ** 2)))
    rmse_40 = float(np.sqrt(np.mean((meas - at_40) ** 2)))
    print(f"p2V RMSE: twin in the oil at arm {rmse_arm:.3f} bar, at 40 C {rmse_40:.3f} bar")
    assert rmse_arm < 0.8 * rmse_40, (rmse_arm, rmse_40)


# -- the flow: the plan's q20, set by the technician on the flow regulator ---------------

# how far the simulated gateway's flow meter may read from the true flow near 10 l/min:
# its gain and zero bounds and 4 sigma of its noise
FLOW_METER_BOUND_LPM = (10 * READING_ERROR_BOUNDS["q_lpm"][0] + READING_ERROR_BOUNDS["q_lpm"][1]
                        + 4 * READING_NOISE_RMS["q_lpm"])


def test_a_flow_regulator_set_off_q20_is_no_steady_state(tmp_path):
    """Set 1 l/min low, every case was knocked at the wrong flow and judged against the
    twin at the plan's: a FAIL blamed on the valve's settling (or, nearer, a PASS of
    another test). Not steady: the run stops naming the regulator."""
    plan = first_case(1)
    plan = replace(plan, steady=replace(plan.steady, timeout_s=1.0))
    r = run(plan, rig_config(channel="t_flow_off", q20_error_lpm=-1.0), tmp_path,
            report=False, rrd=False, catalogue=False)
    assert r.outcome == "failed" and not r.knocks, r.message
    m = re.fullmatch(r"procedure failure: no steady state within 1 s: q_lpm = (\S+) l/min, "
                     r"expected 10 \+- 0\.4 l/min \(can GW_Aux\.Flow: set the flow "
                     r"regulator\) \(the band 0\.5 l/min less the reading's U95 0\.1 "
                     r"l/min\) \(case V105_q10\)", r.message)
    assert m, r.message
    assert float(m[1]) == pytest.approx(9.0, abs=FLOW_METER_BOUND_LPM), m[1]



def test_a_flow_inside_its_band_is_steady_and_recorded(tmp_path):
    r = run(first_case(1), rig_config(channel="t_flow_in", q20_error_lpm=-0.3), tmp_path,
            report=False, rrd=False, catalogue=False)
    assert r.outcome == "done" and len(r.knocks) == 1, r.message
    with recordings.open(r.recordings[0]) as rec:
        steady = next(e for e in rec.events if e.kind == "steady")
        kept = rec.metadata[CONDITIONS_METADATA]
    assert steady.data["q_lpm"] == pytest.approx(9.7, abs=FLOW_METER_BOUND_LPM)
    assert kept["q_lpm"] == pytest.approx(9.7, abs=FLOW_METER_BOUND_LPM) and \
        kept["flow_source"] == "can GW_Aux.Flow"


def test_a_rig_that_reads_no_flow_says_q20_is_unchecked_once(tmp_path):
    cfg = rig_config(channel="t_flow_none")
    cfg = replace(cfg, can=replace(cfg.can, map={k: v for k, v in cfg.can.map.items()
                                                 if k != "q_lpm"}))
    plan = load_plan()
    plan = replace(plan, cases=tuple(replace(c, repetitions=1) for c in plan.cases[:2]))
    r = run(plan, cfg, tmp_path, report=False, rrd=False, catalogue=False)
    assert r.outcome == "done" and len(r.knocks) == 2, r.message
    said = [w for w in r.warnings if "flow" in w]
    assert said == ["the flow is not checked against each case's q20: the rig reads no "
                    "q_lpm (a daq.channels or can.map entry)"], r.warnings


def test_the_flows_band_is_guarded_by_its_readings_uncertainty(tmp_path):
    """0.3 l/min off is inside the 0.5 l/min band, not inside it less a 0.4 l/min U95;
    a U95 as wide as the band is refused before the run."""
    cfg = rig_config(channel="t_flow_u95", q20_error_lpm=-0.3)
    plan = first_case(1)
    plan = replace(plan, steady=replace(plan.steady, timeout_s=1.0))
    cfg = replace(cfg, can=replace(cfg.can, u95={**cfg.can.u95, "q_lpm": 0.4}))
    r = run(plan, cfg, tmp_path / "a", report=False, rrd=False, catalogue=False)
    assert r.outcome == "failed" and not r.knocks
    m = re.match(r"procedure failure: no steady state within 1 s: q_lpm = (\S+) l/min, "
                 r"expected 10 \+- 0\.1 l/min \(can GW_Aux\.Flow: set the flow regulator\) "
                 r"\(the band 0\.5 l/min less the reading's U95 0\.4 l/min\)", r.message)
    assert m and float(m[1]) == pytest.approx(9.7, abs=FLOW_METER_BOUND_LPM), r.message
    wide = replace(cfg, can=replace(cfg.can, u95={**cfg.can.u95, "q_lpm": 0.5}))
    with pytest.raises(ConfigError, match=r"can\.u95\.q_lpm: the flow reading's uncertainty "
                                          r"\(0\.5 l/min at q20 = 10 l/min, case V105_q10\) "
                                          r"is no smaller than the plan's band"):
        check_plan_on_rig(plan, wide)


@pytest.mark.parametrize(("line", "where", "judged"), [
    ("q_lpm = 0.1\n", "can.u95.q_lpm", r"the steady state's flow band"),
    ("oil_temp_degc = 0.5\n", "can.u95.oil_temp_degc", r"the plan's oil condition"),
])
def test_a_real_rigs_condition_reading_that_states_no_uncertainty_is_refused(
        tmp_path, line, where, judged):
    """A lab's rig file without a sensor's U95 took the oil or the flow reading as exact:
    a reading at its band's edge showed the condition met where the sensor alone could
    put it. Refused on a rig that measures a valve, naming the entry; the simulated
    rig's own readings are not."""
    from pathlib import Path

    from drivers.config import load_rig_config
    from tests.rig_helpers import ni_rig

    text = Path(ni_rig(tmp_path).origin).read_text()
    assert text.count(line) == 1
    path = tmp_path / "bare.toml"
    path.write_text(text.replace(line, ""))
    with pytest.raises(ConfigError, match=rf"bare\.toml: {re.escape(where)}: the \S+ reading "
                                          rf"states no uncertainty \(0 or not given\), so "
                                          rf"{judged}"):
        check_plan_on_rig(load_plan(), load_rig_config(path))
    sim = rig_config()
    check_plan_on_rig(load_plan(), replace(sim, can=replace(sim.can, u95={})))
