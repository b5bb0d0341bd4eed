"""No traceback from any user mistake: folders for files, unwritable outputs (refused
before long work), an unreachable Dask scheduler, a missing display or viewer; plus
--version, plan list/check and one spelling of the output option."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.cli_helpers import cli_in_process
from tests.cli_process import cli_run
from tests.net_helpers import free_port


def cli(*args: str, timeout: float = 120, env: dict | None = None
        ) -> subprocess.CompletedProcess:
    """A real `prvbench` process: for runs (signal handlers), a scheduler client's
    threads and start-up environments. The rest call it in this process
    (cli_in_process), where an escaping exception fails the test as a traceback would."""
    return cli_run(*args, capture_output=True,
                   text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "one.mcap"
    r = cli_in_process("simulate", "--mcap", str(out), "--duration", "0.05")
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture
def blocked(tmp_path) -> Path:
    """An output path that cannot be created, even as root: its parent is a file."""
    f = tmp_path / "a_file"
    f.write_text("x")
    return f / "out"


def assert_user_error(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and r.stderr.startswith("prvbench: error: ")
    for n in needles:
        assert n in r.stderr, (n, r.stderr)


def test_version_and_plan_list():
    r = cli_in_process("--version")
    assert r.returncode == 0 and r.stdout.startswith("prvbench ")
    r = cli_in_process("plan", "list")
    assert r.returncode == 0 and r.stdout.startswith("fig4") and "12 knocks in 4 cases" in \
        r.stdout


def test_plan_check_prints_the_resolved_plan_or_every_problem(tmp_path):
    r = cli_in_process("plan", "check", "fig4", "--rig", "sim")
    assert r.returncode == 0, r.stderr
    for text in ("plan fig4", "12 knocks in 4 cases", "case V700_q10: V = 700 cm3",
                 "interlocks: p1 <= 120 bar, p2V <= 90 bar", "tolerances (measured vs twin)",
                 "rig Fig.2 bench, simulated", "ok"):
        assert text in r.stdout, text
    bad = tmp_path / "plan.toml"
    bad.write_text("[interlock]\np1_max_bar = 100\n[[cases]]\nvolume_cm3 = 105\n"
                   "q20_lpm = 10\nrepetitionz = 3\n")
    r = cli_in_process("plan", "check", str(bad))
    assert_user_error(r, f"{bad}: interlock: unknown key; did you mean 'interlocks'?",
                      f"{bad}: cases[0].repetitionz: unknown key; did you mean 'repetitions'?")


@pytest.mark.parametrize("args", [("report", "{rec}", "-o", "{out}"),
                                  ("report", "{rec}", "--out", "{out}"),
                                  ("replay", "{rec}", "--output", "{out}"),
                                  ("calibrate", "{rec}", "-o", "{out}"),
                                  ("recordings", "recover", "{rec}", "-o", "{out}"),
                                  ("recordings", "export", "{rec}", "-o", "{out}")])
def test_unwritable_outputs_are_refused_before_work(recording, blocked, args):
    argv = [a.format(rec=recording, out=blocked) for a in args]
    t = time.monotonic()
    r = cli_in_process(*argv)
    assert_user_error(r, str(blocked))
    assert time.monotonic() - t < 30


def test_a_folder_given_for_a_recording_is_named(tmp_path):
    assert_user_error(cli_in_process("recordings", "export", str(tmp_path)),  # nothing in it
                      "is a folder")
    # calibrate takes a run's folder (its recordings), as report does: one with none is
    # an error naming it
    assert_user_error(cli_in_process("calibrate", str(tmp_path), "-o",
                                     str(tmp_path / "p.toml")),
                      f"no recordings (*.mcap) in {tmp_path}")


def test_export_takes_a_runs_folder_recording_by_recording(recording, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for name in ("a_r1.mcap", "a_r2.mcap"):
        shutil.copy(recording, run_dir / name)
    r = cli_in_process("recordings", "export", str(run_dir), "-o", str(tmp_path / "x"))
    assert r.returncode == 0, r.stderr
    for stem in ("a_r1", "a_r2"):
        assert f"wrote {tmp_path / 'x' / stem}_events.csv" in r.stdout
        assert list((tmp_path / "x").glob(f"{stem}_*Hz.csv"))
    # --can names one file: with a folder it is refused before anything is written
    r = cli_in_process("recordings", "export", str(run_dir), "-o", str(tmp_path / "y"),
                       "--can", str(tmp_path / "f.asc"))
    assert_user_error(r, "--can writes one recording's frames", str(run_dir))
    assert not (tmp_path / "y").exists() and not (tmp_path / "f.asc").exists()


def test_export_checks_its_can_log_before_any_work_and_keeps_an_existing_one(recording,
                                                                            tmp_path):
    """A --can name that is no CAN log was refused only after the tables were written,
    and an existing .blf (another tool's measurement, say) was replaced silently."""
    import can

    out = tmp_path / "x"
    r = cli_in_process("recordings", "export", str(recording), "-o", str(out),
                       "--can", str(recording))           # the recording itself, by a typo
    assert_user_error(r, "CAN export needs a .asc or .blf file name")
    assert not out.exists() and recording.stat().st_size > 0
    theirs = tmp_path / "theirs.blf"
    with can.BLFWriter(theirs) as w:
        w.on_message_received(can.Message(arbitration_id=0x7FF, data=b"\x01", timestamp=1.0))
    before = theirs.read_bytes()
    r = cli_in_process("recordings", "export", str(recording), "-o", str(out),
                       "--can", str(theirs))
    assert_user_error(r, str(theirs), "exists", "--overwrite")
    assert theirs.read_bytes() == before and not out.exists()
    r = cli_in_process("recordings", "export", str(recording), "-o", str(out),
                       "--can", str(theirs), "--overwrite")
    assert r.returncode == 0, r.stderr
    assert f"CAN frames to {theirs}" in r.stdout      # replaced: a simulation has none
    assert 0x7FF not in {f.arbitration_id for f in can.BLFReader(theirs)}


def test_an_unreachable_dask_scheduler_is_a_message_at_once(recording, tmp_path,
                                                            monkeypatch):
    """Nothing listening is said on the first refusal, never after dask's 8 s of
    retries: dask's client is not even asked (no timing, so no load can fail it)."""
    import distributed

    asked = []
    monkeypatch.setattr(distributed, "Client", lambda *a, **k: asked.append(a))
    port = free_port()
    r = cli_in_process("report", str(recording), "-o", str(tmp_path / "rep"), "--dask",
                       f"tcp://127.0.0.1:{port}")
    assert_user_error(r, f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port}",
                      f"nothing listens on 127.0.0.1 port {port}")
    assert asked == [], "the refusal waited on dask's own connection retries"


