"""Design studies on the twin: identical results serially, on warm local processes and on
a Dask LocalCluster bound to 127.0.0.1; failed cases recorded; interrupted studies
resume; bad specs refused with file, key and reason."""

from __future__ import annotations

import json
from dataclasses import replace

import pyarrow.parquet as pq
import pytest

from analysis import study as st
from analysis.study import StudyError, load_study, parse_study, run_study
from tests.cli_helpers import cli_in_process

SMALL = {"study": {"name": "small", "method": "lhs", "samples": 12, "seed": 3,
                   "duration_s": 0.06},
         "vary": [{"name": "prv.c", "normal": [1.0, 0.02]},
                  {"name": "q20_lpm", "range": [5.0, 12.0]}],
         "limits": {"p2v_max_bar": 55.0}}


def table(path):
    return pq.read_table(path / "study.parquet").to_pylist()


def test_serial_processes_and_dask_give_bitwise_the_same_study(tmp_path):
    from distributed import LocalCluster

    s = parse_study(SMALL, "small.toml")
    run_study(s, tmp_path / "serial")
    run_study(s, tmp_path / "procs", workers=2)
    with LocalCluster(protocol="tcp://", host="127.0.0.1", n_workers=1, processes=False,
                      threads_per_worker=2, dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        run_study(s, tmp_path / "dask", dask=cluster.scheduler_address)
    a, b, c = (table(tmp_path / d) for d in ("serial", "procs", "dask"))
    assert len(a) == 12 and a == b == c
    assert all(r["status"] == "ok" for r in a)


def test_outputs_name_their_method_units_and_limits(tmp_path):
    s = parse_study(SMALL, "small.toml")
    run_study(s, tmp_path)
    meta = json.loads(pq.read_schema(tmp_path / "study.parquet").metadata[b"prvbench.study"])
    assert meta["method"] == "lhs" and meta["units"]["p2v_max_bar"] == "bar"
    page = (tmp_path / "index.html").read_text()
    assert "standardised regression coefficients" in page and "R&sup2;" in page
    assert "p2v_max_bar &gt; 55:" in page


def test_a_failed_case_is_recorded_and_the_study_goes_on(tmp_path):
    spec = {"study": {"name": "bad", "method": "grid", "duration_s": 0.05},
            "grid": [{"p20_bar": [20.0, 95.0]}]}        # 95 bar > p10: no operating point
    rows = run_study(parse_study(spec, "bad.toml"), tmp_path)
    assert [r["status"] for r in rows] == ["ok", "failed"]
    assert rows[1]["message"] and rows[1]["p2v_max_bar"] is None


def test_an_interrupted_study_resumes_without_recomputing(tmp_path, monkeypatch):
    s = parse_study(SMALL, "small.toml")
    first = run_study(s, tmp_path)
    lines = (tmp_path / "cases.jsonl").read_text().splitlines()
    (tmp_path / "cases.jsonl").write_text("\n".join(lines[:5]) + "\n" + lines[5][:20])
    calls = []
    real = st.run_case
    monkeypatch.setattr(st, "run_case", lambda i, d: calls.append(i) or real(i, d))
    again = run_study(s, tmp_path)
    assert len(calls) == 12 - 5            # the cut line is redone, the five kept
    assert again == first


def test_an_edited_spec_in_the_same_folder_recomputes_what_changed(tmp_path, monkeypatch):
    """A spec edited between two runs into one folder (same name, same number of cases)
    got the old cases' numbers: q20 = 12 l/min reported the 10 l/min peak, 59.4 bar
    for 65.6. A kept result is reused only for the same case, duration, twin and
    software; the rest is recomputed and equals a fresh study."""
    grid = {"study": {"name": "g", "method": "grid", "duration_s": 0.06},
            "grid": [{"volume_cm3": [105.0, 250.0], "q20_lpm": [5.0, 10.0]}]}
    run_study(parse_study(grid, "g.toml"), tmp_path / "dir")
    edited = json.loads(json.dumps(grid))
    edited["grid"][0]["q20_lpm"] = [5.0, 12.0]
    s = parse_study(edited, "g.toml")
    calls = []
    real = st.run_case
    monkeypatch.setattr(st, "run_case", lambda i, d: calls.append(i) or real(i, d))
    again = run_study(s, tmp_path / "dir")
    assert sorted(c["q20_lpm"] for c in calls) == [12.0, 12.0]      # the 5 l/min kept
    monkeypatch.setattr(st, "run_case", real)
    assert again == run_study(s, tmp_path / "fresh")
    longer = parse_study({**edited, "study": {**edited["study"], "duration_s": 0.08}},
                         "g.toml")
    monkeypatch.setattr(st, "run_case", lambda i, d: calls.append(i) or real(i, d))
    run_study(longer, tmp_path / "dir")
    assert len(calls) == 2 + 4                 # another duration: every case again


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda d: d["vary"][0].update(name="prv.rd"), "vary[0].name: 'prv.rd' is not a case key "
                                                   "or a twin parameter"),
    (lambda d: d["vary"][1].update(range=[12.0, 5.0]), "vary[1].range: empty range"),
    (lambda d: d["study"].update(samples=10**6), "study.samples: must be <= 20000"),
    (lambda d: d["limits"].update(p2v_max_ba=3), "limits.p2v_max_ba: unknown key; did "
                                                  "you mean 'p2v_max_bar'?"),
    # values outside the bench's range were simulated (1e9 cm3 read "ok") or counted as
    # failed cases (a factor below 0)
    (lambda d: d["vary"][1].update(range=[5.0, 1e9]), "vary[1].range: must be from 0.5 to "
                                                      "40 l/min; 1 of 2 value(s) are not"),
    (lambda d: d["vary"][0].update(normal=[1.0, 5.0]), "vary[0].normal (its samples): must be "
                                                       "a factor above 0"),
    (lambda d: (d["study"].update(method="grid"), d.update(grid=[{"volume_cm3": [105.0, 1e9]}])),
     "grid[0].volume_cm3: must be from 10 to 5000 cm3; 1 of 2 value(s) are not (first: 1e+09)"),
    (lambda d: (d["study"].update(method="grid"), d.update(grid=[{"prv.r_d": [0.0, 1.0]}])),
     "grid[0].prv.r_d: must be a factor above 0 on the file's value"),
    # a factor taking a parameter out of its plausible range failed every case with a
    # message naming the twin's parameter file (prv.c: 0.8365 N/mm is outside ...)
    (lambda d: (d["study"].update(method="grid"), d.update(grid=[{"prv.c": [0.01, 1.0]}])),
     "grid[0].prv.c: must be a factor above 0 on the file's value that keeps it plausible "
     "(0.01195 .. 11.95: prv.c is 83.65 N/mm, plausible 1 .. 1000 N/mm); 1 of 2 value(s) "
     "are not (first: 0.01)"),
    (lambda d: (d["vary"][0].pop("normal"), d["vary"][0].update(range=[0.5, 20.0])),
     "vary[0].range: must be a factor above 0 on the file's value that keeps it plausible"),
])
def test_bad_specs_are_refused_with_file_key_and_reason(edit, expected):
    import copy

    d = copy.deepcopy(SMALL)
    edit(d)
    with pytest.raises(StudyError) as e:
        parse_study(d, "spec.toml")
    assert str(e.value).startswith("spec.toml: ") and expected in str(e.value)


