"""The two solvers behind one advance protocol: accuracy and chunking."""

from __future__ import annotations

import numpy as np
import pytest

from sim import FastSolver, prepare
from sim import circuit as c


def test_fast_matches_reference_on_the_reference_case(reference_run, fast_run):
    assert np.array_equal(reference_run.t_s, fast_run.t_s)
    assert fast_run.t_s[-1] == pytest.approx(0.2)
    for name, tol in (("p1_bar", 0.3), ("p2v_bar", 0.3), ("x_mm", 0.005)):
        dev = np.max(np.abs(reference_run[name] - fast_run[name]))
        assert dev < tol, f"{name}: fast deviates {dev:.4g} from the reference"


def test_reference_is_tight(reference_run):
    assert reference_run.solver == "reference"
    assert reference_run["p2v_bar"].max() > 50.0  # the transient happened


def _solver(params, rate=10_000.0):
    _, ss, p, u = prepare(None, params)
    return FastSolver(p, ss.y, u, -0.01, rate)


def test_chunked_advance_equals_one_long_advance(params):
    one = _solver(params)
    one.knock(0.0)
    whole = one.advance(1500)
    chunked = _solver(params)
    rng = np.random.default_rng(7)
    parts = []
    while chunked.k < 1500:
        if chunked.t <= 0.0 < chunked.t + 0.002:
            chunked.knock(0.0)  # the knock arrives between chunks, before it happens
        parts.append(chunked.advance(min(int(rng.integers(1, 37)), 1500 - chunked.k)))
    y = np.concatenate([p.y for p in parts])
    assert np.array_equal(np.concatenate([p.index for p in parts]), whole.index)
    assert np.array_equal(y, whole.y)


def test_knock_in_the_past_is_refused(params):
    s = _solver(params)
    s.advance(200)
    with pytest.raises(ValueError, match="before the solver time"):
        s.knock(-0.0095)


def test_bad_arguments_name_themselves(params):
    _, ss, p, u = prepare(None, params)
    with pytest.raises(ValueError, match="rate_hz"):
        FastSolver(p, ss.y, u, 0.0, 0.0)
    with pytest.raises(ValueError, match="jac_every"):
        FastSolver(p, ss.y, u, 0.0, 1e4, jac_every=0)
    with pytest.raises(ValueError, match="jac_every_coarse"):
        FastSolver(p, ss.y, u, 0.0, 1e4, jac_every_coarse=0)
    with pytest.raises(ValueError, match="n_samples"):
        FastSolver(p, ss.y, u, 0.0, 1e4).advance(-1)


def test_repeated_knocks_return_to_the_operating_point(params):
    """Reopening the valve between knocks (a 10-knock run) stays stable and repeatable.

    The valve reopens over 50 ms, as a technician does: a 3 ms reopening drains V into
    cavitation, which the reference resolves but the fixed-step solver does not follow
    accurately (see sim/solvers/fast.py)."""
    s = _solver(params, rate=2000.0)
    peaks = []
    for _ in range(3):
        s.knock(s.t + 0.001)
        out = s.advance(400)           # 0.2 s closed
        peaks.append(out.y[:, c.P2V].max())
        s.set_valve(10e-3 / 60, s.t + 0.001, t_ramp=0.05)
        s.advance(1200)                # 0.6 s open again
    assert np.ptp(peaks) < 0.5e5       # same transient each time (Pa)
    assert s.y[c.P2V] == pytest.approx(20e5, abs=0.3e5)


@pytest.mark.parametrize(("volume_cm3", "q20_lpm"), [(105, 10), (105, 5), (250, 10),
                                                     (700, 10)])
def test_coarse_steps_keep_the_accuracy_in_every_fig4_fig6_case(params, volume_cm3,
                                                                q20_lpm):
    """The issue-14 bound: p2V within 0.1 bar and x within 2 um of Radau, while most
    samples take the coarse step and the knock runs on the fine one."""
    from sim import Case, ReferenceSolver

    _, ss, p, u = prepare(Case(volume_cm3=volume_cm3, q20_lpm=q20_lpm), params)
    runs = {}
    for cls in (FastSolver, ReferenceSolver):
        s = cls(p, ss.y, u, -0.01, 10_000.0)
        s.knock(0.0)
        runs[cls] = (s, s.advance(2100).y)
    fast, y = runs[FastSolver]
    y_ref = runs[ReferenceSolver][1]
    assert np.max(np.abs(y[:, c.P2V] - y_ref[:, c.P2V])) / 1e5 <= 0.1
    assert np.max(np.abs(y[:, c.X] - y_ref[:, c.X])) * 1e6 <= 2.0
    st = fast.stats
    assert st["coarse_samples"] > st["fine_samples"] > 0.02 * 10_000  # >= 20 ms fine
    assert st["rejected_samples"] > 0


