"""Shared fixtures: the shipped parameters and one reference-solver run (slow, cached)."""

from __future__ import annotations

import pytest

from sim import load_parameters, simulate


@pytest.fixture(scope="session", autouse=True)
def catalogue_in_a_temporary_folder(tmp_path_factory):
    """Runs write the catalogue of a temporary data folder, never the user's own, and
    take real rigs' locks there (never a real bench's); the variables reach the CLI
    subprocesses too."""
    import os

    d = tmp_path_factory.mktemp("xdg")
    old = {k: os.environ.get(k) for k in ("XDG_DATA_HOME", "PRVBENCH_CATALOGUE",
                                          "PRVBENCH_LOCK_DIR")}
    os.environ["XDG_DATA_HOME"] = str(d)
    os.environ["PRVBENCH_LOCK_DIR"] = str(d / "rig-locks")
    os.environ.pop("PRVBENCH_CATALOGUE", None)
    yield d
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="session")
def params():
    return load_parameters()


@pytest.fixture(scope="session")
def reference_run(params):
    return simulate(None, params, duration_s=0.2, solver="reference")


@pytest.fixture(scope="session")
def fast_run(params):
    return simulate(None, params, duration_s=0.2, solver="fast")
