"""The CAN gateway with python-can's virtual bus and the real DBC (cantools)."""

from __future__ import annotations

import contextlib
import time
from dataclasses import replace

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.can_gateway import CanGateway, play_log
from drivers.config import FaultConfig, load_rig_config
from drivers.sim_gateway import READING_NOISE_RMS
from tests.rig_helpers import bring_up, read_for, sync_gateway


def wait_for(pred, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def fresh_channel(name: str):
    cfg = load_rig_config("sim")
    return replace(cfg, can=replace(cfg.can, channel=name))


def test_the_gateways_transducers_have_errors_of_their_own():
    """The simulated gateway is not kinder than a real one: its readings carry a static
    gain and offset error per signal, drawn per rig within a transducer's class (the
    drift check must live with two imperfect transducers); world "twin" reads exactly."""
    from drivers.sim_gateway import READING_ERROR_BOUNDS, reading_errors

    cfg = load_rig_config("sim")
    errs = reading_errors(cfg.sim)
    assert errs == reading_errors(cfg.sim)                       # seeded: one rig, one draw
    assert errs != reading_errors(replace(cfg.sim, seed=cfg.sim.seed + 1))
    for ch, (g, o) in errs.items():
        gb, ob = READING_ERROR_BOUNDS[ch]
        assert abs(g) <= gb and abs(o) <= ob and (g, o) != (0.0, 0.0), ch
    twin = reading_errors(replace(cfg.sim, world="twin"))
    assert set(twin.values()) == {(0.0, 0.0)}


def test_the_gateways_readings_are_noisy_anew_each_run_unless_pinned():
    """A real transducer never reads a steady value twice alike: each reading carries its
    own noise (READING_NOISE_RMS), a new draw each run (sim.noise_run pins it); world
    "twin" reads exactly."""
    from sim import Case
    from tests.rig_helpers import make_rig

    case = Case(volume_cm3=105, q20_lpm=10)
    true = {"p2v_bar": np.full(1, 20.0)}

    def readings(**kw) -> np.ndarray:
        gw = make_rig(case=case, gateway=True, **kw).gateway
        return np.array([gw.read("p2v_bar", true, 0) for _ in range(5000)])

    a, b = readings(), readings()
    for r in (a, b):
        assert r.std() == pytest.approx(READING_NOISE_RMS["p2v_bar"], rel=0.05)
    # one rig: one static error (the means' difference has sd 0.0003 bar: 6.7 sd)
    assert a.mean() == pytest.approx(b.mean(), abs=2e-3)
    assert not np.array_equal(a, b)                          # two runs: two noise draws
    assert np.array_equal(readings(noise_run=3), readings(noise_run=3))
    assert set(readings(world="twin")) == {20.0}


@contextlib.contextmanager
def gateway_on_rig(channel: str):
    """(config, the simulated rig with its gateway, the bench's CanGateway on its clock),
    the rig brought up to its operating point, on a virtual bus of its own."""
    from drivers.sim_rig import SimRigBackend

    cfg = fresh_channel(channel)
    daq = SimRigBackend(cfg.with_sim(speed="max"), gateway=True)
    gw = CanGateway(cfg.can, cfg.origin, clock=daq.host_time)
    with daq, gw:
        bring_up(daq)
        yield cfg, daq, gw


def test_live_frames_decode_to_the_rigs_values():
    with gateway_on_rig("t_live") as (_cfg, daq, gw):
        read_for(daq, 0.2)
        assert wait_for(lambda: gw.counters.frames >= 0.6 * 2020 * 0.6)
        truth = daq.model.last_true
        # what the gateway's own transducers read: the true value with their errors
        err = daq.gateway.reading_error

        def reads(ch: str) -> float:
            return truth[ch] * (1.0 + err[ch][0]) + err[ch][1]

        # the last 150 frames of each (steady): the readings' mean carries the static
        # error, their scatter the transducer's own noise, each value on the DBC's grid
        drained = gw.drain()
        decoded = drained.decoded
        for msg, key, ch, lsb in (("GW_Pressures", "p1", "p1_bar", 0.01),
                                  ("GW_Pressures", "p2V", "p2v_bar", 0.01),
                                  ("GW_Displacements", "x_prv", "x_mm", 1e-4)):
            v = np.array([sig[key] for _, name, sig in decoded if name == msg][-150:])
            noise = READING_NOISE_RMS[ch]
            assert len(v) == 150, ch
            assert v.mean() == pytest.approx(reads(ch), abs=4 * noise / np.sqrt(150) + lsb)
            assert 0.7 * noise < v.std() < 1.4 * noise, (ch, v.std())
            assert np.allclose(v / lsb, np.round(v / lsb), atol=1e-6), ch
        p1 = np.array([sig["p1"] for _, name, sig in decoded if name == "GW_Pressures"])
        assert abs(p1[-150:].mean() - truth["p1_bar"]) > 0.05   # not the truth itself
        assert gw.state.gateway_state == 1
        assert gw.check_heartbeat()
        # the counters as the drain took them: the reader goes on receiving after it
        c = drained.counters
        assert c["decoded"] == c["frames"] and c["counter_gaps"] == 0
        assert c["unknown_ids"] == 0
        frames = drained.frames
        assert len(frames) == c["frames"] and all(f.direction == "rx" for f in frames)


def test_the_gateways_flow_meter_reads_as_a_real_one():
    """GW_Aux.Flow was the true flow, exactly: the steady state's q20 band was only ever
    judged on the truth. The flow meter reads with its own static error and noise
    (within its class, drivers.sim_gateway), as the rig's stated U95 (can.u95.q_lpm)
    covers."""
    from drivers.sim_gateway import READING_ERROR_BOUNDS

    with gateway_on_rig("t_flow_meter") as (cfg, daq, gw):
        read_for(daq, 1.0)
        rows: list = []

        def eight_aux_frames() -> bool:
            rows.extend(sig["Flow"] for _, name, sig in gw.drain().decoded
                        if name == "GW_Aux")
            return len(rows) >= 8

        assert wait_for(eight_aux_frames)
        truth = daq.model.last_true["q2_lpm"]
        gain, offset = daq.gateway.reading_error["q_lpm"]
        flows = np.array(rows[-8:])
    assert (gain, offset) != (0.0, 0.0)
    assert abs(gain) <= READING_ERROR_BOUNDS["q_lpm"][0]
    assert flows.mean() == pytest.approx(truth * (1 + gain) + offset,
                                         abs=4 * READING_NOISE_RMS["q_lpm"] / np.sqrt(8) + 0.01)
    assert np.ptp(flows) > 0.0                          # noisy, not the truth held
    assert abs(flows.mean() - truth) <= cfg.can.u95["q_lpm"]   # inside the stated U95


def test_commands_drive_the_rig_and_are_acknowledged():
    cfg = fresh_channel("t_cmd")
    from drivers.sim_rig import SimRigBackend

    daq = SimRigBackend(cfg.with_sim(speed="max"), gateway=True)
    gw = CanGateway(cfg.can, cfg.origin)
    with daq, gw:
        daq.write_line("dump", False)
        gw.command(pump=True, dump=False)
        for _ in range(50):
            daq.read()
            time.sleep(0.001)
        assert daq.model.mode in ("starting", "running")
        assert wait_for(lambda: gw.state.ack.get("PumpEnable") == 1)
        assert gw.counters.sent == 1
        tx = [f for f in gw.drain().frames if f.direction == "tx"]
        assert tx and tx[0].arbitration_id == 0x200


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8)),
                min_size=1, max_size=40))
