"""Sample codecs: f32delta is bit-exact, smaller, chosen per rig or run, and convertible."""

from __future__ import annotations

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.decoder import DecoderFactory

import recordings
from recordings import RecordingError
from recordings import schemas as sc
from recordings.convert import convert
from recordings.encoding import (
    SAMPLE_CODECS,
    decode_block,
    encode_block,
    encode_block_header,
)
from tests.cli_helpers import cli_in_process
from tests.plan_helpers import one_case_plan
from tests.recording_helpers import RATE, N, signal, write_synthetic

HEADER = encode_block_header("p2v_bar", "bar", 1000.0, "daq")


def awkward_values() -> list[np.ndarray]:
    """What a lossless codec must keep: every bit pattern, steps of either sign across
    exponents, and the edge lengths."""
    rng = np.random.default_rng(7)
    special = np.array([np.nan, -np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-45, -1e-45,
                        3.4e38, -3.4e38, 1.0, -1.0], dtype=np.float32)
    payload_nan = np.array([0x7FC00001, 0xFFBFFFFF], dtype="<u4").view("<f4")
    return [np.empty(0, np.float32), np.float32([42.0]), special, payload_nan,
            np.frombuffer(rng.bytes(4 * 5000), dtype="<f4").copy(),      # any pattern
            rng.normal(20.0, 5.0, 3000).astype(np.float32),
            np.cumsum(rng.normal(0, 1e3, 3000)).astype(np.float32),      # sign changes
            signal("p2v_bar")]


@pytest.mark.parametrize("codec", list(SAMPLE_CODECS))
def test_every_codec_is_bit_exact(codec):
    for v in awkward_values():
        fields, got = decode_block(encode_block(HEADER, 123, v, SAMPLE_CODECS[codec]))
        assert fields["first_index"] == 123 and fields["channel"] == "p2v_bar"
        assert got.dtype == np.float32 and len(got) == len(v)
        assert got.view("<u4").tobytes() == v.view("<u4").tobytes()


def test_malformed_f32delta_blocks_are_errors_not_data():
    block = encode_block(HEADER, 0, np.float32([1, 2, 3]), SAMPLE_CODECS["f32delta"])
    both = block + encode_block(b"", 0, np.float32([4]))[2:]    # + a float32 values field
    with pytest.raises(RecordingError, match="both values and values_f32delta"):
        decode_block(both)
    cut = bytearray(encode_block(HEADER, 0, np.float32([1, 2]), SAMPLE_CODECS["f32delta"]))
    cut[-9] = 7                                   # the length: 8 -> 7 bytes, then one spare
    with pytest.raises(RecordingError, match="values_f32delta of 7 bytes"):
        decode_block(bytes(cut[:-1]))


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("codecs")
    return (write_synthetic(d / "f32.mcap"),
            write_synthetic(d / "delta.mcap", sample_codec="f32delta"))


def _chunks(path) -> int:
    with open(path, "rb") as fh:
        return make_reader(fh).get_summary().statistics.chunk_count


def test_an_f32delta_recording_reads_as_the_float32_one_and_is_smaller(pair):
    f32, delta = (recordings.open(p) for p in pair)
    assert f32.format_version == "2" and delta.format_version == "3"
    assert delta.metadata["prvbench.recording"]["sample_codec"] == "f32delta"
    assert set(delta.channels) == set(f32.channels)
    for k, ch in f32.channels.items():
        assert np.array_equal(delta.channels[k].values.view("<u4"), ch.values.view("<u4")), k
    w = delta.read_window(1.0, 1.2, ["daq/p2v_bar"])["daq/p2v_bar"]
    assert len(w) and np.array_equal(
        w.values, f32.read_window(1.0, 1.2, ["daq/p2v_bar"])["daq/p2v_bar"].values)
    assert [e.kind for e in delta.events] == [e.kind for e in f32.events]
    # the same loss bound: at least a chunk per flush_every_s (0.25 s) of the 3 s of
    # samples in both (not equal counts: the writer also closes a chunk after 0.25 s of
    # wall time, so a loaded machine makes more of the same data; equal counts compared
    # across two files failed under load, 13 against 14)
    assert min(_chunks(p) for p in pair) >= N / RATE / 0.25
    assert pair[1].stat().st_size < 0.9 * pair[0].stat().st_size


