"""Recordings read right or not at all: CRC-damaged files, malformed payloads written by
a foreign writer with valid CRCs, and property-based fuzzing of the reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

import recordings
from recordings import Recorder, RecordingError
from recordings import schemas as sc
from recordings.encoding import encode_block, encode_block_header
from recordings.recovery import check
from tests.cli_helpers import cli_in_process
from tests.cli_process import cli_run
from tests.recording_helpers import write_synthetic


def read_all(path: Path):
    """Everything the reader returns, in a comparable form."""
    r = recordings.open(path)
    ch = {k: (c.values.tobytes(), c.index.tobytes(), c.unit, c.rate_hz, c.source)
          for k, c in r.channels.items()}
    return (ch, [(e.kind, e.t_s, e.message, e.sample_index, e.data) for e in r.events],
            r.can_frames.tobytes(), r.can_signals, r.metadata, r.loop_stats)


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    """A recording of several chunks with every topic kind, small enough to fuzz."""
    p = tmp_path_factory.mktemp("small") / "small.mcap"
    with Recorder(p, flush_every_s=0.05) as rec:
        rec.metadata("prvbench.run", {"case_id": "V105_q10", "case": {"volume_cm3": 105}})
        h = [rec.add_channel(n, u, 1000.0) for n, u in (("p2v_bar", "bar"), ("x_mm", "mm"))]
        tw = rec.add_channel("p2v_bar", "bar", 1000.0, "twin")
        for s in range(0, 400, 50):
            t = (s + np.arange(50)) / 1000.0
            rec.write_blocks(h, s, np.vstack([20 + np.sin(9 * t), -0.75 + t]))
            rec.write_block(tw, s, 20 + np.sin(9 * t) + 0.1)
            rec.can_frames([(s / 1000.0, 0x180, bytes([s % 256, 1, 2]), "rx", False, True)])
            rec.can_signals_many([(s / 1000.0, "GW_Pressures", {"p1": 80.0 + s})])
            rec.event("phase", s / 1000.0, f"at {s}", sample_index=s, phase="x")
        rec.metadata("prvbench.end", {"status": "complete", "cause": ""})
    return p


@pytest.fixture(scope="module")
def baseline(small):
    return read_all(small)


def test_the_small_recording_has_several_chunks(small):
    with small.open("rb") as fh:
        assert len(make_reader(fh).get_summary().chunk_indexes) >= 3


def _damaged(tmp_path: Path, data: bytes) -> Path:
    f = tmp_path / "damaged.mcap"
    f.write_bytes(data)
    return f


def _chunk_offsets(path: Path) -> list[tuple[int, int]]:
    with path.open("rb") as fh:
        ci = make_reader(fh).get_summary().chunk_indexes
    return sorted((c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in ci)


def test_a_crc_damaged_chunk_is_refused_naming_chunk_and_way_out(tmp_path, small):
    start, end = _chunk_offsets(small)[1]
    data = bytearray(small.read_bytes())
    data[end - 20] ^= 0x40                       # inside the compressed records of chunk 2
    f = _damaged(tmp_path, bytes(data))
    with pytest.raises(RecordingError) as e:
        recordings.open(f)
    msg = str(e.value)
    assert msg.startswith(f"{f}: incomplete or damaged MCAP: damaged: chunk 2 ")
    assert f"(bytes {start} .. {end}, acquisition time" in msg and "fails its CRC" in msg
    assert f"prvbench recordings recover {f} -o OUT.mcap" in msg
    # check sees the same damage; recover keeps the chunks before it
    r = cli_in_process("recordings", "check", str(f))
    assert r.returncode == 1 and "chunk 2 is damaged" in r.stdout


@pytest.mark.parametrize("where", ["summary", "footer", "data_end", "metadata"])
def test_damage_outside_the_chunks_is_refused(tmp_path, small, where):
    data = bytearray(small.read_bytes())
    summary_start = int.from_bytes(data[-8 - 29 + 9:-8 - 29 + 17], "little")  # footer field
    pos = {"summary": summary_start + 10, "footer": len(data) - 8 - 5,
           "data_end": summary_start - 2,
           "metadata": data.index(b"V105_q10")}[where]
    data[pos] ^= 0x01
    f = _damaged(tmp_path, bytes(data))
    with pytest.raises(RecordingError, match="incomplete or damaged MCAP"):
        read_all(f)
    # and `recordings check` says so (it called a file with a damaged summary complete)
    r = cli_in_process("recordings", "check", str(f))
    assert r.returncode == 1 and ": INCOMPLETE: " in r.stdout, r.stdout


def _foreign(path: Path, topic: str, payload: bytes, meta: dict | None = None) -> Path:
    """A file with valid CRCs but one malformed message (a foreign or buggy writer)."""
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, enable_data_crcs=True)
        w.start(profile=sc.PROFILE, library="foreign writer")
        if topic.startswith("/daq/"):
            sid = w.register_schema(sc.SAMPLE_BLOCK, "protobuf", sc.sample_block_descriptor())
            cid = w.register_channel(topic, "protobuf", sid, meta or {
                "unit": "bar", "rate_hz": "1000.0", "source": "daq", "name": "p2v_bar"})
        else:
            name = {sc.TOPIC_CAN_FRAMES: sc.CAN_FRAME, sc.TOPIC_CAN_SIGNALS: sc.CAN_SIGNALS,
                    sc.TOPIC_EVENTS: sc.EVENT}[topic]
            sid = w.register_schema(name, "jsonschema", sc.JSON_SCHEMAS[name])
            cid = w.register_channel(topic, "json", sid)
            ok = w.register_schema(sc.SAMPLE_BLOCK, "protobuf", sc.sample_block_descriptor())
            d = w.register_channel("/daq/p2v_bar", "protobuf", ok, {
                "unit": "bar", "rate_hz": "1000.0", "source": "daq", "name": "p2v_bar"})
            w.add_message(d, 0, encode_block(encode_block_header("p2v_bar", "bar", 1e3, "daq"),
                                             0, np.zeros(10)), 0)
        w.add_message(cid, 1000, payload, 1000)
        w.finish()
    return path


HEADER = encode_block_header("p2v_bar", "bar", 1000.0, "daq")
MALFORMED = {
    "bad hex in /can/frames": (sc.TOPIC_CAN_FRAMES, json.dumps({
        "t_s": [0.0], "arbitration_id": [384], "dlc": [2], "data": ["zz11"],
        "direction": ["rx"]}).encode(), "can_frames"),
    "/can/signals without message": (sc.TOPIC_CAN_SIGNALS, json.dumps({
        "t_s": [0.0], "signals": [{"p1": 1.0}]}).encode(), "can_signals"),
    "/can/signals with unequal arrays": (sc.TOPIC_CAN_SIGNALS, json.dumps({
        "t_s": [0.0, 0.1], "message": ["GW_Pressures"], "signals": [{}, {}]}).encode(),
        "can_signals"),
    "values not a multiple of 4 bytes": ("/daq/p2v_bar", HEADER + b"\x20\x00\x2a\x07"
                                         + b"\x00" * 7, "channels"),
    "channel name not UTF-8": ("/daq/p2v_bar", b"\x0a\x02\xff\xfe" + HEADER[HEADER.index(
        b"\x12"):] + b"\x20\x00\x2a\x04\x00\x00\x80\x3f", "channels"),
    "event that is not an object": (sc.TOPIC_EVENTS, b"[1, 2]", "events"),
    "event with a text time": (sc.TOPIC_EVENTS, json.dumps({
        "kind": "x", "t_s": "soon", "message": ""}).encode(), "events"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_every_malformed_payload_raises_recording_error(tmp_path, case):
    topic, payload, attr = MALFORMED[case]
    f = _foreign(tmp_path / "foreign.mcap", topic, payload)
    rec = recordings.open(f)
    with pytest.raises(RecordingError) as e:
        getattr(rec, attr)
    msg = str(e.value)
    assert msg.startswith(f"{f}: ") and ("malformed" in msg or "sample block" in msg)
    # and the CLI says it in one line, no traceback
    r = cli_in_process("recordings", "info", str(f))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.startswith(f"prvbench: error: {f}: ")


def test_a_channel_without_a_rate_is_refused(tmp_path):
    f = _foreign(tmp_path / "norate.mcap", "/daq/p2v_bar",
                 encode_block(HEADER, 0, np.ones(4)), meta={"unit": "bar", "source": "daq"})
    with pytest.raises(RecordingError, match="rate_hz must be a finite number > 0"):
        _ = recordings.open(f).channels


def test_a_folder_is_not_a_recording(tmp_path):
    with pytest.raises(RecordingError, match=r"is a folder; expected an \.mcap recording"):
        recordings.open(tmp_path)
    for cmd in (["recordings", "info"], ["recordings", "check"], ["replay"]):
        r = cli_run(*cmd, str(tmp_path),
                    capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "is a folder" in r.stderr and "Traceback" not in r.stderr
    # a run's folder: the error names a recording in it and the run's Rerun file, what
    # `replay FOLDER` was likely meant to open
    for name in ("fig4_V105_q10_r2.mcap", "fig4_V105_q10_r1.mcap", "fig4.rrd"):
        (tmp_path / name).write_bytes(b"")
    with pytest.raises(RecordingError) as e:
        recordings.open(tmp_path)
    assert f"such as {tmp_path / 'fig4_V105_q10_r1.mcap'} (1 of 2 in it)" in str(e.value)
    assert f"the run's Rerun file is {tmp_path / 'fig4.rrd'}" in str(e.value)


FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def _same_or_refused(tmp_path: Path, data: bytes, baseline) -> None:
    f = _damaged(tmp_path, data)
    try:
        got = read_all(f)
    except RecordingError:
        try:
            checked = check(f).complete
        except RecordingError:           # not even an MCAP file: refused by both
            checked = False
        assert not checked, "`recordings check` calls complete a file the reader refuses"
        return
    assert got == baseline, "a damaged file read back different data without an error"


@FUZZ
@given(pos=st.floats(0, 1), bit=st.integers(0, 7))
def test_fuzz_any_byte_flip_reads_identical_data_or_raises(tmp_path, small, baseline, pos,
                                                           bit):
    data = bytearray(small.read_bytes())
    i = min(int(pos * len(data)), len(data) - 1)
    data[i] ^= 1 << bit
    _same_or_refused(tmp_path, bytes(data), baseline)


@FUZZ
@given(cut=st.floats(0, 1))
def test_fuzz_any_truncation_reads_identical_data_or_raises(tmp_path, small, baseline, cut):
    data = small.read_bytes()
    _same_or_refused(tmp_path, data[: int(cut * len(data))], baseline)


@FUZZ
@given(a=st.floats(0, 1), b=st.floats(0, 1), c=st.floats(0, 1))
def test_fuzz_any_splice_reads_identical_data_or_raises(tmp_path, small, baseline, a, b, c):
    """A range of the file cut out, or copied to another place (a botched copy)."""
    data = small.read_bytes()
    i, j = sorted((int(a * len(data)), int(b * len(data))))
    k = int(c * len(data))
    cut = data[:i] + data[j:]
    moved = cut[:k] + data[i:j] + cut[k:]
    _same_or_refused(tmp_path, cut, baseline)
    _same_or_refused(tmp_path, moved, baseline)


def test_the_synthetic_recording_still_reads(tmp_path):
    p = write_synthetic(tmp_path / "s.mcap")
    assert len(recordings.open(p).channels["daq/p2v_bar"]) == 30_000


def test_another_writers_whole_mcap_file_is_checked_as_an_mcap_file(tmp_path):
    """`recordings check` reads a prvbench recording's samples (each index once), and
    an MCAP file of another writer is no prvbench recording: it is said complete as an
    MCAP file, as before that check (it read INCOMPLETE: 'MCAP file without prvbench
    topics')."""
    f = tmp_path / "foreign.mcap"
    with f.open("wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="another writer")
        sid = w.register_schema("s", "jsonschema", b"{}")
        cid = w.register_channel("/other", "json", sid)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    rep = check(f)
    assert rep.complete and rep.readable and not rep.problems, rep.text()
    r = cli_in_process("recordings", "check", str(f))
    assert r.returncode == 0 and "complete: 1 chunks, 1 messages" in r.stdout, r.stdout
