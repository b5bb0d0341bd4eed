"""Drift and wear: a control chart per valve, case and headline feature over its runs.

Each run contributes the mean of its knocks of the case. The chart's centre and sigma
come from the valve's first ``baseline`` runs (or, with ``population=True``, from the
first runs of every valve of its type); sigma is never taken below the feature's
repeatability floor (:data:`SIGMA_FLOOR`), so a valve that repeats to the last digit on
the simulated rig does not alarm on nothing. After the baseline each run is tested by an
EWMA chart (lambda 0.2, L = 3) and the Western Electric rules on the standardised value:

    WE1  one point beyond 3 sigma
    WE2  two of three beyond 2 sigma on one side
    WE3  four of five beyond 1 sigma on one side
    WE4  eight in a row on one side

Sigma from five runs is uncertain too: the chart takes its 90 % upper confidence bound.
A centre estimated from five runs is itself uncertain (sigma / sqrt(5)), and the rules
assume it is known: so the standardised value uses sigma sqrt(1 + 1/N), the EWMA's limit
adds the centre's variance, and "on one side" for WE3 and WE4 means beyond two standard
errors of the centre (else an unlucky baseline makes eight in a row likely on an
unchanged valve: in tests/test_catalogue.py's 20 unchanged runs, one of the five charts
alarmed by WE4 before this correction, none after).

A signal of drift names the valve, case, feature, rule and the run where it started.

The charts hold each feature's error against the twin (measured - twin, the twin run in
the oil each knock was fired in), not the measured value: the oil's temperature moves
the valve's transient within the plan's band (on the simulated rig, 36.5 against
43.5 C: p2V,max 61.9 against 57.5 bar, 44 sigma floors; its error 0.44 against 0.40
bar), and a chart of measured values calls that wear. An error is against one twin:
only the runs judged against the valve's latest twin parameter set are charted (a
calibrated ``--params`` file starts a new baseline).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from analysis.catalogue.store import HEADLINE, Catalogue

LAMBDA = 0.2
CHARTED = "error"      # measured - twin in the knock's oil (module docstring)
L_EWMA = 3.0
# Repeatability of each feature (its unit): below this a change is not wear.
SIGMA_FLOOR = {"p2v_max_bar": 0.1, "p2e_bar": 0.05, "settled_s": 0.0005,
               "t_x_zero_s": 0.0001, "relief_span_s": 0.0005}


@dataclass(frozen=True)
class DriftSignal:
    valve: str
    case_id: str
    feature: str
    rule: str
    run_uid: str          # where it started
    run_index: int        # 1-based position in the valve's runs of this case
    value: float
    centre: float
    sigma: float

    def line(self) -> str:
        return (f"{self.valve} {self.case_id} {self.feature} (measured - twin): {self.rule} "
                f"from run "
                f"{self.run_index} ({self.run_uid[:12]}): {self.value:.5g} vs centre "
                f"{self.centre:.5g} +- {self.sigma:.3g} (1 sigma)")


MIN_BASELINE = 2      # runs: a sigma needs two


def we_rules(z: np.ndarray, start: int, side: float = 0.0) -> list[tuple[int, str]]:
    """(first index, rule) of each Western Electric rule that fires from ``start`` on;
    ``side``: the dead band around the centre for WE3 and WE4 (its uncertainty)."""
    hits = []
    for i in range(start, len(z)):
        if abs(z[i]) > 3:
            hits.append((i, "WE1: beyond 3 sigma"))
            break
    for rule, n, k, lim in (("WE2: 2 of 3 beyond 2 sigma", 3, 2, 2.0),
                            ("WE3: 4 of 5 beyond 1 sigma", 5, 4, 1.0 + side),
                            ("WE4: 8 in a row on one side", 8, 8, side)):
        for i in range(max(start, n - 1), len(z)):
            w = z[i - n + 1:i + 1]
            if (w > lim).sum() >= k or (w < -lim).sum() >= k:
                first = i - n + 1 + int(np.argmax(np.abs(w) > lim))
                hits.append((max(first, start), rule))
                break
    return hits


def ewma_signal(x: np.ndarray, centre: float, sigma: float, start: int,
                centre_var: float = 0.0) -> int | None:
    """First index where the EWMA leaves its limits; ``centre_var``: the variance of the
    estimated centre, in sigma^2 (1 / N for a baseline of N runs)."""
    z = centre
    for i in range(start, len(x)):
        z = LAMBDA * x[i] + (1 - LAMBDA) * z
        k = i - start + 1
        lim = L_EWMA * sigma * math.sqrt(LAMBDA / (2 - LAMBDA) * (1 - (1 - LAMBDA) ** (2 * k))
                                         + centre_var)
        if abs(z - centre) > lim:
            return i
    return None


def _sigma_upper(base: np.ndarray) -> float:
    """The 90 % upper confidence bound of sigma from a short baseline: five runs can give
    half the true sigma one time in ten (chi-square, 4 degrees of freedom), and limits
    drawn from that would alarm on an unchanged valve."""
    from scipy.stats import chi2

    n = base.size
    if n < 2:
        return 0.0
    return float(np.std(base, ddof=1)) * math.sqrt((n - 1) / chi2.ppf(0.10, n - 1))


def chart(values: np.ndarray, baseline: int, floor: float,
          centre_sigma: tuple[float, float] | None = None) -> tuple[float, float,
                                                                     list[tuple[int, str]]]:
    """(centre, sigma, [(first index, rule)]) of one series."""
    base = values[:baseline]
    if centre_sigma is None:
        centre = float(np.mean(base))
        sigma = _sigma_upper(base)
    else:
        centre, sigma = centre_sigma
    sigma = max(sigma, floor)
    cv = 1.0 / max(baseline, 1) if centre_sigma is None else 0.0
    z = (values - centre) / (sigma * math.sqrt(1.0 + cv))
    hits = we_rules(z, baseline, 2.0 * math.sqrt(cv / (1.0 + cv)))
    e = ewma_signal(values, centre, sigma, baseline, cv)
    if e is not None:
        hits.append((e, f"EWMA (lambda {LAMBDA}, L {L_EWMA:g})"))
    return centre, sigma, hits


def series(cat: Catalogue, valve: str, value: str = CHARTED
           ) -> dict[tuple[str, str], list[tuple[str, float]]]:
    """(case, feature) -> [(run_uid, run mean of ``value``)] in run order, over the runs
    judged against the valve's latest twin parameter set: an error against another twin
    (a calibrated ``--params`` file) is another reference, not wear."""
    rows = cat.knocks(valve, names=HEADLINE, value=value)
    if rows and value != "measured":
        rows = [r for r in rows if r["twin_hash"] == rows[-1]["twin_hash"]]
    per: dict[tuple[str, str], dict[str, list[float]]] = {}
    order: dict[str, float] = {}
    for r in rows:
        order.setdefault(r["run_uid"], r["run_started"] or 0.0)
        for f in HEADLINE:
            if r.get(f) is not None and r["verdict"] in ("PASS", "FAIL"):
                per.setdefault((r["case_id"], f), {}).setdefault(r["run_uid"], []).append(r[f])
    return {key: [(uid, float(np.mean(v))) for uid, v in
                  sorted(runs.items(), key=lambda kv: order[kv[0]])]
            for key, runs in per.items()}


def drift(cat: Catalogue, valve: str | None = None, baseline: int = 5,
          population: bool = False) -> tuple[list[DriftSignal], dict]:
    """Signals of drift for one valve (or every valve) and the charts behind them."""
    if baseline < MIN_BASELINE:   # no sigma from fewer: every chart would read "no drift"
        raise ValueError(f"baseline: at least {MIN_BASELINE} runs set a chart's centre and "
                         f"sigma, got {baseline}")
    valves = cat.valves()
    chosen = [v for v in valves if valve is None or v["serial"] == valve]
    pop: dict[tuple[str, str, str], tuple[float, float]] = {}
    if population:        # centre and sigma of each type from every valve's baseline
        acc: dict[tuple[str, str, str], list[float]] = {}
        for v in valves:
            for (case, f), s in series(cat, v["serial"]).items():
                acc.setdefault((v["valve_type"], case, f), []).extend(
                    x for _, x in s[:baseline])
        pop = {k: (float(np.mean(x)), float(np.std(x, ddof=1)) if len(x) > 1 else 0.0)
               for k, x in acc.items()}
    signals: list[DriftSignal] = []
    charts: dict = {}
    for v in chosen:
        for (case, f), s in series(cat, v["serial"]).items():
            if len(s) <= baseline:
                continue
            x = np.array([val for _, val in s])
            cs = pop.get((v["valve_type"], case, f)) if population else None
            centre, sigma, hits = chart(x, baseline, SIGMA_FLOOR.get(f, 0.0), cs)
            charts[(v["serial"], case, f)] = {"runs": [u for u, _ in s], "values": x.tolist(),
                                             "centre": centre, "sigma": sigma}
            if hits:
                i, rule = min(hits)
                signals.append(DriftSignal(v["serial"], case, f, rule, s[i][0], i + 1,
                                           float(x[i]), centre, sigma))
    return signals, charts


__all__ = ["CHARTED", "SIGMA_FLOOR", "DriftSignal", "chart", "drift", "ewma_signal", "series",
           "we_rules"]
