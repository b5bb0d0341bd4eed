"""Transient features on synthetic signals with known answers, with and without noise,
and the comparison metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.compare import feature_errors, metric_checks, residual, signal_metrics
from analysis.features import aggregate, knock_features

RATE = 10_000.0
TAU, F = 0.012, 40.0     # decay and ringing of the synthetic p2V


def synthetic(noise: float = 0.0, seed: int = 0):
    t = np.arange(-0.02, 0.25, 1 / RATE)
    post = t >= 0
    p2v = np.where(post, 30.0 - 10.0 * np.exp(-t / TAU) * np.cos(2 * np.pi * F * t) +
                   30.0 * np.exp(-t / 0.004) * (1 - np.exp(-t / 0.002)), 20.0)
    p1 = np.where(post, 88.0 - 8.0 * np.exp(-t / 0.02) + 3.0 * np.sin(2 * np.pi * 25 * t) *
                  np.exp(-t / 0.03), 80.0)
    # x: -0.75 mm, ramp to +0.35 mm at 11 ms, back to 0 at 30 ms, then 0.
    x = np.interp(t, [-1, 0, 0.011, 0.030, 1], [-0.75, -0.75, 0.35, 0.0, 0.0])
    rng = np.random.default_rng(seed)
    if noise:
        p2v = p2v + rng.normal(0, noise, t.size)
        p1 = p1 + rng.normal(0, noise, t.size)
        x = x + rng.normal(0, noise * 0.01, t.size)
    return t, p1, p2v, x


def truth():
    """The exact answers, from the formulas on a 1 MS/s grid (not from the feature code)."""
    t = np.arange(0, 0.25, 1e-6)
    p2v = 30.0 - 10.0 * np.exp(-t / TAU) * np.cos(2 * np.pi * F * t) + \
        30.0 * np.exp(-t / 0.004) * (1 - np.exp(-t / 0.002))
    p2e = 30.0
    out = np.flatnonzero(np.abs(p2v - p2e) > 0.05 * p2e)
    p1 = 88.0 - 8.0 * np.exp(-t / 0.02) + 3.0 * np.sin(2 * np.pi * 25 * t) * np.exp(-t / 0.03)
    return {"p2v_max_bar": p2v.max(), "t_p2v_max_s": t[p2v.argmax()],
            "settled_s": t[out[-1]], "p2v_before_bar": 20.0, "p1_before_bar": 80.0,
            "p1_swing_bar": p1.max() - min(p1.min(), 80.0),
            "t_x_zero_s": 0.75 / 1.1 * 0.011, "t_relief_start_s": 0.85 / 1.1 * 0.011,
            "t_relief_end_s": 0.011 + 0.25 / 0.35 * 0.019, "x_max_mm": 0.35}


@pytest.mark.parametrize(("noise", "tol_bar", "tol_s"), [(0.0, 0.35, 0.0004), (0.3, 0.5, 0.001)])
def test_features_match_the_known_answers(noise, tol_bar, tol_s):
    t, p1, p2v, x = synthetic(noise)
    f = knock_features(t, p1, p2v, x, rate_hz=RATE, l0_mm=0.1, p20_bar=20.0)
    ref = truth()
    assert f["p2v_max_bar"] == pytest.approx(ref["p2v_max_bar"], abs=tol_bar)
    assert f["t_p2v_max_s"] == pytest.approx(ref["t_p2v_max_s"], abs=tol_s)
    assert f["p2e_bar"] == pytest.approx(30.0, abs=0.15)
    assert f["static_error_bar"] == pytest.approx(10.0, abs=0.15)
    assert f["settled_s"] == pytest.approx(ref["settled_s"], abs=0.002)
    assert f["p2v_before_bar"] == pytest.approx(20.0, abs=0.1)
    assert f["p1_before_bar"] == pytest.approx(80.0, abs=0.1)
    assert f["p1_swing_bar"] == pytest.approx(ref["p1_swing_bar"], abs=0.6)
    for k in ("t_x_zero_s", "t_relief_start_s", "t_relief_end_s"):
        assert f[k] == pytest.approx(ref[k], abs=tol_s), k
    assert f["x_max_mm"] == pytest.approx(0.35, abs=0.01)
    assert f["overshoot_bar"] == pytest.approx(f["p2v_max_bar"] - f["p2e_bar"])


def test_filtering_beats_the_single_highest_sample():
    t, p1, p2v, x = synthetic(noise=0.5, seed=3)
    ref = truth()["p2v_max_bar"]
    f = knock_features(t, p1, p2v, x, rate_hz=RATE)
    assert abs(f["p2v_max_bar"] - ref) < 0.5 < abs(p2v.max() - ref)


def test_aggregate_over_repetitions():
    rows = [{"p2v_max_bar": v} for v in (55.0, 56.0, 57.0)] + [{"p2v_max_bar": math.nan}]
    agg = aggregate(rows)["p2v_max_bar"]
    assert agg["mean"] == 56.0 and agg["std"] == pytest.approx(1.0) and agg["n"] == 3
    assert agg["unit"] == "bar"


def test_comparison_metrics():
    m = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    tw = m - 0.5
    assert np.allclose(residual(m, tw), 0.5)
    s = signal_metrics(m, tw)
    assert s["rmse"] == pytest.approx(0.5) and s["max_error"] == pytest.approx(0.5)
    assert s["nrmse"] == pytest.approx(0.5 / 4.0) and s["n"] == 5
    errs = feature_errors({"p2v_max_bar": 56.0, "x_max_mm": 0.5, "p2e_bar": 30.0},
                          {"p2v_max_bar": 55.0, "x_max_mm": 0.35, "p2e_bar": math.nan},
                          {"p2v_max_bar": 2.0, "x_max_mm": 0.08})
    assert errs["p2v_max_bar"]["passed"] is True and errs["p2v_max_bar"]["error"] == 1.0
    assert errs["x_max_mm"]["passed"] is False
    assert errs["p2e_bar"]["passed"] is None           # no twin value, no tolerance
    chk = metric_checks({"p2v_bar": s}, {"rmse_p2v_bar": 0.4, "p2v_max_bar": 2.0})
    assert chk == {"rmse_p2v_bar": {"value": 0.5, "tolerance": 0.4, "passed": False}}


@pytest.mark.parametrize("case", [{}, {"volume_cm3": 700.0}, {"q20_lpm": 5.0}],
                         ids=["V105_q10", "V700_q10", "V105_q5"])
def test_settling_and_p1_swing_hold_still_under_sensor_noise(case):
    """The twin's knock with 15 mV of transducer noise (0.15 bar on p2V's 100 bar
    sensor, 0.375 bar on p1's 250 bar one), 40 draws: the settling time does not jump
    between near-band excursions, and p1's swing does not take on the noise's own
    peak-to-peak (it grew +0.27 bar at this noise when it was max - min)."""
    from sim import Case, simulate

    rate = 9600.0
    r = simulate(Case(**case), duration_s=0.2, pre_s=0.02, rate_hz=rate)
    t, p1, p2v = r.t_s, r.signals["p1_bar"], r.signals["p2v_bar"]
    clean = knock_features(t, p1, p2v, None, rate_hz=rate)
    settle, swing = [], []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        f = knock_features(t, p1 + rng.normal(0, 0.375, t.size),
                           p2v + rng.normal(0, 0.15, t.size), None, rate_hz=rate)
        settle.append(f["settled_s"] - clean["settled_s"])
        swing.append(f["p1_swing_bar"] - clean["p1_swing_bar"])
    settle, swing = np.abs(settle), np.asarray(swing)
    assert np.median(settle) < 0.001 and settle.max() < 0.003, settle.max()
    assert abs(swing.mean()) < 0.1 and abs(swing.mean()) < 0.6 * swing.std(), swing.mean()


def test_x_sampled_later_in_the_scan_has_its_own_times():
    """x converted 41.7 us after p2V in a multiplexed scan: its samples are of a later
    moment, so its crossing times are the truth's only on its own times."""
    after = 41.7e-6
    t, p1, p2v, _ = synthetic()
    x = np.interp(t + after, [-1, 0, 0.011, 0.030, 1], [-0.75, -0.75, 0.35, 0.0, 0.0])
    ref = truth()
    own = knock_features(t, p1, p2v, x, rate_hz=RATE, l0_mm=0.1, p20_bar=20.0,
                         x_after_s=after)
    shared = knock_features(t, p1, p2v, x, rate_hz=RATE, l0_mm=0.1, p20_bar=20.0)
    for k in ("t_x_zero_s", "t_relief_start_s", "t_relief_end_s"):
        assert own[k] == pytest.approx(ref[k], abs=5e-6), k
        assert shared[k] == pytest.approx(ref[k] - after, abs=5e-6), k