def test_bad_frames_are_counted_never_fatal(frames):
    cfg = load_rig_config("sim")
    gw = CanGateway(cfg.can, cfg.origin, bus=can.Bus(interface="virtual", channel="t_fuzz"))
    for fid, data in frames:
        gw.handle(can.Message(arbitration_id=fid, data=data, is_extended_id=False,
                              timestamp=1.0))
    c = gw.counters
    assert c.frames == len(frames)
    assert c.decoded + c.unknown_ids + c.wrong_dlc + c.decode_errors == c.frames
    known = {0x80: 3, 0x180: 7, 0x181: 5, 0x182: 5, 0x200: 1, 0x201: 1}
    assert c.unknown_ids == sum(fid not in known for fid, _ in frames)
    assert c.wrong_dlc == sum(fid in known and len(d) != known[fid] for fid, d in frames)
    assert len(gw.drain().frames) == len(frames)         # every raw frame kept
    gw.bus.shutdown()


def test_reader_thread_survives_receive_errors_and_garbage():
    class FlakyBus(can.BusABC):
        def __init__(self):
            super().__init__(channel="flaky")
            self.n = 0

        def _recv_internal(self, timeout):
            self.n += 1
            if self.n % 3 == 0:
                raise can.CanOperationError("driver hiccup")
            return can.Message(arbitration_id=0x555 + self.n % 2, data=b"\xff" * (self.n % 9),
                               timestamp=float(self.n)), False

        def send(self, msg, timeout=None):
            pass

    cfg = load_rig_config("sim")
    gw = CanGateway(cfg.can, cfg.origin, bus=FlakyBus())
    gw.start()
    try:
        assert wait_for(lambda: gw.counters.receive_errors >= 20 and gw.counters.frames >= 40)
        assert gw._thread.is_alive()
    finally:
        gw.stop()


