"""Shared fixtures: the shipped parameters and one reference-solver run (slow, cached)."""

from __future__ import annotations

import pytest

from sim import load_parameters, simulate


@pytest.fixture(scope="session")
def params():
    return load_parameters()


@pytest.fixture(scope="session")
def reference_run(params):
    return simulate(None, params, duration_s=0.2, solver="reference")


@pytest.fixture(scope="session")
def fast_run(params):
    return simulate(None, params, duration_s=0.2, solver="fast")
