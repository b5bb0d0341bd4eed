"""Is a recording byte-for-byte what its writer wrote? Checked before anything is read.

MCAP protects its parts with CRC-32s: each chunk (``uncompressed_crc``), the whole data
section (``DataEnd.data_section_crc``: magic, header, metadata, chunks; prvbench's writer
always fills it) and the summary plus footer (``Footer.summary_crc``). :func:`verify`
checks the summary and the data section against them, so a flipped, cut or spliced
byte anywhere makes :func:`recordings.open` refuse the file instead of returning
altered data. On a mismatch it names the first chunk that fails its own CRC (its
position, byte range and time range) and the way out, ``prvbench recordings recover``.

Files from writers that leave the data-section CRC at 0 are checked chunk by chunk when
read (the reader validates every chunk's CRC); their metadata records are unprotected.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

from recordings.errors import MAGIC, RecordingError
from recordings.schemas import RECORDING_METADATA

OP_FOOTER, OP_DATA_END, OP_CHUNK = 0x02, 0x0F, 0x06
FOOTER_LEN = 1 + 8 + 8 + 8 + 4
DATA_END_LEN = 1 + 8 + 4
BLOCK = 8 << 20


@dataclass(frozen=True)
class Integrity:
    data_crc_checked: bool      # False: the writer left no data-section CRC


def _crc(fh, start: int, end: int, crc: int = 0) -> int:
    fh.seek(start)
    left = end - start
    while left > 0:
        b = fh.read(min(BLOCK, left))
        if not b:
            break
        crc = zlib.crc32(b, crc)
        left -= len(b)
    return crc


class DamagedRecordingError(RecordingError):
    """A recording's bytes are not what its writer wrote; ``what`` says where."""

    def __init__(self, path: Path, what: str):
        super().__init__(
            f"{path}: incomplete or damaged MCAP: {what}; run `prvbench recordings check "
            f"{path}` to see the damage and `prvbench recordings recover {path} -o "
            "OUT.mcap` to keep every intact chunk")
        self.what = what


def _bad(path: Path, what: str) -> RecordingError:
    return DamagedRecordingError(path, what)


def verify(path: Path) -> Integrity:
    """Raise :class:`RecordingError` unless the summary and data section match their
    CRCs (the file must be complete: magic at both ends, a footer)."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        if size < 2 * len(MAGIC) + FOOTER_LEN + DATA_END_LEN:
            raise _bad(path, f"too short for a finished MCAP file ({size} bytes)")
        fh.seek(size - len(MAGIC))
        if fh.read(len(MAGIC)) != MAGIC:
            raise _bad(path, "no closing magic: the file is cut off or the writer did not "
                             "finish (killed or crashed)")
        footer_at = size - len(MAGIC) - FOOTER_LEN
        fh.seek(footer_at)
        op, length, summary_start, summary_offset_start, summary_crc = struct.unpack(
            "<BQQQI", fh.read(FOOTER_LEN))
        if op != OP_FOOTER or length != FOOTER_LEN - 9:
            raise _bad(path, "damaged footer")
        if summary_start and not len(MAGIC) < summary_start <= footer_at:
            raise _bad(path, f"damaged footer (summary offset {summary_start} outside the "
                             "file)")
        ours = _written_by_prvbench(fh)
        if summary_crc or ours:
            crc = _crc(fh, summary_start, footer_at) if summary_start else 0
            crc = zlib.crc32(struct.pack("<BQQQ", OP_FOOTER, FOOTER_LEN - 9, summary_start,
                                         summary_offset_start), crc)
            if crc != summary_crc:
                raise _bad(path, "the summary section fails its CRC (damaged index or "
                                 "statistics)")
        data_end_at = (summary_start or footer_at) - DATA_END_LEN
        fh.seek(data_end_at)
        op, length, data_crc = struct.unpack("<BQI", fh.read(DATA_END_LEN))
        if op != OP_DATA_END or length != 4:
            raise _bad(path, "no data-end record before the summary (damaged or spliced)")
        if not data_crc and not ours:
            return Integrity(False)
        if _crc(fh, 0, data_end_at) != data_crc:
            raise _bad(path, f"damaged: {first_damage(path)}")
    return Integrity(True)


CRC_MARK = "(crc: data+summary)"   # in the header's library field of every file we write


def _written_by_prvbench(fh) -> bool:
    """prvbench's writer (format 2 on) always fills both CRCs and says so in the header:
    a zero CRC in such a file is damage, not a writer that left it out."""
    fh.seek(len(MAGIC))
    return CRC_MARK.encode() in fh.read(512)


def first_damage(path: Path) -> str:
    """Where the data section first goes wrong, in words (for the error message)."""
    from mcap.records import Chunk, Metadata
    from mcap.stream_reader import StreamReader, breakup_chunk

    n = 0
    t0 = None
    with path.open("rb") as fh:
        reader = StreamReader(fh, emit_chunks=True, validate_crcs=False)
        it = iter(reader.records)
        last_ok = len(MAGIC)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except Exception as e:  # mcap raises McapError, struct and zstd errors alike
                return (f"unreadable record after byte {last_ok} "
                        f"({type(e).__name__}: {e or 'cut inside a record'})")
            start, last_ok = last_ok, fh.tell()
            if isinstance(rec, Metadata) and rec.name == RECORDING_METADATA:
                try:
                    t0 = int(rec.metadata.get("start_time_ns", ""))
                except ValueError:
                    t0 = None
            elif isinstance(rec, Chunk):
                n += 1
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as e:
                    span = ""
                    if t0 is not None:
                        span = (f", acquisition time {(rec.message_start_time - t0) / 1e9:.3f}"
                                f" .. {(rec.message_end_time - t0) / 1e9:.3f} s")
                    return (f"chunk {n} (bytes {start} .. {last_ok}{span}) fails its CRC "
                            f"({type(e).__name__}: {e})")
                del inner
    return ("the data-section CRC does not match, but every chunk passes its own CRC: the "
            "damage is in a record outside the chunks (header, metadata) or in the data-end "
            "record")


__all__ = ["CRC_MARK", "Integrity", "first_damage", "verify"]
