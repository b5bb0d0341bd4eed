"""The run record (``run.json``) a run leaves in its folder, as the report and the
catalogue read it: what was planned, how the run ended, and which recording holds each
knock that ran. One reading for both, so a recording that cannot be read (cut off, a
failed CRC) is still known as the knock it was.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

RUN_RECORD = "run.json"
# A run writes its record at its start, after each case and at its end (bench.run); until
# its end the record's outcome is this, and it has no end and no verdict
RUNNING = "running"
NOT_ENDED = ("the run record says its run never ended (written at the run's start, it "
             "is rewritten at its end): the run is still going, or it was killed or lost "
             "power")


def run_record_at(sources: Iterable[str | Path] | str | Path) -> tuple[Path, dict] | None:
    """(its folder, the run record) of the first source folder that has a readable one."""
    return next(iter(read_run_records(sources).found), None)


def record_folders(sources: Iterable[str | Path] | str | Path) -> tuple[list[Path], list[Path]]:
    """(the folders a report was given: source folders and those of a run.json given
    itself, as a shell glob ``run/*`` gives it; the folders of recordings given as
    files), each once, in order. A run.json beside a recording given alone says how its
    run ended too (``report run/*.mcap`` of a run an interlock stopped after its last
    knock read PASS)."""
    items = [sources] if isinstance(sources, str | Path) else list(sources)
    given: dict[Path, Path] = {}          # resolved -> as given
    beside: dict[Path, Path] = {}
    for s in items:
        p = Path(s)
        if p.is_dir():
            folder, into = p, given
        elif p.name == RUN_RECORD:
            folder, into = p.parent, given
        else:
            folder, into = p.parent, beside
        into.setdefault(resolved(folder), folder)
    return list(given.values()), [f for r, f in beside.items() if r not in given]


class RunRecords(NamedTuple):
    """The run records of some folders, each read once."""
    # (its folder, the record) of every folder with a readable one, in order: a report
    # of two runs' folders is held to how each run ended and what each planned and
    # recorded, never to the first one's alone
    found: list[tuple[Path, dict]]
    # (its path, why) of every record that is there but is not one, or says its run has
    # not ended (NOT_ENDED). A run writes its run.json whole at its start and again at its
    # end (bench.run), so a record that does not read, or says no end, was damaged since
    # or is of a run that never ended (killed after its last knock, say): how that run
    # ended (a trip after its last knock, a stop never seen safe) is not known, and what
    # reads it must say so, never take the recordings alone for the whole run
    damaged: list[tuple[Path, str]]


def read_run_records(sources: Iterable[str | Path] | str | Path) -> RunRecords:
    """The run records of the source folders that hold one, each file read once (a
    damaged one that still parses is among both: read without its bad field)."""
    found, damaged = [], []
    for folder, record, why in _records(sources):
        if record is not None:
            found.append((folder, record))
        if why is not None:
            damaged.append((folder / RUN_RECORD, why))
    return RunRecords(found, damaged)


def run_end_of(record: dict):
    """How a record's run ended, as analysis.verdict judges it (None: complete or not
    said)."""
    from analysis.verdict import run_end

    end = record.get("end")
    if not isinstance(end, dict):
        return None
    return run_end(str(end.get("status", "")), str(end.get("cause", "")))


def _records(sources) -> list[tuple[Path, dict | None, str | None]]:
    """(folder, its record or None, why it is not one or None) for each source folder
    holding a run record."""
    items = [sources] if isinstance(sources, str | Path) else list(sources)
    out = []
    for s in items:
        p = Path(s) / RUN_RECORD
        if Path(s).is_dir() and p.is_file():
            record, why = _read(p)
            out.append((Path(s), record, why))
    return out


def _read(p: Path) -> tuple[dict | None, str | None]:
    """The record in ``p`` (None and why if it is not one). One that parses but says no
    end is still read (its knocks and plan are the run's), and said to be damaged."""
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        return None, f"the run record cannot be read ({e.strerror})"
    except UnicodeDecodeError as e:
        return None, f"the run record is not text (byte {e.start})"
    except ValueError as e:
        return None, f"the run record is not valid JSON ({e})"
    if not isinstance(data, dict):
        return None, f"the run record is not a JSON object (a {type(data).__name__})"
    end = data.get("end")
    if end is None and data.get("outcome") == RUNNING:
        return data, NOT_ENDED
    if not isinstance(end, dict) or not isinstance(end.get("status"), str):
        return data, "the run record says no end (no end.status)"
    for field, ok, what in FIELDS:
        if field in data and not ok(data[field]):
            bad = {k: v for k, v in data.items() if k != field}    # read without it
            return bad, f"the run record's {field} is not {what}"
    return data, None


def _count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _knock(k) -> bool:
    return isinstance(k, dict) and isinstance(k.get("case_id"), str) and \
        _count(k.get("repetition")) and isinstance(k.get("recording"), str | None)


# what the report and the catalogue read of a record, and what each must be (as
# bench.run writes it): a field that is not is damage, never a traceback or a guess
FIELDS = (
    ("run_uid", lambda v: isinstance(v, str), "a text"),
    ("planned", lambda v: isinstance(v, dict) and all(_count(n) for n in v.values()),
     "a count of knocks per case"),
    ("knocks", lambda v: isinstance(v, list) and all(_knock(k) for k in v),
     "a list of knocks (each a case_id, repetition and recording)"),
    ("tolerances", lambda v: isinstance(v, dict) and all(_number(x) for x in v.values()),
     "a number per feature"),
    ("verdict", lambda v: isinstance(v, dict), "a verdict"),
    ("valve", lambda v: isinstance(v, dict), "a valve (serial, type)"),
)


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


__all__ = ["NOT_ENDED", "RUNNING", "RUN_RECORD", "RunRecords", "listed_knocks",
           "read_run_records", "record_folders", "resolved", "run_end_of", "run_record_at"]
