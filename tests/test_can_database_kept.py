"""A recording keeps the CAN database its frames were decoded with: the raw frames decode,
and the CAN signals have units, from the recording alone, whatever the rig folder's DBC
says later; recover, convert and export keep it."""

from __future__ import annotations

import csv
import hashlib
import shutil
from pathlib import Path

import cantools
import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

import recordings
from bench.run import run
from drivers.config import load_rig_config
from recordings import schemas as sc
from recordings.convert import convert
from recordings.errors import RecordingError
from recordings.reader import frame_bytes
from tests.cli_helpers import cli_in_process
from tests.plan_helpers import first_case


@pytest.fixture(scope="module")
def kept(tmp_path_factory) -> tuple[Path, bytes, Path]:
    """One knock on the simulated rig from a rig folder of its own; afterwards the
    folder's DBC is edited (p2V's scale doubled), as a DBC revised since would be.
    Returns (recording, the DBC's bytes at the run, the edited DBC)."""
    rig_dir = tmp_path_factory.mktemp("rig")
    shipped = Path(str(load_rig_config("sim").origin))
    shutil.copy(shipped, rig_dir / "rig.toml")
    dbc = rig_dir / "fig2_gateway.dbc"
    shutil.copy(shipped.with_name("fig2_gateway.dbc"), dbc)
    original = dbc.read_bytes()
    rig = load_rig_config(rig_dir / "rig.toml").with_sim(speed="max")
    assert Path(rig.can.dbc) == dbc
    r = run(first_case(1), rig, tmp_path_factory.mktemp("out"), report=False, rrd=False,
            catalogue=False)
    assert r.outcome == "done", r.message
    edited = original.replace(b'SG_ p2V : 16|16@1+ (0.01,0)', b'SG_ p2V : 16|16@1+ (0.02,0)')
    assert edited != original
    dbc.write_bytes(edited)
    return Path(r.recordings[0]), original, dbc


def decoded_by(db, rec) -> list[tuple[float, str, dict]]:
    """Every decodable received frame of ``rec`` decoded by ``db``, in time order."""
    by_id = {m.frame_id: m for m in db.messages}
    out = []
    for f in rec.can_frames:
        m = by_id.get(int(f["arbitration_id"]))
        if m is None or not f["rx"] or f["error_frame"] or not f["decoded"]:
            continue
        out.append((float(f["t_s"]), m.name, m.decode(frame_bytes(f), decode_choices=False)))
    return out


def as_rows(decoded) -> list[tuple[float, str, dict]]:
    return [(float(d["t_s"]), d["message"], d["signals"]) for d in decoded]


def test_the_official_reader_finds_the_dbc_the_frames_were_decoded_with(kept):
    path, original, _ = kept
    with path.open("rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        atts = list(reader.iter_attachments())
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert [(a.name, a.media_type) for a in atts] == [("fig2_gateway.dbc", sc.DBC_MEDIA_TYPE)]
    assert atts[0].data == original
    can = meta[sc.CAN_METADATA]
    assert can["dbc_attachment"] == "fig2_gateway.dbc"
    assert can["dbc_sha256"] == hashlib.sha256(original).hexdigest()
    assert can["interface"] == "virtual" and '"p2v_bar": "GW_Pressures.p2V"' in can["map"]


def test_the_frames_decode_from_the_recording_alone_not_from_todays_dbc(kept):
    path, _, edited = kept
    with recordings.open(path) as rec:
        signals = as_rows(rec.can_signals)
        assert len(signals) > 100
        # the recording's own DBC reproduces every decoded signal the bench recorded
        assert decoded_by(rec.can_database, rec) == signals
        # the rig folder's DBC, revised since, reads p2V at twice its value
        today = decoded_by(cantools.database.load_file(str(edited)), rec)
        p2v = [(a[2]["p2V"], b[2]["p2V"]) for a, b in zip(signals, today, strict=True)
               if a[1] == "GW_Pressures"]
        assert p2v and all(t == pytest.approx(2 * s) for s, t in p2v if s > 1.0)
        assert rec.can_units[("GW_Pressures", "p2V")] == "bar"
        assert rec.can_units[("GW_Displacements", "x_prv")] == "mm"
        assert rec.can_units[("GW_Aux", "Flow")] == "l/min"


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_export_writes_the_can_signals_with_their_dbc_units(kept, tmp_path, fmt):
    path, _, _ = kept
    r = cli_in_process("recordings", "export", str(path), "-o", str(tmp_path),
                       "--format", fmt)
    assert r.returncode == 0, r.stderr
    out = tmp_path / f"{path.stem}_can_signals.{fmt}"
    assert f"wrote {out}" in r.stdout
    if fmt == "csv":
        with out.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    else:
        rows = pq.read_table(out).to_pylist()
    with recordings.open(path) as rec:
        want = [(d["t_s"], d["message"], name, float(v))
                for d in rec.can_signals for name, v in d["signals"].items()]
    assert [(float(x["t_s"]), x["message"], x["signal"], float(x["value"])) for x in rows] == want
    units = {(x["message"], x["signal"]): x["unit"] for x in rows}
    assert units[("GW_Pressures", "p1")] == units[("GW_Pressures", "p2V")] == "bar"
    assert units[("GW_Displacements", "x_rv")] == "mm"
    assert units[("GW_Aux", "OilTemp")] == "degC"
    assert units[("GW_Heartbeat", "AliveCounter")] == ""


def test_recover_and_convert_keep_the_dbc(kept, tmp_path):
    path, original, _ = kept
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])       # killed mid-run
    fixed = tmp_path / "fixed.mcap"
    recordings.recover(cut, fixed)
    conv = tmp_path / "conv.mcap"
    convert(path, conv, "f32delta")
    for f in (fixed, conv):
        with f.open("rb") as fh:
            atts = list(make_reader(fh).iter_attachments())
        assert [a.data for a in atts] == [original], f
        with recordings.open(f) as rec:
            assert rec.dbc is not None and rec.dbc.data == original


