"""Rerun replay (.rrd checked by `rerun rrd verify`) and file exports read back."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import time
from pathlib import Path

import can
import numpy as np
import pyarrow.parquet as pq
import pytest

import recordings
from recordings.rerun_export import rerun_cli, serve, stop_serving
from tests.cli_helpers import cli_in_process
from tests.net_helpers import LOOPBACK, free_port, listening
from tests.recording_helpers import N, write_synthetic


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("rp") / "syn.mcap")


def entity_paths(rrd: Path) -> set[str]:
    out = subprocess.run([rerun_cli(), "rrd", "print", str(rrd)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(re.findall(r"/(?:daq|twin|residual|markers|events)[A-Za-z0-9_/]*", out.stdout))


def test_replay_writes_a_verified_rrd_with_every_signal(tmp_path, synthetic):
    rrd = tmp_path / "syn.rrd"
    r = cli_in_process("replay", str(synthetic), "-o", str(rrd))
    assert r.returncode == 0, r.stderr
    v = subprocess.run([rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True,
                       text=True, timeout=120)
    assert v.returncode == 0, v.stderr
    paths = entity_paths(rrd)
    rec = recordings.open(synthetic)
    for key in rec.channels:
        assert f"/{key}" in paths, key
    assert "/residual/p2v_bar" in paths       # measured minus twin, computed
    assert "/events" in paths and "/markers/events" in paths


def test_replay_never_writes_over_a_recording(tmp_path, synthetic):
    """`replay run.mcap -o run.mcap` replaced the recording with the .rrd (measured data
    lost; the next replay read 'not an MCAP file'), and -o of any other file did too."""
    import shutil

    rec = tmp_path / "run.mcap"
    shutil.copy(synthetic, rec)
    other = tmp_path / "notes.csv"
    other.write_text("t_s,comment\n")
    before = rec.read_bytes()
    for target in (rec, other):
        r = cli_in_process("replay", str(rec), "-o", str(target))
        assert r.returncode == 2 and "the Rerun file to write must end in .rrd" in r.stderr
    assert rec.read_bytes() == before and other.read_text() == "t_s,comment\n"
    assert cli_in_process("replay", str(rec)).returncode == 0 and rec.read_bytes() == before


def test_serve_binds_loopback_only(tmp_path, synthetic):
    from recordings.rerun_export import to_rrd

    rrd = to_rrd(recordings.open(synthetic), tmp_path / "s.rrd")
    web, grpc = free_port(), free_port()
    proc = serve(rrd, web_port=web, grpc_port=grpc)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (listening(web) and listening(grpc)):
            time.sleep(0.2)
        for port in (web, grpc):
            addrs = listening(port)
            assert addrs, f"nothing listens on {port}"
            # 0100007F = 127.0.0.1; nothing on 0.0.0.0 or [::]
            assert all(a in LOOPBACK for a in addrs), addrs
    finally:
        stop_serving(proc)
    time.sleep(0.5)
    assert not listening(web) and not listening(grpc), "the viewer outlived stop_serving"


def test_export_csv_and_parquet(tmp_path, synthetic):
    from recordings.export import export_tables

    rec = recordings.open(synthetic)
    csv_path, side_path, events_path, signals_path = export_tables(rec, "csv", tmp_path)
    assert side_path == csv_path.with_suffix(".json")    # what a CSV cannot hold itself
    assert signals_path.name == "syn_can_signals.csv"     # the decoded CAN signals
    # the events beside the samples: the knock's time and the trip keep their data
    with events_path.open(newline="") as fh:
        events = list(csv.DictReader(fh))
    assert [e["kind"] for e in events] == [e.kind for e in rec.events]
    knock = next(e for e in events if e["kind"] == "knock_fired")
    assert float(knock["t_s"]) == 1.5 and knock["sample_index"] == "15000"
    trip = next(e for e in events if e["kind"] == "interlock_trip")
    assert json.loads(trip["data_json"]) == {"cause": "p2v_bar", "value": 99.0}
    header = csv_path.read_text().splitlines()[0].split(",")
    assert header[:2] == ["sample_index", "t_s"] and "daq_p2v_bar" in header
    data = np.loadtxt(csv_path, delimiter=",", skiprows=1)
    assert data.shape == (N, len(header))
    col = header.index("daq_x_mm")
    x = rec.signal("x_mm").values
    assert x.dtype == np.float32 and np.array_equal(data[:, col].astype(np.float32), x)
    assert np.array_equal(data[:, 0], rec.signal("x_mm").index)     # lossless, as read
    assert np.allclose(data[:, 1], rec.signal("x_mm").index / rec.signal("x_mm").rate_hz,
                       rtol=0, atol=1e-12)
    pq_path, pq_events, _ = export_tables(rec, "parquet", tmp_path)
    assert pq.read_table(pq_events).column("kind").to_pylist() == [e.kind for e in rec.events]
    table = pq.read_table(pq_path)
    assert np.array_equal(table.column("twin_p2v_bar").to_numpy(),
                          rec.signal("p2v_bar", "twin").values)
    assert b"prvbench.units" in table.schema.metadata


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_export_can_frames_read_back_by_python_can(tmp_path, synthetic, suffix):
    from recordings.export import export_can
    from recordings.reader import frame_bytes

    rec = recordings.open(synthetic)
    out = tmp_path / f"frames{suffix}"
    n = export_can(rec, out)
    assert n == len(rec.can_frames)
    back = list(can.LogReader(out))
    assert len(back) == n
    f = rec.can_frames
    assert [m.arbitration_id for m in back] == list(f["arbitration_id"])
    assert bytes(back[3].data) == frame_bytes(f[3])


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_frames_ending_in_zero_bytes_keep_every_byte(tmp_path, suffix):
    """A frame of zeros (GW_Pressures at 0 bar, the pump off) read back as a frame of no
    data: the reader kept the bytes as a numpy string, which drops trailing zeros, and
    the .asc/.blf export wrote what it read."""
    from recordings import Recorder
    from recordings.export import export_can
    from recordings.reader import frame_bytes

    sent = [bytes(7), b"\x01\x00\x00", b"\x00\x05", b"\x10" + bytes(63), b""]
    path = tmp_path / "zeros.mcap"
    with Recorder(path) as rec:
        rec.metadata("prvbench.run", {"case_id": "x"})
        rec.can_frames([(0.1 * (i + 1), 0x180 + i, d, "rx", False, True, None, False)
                        for i, d in enumerate(sent)])
    with recordings.open(path) as rec:
        assert [frame_bytes(f) for f in rec.can_frames] == sent
        assert list(rec.can_frames["dlc"]) == [len(d) for d in sent]
        out = tmp_path / f"frames{suffix}"
        assert export_can(rec, out) == len(sent)
    back = list(can.LogReader(out))
    assert [bytes(m.data) for m in back] == sent
    assert [m.dlc for m in back] == [len(d) for d in sent]


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_an_exported_error_frame_stays_an_error_frame(tmp_path, suffix):
    """python-can's writers take an error frame's flag from the message: without it the
    bench's bus-off report read back as a data frame with id 0x40 (CAN_ERR_BUSOFF)."""
    from recordings import Recorder
    from recordings.export import export_can

    path = tmp_path / "err.mcap"
    with Recorder(path) as rec:
        rec.metadata("prvbench.run", {"case_id": "x"})
        rec.can_frames([(0.1, 0x180, bytes(7), "rx", False, True, None, False),
                        (0.2, 0x40, bytes(8), "rx", False, False, None, True)])
    out = tmp_path / f"frames{suffix}"
    assert export_can(recordings.open(path), out) == 2
    back = list(can.LogReader(out))
    assert [m.is_error_frame for m in back] == [False, True]
