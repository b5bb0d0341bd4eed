"""Reading prvbench recordings: numpy arrays per channel, events, metadata, CAN frames.

``open(path)`` reads only the summary; channels are decoded on first use, and
``read_window(t0, t1)`` decodes only the chunks that overlap the window (through the
file's chunk index), never the whole file.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from recordings import schemas as sc
from recordings.encoding import decode_block
from recordings.errors import RecordingError, require_mcap_file
from recordings.integrity import verify
from recordings.writer import MAX_BLOCK_S

CAN_DTYPE = np.dtype([("t_s", "f8"), ("arbitration_id", "u4"), ("is_extended_id", "?"),
                      ("dlc", "u1"), ("data", "u1", (64,)), ("rx", "?"), ("decoded", "?"),
                      ("interface_timestamp", "f8"), ("error_frame", "?")])


@dataclass
class Channel:
    """One channel's samples: time from the sample clock (index / rate), in s.

    A gap-free channel stores only its first index; ``index`` is then built on demand.
    """

    name: str
    source: str
    unit: str
    rate_hz: float
    values: np.ndarray                 # as recorded (float32), in ``unit``
    sample_index: np.ndarray | None = None  # int64, when the channel has gaps
    first_index: int = 0
    # how much later than its index says each sample was taken (a multiplexed ADC
    # converts the scan list in order; metadata prvbench.run sample_offsets_s)
    offset_s: float = 0.0

    @property
    def index(self) -> np.ndarray:
        if self.sample_index is not None:
            return self.sample_index
        return np.arange(self.first_index, self.first_index + len(self.values), dtype=np.int64)

    @property
    def t_s(self) -> np.ndarray:
        """When each sample was taken, on the sample clock: index / rate, plus the
        channel's conversion offset in the scan."""
        t = self.index / self.rate_hz
        return t + self.offset_s if self.offset_s else t

    def __len__(self) -> int:
        return len(self.values)

    def as_float64(self) -> Channel:
        """This channel with float64 values (a copy), for arithmetic that needs it."""
        return Channel(self.name, self.source, self.unit, self.rate_hz,
                       self.values.astype(np.float64), self.sample_index, self.first_index,
                       self.offset_s)

    def selected(self, keep: np.ndarray) -> Channel:
        """The samples where ``keep`` is true (its time offset kept)."""
        return Channel(self.name, self.source, self.unit, self.rate_hz, self.values[keep],
                       self.index[keep], offset_s=self.offset_s)


@dataclass(frozen=True)
class Attachment:
    """A file kept whole in the recording (MCAP attachment)."""
    name: str
    media_type: str
    data: bytes


@dataclass
class Event:
    kind: str
    t_s: float
    message: str = ""
    sample_index: int | None = None
    data: dict = field(default_factory=dict)


def _wrap(path: Path, what: str, e: Exception) -> RecordingError:
    return RecordingError(f"{path}: {what}: {type(e).__name__}: {e}")