def test_fine_only_equals_a_solver_without_coarse_steps(params):
    _, ss, p, u = prepare(None, params)
    a = FastSolver(p, ss.y, u, -0.01, 10_000.0, coarse_max_step=None)
    a.knock(0.0)
    ya = a.advance(300).y
    assert a.stats["coarse_samples"] == 0 and a.coarse_substeps == a.substeps
    b = FastSolver(p, ss.y, u, -0.01, 10_000.0, tol=1e-30)   # every coarse step rejected
    b.knock(0.0)
    yb = b.advance(300).y
    assert b.stats["coarse_samples"] == 0 and b.stats["rejected_samples"] > 0
    np.testing.assert_array_equal(ya, yb)


def test_precise_settings_follow_radau_closer_where_the_twin_takes_coarse_steps(params):
    """sim.solvers.fast.PRECISE (the simulated rig's plant, calibration) is not the
    twin's default: after the knock's first 60 ms, where most samples are coarse, it
    stays nearer the Radau reference, and takes fewer coarse samples to do so."""
    from sim import ReferenceSolver
    from sim.solvers.fast import PRECISE

    _, ss, p, u = prepare(None, params)
    runs = {}
    for name, cls, kw in (("twin", FastSolver, {}), ("precise", FastSolver, PRECISE),
                          ("radau", ReferenceSolver, {})):
        s = cls(p, ss.y, u, -0.01, 10_000.0, **kw)
        s.knock(0.0)
        runs[name] = (s, s.advance(2100).y)
    quiet = slice(700, None)           # t > 60 ms
    dev = {k: np.max(np.abs(runs[k][1][quiet, c.X] - runs["radau"][1][quiet, c.X]))
           for k in ("twin", "precise")}
    assert dev["precise"] < dev["twin"] <= 2e-6
    assert runs["precise"][0].stats["coarse_samples"] < runs["twin"][0].stats["coarse_samples"]


def test_the_kept_inverse_is_w_inverse_even_where_w_needs_pivoting():
    """The solver's small linear algebra against numpy: a W whose first pivot is zero
    (row exchange needed) and a W from the circuit's own Jacobian at the knock."""
    from sim.solvers.fast import GAMMA, _factor
    from sim.solvers.linalg import invert, mat_vec_t

    rng = np.random.default_rng(3)
    a = rng.normal(size=(c.N_STATE, c.N_STATE))
    a[0, 0] = 0.0
    inv_t = np.empty_like(a)
    invert(np.ascontiguousarray(a.T), inv_t)          # the transpose in: inverse^T out
    np.testing.assert_allclose(inv_t.T @ a, np.eye(c.N_STATE), atol=1e-12)
    x = rng.normal(size=c.N_STATE)
    out = np.empty(c.N_STATE)
    mat_vec_t(inv_t, x, out)
    np.testing.assert_allclose(out, np.linalg.solve(a, x), rtol=1e-10, atol=1e-12)

    _, ss, p, u = prepare()
    f0, _ = c.evaluate(0.0, ss.y, p, u)
    jac = np.zeros((c.N_STATE, c.N_STATE))
    c.jacobian(0.0, ss.y, p, u, f0, jac, c.STATE_SCALE.copy())
    h = 50e-6
    ref = np.array([p[c.K_TANK], 0.0, p[c.K_TANK], 1.0, 0.0])
    winv_t = np.empty_like(jac)
    _factor(np.empty_like(jac), jac, ref, GAMMA * h, winv_t)
    w = np.eye(c.N_STATE) - GAMMA * h * jac
    # W mixes Pa with m: judged against LAPACK's inverse and its own rounding
    lapack = np.linalg.inv(w)
    ours = np.abs(winv_t.T @ w - np.eye(c.N_STATE)).max()
    theirs = np.abs(lapack @ w - np.eye(c.N_STATE)).max()
    assert ours <= 10 * theirs + 1e-12, (ours, theirs)
    np.testing.assert_allclose(winv_t.T, lapack, rtol=1e-8, atol=1e-10 * np.abs(lapack).max())
