"""The committed fitted values are what ``prvbench fit-paper`` produces."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from sim.parameters import default_parameter_path, load_parameters


def test_fit_paper_reproduces_the_committed_values(tmp_path, params):
    out = tmp_path / "refit.toml"
    shutil.copy(default_parameter_path(), out)
    r = subprocess.run([sys.executable, "-m", "bench.cli", "fit-paper", "--params", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    refit = load_parameters(out)
    for name in params.meta["fit"]["parameters"]:
        assert refit.si(name) == pytest.approx(params.si(name), rel=1e-4), name
        assert refit[name].source == "fitted"
    assert refit.meta["fit"]["command"] == "prvbench fit-paper"
