"""File exports of a recording: CSV or Parquet tables, CAN frames to .asc / .blf."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import can
import numpy as np

from recordings import schemas as sc
from recordings.errors import RecordingError
from recordings.reader import Recording, frame_bytes


def _groups(rec: Recording) -> dict[float, dict[str, object]]:
    """Channels grouped by sample rate: one table per rate, outer-joined on index."""
    groups: dict[float, dict[str, object]] = {}
    for key, ch in rec.channels.items():
        groups.setdefault(ch.rate_hz, {})[key.replace("/", "_")] = ch
    return groups


def _table(chans: dict) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    idx = np.unique(np.concatenate([c.index for c in chans.values()]))
    cols = {}
    for name, c in chans.items():     # each column keeps its samples' type (float32)
        dtype = c.values.dtype if np.issubdtype(c.values.dtype, np.floating) else float
        col = np.full(len(idx), np.nan, dtype=dtype)
        col[np.searchsorted(idx, c.index)] = c.values
        cols[name] = col
    return idx, cols


TIME_BASE = ("t_s is the sample clock's tick (sample_index / rate_hz); each measured "
             "column was converted sample_offset_s later in the DAQ's scan")


def recording_end(rec: Recording) -> dict:
    """How the recording ended, kept with each table: a table of a knock cut off (a
    recovered file) or ended early (an interlock) must say so to whoever reads it
    without the recording. ``cut_off``: the recording stops where its writer was
    stopped; ``note``: what to tell (empty for a whole, completed knock)."""
    from recordings.recovery import ending

    end = rec.metadata.get(sc.END_METADATA)
    end = end if isinstance(end, dict) else {}
    cut, said = ending(rec.metadata)
    out = {"status": end.get("status"), "cause": end.get("cause") or "", "cut_off": cut,
           "note": said}
    if isinstance(rec.metadata.get(sc.RECOVERED_METADATA), dict):
        out["recovered_from"] = str(rec.metadata[sc.RECOVERED_METADATA].get("source") or "")
    return out


def table_description(rec: Recording, rate: float, chans: dict) -> dict:
    """What a sample table's columns are (JSON): unit, source and, for a measured
    channel, its conversion after the sample clock's tick. One description for both
    formats: a CSV's sidecar (``<table>.json``) and a Parquet file's schema metadata
    (``prvbench.table``), since a CSV holds no metadata of its own."""
    return {"recording": rec.path.name, "rate_hz": rate, "time_base": TIME_BASE,
            "recording_end": recording_end(rec),
            "columns": {"sample_index": {"unit": "1"}, "t_s": {"unit": "s"}, **{
                name: {"unit": ch.unit, "source": ch.source, "sample_offset_s": ch.offset_s}
                for name, ch in chans.items()}}}


def export_tables(rec: Recording, fmt: str, out_dir: str | Path) -> list[Path]:
    """Write one table per sample rate (``<stem>_<rate>Hz.csv|parquet``); columns carry
    their source and unit in the name (``daq_p1_bar``), time is ``t_s``; each table's
    description (:func:`table_description`) in a CSV's sidecar ``<table>.json`` or in
    the Parquet file's metadata."""
    if fmt not in ("csv", "parquet"):
        raise RecordingError(f"export format must be csv or parquet, got {fmt!r}")
    out_dir = Path(out_dir)
    import pyarrow as pa

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for rate, chans in _groups(rec).items():
        idx, cols = _table(chans)
        path = out_dir / f"{rec.path.stem}_{rate:g}Hz.{fmt}"
        t = idx / rate
        table = pa.table({"sample_index": idx, "t_s": t, **cols})
        described = table_description(rec, rate, chans)
        if fmt == "parquet":
            columns = described["columns"]
            table = table.replace_schema_metadata({
                "prvbench.table": json.dumps(described),
                "prvbench.units": json.dumps({k: c["unit"] for k, c in columns.items()}),
                "prvbench.rate_hz": repr(rate),
                "prvbench.sample_offsets_s": json.dumps(rec.sample_offsets_s)})
        written.append(_write_table(table, path, fmt))
        if fmt == "csv":
            side = path.with_suffix(".json")
            side.write_text(json.dumps(described, indent=1) + "\n")
            written.append(side)
    written.append(export_events(rec, fmt, out_dir))
    if rec.can_signals:
        written.append(export_can_signals(rec, fmt, out_dir))
    return written


