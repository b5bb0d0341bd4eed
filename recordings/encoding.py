"""Protobuf wire encoding of sample blocks, by hand, and the codecs of their values.

Two sample codecs (:data:`SAMPLE_CODECS`, chosen per recording):

- ``float32`` (the default): ``values`` is packed float32, the array's own bytes, so a
  block costs one memcpy and the official MCAP readers and Foxglove decode the samples
  without prvbench.
- ``f32delta``: ``values_f32delta`` holds the same float32 samples losslessly in a form
  zstd compresses ~1.5x better: the difference of consecutive samples' 32-bit patterns
  (mod 2**32), zigzag-mapped so small steps either way have small codes, then split into
  four byte planes (every sample's low byte, then every second byte, ...). A smooth or
  quantised signal's neighbours share sign, exponent and high mantissa bits, so the high
  planes are nearly all zero. Bit-exact for every pattern (NaN payloads, inf, -0.0);
  other readers see a bytes field, not numbers (prvbench reads both).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from recordings.errors import RecordingError
from recordings.schemas import (
    F_CHANNEL,
    F_FIRST_INDEX,
    F_RATE,
    F_SOURCE,
    F_UNIT,
    F_VALUES,
    F_VALUES_F32DELTA,
    FORMAT_VERSION,
)


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _key(field: int, wire: int) -> bytes:
    return _varint(field << 3 | wire)


def _string(field: int, s: str) -> bytes:
    b = s.encode()
    return _key(field, 2) + _varint(len(b)) + b


def encode_block_header(channel: str, unit: str, rate_hz: float, source: str) -> bytes:
    """The constant part of a channel's blocks (computed once per channel)."""
    return (_string(F_CHANNEL, channel) + _string(F_UNIT, unit)
            + _key(F_RATE, 1) + struct.pack("<d", rate_hz) + _string(F_SOURCE, source))


def _float32_bytes(values: np.ndarray) -> bytes:
    return np.ascontiguousarray(values, dtype="<f4").tobytes()


def _f32delta_bytes(values: np.ndarray) -> bytes:
    u = np.ascontiguousarray(values, dtype="<f4").view("<u4")
    d = np.empty_like(u)
    d[:1] = u[:1]
    np.subtract(u[1:], u[:-1], out=d[1:])            # wraps mod 2**32: lossless
    s = d.view("<i4")
    z = (s << 1) ^ (s >> 31)                          # zigzag: -1 -> 1, 1 -> 2, ...
    return np.ascontiguousarray(z.view(np.uint8).reshape(-1, 4).T).tobytes()


def _f32delta_values(seg: memoryview) -> np.ndarray:
    n = len(seg)
    if n % 4:
        raise RecordingError(f"sample block values_f32delta of {n} bytes are not whole "
                             "float32 samples (4 bytes each)")
    planes = np.frombuffer(seg, dtype=np.uint8).reshape(4, n // 4)
    z = np.ascontiguousarray(planes.T).view("<u4").ravel()
    d = (z >> np.uint32(1)) ^ (np.uint32(0) - (z & np.uint32(1)))
    return np.cumsum(d, dtype=np.uint32).view("<f4")


@dataclass(frozen=True)
class SampleCodec:
    """How a block's samples are written: protobuf field, encoder, format version."""
    name: str
    field: int
    encode: Callable[[np.ndarray], bytes]
    format_version: str        # the recording format a file using it declares


SAMPLE_CODECS: dict[str, SampleCodec] = {c.name: c for c in (
    SampleCodec("float32", F_VALUES, _float32_bytes, FORMAT_VERSION),
    SampleCodec("f32delta", F_VALUES_F32DELTA, _f32delta_bytes, "3"),
)}
DEFAULT_SAMPLE_CODEC = "float32"


def sample_codec(name: str) -> SampleCodec:
    """The codec called ``name``; ValueError naming the choices (and the one meant, for
    a misspelling) otherwise: the one check of a codec name, for the CLI, the rig
    config and the writer."""
    try:
        return SAMPLE_CODECS[name]
    except KeyError:
        from prvbench.schema import unknown_key  # pydantic: only for the error message

        why = unknown_key(name, tuple(SAMPLE_CODECS)).removeprefix("unknown key")
        raise ValueError(f"unknown sample codec {name!r}{why}") from None


def encode_block(header: bytes, first_index: int, values: np.ndarray,
                 codec: SampleCodec = SAMPLE_CODECS[DEFAULT_SAMPLE_CODEC]) -> bytes:
    payload = codec.encode(values)
    return b"".join((header, _key(F_FIRST_INDEX, 0), _varint(int(first_index)),
                     _key(codec.field, 2), _varint(len(payload)), payload))


def _read_varint(buf: memoryview, i: int) -> tuple[int, int]:
    shift = 0
    result = 0
    while True:
        if i >= len(buf):
            raise RecordingError("truncated varint in a sample block")
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


def _text(seg: memoryview, name: str) -> str:
    try:
        return bytes(seg).decode("utf-8")
    except UnicodeDecodeError as e:
        raise RecordingError(f"the {name} field of a sample block is not UTF-8 ({e})") from None


def decode_block(data: bytes) -> tuple[dict, np.ndarray]:
    """(fields, float32 values) of a SampleBlock; tolerant of field order and unknown fields.
    Anything malformed (truncated, a values field that is not whole float32s, text that is
    not UTF-8) raises RecordingError."""
    buf = memoryview(data)
    i = 0
    fields: dict = {"channel": "", "unit": "", "rate_hz": 0.0, "first_index": 0, "source": ""}
    values = np.empty(0, dtype=np.float32)
    chunks = []
    codecs = set()
    while i < len(buf):
        key, i = _read_varint(buf, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _read_varint(buf, i)
            if field == F_FIRST_INDEX:
                fields["first_index"] = v
        elif wire == 1:
            if i + 8 > len(buf):
                raise RecordingError("truncated fixed64 field in a sample block")
            if field == F_RATE:
                fields["rate_hz"] = struct.unpack_from("<d", buf, i)[0]
            i += 8
        elif wire == 2:
            n, i = _read_varint(buf, i)
            seg = buf[i:i + n]
            if len(seg) != n:
                raise RecordingError("truncated field in a sample block")
            i += n
            if field == F_VALUES:
                if n % 4:
                    raise RecordingError(f"sample block values of {n} bytes are not whole "
                                         "float32 samples (4 bytes each)")
                chunks.append(np.frombuffer(seg, dtype="<f4"))
                codecs.add(F_VALUES)
            elif field == F_VALUES_F32DELTA:
                chunks.append(_f32delta_values(seg))
                codecs.add(F_VALUES_F32DELTA)
            elif field == F_CHANNEL:
                fields["channel"] = _text(seg, "channel")
            elif field == F_UNIT:
                fields["unit"] = _text(seg, "unit")
            elif field == F_SOURCE:
                fields["source"] = _text(seg, "source")
        elif wire == 5:
            if i + 4 > len(buf):
                raise RecordingError("truncated fixed32 field in a sample block")
            if field == F_VALUES:
                chunks.append(np.frombuffer(buf[i:i + 4], dtype="<f4"))
                codecs.add(F_VALUES)
            i += 4
        else:
            raise RecordingError(f"unsupported protobuf wire type {wire} in a sample block")
    if len(codecs) > 1:   # the order of the two would be a guess
        raise RecordingError("a sample block holds both values and values_f32delta")
    if chunks:
        values = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
    return fields, values