def test_alive_counter_gaps_and_heartbeat_timeout():
    cfg = load_rig_config("sim")
    now = [0.0]                       # the host's monotonic clock, stepped by the test
    gw = CanGateway(cfg.can, cfg.origin, bus=can.Bus(interface="virtual", channel="t_gap"),
                    clock=lambda: now[0])
    msg = gw.db.get_message_by_name("GW_Pressures")
    for i in (0, 1, 2, 5, 6):             # 3 and 4 lost
        gw.handle(can.Message(arbitration_id=0x180, data=msg.encode(
            {"p1": 80, "p2V": 20, "p3": 0, "AliveCounter": i % 16}), timestamp=i * 1e-3,
            is_extended_id=False))
    assert gw.counters.counter_gaps == 1 and gw.counters.frames_lost == 2
    before = gw.counters.as_dict()
    for i in (6 + 15, 6 + 16):     # 7 .. 20 lost (14): the counter wrapped round to 5
        gw.handle(can.Message(arbitration_id=0x180, data=msg.encode(
            {"p1": 80, "p2V": 20, "p3": 0, "AliveCounter": i % 16}), timestamp=i * 1e-3,
            is_extended_id=False))
    since = gw.counters.since(before)
    assert (since["frames"], since["counter_gaps"], since["frames_lost"]) == (2, 1, 14)
    # 30 lost: the counter says 14, the adapter's timestamps (31 cycles of 1 ms) one turn
    # more; without timestamps (an adapter that gives none) it stays the lower bound
    for stamped, lost in ((True, 30), (False, 14)):
        before = gw.counters.as_dict()
        last = 22 if stamped else 53
        i = last + 31
        gw.handle(can.Message(arbitration_id=0x180, data=msg.encode(
            {"p1": 80, "p2V": 20, "p3": 0, "AliveCounter": i % 16}),
            timestamp=i * 1e-3 if stamped else 0.0, is_extended_id=False))
        assert gw.counters.since(before)["frames_lost"] == lost, stamped
    # an overrun as SocketCAN reports it: controller problem, RX buffer overflow
    from drivers.can_gateway import CAN_ERR_CRTL, CAN_ERR_CRTL_RX_OVERFLOW, classify_error_frame

    err = can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True,
                      data=bytes([0, CAN_ERR_CRTL_RX_OVERFLOW, 0, 0, 0, 0, 0, 0]))
    assert classify_error_frame(err) == "rx_overflow"
    gw.handle(err)
    assert gw.counters.rx_overflows == 1 and gw.counters.error_frames == 1
    assert gw.state.bus_state == "active"       # an overrun is no bus state
    hb = gw.db.get_message_by_name("GW_Heartbeat")
    now[0] = 1.0
    gw.handle(can.Message(arbitration_id=0x80, data=hb.encode(
        {"State": 1, "ErrorFlags": 0, "AliveCounter": 0}), timestamp=1.7e9,
        is_extended_id=False))          # an epoch-stamped frame, as socketcan gives
    assert gw.check_heartbeat(1.2)
    assert not gw.check_heartbeat(1.5) and not gw.check_heartbeat(1.6)
    assert gw.counters.heartbeat_timeouts == 1          # one outage, counted once
    gw.bus.shutdown()


