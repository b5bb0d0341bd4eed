"""Read a written .rrd back with Rerun's own reader (rerun.chunk.RrdReader): its
recordings, their names, entity paths, timelines and values, and the blueprints' views."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader


@dataclass
class RrdRecording:
    application_id: str
    recording_id: str
    name: str = ""
    batches: dict[str, list] = field(default_factory=dict)   # entity path -> record batches

    def column(self, entity: str, name: str) -> np.ndarray:
        """One column over every chunk of ``entity`` (durations in s, scalars flat)."""
        out = []
        for rb in self.batches.get(entity, []):
            if name not in rb.schema.names:
                continue
            col = rb.column(name)
            if str(col.type).startswith("duration"):
                out.append(col.cast("int64").to_numpy() / 1e9)
            elif str(col.type).startswith("list"):
                out.append(np.asarray(col.flatten().to_numpy(zero_copy_only=False)))
            else:
                out.append(np.asarray(col.to_pylist(), dtype=object))
        return np.concatenate(out) if out else np.array([])

    def static(self, entity: str, component: str):
        for rb in self.batches.get(entity, []):
            if component in rb.schema.names:
                return rb.column(component).to_pylist()[-1]
        return None

    def timelines(self, entity: str) -> set[str]:
        return {n for rb in self.batches.get(entity, []) for n in rb.schema.names
                if rb.schema.field(n).metadata and
                rb.schema.field(n).metadata.get(b"rerun:kind") == b"index"}


@dataclass
class View:
    name: str
    kind: str
    contents: list[str]
    time_ranges: list[dict]
    y_range: list[float] | None
    legend_corner: int | None = None      # rrb.Corner2D's value; None: the viewer's


def _stores(path: Path, kind: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rd = RrdReader(path)
        entries = rd.recordings() if kind == "recording" else rd.blueprints()
        for e in entries:
            try:
                yield e, rd.store(store=e).stream()
            except RuntimeError:    # a stream saved without a footer (a viewer's --save)
                yield e, rd.stream(store=e).to_chunks()


def recordings_of(path: Path) -> list[RrdRecording]:
    out = []
    for e, chunks in _stores(path, "recording"):
        r = RrdRecording(e.application_id, e.recording_id)
        for c in chunks:
            rb = c.to_record_batch()
            r.batches.setdefault(str(c.entity_path), []).append(rb)
            if "RecordingInfo:name" in rb.schema.names:
                r.name = rb.column("RecordingInfo:name").to_pylist()[-1][0]
        out.append(r)
    return out


def views_of(path: Path) -> dict[str, dict]:
    """application id -> {"views": [View], "timeline": the time panel's timeline}."""
    out = {}
    for e, chunks in _stores(path, "blueprint"):
        parts: dict[str, dict] = {}
        timeline = None
        for c in chunks:
            p = str(c.entity_path)
            row = c.to_record_batch().to_pylist()[-1]
            if p == "/time_panel":
                timeline = (row.get("TimePanelBlueprint:timeline") or [None])[0]
            if not p.startswith("/view/"):
                continue
            vid = p.split("/")[2]
            parts.setdefault(vid, {}).update({k: v for k, v in row.items() if ":" in k})
        views = [View((d.get("ViewBlueprint:display_name") or [""])[0],
                      (d.get("ViewBlueprint:class_identifier") or [""])[0],
                      d.get("ViewContents:query") or [],
                      d.get("VisibleTimeRanges:ranges") or [],
                      (d.get("ScalarAxis:range") or [None])[0],
                      (d.get("PlotLegend:corner") or [None])[0])
                 for d in parts.values()]
        out[e.application_id] = {"views": views, "timeline": timeline}
    return out
