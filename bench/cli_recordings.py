"""``prvbench recordings ...`` and ``prvbench replay``: look after recordings."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from bench.cli_common import PORT, add_output, error, wide_console
from prvbench.files import ensure_writable_dir, ensure_writable_file


def add_commands(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("recordings", help="inspect, check, recover and export recordings")
    rs = r.add_subparsers(dest="rec_command", required=True, metavar="ACTION")
    i = rs.add_parser("info", help="topics, durations, counts, metadata summary")
    i.add_argument("file", type=Path)
    i.set_defaults(func=run_info)
    c = rs.add_parser("check", help="say whether a file is complete; exit 1 if not")
    c.add_argument("file", type=Path)
    c.set_defaults(func=run_check)
    v = rs.add_parser("recover", help="write every complete chunk of a cut-off file")
    v.add_argument("file", type=Path)
    add_output(v, "OUT.mcap", "the recovered recording to write", required=True)
    v.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    v.set_defaults(func=run_recover)
    k = rs.add_parser("convert", help="rewrite a recording with another sample codec "
                                      "(f32delta: samples ~1.5x smaller; float32: for Foxglove)")
    k.add_argument("file", type=Path)
    add_output(k, "OUT.mcap", "the recording to write", required=True)
    k.add_argument("--sample-codec", metavar="CODEC", required=True,
                   help="float32 (any protobuf decoder reads it) or f32delta (lossless, "
                        "samples ~1.5x smaller, read by prvbench)")
    k.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    k.set_defaults(func=run_convert)
    e = rs.add_parser("export", help="tables as csv/parquet (samples, events, decoded CAN "
                                    "signals with their DBC units); CAN frames as .asc/.blf")
    e.add_argument("file", type=Path, help="a recording, or a run's folder (each of its "
                                            "recordings)")
    e.add_argument("--format", choices=("csv", "parquet"), default="csv")
    add_output(e, "DIR", "output folder (default: beside FILE, or the run's folder)")
    e.add_argument("--can", type=Path, metavar="ASC_OR_BLF", help="also write CAN frames")
    e.add_argument("--overwrite", action="store_true",
                   help="replace an existing --can file (a CAN log may be another "
                        "tool's measurement)")
    e.set_defaults(func=run_export)

    p = sub.add_parser("replay", help="convert a recording to Rerun (.rrd) and/or serve it "
                                      "(a run's .rrd is served as it is)")
    p.add_argument("file", type=Path, help="a recording (.mcap) or an .rrd to serve")
    add_output(p, "OUT.rrd", "the .rrd to write (default: beside FILE)")
    p.add_argument("--serve", action="store_true",
                   help="serve the web viewer on 127.0.0.1 (Ctrl-C, SIGTERM or SIGHUP stop "
                        "it and its viewer)")
    p.add_argument("--web-port", type=PORT, default=9090)
    p.add_argument("--grpc-port", type=PORT, default=9876, help="the viewer's data port")
    p.set_defaults(func=run_replay)


def run_info(args: argparse.Namespace) -> int:
    from rich.table import Table

    from recordings import RecordingError, open_recording
    try:
        rec = open_recording(args.file)
        counts = rec.message_counts()
        chans = rec.channels
        t = Table(title=f"{args.file}")
        for col in ("topic", "messages", "samples", "rate (Hz)", "unit", "duration (s)"):
            t.add_column(col)
        for topic in sorted(counts):
            ch = chans.get(topic.lstrip("/"))
            if ch is not None:
                dur = len(ch) / ch.rate_hz
                t.add_row(topic, str(counts[topic]), str(len(ch)), f"{ch.rate_hz:g}", ch.unit,
                          f"{dur:.3f}")
            else:
                t.add_row(topic, str(counts[topic]), "", "", "", "")
        console = wide_console(120)
        console.print(t)
        if rec.repeated_samples:
            from recordings.reader import repeated_note

            console.print(f"note: {repeated_note(rec.repeated_samples)}", highlight=False)
        console.print(f"events: {len(rec.events)} "
                      f"({', '.join(sorted({e.kind for e in rec.events})) or 'none'}); "
                      f"CAN frames: {_frames_line(rec.can_frames, len(rec.can_signals))}; "
                      f"loop statistics: {len(rec.loop_stats)}")
        if rec.can_frames.size:
            dbc = rec.dbc
            console.print(f"CAN database: {dbc.name} kept in the recording ({len(dbc.data)} "
                          "bytes, its SHA-256 checked)" if dbc is not None else
                          "CAN database: not kept in the recording (made before prvbench "
                          "kept it): its signals have no units here")
        if any(rec.sample_offsets_s.values()):
            console.print(f"scan: each channel converted after the sample clock by "
                          f"{_offsets_text(rec)} (its times include it)")
        from recordings.export import recording_end

        ended = recording_end(rec)
        if ended["note"]:        # a recovered, cut-off knock reads whole in the table above
            console.print(f"[bold]warning:[/] {ended['note']}", highlight=False)
        elif ended["status"] == "complete":
            console.print("end: complete (its writer closed it with an end record)")
        from analysis.can_path import can_path_line, can_path_of, can_path_warning

        path_counts = can_path_of(rec.metadata)
        if path_counts:
            console.print(f"CAN path while recording: {can_path_line(path_counts)}")
            if warn := can_path_warning(path_counts):
                console.print(f"warning: {warn}")
        for name, md in rec.metadata.items():
            keys = ", ".join(f"{k}={v}" if isinstance(v, str | int | float) and
                             len(str(v)) < 40 else k for k, v in md.items())
            console.print(f"metadata {name}: {keys}")
    except RecordingError as e:
        return error(str(e))
    return 0


def run_check(args: argparse.Namespace) -> int:
    from recordings import RecordingError, check
    try:
        rep = check(args.file)
    except RecordingError as e:
        return error(str(e))
    print(rep.text())
    return 0 if rep.complete else 1


def run_recover(args: argparse.Namespace) -> int:
    from recordings import RecordingError, open_recording, recover
    try:
        ensure_writable_file(args.out)
        rep = recover(args.file, args.out, overwrite=args.overwrite)
        n = len(open_recording(args.out).channels)
    except RecordingError as e:
        return error(str(e))
    print(f"recovered {rep.chunks} complete chunks ({rep.messages} messages, {n} channels) "
          f"from {args.file} into {args.out}")
    for p in rep.problems:
        print(f"  - {p}")
    return 0


def run_convert(args: argparse.Namespace) -> int:
    from recordings import RecordingError
    from recordings.convert import convert

    try:
        ensure_writable_file(args.out)
        rep = convert(args.file, args.out, args.sample_codec, overwrite=args.overwrite)
    except (RecordingError, ValueError) as e:
        return error(str(e))
    except OSError as e:
        return error(f"cannot write {args.out} ({e.strerror or e})")
    print(f"wrote {rep.out}: {rep.samples} samples in {rep.blocks} blocks, {rep.codec_from} "
          f"-> {rep.codec_to}, {rep.bytes_in} -> {rep.bytes_out} bytes "
          f"({rep.bytes_out / max(rep.bytes_in, 1):.2f}x); every sample read back identical")
    return 0


def _offsets_text(rec) -> str:
    """``p1_bar 0.0 us, p2v_bar 20.8 us, ...``: each channel's conversion in the scan."""
    return ", ".join(f"{k} {v * 1e6:.1f} us" for k, v in rec.sample_offsets_s.items())