def test_the_dask_probe_refuses_only_what_it_knows_is_not_there():
    import socket

    from analysis.dask_client import DaskUnavailableError, probe

    with socket.socket() as srv:          # a listener: the probe leaves it to dask
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        probe(f"tcp://127.0.0.1:{srv.getsockname()[1]}")
        probe(f"127.0.0.1:{srv.getsockname()[1]}")
    for other in ("tls://127.0.0.1:1", "inproc://x", "ws://127.0.0.1:1"):
        probe(other)                      # schemes dask handles itself
    with pytest.raises(DaskUnavailableError, match="connection refused"):
        probe(f"tcp://127.0.0.1:{free_port()}")
    with pytest.raises(DaskUnavailableError, match="is unknown"):
        probe("tcp://no-such-host.invalid:8786")


def test_a_dask_address_that_is_not_one_is_a_usage_error(tmp_path, recording):
    """`report --dask garbage` ended in dask's own ValueError (a traceback, exit 70): the
    form of a tcp:// address is checked as the option is read, by report and study."""
    from analysis.dask_client import DaskUnavailableError, address_problem, connect

    for bad in ("garbage", "tcp://x", "tcp://127.0.0.1:99999", "tcp://:8786"):
        assert "not a scheduler address" in address_problem(bad), bad
        with pytest.raises(DaskUnavailableError, match="not a scheduler address"):
            connect(bad)
        for command in (("report", str(recording)), ("study", "tolerance")):
            r = cli_in_process(*command, "-o", str(tmp_path / "o"), "--dask", bad)
            assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
            assert f"argument --dask: {bad!r} is not a scheduler address" in r.stderr
    for good in ("tcp://127.0.0.1:8786", "127.0.0.1:8786", "tls://h:1", "inproc://x"):
        assert address_problem(good) is None, good
    assert not (tmp_path / "o").exists()