def _recording(path: Path, attachment: bytes | None, sha: str | None) -> Path:
    with recordings.Recorder(path) as w:
        h = w.add_channel("p1_bar", "bar", 1000.0)
        w.write_block(h, 0, np.zeros(10, dtype=np.float32))
        w.can_signals(0.001, "GW_Pressures", {"p1": 80.0, "p2V": 20.0})
        w.can_frame(0.001, 384, bytes(7))
        if attachment is not None:
            w.attachment("fig2_gateway.dbc", sc.DBC_MEDIA_TYPE, attachment)
        if sha is not None:
            w.metadata(sc.CAN_METADATA, {"dbc_attachment": "fig2_gateway.dbc",
                                         "dbc_sha256": sha})
    return path


def test_a_dbc_that_is_not_the_one_recorded_is_refused_naming_it(kept, tmp_path):
    _, original, _ = kept
    bad = _recording(tmp_path / "bad.mcap", original + b"\n",
                     hashlib.sha256(original).hexdigest())
    with recordings.open(bad) as rec, pytest.raises(RecordingError) as e:
        _ = rec.can_units
    assert "fig2_gateway.dbc" in str(e.value) and "SHA-256" in str(e.value)
    gone = _recording(tmp_path / "gone.mcap", None, hashlib.sha256(original).hexdigest())
    with recordings.open(gone) as rec, pytest.raises(RecordingError) as e:
        _ = rec.dbc
    assert "does not hold" in str(e.value)


def test_a_recording_without_its_dbc_exports_signals_without_units_and_says_so(tmp_path):
    old = _recording(tmp_path / "old.mcap", None, None)
    r = cli_in_process("recordings", "info", str(old))
    assert "CAN database: not kept in the recording" in r.stdout
    r = cli_in_process("recordings", "export", str(old), "-o", str(tmp_path / "x"))
    assert r.returncode == 0, r.stderr
    with (tmp_path / "x" / "old_can_signals.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(x["signal"], float(x["value"]), x["unit"]) for x in rows] == [
        ("p1", 80.0, ""), ("p2V", 20.0, "")]


def test_info_says_the_dbc_is_kept(kept):
    r = cli_in_process("recordings", "info", str(kept[0]))
    assert r.returncode == 0, r.stderr
    assert "CAN database: fig2_gateway.dbc kept in the recording" in r.stdout


def test_a_damaged_dbc_or_signal_is_a_clear_error_naming_it(tmp_path):
    """Bad input in a recording is named (attachment, topic, signal, time), never a
    traceback or a table that is silently wrong."""
    bad_dbc = _recording(tmp_path / "bad_dbc.mcap", b"garbage, not a DBC",
                         None)
    r = cli_in_process("recordings", "export", str(bad_dbc), "-o", str(tmp_path / "a"))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "attachment fig2_gateway.dbc: not a readable DBC" in r.stderr
    text = tmp_path / "text.mcap"
    with recordings.Recorder(text) as w:
        h = w.add_channel("p1_bar", "bar", 1000.0)
        w.write_block(h, 0, np.zeros(10, dtype=np.float32))
        w.can_signals(0.0025, "GW_Heartbeat", {"State": "ready"})
    r = cli_in_process("recordings", "export", str(text), "-o", str(tmp_path / "b"))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "/can/signals: signal State of GW_Heartbeat at t = 0.002500 s is not a number" \
        in r.stderr


def test_a_dbc_edited_in_place_is_read_as_edited_in_the_same_process(kept):
    """Parsed databases are shared per process (one parse per distinct DBC); the key is
    the file's bytes, so a DBC revised at the same path between two runs of one process
    decodes with its new scaling, and the recording's own copy with the old."""
    from drivers.can_codec import load_dbc

    path, original, dbc = kept

    def scale(db) -> float:
        return db.get_message_by_name("GW_Pressures").get_signal_by_name("p2V").scale

    assert scale(load_dbc(dbc)) == 0.02                       # the edited file
    with recordings.open(path) as rec:
        assert scale(rec.can_database) == 0.01                      # the copy the run kept
    dbc.write_bytes(original)
    try:
        assert scale(load_dbc(dbc)) == 0.01                   # edited back: read again
    finally:
        dbc.write_bytes(original.replace(b'SG_ p2V : 16|16@1+ (0.01,0)',
                                         b'SG_ p2V : 16|16@1+ (0.02,0)'))