class Recording:
    """An open recording. Use :func:`open`."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        require_mcap_file(self.path)
        self.integrity = verify(self.path)   # altered bytes never read as data
        self._fh = self.path.open("rb")
        try:
            # chunk CRCs checked again on every read (the only check for files whose
            # writer left the data-section CRC out)
            self._reader = make_reader(self._fh, validate_crcs=True)
            self.header = self._reader.get_header()
            summary = self._reader.get_summary()
        except Exception as e:  # McapError, struct and zstd errors alike: one message
            self._fh.close()
            raise RecordingError(
                f"{self.path}: incomplete or damaged MCAP ({type(e).__name__}: {e}); "
                f"try `prvbench recordings check {self.path}` and `recover`") from None
        if summary is None:
            self._fh.close()
            raise RecordingError(f"{self.path}: no summary (the writer did not finish); "
                                 f"run `prvbench recordings recover {self.path} -o OUT`")
        self.summary = summary
        self.topics = {ch.topic: ch for ch in summary.channels.values()}
        # samples read in more than one block, the same values each time (kept once):
        # topic -> how many, counted as read (after ``channels``: the whole file's), for
        # `recordings check` to say (a merged or copied file)
        self.repeated_samples: dict[str, int] = {}
        if self.header.profile != sc.PROFILE and not any(
                t.startswith(("/daq/", "/twin/")) for t in self.topics):
            self._fh.close()
            raise RecordingError(f"{self.path}: MCAP file without prvbench topics "
                                 f"(profile {self.header.profile!r}); not a prvbench recording")

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- summary-level facts ----------------------------------------------------------
    @cached_property
    def start_time_ns(self) -> int:
        raw = self.metadata.get(sc.RECORDING_METADATA, {}).get("start_time_ns", 0)
        with self._malformed("metadata prvbench.recording", "start_time_ns"):
            return int(raw)

    @cached_property
    def format_version(self) -> str:
        """The recording format the writer declared; a newer one than this reader knows
        is refused (its samples could be in a field read here as nothing)."""
        v = str(self.metadata.get(sc.RECORDING_METADATA, {}).get("format_version", "1"))
        if v not in sc.KNOWN_FORMAT_VERSIONS:
            raise RecordingError(
                f"{self.path}: recording format {v!r} is newer than this prvbench reads "
                f"(formats {', '.join(sc.KNOWN_FORMAT_VERSIONS)}); update prvbench")
        return v

    @contextlib.contextmanager
    def _malformed(self, where: str, what: str):
        """Any error decoding a payload becomes a RecordingError naming where it is."""
        try:
            yield
        except RecordingError:
            raise
        except (KeyError, TypeError, ValueError, IndexError, AttributeError,
                UnicodeDecodeError, struct.error, OverflowError) as e:
            raise RecordingError(f"{self.path}: {where}: malformed {what} "
                                 f"({type(e).__name__}: {e})") from None

    @property
    def sample_topics(self) -> list[str]:
        return [t for t, ch in self.topics.items()
                if ch.metadata.get("source") in sc.SAMPLE_SOURCES]

    def message_counts(self) -> dict[str, int]:
        st = self.summary.statistics
        counts = st.channel_message_counts if st else {}
        return {ch.topic: int(counts.get(cid, 0)) for cid, ch in self.summary.channels.items()}

    @cached_property
    def metadata(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        try:
            for m in self._reader.iter_metadata():
                out[m.name] = {k: _maybe_json(v) for k, v in m.metadata.items()}
        except Exception as e:
            raise _wrap(self.path, "cannot read metadata", e) from None
        return out

    # -- messages ---------------------------------------------------------------------
    def _iter(self, topics: list[str], t0_s: float | None = None, t1_s: float | None = None,
              ordered: bool = True):
        kw: dict[str, int | bool] = {"log_time_order": ordered}
        if t0_s is not None:
            kw["starting_at"] = max(0, self.start_time_ns + int((t0_s - MAX_BLOCK_S) * 1e9))
        if t1_s is not None:
            kw["ending_at"] = self.start_time_ns + int(t1_s * 1e9) + 1
        try:
            yield from self._reader.iter_messages(topics=topics, **kw)
        except RecordingError:
            raise
        except Exception as e:
            raise _wrap(self.path, "cannot read messages", e) from None

    def _channels(self, topics: list[str], t0_s: float | None = None,
                  t1_s: float | None = None, can_rows: list | None = None,
                  can_span: tuple[float, float] = (-math.inf, math.inf)
                  ) -> dict[str, Channel]:
        """Sample channels of ``topics``; with ``can_rows``, the blocks of decoded CAN
        frames of the same chunks logged in ``can_span`` (s) are appended to it (each
        chunk decoded once for both)."""
        lo_ns = self.start_time_ns + (can_span[0] - MAX_BLOCK_S) * 1e9
        hi_ns = self.start_time_ns + can_span[1] * 1e9
        parts: dict[str, list[tuple[int, np.ndarray]]] = {t: [] for t in topics}
        if topics:
            self.format_version  # noqa: B018 (refuses a format this reader does not know)
        extra = [sc.TOPIC_CAN_SIGNALS] if can_rows is not None and \
            sc.TOPIC_CAN_SIGNALS in self.topics else []
        for _schema, ch, msg in self._iter(topics + extra, t0_s, t1_s, ordered=False):
            if ch.topic == sc.TOPIC_CAN_SIGNALS:
                if lo_ns <= msg.log_time <= hi_ns:
                    can_rows.append(self._json_row(msg, sc.TOPIC_CAN_SIGNALS, _signals))
                continue
            try:
                fields, values = decode_block(msg.data)
            except RecordingError as e:
                raise RecordingError(f"{self.path}: {ch.topic} at log time {msg.log_time}: "
                                     f"{e}") from None
            parts[ch.topic].append((fields["first_index"], values, msg.log_time))
        out = {}
        for topic, blocks in parts.items():
            meta = self.topics[topic].metadata
            with self._malformed(f"channel {topic}", "rate_hz in its channel metadata"):
                rate = float(meta.get("rate_hz", "nan"))
                if not (math.isfinite(rate) and rate > 0):
                    raise ValueError(f"rate_hz must be a finite number > 0, got {rate!r}")
            blocks.sort(key=lambda b: (b[0], b[2]))
            blocks = self._each_sample_once(topic, blocks)
            first = blocks[0][0] if blocks else 0
            idx = None
            if blocks:
                lens = np.array([len(v) for _, v, _ in blocks])
                starts = np.array([f for f, _, _ in blocks], dtype=np.int64)
                # float32 as stored (a writable copy of the blocks, no cast to float64)
                val = np.concatenate([v for _, v, _ in blocks]).astype(np.float32, copy=False)
                if np.any(starts[1:] != starts[:-1] + lens[:-1]):  # gaps: keep every index
                    offs = np.arange(int(lens.sum()), dtype=np.int64) - np.repeat(
                        np.cumsum(lens) - lens, lens)
                    idx = np.repeat(starts, lens) + offs
            else:
                val = np.empty(0, dtype=np.float32)
            source = meta.get("source", "")
            name = meta.get("name", topic)
            ch = Channel(name, source, meta.get("unit", ""), rate, val, idx, int(first),
                         self.sample_offsets_s.get(name, 0.0) if source == "daq" else 0.0)
            if t0_s is not None or t1_s is not None:
                # on the sample clock's ticks: every channel keeps the same samples,
                # whatever its conversion offset
                t = ch.index / rate
                sel = np.ones(len(t), bool)
                if t0_s is not None:
                    sel &= t >= t0_s
                if t1_s is not None:
                    sel &= t <= t1_s
                ch = ch.selected(sel)
            out[topic.lstrip("/")] = ch
        return out

    def _each_sample_once(self, topic: str, blocks: list[tuple[int, np.ndarray, int]]
                          ) -> list[tuple[int, np.ndarray, int]]:
        """Blocks (sorted by first index) with every sample index in one of them. Samples
        written twice with the same values (a copy or merge tool repeated a message) are
        kept once; samples recorded twice with other values are a RecordingError naming
        them: which is the measurement is not known (they were read as a channel whose
        time ran backwards, and analysed so)."""
        starts = np.fromiter((b[0] for b in blocks), np.int64, len(blocks))
        lens = np.fromiter((len(b[1]) for b in blocks), np.int64, len(blocks))
        if not np.any(starts[1:] < starts[:-1] + lens[:-1]):
            return blocks           # the writer's own: no index twice
        out: list[tuple[int, np.ndarray, int]] = []
        for first, v, log_ns in blocks:
            if out and first < (end := out[-1][0] + len(out[-1][1])):
                kf, kv, k_ns = out[-1]      # kept blocks never overlap: only the last can
                n = min(end, first + len(v)) - first
                if not np.array_equal(v[:n], kv[first - kf:first - kf + n], equal_nan=True):
                    raise RecordingError(
                        f"{self.path}: {topic}: samples {first} .. {first + n - 1} are "
                        "recorded twice with different values (blocks at log times "
                        f"{(k_ns - self.start_time_ns) / 1e9:.6f} s and "
                        f"{(log_ns - self.start_time_ns) / 1e9:.6f} s): the recording is "
                        "damaged or was merged with another; which is the measurement is "
                        "not known")
                self.repeated_samples[topic] = self.repeated_samples.get(topic, 0) + n
                first, v = first + n, v[n:]
                if not len(v):
                    continue
            out.append((first, v, log_ns))
        return out

    @cached_property
    def sample_offsets_s(self) -> dict[str, float]:
        """Each measured channel's conversion after the sample clock (s), as the bench
        recorded it (a multiplexed ADC's scan); {} for a recording that does not say
        (taken as simultaneous). A value that is not a finite number in [0, 1) s is a
        RecordingError naming it."""
        raw = self.metadata.get(sc.RUN_METADATA, {}).get("sample_offsets_s") or {}
        out = {}
        with self._malformed("metadata prvbench.run", "sample_offsets_s"):
            if not isinstance(raw, dict):
                raise ValueError(f"expected a table of channel -> s, got {raw!r}")
            for k, v in raw.items():
                f = float(v)
                if not (math.isfinite(f) and 0.0 <= f < 1.0):
                    raise ValueError(f"{k}: expected a finite number of s in [0, 1), got {v!r}")
                out[str(k)] = f
        return out

    @cached_property
    def channels(self) -> dict[str, Channel]:
        """Every sample channel, keyed "source/name" (for example "twin/p2v_bar")."""
        return self._channels(self.sample_topics)

    def signal(self, name: str, source: str = "daq") -> Channel:
        key = f"{source}/{name}"
        if key not in self.channels:
            raise RecordingError(f"{self.path}: no channel {key!r} "
                                 f"(has {', '.join(sorted(self.channels)) or 'none'})")
        return self.channels[key]

    def read_window(self, t0_s: float, t1_s: float, names: list[str] | None = None
                    ) -> dict[str, Channel]:
        """Channels between t0_s and t1_s (s since acquisition start, on the sample
        clock's ticks: each channel the same samples), decoding only the chunks that
        overlap the window."""
        return self._channels(self._window_topics(names), t0_s, t1_s)

    def _window_topics(self, names: list[str] | None) -> list[str]:
        """The sample topics of ``names`` (default: every one); a missing one is named."""
        topics = self.sample_topics if names is None else [f"/{n}" for n in names]
        missing = [t for t in topics if t not in self.topics]
        if missing:
            raise RecordingError(f"{self.path}: no channel(s) {', '.join(missing)}")
        return topics

    def read_window_with_can(self, t0_s: float, t1_s: float,
                             can_span: tuple[float, float] | None = None,
                             names: list[str] | None = None
                             ) -> tuple[dict[str, Channel], list[dict]]:
        """:meth:`read_window`, and the decoded CAN frames of ``can_span`` (s, inside the
        window; default: all of it) as :attr:`can_signals` gives them, in one pass: each
        chunk there decoded once, only the CAN blocks of ``can_span`` parsed."""
        c0, c1 = (t0_s, t1_s) if can_span is None else can_span
        rows: list = []
        chans = self._channels(self._window_topics(names), t0_s, t1_s, rows, (c0, c1))
        rows = [r for blk in rows for r in blk if c0 <= r["t_s"] <= c1]
        rows.sort(key=lambda d: d["t_s"])
        return chans, rows

    def _json_row(self, msg, topic: str, build=None):
        """One JSON message turned into a row by ``build`` (default: the object itself);
        a malformed payload raises RecordingError naming it."""
        with self._malformed(f"{topic} message at log time {msg.log_time}", "payload"):
            obj = json.loads(msg.data)
            if not isinstance(obj, dict):
                raise TypeError(f"expected a JSON object, got {type(obj).__name__}")
            return obj if build is None else build(obj)

    def _json_messages(self, topic: str, build=None) -> list:
        """Every message of a JSON topic, each a row (:meth:`_json_row`)."""
        if topic not in self.topics:
            return []
        return [self._json_row(msg, topic, build) for _s, _ch, msg in self._iter([topic])]

    @cached_property
    def events(self) -> list[Event]:
        return self._json_messages(sc.TOPIC_EVENTS, _event)

    @cached_property
    def can_frames(self) -> np.ndarray:
        """Every raw CAN frame, in time order (structured array, CAN_DTYPE; ``data``
        holds its bytes zero-padded to 64, the first ``dlc`` are the frame's: use
        :func:`frame_bytes`). Bytes, not a numpy string: a string field drops trailing
        zero bytes, which read a frame of zeros (0 bar) back as a frame of no data."""
        rows = [r for blk in self._json_messages(sc.TOPIC_CAN_FRAMES, _frames) for r in blk]
        arr = np.array(rows, dtype=CAN_DTYPE) if rows else np.zeros(0, dtype=CAN_DTYPE)
        return arr[np.argsort(arr["t_s"], kind="stable")]

    @cached_property
    def can_signals(self) -> list[dict]:
        """Decoded CAN frames, one dict each: t_s, message, signals."""
        out = [r for blk in self._json_messages(sc.TOPIC_CAN_SIGNALS, _signals) for r in blk]
        out.sort(key=lambda d: d["t_s"])
        return out

    @cached_property
    def attachments(self) -> list[Attachment]:
        try:
            return [Attachment(a.name, a.media_type, bytes(a.data))
                    for a in self._reader.iter_attachments()]
        except Exception as e:
            raise _wrap(self.path, "cannot read attachments", e) from None

    @cached_property
    def dbc(self) -> Attachment | None:
        """The CAN database the bench decoded this recording's frames with (None: no
        gateway, or a recording from before prvbench kept it), checked against the
        SHA-256 in metadata prvbench.can: the raw frames decode with it, not with
        whatever DBC the rig folder holds today."""
        meta = self.metadata.get(sc.CAN_METADATA, {})
        name = meta.get("dbc_attachment")
        found = [a for a in self.attachments if a.media_type == sc.DBC_MEDIA_TYPE
                 and (name is None or a.name == name)]
        if not found:
            if name:
                raise RecordingError(f"{self.path}: metadata {sc.CAN_METADATA} names the "
                                     f"DBC attachment {name!r}, which the file does not hold")
            return None
        want = meta.get("dbc_sha256")
        if want and hashlib.sha256(found[0].data).hexdigest() != want:
            raise RecordingError(f"{self.path}: attachment {found[0].name}: its SHA-256 is "
                                 f"not the {want} metadata {sc.CAN_METADATA} recorded")
        return found[0]

    @cached_property
    def can_database(self):
        """The attached DBC parsed by cantools (None without one)."""
        a = self.dbc
        if a is None:
            return None
        from recordings.dbc import parse_dbc

        try:
            return parse_dbc(a.data)
        except Exception as e:
            raise RecordingError(f"{self.path}: attachment {a.name}: not a readable DBC "
                                 f"({type(e).__name__}: {e})") from None

    @cached_property
    def can_units(self) -> dict[tuple[str, str], str]:
        """(message, signal) -> unit as the attached DBC states it ({} without one)."""
        db = self.can_database
        return {} if db is None else {(m.name, s.name): s.unit or ""
                                      for m in db.messages for s in m.signals}

    def redundant_readings(self, names: Iterable[str], frames: list[dict] | None = None
                           ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The CAN gateway's own readings of bench signals (``names``: ``p1_bar`` ...) as
        (t_s, values), from ``frames`` (decoded CAN frames, default: every one) by the
        channel map metadata prvbench.can recorded; {} for a recording without one (no
        gateway, or from before prvbench kept it)."""
        mapping = self.metadata.get(sc.CAN_METADATA, {}).get("map")
        if not isinstance(mapping, dict):
            return {}
        wanted: dict[str, list[tuple[str, str]]] = {}
        for name in names:
            ref = mapping.get(name)
            if isinstance(ref, str) and ref.count(".") == 1:
                msg, sig = ref.split(".")
                wanted.setdefault(msg, []).append((name, sig))
        rows: dict[str, list[tuple[float, float]]] = {}
        for d in self.can_signals if frames is None else frames:
            for name, sig in wanted.get(d["message"], ()):
                v = d["signals"].get(sig)
                if isinstance(v, int | float) and not isinstance(v, bool):
                    rows.setdefault(name, []).append((d["t_s"], float(v)))
        return {name: (np.array([t for t, _ in r]), np.array([v for _, v in r]))
                for name, r in rows.items()}

    @cached_property
    def loop_stats(self) -> list[dict]:
        return self._json_messages(sc.TOPIC_LOOP_STATS)

    def duration_s(self) -> float:
        ends = [c.t_s[-1] + 1.0 / c.rate_hz for c in self.channels.values() if len(c)]
        return max(ends) if ends else 0.0


def repeated_note(repeated: dict[str, int]) -> str:
    """What ``Recording.repeated_samples`` says, for `recordings check` and `info`."""
    return ("samples written more than once, the same values each time (read once; a copy "
            "or merge tool repeated them): " + ", ".join(f"{topic} {n}"
                                                         for topic, n in repeated.items()))


def frame_bytes(frame: np.void) -> bytes:
    """One row of :attr:`Recording.can_frames` as the bytes on the bus (``dlc`` of them)."""
    return bytes(frame["data"][: int(frame["dlc"])])


def _number(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{what} must be a finite number, got {v!r}")
    return float(v)


def _columns(b: dict, names: tuple[str, ...], optional: dict[str, Any]) -> dict[str, list]:
    """Parallel arrays of a block message, all of one length (optional ones filled)."""
    cols = {k: b[k] for k in names}
    n = len(cols[names[0]])
    for k, fill in optional.items():
        cols[k] = b.get(k, [fill] * n)
    for k, v in cols.items():
        if not isinstance(v, list) or len(v) != n:
            raise ValueError(f"{k!r} must be a list of {n} values like {names[0]!r}")
    return cols


def _event(e: dict) -> Event:
    if not isinstance(e["kind"], str):
        raise TypeError(f"kind must be a string, got {e['kind']!r}")
    idx = e.get("sample_index")
    if idx is not None and (isinstance(idx, bool) or not isinstance(idx, int)):
        raise TypeError(f"sample_index must be an integer, got {idx!r}")
    data = e.get("data", {})
    if not isinstance(data, dict):
        raise TypeError(f"data must be an object, got {data!r}")
    return Event(e["kind"], _number(e["t_s"], "t_s"), str(e.get("message", "")), idx, data)


def _frames(b: dict) -> list[tuple]:
    c = _columns(b, ("t_s", "arbitration_id", "dlc", "data", "direction"),
                 {"is_extended_id": False, "decoded": True, "interface_timestamp": None,
                  "error_frame": False})
    rows = []
    for i in range(len(c["t_s"])):
        data = bytes.fromhex(c["data"][i])
        if c["direction"][i] not in ("rx", "tx"):
            raise ValueError(f"direction must be rx or tx, got {c['direction'][i]!r}")
        if len(data) > 64 or int(c["dlc"][i]) != len(data):
            raise ValueError(f"frame {i}: dlc {c['dlc'][i]!r} does not match {len(data)} "
                             "data bytes")
        iface = c["interface_timestamp"][i]
        rows.append((_number(c["t_s"][i], "t_s"), int(c["arbitration_id"][i]),
                     bool(c["is_extended_id"][i]), len(data),
                     np.frombuffer(data.ljust(64, b"\0"), np.uint8), c["direction"][i] == "rx",
                     bool(c["decoded"][i]),
                     math.nan if iface is None else _number(iface, "interface_timestamp"),
                     bool(c["error_frame"][i])))
    return rows


def _signals(b: dict) -> list[dict]:
    c = _columns(b, ("t_s", "message", "signals"), {})
    out = []
    for t, m, s in zip(c["t_s"], c["message"], c["signals"], strict=True):
        if not isinstance(m, str) or not isinstance(s, dict):
            raise TypeError(f"message must be a string and signals an object, got {m!r}, "
                            f"{s!r}")
        out.append({"t_s": _number(t, "t_s"), "message": m, "signals": s})
    return out


def _maybe_json(v: str) -> Any:
    try:
        return json.loads(v)
    except ValueError:
        return v


def open(path: str | Path) -> Recording:
    """Open a prvbench recording; raises RecordingError with the file and the problem."""
    return Recording(path)