def test_cli_runs_a_shipped_study_and_refuses_a_bad_one(tmp_path):
    r = cli_in_process("study", "tolerance", "-o", str(tmp_path / "tol"))
    assert r.returncode == 0, r.stderr
    assert "tolerance: 256 cases (256 ok" in r.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('[study]\nname = "x"\nmethod = "grid"\n[[grid]]\nvolume = [1.0]\n')
    r = cli_in_process("study", str(bad), "-o", str(tmp_path / "b"))
    assert r.returncode == 2 and "grid[0].volume: 'volume' is not a case key" in r.stderr
    # a study whose cases did not all run exited 0 (here one of two failed)
    failing = tmp_path / "failing.toml"
    failing.write_text('[study]\nname = "f"\nmethod = "grid"\nduration_s = 0.05\n'
                       '[[grid]]\np20_bar = [20.0, 95.0]\n')      # 95 bar: no operating point
    r = cli_in_process("study", str(failing), "-o", str(tmp_path / "f"))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "f: 2 cases (1 ok, 1 failed or diverged)" in r.stdout
    assert (tmp_path / "f" / "study.parquet").exists()


def test_fig4_remedies_shows_the_papers_conclusion():
    """A slower close and a lower flow before the knock lower the peak, at every V."""
    s = load_study("fig4-remedies")
    s = replace(s, duration_s=0.06)
    rows = [dict(c, **st.run_case(c, s.duration_s)) for c in s.cases]
    for v in (105.0, 250.0, 700.0):
        by_t1 = sorted((r for r in rows if r["volume_cm3"] == v and r["q20_lpm"] == 10.0
                        and r["prv.r_d"] == 1.0), key=lambda r: r["t1_ms"])
        peaks = [r["p2v_max_bar"] for r in by_t1]
        assert peaks[0] > peaks[-1] + 5.0, (v, peaks)
        by_q = sorted((r for r in rows if r["volume_cm3"] == v and r["t1_ms"] == 3.0
                       and r["prv.r_d"] == 1.0), key=lambda r: r["q20_lpm"])
        assert by_q[0]["p2v_max_bar"] < by_q[-1]["p2v_max_bar"] - 10.0


