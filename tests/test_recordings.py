"""Recordings: written by prvbench, read back by the official MCAP readers and ours."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import recordings
from recordings import RecordingError
from tests.cli_helpers import cli_in_process
from tests.cli_process import cli_run
from tests.recording_helpers import BLOCK, RATE, N, signal, write_synthetic


class JsonDecoderFactory(McapDecoderFactory):
    """The standard json message encoding (the mcap package ships no decoder for it)."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding == "json" and schema is not None and schema.encoding == "jsonschema":
            return json.loads
        return None


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return write_synthetic(tmp_path_factory.mktemp("rec") / "synthetic.mcap")


def test_official_reader_decodes_every_message(synthetic):
    with open(synthetic, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        assert reader.get_header().profile == "prvbench"
        assert summary.statistics.chunk_count >= 10  # closed on time, not only on size
        seen: dict[str, list] = {}
        for schema, channel, _msg, decoded in reader.iter_decoded_messages():
            assert schema is not None and schema.encoding in ("protobuf", "jsonschema")
            seen.setdefault(channel.topic, []).append(decoded)
    blocks = seen["/daq/p2v_bar"]
    assert blocks[0].unit == "bar" and blocks[0].rate_hz == RATE
    values = np.concatenate([np.array(b.values, dtype=np.float32) for b in blocks])
    assert np.array_equal(values, signal("p2v_bar"))
    # Blocks are contiguous on the sample clock (the writer coalesces them up to 0.1 s).
    starts = np.cumsum([0] + [len(b.values) for b in blocks[:-1]])
    assert [b.first_index for b in blocks] == list(starts)
    assert max(len(b.values) for b in blocks) <= 0.1 * RATE
    assert seen["/events"][0]["kind"] == "knock_fired"
    assert len(seen["/can/frames"]) == N // BLOCK + 1


def test_reader_returns_arrays_with_sample_clock_time(synthetic):
    rec = recordings.open(synthetic)
    ch = rec.signal("x_mm")
    assert ch.unit == "mm" and ch.rate_hz == RATE and len(ch) == N
    assert np.array_equal(ch.values.astype(np.float32), signal("x_mm"))
    assert ch.t_s[0] == 0.0 and ch.t_s[-1] == pytest.approx((N - 1) / RATE)
    assert rec.signal("p2v_bar", "twin").values[0] == pytest.approx(20.5)
    assert [e.kind for e in rec.events] == ["knock_fired", "interlock_trip"]
    assert rec.events[0].sample_index == 15_000
    assert rec.events[1].data == {"cause": "p2v_bar", "value": 99.0}
    assert rec.metadata["prvbench.run"]["case"] == {"volume_cm3": 105}
    assert int(rec.metadata["prvbench.recording"]["start_time_ns"]) == rec.start_time_ns
    frames = rec.can_frames
    bad = frames[frames["arbitration_id"] == 0x7FF]
    assert len(bad) == 1 and not bad["decoded"][0] and bad["t_s"][0] == 1.0
    assert np.all(np.diff(frames["t_s"]) >= 0)  # in time order
    assert bytes(frames["data"][1])[:1] == bytes([BLOCK % 256])
    assert rec.can_signals[0]["signals"]["p1"] == 80.0
    assert rec.loop_stats[0]["dropped_samples"] == 0
    with pytest.raises(RecordingError, match="no channel 'daq/nope'"):
        rec.signal("nope")


def test_chunks_hold_each_channel_contiguously_and_samples_stay_float32(synthetic):
    """Inside every chunk the sample blocks are grouped by channel (zstd then sees each
    channel's samples in one run), the reader returns float32 as recorded and converts to
    float64 only when asked."""
    from mcap.records import Message, MessageIndex
    from mcap.stream_reader import StreamReader

    chunks: list[list[int]] = []
    current: list[int] = []
    with open(synthetic, "rb") as fh:
        for rec in StreamReader(fh).records:   # chunk contents, then its message indexes
            if isinstance(rec, Message):
                current.append(rec.channel_id)
            elif isinstance(rec, MessageIndex) and current:
                chunks.append(current)
                current = []
    with open(synthetic, "rb") as fh:
        reader = make_reader(fh)
        sample_ids = {cid for cid, ch in reader.get_summary().channels.items()
                      if ch.message_encoding == "protobuf"}
    grouped = 0
    for ids in chunks:
        seq = [c for c in ids if c in sample_ids]
        runs = [c for i, c in enumerate(seq) if i == 0 or seq[i - 1] != c]
        # each channel appears as one run of consecutive blocks within the chunk
        assert len(runs) == len(set(runs)), ids
        grouped += len(seq) > len(set(seq))
    assert grouped >= 5           # chunks with more than one block of a channel
    rec = recordings.open(synthetic)
    ch = rec.signal("p2v_bar")
    assert ch.values.dtype == np.float32 and ch.values.flags.writeable
    assert np.array_equal(ch.values, signal("p2v_bar"))
    f64 = ch.as_float64()
    assert f64.values.dtype == np.float64 and np.array_equal(f64.values, ch.values)
    assert f64.t_s[-1] == ch.t_s[-1] and f64.unit == "bar"


def test_window_read_decodes_only_overlapping_chunks(synthetic, monkeypatch):
    import mcap.reader as mr

    calls = {"n": 0}
    real = mr.breakup_chunk

    def counting(chunk, validate_crc=False):
        calls["n"] += 1
        return real(chunk, validate_crc=validate_crc)

    monkeypatch.setattr(mr, "breakup_chunk", counting)
    rec = recordings.open(synthetic)
    total = rec.summary.statistics.chunk_count
    w = rec.read_window(2.0, 2.1, ["daq/p1_bar"])
    ch = w["daq/p1_bar"]
    assert ch.t_s[0] == pytest.approx(2.0) and ch.t_s[-1] == pytest.approx(2.1)
    assert np.array_equal(ch.values.astype(np.float32), signal("p1_bar")[20_000:21_001])
    assert 0 < calls["n"] < total / 2


@pytest.mark.parametrize("content,expected", [
    (b"", "empty file"),
    (b"hello, not mcap at all", "not an MCAP file"),
    (bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8)), "not an MCAP"),
    (b"\x89MCAP0\r\n" + b"\x00" * 50, "incomplete or damaged MCAP"),
])
def test_bad_files_name_the_file_and_problem(tmp_path, content, expected):
    f = tmp_path / "bad.mcap"
    f.write_bytes(content)
    with pytest.raises(RecordingError) as e:
        recordings.open(f)
    assert str(f) in str(e.value) and expected in str(e.value)