def test_a_live_mode_that_cannot_be_served_is_said_at_once(tmp_path):
    """`run --live nosuch` failed inside the live sender's process, and the run waited the
    sender's 60 s start timeout before going on (killed by the test's timeout here). A
    mode is serve, spawn or a viewer URL (a usage error at once); a URL the viewer's
    library refuses is said as the run starts (exit 2), before any knock."""
    r = cli_in_process("run", "--live", "nosuch", "-o", str(tmp_path / "a"))
    assert r.returncode == 2 and "argument --live: expected serve, spawn or a viewer URL" \
        in r.stderr, r.stderr
    t = time.monotonic()
    r = cli("run", "--live", "rerun://bad host", "--speed", "max", "--yes", "--no-catalogue",
            "-o", str(tmp_path / "b"), timeout=60)
    assert_user_error(r, "the live view cannot connect to the viewer", "bad host")
    assert time.monotonic() - t < 30
    assert not list((tmp_path / "b").glob("*.mcap"))


def test_live_spawn_without_a_display_is_refused_at_once(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = cli("run", "--live", "spawn", "--out", str(tmp_path / "o"), env=env, timeout=60)
    assert_user_error(r, "--live spawn needs a display", "use --live serve")
    assert not (tmp_path / "o").exists() or not list((tmp_path / "o").glob("*.mcap"))


def test_the_viewer_is_found_beside_python_without_the_venv_on_path(monkeypatch):
    from recordings.rerun_export import rerun_cli

    monkeypatch.setenv("PATH", "/nonexistent")
    exe = Path(rerun_cli())
    assert exe.parent == Path(sys.executable).parent and exe.exists()


@pytest.mark.slow
def test_a_live_viewer_that_is_gone_never_holds_the_run(tmp_path):
    """Streaming to an address nobody serves: the run finishes and exits promptly."""
    from dataclasses import replace

    from bench.live_view import LiveView
    from bench.plan import load_plan
    from bench.run import run
    from drivers.config import load_rig_config

    live = LiveView(f"rerun+http://127.0.0.1:{free_port()}/proxy")
    plan = load_plan()
    plan = replace(plan, cases=(replace(plan.cases[0], repetitions=1),))
    r = run(plan, load_rig_config("sim").with_sim(speed="max"), tmp_path, live=live,
            report=False, rrd=False)
    t = time.monotonic()
    live.close()
    assert r.outcome == "done" and time.monotonic() - t < LiveView.FLUSH_TIMEOUT_S + 8
    assert "timed out" in live.flush_error or "unable to connect" in live.flush_error


def test_run_refuses_an_earlier_run_folder_on_the_cli(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "run.json").write_text("{}")
    (out / "fig4_V105_q10_r1.mcap").write_bytes(b"x")
    r = cli("run", "--out", str(out), "--speed", "max")
    assert_user_error(r, "holds an earlier run (1 recordings, run.json)", "--overwrite")
    assert (out / "fig4_V105_q10_r1.mcap").read_bytes() == b"x"


@pytest.mark.parametrize(("args", "said"), [
    (["report", "{tmp}/x", "-o", "{tmp}/y", "--workers", "-3"],
     "argument --workers: must be from 0 to 256, got -3"),
    (["report", "{tmp}/x", "-o", "{tmp}/y", "--workers", "two"],
     "argument --workers: expected an integer, got 'two'"),
    (["study", "tolerance", "-o", "{tmp}/y", "--workers", "0"],
     "argument --workers: must be from 1"),
    (["fit-paper", "--params", "{tmp}/p.toml", "-o", "{tmp}/o.toml", "--iterations", "0"],
     "argument --iterations: must be from 1 to 100000, got 0"),
    (["fit-paper", "--params", "{tmp}/p.toml", "-o", "{tmp}/o.toml", "--iterations", "-1"],
     "argument --iterations: must be from 1"),
    # the viewer's own CLI refused it after prvbench had printed a link to port 70000
    (["replay", "{tmp}/x.rrd", "--serve", "--web-port", "70000"],
     "argument --web-port: must be from 1 to 65535, got 70000"),
    (["run", "--live", "serve", "--grpc-port", "0", "-o", "{tmp}/o"],
     "argument --grpc-port: must be from 1 to 65535, got 0"),
])
def test_a_count_outside_its_range_is_a_usage_error(args, said, tmp_path):
    """Before: --workers -3 a traceback (exit 70), --workers 0 for a study and
    --iterations 0 or -1 ran (fit-paper wrote a 'fitted' file from no generation). Every
    path is the test's own: a regression writes nothing of the project's."""
    import shutil

    from sim.parameters import default_parameter_path

    shutil.copy(default_parameter_path(), tmp_path / "p.toml")
    r = cli_in_process(*[a.format(tmp=tmp_path) for a in args])
    assert r.returncode == 2 and said in r.stderr and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize("baseline", ["0", "1", "-1"])
def test_a_drift_baseline_too_short_for_a_sigma_is_refused(baseline, tmp_path):
    """A baseline of 0 runs read 'no drift' on every valve (no chart had a sigma), -1 took
    every run but the last as the baseline and alarmed."""
    from analysis.catalogue import Catalogue

    url = f"sqlite:///{tmp_path / 'c.sqlite'}"
    Catalogue(url).engine.dispose()      # one that is there (reading never creates it)
    r = cli_in_process("catalogue", "drift", "--baseline", baseline, "--catalogue", url)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.startswith("prvbench: error: --baseline: at least 2 runs set a chart's "
                               f"centre and sigma, got {baseline}") and "no drift" not in r.stdout


@pytest.mark.parametrize(("valve", "said"), [
    ("", "argument --valve: empty serial"), ("   ", "argument --valve: empty serial"),
    ("x" * 65, "argument --valve: a serial of at most 64 characters, got 65"),
    ("a\tb", "argument --valve: control characters in the serial 'a\\tb'"),
])
def test_a_valve_serial_is_a_label_a_person_can_read(valve, said, tmp_path):
    """A serial files the valve's history: `--valve ""` was filed as a valve 'sim:', a
    blank one as the simulated rig's default, 300 characters whole."""
    r = cli_in_process("run", "--valve", valve, "-o", str(tmp_path / "o"), "--speed", "max")
    assert r.returncode == 2 and said in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()
    vtype = "x" * 121 if len(valve) > 64 else valve      # a type may be longer
    r = cli_in_process("run", "--valve-type", vtype, "-o", str(tmp_path / "o"))
    assert r.returncode == 2 and "argument --valve-type: " in r.stderr, r.stderr
    from bench.cli_common import label

    assert label("serial")("  SN-12 \n") == "SN-12"      # blanks around it dropped


def test_the_serial_prompt_asks_again_for_a_bad_serial_and_takes_a_closed_input(
        monkeypatch, capsys):
    """On a real rig at a terminal the operator types the serial: a control character is
    asked again, a closed input (Ctrl-D) is no serial (the set-up prompt after it then
    stops the run, declined), never a traceback."""
    import io

    from bench.cli_run import _ask_valve
    from drivers.config import load_rig_config

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr("sys.stdin", Terminal())
    answers = iter(["SN\x07-9", "  SN-9  "])
    monkeypatch.setattr("builtins.input", lambda _prompt: next(answers))
    rig = load_rig_config("ni")
    assert _ask_valve(rig) == "SN-9"
    assert "control characters in the serial" in capsys.readouterr().out

    def closed(_prompt):
        raise EOFError
    monkeypatch.setattr("builtins.input", closed)
    assert _ask_valve(rig) == ""


@pytest.mark.parametrize("args", [
    ("simulate", "--params", "{rec}"), ("run", "{rec}", "--yes"),
    ("run", "--rig", "{rec}", "--yes"), ("plan", "check", "{rec}"),
    ("study", "{rec}", "-o", "{tmp}/s"), ("calibrate", "{rec}", "--base", "{rec}",
                                         "-o", "{tmp}/c.toml"),
])
def test_a_recording_given_for_a_toml_file_is_named_not_a_traceback(args, recording,
                                                                    tmp_path):
    """A recording (binary) given where a plan, rig, parameter or study file goes was
    UnicodeDecodeError's traceback, exit 70, "a defect in prvbench"."""
    r = cli_in_process(*(a.format(rec=recording, tmp=tmp_path) for a in args))
    assert_user_error(r, f"{recording}: not a ", "(TOML is UTF-8 text; byte 0 is 0x89) "
                      "(it is an MCAP recording)")


def test_calibrate_never_writes_over_a_recording_it_reads(recording, tmp_path):
    """`calibrate rec.mcap -o rec.mcap --overwrite` replaced the measurement with its
    parameter file; a hard link to it likewise. --overwrite replaces an earlier output,
    never the input."""
    import shutil

    rec = tmp_path / "rec.mcap"
    shutil.copy(recording, rec)
    before = rec.read_bytes()
    link = tmp_path / "link.mcap"
    os.link(rec, link)
    for out in (rec, link, tmp_path / "." / "rec.mcap"):
        r = cli_in_process("calibrate", str(rec), "--params", "fluid.K", "-o", str(out),
                           "--overwrite")
        assert_user_error(r, f"{out}: calibrate needs a different output file than its "
                             "input")
    assert rec.read_bytes() == before


def test_a_report_of_a_simulated_knock_says_what_it_is_and_never_passes(recording, tmp_path):
    """`prvbench simulate --mcap` writes the twin alone; its report said "unknown: the
    recording does not say which rig made it" although the recording says it is a
    simulation. It names it, and is never a PASS (nothing was measured)."""
    r = cli_in_process("report", str(recording), "-o", str(tmp_path / "rep"))
    assert r.returncode == 1 and "verdict: FAIL" in r.stdout, r.stdout
    assert "data: no rig: `prvbench simulate`" in r.stdout and "the twin alone" in r.stdout
    assert "unknown: the recording does not say" not in r.stdout
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert s["measures_a_valve"] is False and s["data"][0]["data_source"].startswith(
        "the twin alone")


def test_run_and_report_help_say_what_each_exit_status_means():
    """Automation reads the exit status: `--help` gave none (the README did), so a
    script reading any non-zero as FAIL read a crash (70) or a Ctrl-C (130) as one. The
    help is written from the table the run's exit code comes from."""
    import re

    from bench.exit_codes import EXIT, EXIT_NOT_PASS, EXIT_USAGE

    run_help = " ".join(cli_in_process("run", "--help").stdout.split())
    said = run_help[run_help.index("exit status: "):]
    codes = {int(c) for c in re.findall(r"\b(\d+)\b", said)}
    assert codes == {*EXIT.values(), EXIT_NOT_PASS, EXIT_USAGE}, said
    for words in ("0 PASS", "1 the run ended but is not PASS", "2 bad input",
                  "3 an interlock stopped it", "4 a procedure failure", "70 an error no",
                  "130, 143, 129 stopped by SIGINT (Ctrl-C), SIGTERM, SIGHUP (ABORTED)"):
        assert words in said, (words, said)
    rep = " ".join(cli_in_process("report", "--help").stdout.split())
    assert "exit status: 0 PASS; 1 not PASS (FAIL, INCOMPLETE, REFUSED or ABORTED" in rep
    assert "2 bad input" in rep and "70 an error no check foresaw" in rep
