"""The simulated rig as a DAQ backend: operating point, scaling, knock, safe state,
overflow, and every injected fault detected."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from drivers.config import FaultConfig
from drivers.daq import SAFE_STATE, open_daq
from drivers.errors import DaqError, DaqOverflowError
from drivers.health import ChannelHealth, RedundancyCheck, knock_response
from sim import Case, simulate
from tests.rig_helpers import bring_up, joined, make_rig, read_for, rig_config, sync_gateway


def test_rig_reaches_the_operating_point_through_the_scaling_path():
    with make_rig() as daq:
        chunks = bring_up(daq)
        last = chunks[-1]
        assert last["p1_bar"].mean() == pytest.approx(80.0, abs=1.0)
        assert last["p2v_bar"].mean() == pytest.approx(20.0, abs=0.5)
        assert last["x_mm"].mean() == pytest.approx(-0.75, abs=0.03)
        # Volts are ADC codes: 14 bits over +-10 V, inside the range.
        lsb = 20.0 / 2**14
        v = last.volts[:, : last.n]
        assert np.allclose(v / lsb, np.round(v / lsb), atol=1e-6)
        assert v.min() >= -10.0 and v.max() <= 10.0
        # Sample-clock time: consecutive chunks tile the index without gaps.
        idx = np.concatenate([c.index for c in chunks])
        assert np.array_equal(idx, np.arange(idx.size))


def test_knock_response_matches_the_twin_and_is_timed_to_one_sample():
    with make_rig() as daq:
        pre = bring_up(daq)
        w = daq.write_line("knock", True)
        post = read_for(daq, 0.15)
    t, p2v = joined(post, "p2v_bar")
    _, line = joined(post, "knock_line_v")
    rec = daq.model.knocks[-1]
    # software-timed DO: the line moves after the hardware's sample at the write plus the
    # USB latency (2 ms on a USB-6009) and up to 1 ms of jitter, not at the next read
    assert w.hw_index >= w.sample_index
    lat = rec.line_index - w.hw_index
    assert 0.002 * daq.rate_hz - 1 <= lat <= 0.003 * daq.rate_hz + 1
    k_cmd = rec.line_index
    first_high = int(np.flatnonzero(line > 2.5)[0])
    assert post[0].first_index + first_high == k_cmd           # the knock line, to the sample
    delay = rec.valve_t_s - k_cmd / daq.rate_hz
    assert 0.0008 < delay < 0.0022                              # seeded delay + jitter
    tk = rec.valve_t_s
    twin = simulate(Case(), duration_s=0.12, rate_hz=daq.rate_hz)  # nominal parameters
    meas_peak = p2v.max()
    assert twin["p2v_bar"].max() == pytest.approx(meas_peak, abs=4.0)
    t_peak_meas = t[np.argmax(p2v)] - tk
    t_peak_twin = twin.t_s[np.argmax(twin["p2v_bar"])]
    assert abs(t_peak_meas - t_peak_twin) < 0.003
    assert knock_response(*joined(pre + post, "p2v_bar"), k_cmd / daq.rate_hz)
    # The rig's own true parameters differ from the twin's (seeded perturbation).
    assert daq.model.true_params.si("fluid.K") != daq.model.nominal.si("fluid.K")


def test_outputs_go_safe_on_close_even_after_a_consumer_crash():
    daq = make_rig()
    with pytest.raises(RuntimeError, match="consumer"), daq:
        bring_up(daq)
        daq.write_line("knock", True)
        assert not daq.is_safe()
        raise RuntimeError("consumer crashed")
    assert daq.is_safe()
    assert daq.line_state == SAFE_STATE
    last = {w.line: w.state for w in daq.line_log}
    assert last == SAFE_STATE


def test_reading_too_late_overflows_and_never_returns_stale_data():
    cfg = rig_config()
    from dataclasses import replace
    cfg = replace(cfg, buffer_s=0.05, sim=replace(cfg.sim, speed="realtime"))
    daq = open_daq(cfg, gateway=False)
    with daq:
        daq.read()
        time.sleep(0.2)                       # 0.2 s late with a 0.05 s buffer
        with pytest.raises(DaqOverflowError) as e:
            daq.read()
        assert 0.1 * daq.rate_hz < e.value.lost < 0.25 * daq.rate_hz
        assert "samples per channel lost" in str(e.value)
        with pytest.raises(DaqOverflowError):
            daq.read()                        # the task must be restarted
        assert daq.samples_lost == e.value.lost
    with pytest.raises(DaqError, match="read\\(\\) before start"):
        make_rig().read()


def run_with(faults, seconds=0.6, knock_at=None, gateway=False):
    daq = make_rig(faults=tuple(faults), gateway=gateway)
    health = ChannelHealth(daq.config)
    found, chunks = [], []
    with daq:
        chunks += bring_up(daq)
        for _ in range(int(seconds * daq.rate_hz / daq.config.chunk_samples)):
            if knock_at is not None and daq.read_index >= knock_at * daq.rate_hz and \
                    not daq.line_state["knock"]:
                daq.write_line("knock", True)
            c = daq.read()
            found += health.check(c)
            chunks.append(c)
    return daq, found


def test_clean_run_has_no_health_faults():
    _, found = run_with([], knock_at=0.5)
    assert found == []


@pytest.mark.parametrize(("kind", "channel", "magnitude"), [
    ("open_wire", "p2v_bar", 0.0), ("stuck", "x_mm", 0.0), ("noise_burst", "p1_bar", 0.5),
])
def test_channel_faults_are_detected(kind, channel, magnitude):
    f = FaultConfig(kind, start_s=0.5, duration_s=0.2, channel=channel, magnitude=magnitude)
    _, found = run_with([f])
    hits = [h for h in found if h.kind == kind and h.channel == channel]
    assert hits, f"{kind} on {channel} not detected: {found}"
    assert 0.5 <= hits[0].t_s < 0.75
    assert all(h.channel == channel for h in found)    # nothing else flagged


def test_drift_is_detected_against_the_gateway():
    """The loop's own check (RedundancyCheck, as bench.interlocks runs it on every chunk)
    against the simulated gateway's redundant readings and their ages."""
    from drivers.can_gateway import CanGateway

    f = FaultConfig("drift", start_s=0.45, channel="p1_bar", magnitude=2.0)  # 2 V/s = 50 bar/s
    daq = make_rig(faults=(f,), gateway=True)
    gw = CanGateway(daq.config.can, daq.config.origin)
    check = RedundancyCheck(daq.config)
    drift = []
    with daq, gw:
        bring_up(daq)
        for _ in range(40):
            c = daq.read()
            sync_gateway(gw, daq)  # the reader has taken this chunk's frames
            if (fault := check.check(c, gw.latest())) is not None:
                drift.append(fault)
    assert drift and drift[0].channel == "p1_bar" and drift[0].t_s > 0.45
    assert all(d.channel == "p1_bar" and d.kind == "drift" for d in drift)


