"""The committed fitted values are what ``prvbench fit-paper`` produces."""

from __future__ import annotations

import shutil

import pytest

from sim.parameters import default_parameter_path, load_parameters
from tests.cli_helpers import cli_in_process


@pytest.mark.slow
def test_fit_paper_reproduces_the_committed_values(tmp_path, params):
    out = tmp_path / "refit.toml"
    shutil.copy(default_parameter_path(), out)
    r = cli_in_process("fit-paper", "--params", str(out), "--overwrite")
    assert r.returncode == 0, r.stderr
    refit = load_parameters(out)
    from sim.fit_paper import FIT_BOUNDS, GOAL, identifiability

    # Seeded and derivative-free: bitwise the same on one machine; on another CPU (or
    # after a solver change that only moves the last bit) numba's code may round
    # differently, which the step-like rows can turn into a slightly different path.
    # The parameters the table identifies land on the same optimum to 1 % of each bound
    # range; those it leaves free slide along their valley (a rounding change in the
    # twin's linear algebra moved prv.Cd2 by 1.1 % of its range), so for them the table
    # they give is what must reproduce: each row's residual and the cost.
    free = set(identifiability(params).unidentified)
    assert free and free != set(params.meta["fit"]["parameters"])
    for name in params.meta["fit"]["parameters"]:
        lo, hi = FIT_BOUNDS[name]
        if name not in free:
            assert abs(refit.si(name) - params.si(name)) <= 0.01 * (hi - lo), name
        assert refit[name].source == "fitted"
    was = params.meta["fit"]
    fit = refit.meta["fit"]
    assert fit["command"] == "prvbench fit-paper"
    assert "differential evolution" in fit["method"] and "Nelder-Mead" in fit["method"]
    assert all(abs(v) <= GOAL for v in fit["residuals_half_bands"].values())
    for row, was_r in was["residuals_half_bands"].items():
        assert abs(fit["residuals_half_bands"][row] - was_r) <= 0.05, row
    assert abs(fit["cost"] - was["cost"]) <= 0.01 * was["cost"]
    assert "not identified by the table" in r.stdout and "fixed, not fitted" in r.stdout


def test_fit_paper_replaces_a_parameter_file_only_when_asked(tmp_path):
    """Its default output is the file it starts from: a valve's calibrated --params file
    was overwritten with the paper's fit without a word. Refused before the fit runs."""
    mine = tmp_path / "calibrated.toml"
    shutil.copy(default_parameter_path(), mine)
    before = mine.read_bytes()
    for args in (("--params", str(mine)), ("--params", str(mine), "-o", str(mine)),
                 ("-o", str(mine))):
        r = cli_in_process("fit-paper", *args, "--iterations", "1")
        assert r.returncode == 2, r.stdout + r.stderr
        assert f"{mine}: exists; choose another output or add --overwrite" in r.stderr
        assert "evaluations" not in r.stdout          # refused before fitting
    assert mine.read_bytes() == before