def test_a_case_not_seen_to_settle_is_never_within_a_settling_limit(tmp_path):
    """40 ms simulated: the 'final' pressure is taken on the refill itself, and a
    settling time measured against it (17-28 ms, inside a 60 ms limit) is none. Before,
    every case read as settled within the limit; now none has a settling time, and each
    counts over the limit."""
    spec = {**SMALL, "study": {**SMALL["study"], "duration_s": 0.04},
            "limits": {"settled_s": 0.06}}
    rows = run_study(parse_study(spec, "short.toml"), tmp_path)
    assert all(r["status"] == "ok" and r["settled_s"] is None for r in rows)
    page = (tmp_path / "index.html").read_text()
    assert "settled_s &gt; 0.06: 12 of 12 cases (100.0 %), of which 12 without a value " \
           "within the 0.04 s simulated (counted over)" in page
    # simulated long enough, the same cases settle, well inside the limit
    long = run_study(parse_study({**spec, "study": {**SMALL["study"], "duration_s": 0.15}},
                                 "long.toml"), tmp_path / "long")
    assert all(0.02 < r["settled_s"] < 0.06 for r in long)
    assert "settled_s &gt; 0.06: 0 of 12 cases (0.0 %)</li>" in \
        (tmp_path / "long" / "index.html").read_text()


def test_a_settling_time_against_a_final_value_taken_mid_transient_is_none():
    import numpy as np

    from sim.features import settling_time

    t = np.arange(0, 0.1, 1e-4)
    y = 30.0 - 20.0 * np.exp(-t / 0.02)             # still rising at 30 ms
    short = t <= 0.03
    final = float(np.mean(y[short][t[short] >= 0.02]))
    assert settling_time(t[short], y[short], final, 1.5) < 0.03     # as it read before
    assert np.isnan(settling_time(t[short], y[short], final, 1.5, final_from_s=0.02,
                                  final_spread_max=1.5))
    long_final = float(np.mean(y[t >= 0.09]))
    assert 0.05 < settling_time(t, y, long_final, 1.5, final_from_s=0.09,
                                final_spread_max=0.375) < 0.06
