"""A tolerance is proven met only with the measurement's uncertainty inside it: a knock
whose error sits within its transducer's uncertainty of the tolerance's edge is not a
PASS. The uncertainty comes from the datasheet the recording carries."""

from __future__ import annotations

import math

import pytest

import recordings
from analysis.knock import analyse
from analysis.uncertainty import feature_u95
from analysis.verdict import Verdict
from bench.run import run
from tests.plan_helpers import first_case
from tests.recording_helpers import rewrite
from tests.rig_helpers import rig_config

MD = {"transducers": {"p2v_bar": {"gain_u95": 0.005, "offset_u95_v": 0.01,
                                  "bandwidth_hz": 4000.0, "order": 2, "damping": 0.5,
                                  "bandwidth_u95": 0.25}},
      "calibrations": {"p2v_bar": {"coeffs": [0.0, 10.0]}}}       # 10 bar per V


def test_each_kind_of_feature_takes_what_enters_it():
    f = {"p2v_max_bar": 60.0, "overshoot_bar": 30.0, "p2e_bar": 30.0,
         "static_error_bar": 10.0, "settled_s": 0.035}
    # a level: gain on the value and the offset (0.01 V at 10 bar/V), root-sum-square
    assert feature_u95("p2v_max_bar", f, MD, 9600.0) == pytest.approx(math.hypot(0.3, 0.1))
    # a span: the offset cancels
    assert feature_u95("overshoot_bar", f, MD, 9600.0) == pytest.approx(0.15)
    # p2e - p20: the gain acts on the pressure measured, p2e, not on the difference
    assert feature_u95("static_error_bar", f, MD, 9600.0) == pytest.approx(
        math.hypot(0.15, 0.1))
    # a time: a sample period and the delay's uncertainty (2 zeta / omega, 25 %)
    delay = 2 * 0.5 / (2 * math.pi * 4000.0)
    assert feature_u95("settled_s", f, MD, 9600.0) == pytest.approx(
        math.hypot(1 / 9600.0, 0.25 * delay))
    # nothing known, nothing claimed: no datasheet, a feature not measured
    assert feature_u95("p2v_max_bar", f, {}, 9600.0) == 0.0
    assert feature_u95("p2v_max_bar", {"p2v_max_bar": math.nan}, MD, 9600.0) == 0.0


def test_an_error_within_the_uncertainty_of_the_edge_is_not_a_pass(tmp_path):
    r = run(first_case(1), rig_config(), tmp_path / "run", report=False, rrd=False,
            catalogue=False)
    [rec] = r.recordings
    e = analyse(rec).feature_errors["p2v_max_bar"]
    err, u = abs(e["error"]), e["u95"]
    assert u > 0.2                                   # the shipped datasheet: ~0.3 bar

    def judged(tol: float, path=rec):
        return analyse(path, tolerances={"p2v_max_bar": tol}).judgement

    inside = judged(err + 2 * u)
    assert inside.verdict is Verdict.PASS, inside.line()
    edge = judged(err + u / 2)          # |error| under the tolerance, but not by U
    assert edge.verdict is Verdict.FAIL
    assert f"p2v_max_bar error {e['error']:.4g} + uncertainty {u:.4g} exceeds" in edge.cause
    # without a datasheet nothing is known of the transducer: no guard band, as before
    with recordings.open(rec) as f:
        md = dict(f.metadata["prvbench.run"])
    bare = tmp_path / "bare.mcap"
    rewrite(rec, bare, run_metadata={**md, "transducers": {}})
    assert judged(err + u / 2, bare).verdict is Verdict.PASS


def test_the_report_shows_the_guard_band_each_feature_was_judged_with(tmp_path):
    import json

    r = run(first_case(2), rig_config(), tmp_path / "run", rrd=False, catalogue=False)
    summary = json.loads((r.report.parent / "summary.json").read_text())
    cmp = summary["cases"]["V105_q10"]["comparison"]
    us = [analyse(p).feature_errors["p2v_max_bar"]["u95"] for p in r.recordings]
    assert cmp["p2v_max_bar"]["u95"] == pytest.approx(max(us)) and max(us) > 0.2
    assert "measurement uncertainty U95" in r.report.read_text()


def test_a_rigs_reading_uncertainty_is_the_datasheets_as_the_report_takes_it():
    """One formula for a reading's U95: the rig's (test conditions) and the recording's
    datasheet (the features' guard bands) agree for the same transducer."""
    import pytest

    from analysis.uncertainty import datasheet
    from drivers.calibration import level_u95
    from drivers.config import load_rig_config

    rig = load_rig_config("sim")
    ch = rig.channel("p2v_bar")
    md = {"transducers": {"p2v_bar": {"gain_u95": ch.transducer.gain_u95,
                                      "offset_u95_v": ch.transducer.offset_u95_v}},
          "calibrations": {"p2v_bar": {"coeffs": list(ch.calibration.coeffs)}}}
    t = datasheet(md, "p2v_bar")
    for value in (20.0, 58.0):
        assert rig.reading_u95("p2v_bar", value, "daq") == pytest.approx(
            level_u95(value, t["gain_u95"], t["offset_u95"]))
    # 0.5 % of 20 bar and 10 mV of a 10 bar/V transducer: 0.14 bar
    assert rig.reading_u95("p2v_bar", 20.0, "daq") == pytest.approx(0.1414, abs=1e-4)
    assert rig.reading_u95("oil_temp_degc", 40.0, "can") == 0.5