def export_can_signals(rec: Recording, fmt: str, out_dir: Path) -> Path:
    """The gateway's decoded CAN signals as ``<stem>_can_signals.csv|parquet``, a row per
    signal of each frame: t_s on the samples' clock, message, signal, value, and unit as
    the DBC kept in the recording states it (empty where the DBC states none, or for a
    recording from before prvbench kept its DBC)."""
    import pyarrow as pa

    units = rec.can_units
    rows = [(d["t_s"], d["message"], name, value, units.get((d["message"], name), ""))
            for d in rec.can_signals for name, value in d["signals"].items()]
    for t, msg, name, value, _ in rows:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise RecordingError(f"{rec.path}: {sc.TOPIC_CAN_SIGNALS}: signal {name} of "
                                 f"{msg} at t = {t:.6f} s is not a number ({value!r})")
    names = ("t_s", "message", "signal", "value", "unit")
    cols = list(zip(*rows, strict=True)) if rows else [[] for _ in names]
    table = pa.table({n: pa.array(list(c), type=t) for n, c, t in zip(
        names, cols, (pa.float64(), pa.string(), pa.string(), pa.float64(), pa.string()),
        strict=True)})
    return _write_table(table, out_dir / f"{rec.path.stem}_can_signals.{fmt}", fmt)


def _write_table(table, path: Path, fmt: str) -> Path:
    """``table`` (pyarrow) as CSV or Parquet at ``path``. CSV: pyarrow writes the columns
    vectorised (~3.5x a Python row loop) and each value as the shortest text that reads
    back to the same float (lossless), under a plain header line of the column names."""
    if fmt == "csv":
        import pyarrow.csv as pc

        with path.open("wb") as fh:
            fh.write((",".join(table.column_names) + "\n").encode())
            pc.write_csv(table, fh, pc.WriteOptions(include_header=False))
    else:
        import pyarrow.parquet as pq

        pq.write_table(table, path)
    return path


def export_events(rec: Recording, fmt: str, out_dir: Path) -> Path:
    """The bench's events (knock, trips, safe state, warnings, prompts) as
    ``<stem>_events.csv|parquet``: t_s on the samples' clock, sample_index, kind,
    message, and the event's data as JSON, so a table of samples keeps its knock."""
    import json

    rows = [(e.t_s, e.sample_index, e.kind, e.message,
             json.dumps(e.data, sort_keys=True, default=str)) for e in rec.events]
    path = out_dir / f"{rec.path.stem}_events.{fmt}"
    names = ("t_s", "sample_index", "kind", "message", "data_json")
    if fmt == "csv":
        with path.open("w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            w.writerows((f"{t:.9f}", "" if i is None else int(i), k, m, d)
                        for t, i, k, m, d in rows)
    else:
        import pyarrow as pa
        import pyarrow.parquet as pq

        cols = list(zip(*rows, strict=True)) if rows else [[] for _ in names]
        pq.write_table(pa.table({n: list(c) for n, c in zip(names, cols, strict=True)}),
                       path)
    return path


CAN_LOG_SUFFIXES = (".asc", ".blf")     # python-can's ASCWriter and BLFWriter


def check_can_log_name(out: str | Path) -> Path:
    """``out`` if it names a CAN log this export writes (.asc or .blf), else the error
    saying so: checked before any work, so a typo leaves nothing half written."""
    out = Path(out)
    if out.suffix.lower() not in CAN_LOG_SUFFIXES:
        raise RecordingError(f"{out}: CAN export needs a .asc or .blf file name")
    return out


def export_can(rec: Recording, out: str | Path) -> int:
    """Write the recorded CAN frames with python-can's .asc or .blf writer."""
    out = check_can_log_name(out)
    frames = rec.can_frames
    writer = can.ASCWriter(out) if out.suffix.lower() == ".asc" else can.BLFWriter(out)
    try:
        for f in frames:
            data = frame_bytes(f)
            # an error frame stays one: as a data frame its error class would read as
            # a message id in CANalyzer or any log reader
            writer.on_message_received(can.Message(
                timestamp=float(f["t_s"]), arbitration_id=int(f["arbitration_id"]),
                is_extended_id=bool(f["is_extended_id"]), data=data, is_rx=bool(f["rx"]),
                is_error_frame=bool(f["error_frame"]),
                # more than 8 bytes is a CAN FD frame: a classic one would be cut to 8
                is_fd=len(data) > 8))
    finally:
        writer.stop()
    return len(frames)
