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
