"""Rewrite a recording with another sample codec (``prvbench recordings convert``).

Archive a campaign in ``f32delta`` (samples ~1.5x smaller, a run's files ~1.3x), or
turn a file back to ``float32`` for a reader that decodes protobuf itself (Foxglove).
Only the sample blocks' values field changes: every other message, the channels, their
metadata and the chunk boundaries (the loss bound of a damaged file) are kept as they
were. The input must be a finished, undamaged recording (``recover`` one that is not).
The output is written beside its name, read back and compared sample for sample, bit
for bit, and only then put in place: a failed conversion leaves no file, and an
existing file is replaced only when asked.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.reader import breakup_chunk
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from prvbench.files import refuse_existing, refuse_input_as_output, written_then_renamed
from recordings import schemas as sc
from recordings.encoding import (
    SampleCodec,
    decode_block,
    encode_block,
    encode_block_header,
    sample_codec,
)
from recordings.errors import RecordingError
from recordings.integrity import CRC_MARK
from recordings.reader import open as open_recording


@dataclass
class ConvertReport:
    source: Path
    out: Path
    codec_from: str
    codec_to: str
    blocks: int          # sample blocks re-encoded
    samples: int
    bytes_in: int
    bytes_out: int


class _Rewriter:
    """Copies a recording's records into ``w``, its sample blocks re-encoded."""

    def __init__(self, w: Writer, target: SampleCodec, converted_from: str):
        self.w, self.target, self.converted_from = w, target, converted_from
        self.schemas: dict[int, int] = {}
        self.channels: dict[int, int] = {}
        self.block_schemas: set[int] = set()
        self.sample_channels: set[int] = set()
        self.headers: dict[int, bytes] = {}
        self.blocks = self.samples = 0

    def put(self, r) -> None:
        if isinstance(r, Schema) and r.id not in self.schemas:
            self.schemas[r.id] = self.w.register_schema(r.name, r.encoding, r.data)
            if r.name == sc.SAMPLE_BLOCK:
                self.block_schemas.add(r.id)
        elif isinstance(r, Channel) and r.id not in self.channels:
            self.channels[r.id] = self.w.register_channel(
                r.topic, r.message_encoding, self.schemas.get(r.schema_id, 0),
                dict(r.metadata))
            if r.schema_id in self.block_schemas:
                self.sample_channels.add(r.id)
        elif isinstance(r, Message):
            self.w.add_message(self.channels[r.channel_id], r.log_time, self._data(r),
                               r.publish_time, r.sequence)
        elif isinstance(r, Metadata):
            md = dict(r.metadata)
            if r.name == sc.RECORDING_METADATA:
                md.update(format_version=self.target.format_version,
                          sample_codec=self.target.name, converted_from=self.converted_from)
            self.w.add_metadata(r.name, md)
        elif isinstance(r, Attachment):     # the CAN database, kept whole
            self.w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)

    def _data(self, r: Message) -> bytes:
        if r.channel_id not in self.sample_channels:
            return r.data
        fields, values = decode_block(r.data)
        if r.channel_id not in self.headers:     # the constant part, as the writer made it
            self.headers[r.channel_id] = encode_block_header(
                fields["channel"], fields["unit"], fields["rate_hz"], fields["source"])
        self.blocks += 1
        self.samples += len(values)
        return encode_block(self.headers[r.channel_id], fields["first_index"], values,
                            self.target)


def _rewrite(src: Path, dst: Path, rw_args: tuple) -> _Rewriter:
    with src.open("rb") as fin, dst.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, enable_data_crcs=True)
        rw = _Rewriter(w, *rw_args)
        for r in StreamReader(fin, emit_chunks=True, validate_crcs=True).records:
            if isinstance(r, Header):
                w.start(profile=r.profile, library=f"prvbench convert {CRC_MARK}")
            elif isinstance(r, Chunk):
                for inner in breakup_chunk(r, validate_crc=True):
                    rw.put(inner)
                w.flush()          # one output chunk per input chunk: the same loss bound
            else:
                rw.put(r)
        w.finish()
    return rw


def convert(path: str | Path, out: str | Path, codec: str, *,
            overwrite: bool = False) -> ConvertReport:
    """Write ``path`` to ``out`` with every sample block in ``codec``; RecordingError
    naming the file if the input is damaged, ``out`` exists (unless ``overwrite``) or
    the output does not read back equal."""
    src, final = Path(path), Path(out)
    target = sample_codec(codec)
    refuse_input_as_output(final, [src], "convert", RecordingError)
    refuse_existing(final, overwrite, RecordingError)
    with open_recording(src) as rec:       # verifies every CRC: damage is refused here
        original = {k: ch.values for k, ch in rec.channels.items()}
        codec_from = str(rec.metadata.get(sc.RECORDING_METADATA, {}).get("sample_codec",
                                                                        "float32"))
    with written_then_renamed(final) as dst:
        rw = _rewrite(src, dst, (target, f"{src.name} ({codec_from})"))
        with open_recording(dst) as back:
            got = back.channels
            bad = [k for k, v in original.items()
                   if k not in got or not np.array_equal(got[k].values.view("<u4"),
                                                         np.asarray(v, "<f4").view("<u4"))]
        if bad or set(got) != set(original):
            raise RecordingError(f"{final}: the converted samples differ from {src} in "
                                 f"{', '.join(bad) or 'the set of channels'}; not written")
    return ConvertReport(src, final, codec_from, target.name, rw.blocks, rw.samples,
                         src.stat().st_size, final.stat().st_size)


__all__ = ["ConvertReport", "convert"]
