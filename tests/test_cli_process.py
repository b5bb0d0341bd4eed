"""The tests' CLI processes (forked from a warm interpreter) behave as ``python -m
bench.cli`` started afresh: the same output, exit status, environment and folder."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

from tests.cli_process import cli_process, cli_run


def _exec(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True,
                          text=True, timeout=120, **kw)


def test_a_forked_cli_prints_and_exits_as_a_fresh_one(tmp_path):
    env = {**os.environ, "XDG_DATA_HOME": str(tmp_path / "data")}
    env.pop("PRVBENCH_CATALOGUE", None)
    for args, kw in ((("--version",), {}), (("run", "--speed", "never"), {}),
                     (("catalogue", "where"), {"env": env, "cwd": tmp_path})):
        fresh, forked = _exec(*args, **kw), cli_run(*args, timeout=120, **kw)
        assert (forked.returncode, forked.stdout, forked.stderr) == \
            (fresh.returncode, fresh.stdout, fresh.stderr), args
    assert str(tmp_path / "data") in forked.stdout


def test_a_forked_cli_streams_its_output_and_stops_on_a_signal(tmp_path):
    """Its stdout read line by line while it runs, a signal sent to its pid, its exit
    status as Popen gives it; a signal the test process ignores is not ignored there."""
    out = tmp_path / "out"
    old = signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        p = cli_process("run", "--speed", "realtime", "--no-report", "--no-catalogue",
                        "--out", str(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                        text=True)
    finally:
        signal.signal(signal.SIGTERM, old)
    for line in p.stdout:
        if "armed" in line:
            break
    p.send_signal(signal.SIGTERM)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 143, stdout + stderr
    assert "verdict: ABORTED" in stdout