def test_other_readers_see_what_the_schema_says(pair):
    """A protobuf decoder (the official one, as Foxglove's) reads the f32delta block's
    samples as a bytes field, not as numbers it could plot: the trade the codec makes."""
    with open(pair[1], "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        blocks = [m for _s, ch, _m, m in reader.iter_decoded_messages(topics=["/daq/x_mm"])]
    assert blocks and all(len(b.values) == 0 and len(b.values_f32delta) > 0 for b in blocks)
    n = sum(len(b.values_f32delta) for b in blocks) // 4
    assert n == len(recordings.open(pair[1]).signal("x_mm"))


def test_a_newer_format_is_refused_not_read_as_nothing(tmp_path):
    path = tmp_path / "future.mcap"
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, enable_data_crcs=True)
        w.start(profile=sc.PROFILE, library="a later prvbench")
        sid = w.register_schema(sc.SAMPLE_BLOCK, "protobuf", sc.sample_block_descriptor())
        cid = w.register_channel("/daq/p2v_bar", "protobuf", sid, {
            "unit": "bar", "rate_hz": "1000.0", "source": "daq", "name": "p2v_bar"})
        w.add_message(cid, 0, HEADER + b"\x42\x03abc", 0)      # field 8: a future codec
        w.add_metadata("prvbench.recording", {"format_version": "9", "start_time_ns": "0"})
        w.finish()
    rec = recordings.open(path)
    with pytest.raises(RecordingError, match=r"future.mcap: recording format '9' is newer"):
        rec.channels  # noqa: B018


def test_convert_both_ways_keeps_every_sample_and_chunk(pair, tmp_path):
    there = convert(pair[0], tmp_path / "d.mcap", "f32delta")
    back = convert(tmp_path / "d.mcap", tmp_path / "f.mcap", "float32")
    assert (there.codec_from, there.codec_to, back.codec_to) == ("float32", "f32delta",
                                                                 "float32")
    assert there.bytes_out < 0.9 * there.bytes_in and there.samples == back.samples > 0
    a, b = recordings.open(pair[0]), recordings.open(tmp_path / "f.mcap")
    for k, ch in a.channels.items():
        assert np.array_equal(b.channels[k].values.view("<u4"), ch.values.view("<u4")), k
    assert len(b.can_frames) == len(a.can_frames) and b.loop_stats == a.loop_stats
    assert b.metadata["prvbench.run"] == a.metadata["prvbench.run"]
    assert b.metadata["prvbench.recording"]["converted_from"] == "d.mcap (f32delta)"
    assert _chunks(tmp_path / "f.mcap") == _chunks(pair[0])
    assert recordings.check(tmp_path / "f.mcap").complete


