"""The bench: the default plan on the simulated rig, interlocks, signals, bad inputs."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

import recordings
from bench.loop import CaseRun
from bench.plan import PlanError, load_plan, parse_plan
from bench.prompts import Prompter
from bench.run import run
from drivers.config import FaultConfig, load_rig_config
from drivers.daq import SAFE_STATE
from prvbench.errors import OutputError
from recordings import check
from tests.cli_process import cli_process, cli_run
from tests.recording_helpers import end_record_is_last
from tests.rig_helpers import rig_config as sim_rig


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fig4")
    return run("fig4", sim_rig(), out, report=False)


def test_default_plan_runs_every_knock_and_records_it(default_run):
    r = default_run
    assert r.outcome == "done" and r.exit_code == 0
    assert len(r.recordings) == 12 and len(r.knocks) == 12
    assert {k.case_id for k in r.knocks} == {"V105_q10", "V250_q10", "V700_q10", "V105_q5"}
    assert (r.out_dir / "run.json").exists()
    for path in r.recordings:
        assert check(path).complete
        assert end_record_is_last(path), path.name    # a cut before it: INCOMPLETE
        rec = recordings.open(path)
        kinds = [e.kind for e in rec.events]
        for k in ("operator_prompt", "operator_answer", "steady", "armed", "knock_fired",
                  "knock_detected", "settled", "released"):
            assert k in kinds, (path.name, k)
        assert {"daq/p2v_bar", "twin/p2v_bar", "residual/p2v_bar", "daq/knock_line_v"} <= \
            set(rec.channels)
        frames, decoded = rec.can_frames, rec.can_signals
        assert len(frames) > 100 and len(decoded) > 100
        assert {"GW_Pressures", "GW_Displacements", "GW_Heartbeat"} <= \
            {d["message"] for d in decoded}
        tx = frames[~frames["rx"]]
        assert len(tx) and set(tx["arbitration_id"]) == {0x200}    # BENCH_Command
        stats = rec.loop_stats
        assert stats and all(s["dropped_samples"] == 0 for s in stats)
        md = rec.metadata["prvbench.run"]
        assert md["plan"] == "fig4" and "calibrations" in md and md["operator"]
        assert "parameters" in rec.metadata["prvbench.twin_parameters"]
        res = rec.signal("p2v_bar", "residual").values
        assert np.sqrt(np.mean(res**2)) < 1.0          # the twin follows the rig
    v = {}
    for k in r.knocks:
        rec = recordings.open(k.recording)
        v.setdefault(k.case_id, []).append(rec.signal("p2v_bar").values.max())
    assert np.mean(v["V105_q10"]) > np.mean(v["V250_q10"]) > np.mean(v["V700_q10"])
    assert np.mean(v["V105_q5"]) < np.mean(v["V105_q10"])
    assert r.rrd is not None and r.rrd.exists()


def test_an_earlier_run_is_refused_unless_overwrite_replaces_it(tmp_path):
    plan = load_plan()
    two = replace(plan, cases=(replace(plan.cases[0], repetitions=2),))
    one = replace(plan, cases=(replace(plan.cases[0], repetitions=1),))
    assert len(run(two, sim_rig(), tmp_path, report=False, rrd=False).recordings) == 2
    with pytest.raises(OutputError, match=r"holds an earlier run \(2 recordings, run\.json\); "
                                          r"choose another --out or give --overwrite"):
        run(one, sim_rig(), tmp_path, report=False, rrd=False)
    assert len(list(tmp_path.glob("*.mcap"))) == 2      # nothing touched
    r = run(one, sim_rig(), tmp_path, report=False, rrd=False, overwrite=True)
    assert [p.name for p in r.recordings] == ["fig4_V105_q10_r1.mcap"]
    assert sorted(p.name for p in tmp_path.glob("*.mcap")) == ["fig4_V105_q10_r1.mcap"]


def test_knock_time_is_within_one_sample_of_the_rigs(tmp_path):
    plan = load_plan()
    plan = replace(plan, cases=(replace(plan.cases[0], repetitions=2),))
    cr = CaseRun(sim_rig(), plan, plan.cases[0], tmp_path, Prompter("yes"), stop_flag=[])
    out = cr.run()
    truth = [k.line_index for k in cr.daq.model.knocks]
    rate = cr.rig.rate_hz
    assert len(truth) == len(out) == 2
    for o, k_true in zip(out, truth, strict=True):
        assert abs(o.knock_detected_s * rate - k_true) <= 1.0
    assert cr.daq.is_safe()


@pytest.mark.parametrize("answer", ["stop", "eof"])
def test_a_technician_at_a_set_up_prompt_can_stop_the_run_there(tmp_path, monkeypatch,
                                                                answer):
    """Before a case's DAQ opens the technician is asked to fit its volume; Ctrl-C,
    SIGTERM or SIGHUP there only set the stop flag, and input() went on waiting until
    someone answered. Now the run stops at the prompt; a terminal that closes (EOF)
    is a declined step, not a defect."""
    from bench import prompts
    from bench.loop import RunAbortedError

    monkeypatch.setattr(prompts.sys.stdin, "isatty", lambda: True, raising=False)
    asked, never = threading.Event(), threading.Event()
    flag: list = []

    def technician(question: str) -> str:
        asked.set()
        if answer == "eof":
            raise EOFError
        never.wait(30)                        # does not answer
        return "y"
    plan = load_plan()
    cr = CaseRun(sim_rig(), plan, plan.cases[0], tmp_path, Prompter(None, ask=technician),
                 stop_flag=flag)
    if answer == "stop":        # what bench.run's handler does with the signal
        threading.Timer(0.3, lambda: flag.append(("stopped by SIGTERM", 143))).start()
    t0 = time.monotonic()
    with pytest.raises(RunAbortedError if answer == "stop" else prompts.PromptDeclinedError,
                       match="stopped by SIGTERM" if answer == "stop" else "stdin closed"):
        cr.run()
    assert asked.is_set() and time.monotonic() - t0 < 2.0
    assert cr.daq is None                      # stopped before any hardware was touched
    never.set()


def tripped(tmp_path, faults=(), plan=None, **kw):
    plan = plan or load_plan()
    plan = replace(plan, cases=(replace(plan.cases[0], repetitions=1),))
    return run(plan, sim_rig(faults, **kw), tmp_path, report=False, rrd=False)


def assert_safe_and_recorded(r, cause, onset_chunks=2.0):
    assert r.outcome == "interlock" and r.exit_code == 3
    assert r.trip["cause"] == cause
    assert r.trip["latency_chunks"] is not None and r.trip["latency_chunks"] <= 2
    assert r.trip["onset_latency_chunks"] <= onset_chunks
    path = r.recordings[-1]
    assert check(path).complete
    rec = recordings.open(path)
    trips = [e for e in rec.events if e.kind == "interlock_trip"]
    assert trips and trips[0].data["cause"] == cause
    safe = [e for e in rec.events if e.kind == "safe_state"]
    # once: the trip's handler re-asserts the outputs without a second "outputs safe"
    assert len(safe) == 1 and safe[0].data["lines"] == SAFE_STATE, [e.message for e in safe]


def test_over_pressure_trips(tmp_path):
    plan = load_plan()
    plan = replace(plan, interlocks=replace(plan.interlocks, p2v_max_bar=40.0))
    r = tripped(tmp_path, plan=plan)
    assert_safe_and_recorded(r, "over_pressure")
    assert "p2v_bar" in r.message and "40 bar" in r.message


@pytest.mark.parametrize(("kind", "channel"), [("open_wire", "p1_bar"), ("stuck", "x_mm")])
def test_sensor_faults_trip(tmp_path, kind, channel):
    r = tripped(tmp_path, [FaultConfig(kind, start_s=0.2, channel=channel)])
    # a stuck input is only "stuck" after the 50 ms hold (5 chunks) plus the chunk edge
    assert_safe_and_recorded(r, "sensor_fault", onset_chunks=2.0 if kind == "open_wire" else 7)
    assert channel in r.message


def test_a_transducer_drifting_off_its_redundant_can_reading_trips(tmp_path):
    """p2V's transducer drifts 5 bar/s from 0.3 s: every other check sees a healthy
    signal, and before the bench never compared it with the gateway's reading (the
    check existed, no loop called it), so the over-pressure interlock read a wrong p2V."""
    r = tripped(tmp_path, [FaultConfig("drift", start_s=0.3, channel="p2v_bar",
                                       magnitude=0.5)])          # 0.5 V/s = 5 bar/s
    # 2 bar off after 0.4 s, then the 5-chunk hold
    assert_safe_and_recorded(r, "sensor_fault", onset_chunks=60)
    assert r.trip["channel"] == "p2v_bar"
    assert "sensor fault (drift): p2v_bar: DAQ " in r.message and \
        "the DAQ and the CAN gateway's redundant reading disagree for 5 chunks" in r.message
    onset = r.trip["sample_index"] / load_rig_config("sim").rate_hz
    assert 0.3 + 0.4 < onset < 0.3 + 0.4 + 0.15, onset


@pytest.mark.parametrize(("start_s", "duration_s"), [(0.95, 0.2), (0.80, 0.4)])
def test_a_noise_burst_in_a_knock_is_recorded_and_that_knock_never_passes(
        tmp_path, start_s, duration_s):
    """Noise on p1 during the second knock (an EMI burst): the bench's health check saw
    it and nothing heard, so the knock read PASS on features taken through it. The
    second burst begins in the first knock's recording (after its window) and lasts
    into the second knock: that recording opens with it."""
    from analysis.verdict import Verdict
    from tests.plan_helpers import first_case

    burst = FaultConfig("noise_burst", start_s=start_s, duration_s=duration_s,
                        channel="p1_bar", magnitude=0.2)
    r = run(first_case(2), sim_rig([burst]), tmp_path, report=False, rrd=False,
            catalogue=False)
    assert r.outcome == "done" and r.verdict.verdict is Verdict.FAIL
    # it began 49 ms before the knock window and lasted through it
    assert r.cases["V105_q10"].cause.startswith("r2: p1_bar noise "), r.verdict.cause
    assert "a noise burst on p1_bar in the knock window (the bench recorded it)" in \
        r.verdict.cause
    assert r.cases["V105_q10"].done == 2 and r.verdict.cause.count("noise burst") == 1
    first, second = (recordings.open(p) for p in r.recordings)
    with first, second:
        warned = [e for e in second.events if e.kind == "sensor_warning"]
        assert [(e.data["channel"], e.data["phase"]) for e in warned] == [
            ("p1_bar", "start"), ("p1_bar", "end")]          # once a burst, and its end
        assert warned[1].t_s - start_s == pytest.approx(duration_s, abs=0.015)
        in_first = [e for e in first.events if e.kind == "sensor_warning"]
        assert first.events[-1].t_s > start_s if in_first else start_s > first.events[-1].t_s


def test_an_interlock_is_one_function_in_the_list_and_trips_the_run(tmp_path, monkeypatch):
    """The interlocks are a list of checks (bench.interlocks): one added there is
    decided on every chunk, in its place, and trips the run as the shipped ones do."""
    import bench.interlocks as il

    def oil_line_burst(m, v):          # a check the bench does not have
        late = np.flatnonzero(v.c.t_s > 0.4)
        if not late.size:
            return None
        return il.Trip("oil_line_burst", "p1_bar", float("nan"),
                       v.c.first_index + int(late[0]), "oil line burst (a test's check)")

    monkeypatch.setattr(il, "CHUNK_CHECKS", (*il.CHUNK_CHECKS, oil_line_burst))
    r = tripped(tmp_path)
    assert_safe_and_recorded(r, "oil_line_burst")
    assert r.message.endswith("oil line burst (a test's check)"), r.message
    assert 0.4 < r.trip["sample_index"] / load_rig_config("sim").rate_hz < 0.41
    # in its place: a railed input still trips as a broken wire, not as the new check
    r = tripped(tmp_path / "b", [FaultConfig("open_wire", start_s=0.2, channel="p1_bar")])
    assert r.trip["cause"] == "sensor_fault"


def test_heartbeat_loss_trips(tmp_path):
    r = tripped(tmp_path, [FaultConfig("can_silence", start_s=0.3)])
    # lost = no heartbeat for the 0.35 s timeout after the last one (10 Hz)
    assert_safe_and_recorded(r, "heartbeat_lost", onset_chunks=50)


def test_daq_overflow_trips(tmp_path):
    r = tripped(tmp_path, [FaultConfig("daq_overflow", start_s=0.3, magnitude=500)])
    assert_safe_and_recorded(r, "daq_overflow")
    assert "500 samples" in r.message


def test_knock_that_does_not_fire_fails_safely(tmp_path):
    r = tripped(tmp_path, [FaultConfig("knock_no_fire", start_s=0.0)])
    assert r.outcome == "failed" and r.exit_code == 4
    assert "did not rise" in r.message
    rec = recordings.open(r.recordings[-1])
    assert rec.events[-1].kind in ("error", "safe_state") or any(
        e.kind == "safe_state" for e in rec.events)


def test_consumer_crash_leaves_outputs_safe(tmp_path, monkeypatch):
    from bench import live_twin

    def boom(self, first, meas):
        raise RuntimeError("twin exploded")

    monkeypatch.setattr(live_twin.LiveTwin, "_chunk", boom)
    plan = load_plan()
    plan = replace(plan, cases=(replace(plan.cases[0], repetitions=1),))
    cr = CaseRun(sim_rig(), plan, plan.cases[0], tmp_path, Prompter("yes"), stop_flag=[])
    with pytest.raises(RuntimeError, match="twin failed: RuntimeError: twin exploded"):
        cr.run()
    assert cr.daq.is_safe()
    assert {w.line: w.state for w in cr.daq.line_log} == SAFE_STATE


def test_steady_state_timeout_names_the_channel(tmp_path):
    plan = load_plan()
    plan = replace(plan, steady=replace(plan.steady, timeout_s=0.1))
    r = tripped(tmp_path, plan=plan)
    assert r.outcome == "failed"
    assert "no steady state within 0.1 s" in r.message and "bar, expected" in r.message


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_leave_a_valid_recording_and_safe_outputs(tmp_path, sig):
    out = tmp_path / "out"
    p = cli_process("run", "--speed", "realtime",
                    "--out", str(out), "--no-report", stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(out.glob("*.mcap")):
        time.sleep(0.05)
    time.sleep(0.6)
    os.kill(p.pid, sig)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == (130 if sig == signal.SIGINT else 143), stdout + stderr
    assert "safe state" in stdout
    # said as soon as the run stopped, before its record is finished (the technician who
    # pressed Ctrl-C waits seconds for the recordings and the .rrd), and once more at the end
    lines = stdout.splitlines()
    said = [i for i, line in enumerate(lines) if line.startswith(
        "outputs are in the safe state (knock released, dump open, pump off)")]
    assert len(said) == 2 and "finishing the run's record" in lines[said[0]], stdout
    assert said[0] < next(i for i, line in enumerate(lines) if line.startswith("recordings:"))
    mcaps = sorted(out.glob("*.mcap"))
    assert mcaps
    for m in mcaps:
        assert check(m).complete, m
    rec = recordings.open(mcaps[-1])
    kinds = [e.kind for e in rec.events]
    assert "abort" in kinds
    safe = [e for e in rec.events if e.kind == "safe_state"]
    assert safe and safe[-1].data["lines"] == SAFE_STATE


def test_bad_plans_and_rig_configs(tmp_path):
    data = {"cases": [{"id": "a", "volume_cm3": 105, "q20_lpm": 10, "p20_bar": 90}]}
    with pytest.raises(PlanError, match=r"cases\[0\]\.p20_bar: must be below p10_bar"):
        parse_plan(data, "p.toml")
    with pytest.raises(PlanError, match=r"windows\.post_trigger: unknown key"):
        parse_plan({"cases": [{"volume_cm3": 105, "q20_lpm": 10}],
                    "windows": {"post_trigger": 1}}, "p.toml")
    with pytest.raises(PlanError, match="cases: at least one"):
        parse_plan({}, "p.toml")
    bad = tmp_path / "plan.toml"
    bad.write_text("[[cases]]\nvolume_cm3 = 'big'\nq20_lpm = 10\n")
    r = cli_run("run", str(bad),
                capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "plan.toml: cases[0].volume_cm3: expected a number" in r.stderr
    rig = tmp_path / "rig.toml"
    rig.write_text("[daq]\nbackend = 'sim'\n")
    r = cli_run("run", "--rig", str(rig),
                capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "rig.toml: daq.rate_hz: missing" in r.stderr
    assert "Traceback" not in r.stderr


def test_the_loops_load_is_its_own_work_not_the_simulated_worlds(tmp_path, monkeypatch):
    """At full speed the loop waits, each chunk, for the CAN reader to take what the
    simulated gateway sent (a stand-in for time passing); that wait was counted as the
    loop's work: `--speed max` showed 'load 104-110%' where a real-time run of the same
    plan shows 20-27 %. With each wait made 30 ms (3 chunk periods), the recorded
    processing time stays the loop's own."""
    from drivers.sim_rig import SimRigBackend
    from tests.plan_helpers import first_case

    waited = []
    slow = SimRigBackend.sync

    def sync(self, frames_received, timeout_s=1.0):
        time.sleep(0.03)
        waited.append(1)
        return slow(self, frames_received, timeout_s)
    monkeypatch.setattr(SimRigBackend, "sync", sync)
    r = run(first_case(1), sim_rig(), tmp_path, rrd=False, report=False, catalogue=False)
    assert waited and r.exit_code == 0
    with recordings.open(r.recordings[0]) as rec:
        stats = rec.loop_stats
    assert stats and all(s["proc_p50_s"] < 0.03 for s in stats), stats
