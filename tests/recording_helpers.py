"""Helpers for recording tests: a known synthetic recording; a real one re-written with
one thing changed."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

import recordings
from analysis.conditions import CONDITIONS_METADATA
from recordings import Recorder

RATE = 10_000.0
N = 30_000  # 3 s
BLOCK = 500


def signal(name: str, n: int = N) -> np.ndarray:
    t = np.arange(n) / RATE
    base = {"p1_bar": 80.0, "p2v_bar": 20.0, "x_mm": -0.75, "x_rv_mm": 0.45}[name]
    return (base + np.sin(2 * np.pi * 7 * t) * (1 + len(name))).astype(np.float32)


def write_synthetic(path: Path, flush_every_s: float = 0.25,
                    sample_codec: str = "float32") -> Path:
    with Recorder(path, flush_every_s=flush_every_s, sample_codec=sample_codec) as rec:
        rec.metadata("prvbench.run", {"case": {"volume_cm3": 105}, "operator": "test"})
        hs = {}
        for name, unit in (("p1_bar", "bar"), ("p2v_bar", "bar"), ("x_mm", "mm"),
                           ("x_rv_mm", "mm")):
            hs[name] = rec.add_channel(name, unit, RATE, "daq")
        tw = rec.add_channel("p2v_bar", "bar", RATE, "twin")
        for s in range(0, N, BLOCK):
            for name, h in hs.items():
                rec.write_block(h, s, signal(name)[s:s + BLOCK])
            rec.write_block(tw, s, signal("p2v_bar")[s:s + BLOCK] + 0.5)
            rec.can_frame(s / RATE, 0x180, bytes([s % 256, 1, 2, 3, 4, 5, 6, 7]), "rx")
        rec.can_frame(1.0, 0x7FF, b"\xde\xad", "rx", decoded=False)
        rec.can_signals(1.0, "GW_Pressures", {"p1": 80.0, "p2v": 20.0})
        rec.event("knock_fired", 1.5, "knock", sample_index=15_000)
        rec.event("interlock_trip", 2.5, "p2V over-pressure", cause="p2v_bar", value=99.0)
        rec.loop_stats(2.0, chunk_period_s=0.01, proc_p99_s=0.001, dropped_samples=0)
    return path


def rewrite(src: Path, dst: Path, *, run_metadata: dict | None = None,
            end_metadata: dict | None = None, keep: Callable | None = None,
            values: Callable | None = None, without: tuple[str, ...] = (),
            conditions: dict | None = None, also: Callable | None = None) -> Path:
    """``src`` written again through the Recorder, every channel, event and metadata as
    recorded but: ``run_metadata`` (prvbench.run) and ``end_metadata`` (prvbench.end) if
    given; ``keep(key, channel)``: a mask of the samples kept ('twin/p2v_bar', ...);
    ``values(key, channel)``: the samples written; ``without``: channels ('daq/x_mm',
    ...) not written at all; ``also(recorder, handles, channels)`` writes more (handles
    and channels by key) before the end record. Gaps (a twin channel's, between knocks)
    stay gaps."""
    with recordings.open(src) as rec:
        md = rec.metadata
        chans = rec.read_window(-1e9, 1e9)
        events = rec.events
    with Recorder(dst) as out:
        out.metadata("prvbench.run", run_metadata or md["prvbench.run"])
        out.metadata("prvbench.twin_parameters", md["prvbench.twin_parameters"])
        if conditions is not None or CONDITIONS_METADATA in md:   # the oil at the knock
            out.metadata(CONDITIONS_METADATA, conditions or md[CONDITIONS_METADATA])
        handles = {}
        for key, ch in chans.items():
            if key in without:
                continue
            h = handles[key] = out.add_channel(ch.name, ch.unit, ch.rate_hz, ch.source)
            v = values(key, ch) if values is not None else ch.values
            idx = ch.index
            if keep is not None:
                mask = keep(key, ch)
                v, idx = v[mask], idx[mask]
            for run in np.split(np.arange(len(v)), np.flatnonzero(np.diff(idx) != 1) + 1):
                if len(run):
                    out.write_block(h, int(idx[run[0]]), v[run])
        for e in events:
            out.event(e.kind, e.t_s, e.message, e.sample_index, **e.data)
        if also is not None:
            also(out, handles, chans)
        out.metadata("prvbench.end", end_metadata or md["prvbench.end"])
    return dst


def record_spans(path: Path) -> list[tuple[object, int, int]]:
    """Every top-level MCAP record of ``path`` with its (start, end) byte offsets."""
    from mcap.stream_reader import StreamReader

    spans = []
    with Path(path).open("rb") as fh:
        start = fh.tell()
        for r in StreamReader(fh, emit_chunks=True).records:
            spans.append((r, start, fh.tell()))
            start = fh.tell()
    return spans


def end_record_is_last(path: Path) -> bool:
    """The end record (metadata prvbench.end) follows every chunk and message: a file
    cut anywhere before it has none, and reads INCOMPLETE."""
    from mcap.records import Chunk, Message, Metadata

    spans = record_spans(path)
    end_at = next(s for r, s, _ in spans if isinstance(r, Metadata) and r.name == "prvbench.end")
    return end_at >= max(e for r, _, e in spans if isinstance(r, Chunk | Message))
