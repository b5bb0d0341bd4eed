"""A transducer drifting too slowly for the interlock to trip is seen in the report: the
DAQ - CAN difference before each knock, knock after knock, in summary.json and on the
page (analysis.redundancy)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import recordings
from analysis.redundancy import STEADY_BEFORE_S, steady_agreement
from bench.run import run
from drivers.config import FaultConfig, load_rig_config
from drivers.health import drift_tolerance, drift_tolerance_of
from tests.plan_helpers import first_case
from tests.rig_helpers import rig_config

DRIFT_V_PER_S = 0.02                 # on p2V's 10 bar/V: 0.2 bar/s, under the trip
BAR_PER_V = 10.0


@pytest.fixture(scope="module")
def drifting(tmp_path_factory):
    rig = rig_config([FaultConfig("drift", start_s=0.5, channel="p2v_bar",
                                  magnitude=DRIFT_V_PER_S)], channel="t_daq_vs_can")
    r = run(first_case(3), rig, tmp_path_factory.mktemp("drift"), rrd=False,
            catalogue=False)
    assert r.outcome == "done", r.message      # never tripped: the drift stayed small
    return r


def test_the_report_shows_a_drift_the_interlock_did_not_trip_on(drifting):
    s = json.loads((drifting.report.parent / "summary.json").read_text())
    recs = sorted(s["recordings"], key=lambda x: x["repetition"])
    assert len(recs) == 3
    diff = [x["daq_vs_can"]["p2v_bar"]["difference"] for x in recs]
    t_knock = []
    for x in recs:
        with recordings.open(x["path"]) as rec:
            t_knock.append(next(e.data["t_knock_s"] for e in rec.events
                                if e.kind == "knock_detected"))
    # the DAQ reads high by the drift's rate times the time since it began
    slope = np.polyfit(t_knock, diff, 1)[0]
    assert slope == pytest.approx(DRIFT_V_PER_S * BAR_PER_V, rel=0.25), (t_knock, diff)
    assert diff[2] - diff[0] > 0.1
    # p1 is not drifting: its difference stays where it was (the transducers' own errors)
    p1 = [x["daq_vs_can"]["p1_bar"]["difference"] for x in recs]
    assert max(p1) - min(p1) < 0.05
    # how far toward the trip: the interlock's own drift tolerance, from the recording
    tol = [x["daq_vs_can"]["p2v_bar"]["tolerance"] for x in recs]
    assert tol == [drift_tolerance(ch) for ch in load_rig_config("sim").channels
                   if ch.name == "p2v_bar"] * 3 == [2.0] * 3
    share = [x["daq_vs_can"]["p2v_bar"]["share"] for x in recs]
    assert share == pytest.approx([abs(d) / 2.0 for d in diff])
    case = s["cases"]["V105_q10"]["daq_vs_can"]["p2v_bar"]
    assert (case["first"], case["last"]) == (diff[0], diff[2])
    assert case["max_share"] == max(share) < 1.0          # it never reached the trip
    page = drifting.report.read_text()
    assert (f"p2V {diff[0]:+.3g} (first knock) .. {diff[2]:+.3g} (last) bar (at most "
            f"{100 * max(share):.0f} % of its 2 bar)") in page


def test_steady_agreement_uses_only_the_steady_window_before_the_knock():
    lo, hi = 0.5 + STEADY_BEFORE_S[0], 0.5 + STEADY_BEFORE_S[1]     # knock at 0.5 s
    t = np.arange(0.0, 1.0, 1e-4)
    daq = np.where(t <= hi, 20.0, 60.0) + np.where(t < lo - 1e-3, 5.0, 0.0)
    tc = np.arange(0.0, 1.0, 1e-3)
    can = np.where(tc <= hi, 19.9, 59.0)
    out = steady_agreement({"p2v_bar": (t, daq)}, {"p2v_bar": (tc, can)}, 0.5)
    assert out["p2v_bar"]["difference"] == pytest.approx(0.1)   # the window alone
    # too few CAN values in the window: nothing is stated rather than a guess
    few = steady_agreement({"p2v_bar": (t, daq)}, {"p2v_bar": (tc[::60], can[::60])}, 0.5)
    assert few == {}


def test_the_drift_tolerance_from_a_recordings_calibration_is_the_interlocks():
    for ch in load_rig_config("sim").channels:       # one definition, two inputs
        assert drift_tolerance_of(ch.calibration.coeffs, (ch.min_v, ch.max_v)) == \
            drift_tolerance(ch), ch.name
    out = steady_agreement({"p1_bar": (np.array([0.0, 0.49]), np.array([81.0, 81.0]))},
                           {"p1_bar": (np.array([0.485, 0.49, 0.495]), np.full(3, 80.0))},
                           0.5, {"p1_bar": 5.0})
    assert out["p1_bar"]["share"] == pytest.approx(0.2)