def run_export(args: argparse.Namespace) -> int:
    from recordings import RecordingError, open_recording
    from recordings.export import check_can_log_name, export_can, export_tables, recording_end

    files = sorted(args.file.glob("*.mcap")) if args.file.is_dir() else [args.file]
    if args.file.is_dir():
        if not files:
            return error(f"{args.file}: is a folder with no recordings (.mcap) to export")
        if args.can:
            return error(f"--can writes one recording's frames to {args.can}: give it with "
                         f"one recording, not the folder {args.file}")
    if args.can:        # before any table is written: a typo leaves nothing behind
        try:
            check_can_log_name(args.can)
        except RecordingError as e:
            return error(str(e))
        if args.can.exists() and not args.overwrite:
            return error(f"{args.can}: exists (a CAN log, perhaps another tool's "
                         "measurement); give another --can name, or --overwrite to replace "
                         "it")
    try:
        out = ensure_writable_dir(args.out or (args.file if args.file.is_dir()
                                               else args.file.parent))
        if args.can:
            ensure_writable_file(args.can)
        scan_said = False
        for f in files:              # one at a time: a run's folder in bounded memory
            with open_recording(f) as rec:
                for path in export_tables(rec, args.format, out):
                    print(f"wrote {path}")
                ended = recording_end(rec)
                if ended["note"]:       # kept in each table's description too
                    print(f"warning: {f}: {ended['note']}; its tables end where the "
                          "recording does (recording_end in each table's description)",
                          file=sys.stderr)
                if not scan_said and any(rec.sample_offsets_s.values()):
                    scan_said = True     # the tables' t_s is the sample clock's tick
                    print("note: t_s is the sample clock's tick; each measured channel was "
                          f"converted later in the scan by {_offsets_text(rec)}" +
                          (" (kept in the Parquet metadata, prvbench.table)"
                           if args.format == "parquet" else
                           " (kept in each table's .json beside it)"))
                if args.can:
                    print(f"wrote {export_can(rec, args.can)} CAN frames to {args.can}")
    except RecordingError as e:
        return error(str(e))
    except OSError as e:
        return error(f"cannot write export ({e})")
    return 0


def run_replay(args: argparse.Namespace) -> int:
    from recordings import RecordingError, open_recording
    from recordings.rerun_export import serve, serve_until_stopped, to_rrd, viewer_link

    try:
        if args.file.suffix == ".rrd":
            if not args.serve:
                return error(f"{args.file}: already an .rrd; add --serve to view it")
            if not args.file.is_file():
                return error(f"{args.file}: no such file")
            out = args.file
        else:
            rec = open_recording(args.file)
            out = args.out or args.file.with_suffix(".rrd")
            if out.suffix != ".rrd":     # `-o run.mcap` replaced the recording with an .rrd
                return error(f"-o {out}: the Rerun file to write must end in .rrd (an .rrd "
                             f"is written there, replacing what it holds)")
            ensure_writable_file(out)
            t = time.perf_counter()
            to_rrd(rec, out)
            print(f"wrote {out} ({time.perf_counter() - t:.2f} s)")
        if args.serve:
            proc = serve(out, web_port=args.web_port, grpc_port=args.grpc_port)
            print(f"serving {out.name} in the Rerun web viewer (127.0.0.1 only; Ctrl-C to "
                  f"stop):\n  {viewer_link(args.web_port, args.grpc_port)}", flush=True)
            signum = serve_until_stopped(proc)
            if signum is not None:
                print(f"stopped the viewer ({signal.Signals(signum).name})")
                return 128 + signum if signum != signal.SIGINT else 130
    except RecordingError as e:
        return error(str(e))
    return 0


def _frames_line(frames, decoded: int) -> str:
    """The raw frames as received and sent ('1738 raw, 1728 decoded' counted the
    bench's own commands among the raw and none among the decoded)."""
    rx = int(frames["rx"].sum()) if frames.size else 0
    return (f"{len(frames)} raw ({rx} received, {len(frames) - rx} sent), "
            f"{decoded} of those received decoded")

