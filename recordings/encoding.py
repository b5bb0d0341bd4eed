"""Protobuf wire encoding of sample blocks, by hand: the payload is the float32 array's
own bytes, so encoding a block costs one memcpy instead of a per-value loop."""

from __future__ import annotations

import struct

import numpy as np

from recordings.errors import RecordingError
from recordings.schemas import F_CHANNEL, F_FIRST_INDEX, F_RATE, F_SOURCE, F_UNIT, F_VALUES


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


def encode_block(header: bytes, first_index: int, values: np.ndarray) -> bytes:
    payload = np.ascontiguousarray(values, dtype="<f4").tobytes()
    return b"".join((header, _key(F_FIRST_INDEX, 0), _varint(int(first_index)),
                     _key(F_VALUES, 2), _varint(len(payload)), payload))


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
            i += 4
        else:
            raise RecordingError(f"unsupported protobuf wire type {wire} in a sample block")
    if chunks:
        values = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
    return fields, values