def rig_signals(faults=(), seconds: float = 0.4) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(t_s, values) of each pressure and displacement after bring-up and ``seconds``
    more, with the noise draws pinned (a faulty run against a clean one)."""
    with make_rig(faults=tuple(faults), noise_run=3) as daq:
        chunks = bring_up(daq) + read_for(daq, seconds)
    return {n: joined(chunks, n) for n in ("p1_bar", "p2v_bar", "x_mm")}


def test_every_transducer_fault_kind_acts_on_its_channel_alone():
    """From the registry: each kind that acts on a transducer has its own definition of
    what it does to the volts (drivers.fault_kinds), and it changes its channel, no other
    (a kind the rig's switch of kind names did not know was skipped silently)."""
    from drivers.fault_kinds import FAULT_KINDS

    kinds = [k for k, fk in FAULT_KINDS.items() if fk.acts_on == "transducer"]
    assert kinds and all(FAULT_KINDS[k].distort is not None and FAULT_KINDS[k].on_channel
                         for k in kinds)
    assert all(fk.distort is None for fk in FAULT_KINDS.values() if fk.acts_on != "transducer")
    clean = rig_signals()
    t_end = clean["p1_bar"][0][-1]
    for kind in kinds:
        got = rig_signals([FaultConfig(kind, start_s=t_end - 0.3, channel="p1_bar")])
        t, p1 = got["p1_bar"]
        before, after = t < t_end - 0.3, t >= t_end - 0.25
        assert np.array_equal(p1[before], clean["p1_bar"][1][before]), kind
        assert not np.array_equal(p1[after], clean["p1_bar"][1][after]), kind
        for name in ("p2v_bar", "x_mm"):
            assert np.array_equal(got[name][1], clean[name][1]), (kind, name)


def test_a_negative_drift_drifts_down_at_its_rate():
    clean = rig_signals(seconds=0.6)
    t, p1_clean = clean["p1_bar"]
    start = t[-1] - 0.5
    _, p1 = rig_signals([FaultConfig("drift", start_s=start, channel="p1_bar",
                                     magnitude=-2.0)], seconds=0.6)["p1_bar"]   # -50 bar/s
    late = t >= start + 0.2
    drop = np.mean(p1_clean[late] - p1[late])
    assert drop == pytest.approx(50.0 * np.mean(t[late] - start), rel=0.02)


def test_injected_daq_overflow_raises_with_lost_samples():
    f = FaultConfig("daq_overflow", start_s=0.2, magnitude=1234)
    daq = make_rig(faults=(f,))
    with daq, pytest.raises(DaqOverflowError) as e:
        bring_up(daq)
    assert e.value.lost == 1234 and daq.samples_lost == 1234


def test_knock_actuator_that_does_not_fire_is_detected():
    f = FaultConfig("knock_no_fire", start_s=0.0)
    daq = make_rig(faults=(f,))
    with daq:
        pre = bring_up(daq)
        k = daq.read_index
        daq.write_line("knock", True)
        post = read_for(daq, 0.08)
    t, p2v = joined(pre + post, "p2v_bar")
    _, line = joined(post, "knock_line_v")
    assert line.max() > 4.5                       # the command went out ...
    assert daq.model.knocks[-1].valve_t_s is None   # ... the valve never moved
    assert not knock_response(t, p2v, k / daq.rate_hz)


def test_the_rig_is_a_different_world_from_the_twin():
    from drivers.rig_model import RIG_WORLD, true_world
    from sim import load_parameters

    nominal = load_parameters()
    cfg = rig_config()
    rig = true_world(nominal, cfg)
    for name, _value in RIG_WORLD.items():
        assert nominal.si(name) == 0.0 and rig.si(name) > 0.0, name
    assert rig.si("fluid.mu") < nominal.si("fluid.mu")          # 42 C oil is thinner
    # the valve's own scatter follows its serial, reproducibly
    other = true_world(nominal, cfg.with_sim(valve_serial="R900-0002"))
    assert rig.si("prv.c") != other.si("prv.c")
    assert rig.si("prv.c") == true_world(nominal, cfg).si("prv.c")
    same = true_world(nominal, cfg.with_sim(world="twin"))
    assert all(same.si(n) == 0.0 for n in RIG_WORLD)


def test_the_transducer_response_is_scipys_bilinear_lfilter_and_lfilter_zi():
    """Written out to spare a run scipy.signal's import: the same (b, a), the same
    output and final state chunk by chunk, the same settled start."""
    from scipy.signal import bilinear, lfilter, lfilter_zi

    from drivers.config import SensorModel
    from drivers.transducer_response import respond, settled_state, transducer_filter

    rng = np.random.default_rng(7)
    for rate in (2000.0, 9600.0, 51200.0):
        for f, order, damping in ((4000.0, 2, 0.5), (300.0, 2, 0.9), (800.0, 1, 0.7),
                                  (0.0, 1, 0.7)):
            sensor = SensorModel(bandwidth_hz=f, order=order, damping=damping)
            b, a = transducer_filter(sensor, rate)
            if order == 2:
                w = 2 * rate * math.tan(math.pi * min(f, 0.45 * rate) / rate)
                bs, as_ = bilinear([w * w], [1.0, 2 * damping * w, w * w], fs=rate)
                assert np.allclose(b, bs, rtol=1e-12) and np.allclose(a, as_, rtol=1e-12)
            zi = settled_state(b, a)
            if len(a) > 1:
                assert np.allclose(zi, lfilter_zi(b, a), rtol=1e-12, atol=1e-15)
            x = 20.0 + rng.normal(0.0, 3.0, 700)
            want, zf = lfilter(b, a, x, zi=zi * x[0])
            got1, z1 = respond(b, a, x[:333], zi * x[0])
            got2, z2 = respond(b, a, x[333:], z1)
            assert np.allclose(np.concatenate([got1, got2]), want, rtol=1e-13, atol=1e-12)
            assert np.allclose(z2, zf, rtol=1e-12, atol=1e-12)
            steady, _ = respond(b, a, np.full(50, 7.5), zi * 7.5)
            assert np.allclose(steady, 7.5, rtol=1e-12)


def test_second_order_transducers_ring_and_lag_like_real_ones():
    from scipy.signal import lfilter

    from drivers.config import SensorModel
    from drivers.transducer_response import transducer_filter

    b, a = transducer_filter(SensorModel(bandwidth_hz=4000.0, order=2, damping=0.5), 9600.0)
    step = lfilter(b, a, np.ones(200))
    assert step[-1] == pytest.approx(1.0, abs=1e-6)
    assert 1.05 < step.max() < 1.25                 # underdamped: ~16 % overshoot
    b1, a1 = transducer_filter(SensorModel(bandwidth_hz=4000.0), 9600.0)
    assert lfilter(b1, a1, np.ones(200)).max() <= 1.0 + 1e-9


def test_noise_is_independent_per_case_and_per_run():
    from sim import Case

    one = make_rig(case=Case(volume_cm3=105, q20_lpm=10))
    two = make_rig(case=Case(volume_cm3=250, q20_lpm=10))
    again = make_rig(case=Case(volume_cm3=105, q20_lpm=10))   # a rerun of a case
    with one, two, again:
        a = one.read().volts[0].copy()
        b = two.read().volts[0].copy()
        c = again.read().volts[0].copy()
    assert not np.array_equal(a, b) and not np.array_equal(a, c)


def test_a_rail_across_a_chunk_boundary_is_one_rail():
    """3 railed samples at the end of a chunk and 3 at the start of the next: a rail of 6
    (the threshold is 5), as it would be in one chunk; 3 and then 1 is not."""
    from drivers.config import load_rig_config
    from drivers.daq import Chunk
    from drivers.health import RAIL_SAMPLES, ChannelHealth

    cfg = load_rig_config("sim")
    names = tuple(c.name for c in cfg.channels)
    i = names.index("x_mm")
    n = cfg.chunk_samples

    def chunk(k: int, railed: slice) -> Chunk:
        volts = np.zeros((len(names), n))
        volts += np.random.default_rng(k).normal(0, 1e-3, volts.shape)
        volts[i, railed] = cfg.channels[i].max_v
        return Chunk(names, tuple(c.unit for c in cfg.channels), cfg.rate_hz, volts,
                     volts.copy(), k * n, n)

    assert RAIL_SAMPLES == 5
    for second, tripped in ((slice(0, 3), True), (slice(0, 1), False)):
        health = ChannelHealth(cfg)
        first = health.check(chunk(0, slice(n - 3, n)))
        then = health.check(chunk(1, second))
        assert not [f for f in first if f.kind == "open_wire"]
        assert bool([f for f in then if f.kind == "open_wire" and f.channel == "x_mm"]) \
            is tripped, (second, then)


def test_faults_on_several_channels_of_one_chunk_are_each_their_own():
    """The checks run on all channels at once (one array per chunk): each channel's fault
    is named on its own channel, at its own sample, with its own value; its rail tail and
    stuck history are its own across chunks; the knock line is not checked."""
    from drivers.config import load_rig_config
    from drivers.daq import Chunk
    from drivers.health import ChannelHealth

    cfg = load_rig_config("sim")
    names = tuple(c.name for c in cfg.channels)
    n = cfg.chunk_samples
    health = ChannelHealth(cfg)

    def chunk(k: int, edit) -> Chunk:
        volts = 2.0 + np.random.default_rng(k).normal(0, 1e-3, (len(names), n))
        edit(volts)
        return Chunk(names, tuple(c.unit for c in cfg.channels), cfg.rate_hz, volts,
                     volts.copy(), k * n, n)

    p1, p2v, x, x_rv = (names.index(c) for c in ("p1_bar", "p2v_bar", "x_mm", "x_rv_mm"))
    lo_x = cfg.channels[x].min_v

    def first(v):
        v[p2v, 10:20] = cfg.channels[p2v].max_v          # p2V railed high at sample 10
        v[x, n - 3:] = lo_x                              # x railed low for its last 3
        v[x_rv, :] = 1.25                                # x_rv frozen from here on
        v[p1] += np.random.default_rng(9).normal(0, 0.2, n)   # p1 noisy

    faults = health.check(chunk(0, first))
    got = {(f.kind, f.channel): f for f in faults}
    # x's 2 V step onto the rail in its last samples reads as noise, not yet a rail
    assert set(got) == {("open_wire", "p2v_bar"), ("noise_burst", "p1_bar"),
                        ("noise_burst", "x_mm")}, faults
    assert got[("open_wire", "p2v_bar")].t_s == 10 / cfg.rate_hz
    assert f"({cfg.channels[p2v].max_v:+.2f} V)" in got[("open_wire", "p2v_bar")].detail

    def then(v):
        v[x, :2] = lo_x                                  # 3 + 2: x's own rail of 5
        v[x_rv, :] = 1.25

    faults = health.check(chunk(1, then))
    assert {(f.kind, f.channel) for f in faults} == {("open_wire", "x_mm")}, faults
    stuck = []
    for k in range(2, 2 + int(0.06 / cfg.chunk_s) + 1):
        stuck += [f for f in health.check(chunk(k, lambda v: v.__setitem__(x_rv, 1.25)))
                  if f.kind == "stuck"]
    assert stuck and {f.channel for f in stuck} == {"x_rv_mm"}
    assert stuck[0].t_s == n / cfg.rate_hz               # frozen as seen from chunk 1
    assert "frozen at +1.2500 V" in stuck[0].detail


def test_the_redundancy_check_waits_for_a_steady_signal_a_fresh_value_and_a_run():
    """A knock's rise against a CAN value a chunk old, a value from a gateway that went
    quiet, or one disagreeing chunk are no drift; five steady, fresh ones in a row are."""
    from drivers.config import load_rig_config
    from drivers.daq import Chunk
    from drivers.health import DRIFT_HOLD_CHUNKS, RedundancyCheck

    cfg = load_rig_config("sim")
    check = RedundancyCheck(cfg)
    c = Chunk.allocate(cfg)
    c.n = cfg.chunk_samples
    c.values[:, : c.n] = 20.0
    fresh, off = 0.005, {"p2v_bar": (25.0, 0.005)}      # 5 bar off, 5 ms old
    ramp = np.linspace(20.0, 45.0, c.n)                      # a knock's rise
    c.values[1, : c.n] = ramp
    assert all(check.check(c, off) is None for _ in range(2 * DRIFT_HOLD_CHUNKS))
    c.values[1, : c.n] = 20.0
    stale = {"p2v_bar": (25.0, 3 * cfg.chunk_s)}
    assert all(check.check(c, stale) is None for _ in range(2 * DRIFT_HOLD_CHUNKS))
    for _ in range(DRIFT_HOLD_CHUNKS - 1):
        assert check.check(c, off) is None
    assert check.check(c, {"p2v_bar": (20.1, fresh)}) is None      # agrees: the run ends
    for _ in range(DRIFT_HOLD_CHUNKS - 1):
        assert check.check(c, off) is None
    fault = check.check(c, off)
    assert fault is not None and fault.kind == "drift" and fault.channel == "p2v_bar"
    assert fault.detail == "p2v_bar: DAQ 20.000 vs CAN 25.000 bar (tolerance 2.000)"


def test_each_channel_is_converted_at_its_place_in_the_multiplexed_scan():
    """A USB-6009 has one ADC: the scan list is converted in order, 20.8 us apart at 5 x
    9.6 kS/s. The simulated rig samples each channel then (the pump's rise, a first-order
    approach, read through the same seeded noise: the later conversion reads further up
    the curve by its shift times the slope), and says so (sample_offsets_s)."""
    from tests.rig_helpers import make_rig as rig

    def rise(shift: float | None):
        with rig(noise_run=0) as daq:
            assert daq.sample_offsets_s()["p2v_bar"] == pytest.approx(1 / 48_000)
            if shift is not None:
                daq.model.shift["p2v_bar"] = shift
            t, p = joined(bring_up(daq), "p2v_bar")
        return t, p

    t, at_tick = rise(0.0)
    _, later = rise(0.9)
    _, shipped = rise(None)
    k = (t > 0.002) & (t < 0.04)          # the steep part of the rise
    slope = np.gradient(at_tick, t)[k] / 9600.0      # bar per sample
    gained = (later - at_tick)[k]
    assert float(np.mean(gained)) == pytest.approx(0.9 * float(np.mean(slope)), rel=0.2)
    gained_shipped = float(np.mean((shipped - at_tick)[k]))
    assert gained_shipped == pytest.approx(0.2 * float(np.mean(slope)), rel=0.3)


def test_a_wrong_twin_file_shows_as_a_model_error_the_valve_does_not_follow_it(tmp_path):
    """The simulated valve is the shipped design with its config's deviations; a
    --params file is only what the twin judges it against (it used to move the
    simulated valve with it, so a wrong twin file could never fail a knock)."""
    from analysis.knock import analyse
    from analysis.verdict import Verdict
    from bench.run import run
    from sim import load_parameters
    from tests.plan_helpers import first_case
    from tests.rig_helpers import rig_config

    p = load_parameters()
    soft = p.with_values("fitted", fluid__K=p.si("fluid.K") * 0.5)
    rig = rig_config(noise_run=1)
    good = run(first_case(1), rig, tmp_path / "good", report=False, rrd=False,
               catalogue=False)
    wrong = run(first_case(1), rig, tmp_path / "wrong", report=False, rrd=False,
                catalogue=False, params=soft)
    a, b = analyse(good.recordings[0]), analyse(wrong.recordings[0])
    assert b.features["p2v_max_bar"] == pytest.approx(a.features["p2v_max_bar"], abs=0.05)
    assert b.twin_features["p2v_max_bar"] < a.twin_features["p2v_max_bar"] - 5.0
    assert good.verdict.verdict is Verdict.PASS
    assert wrong.verdict.verdict is Verdict.FAIL
    assert "tolerance failed: p2v_max_bar error" in wrong.verdict.cause
