"""Is a recording complete, and rebuilding one that was cut off.

A writer that was killed leaves every chunk it closed (at most ``flush_every_s`` of data
is lost) but no summary or footer; a copied or truncated file may end inside a chunk.
``recover`` streams the file record by record, keeps every complete, CRC-valid chunk,
and writes a new, finished file with the same schemas, channels and metadata.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from prvbench.files import refuse_existing, refuse_input_as_output, written_then_renamed
from recordings import schemas as sc
from recordings.errors import RecordingError, require_mcap_file
from recordings.integrity import CRC_MARK, DamagedRecordingError, verify


@dataclass
class CheckReport:
    path: Path
    complete: bool        # the MCAP file whole and the recording in it not cut off
    chunks: int = 0
    messages: int = 0
    last_log_time_ns: int = 0
    problems: list[str] = field(default_factory=list)
    # the metadata records found (name -> key -> text): a prvbench recording's writer
    # writes prvbench.end when it closes; prvbench.recovered marks a rebuilt file
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)     # what the file's content says
    intact: bool = False  # the MCAP file itself is whole (footer, summary, CRCs)
    # its samples read as the reader reads them (a whole file can hold samples recorded
    # twice with different values: no recovery makes one of them the measurement)
    readable: bool = True

    def text(self) -> str:
        state = "complete" if self.complete else "INCOMPLETE"
        lines = [f"{self.path}: {state}: {self.chunks} chunks, {self.messages} messages"]
        lines += [f"  - {p}" for p in self.problems + self.notes]
        if not self.complete and self.chunks and self.readable and \
                sc.RECOVERED_METADATA not in self.metadata:
            lines.append(f"  recover with: prvbench recordings recover {self.path} -o OUT.mcap")
        return "\n".join(lines)


def ending(md: dict[str, dict]) -> tuple[bool, str]:
    """(cut off, what to say) from a recording's metadata records (name -> keys). A
    whole MCAP file can hold a recording that was cut off: one rebuilt from the chunks
    a killed writer left has no end record, and its knock is INCOMPLETE wherever it is
    read. A knock that ended early but whose writer closed (an interlock) is a whole
    recording of it: said, not cut off. (False, ""): nothing to say."""
    end, recovered = md.get(sc.END_METADATA), md.get(sc.RECOVERED_METADATA)
    run = md.get(sc.RUN_METADATA) or {}
    knock = sc.RECORDING_METADATA in md and bool(run.get("kind"))   # bench or twin
    if end is None and (recovered is not None or knock):
        how = (f"rebuilt by `prvbench recordings recover` from {recovered.get('source')} "
               f"({recovered.get('chunks_kept')} chunks kept)" if recovered is not None
               else "its writer did not close it")
        return True, f"the recording was cut off: no end record ({how}); its knock is INCOMPLETE"
    status = (end or {}).get("status", "complete")
    if status != "complete":
        return False, f"the knock ended early ({status}: {(end or {}).get('cause') or status})"
    return False, ""


def _content(rep: CheckReport) -> None:
    cut, said = ending(rep.metadata)
    if cut:
        rep.complete = False
        rep.problems.append(f"the MCAP file is whole, but {said}")
    elif said:
        rep.notes.append(said)


def _scan(path: Path) -> tuple[list, CheckReport]:
    """Stream every record up to the first damage; returns (records, report)."""
    rep = CheckReport(path, complete=False)
    records: list = []
    with path.open("rb") as fh:
        reader = StreamReader(fh, emit_chunks=True, validate_crcs=True)
        it = iter(reader.records)
        saw_footer = False
        size = path.stat().st_size
        last_ok = 8  # after the magic
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except Exception as e:  # mcap raises McapError and struct/zstd errors alike
                if last_ok == size:
                    rep.problems.append(
                        "no footer: the writer did not finish (killed or crashed); every "
                        f"record up to byte {size} is complete")
                else:
                    rep.problems.append(
                        f"truncated or damaged after byte {last_ok} of {size} "
                        f"({type(e).__name__}: {str(e) or 'the file ends inside a record'})")
                break
            last_ok = fh.tell()
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as e:
                    rep.problems.append(f"chunk {rep.chunks + 1} is damaged ({e})")
                    break
                rep.chunks += 1
                for r in inner:
                    records.append(r)
                    if isinstance(r, Message):
                        rep.messages += 1
                        rep.last_log_time_ns = max(rep.last_log_time_ns, r.log_time)
            elif isinstance(rec, Footer):
                saw_footer = True
            elif isinstance(rec, Header | Schema | Channel | Message | Metadata | Attachment):
                records.append(rec)
                if isinstance(rec, Metadata):
                    rep.metadata[rec.name] = dict(rec.metadata)
                if isinstance(rec, Message):
                    rep.messages += 1
        if saw_footer and not rep.problems:
            rep.complete = True
        elif not saw_footer and not rep.problems:
            rep.problems.append("no footer: the writer did not finish (killed or crashed)")
    return records, rep


def check(path: str | Path) -> CheckReport:
    """Say whether a file is complete and, if not, what is wrong."""
    p = Path(path)
    require_mcap_file(p)
    _, rep = _scan(p)
    if rep.complete:
        try:
            verify(p)        # what the reader checks first: a file it refuses is not complete
        except DamagedRecordingError as e:
            rep.complete = False
            rep.problems.append(e.what)
            return rep
        try:
            with p.open("rb") as fh:
                if make_reader(fh).get_summary() is None:
                    rep.complete = False
                    rep.problems.append("footer present but no summary section")
        except Exception as e:
            rep.complete = False
            rep.problems.append(f"summary unreadable ({type(e).__name__}: {e})")
    rep.intact = rep.complete
    if rep.complete:
        _content(rep)
        _samples(rep)
    return rep


def _samples(rep: CheckReport) -> None:
    """Whether every channel's samples read (each sample index once, as the reader
    refuses otherwise): a whole file is not a recording the analysis can read. Another
    writer's MCAP file (no prvbench.recording) is checked as an MCAP file only."""
    from recordings.reader import open as open_recording
    from recordings.reader import repeated_note

    if sc.RECORDING_METADATA not in rep.metadata:
        return
    try:
        with open_recording(rep.path) as rec:
            rec.channels  # noqa: B018 (decodes every sample block)
            repeated = rec.repeated_samples
    except RecordingError as e:
        rep.complete = rep.readable = False
        rep.problems.append(str(e).removeprefix(f"{rep.path}: "))
        return
    if repeated:
        rep.notes.append(repeated_note(repeated))


