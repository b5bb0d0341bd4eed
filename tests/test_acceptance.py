"""Each row of the paper's headline table (MODEL-NOTES.md H1-H13) on the twin."""

from __future__ import annotations

import pytest

from sim.acceptance import case_features, headline_rows, informational_rows


@pytest.fixture(scope="module")
def table(params):
    feats = case_features(params)
    return feats, {r.id: r for r in headline_rows(feats)}


@pytest.mark.parametrize("row_id", [f"H{i}" for i in range(1, 14)])
def test_headline_row_in_band(table, row_id):
    row = table[1][row_id]
    assert row.passed, f"{row.id} {row.quantity}: twin {row.shown()} not in {row.band}"


def test_volume_ordering_is_strict(table):
    feats = table[0]
    assert (feats["ref"]["p2v_max_bar"] > feats["V250"]["p2v_max_bar"]
            > feats["V700"]["p2v_max_bar"] > 30.0)


def test_two_way_circuit_is_simulated_and_reported(table):
    feats = table[0]
    # The full two-way circuit decays more slowly than the V-only estimate.
    assert feats["twoway"]["decay_s"] > feats["estimate"]["t10_s"]
    assert any("two-way" in text for _, text in informational_rows(feats))
