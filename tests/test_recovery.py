"""Crash recovery: killed writers and truncated files keep every complete chunk."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

import recordings
from recordings import check, recover
from tests.cli_helpers import cli_in_process
from tests.recording_helpers import write_synthetic


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> tuple[Path, bytes, list[tuple[int, int]]]:
    """A finished file, its bytes, and (end offset, messages) of every chunk."""
    path = write_synthetic(tmp_path_factory.mktemp("src") / "full.mcap")
    data = path.read_bytes()
    chunks = []
    with open(path, "rb") as fh:
        reader = StreamReader(fh, emit_chunks=True)
        for rec in reader.records:
            if isinstance(rec, Chunk):
                n = sum(isinstance(r, Message) for r in breakup_chunk(rec))
                chunks.append((fh.tell(), n))
    return path, data, chunks


def test_complete_file_checks_complete(source):
    rep = check(source[0])
    assert rep.complete and rep.chunks == len(source[2]) and not rep.problems


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(min_value=0.02, max_value=0.999))
def test_truncation_anywhere_recovers_every_complete_chunk(tmp_path, source, frac):
    _, data, chunks = source
    cut = int(len(data) * frac)
    src = tmp_path / f"cut_{cut}.mcap"
    src.write_bytes(data[:cut])
    rep = check(src)
    assert not rep.complete and rep.problems
    out = tmp_path / f"rec_{cut}.mcap"
    recover(src, out, overwrite=True)      # hypothesis may draw the same cut again
    # Chunks whose record ends before the cut (the reader position after a chunk is
    # its end offset) must all survive.
    expected = sum(n for end, n in chunks if end <= cut)
    with open(out, "rb") as fh:
        got = sum(1 for _ in __import__("mcap.reader").reader.make_reader(fh).iter_messages())
    assert got >= expected
    rep = check(out)        # a whole MCAP file of a recording that was cut off
    assert rep.intact and not rep.complete and "recording was cut off" in rep.problems[0]
    rec = recordings.open(out)
    assert rec.metadata["prvbench.recovered"]["source"] == str(src)


WRITER = r"""
import sys, time, numpy as np
from recordings import Recorder
rate, block = 10_000.0, 100      # 10 ms blocks, paced to the wall clock
with Recorder(sys.argv[1]) as rec:
    hs = [rec.add_channel(n, "bar", rate) for n in ("p1_bar", "p2v_bar", "x_mm", "x_rv_mm")]
    t0 = time.monotonic()
    k = 0
    while True:
        for h in hs:
            rec.write_block(h, k * block, np.full(block, k, dtype=np.float32))
        k += 1
        print((k * block) / rate, flush=True)   # data time queued so far, s
        time.sleep(max(0.0, t0 + k * block / rate - time.monotonic()))