def recover(path: str | Path, out: str | Path, *, overwrite: bool = False) -> CheckReport:
    """Write to ``out`` a finished file holding every complete chunk of ``path``: beside
    its name first, renamed when finished (a failure leaves no half file); an existing
    ``out`` is replaced only with ``overwrite``."""
    src, final = Path(path), Path(out)
    refuse_input_as_output(final, [src], "recover", RecordingError)
    refuse_existing(final, overwrite, RecordingError)
    require_mcap_file(src)
    records, rep = _scan(src)
    header = next((r for r in records if isinstance(r, Header)), None)
    if header is None:
        raise RecordingError(f"{src}: no MCAP header record survived; nothing to recover")
    with written_then_renamed(final) as dst, dst.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, enable_data_crcs=True)
        w.start(profile=header.profile, library=f"prvbench recover {CRC_MARK}")
        schema_map: dict[int, int] = {}
        chan_map: dict[int, int] = {}
        for r in records:
            if isinstance(r, Schema) and r.id not in schema_map:
                schema_map[r.id] = w.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel) and r.id not in chan_map:
                chan_map[r.id] = w.register_channel(r.topic, r.message_encoding,
                                                    schema_map.get(r.schema_id, 0),
                                                    dict(r.metadata))
            elif isinstance(r, Message) and r.channel_id in chan_map:
                w.add_message(chan_map[r.channel_id], r.log_time, r.data, r.publish_time,
                              r.sequence)
            elif isinstance(r, Metadata):
                w.add_metadata(r.name, dict(r.metadata))
            elif isinstance(r, Attachment):     # the CAN database, kept whole
                w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
        w.add_metadata(sc.RECOVERED_METADATA, {
            "source": str(src), "chunks_kept": str(rep.chunks),
            "problems": "; ".join(rep.problems)})
        w.finish()
    return rep
