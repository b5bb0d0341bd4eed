"""``prvbench simulate`` as a technician runs it (a real subprocess)."""

from __future__ import annotations

import csv
import subprocess

import numpy as np

from tests.cli_process import cli_run


def prvbench(*args: str) -> subprocess.CompletedProcess:
    return cli_run(*args, capture_output=True,
                   text=True, timeout=300)


def test_simulate_writes_csv_with_units_and_knock_at_zero(tmp_path):
    out = tmp_path / "run.csv"
    r = prvbench("simulate", "--volume", "250", "--duration", "0.05", "--csv", str(out))
    assert r.returncode == 0, r.stderr
    assert "p2v_max_bar" in r.stdout and "paper" in r.stdout
    with open(out) as fh:
        rows = list(csv.reader(fh))
    header = rows[0]
    assert header[:5] == ["t_s", "p1_bar", "p2v_bar", "x_mm", "x_rv_mm"]
    data = np.array(rows[1:], dtype=float)
    t = data[:, 0]
    assert t[0] <= -0.005 and t[-1] >= 0.05 - 1e-9
    assert np.median(np.diff(t)) <= 1e-4 + 1e-9        # at least 10 kS/s
    p2v = data[:, 2]
    assert abs(p2v[t < 0].mean() - 20.0) < 0.5         # before the knock
    assert p2v[t > 0].max() > 40.0                      # the spike after it


def test_paper_table_passes():
    r = prvbench("simulate", "--paper")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "13/13 rows pass" in r.stdout
    for i in range(1, 14):
        assert f"H{i} " in r.stdout


def test_bad_parameter_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "p.toml"
    bad.write_text('[prv.c]\nvalue = 1\nunit = "bar"\nsource = "paper"\n')
    r = prvbench("simulate", "--params", str(bad))
    assert r.returncode == 2
    assert "p.toml: prv.c: unit 'bar' has the wrong dimension" in r.stderr
    assert "Traceback" not in r.stderr
