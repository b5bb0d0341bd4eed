"""The operating point before the knock is solved, and it balances the pump flow."""

from __future__ import annotations

import numpy as np
import pytest

from sim import Case, prepare
from sim import circuit as c
from sim.derived import derive
from sim.steady_state import SteadyStateError, solve_steady_state
from sim.units import BAR, LPM, MM


def test_reference_point_is_the_papers(params):
    d, ss, _, _ = prepare(Case(), params)
    assert ss.y[c.X] == pytest.approx(-0.75 * MM, abs=1e-9)   # x0
    assert ss.y[c.P2V] == pytest.approx(20 * BAR, abs=1.0)    # p20
    assert ss.y[c.P1] == pytest.approx(80 * BAR, abs=1.0)     # p10
    assert ss.q2 == pytest.approx(10 * LPM, rel=1e-9)         # q20
    assert ss.q_rv == pytest.approx(30 * LPM, rel=1e-9)
    # The solved spring pre-deformation is the paper's s0 = A_k p2e / c.
    assert ss.s0 == pytest.approx(d.s0_nominal, rel=1e-9)
    assert ss.y[c.V] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("case", [
    Case(), Case(volume_cm3=700), Case(q20_lpm=5), Case(p10_bar=90, p20_bar=25),
    Case(two_way=True), Case(t1_ms=6),
])
def test_pump_flow_balances(params, case):
    d, ss, p, u = prepare(case, params)
    dy, aux = c.evaluate(-1.0, ss.y, p, u)
    assert ss.balance_error < 1e-9                       # q0 = q_rv + q2
    assert d.q0 == pytest.approx(aux[c.QRV] + aux[c.Q1] - aux[c.Q3], rel=1e-9)
    assert ss.y[c.P2V] == pytest.approx(d.p20, abs=1.0)
    assert ss.y[c.P1] == pytest.approx(d.p10, abs=1.0)
    assert max(abs(dy * 1e-3 / c.STATE_SCALE)) < 1e-6    # a true equilibrium


def test_p1_constant_case_has_no_relief_flow(params):
    _, ss, _, _ = prepare(Case(p1_constant=True), params)
    assert ss.q_rv == 0.0 and ss.y[c.P1] == pytest.approx(80 * BAR)


def test_impossible_setpoint_is_a_clear_error(params):
    # p20 above p10: the reducing valve cannot deliver it.
    with pytest.raises(SteadyStateError, match="no operating point"):
        solve_steady_state(derive(params, Case(p20_bar=95)))


@pytest.mark.parametrize("case", [Case(), Case(volume_cm3=700, q20_lpm=5),
                                  Case(p1_constant=True), Case(p10_bar=60, p20_bar=30)])
def test_the_compiled_newton_finds_minpacks_operating_point(params, case, monkeypatch):
    """The fast path (a compiled Newton iteration) solves the same equations to the same
    point as scipy's MINPACK hybr, its fallback, started where it starts."""
    from scipy.optimize import root

    import sim.steady_state as st

    d = derive(params, case)
    ss = solve_steady_state(d)
    seen = {}
    real = st._newton

    def spy(z, *args):
        seen["z0"], seen["args"] = z.copy(), args
        seen["solved"] = real(z, *args)
        return seen["solved"]

    monkeypatch.setattr(st, "_newton", spy)
    assert solve_steady_state(d).y.tobytes() == ss.y.tobytes()
    assert seen["solved"]                    # Newton did it, not the fallback
    *args, r = seen["args"]

    def residual(z):
        st._residual(z, *args, r)
        return r.copy()

    sol = root(residual, seen["z0"], method="hybr", options={"xtol": 1e-13})
    st._residual(sol.x, *args, r)
    y_hybr = args[2].copy()                  # y_try, left at hybr's solution
    assert np.max(np.abs(r)) < 1e-6
    assert np.max(np.abs(ss.y - y_hybr) / c.STATE_SCALE) < 1e-9