@pytest.mark.parametrize("kind", ["can_silence", "can_bus_off", "can_frozen"])
def test_gateway_faults_are_detected(kind):
    cfg = fresh_channel(f"t_{kind}")
    from dataclasses import replace

    from drivers.sim_rig import SimRigBackend

    cfg = replace(cfg, sim=replace(cfg.sim, speed="max",
                                   faults=(FaultConfig(kind, start_s=0.5, duration_s=0.5),)))
    daq = SimRigBackend(cfg, gateway=True)
    gw = CanGateway(cfg.can, cfg.origin, clock=daq.host_time)
    alive = []
    with daq, gw:
        bring_up(daq)
        for _ in range(60):
            c = daq.read()
            sync_gateway(gw, daq)
            alive.append((c.t_s[-1], gw.check_heartbeat()))
    lost = [t for t, ok in alive if not ok]
    assert lost and 0.5 < lost[0] < 0.5 + cfg.can.heartbeat_timeout_s + 0.05
    assert gw.counters.heartbeat_timeouts == 1
    if kind == "can_bus_off":
        assert gw.counters.gateway_faults == 1 and gw.state.error_flags_seen & 1  # bus-off bit
    if kind == "can_frozen":     # the frames kept coming, every one a repeat
        assert gw.counters.stale_frames > 100 and gw.counters.decoded > 1000


def test_a_log_file_drives_the_gateway_as_live_frames_do(tmp_path):
    cfg = fresh_channel("t_log_src")
    from drivers.sim_rig import SimRigBackend

    daq = SimRigBackend(cfg.with_sim(speed="max"), gateway=True)
    live = CanGateway(cfg.can, cfg.origin)
    with daq, live:
        bring_up(daq)
        daq.write_line("knock", True)
        read_for(daq, 0.1)
        time.sleep(0.2)
    frames = live.drain().frames
    log = tmp_path / "gateway.asc"
    w = can.ASCWriter(log)
    for f in frames:
        w.on_message_received(can.Message(timestamp=f.interface_t_s,
                                          arbitration_id=f.arbitration_id,
                                          data=f.data, is_extended_id=False))
    w.stop()
    replay_cfg = fresh_channel("t_log_dst").can
    gw = CanGateway(replay_cfg, cfg.origin)
    with gw:
        sent = play_log(str(log), replay_cfg)
        assert wait_for(lambda: gw.counters.frames == sent)
    assert sent == len(frames)
    a, b = live.counters.as_dict(), gw.counters.as_dict()
    for k in ("frames", "decoded", "unknown_ids", "wrong_dlc", "decode_errors", "counter_gaps"):
        assert a[k] == b[k], k
    for ch in ("p1_bar", "p2v_bar", "x_mm", "x_rv_mm"):
        assert gw.value(ch) == pytest.approx(live.value(ch), abs=0.011)
    _ = np


