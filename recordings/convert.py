"""Rewrite a recording with another sample codec (``prvbench recordings convert``).

Archive a campaign in ``f32delta`` (~1.5x smaller), or turn a file back to ``float32``
for a reader that decodes protobuf itself (Foxglove). Only the sample blocks' values
field changes: every other message, the channels, their metadata and the chunk
boundaries (the loss bound of a damaged file) are kept as they were. The input must be a
finished, undamaged recording (``recover`` one that is not), and the output is read
back and compared sample for sample, bit for bit, before it is reported written.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.reader import breakup_chunk
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from recordings import schemas as sc
from recordings.encoding import decode_block, encode_block, encode_block_header, sample_codec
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


def _header_of(data: bytes) -> bytes:
    """The constant part of a channel's blocks, as the writer made it."""
    fields, _ = decode_block(data)
    return encode_block_header(fields["channel"], fields["unit"], fields["rate_hz"],
                               fields["source"])


def convert(path: str | Path, out: str | Path, codec: str) -> ConvertReport:
    """Write ``path`` to ``out`` with every sample block in ``codec``; RecordingError
    naming the file if the input is damaged or the output does not read back equal."""
    src, dst = Path(path), Path(out)
    target = sample_codec(codec)
    if dst.exists() and src.resolve() == dst.resolve():
        raise RecordingError(f"{dst}: convert needs a different output file than its input")
    with open_recording(src) as rec:       # verifies every CRC: damage is refused here
        original = {k: ch.values for k, ch in rec.channels.items()}
        codec_from = str(rec.metadata.get("prvbench.recording", {}).get("sample_codec",
                                                                        "float32"))
    blocks = samples = 0
    schema_map: dict[int, int] = {}
    chan_map: dict[int, int] = {}
    sample_chans: set[int] = set()
    headers: dict[int, bytes] = {}
    with src.open("rb") as fin, dst.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, enable_data_crcs=True)
        reader = StreamReader(fin, emit_chunks=True, validate_crcs=True)
        block_schemas: set[int] = set()

        def put(r) -> None:
            nonlocal blocks, samples
            if isinstance(r, Schema) and r.id not in schema_map:
                schema_map[r.id] = w.register_schema(r.name, r.encoding, r.data)
                if r.name == sc.SAMPLE_BLOCK:
                    block_schemas.add(r.id)
            elif isinstance(r, Channel) and r.id not in chan_map:
                chan_map[r.id] = w.register_channel(r.topic, r.message_encoding,
                                                    schema_map.get(r.schema_id, 0),
                                                    dict(r.metadata))
                if r.schema_id in block_schemas:
                    sample_chans.add(r.id)
            elif isinstance(r, Message):
                data = r.data
                if r.channel_id in sample_chans:
                    fields, values = decode_block(data)
                    if r.channel_id not in headers:
                        headers[r.channel_id] = _header_of(data)
                    data = encode_block(headers[r.channel_id], fields["first_index"], values,
                                        target)
                    blocks += 1
                    samples += len(values)
                w.add_message(chan_map[r.channel_id], r.log_time, data, r.publish_time,
                              r.sequence)
            elif isinstance(r, Metadata):
                md = dict(r.metadata)
                if r.name == "prvbench.recording":
                    md.update(format_version=target.format_version, sample_codec=target.name,
                              converted_from=f"{src.name} ({codec_from})")
                w.add_metadata(r.name, md)

        for r in reader.records:
            if isinstance(r, Header):
                w.start(profile=r.profile, library=f"prvbench convert {CRC_MARK}")
            elif isinstance(r, Chunk):
                for inner in breakup_chunk(r, validate_crc=True):
                    put(inner)
                w.flush()          # one output chunk per input chunk: same loss bound
            else:
                put(r)
        w.finish()
    with open_recording(dst) as back:
        got = back.channels
        bad = [k for k, v in original.items()
               if k not in got or not np.array_equal(got[k].values.view("<u4"),
                                                     np.asarray(v, "<f4").view("<u4"))]
    if bad or set(got) != set(original):
        raise RecordingError(f"{dst}: the converted samples differ from {src} in "
                             f"{', '.join(bad) or 'the set of channels'}; do not use it")
    return ConvertReport(src, dst, codec_from, target.name, blocks, samples,
                         src.stat().st_size, dst.stat().st_size)


__all__ = ["ConvertReport", "convert"]
