"""A stop signal after the last knock: the run's end (verdict, run.json, report, .rrd).

The loop reads its stop flag every chunk; a signal after its last chunk was read by
nothing (Ctrl-C in the last case's wrap-up: ignored, exit 0), and a SIGTERM or SIGHUP in
the end phase killed the process outright (the .rrd's worker left running, its parts
folder left behind, no cleanup). Now the verdict and run.json are written whatever
comes, then the signal ends the run at once with its exit code, leaving nothing
half-made."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from bench.run import run
from drivers.config import load_rig_config
from prvbench.errors import StopSignal
from tests.cli_process import cli_process
from tests.plan_helpers import first_case


def _children_running(marker: bytes, parent: int | None = None) -> list[int]:
    """The children of ``parent`` (default: this process) whose command line holds
    ``marker`` (Linux /proc)."""
    pids = []
    try:
        tasks = list(Path(f"/proc/{parent or os.getpid()}/task").iterdir())
    except OSError:
        return []                        # the parent has ended
    for task in tasks:
        try:
            children = (task / "children").read_text().split()
        except OSError:
            continue
        for pid in children:
            try:
                if marker in Path(f"/proc/{pid}/cmdline").read_bytes():
                    pids.append(int(pid))
            except OSError:
                continue
    return pids


def _left_behind(out: Path) -> dict:
    report = out / "report"
    return {"report_files": sorted(str(p.relative_to(report)) for p in report.rglob("*")
                                   if p.is_file())
            if report.exists() else [],
            "rrd": sorted(p.name for p in out.glob("*.rrd")),
            "parts": sorted(p.name for p in out.glob(".rrd-parts*")),
            "staging": sorted(p.name for p in report.glob(".report-partial-*"))
            if report.exists() else []}


@pytest.mark.parametrize("where, sig", [("wrap-up", signal.SIGINT),
                                        ("report", signal.SIGTERM)])
def test_a_stop_after_the_last_knock_keeps_the_record_and_makes_nothing_half(
        tmp_path, monkeypatch, where, sig):
    """``wrap-up``: the signal comes while the verdict is made (after the loop's last
    chunk, before the report): no loop reads it; ``report``: while the report draws."""
    import analysis.figures
    import bench.run as bench_run

    def with_signal(real):
        def call(*args, **kwargs):
            signal.raise_signal(sig)
            return real(*args, **kwargs)
        return call

    if where == "wrap-up":
        monkeypatch.setattr(bench_run, "_judge", with_signal(bench_run._judge))
    else:
        import analysis.report

        monkeypatch.setattr(analysis.report, "case_figure",
                            with_signal(analysis.figures.case_figure))
    out = tmp_path / "out"
    rig = load_rig_config("sim").with_sim(speed="max")
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with pytest.raises(StopSignal) as stopped:
        run(first_case(2), rig, out, catalogue=False)
    name = signal.Signals(sig).name
    assert stopped.value.exit_code == 128 + sig
    assert f"stopped by {name} after the run's knocks" in str(stopped.value)
    assert "not made: the report and the run's .rrd" in str(stopped.value)
    record = json.loads((out / "run.json").read_text())
    assert record["stopped_after_knocks"] == name and record["exit_code"] == 128 + sig
    assert record["verdict"]["verdict"] == "PASS" and record["verdict"]["done"] == 2
    assert len(list(out.glob("*.mcap"))) == 2
    assert _left_behind(out) == {"report_files": [], "rrd": [], "parts": [], "staging": []}
    assert not _children_running(b"recordings.rrd_parts")
    assert {s: signal.getsignal(s) for s in handlers} == handlers   # given back


def test_a_stop_the_loop_read_is_an_aborted_run_not_a_stop_after_it(tmp_path, monkeypatch):
    """A signal during the knocks stops them (ABORTED); the end then runs in full."""
    import bench.loop

    calls = []
    real = bench.loop.CaseRun._step

    def step(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 40:
            signal.raise_signal(signal.SIGINT)
        return real(self, *args, **kwargs)
    monkeypatch.setattr(bench.loop.CaseRun, "_step", step)
    out = tmp_path / "out"
    r = run(first_case(2), load_rig_config("sim").with_sim(speed="max"), out,
            catalogue=False)
    assert r.outcome == "SIGINT" and r.exit_code == 130 and r.stopped_after is None
    assert r.verdict.verdict.value == "ABORTED"
    assert r.report is not None and r.rrd is not None          # made in full
    assert json.loads((out / "run.json").read_text())["stopped_after_knocks"] is None


def test_sigterm_after_the_last_knock_from_the_cli(tmp_path):
    """The real process: SIGTERM in its end phase exits 143 with its message, leaves
    run.json and no worker, parts folder or half a report (before: killed outright)."""
    out = tmp_path / "out"
    p = cli_process("run", "--speed", "max",
                    "--no-catalogue", "--yes", "--out", str(out), str(_two_knocks(tmp_path)),
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in p.stdout:
        if "knock 2/2 | release" in line:
            break
    # the .rrd's worker runs: the end phase (5 s were too few on a loaded machine: its
    # start took longer; waiting longer weakens nothing, the worker must be seen)
    deadline = time.monotonic() + 60
    while not (workers := _children_running(b"recordings.rrd_parts", p.pid)):
        assert time.monotonic() < deadline and p.poll() is None, "no .rrd worker seen"
        time.sleep(0.01)
    p.send_signal(signal.SIGTERM)
    _, stderr = p.communicate(timeout=60)
    assert p.returncode == 143, stderr
    assert "prvbench: stopped by SIGTERM after the run's knocks" in stderr
    assert "Traceback" not in stderr
    assert json.loads((out / "run.json").read_text())["stopped_after_knocks"] == "SIGTERM"
    left = _left_behind(out)
    assert not left["parts"] and not left["staging"]
    assert left["report_files"] in ([], ["figures/case_V105_q10.png", "index.html",
                                         "junit.xml", "summary.json"])
    deadline = time.monotonic() + 2        # the .rrd's worker did not outlive the run
    while [w for w in workers if _alive(w)] and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not [w for w in workers if _alive(w)]


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _two_knocks(tmp_path: Path) -> Path:
    plan = tmp_path / "two.toml"
    plan.write_text('[plan]\nname = "two"\n[[cases]]\nid = "V105_q10"\nvolume_cm3 = 105\n'
                    "q20_lpm = 10\nrepetitions = 2\n[report]\np2v_max_bar = 5.0\n")
    return plan


def test_a_stop_after_the_knocks_of_a_run_asked_for_no_report_names_nothing_missing(
        tmp_path, monkeypatch):
    import bench.run as bench_run

    real = bench_run._judge

    def judge(*args, **kwargs):
        signal.raise_signal(signal.SIGHUP)
        return real(*args, **kwargs)
    monkeypatch.setattr(bench_run, "_judge", judge)
    out = tmp_path / "out"
    with pytest.raises(StopSignal) as stopped:
        run(first_case(1), load_rig_config("sim").with_sim(speed="max"), out,
            report=False, rrd=False, catalogue=False)
    assert stopped.value.exit_code == 129
    assert str(stopped.value) == (f"stopped by SIGHUP after the run's knocks: "
                                  f"{out / 'run.json'} holds their verdict")
    assert json.loads((out / "run.json").read_text())["stopped_after_knocks"] == "SIGHUP"
