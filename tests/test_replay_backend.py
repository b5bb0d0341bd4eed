"""The replay backend feeds a recording back through the same DAQ interface."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drivers.daq import open_daq
from drivers.errors import ConfigError
from drivers.replay import EndOfRecordingError
from recordings import Recorder
from tests.rig_helpers import bring_up, make_rig, read_for


def record_rig(path, seconds=0.3, sample_codec="float32"):
    daq = make_rig()
    with daq, Recorder(path, sample_codec=sample_codec) as rec:
        hs = {c.name: rec.add_channel(c.name, c.unit, daq.rate_hz) for c in daq.config.channels}
        chunks = bring_up(daq)
        daq.write_line("knock", True)
        chunks += read_for(daq, seconds)
        for c in chunks:
            for name, h in hs.items():
                rec.write_block(h, c.first_index, c[name])
    return daq.config, chunks


@pytest.mark.parametrize("codec", ["float32", "f32delta"])
def test_replay_returns_the_recorded_samples_through_the_scaling_path(tmp_path, codec):
    path = tmp_path / "rig.mcap"
    cfg, chunks = record_rig(path, sample_codec=codec)
    rcfg = replace(cfg, backend="replay", replay_file=path)
    daq = open_daq(rcfg, speed="max")
    with daq:
        got = [daq.read().values[:, : cfg.chunk_samples].copy() for _ in range(len(chunks))]
        with pytest.raises(EndOfRecordingError, match="end of recording"):
            daq.read()
    want = np.concatenate([c.values[:, : c.n] for c in chunks], axis=1)
    got = np.concatenate(got, axis=1)
    # float32 storage: within a part in 1e6 of full scale
    assert np.allclose(got, want, atol=3e-4)
    assert got[1].max() > 40.0          # the knock is in it


def test_replay_without_a_file_or_with_missing_channels(tmp_path):
    from drivers.config import load_rig_config

    cfg = load_rig_config("sim")
    with pytest.raises(ConfigError, match=r"daq\.replay_file"):
        open_daq(replace(cfg, backend="replay"))
    path = tmp_path / "few.mcap"
    with Recorder(path) as rec:
        h = rec.add_channel("p1_bar", "bar", cfg.rate_hz)
        rec.write_block(h, 0, np.zeros(100))
    with pytest.raises(ConfigError, match="no channel 'daq/p2v_bar'"):
        open_daq(replace(cfg, backend="replay", replay_file=path))


def test_a_replayed_reading_that_is_not_a_number_trips_never_passes_a_limit(tmp_path):
    """A damaged recording replayed: NaN p2V samples compared as under the over-pressure
    limit (NaN > 90 is False), so the interlock was blind while they lasted."""
    from bench.interlocks import InterlockMonitor
    from bench.plan import load_plan

    path = tmp_path / "rig.mcap"
    cfg, chunks = record_rig(path)
    holed = tmp_path / "holed.mcap"
    with Recorder(holed) as rec:
        hs = {c.name: rec.add_channel(c.name, c.unit, cfg.rate_hz) for c in cfg.channels}
        for c in chunks:
            for name, h in hs.items():
                v = c[name].copy()
                if name == "p2v_bar" and c.first_index >= chunks[-3].first_index:
                    v[:] = np.nan                      # the last three chunks
                rec.write_block(h, c.first_index, v)
    daq = open_daq(replace(cfg, backend="replay", replay_file=holed), speed="max")
    monitor = InterlockMonitor(cfg, load_plan().interlocks, None)
    trips = []
    with daq:
        for _ in range(len(chunks)):
            if (trip := monitor.check(daq.read())) is not None:
                trips.append(trip)
                break
    assert trips, "the interlock never saw the NaN readings"
    t = trips[0]
    assert (t.cause, t.channel, t.sample_index) == ("sensor_fault", "p2v_bar",
                                                    chunks[-3].first_index)
    assert t.message.startswith("sensor fault (not a number): p2v_bar read nan at t = ")


def test_a_recording_with_a_gap_is_refused_never_spliced(tmp_path):
    """Samples are replayed in order, one per tick: a recording missing a stretch (a
    chunk its recovery dropped, samples an overflow lost) was played with the gap closed,
    everything after it early by the gap's length, without a word."""
    path = tmp_path / "rig.mcap"
    cfg, chunks = record_rig(path)
    gone = chunks[len(chunks) // 2]
    holed = tmp_path / "holed.mcap"
    late = tmp_path / "late.mcap"
    with Recorder(holed) as rec, Recorder(late) as rec2:
        hs = {c.name: rec.add_channel(c.name, c.unit, cfg.rate_hz) for c in cfg.channels}
        hs2 = {c.name: rec2.add_channel(c.name, c.unit, cfg.rate_hz) for c in cfg.channels}
        for c in chunks:
            for name in hs:
                if c is not gone:              # every channel's block of one chunk lost
                    rec.write_block(hs[name], c.first_index, c[name])
                if c is not chunks[0] or name != "x_mm":   # one channel starts later
                    rec2.write_block(hs2[name], c.first_index, c[name])
    a, n = gone.first_index, gone.n
    with pytest.raises(ConfigError, match=rf"holed\.mcap: daq/p1_bar: samples {a} \.\. "
                                          rf"{a + n - 1} are missing .*splice across"):
        open_daq(replace(cfg, backend="replay", replay_file=holed))
    with pytest.raises(ConfigError, match=r"late\.mcap: daq/x_mm starts at sample \d+, the "
                                          r"channels before it at \d+"):
        open_daq(replace(cfg, backend="replay", replay_file=late))
    open_daq(replace(cfg, backend="replay", replay_file=path)).close()   # whole: plays