"""


def test_sigkill_mid_run_loses_at_most_half_a_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE,
                            text=True)
    last = 0.0
    deadline = time.monotonic() + 60
    while last < 2.0 and time.monotonic() < deadline:
        last = float(proc.stdout.readline())
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert last >= 2.0
    rep = check(path)
    assert not rep.complete and "no footer" in " ".join(rep.problems)
    out = tmp_path / "recovered.mcap"
    recover(path, out)
    rec = recordings.open(out)
    for ch in rec.channels.values():
        kept = (ch.index[-1] + 1) / ch.rate_hz
        assert last - kept <= 0.5, f"{ch.name}: lost {last - kept:.3f} s"
        assert np.array_equal(np.unique(ch.index), np.arange(ch.index[-1] + 1))


def test_cli_check_and_recover(tmp_path, source):
    src = tmp_path / "cut.mcap"
    src.write_bytes(source[1][: len(source[1]) * 2 // 3])
    r = cli_in_process("recordings", "check", str(src))
    assert r.returncode == 1 and "INCOMPLETE" in r.stdout and "recover" in r.stdout
    out = tmp_path / "ok.mcap"
    r = cli_in_process("recordings", "recover", str(src), "-o", str(out))
    assert r.returncode == 0, r.stderr
    r = cli_in_process("recordings", "check", str(out))
    assert r.returncode == 1 and "the MCAP file is whole, but the recording was cut off" \
        in r.stdout and "recover with" not in r.stdout, r.stdout
    assert len(recordings.open(out).signal("p1_bar")) > 0
    _ = np  # numpy used above in helpers


def test_recover_never_replaces_a_file_unasked(tmp_path, source):
    src = tmp_path / "cut.mcap"
    src.write_bytes(source[1][: len(source[1]) // 2])
    keep = tmp_path / "yesterday.mcap"
    keep.write_bytes(source[1])                 # a good recording under the name typed
    r = cli_in_process("recordings", "recover", str(src), "-o", str(keep))
    assert r.returncode == 2 and "yesterday.mcap: exists" in r.stderr
    assert keep.read_bytes() == source[1]
    r = cli_in_process("recordings", "recover", str(src), "-o", str(keep), "--overwrite")
    assert r.returncode == 0, r.stderr
    assert recordings.check(keep).intact and not list(tmp_path.glob("*.partial"))


def test_a_recovered_knock_never_checks_or_exports_as_whole(tmp_path):
    """`recordings check` called a recovered, cut-off knock "complete" (exit 0): the
    MCAP file was whole, the knock in it was not; `export` wrote its tables, cut where
    the writer was killed, without a word, and `info` did not say how it ended."""
    import json

    import pyarrow.parquet as pq

    from tests.recording_helpers import rewrite

    whole = tmp_path / "knock.mcap"
    r = cli_in_process("simulate", "--mcap", str(whole))
    assert r.returncode == 0, r.stderr
    r = cli_in_process("recordings", "check", str(whole))
    assert r.returncode == 0 and "complete" in r.stdout and " - " not in r.stdout, r.stdout
    assert "end: complete" in cli_in_process("recordings", "info", str(whole)).stdout
    from mcap.records import Metadata

    from tests.recording_helpers import end_record_is_last, record_spans

    # the end record follows every chunk of the samples recorded before it: it was
    # written ahead of the chunk still open, so a cut that lost that chunk kept it
    assert end_record_is_last(whole)
    end_at = next(s for r, s, _ in record_spans(whole)
                  if isinstance(r, Metadata) and r.name == "prvbench.end")
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:end_at])       # killed as it closed: every sample, no end
    rec = tmp_path / "recovered.mcap"
    assert cli_in_process("recordings", "recover", str(cut), "-o", str(rec)).returncode == 0
    r = cli_in_process("recordings", "check", str(rec))
    assert r.returncode == 1 and "INCOMPLETE" in r.stdout, r.stdout
    assert f"rebuilt by `prvbench recordings recover` from {cut}" in r.stdout
    r = cli_in_process("recordings", "info", str(rec))
    assert "warning: the recording was cut off: no end record" in r.stdout, r.stdout
    for fmt in ("csv", "parquet"):
        out = tmp_path / fmt
        r = cli_in_process("recordings", "export", str(rec), "--format", fmt, "-o", str(out))
        assert r.returncode == 0, r.stderr
        assert f"warning: {rec}: the recording was cut off" in r.stderr, r.stderr
        (table,) = out.glob(f"*Hz.{fmt}")
        described = json.loads(table.with_suffix(".json").read_text()) if fmt == "csv" \
            else json.loads(pq.read_schema(table).metadata[b"prvbench.table"])
        end = described["recording_end"]
        assert end["cut_off"] and end["status"] is None and end["recovered_from"] == str(cut)
    # a knock an interlock stopped is a whole recording of it: complete, and said
    tripped = rewrite(whole, tmp_path / "tripped.mcap", end_metadata={
        "status": "interlock", "cause": "p2V over-pressure"})
    r = cli_in_process("recordings", "check", str(tripped))
    assert r.returncode == 0 and "the knock ended early (interlock: p2V over-pressure)" \
        in r.stdout, r.stdout
    r = cli_in_process("recordings", "export", str(tripped), "-o", str(tmp_path / "t"))
    assert "warning: " in r.stderr and "ended early (interlock" in r.stderr, r.stderr