def test_no_decoded_row_is_lost_while_the_recorder_drains_under_load():
    """The reader appends and the recorder drains on two threads, at the GIL switch
    interval the bench runs with: every frame and every decoded row arrives once."""
    import itertools
    import sys
    import threading

    from bench.run import SWITCH_INTERVAL_S

    cfg = fresh_channel("t_lock")
    ticks = itertools.count()              # arrival times 0, 1, 2, ... in handle order
    gw = CanGateway(cfg.can, cfg.origin, clock=lambda: float(next(ticks)))
    msg = gw.db.get_message_by_name("GW_Pressures")
    payloads = [msg.encode({"p1": 80.0, "p2V": 20.0, "p3": 1.0, "AliveCounter": n})
                for n in range(16)]             # the same 16 frames' bytes, encoded once
    frames = [can.Message(arbitration_id=msg.frame_id, is_extended_id=False, timestamp=i,
                          data=payloads[i % 16]) for i in range(200_000)]
    drained_rows, drained_frames = [], []
    done = threading.Event()

    def drain():
        while not done.is_set():
            d = gw.drain()
            drained_rows.extend(d.decoded)
            drained_frames.extend(d.frames)
        d = gw.drain()
        drained_rows.extend(d.decoded)
        drained_frames.extend(d.frames)

    old = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        t = threading.Thread(target=drain)
        t.start()
        for f in frames:
            gw.handle(f)
        done.set()
        t.join()
    finally:
        sys.setswitchinterval(old)
    assert len(drained_rows) == len(drained_frames) == 200_000
    assert [r[0] for r in drained_rows] == [float(i) for i in range(200_000)]


def test_values_outside_the_dbc_range_are_decode_errors_not_state():
    cfg = fresh_channel("t_range")
    now = [1.0]
    gw = CanGateway(cfg.can, cfg.origin, clock=lambda: now[0])
    hb = gw.db.get_message_by_name("GW_Heartbeat")
    good = can.Message(arbitration_id=hb.frame_id, is_extended_id=False, timestamp=1.0,
                       data=hb.encode({"State": 1, "ErrorFlags": 0, "AliveCounter": 0}))
    gw.handle(good)
    assert gw.state.gateway_state == 1 and gw.counters.decode_errors == 0
    bad = can.Message(arbitration_id=hb.frame_id, is_extended_id=False, timestamp=2.0,
                      data=bytes([7, 0, 1]))           # State = 7, DBC range 0..2
    now[0] = 2.0
    gw.handle(bad)
    assert gw.counters.decode_errors == 1 and gw.counters.decoded == 1
    assert gw.state.gateway_state == 1               # not taken as a gateway state
    assert gw.state.heartbeat_t_s == 1.0             # and no heartbeat refresh either
    d = gw.drain()
    assert [f.decoded for f in d.frames] == [True, False]
    assert len(d.decoded) == 1


def test_a_sent_frame_arrives_as_a_plain_message_with_data_of_its_own():
    """The simulated gateway's frames copy cheaply on python-can's virtual bus (it
    deep-copies each for each receiver); what arrives must still be an independent,
    plain ``can.Message`` with every field the sender set."""
    from drivers.sim_gateway import _Frame

    tx = can.Bus(interface="virtual", channel="frame-copy", preserve_timestamps=True)
    rx = can.Bus(interface="virtual", channel="frame-copy", preserve_timestamps=True)
    try:
        sent = _Frame(arbitration_id=0x181, is_extended_id=False, data=b"\x01\x02\x03",
                      timestamp=12.5, channel="gw")
        tx.send(sent)
        got = rx.recv(timeout=1.0)
        sent.data[0] = 0xFF                  # the sender's buffer reused: not the copy
        assert type(got) is can.Message
        assert bytes(got.data) == b"\x01\x02\x03" and got.dlc == 3
        assert got.arbitration_id == 0x181 and not got.is_extended_id
        assert got.timestamp == 12.5 and got.is_rx and not got.is_error_frame
        assert got.channel == "frame-copy"   # the virtual bus stamps its own channel
    finally:
        tx.shutdown()
        rx.shutdown()

