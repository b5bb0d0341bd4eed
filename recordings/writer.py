"""The recorder: an MCAP writer that never blocks the acquisition loop.

The caller's thread only copies arrays into a queue; a background thread collects each
channel's samples until the chunk closes, then writes them channel by channel (blocks of
up to MAX_BLOCK_S), so zstd sees each channel's samples contiguously rather than
interleaved every block (11 % smaller files); zstd-compressed chunks with index and
summary (the official mcap Writer).
A chunk is closed every ``flush_every_s`` of data time *or* of wall time, whichever
comes first, so a killed process loses at most that much. ``close()`` (also from
``__exit__``, whatever the exit reason) drains the queue and writes the summary.
"""

from __future__ import annotations

import json
import queue
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from recordings import schemas as sc
from recordings.encoding import DEFAULT_SAMPLE_CODEC, encode_block, encode_block_header
from recordings.encoding import sample_codec as sample_codec_named
from recordings.errors import RecordingError
from recordings.integrity import CRC_MARK

MAX_BLOCK_S = 0.1  # blocks longer than this are split (windowed reads rely on it)
_STOP = object()


@dataclass(frozen=True)
class ChannelHandle:
    """A sample channel registered with the recorder (returned by add_channel)."""

    id: int
    topic: str
    name: str
    unit: str
    rate_hz: float
    source: str


def _frame_row(f: tuple) -> tuple:
    """(t_s, id, data, direction, ext, decoded, interface_timestamp, error_frame, channel)"""
    f = tuple(f)
    return (*f[:6], f[6] if len(f) > 6 else None, bool(f[7]) if len(f) > 7 else False, "")


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("prvbench")
    except Exception:  # not installed (running from a checkout)
        return "unknown"