def test_truncated_and_foreign_files(tmp_path, synthetic):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(synthetic.read_bytes()[: synthetic.stat().st_size // 2])
    with pytest.raises(RecordingError, match=r"cut\.mcap: .*recover"):
        recordings.open(cut)
    from mcap.writer import Writer

    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="someone else")
        sid = w.register_schema("std_msgs/String", "jsonschema", b"{}")
        cid = w.register_channel("/chatter", "json", sid)
        w.add_message(cid, 1, b'{"data": "hi"}', 1)
        w.finish()
    with pytest.raises(RecordingError, match=r"foreign\.mcap: MCAP file without prvbench topics"):
        recordings.open(foreign)


def test_cli_reports_bad_files_without_traceback(tmp_path):
    f = tmp_path / "junk.mcap"
    f.write_bytes(b"junk")
    for args in (["recordings", "info", str(f)], ["recordings", "check", str(f)],
                 ["replay", str(f)], ["recordings", "export", str(f)]):
        r = cli_run(*args, capture_output=True,
                    text=True, timeout=120)
        assert r.returncode == 2, args
        assert "junk.mcap: not an MCAP file" in r.stderr and "Traceback" not in r.stderr


def test_simulate_writes_a_recording(tmp_path):
    out = tmp_path / "sim.mcap"
    r = cli_in_process("simulate", "--duration", "0.05", "--mcap", str(out))
    assert r.returncode == 0, r.stderr
    rec = recordings.open(out)
    p2v = rec.signal("p2v_bar", "twin")
    knock = next(e for e in rec.events if e.kind == "knock_fired")
    assert p2v.values[knock.sample_index - 1] == pytest.approx(20.0, abs=0.5)
    assert p2v.values.max() > 40.0
    assert {"x_mm", "x_rv_mm", "p1_bar"} <= {c.name for c in rec.channels.values()}
    params = rec.metadata["prvbench.twin_parameters"]["parameters"]
    assert any(p["name"] == "fluid.K" and p["source"] == "fitted" for p in params)
    info = cli_in_process("recordings", "info", str(out))
    assert info.returncode == 0 and "/twin/p2v_bar" in info.stdout


def test_a_rerun_file_given_for_a_recording_says_what_opens_it(tmp_path):
    """A run leaves fig4.rrd beside its .mcap files: given to `recordings info` (or
    check, export) it read 'not an MCAP file (bad magic bytes)'. A real .rrd, written by
    `prvbench replay`, is named as Rerun's, with the commands that open it."""
    rec = tmp_path / "sim.mcap"
    assert cli_in_process("simulate", "--duration", "0.05", "--mcap", str(rec)).returncode == 0
    rrd = tmp_path / "sim.rrd"
    assert cli_in_process("replay", str(rec), "-o", str(rrd)).returncode == 0
    for args in (["recordings", "info"], ["recordings", "check"], ["recordings", "export"]):
        r = cli_in_process(*args, str(rrd))
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert f"{rrd}: not an MCAP file (bad magic bytes): a Rerun recording (.rrd), not a " \
            f"prvbench one; open it with `rerun {rrd}` or serve it with `prvbench replay " \
            f"{rrd} --serve`" in r.stderr, r.stderr
    r = cli_in_process("report", str(rrd), "-o", str(tmp_path / "rep"))
    assert r.returncode == 2 and f"no recordings (*.mcap) given: {rrd} (not .mcap " \
        "recordings)" in r.stderr, r.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"RRX2 not rerun")
    r = cli_in_process("recordings", "info", str(junk))
    assert r.returncode == 2 and "Rerun" not in r.stderr