def test_convert_refuses_a_damaged_input_and_its_own_output(pair, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(pair[0].read_bytes()[:-3000])
    with pytest.raises(RecordingError, match=r"cut\.mcap"):
        convert(cut, tmp_path / "out.mcap", "f32delta")
    with pytest.raises(RecordingError, match="different output file"):
        convert(pair[0], pair[0], "f32delta")
    with pytest.raises(ValueError, match=r"unknown sample codec 'zip'.*float32, f32delta"):
        convert(pair[0], tmp_path / "o.mcap", "zip")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap"]   # nothing half-written


def test_convert_never_replaces_a_file_unasked(pair, tmp_path):
    other = tmp_path / "another_run.mcap"
    other.write_bytes(pair[1].read_bytes())
    before = other.read_bytes()
    with pytest.raises(RecordingError, match=r"another_run\.mcap: exists.*--overwrite"):
        convert(pair[0], other, "f32delta")
    assert other.read_bytes() == before
    r = cli_in_process("recordings", "convert", pair[0], "-o", other, "--sample-codec",
                       "float32")
    assert r.returncode == 2 and "exists" in r.stderr and other.read_bytes() == before
    rep = convert(pair[0], other, "float32", overwrite=True)
    assert rep.out == other and recordings.open(other).format_version == "2"
    assert not list(tmp_path.glob("*.partial"))


def test_cli_convert_and_the_codec_option_name_every_codec(pair, tmp_path):
    r = cli_in_process("recordings", "convert", pair[0], "-o", tmp_path / "c.mcap",
                       "--sample-codec", "f32delta")
    assert r.returncode == 0, r.stderr
    assert "float32 -> f32delta" in r.stdout and "every sample read back identical" in r.stdout
    r = cli_in_process("recordings", "convert", pair[0], "-o", tmp_path / "d.mcap",
                       "--sample-codec", "f32dlta")
    assert r.returncode == 2 and "unknown sample codec 'f32dlta'" in r.stderr
    r = cli_in_process("run", "--sample-codec", "f32dlta", "--yes", "-o", tmp_path / "run")
    assert r.returncode == 2 and "did you mean 'f32delta'" in r.stderr
    assert not (tmp_path / "run").exists()           # refused before the run began
    for cmd in (("run", "--help"), ("recordings", "convert", "--help")):
        text = " ".join(cli_in_process(*cmd).stdout.split())
        assert all(name in text for name in SAMPLE_CODECS), cmd


def test_a_rig_config_chooses_the_codec_of_its_runs(tmp_path):
    from dataclasses import replace
    from importlib import resources

    from bench.plan import load_plan
    from bench.run import run
    from drivers.config import ConfigError, load_rig_config

    shipped = (resources.files("drivers") / "data" / "sim_rig.toml").read_text()
    line = 'sample_codec = "float32"'
    assert shipped.count(line) == 1
    bad, good = tmp_path / "bad.toml", tmp_path / "good.toml"
    bad.write_text(shipped.replace(line, 'sample_codec = "zstd"'))
    good.write_text(shipped.replace(line, 'sample_codec = "f32delta"'))
    with pytest.raises(ConfigError, match=r"bad.toml: recording.sample_codec"):
        load_rig_config(bad)
    rig = load_rig_config(good)
    assert rig.sample_codec == "f32delta" and load_rig_config("sim").sample_codec == "float32"
    plan = load_plan()
    plan = replace(plan, cases=(replace(plan.cases[0], repetitions=1),))
    res = run(plan, rig.with_sim(speed="max"), tmp_path / "out", report=False, rrd=False,
              yes=True, catalogue=False)
    rec = recordings.open(res.recordings[0])
    assert rec.metadata["prvbench.recording"]["sample_codec"] == "f32delta"
    assert res.verdict.passed and len(rec.signal("p2v_bar")) > 0


def test_a_cut_off_f32delta_recording_recovers_every_complete_chunk(pair, tmp_path):
    data = pair[1].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])            # killed mid-run
    rep = recordings.recover(cut, tmp_path / "ok.mcap")
    assert rep.chunks >= 3
    back, full = recordings.open(tmp_path / "ok.mcap"), recordings.open(pair[1])
    assert back.metadata["prvbench.recording"]["sample_codec"] == "f32delta"
    for k, ch in back.channels.items():
        n = len(ch)
        assert 0 < n < len(full.channels[k])
        assert np.array_equal(ch.values.view("<u4"), full.channels[k].values[:n].view("<u4"))


def test_cli_run_records_with_the_codec_asked_for(tmp_path):
    plan = tmp_path / "one.toml"
    plan.write_text(one_case_plan(1, "one", "one knock (test)"))
    r = cli_in_process("run", plan, "--sample-codec", "f32delta", "--yes", "--speed", "max",
                       "--no-report", "--no-catalogue", "-o", tmp_path / "out")
    assert r.returncode == 0, r.stdout + r.stderr
    (mcap,) = (tmp_path / "out").glob("*.mcap")
    rec = recordings.open(mcap)
    assert rec.metadata["prvbench.recording"]["sample_codec"] == "f32delta"
    assert rec.format_version == "3" and len(rec.signal("p2v_bar")) > 1000
