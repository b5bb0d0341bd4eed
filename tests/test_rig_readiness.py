"""Ready for a real rig, against a simulated rig as awkward as hardware: one time base
(host-stamped CAN, clock mapping), knock timing under DO latency and jitter, CAN faults
of the bench's own adapter, fail-safe outputs and the watchdog, SIGHUP, preflight."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

import recordings
from bench.loop import CaseRun
from bench.prompts import Prompter
from bench.run import run
from drivers.can_gateway import CanGateway, bus_kwargs
from drivers.config import SAFE_STATE, FaultConfig, load_rig_config
from tests.cli_helpers import cli_in_process
from tests.cli_process import cli_process, cli_run
from tests.plan_helpers import first_case
from tests.rig_helpers import rig_config as sim_rig

SHIPPED_RIG = Path(load_rig_config("sim").origin)


# -- one time base -----------------------------------------------------------------------
def test_a_host_stamped_heartbeat_is_judged_by_its_arrival():
    """The old bug: after one epoch-stamped heartbeat, check_heartbeat(3600.0) was True."""
    cfg = load_rig_config("sim")
    now = [100.0]
    gw = CanGateway(cfg.can, cfg.origin, bus=can.Bus(interface="virtual", channel="t_ep"),
                    clock=lambda: now[0])
    hb = gw.db.get_message_by_name("GW_Heartbeat")
    gw.handle(can.Message(arbitration_id=hb.frame_id, is_extended_id=False,
                          timestamp=time.time(), data=hb.encode(
                              {"State": 1, "ErrorFlags": 0, "AliveCounter": 0})))
    assert gw.check_heartbeat(100.1)
    assert not gw.check_heartbeat(100.0 + 3600.0)
    assert not gw.check_heartbeat(3600.0 + time.time())
    gw.bus.shutdown()


@pytest.fixture(scope="module")
def knock_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("one")
    r = run(first_case(4), sim_rig(channel="t_onerun"), out, report=False, rrd=False)
    assert r.outcome == "done", r.message
    return r


def test_frames_keep_their_interface_timestamp_and_get_sample_clock_time(knock_run):
    rec = recordings.open(knock_run.recordings[0])
    f = rec.can_frames
    rx = f[f["rx"]]
    assert len(rx) > 1000
    # the interface stamps epoch seconds (with the adapter's offset); t_s is the DAQ's
    assert np.all(rx["interface_timestamp"] > 1.6e9)
    assert rx["t_s"].min() >= 0.0 and rx["t_s"].max() <= rec.duration_s() + 0.05
    # the map is learnt over the case: the last recording has seen every read of it
    clock = recordings.open(knock_run.recordings[-1]).metadata["prvbench.clock"]
    assert clock["host_at_sample0_s"] is not None and clock["reads"] > 300
    # the simulated DAQ crystal runs 40 ppm fast against the host: the map finds it
    assert clock["drift_ppm"] == pytest.approx(-40.0, abs=5.0)


def test_can_and_daq_views_of_p2v_line_up_within_one_chunk(knock_run):
    rec = recordings.open(knock_run.recordings[0])
    knock = next(e for e in rec.events if e.kind == "knock_detected").data["t_knock_s"]
    daq = rec.signal("p2v_bar")
    rows = [(s["t_s"], s["signals"]["p2V"]) for s in rec.can_signals
            if s["message"] == "GW_Pressures"]
    t_can, p_can = np.array(rows).T

    def crossing(t, p):
        sel = t > knock
        return float(t[sel][np.argmax(p[sel] > 40.0)])

    chunk = load_rig_config("sim").chunk_s
    assert abs(crossing(t_can, p_can) - crossing(daq.t_s, daq.values)) <= chunk


def test_silence_of_host_stamped_frames_trips_within_timeout_plus_a_chunk(tmp_path):
    r = run(first_case(1), sim_rig([FaultConfig("can_silence", start_s=0.3)], "t_sil"),
            tmp_path, report=False, rrd=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "heartbeat_lost"
    rec = recordings.open(r.recordings[-1])
    hb_id = 0x80
    f = rec.can_frames
    last_hb = float(f["t_s"][(f["arbitration_id"] == hb_id) & f["rx"]].max())
    cfg = load_rig_config("sim")
    t_trip = r.trip["detected_index"] / cfg.rate_hz + cfg.chunk_s     # end of that chunk
    assert t_trip - last_hb <= cfg.can.heartbeat_timeout_s + cfg.chunk_s + 1e-6
    assert t_trip - last_hb > cfg.can.heartbeat_timeout_s


def test_a_hung_gateway_repeating_its_frames_trips_the_heartbeat_interlock(tmp_path):
    """Its CAN controller's cyclic transmission keeps sending the last heartbeat, alive
    counter frozen: the heartbeat arrived on time, so the interlock never tripped while
    the gateway obeyed no command (its pump and dump path to the safe state was dead)."""
    r = run(first_case(1), sim_rig([FaultConfig("can_frozen", start_s=0.3)], "t_frz"),
            tmp_path, report=False, rrd=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "heartbeat_lost", r.message
    assert "repeated since with a frozen alive counter: the gateway hangs" in r.message
    with recordings.open(r.recordings[-1]) as rec:
        f = rec.can_frames
    hb = f["t_s"][(f["arbitration_id"] == 0x80) & f["rx"]]
    assert (hb > 0.3).sum() >= 2          # heartbeats kept arriving after it hung
    cfg = load_rig_config("sim")
    t_trip = r.trip["detected_index"] / cfg.rate_hz + cfg.chunk_s
    assert t_trip - 0.3 <= cfg.can.heartbeat_timeout_s + 0.1 + cfg.chunk_s


def test_a_gateway_whose_data_stop_while_its_heartbeat_goes_on_trips(tmp_path):
    """Its acquisition task died, its heartbeat task did not: the redundant readings the
    drift check compares with went quietly stale (the check skips old values, so as not
    to trip on latency) and nothing said so."""
    r = run(first_case(1), sim_rig([FaultConfig("can_data_silence", start_s=0.3)],
                                   "t_dsil"), tmp_path, report=False, rrd=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "gateway_fault", r.message
    assert r.message.startswith("interlock gateway_fault on can: CAN gateway's data stopped (")
    assert "while its heartbeat goes on" in r.message
    with recordings.open(r.recordings[-1]) as rec:
        f = rec.can_frames
    rx = f["rx"] & (f["t_s"] > 0.3 + 0.01)
    assert (f["arbitration_id"][rx] == 0x80).sum() >= 2        # the heartbeat went on
    assert not np.isin(f["arbitration_id"][rx], [0x180, 0x181]).any()   # the data did not
    cfg = load_rig_config("sim")
    t_trip = r.trip["detected_index"] / cfg.rate_hz + cfg.chunk_s
    assert cfg.can.heartbeat_timeout_s < t_trip - 0.3 <= cfg.can.heartbeat_timeout_s + \
        3 * cfg.chunk_s


def test_a_gateway_whose_data_never_come_trips_after_the_grace(tmp_path):
    """Its heartbeat fine from the start, its data frames never taken (another firmware's
    ids or lengths; here its acquisition task dead from the start): the data timeout
    judged only readings that had come, so the DAQ-vs-CAN check had nothing to compare
    and a plan without an oil condition read PASS. It trips once the grace and the data
    timeout have passed, naming each missing reading and its DBC signal."""
    plan = first_case(1)
    plan = replace(plan, conditions=replace(plan.conditions, oil_temp_degc=None))
    r = run(plan, sim_rig([FaultConfig("can_data_silence", start_s=0.0)], "t_dnev"),
            tmp_path, report=False, rrd=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "gateway_fault", r.message
    assert "CAN gateway's data never came (p1_bar (GW_Pressures.p1), p2v_bar " \
           "(GW_Pressures.p2V), x_mm (GW_Displacements.x_prv)" in r.message
    assert not r.verdict.passed and r.verdict.done == 0
    cfg = load_rig_config("sim")
    t_trip = r.trip["detected_index"] / cfg.rate_hz + cfg.chunk_s
    assert plan.interlocks.heartbeat_grace_s <= t_trip <= \
        plan.interlocks.heartbeat_grace_s + 2 * cfg.chunk_s


def test_a_gateway_that_answers_no_command_trips(tmp_path):
    """Its command task dead, its heartbeat and data fine: BENCH_Command (the CAN path to
    the safe state: pump off, dump open) was neither obeyed nor echoed, GW_CommandAck was
    stored and never looked at, and the run read PASS. No echo within the heartbeat
    timeout trips; a healthy gateway's echoes keep every command answered."""
    r = run(first_case(2), sim_rig([FaultConfig("can_command_deaf", start_s=0.4)],
                                   "t_deaf"), tmp_path, report=False, rrd=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "gateway_fault", r.message
    assert "CAN gateway does not answer the bench's commands (none acknowledged in " in \
        r.message and "the CAN path to the safe state (pump off, dump open) is gone" in \
        r.message
    cfg = load_rig_config("sim")
    t_trip = r.trip["detected_index"] / cfg.rate_hz + cfg.chunk_s
    assert cfg.can.heartbeat_timeout_s < t_trip - 0.4 <= cfg.can.heartbeat_timeout_s + \
        0.1 + 2 * cfg.chunk_s                  # + one command period (10 Hz)
    with recordings.open(r.recordings[-1]) as rec:
        f = rec.can_frames
    rx = f["rx"] & (f["t_s"] > 0.4 + 0.02)
    assert (f["arbitration_id"][rx] == 0x80).sum() >= 2        # the heartbeat went on
    assert not (f["arbitration_id"][rx] == 0x201).any()         # no echo after it died
    ok = run(first_case(1), sim_rig([], "t_deaf_ok"), tmp_path / "ok", report=False,
             rrd=False)
    assert ok.outcome == "done" and ok.verdict.passed, ok.message


def test_an_echo_answers_its_command_and_those_before_it_only():
    cfg = load_rig_config("sim")
    t = [0.0]
    gw = CanGateway(cfg.can, cfg.origin, bus=can.Bus(interface="virtual", channel="t_echo"),
                    clock=lambda: t[0])
    assert gw.unanswered_s() is None
    for t[0] in (1.0, 1.1, 1.2):
        assert gw.command(pump=True)         # counters 1, 2, 3
    t[0] = 1.5
    assert gw.unanswered_s() == pytest.approx(0.5)
    gw._answered(2)                          # 1 and 2 answered, 3 waits
    assert gw.unanswered_s() == pytest.approx(0.3)
    gw._answered(2)                          # a repeat answers nothing more
    gw._answered(9)                          # nor an echo of a command never sent
    assert gw.unanswered_s() == pytest.approx(0.3)
    gw._answered(3)
    assert gw.unanswered_s() is None
    gw.bus.shutdown()


@pytest.mark.parametrize(("flags", "said"), [
    (0, "sensor fault while its state says ready (error flags 0x02)"),
    (10, "sensor fault, over-pressure while its state says ready (error flags 0x0a)"),
    (4, "pump fault while its state says ready (error flags 0x04)")])
def test_a_ready_gateway_raising_its_error_flags_trips(tmp_path, flags, said):
    """The gateway's heartbeat said 'ready' with its sensor-fault or over-pressure flag
    raised: only a heartbeat in the fault state tripped, so the run went on and could
    read PASS while the gateway itself reported a fault. Any flag trips, named as the
    DBC's comment on ErrorFlags names its bits; the heartbeat it tripped on is in the
    recording (frames that came after the last chunk was recorded were dropped)."""
    r = run(first_case(2), sim_rig([FaultConfig("can_gateway_flags", start_s=0.4,
                                                magnitude=flags)], f"t_flg{flags}"),
            tmp_path, report=False, rrd=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "gateway_fault", r.message
    assert r.message == f"interlock gateway_fault on can: CAN gateway reports {said}"
    assert not r.verdict.passed
    with recordings.open(r.recordings[-1]) as rec:
        f = rec.can_frames
    hb = f["data"][f["rx"] & (f["arbitration_id"] == 0x80)]
    assert hb[-1, 0] == 1 and hb[-1, 1] == (flags or 2)   # its last: ready, flags raised
    cfg = load_rig_config("sim")
    assert r.trip["detected_index"] / cfg.rate_hz - 0.4 <= 0.1 + 2 * cfg.chunk_s


def test_a_gateway_that_restarts_trips_and_its_counters_are_no_lost_frames(tmp_path):
    """A gateway's watchdog reset mid-run: its heartbeat said boot, its data stopped and
    its commands went unanswered for its boot, then it was ready again with its alive
    counters from 0, and nothing tripped on it. Its first boot heartbeat trips; the
    counters it restarted are not counted as frames lost."""
    r = run(first_case(2), sim_rig([FaultConfig("can_gateway_reset", start_s=0.4)],
                                   "t_rst"), tmp_path, report=False, rrd=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "gateway_fault", r.message
    assert "CAN gateway restarted (its heartbeat said boot after ready" in r.message
    cfg = load_rig_config("sim")
    assert r.trip["detected_index"] / cfg.rate_hz - 0.4 <= 0.1 + 2 * cfg.chunk_s
    with recordings.open(r.recordings[-1]) as rec:
        path = rec.metadata["prvbench.can_path"]
    assert path["frames_lost"] == 0, path


def test_the_error_flags_are_named_by_the_dbc():
    from drivers.can_codec import error_flag_names, said_flags

    cfg = load_rig_config("sim")
    gw = CanGateway(cfg.can, cfg.origin, bus=can.Bus(interface="virtual", channel="t_fn"))
    assert gw.flag_names == {0: "bus-off", 1: "sensor fault", 2: "pump fault",
                             3: "over-pressure"}
    gw.bus.shutdown()
    assert said_flags(0x21, gw.flag_names) == "bus-off, bit 5"
    assert said_flags(0, gw.flag_names) == ""
    import cantools

    bare = cantools.database.load_string('VERSION ""\nBU_: GW\nBO_ 128 GW_Heartbeat: 3 GW\n'
                                         ' SG_ ErrorFlags : 8|8@1+ (1,0) [0|255] "" GW\n')
    assert error_flag_names(bare) == {} and said_flags(2, {}) == "bit 1"


def test_a_fault_bit_mask_is_a_whole_number(tmp_path):
    from drivers.config import ConfigError

    text = SHIPPED_RIG.read_text().replace(
        "faults = []", 'faults = [{ kind = "can_gateway_flags", start_s = 1.0, '
        'magnitude = 2.5 }]')
    (tmp_path / "r.toml").write_text(text)
    with pytest.raises(ConfigError, match=r"magnitude: can_gateway_flags takes a whole "
                                          r"number, got 2\.5"):
        load_rig_config(str(tmp_path / "r.toml"))


def test_a_daq_that_is_gone_is_never_called_safe_and_its_recording_is_finished(tmp_path):
    """The USB device removed mid-run: every read and line write fails. Before, the
    failed safe state replaced the error that said why, the recording was left without
    its end, and the terminal said the outputs were safe."""
    out = tmp_path / "run"
    rig = tmp_path / "unplugged.toml"
    text = SHIPPED_RIG.read_text()
    assert "faults = []" in text
    rig.write_text(text.replace("faults = []", 'faults = [{ kind = "daq_unplugged", '
                                'start_s = 1.0 }]').replace('speed = "realtime"',
                                                             'speed = "max"'))
    shutil.copy(SHIPPED_RIG.parent / "fig2_gateway.dbc", tmp_path)
    r = cli_in_process("run", "--rig", rig, "--yes", "--no-catalogue", "--no-report",
                       "--out", out)
    assert r.returncode == 4, r.stderr
    lines = r.stdout.strip().splitlines()
    assert not any("outputs are in the safe state" in ln for ln in lines)
    assert any(ln.startswith("the outputs could NOT be put in the safe state: safe state "
                             "incomplete: knock, dump, pump: NI-DAQmx: device Dev1 is not "
                             "present (error -201003") for ln in lines), lines
    assert lines[-1].startswith("verdict: INCOMPLETE: 1/12 knocks; case V105_q10: NI-DAQmx: "
                                "device Dev1 is not present"), lines[-1]
    record = json.loads((out / "run.json").read_text())
    assert record["safe_state_error"].startswith("safe state incomplete: knock, dump, pump")
    cut = out / "fig4_V105_q10_r2.mcap"
    with recordings.open(cut) as rec:          # finished, and saying how it ended
        assert rec.metadata["prvbench.end"]["status"] == "failed"
        kinds = [e.kind for e in rec.events]
    assert "safe_state_failed" in kinds and "safe_state" not in kinds   # never "safe"


def test_a_stalled_daq_is_a_procedure_failure_whose_safe_state_nothing_confirms(tmp_path):
    """The sample clock stops (new fault kind daq_stalled; the simulated DAQ never
    stalled): reads time out while the outputs can be written. The case stops as a
    procedure failure with the safe state written, and the terminal no longer says the
    outputs "are in the safe state" as if read back: each confirmation is said unread."""
    from bench.run import SAFE_STATE_SAID, outputs_line

    r = run(first_case(2), sim_rig([FaultConfig("daq_stalled", start_s=1.0)], "t_stall"),
            tmp_path, report=False, rrd=False, catalogue=False)
    assert (r.outcome, r.exit_code) == ("failed", 4), r.message
    assert r.verdict.verdict.value == "INCOMPLETE" and r.verdict.done == 1
    assert "(error -200284, injected): the sample clock stopped" in r.verdict.cause
    assert not r.safe_state_error and not r.pump_stop_seen and not r.relieved
    assert outputs_line(r) == (f"{SAFE_STATE_SAID} as written; nothing read back confirms "
                               "it (the warnings say why): check the bench before touching it")
    unread = [w for w in r.warnings if "could not be read" in w or "is not read" in w]
    assert len(unread) == 3, r.warnings     # the pump's feedback, the relief, the knock
    with recordings.open(r.recordings[-1]) as rec:
        assert rec.metadata["prvbench.end"]["status"] == "failed"


# -- knock timing from the hardware ------------------------------------------------------
def test_knock_detection_is_within_one_sample_over_30_knocks(tmp_path):
    """DO latency (2 ms) and jitter (1 ms) on, and the hardware running ahead of the loop:
    every detected knock is within one sample of the rig's true loop-back edge."""
    plan = first_case(30, post_trigger_s=0.06, release_wait_s=0.12, pre_trigger_s=0.02)
    plan = replace(plan, steady=replace(plan.steady, hold_s=0.03))
    cr = CaseRun(sim_rig(channel="t_30"), plan, plan.cases[0], tmp_path, Prompter("yes"),
                 stop_flag=[])
    out = cr.run()
    truth = [k.line_index for k in cr.daq.model.knocks]
    fires = [w for w in cr.daq.line_log if w.line == "knock" and w.state]
    assert len(out) == len(truth) == 30
    err = [o.knock_detected_s * cr.daq.rate_hz - k for o, k in zip(out, truth, strict=True)]
    assert max(abs(e) for e in err) <= 1.0
    # the command and the edge are apart by the software-timed latency, never zero
    lat = [k - w.hw_index for k, w in zip(truth, fires, strict=True)]
    assert min(lat) >= 0.002 * cr.daq.rate_hz - 1 and max(lat) <= 0.003 * cr.daq.rate_hz + 1
    assert any(w.hw_index > w.sample_index for w in fires)     # the hardware was ahead
    np.save(tmp_path / "err.npy", np.array(err))
    # the edge falls between samples, and the knock line is the scan's last channel: a
    # USB-6009 converts it 4 x 20.8 us after the sample clock. On its own conversion
    # times the detection is unbiased against the true edge; on the sample clock it was
    # 0.8 of a sample early on average
    line_s = cr.daq.sample_offsets_s()["knock_line_v"]
    assert line_s == pytest.approx(4 / 48_000)
    true_s = np.array([k.line_t_s for k in cr.daq.model.knocks])
    got = np.array([o.knock_detected_s for o in out])
    bias = float(np.mean(got - true_s)) * cr.daq.rate_hz           # in samples
    assert abs(bias) < 0.2, bias
    assert float(np.mean(got - line_s - true_s)) * cr.daq.rate_hz < -0.6
    assert np.ptp(true_s * cr.daq.rate_hz % 1.0) > 0.5       # edges really between samples


def test_a_knock_line_high_while_armed_is_a_procedure_failure(tmp_path, monkeypatch):
    from drivers import rig_model

    def stuck_high(self, ch, v, k0, n):      # the loop-back reads high whatever is commanded
        return np.full(n, 5.0) if ch.name == "knock_line_v" else v

    monkeypatch.setattr(rig_model.RigModel, "_apply_faults", stuck_high)
    r = run(first_case(1), sim_rig(channel="t_stuck"), tmp_path, report=False, rrd=False)
    assert r.outcome == "failed" and r.exit_code == 4
    assert "knock line knock_line_v reads 5.00 V while armed" in r.message
    assert r.verdict.verdict.value == "INCOMPLETE"


# -- the bench's own CAN path ------------------------------------------------------------
@pytest.mark.parametrize(("kind", "cause", "text"), [
    ("can_tx_full", "can_send", "CAN sends failed in a row: CanOperationError"),
    ("can_adapter_bus_off", "can_bus_off", "adapter is bus-off"),
    ("can_error_passive", "can_error_passive", "adapter is error-passive"),
    ("can_unplugged", "can_receive", "CAN receive errors in a row"),
])
def test_adapter_faults_trip_an_interlock_never_an_exception(tmp_path, kind, cause, text):
    r = run(first_case(1), sim_rig([FaultConfig(kind, start_s=0.2)], f"t_{kind}"), tmp_path,
            report=False, rrd=False)
    assert r.outcome == "interlock" and r.exit_code == 3, r.message
    assert r.trip["cause"] == cause and text in r.message
    assert (tmp_path / "run.json").exists()
    rec = recordings.open(r.recordings[-1])
    assert rec.metadata["prvbench.end"]["status"] == "interlock"


def test_a_downed_adapter_loses_what_the_bus_carried_and_never_delivers_it_late():
    """A downed interface receives nothing. The simulated one kept the frames queued, so
    the loop, waiting at full speed for the reader to take every frame sent, waited its
    1 s timeout on each chunk after the trip: a can_unplugged run took 92 s of wall for
    2 s of sample time, and its trip said 98 errors in a row where 10 trip it."""
    from drivers.sim_adapter import SimAdapterBus

    down = {"on": True}
    unplugged = FaultConfig("can_unplugged", start_s=0.0)
    bus = SimAdapterBus(replace(load_rig_config("sim").can, channel="t_down"),
                        lambda kind: unplugged if kind == "can_unplugged" and down["on"]
                        else None)
    tx = can.Bus(interface="virtual", channel="t_down")
    for i in range(5):
        tx.send(can.Message(arbitration_id=0x100, data=[i], is_extended_id=False))
    with pytest.raises(can.CanOperationError, match="Network is down"):
        bus.recv(0.01)
    assert bus.down_lost == 5          # counted lost: nothing waits for them
    down["on"] = False
    tx.send(can.Message(arbitration_id=0x100, data=[9], is_extended_id=False))
    got = bus.recv(0.5)
    assert got is not None and list(got.data) == [9]
    assert bus.recv(0.0) is None
    tx.shutdown()
    bus.shutdown()


def test_error_frames_are_counted_apart_from_unknown_ids():
    cfg = load_rig_config("sim")
    gw = CanGateway(cfg.can, cfg.origin, bus=can.Bus(interface="virtual", channel="t_ef"))
    gw.handle(can.Message(arbitration_id=0x004, is_error_frame=True,
                          data=bytes([0, 0x10, 0, 0, 0, 0, 0, 0])))
    assert gw.counters.error_frames == 1 and gw.counters.unknown_ids == 0
    assert gw.health().cause == "can_error_passive"
    gw.handle(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8)))
    assert gw.counters.bus_off_events == 1 and gw.health().cause == "can_bus_off"
    frames = gw.drain().frames
    assert [f.error_frame for f in frames] == [True, True]
    gw.bus.shutdown()


def test_can_bus_table_and_receive_own_messages_reach_can_bus(tmp_path):
    from drivers.config import parse_rig_config
    from tests.test_strict_inputs import RIG, edited

    d = edited(RIG, lambda d: d["can"].update(
        interface="pcan", channel="PCAN_USBBUS1", receive_own_messages=True,
        bus={"fd": True, "data_bitrate": 2_000_000, "app_name": "prvbench"}))
    cfg = parse_rig_config(d, "r.toml")
    kw = bus_kwargs(cfg.can)
    assert kw == {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 500_000,
                  "receive_own_messages": True, "fd": True, "data_bitrate": 2_000_000,
                  "app_name": "prvbench"}
    sock = bus_kwargs(replace(cfg.can, interface="socketcan", bus={}))
    assert "bitrate" not in sock        # set with `ip link set can0 type can bitrate ...`


# -- outputs ----------------------------------------------------------------------------
def test_the_shipped_rigs_are_fail_safe_and_toggle_a_watchdog(knock_run):
    for name in ("sim", "ni"):
        cfg = load_rig_config(name)
        assert cfg.energised_in_safe_state() == []
        assert "watchdog" in cfg.lines
        # active-low loads: the safe state is all lines high, as a USB-6009 powers up
        assert [cfg.level(k, SAFE_STATE[k]) for k in SAFE_STATE] == [True, True, True]
        assert cfg.level("knock", True) is False and cfg.level("dump", False) is False


def test_a_bare_line_keeps_its_old_meaning_and_is_warned(tmp_path):
    from drivers.config import parse_rig_config
    from tests.test_strict_inputs import RIG, edited

    d = edited(RIG, lambda d: d["daq"].update(lines={"knock": "Dev1/port0/line0",
                                                     "dump": "Dev1/port0/line1",
                                                     "pump": "Dev1/port0/line2"}))
    cfg = parse_rig_config(d, "r.toml")
    assert cfg.energised_in_safe_state() == ["dump"] and cfg.level("dump", True) is True
    r = run(first_case(1), replace(cfg, can=replace(cfg.can, channel="t_bare")).with_sim(
        speed="max"), tmp_path, report=False, rrd=False)
    assert any("daq.lines.dump: the safe state energises this output" in w
               for w in r.warnings)


def test_watchdog_toggles_every_chunk(tmp_path):
    plan = first_case(1)
    cr = CaseRun(sim_rig(channel="t_wd"), plan, plan.cases[0], tmp_path, Prompter("yes"),
                 stop_flag=[])
    cr.run()
    chunks = cr.daq.read_index // cr.rig.chunk_samples
    assert cr.daq.watchdog_toggles == chunks


def test_a_device_fifo_overflow_trips(tmp_path):
    r = run(first_case(1), sim_rig([FaultConfig("daq_fifo_overflow", start_s=0.4)], "t_fifo"),
            tmp_path, report=False, rrd=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "daq_overflow"
    assert "-200361" in r.message


def test_sighup_stops_like_sigterm_with_exit_129(tmp_path):
    out = tmp_path / "out"
    p = cli_process("run", "--speed", "realtime",
                    "--out", str(out), "--no-report", stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(out.glob("*.mcap")):
        time.sleep(0.05)
    time.sleep(0.6)
    os.kill(p.pid, signal.SIGHUP)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 129, stdout + stderr
    assert "verdict: ABORTED" in stdout and "stopped by SIGHUP" in stdout
    rec = recordings.open(sorted(out.glob("*.mcap"))[-1])
    assert any(e.kind == "abort" and "SIGHUP" in e.message for e in rec.events)
    safe = [e for e in rec.events if e.kind == "safe_state"]
    assert safe and safe[-1].data["lines"] == SAFE_STATE


def test_a_real_rig_without_its_runtime_stops_before_any_prompt(tmp_path):
    r = cli_run("run", "--rig", "ni", "--out",
                str(tmp_path / "o"), capture_output=True, text=True, timeout=60,
                stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and "the rig is not ready: NI-DAQmx runtime" in r.stderr
    assert "Install the" not in r.stdout + r.stderr       # no operator step was asked


def _rig_with_dbc(tmp_path: Path, channel: str, cycles_ms: dict[int, int | None]):
    """The shipped simulated rig on a copy of its DBC whose GenMsgCycleTime of the given
    frame ids is changed (None: the attribute removed), on a CAN channel of its own."""
    import re

    cfg = sim_rig(channel=channel)
    text = cfg.can.dbc.read_text()
    for fid, ms in cycles_ms.items():
        line = re.compile(rf'^BA_ "GenMsgCycleTime" BO_ {fid} \d+;\n', re.M)
        assert line.search(text), fid
        text = line.sub("" if ms is None else f'BA_ "GenMsgCycleTime" BO_ {fid} {ms};\n', text)
    dbc = tmp_path / "gateway.dbc"
    dbc.write_text(text)
    return replace(cfg, can=replace(cfg.can, dbc=dbc))


def test_the_simulated_gateway_sends_each_message_at_its_dbc_cycle_time(tmp_path):
    """A slow redundant message (displacements every 0.5 s, longer than the heartbeat
    timeout) is slow, not stopped: no trip; its frames come at the DBC's rate. Before,
    the gateway sent at fixed rates whatever the DBC said, and any redundant reading
    older than the heartbeat timeout tripped 'data stopped'."""
    rig = _rig_with_dbc(tmp_path, "t_cycle", {0x181: 500, 0x182: 200})
    r = run(first_case(1), rig, tmp_path / "out", report=False, rrd=False, catalogue=False)
    assert r.outcome == "done", r.message
    # ... but a drift check that can never compare it says so, once
    blind = [w for w in r.warnings if "never cross-checked" in w]
    assert len(blind) == 2 and blind[0].startswith("x_mm: its CAN message comes every 0.5 s")
    assert blind[1].startswith("x_rv_mm: its CAN message comes every 0.5 s"), blind
    with recordings.open(r.recordings[-1]) as rec:
        f = rec.can_frames
    # at full speed the frames' host timestamps are compressed: count them instead,
    # against the 1 kHz pressures over the same recording
    n = {fid: int((f["rx"] & (f["arbitration_id"] == fid)).sum())
         for fid in (0x180, 0x181, 0x182, 0x80)}
    assert n[0x180] > 500, n
    for fid, period_s in ((0x181, 0.5), (0x182, 0.2), (0x80, 0.1)):
        assert abs(n[fid] - n[0x180] * 0.001 / period_s) <= 1.5, (hex(fid), n)
    # plan check says it before any run (the DBC copy beside a rig file of its own)
    text = Path(load_rig_config("sim").origin).read_text()
    (tmp_path / "slow.toml").write_text(text.replace('dbc = "fig2_gateway.dbc"',
                                                     f'dbc = "{rig.can.dbc}"'))
    pc = cli_in_process("plan", "check", "fig4", "--rig", tmp_path / "slow.toml")
    assert pc.returncode == 0, pc.stderr
    assert "warning: x_mm: its CAN message comes every 0.5 s" in pc.stdout
    gw = CanGateway(rig.can, rig.origin, bus=can.Bus(interface="virtual", channel="t_c2"))
    assert gw.data_timeout_s["x_mm"] == pytest.approx(1.75)           # 3.5 cycles of 0.5 s
    assert gw.data_timeout_s["p2v_bar"] == rig.can.heartbeat_timeout_s    # 1 ms: the floor
    gw.bus.shutdown()


def test_a_slow_message_that_stops_still_trips_after_its_own_timeout(tmp_path):
    rig = _rig_with_dbc(tmp_path, "t_cycle3", {0x181: 200})
    rig = replace(rig, sim=replace(rig.sim, faults=(FaultConfig("can_data_silence",
                                                                  start_s=0.3),)))
    r = run(first_case(1), rig, tmp_path / "out", report=False, rrd=False, catalogue=False)
    assert r.outcome == "interlock" and r.trip["cause"] == "gateway_fault", r.message
    assert "CAN gateway's data stopped" in r.message


def test_a_dbc_without_the_cycle_time_of_a_message_the_gateway_sends_is_refused(tmp_path):
    """At load, naming the file and message, not as the simulated gateway starts."""
    shipped = sim_rig()
    dbc = shipped.can.dbc.read_text()
    assert 'BA_ "GenMsgCycleTime" BO_ 385 1;\n' in dbc
    (tmp_path / "gateway.dbc").write_text(dbc.replace('BA_ "GenMsgCycleTime" BO_ 385 1;\n', ""))
    text = Path(shipped.origin).read_text()
    assert 'dbc = "fig2_gateway.dbc"' in text
    (tmp_path / "rig.toml").write_text(text.replace('dbc = "fig2_gateway.dbc"',
                                                    'dbc = "gateway.dbc"'))
    r = cli_in_process("run", "--rig", str(tmp_path / "rig.toml"), "--out",
                       str(tmp_path / "o"), "--speed", "max", "--yes", "--no-catalogue")
    assert r.returncode == 2, r.stdout + r.stderr
    assert "rig.toml: can.dbc: gateway.dbc: GW_Displacements: no GenMsgCycleTime" in r.stderr
    assert not (tmp_path / "o").exists()


def test_a_cycle_time_whose_send_time_rounds_to_a_chunks_end_is_sent_in_the_next(tmp_path):
    """9 ms at 9600 S/s in chunks of 96: the 10th frame falls at 863.9999999999999
    samples (9600 * 0.009 * 10), which rounds to the next chunk's first sample; it was
    indexed past the end of the chunk being sent (an IndexError in the gateway)."""
    from drivers.sim_rig import SimRigBackend

    rig = _rig_with_dbc(tmp_path, "t_cycle5", {0x180: 9})
    daq = SimRigBackend(rig, gateway=True)
    gw = daq.gateway
    listener = can.Bus(interface="virtual", channel="t_cycle5")
    gw.start()
    try:
        n = rig.chunk_samples
        assert n == 96 and rig.rate_hz == 9600
        daq.model.chunk_true = {k: np.zeros(n) for k in
                                ("p1_bar", "p2v_bar", "p3_bar", "x_mm", "x_rv_mm", "q2_lpm")}
        for c in range(100):                    # the 9th chunk is the first
            gw.after_chunk(c * n, n)
        ids = []
        while (m := listener.recv(timeout=0)) is not None:
            ids.append(m.arbitration_id)
        assert ids.count(0x180) == 112          # 100 chunks of 10 ms, every 9 ms: 0..111
        assert ids.count(0x181) == 1000
    finally:
        gw.stop()
        listener.shutdown()
