"""The twin's structure (spring chamber at port-T pressure, a vacuum bound), its fit to the
paper at the centre of the bands, the features that are not knife edges, and the fast
solver's accuracy in every Fig.4/Fig.6 case."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim import Case, simulate
from sim import circuit as c
from sim.acceptance import case_features, headline_rows, two_way_compliance
from sim.features import relief_episode, settling_time
from sim.simulation import prepare

FIG_CASES = {"V105_q10": Case(volume_cm3=105, q20_lpm=10),
             "V250_q10": Case(volume_cm3=250, q20_lpm=10),
             "V700_q10": Case(volume_cm3=700, q20_lpm=10),
             "V105_q5": Case(volume_cm3=105, q20_lpm=5)}


def test_the_spring_chamber_pressure_acts_on_the_spool(params):
    """Eq. 2 with the spring chamber drained to T: d(spool acceleration)/d p3 = -A_k/m,
    and at the operating point the forces balance with p3 in them."""
    _, ss, p, u = prepare(Case(), params)
    dy, _ = c.evaluate(-1.0, ss.y, p, u)
    assert abs(dy[c.V]) < 1e-3          # spool at rest: the solved state balances
    y = ss.y.copy()
    y[c.P3] += 1e5                       # +1 bar in the spring chamber
    dy3, _ = c.evaluate(-1.0, y, p, u)
    a_k = math.pi / 4 * params.si("prv.d_k") ** 2
    assert (dy3[c.V] - dy[c.V]) / 1e5 == pytest.approx(-a_k / p[c.M_EFF], rel=1e-6)


@pytest.mark.parametrize("name", [*FIG_CASES, "two_way"])
def test_no_pressure_falls_below_minus_one_bar(params, name):
    case = Case(volume_cm3=105, q20_lpm=10, two_way=True) if name == "two_way" else \
        FIG_CASES[name]
    r = simulate(case, params, duration_s=0.3, rate_hz=20_000)
    for sig in ("p1_bar", "p2_bar", "p2v_bar", "p3_bar"):
        assert r[sig].min() >= -1.0, (name, sig, r[sig].min())


@pytest.fixture(scope="module")
def feats(params):
    return case_features(params)


def test_every_row_is_within_half_of_its_half_band(feats):
    for row in headline_rows(feats):
        if row.id in ("H8", "H10"):          # pass/fail rows, not a distance
            assert row.passed, row.id
            continue
        centre, half = (row.lo + row.hi) / 2, (row.hi - row.lo) / 2
        assert abs(row.twin - centre) <= 0.5 * half, (row.id, row.twin, centre, half)


def test_the_fixed_parameters_are_not_fitted(params):
    fitted = set(params.meta["fit"]["parameters"])
    assert "prv.m" not in fitted and "prv.theta2" not in fitted
    assert params["prv.m"].source == "derived" and params["prv.theta2"].source == "assumed"
    assert 1e-6 <= params.si("prv.V_A") <= 8e-6            # a plausible NG6 body volume


def test_h13_full_circuit_reason_is_quantified(params, feats):
    comp = two_way_compliance(params)
    r_ln = params.si("load.r_throttle") * math.log(63 / 30)
    # the spool's spring alone discharges more slowly than the paper's estimate
    assert r_ln * comp["spool spring"] > 0.95
    lumped = r_ln * sum(comp.values())
    assert feats["twoway"]["decay_s"] == pytest.approx(lumped, rel=0.25)


@pytest.mark.parametrize("name", list(FIG_CASES))
def test_fast_solver_follows_radau_in_every_fig4_fig6_case(params, name):
    case = FIG_CASES[name]
    ref = simulate(case, params, duration_s=0.1, rate_hz=10_000, solver="reference")
    fast = simulate(case, params, duration_s=0.1, rate_hz=10_000, solver="fast")
    assert np.max(np.abs(fast["p2v_bar"] - ref["p2v_bar"])) <= 0.1
    assert np.max(np.abs(fast["x_mm"] - ref["x_mm"])) * 1e3 <= 2.0


def test_settling_with_hysteresis_does_not_jump_on_a_grazing_overshoot():
    t = np.linspace(0, 0.1, 2001)
    base = 30 + 30 * np.exp(-t / 0.004) * np.cos(2 * np.pi * 60 * t)
    # a late bump whose height sweeps through the band's edge (1.5 bar)
    times = []
    for h in np.linspace(1.3, 1.7, 9):
        y = base + h * np.exp(-((t - 0.05) / 0.003) ** 2)
        times.append(settling_time(t, y, 30.0, 1.5))
    # without hysteresis the time would jump by ~0.03 s as the bump crosses 1.5 bar; with
    # it, a bump inside (1 + 0.2) band never counts: one settling time for all heights
    assert max(times) - min(times) < 1e-9, times
    no_hyst = [settling_time(t, base + h * np.exp(-((t - 0.05) / 0.003) ** 2), 30.0, 1.5,
                             hysteresis=0.0) for h in (1.3, 1.7)]
    assert no_hyst[1] - no_hyst[0] > 0.02          # the knife edge it removes
    assert settling_time(t, np.full_like(t, 30.0), 30.0, 1.5) == 0.0


def test_the_relief_episode_ends_at_its_first_downward_crossing():
    t = np.linspace(0, 0.1, 1001)
    x = np.where(t < 0.02, 0.3, -0.05)            # first episode: 0 .. 20 ms
    x = np.where((t > 0.06) & (t < 0.065), 0.12, x)   # a creep back into relief later
    x[:5] = -0.5
    start, end = relief_episode(t, x, 0.1)
    assert 0.0 < start < 0.001 and end == pytest.approx(0.02, abs=2e-4)
