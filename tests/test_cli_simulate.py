"""``prvbench simulate`` as a technician runs it (a real subprocess)."""

from __future__ import annotations

import csv
import subprocess

import numpy as np
import pytest

from tests.cli_helpers import cli_in_process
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


@pytest.mark.parametrize(("args", "said"), [
    (["--duration", "1e9"], "--duration: must be a number from 0.0001 to 60 s, got 1000000000.0"),
    (["--duration", "inf"], "--duration: must be a number from 0.0001 to 60 s, got inf"),
    (["--duration", "nan"], "--duration: must be a number from 0.0001 to 60 s, got nan"),
    (["--pre", "1e9"], "--pre: must be a number from 0 to 10 s"),
    (["--rate", "1e9"], "--rate: must be a number from 1 to 1e+06 Hz"),
    (["--p10", "1e9"], "--p10: must be a number from 10 to 300 bar"),
    (["--volume", "5"], "--volume: must be a number from 10 to 5000 cm3, got 5.0"),
    (["--flow", "0"], "--flow: must be a number from 0.5 to 40 l/min"),
    (["--t1", "-1"], "--t1: must be a number from 0.1 to 1000 ms"),
    (["--p20", "90"], "--p20/--p10: the PRV setting p20 (90 bar) must be below the relief "
                      "setting p10 (80 bar)"),
    (["--duration", "60", "--rate", "1e5"], "6e+06 samples per signal; at most 5,000,000"),
    # a grid coarser than the window left nothing after the knock: numpy's "zero-size
    # array" traceback (exit 70), or one sample and no transient
    (["--rate", "2"], "--duration/--rate: 0.2 s at 2 Hz holds 0 samples after the knock; "
                      "its features need at least 2 (raise --rate or --duration)"),
    (["--rate", "1", "--duration", "1"], "1 s at 1 Hz holds 1 sample after the knock"),
])
def test_options_a_typo_makes_absurd_are_refused_naming_the_option(args, said):
    """Before: --duration 1e9, inf or --pre 1e9 ended in a MemoryError's traceback (exit
    70), --rate 1e9 ran until killed, --p10 1e9 was simulated, and --p20 above p10 gave
    the root finder's message broken over two lines."""
    r = cli_in_process("simulate", *args)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("prvbench: error: ") and said in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not r.stdout


def test_simulate_never_writes_over_a_file_unless_asked(tmp_path):
    """--mcap onto a measured recording replaced it with a simulated one, silently."""
    import shutil

    from tests.recording_helpers import write_synthetic

    measured = write_synthetic(tmp_path / "measured.mcap")
    keep = tmp_path / "kept.mcap"
    shutil.copy(measured, keep)
    table = tmp_path / "run.csv"
    table.write_text("mine\n")
    for opt, path in (("--mcap", keep), ("--csv", table)):
        r = cli_in_process("simulate", "--duration", "0.05", opt, str(path))
        assert r.returncode == 2 and f"{path}: exists; choose another output or add " \
            "--overwrite" in r.stderr and not r.stdout    # refused before simulating
    assert keep.read_bytes() == measured.read_bytes() and table.read_text() == "mine\n"
    r = cli_in_process("simulate", "--duration", "0.05", "--csv", str(table), "--overwrite")
    assert r.returncode == 0 and table.read_text().startswith("t_s,")
    # --overwrite replaces an earlier output, never the parameter file it reads
    from sim.parameters import default_parameter_path

    mine = tmp_path / "mine.toml"
    shutil.copy(default_parameter_path(), mine)
    for opt in ("--mcap", "--csv"):
        r = cli_in_process("simulate", "--params", str(mine), opt, str(mine), "--overwrite")
        assert r.returncode == 2 and f"{mine}: simulate needs a different output file " \
            "than its input" in r.stderr, r.stderr
    assert mine.read_bytes() == default_parameter_path().read_bytes()


def test_features_a_window_or_rate_cannot_show_are_said_to_be_so(tmp_path):
    """--duration 0.001 printed p2V's 23 bar at the window's end as p2v_final_bar beside
    the paper's 30, --rate 10 a 30 bar peak for 60: the table now says which values the
    window or the grid cannot give; the default run says nothing of the kind."""
    short = cli_in_process("simulate", "--duration", "0.001")
    assert short.returncode == 0, short.stderr
    assert "note: p2V did not settle within --duration 0.001 s: p2v_final_bar and " \
        "p1_final_bar are the window's last 10 ms" in short.stdout
    coarse = cli_in_process("simulate", "--rate", "10")
    assert coarse.returncode == 0, coarse.stderr
    assert "note: --rate 10 Hz samples every 100 ms: the peak and the times are read off " \
        "that grid" in coarse.stdout
    plain = cli_in_process("simulate")
    assert plain.returncode == 0 and "note:" not in plain.stdout, plain.stdout
    # one file for both outputs: the recording replaced the table, both "wrote" it
    same = tmp_path / "both.mcap"
    r = cli_in_process("simulate", "--csv", str(same), "--mcap", str(same))
    assert r.returncode == 2 and f"--csv/--mcap: both name {same}" in r.stderr, r.stderr
    assert not same.exists() and not r.stdout


def test_the_simulation_counts_the_samples_after_the_knock_as_it_makes_them():
    """The CLI's refusal counts the samples the simulation's grid puts at t >= 0; the
    simulation itself refuses a grid that puts none there (a ValueError saying so)."""
    from sim import simulate
    from sim.simulation import samples_after_knock

    for pre, duration, rate in ((0.01, 0.2, 10.0), (0.0, 0.3, 7.0), (0.05, 0.1, 30.0),
                                (0.01, 0.2, 1e4)):
        r = simulate(pre_s=pre, duration_s=duration, rate_hz=rate)
        assert int((r.t_s >= 0).sum()) == samples_after_knock(pre, duration, rate)
    with pytest.raises(ValueError, match="holds no sample after the knock"):
        simulate(rate_hz=2.0)
