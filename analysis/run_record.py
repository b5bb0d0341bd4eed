"""The run record (``run.json``) a run leaves in its folder, as the report and the
catalogue read it: what was planned, how the run ended, and which recording holds each
knock that ran. One reading for both, so a recording that cannot be read (cut off, a
failed CRC) is still known as the knock it was.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

RUN_RECORD = "run.json"


def run_record_at(sources: Iterable[str | Path] | str | Path) -> tuple[Path, dict] | None:
    """(its folder, the run record) of the first source folder that has a readable one."""
    items = [sources] if isinstance(sources, str | Path) else list(sources)
    for s in items:
        p = Path(s) / RUN_RECORD
        if Path(s).is_dir() and p.is_file():
            try:
                data = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            if isinstance(data, dict):
                return Path(s), data
    return None


def listed_knocks(found: tuple[Path, dict] | None) -> dict[Path, tuple[str, int]]:
    """Each knock the record lists: the path its recording has in the record's folder
    (resolved) -> (case id, repetition). The record names files as the run wrote them
    (relative to where it ran); the folder is where they are now."""
    if found is None:
        return {}
    folder, record = found
    knocks = record.get("knocks")
    out: dict[Path, tuple[str, int]] = {}
    for k in knocks if isinstance(knocks, list) else []:
        if not isinstance(k, dict) or not k.get("recording") or not k.get("case_id"):
            continue
        try:
            rep = int(k.get("repetition", 0) or 0)
        except (TypeError, ValueError):
            continue
        out[resolved(folder / Path(str(k["recording"])).name)] = (str(k["case_id"]), rep)
    return out


def resolved(p: str | Path) -> Path:
    try:
        return Path(p).resolve()
    except OSError:
        return Path(p).absolute()


__all__ = ["RUN_RECORD", "listed_knocks", "resolved", "run_record_at"]