class Recorder:
    """Write one prvbench recording (see FORMAT.md)."""

    def __init__(self, path: str | Path, *, start_time_ns: int | None = None,
                 flush_every_s: float = 0.25, chunk_size: int = 4 << 20,
                 sample_codec: str = DEFAULT_SAMPLE_CODEC):
        self.codec = sample_codec_named(sample_codec)   # ValueError before any file
        if not 0 < flush_every_s <= 0.5:
            raise ValueError(f"flush_every_s must be in (0, 0.5] s, got {flush_every_s!r}")
        self.path = Path(path)
        try:
            self._fh = open(self.path, "wb")  # noqa: SIM115 (closed in the writer thread)
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot create recording ({e.strerror})") from None
        self.start_time_ns = int(time.time_ns() if start_time_ns is None else start_time_ns)
        self.flush_every_ns = int(flush_every_s * 1e9)
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                        enable_data_crcs=True)   # the reader verifies every byte
        self._w.start(profile=sc.PROFILE, library=f"prvbench {software_version()} {CRC_MARK}")
        self._block_schema = self._w.register_schema(
            sc.SAMPLE_BLOCK, "protobuf", sc.sample_block_descriptor())
        self._json_schemas = {name: self._w.register_schema(name, "jsonschema", data)
                              for name, data in sc.JSON_SCHEMAS.items()}
        self._json_channels: dict[str, int] = {}
        for topic, schema in ((sc.TOPIC_EVENTS, sc.EVENT), (sc.TOPIC_CAN_FRAMES, sc.CAN_FRAME),
                              (sc.TOPIC_CAN_SIGNALS, sc.CAN_SIGNALS),
                              (sc.TOPIC_LOOP_STATS, sc.LOOP_STATS)):
            self._json_channels[topic] = self._w.register_channel(
                topic, "json", self._json_schemas[schema])
        self._w.add_metadata(sc.RECORDING_METADATA, {
            "format_version": self.codec.format_version, "sample_codec": self.codec.name,
            "start_time_ns": str(self.start_time_ns),
            "software_version": software_version(), "host": socket.gethostname()})
        self._w.flush()
        self._channels: dict[str, ChannelHandle] = {}
        self._headers: dict[int, bytes] = {}
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._closed = False
        self._lock = threading.Lock()
        self.messages_written = 0
        self.samples_written = 0
        self._last_flush_log = self.start_time_ns
        self._last_flush_wall = time.monotonic()
        self._max_log = self.start_time_ns
        # channel id -> (handle, [[first index, [arrays], n samples], ...]) of this chunk
        self._pending: dict[int, tuple[ChannelHandle, list[list]]] = {}
        self._thread = threading.Thread(target=self._run, name="prvbench-recorder",
                                        daemon=True)
        self._thread.start()

    # -- caller side (cheap, never blocks on I/O) -------------------------------------
    def add_channel(self, name: str, unit: str, rate_hz: float, source: str = "daq"
                    ) -> ChannelHandle:
        if source not in sc.SAMPLE_SOURCES:
            raise ValueError(f"source must be one of {sc.SAMPLE_SOURCES}, got {source!r}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz of channel {name!r} must be > 0, got {rate_hz!r}")
        topic = f"/{source}/{name}"
        if topic in self._channels:
            return self._channels[topic]
        with self._lock:
            cid = self._w.register_channel(topic, "protobuf", self._block_schema, {
                "unit": unit, "rate_hz": repr(float(rate_hz)), "source": source,
                "name": name})
        h = ChannelHandle(cid, topic, name, unit, float(rate_hz), source)
        self._headers[cid] = encode_block_header(name, unit, float(rate_hz), source)
        self._channels[topic] = h
        return h

    def write_block(self, ch: ChannelHandle, first_index: int, values: np.ndarray) -> None:
        """Queue a block of samples; index 0 is the first sample of the acquisition."""
        self._check()
        v = np.array(values, dtype=np.float32, copy=True).ravel()
        self._q.put(("block", ch, int(first_index), v))

    def write_blocks(self, handles: list[ChannelHandle], first_index: int,
                     values: np.ndarray) -> None:
        """Queue one block per channel (rows of ``values``) as a single queue item: the
        writer thread wakes once per acquisition chunk, not once per channel."""
        self._check()
        v = np.array(values, dtype=np.float32, copy=True)
        if v.shape[0] != len(handles):
            raise ValueError(f"values has {v.shape[0]} rows for {len(handles)} channels")
        self._q.put(("blocks", tuple(handles), int(first_index), v))

    def can_frames(self, frames: list[tuple]) -> None:
        """Many CAN frames as one block message: (t_s, id, data, direction, is_extended,
        decoded[, interface_timestamp[, error_frame]]) each (the bench calls it once per
        chunk)."""
        if not frames:
            return
        self._check()
        self._q.put(("frames", [_frame_row(f) for f in frames]))

    def event(self, kind: str, t_s: float, message: str = "", sample_index: int | None = None,
              **data: Any) -> None:
        rec: dict[str, Any] = {"kind": kind, "t_s": float(t_s), "message": message, "data": data}
        if sample_index is not None:
            rec["sample_index"] = int(sample_index)
        self._json(sc.TOPIC_EVENTS, t_s, rec)

    def can_frame(self, t_s: float, arbitration_id: int, data: bytes, direction: str = "rx",
                  *, is_extended_id: bool = False, channel: str = "", decoded: bool = True
                  ) -> None:
        self._check()
        self._q.put(("frames", [(t_s, arbitration_id, data, direction, is_extended_id,
                                 decoded, None, False, channel)]))

    def can_signals(self, t_s: float, message: str, signals: dict[str, float]) -> None:
        self.can_signals_many([(t_s, message, signals)])

    def can_signals_many(self, rows: list[tuple[float, str, dict]]) -> None:
        """Decoded CAN signals of many frames, (t_s, message, signals) each, written as one
        block message (the bench calls it once per chunk)."""
        if not rows:
            return
        self._check()
        self._q.put(("signals", list(rows)))

    def loop_stats(self, t_s: float, **fields: float) -> None:
        self._json(sc.TOPIC_LOOP_STATS, t_s, {"t_s": float(t_s), **fields})

    def attachment(self, name: str, media_type: str, data: bytes) -> None:
        """A file kept whole in the recording (the CAN database its frames were decoded
        with); written at once, outside the chunks, so a cut-off file keeps it."""
        self._check()
        self._q.put(("attach", name, media_type, bytes(data)))

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        """Key-value metadata; nested values are stored as JSON text."""
        flat = {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()}
        self._check()
        self._q.put(("meta", name, flat))

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def queue_depth(self) -> int:
        return self._q.qsize()

    def _json(self, topic: str, t_s: float, rec: dict) -> None:
        self._check()
        self._q.put(("json", topic, float(t_s), json.dumps(rec).encode()))

    def _check(self) -> None:
        if self._error is not None:
            raise RecordingError(f"{self.path}: recorder failed: {self._error}") from self._error
        if self._closed:
            raise RecordingError(f"{self.path}: recorder is closed")

    # -- writer thread ----------------------------------------------------------------
    def _run(self) -> None:
        try:
            while True:
                try:
                    item = self._q.get(timeout=self.flush_every_ns / 1e9 / 2)
                except queue.Empty:
                    self._maybe_flush()
                    continue
                if item is _STOP:
                    with self._lock:
                        self._emit_all()
                    break
                self._write(item)
                self._maybe_flush()
        except BaseException as e:  # kept and re-raised to the caller
            self._error = e

    def _write(self, item: tuple) -> None:
        kind = item[0]
        if kind == "blocks":
            _, handles, first, v = item
            for h, row in zip(handles, v, strict=True):
                self._write(("block", h, first, row))
            return
        if kind == "signals":   # one block message per call: decoded frames arrive at kHz
            rows = item[1]
            rec = {"t_s": [float(r[0]) for r in rows], "message": [r[1] for r in rows],
                   "signals": [r[2] for r in rows]}
            self._write(("json", sc.TOPIC_CAN_SIGNALS, float(rows[0][0]),
                         json.dumps(rec).encode()))
            return
        if kind == "frames":    # one block message per call: frames arrive at kHz
            rows = item[1]
            rec = {"t_s": [float(r[0]) for r in rows],
                   "arbitration_id": [int(r[1]) for r in rows],
                   "is_extended_id": [bool(r[4]) for r in rows],
                   "dlc": [len(r[2]) for r in rows], "data": [bytes(r[2]).hex() for r in rows],
                   "direction": [r[3] for r in rows], "channel": [r[8] for r in rows],
                   "decoded": [bool(r[5]) for r in rows],
                   "interface_timestamp": [None if r[6] is None else float(r[6])
                                           for r in rows],
                   "error_frame": [bool(r[7]) for r in rows]}
            self._write(("json", sc.TOPIC_CAN_FRAMES, float(rows[0][0]),
                         json.dumps(rec).encode()))
            return
        with self._lock:
            if kind == "block":
                _, ch, first, v = item
                segs = self._pending.setdefault(ch.id, (ch, []))[1]
                if segs and segs[-1][0] + segs[-1][2] == first:   # contiguous: extend
                    segs[-1][1].append(v)
                    segs[-1][2] += len(v)
                else:
                    segs.append([first, [v], len(v)])
                t_end = self.start_time_ns + round((first + len(v)) * 1e9 / ch.rate_hz)
                self._max_log = max(self._max_log, t_end)
                self.samples_written += len(v)
            elif kind == "json":
                _, topic, t_s, data = item
                t = self.start_time_ns + max(0, round(t_s * 1e9))
                self._w.add_message(self._json_channels[topic], t, data, t)
                self.messages_written += 1
                self._max_log = max(self._max_log, t)
            elif kind == "meta":
                # after every sample and message recorded before it, in the file too:
                # written ahead of the chunk still open, the end record survived a cut
                # that lost that chunk, and a cut-off knock read as complete
                self._emit_all()
                self._w.flush()
                self._w.add_metadata(item[1], item[2])
            elif kind == "attach":
                _, name, media_type, data = item
                self._w.add_attachment(time.time_ns(), self.start_time_ns, name, media_type,
                                       data)

    def _emit(self, cid: int) -> None:
        """Encode and add channel ``cid``'s samples of this chunk (blocks of MAX_BLOCK_S)."""
        ch, segs = self._pending.pop(cid)
        step = max(1, int(MAX_BLOCK_S * ch.rate_hz))
        for first, parts, _n in segs:
            v = parts[0] if len(parts) == 1 else np.concatenate(parts)
            for s in range(0, max(len(v), 1), step):
                idx = first + s
                t = self.start_time_ns + round(idx * 1e9 / ch.rate_hz)
                self._w.add_message(ch.id, t, encode_block(self._headers[ch.id], idx,
                                                           v[s:s + step], self.codec), t)
                self.messages_written += 1

    def _emit_all(self) -> None:
        """Every channel's pending samples, one channel after another (then the chunk
        is closed by the caller)."""
        for cid in sorted(self._pending):
            self._emit(cid)

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if (self._max_log - self._last_flush_log >= self.flush_every_ns
                or now - self._last_flush_wall >= self.flush_every_ns / 1e9):
            with self._lock:
                self._emit_all()
                self._w.flush()
            self._fh.flush()
            self._last_flush_log = self._max_log
            self._last_flush_wall = now

    def close(self) -> None:
        """Drain the queue, write the summary and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._q.put(_STOP)
        self._thread.join()
        try:
            if self._error is None:
                self._w.finish()
        finally:
            self._fh.close()
        if self._error is not None:
            raise RecordingError(f"{self.path}: recorder failed: {self._error}") from self._error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
