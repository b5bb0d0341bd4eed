"""A disk that fills mid-run, and a recorder that fails as the outputs go safe: the run
stops safe, says why, keeps what it took, and never reads as a PASS or a defect."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import can
import cantools

import recordings
from analysis.verdict import Verdict
from bench.run import run
from drivers.config import FaultConfig
from tests.cli_process import cli_run
from tests.plan_helpers import first_case, one_case_plan
from tests.rig_helpers import rig_config

FILE_LIMIT_BYTES = 100_000    # about half of one knock's recording (~180 kB)


# The child writes files up to FILE_LIMIT_BYTES (RLIMIT_FSIZE): past it the kernel refuses
# the write (EFBIG) as a full disk refuses it (ENOSPC); SIGXFSZ ignored so the write fails
# instead of the process being killed.
FILE_SIZE_LIMITED = {"rlimits": {"RLIMIT_FSIZE": (FILE_LIMIT_BYTES, FILE_LIMIT_BYTES)},
                     "ignore_signals": (signal.SIGXFSZ,)}


def test_a_disk_that_fills_mid_run_stops_it_safe_and_keeps_what_was_taken(tmp_path):
    plan = tmp_path / "three.toml"
    plan.write_text(one_case_plan(3, "three", "three knocks"))
    out = tmp_path / "run"
    r = cli_run("run", str(plan), "--speed",
                "max", "--yes", "--no-catalogue", "--out", str(out),
                capture_output=True, text=True, timeout=300,
                **FILE_SIZE_LIMITED)
    # before: the recorder's error escaped the safe-state event as a traceback, no
    # run.json, and exit 1 (a FAIL's code)
    assert r.returncode == 4, r.stderr[-3000:]
    assert "Traceback" not in r.stdout + r.stderr, r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    assert any(line.startswith("outputs are in the safe state (knock released, dump open, "
                               "pump off); the pump's feedback says it stopped; the circuit "
                               "reads relieved (p1_bar ") for line in lines), lines
    assert lines[-1].startswith("verdict: INCOMPLETE: 0/3 knocks; procedure failure: ")
    assert "three_V105_q10_r1.mcap: recorder failed: [Errno 27] File too large" in \
        lines[-1], lines[-1]
    record = json.loads((out / "run.json").read_text())        # whole, not half
    assert record["verdict"]["verdict"] == "INCOMPLETE" and record["exit_code"] == 4
    # what was written before the disk filled is kept: its intact chunks recover
    cut = out / "three_V105_q10_r1.mcap"
    kept = tmp_path / "kept.mcap"
    rec = cli_run("recordings", "recover",
                  str(cut), "-o", str(kept), capture_output=True, text=True,
                  timeout=120)
    assert rec.returncode == 0, rec.stderr
    with recordings.open(kept) as k:
        assert len(k.read_window(-1e9, 1e9)["daq/p2v_bar"]) > 1000
    assert not list(out.glob(".*.tmp"))


def test_a_recorder_that_fails_as_the_outputs_go_safe_still_sends_the_can_command(
        tmp_path, monkeypatch):
    """The DO lines go safe first; CAN (pump off, dump open) is the second path, and it
    used to be sent after the safe-state event: a recorder failing there kept it back."""
    from recordings import Recorder, RecordingError

    event = Recorder.event

    def failing_event(self, kind, *a, **k):
        if kind == "safe_state":
            raise RecordingError(f"{self.path}: recorder failed: [Errno 28] No space left "
                                 "on device")
        return event(self, kind, *a, **k)
    monkeypatch.setattr(Recorder, "event", failing_event)
    rig = rig_config([FaultConfig("open_wire", start_s=1.0, channel="p2v_bar")])
    db = cantools.database.load_file(str(rig.can.dbc))
    cmd = db.get_message_by_name("BENCH_Command")
    seen: list[dict] = []
    with can.Bus(interface="virtual", channel=rig.can.channel) as listener:
        notifier = can.Notifier(listener, [lambda m: seen.append(cmd.decode(m.data))
                                           if m.arbitration_id == cmd.frame_id else None])
        try:
            r = run(first_case(repetitions=2), rig, tmp_path / "o", report=False,
                    rrd=False, catalogue=False)
        finally:
            notifier.stop()
    assert r.outcome == "interlock" and r.verdict.verdict is Verdict.INCOMPLETE
    safe = [c for c in seen if c["PumpEnable"] == 0 and c["Dump"] == 1]
    assert safe and safe[-1]["KnockRequest"] == 0, seen[-3:]
    assert seen[-1] == safe[-1]           # nothing after it turned the pump back on
    assert Path(r.out_dir / "run.json").exists()
