"""Replay recordings in Rerun: an .rrd file written with ``send_columns`` (one call per
signal, never per sample), on acquisition time and on knock-relative time, named after its
plan, case, repetition and valve, with the bench's blueprint (``rerun_style``).

A run's .rrd holds each knock's capture window (the full recording stays one
``prvbench replay`` away) and an overlay recording that sets the knocks and cases side by
side like the report's figures; it is written part by part, never holding the run."""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr

from recordings import rerun_style as style
from recordings.envelope import envelope
from recordings.errors import RecordingError
from recordings.reader import Channel, Event, Recording
from recordings.schemas import RUN_METADATA

TIMELINE, KNOCK_TIMELINE = style.TIMELINE, style.KNOCK_TIMELINE
WARN_KINDS = frozenset({"interlock_trip", "abort", "fault", "fault_injected", "warning",
                        "sensor_fault", "overflow", "can_path"})


def knock_time_s(recording: Recording) -> float | None:
    """The detected knock (s since acquisition start): the knock line's edge as the bench
    saw it; for a simulation, the modelled knock; None for a recording without one."""
    events = recording.events
    for e in events:
        if e.kind == "knock_detected" and "t_knock_s" in e.data:
            return float(e.data["t_knock_s"])
    if recording.metadata.get(RUN_METADATA, {}).get("kind") == "simulation":
        for e in events:
            if e.kind == "knock_fired":
                return float(e.t_s)
    return None


def recording_name(recording: Recording) -> str:
    """'fig4 V105_q10 r1 valve R900-0001 (sim)': what the viewer lists the recording as;
    the backend in brackets, so a simulated or replayed knock is never read as a bench's."""
    run = recording.metadata.get(RUN_METADATA, {})
    parts = [str(run.get("plan") or ""), str(run.get("case_id") or run.get("case_label")
                                             or "")]
    if run.get("repetition") is not None:
        parts.append(f"r{run['repetition']}")
    serial = (run.get("valve") or {}).get("serial")
    if serial:
        parts.append(f"valve {serial}")
    if run.get("backend"):
        parts.append(f"({run['backend']})")
    name = " ".join(p for p in parts if p)
    return name or recording.path.stem


def residuals(channels: dict[str, Channel]) -> dict[str, Channel]:
    """measured - twin on the samples both have (same rate and index), per signal, the
    twin taken at the moment each measured sample was (its conversion offset in the scan:
    linear to the twin's next sample, where it has one)."""
    out = {}
    for key, meas in channels.items():
        src, name = key.split("/", 1)
        twin = channels.get(f"twin/{name}")
        if src != "daq" or twin is None or twin.rate_hz != meas.rate_hz:
            continue
        common, im, it = np.intersect1d(meas.index, twin.index, return_indices=True)
        tv = twin.values[it].astype(np.float64)
        frac = meas.offset_s * meas.rate_hz
        if frac and common.size:
            nxt = np.minimum(it + 1, len(twin.values) - 1)
            whole = twin.index[nxt] == common + 1        # the twin's next sample exists
            common, im, tv = common[whole], im[whole], (tv + frac * (
                twin.values[nxt].astype(np.float64) - tv))[whole]
        if common.size:
            out[f"residual/{name}"] = Channel(name, "residual", meas.unit, meas.rate_hz,
                                              meas.values[im] - tv, common,
                                              offset_s=meas.offset_s)
    return out


# The run's .rrd: each capture window as a min/max envelope of 600 bins per second (1.7 ms
# bins; peaks and dips exact); every sample of a knock is one `prvbench replay` away.
# Rerun stores ~20 bytes per row (row id, two time columns, the value): at full rate a
# window costs 5.5x its MCAP, at this rate ~0.9x.
RUN_RRD_POINTS_PER_S = 1200.0


def time_columns(t_s: np.ndarray, t_knock_s: float | None) -> list[rr.TimeColumn]:
    """Acquisition time and, when there is a knock, time from the knock."""
    cols = [rr.TimeColumn(TIMELINE, duration=t_s)]
    if t_knock_s is not None:
        cols.append(rr.TimeColumn(KNOCK_TIMELINE, duration=t_s - t_knock_s))
    return cols


def send_scalars(rec: rr.RecordingStream, path: str, t_s: np.ndarray, values: np.ndarray,
                 t_knock_s: float | None = None) -> None:
    """One signal as one columnar send (never per sample)."""
    rec.send_columns(path, indexes=time_columns(np.asarray(t_s, np.float64), t_knock_s),
                     columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))


def send_knock_relative(rec: rr.RecordingStream, path: str, t_rel_s: np.ndarray,
                        values: np.ndarray) -> None:
    """A series already in seconds from its knock (the overlay): on t_knock only."""
    rec.send_columns(path, indexes=[rr.TimeColumn(KNOCK_TIMELINE,
                                                  duration=np.asarray(t_rel_s, np.float64))],
                     columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))


def event_text(e: Event) -> str:
    return f"{e.kind}: {e.message}" if e.message else e.kind


def event_level(kind: str) -> str:
    return "WARN" if kind in WARN_KINDS else "INFO"


def send_events(rec: rr.RecordingStream, t_s, text, level=None,
                t_knock_s: float | None = None) -> None:
    """Events as a text log, and as markers on the time axis (y = 0) of the p2V view."""
    t = np.asarray(t_s, np.float64)
    rec.send_columns("/events", indexes=time_columns(t, t_knock_s),
                     columns=rr.TextLog.columns(text=text, level=level))
    send_scalars(rec, "/markers/events", t, np.zeros(len(t)), t_knock_s)


def log_styles(rec: rr.RecordingStream, keys: Iterable[str]) -> None:
    """Each series' name with its unit and its colour, once (static)."""
    for key in keys:
        src, name = key.split("/", 1)
        rec.log(f"/{key}", style.series_style(name, src), static=True)
    rec.log("/markers/events", style.event_style(), static=True)
    rec.log("/markers/knock", style.knock_style(), static=True)


def y_ranges(channels: dict[str, Channel], t_knock_s: float | None = None,
             window: tuple[float, float] = style.CAPTURE_S) -> dict[str, tuple[float, float]]:
    """The y range of each view that sets one (``style.Y_RANGES``), from the measured and
    twin samples it draws in the capture window around ``t_knock_s`` (the whole
    recording without a knock)."""
    out = {}
    for title, paths in style.KNOCK_VIEWS:
        rule = style.Y_RANGES.get(title)
        if rule is None:
            continue
        vals = []
        for p in paths:
            c = channels.get(p.lstrip("/"))
            if not p.startswith(("/daq/", "/twin/")) or c is None or not len(c):
                continue
            v = c.values
            if t_knock_s is not None:
                t = c.t_s - t_knock_s
                v = v[(t >= window[0]) & (t <= window[1])]
            v = v[np.isfinite(v)]
            if v.size:
                vals.append(v)
        if vals:
            out[title] = rule(min(float(v.min()) for v in vals),
                              max(float(v.max()) for v in vals))
    return out


def extra_views(keys: Iterable[str]) -> dict[str, list[str]]:
    """Signals the standard views do not show (a simulation's p2, p3, flows), by unit."""
    shown = {p for _, paths in style.KNOCK_VIEWS for p in paths}
    by_unit: dict[str, list[str]] = {}
    for key in keys:
        if f"/{key}" not in shown and not key.startswith("residual/"):
            unit = key.rsplit("_", 1)[-1] if "_" in key else ""
            by_unit.setdefault(unit, []).append(f"/{key}")
    return {f"other signals [{style.unit_label(u)}]": paths for u, paths in by_unit.items()}


@dataclass
class KnockReplay:
    """What one recording contributes to the viewer, read once."""
    name: str
    t_knock_s: float | None
    channels: dict[str, Channel]
    events: list[Event]
    run: dict = field(default_factory=dict)
    # the gateway's redundant readings of DAQ signals: signal -> (t_s, values)
    can: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


def read_replay(recording: Recording, window: tuple[float, float] | None = None
                ) -> KnockReplay:
    """The recording's channels (only ``window`` around the knock, s from it, if given:
    only the chunks that overlap it are decoded) and events."""
    t_knock = knock_time_s(recording)
    span = None
    if window is not None and t_knock is not None:
        span = (t_knock + window[0], t_knock + window[1])
        # the CAN frames from the same pass over the window's chunks, not the whole file
        chans, can_rows = recording.read_window_with_can(*span)
        chans = dict(chans)
    else:
        chans, can_rows = dict(recording.channels), None
    if not chans:
        raise RecordingError(f"{recording.path}: no sample channels to replay")
    if not any(k.startswith("residual/") for k in chans):
        chans.update(residuals(chans))
    events = recording.events
    can = recording.redundant_readings([k.split("/", 1)[1] for k in chans
                                        if k.startswith("daq/")], can_rows)
    if span is not None:      # the channels are the window's already (cut on its ticks)
        events = [e for e in events if span[0] <= e.t_s <= span[1]]
    return KnockReplay(recording_name(recording), t_knock, chans, events,
                       recording.metadata.get(RUN_METADATA, {}), can)


def log_replay(rec: rr.RecordingStream, kr: KnockReplay,
               points_per_s: float | None = None) -> None:
    """Every channel (at full rate, or as an envelope of ``points_per_s``), the events and
    the knock mark into ``rec``."""
    rec.send_recording_name(kr.name)
    for key, ch in kr.channels.items():
        if len(ch):
            t, v = ch.t_s, ch.values
            if points_per_s:
                t, v = envelope(t, v, points_per_s)
            send_scalars(rec, f"/{key}", t, v, kr.t_knock_s)
    for name, (t, v) in kr.can.items():
        send_scalars(rec, f"{style.CAN_ROOT}/{name}", t, v, kr.t_knock_s)
    log_styles(rec, [*kr.channels, *(f"can/{name}" for name in kr.can)])
    if kr.events:
        send_events(rec, [e.t_s for e in kr.events], [event_text(e) for e in kr.events],
                    [event_level(e.kind) for e in kr.events], kr.t_knock_s)
    line = kr.channels.get("daq/knock_line_v")
    if kr.t_knock_s is not None:
        y = (float(np.interp(kr.t_knock_s, line.t_s, line.values))
             if line is not None and len(line) else 0.0)
        send_scalars(rec, "/markers/knock", [kr.t_knock_s], [y], kr.t_knock_s)


def blueprint_inputs(kr: KnockReplay) -> dict:
    """What the knock blueprint needs from a recording (plain data: a worker sends it)."""
    present = ({f"/{k}" for k in kr.channels} | {f"{style.CAN_ROOT}/{n}" for n in kr.can}
               | {"/markers/knock"})
    if kr.events:
        present |= {"/events", "/markers/events"}
    return {"present": sorted(present), "knock": kr.t_knock_s is not None,
            "y_ranges": y_ranges(kr.channels, kr.t_knock_s), "extra": extra_views(kr.channels)}


def knock_blueprint_from(inputs: dict):
    return style.knock_blueprint(set(inputs["present"]), knock=inputs["knock"],
                                 y_ranges={k: tuple(v) for k, v in inputs["y_ranges"].items()},
                                 extra=inputs["extra"])


def blueprint_for(kr: KnockReplay):
    return knock_blueprint_from(blueprint_inputs(kr))


def write_replay(kr: KnockReplay, out: Path, recording_id: str,
                 points_per_s: float | None = None, blueprint: bool = True) -> Path:
    """``blueprint``: a default blueprint in the file (the viewer keeps one per
    application, so a run's knocks need it once)."""
    rec = rr.RecordingStream(style.APP, recording_id=recording_id)
    rec.save(out, default_blueprint=blueprint_for(kr) if blueprint else None)
    log_replay(rec, kr, points_per_s)
    rec.flush()
    rec.disconnect()
    return out


def to_rrd(recording: Recording, out: str | Path,
           window: tuple[float, float] | None = None) -> Path:
    """Convert ``recording`` (or its ``window`` around the knock, s) to an .rrd file."""
    kr = read_replay(recording, window)
    return write_replay(kr, Path(out), recording_id=str(recording.path.stem))


# -- the run's .rrd --------------------------------------------------------------------

@dataclass(frozen=True)
class OverlayFigure:
    """A cross-case comparison (Fig.4's volumes, Fig.6's flows): entity root, title and
    the cases it sets side by side, each with its label."""
    root: str
    title: str
    labels: dict[str, str]


def case_colour(case: str, cases: list[str]):
    """A case's colour: by its place in the plan (the same in every part)."""
    k = cases.index(case) if case in cases else len(cases)
    return style.CASE_COLOURS[k % len(style.CASE_COLOURS)]


def overlay_stream(out: Path, run_name: str) -> rr.RecordingStream:
    """One part of the overlay recording: every part has the same recording id, so
    `rerun rrd merge` makes them one recording."""
    rec = rr.RecordingStream(style.OVERLAY_APP, recording_id=f"{run_name}-overlay")
    rec.save(out)
    return rec


def _style(rec: rr.RecordingStream, path: str, name: str, colour, width: float) -> None:
    rec.log(path, rr.SeriesLines(names=name, colors=[colour], widths=[width],
                                 aggregation_policy=style.AGGREGATION), static=True)


class OverlayPart:
    """What a batch of knocks adds to the overlay: each repetition's p2V (and each case's
    first twin) on t_knock, and running sums of p2V per case on one time grid for the
    figures' means (nothing per knock is kept)."""

    def __init__(self, out: Path, run_name: str, cases: list[str], twin_done: set[str],
                 window: tuple[float, float]):
        self.rec = overlay_stream(out, run_name)
        self.cases, self.twin_done, self.window = list(cases), set(twin_done), window
        self.sums: dict[str, dict] = {}

    def add(self, kr: KnockReplay) -> None:
        case = str(kr.run.get("case_id") or kr.name)
        meas = kr.channels.get("daq/p2v_bar")
        twin = kr.channels.get("twin/p2v_bar")
        if kr.t_knock_s is None:
            return
        colour = case_colour(case, self.cases)
        if case not in self.twin_done and twin is not None and len(twin):
            path = f"/fig4/{case}/twin/p2v_bar"
            send_knock_relative(self.rec, path, *envelope(twin.t_s - kr.t_knock_s, twin.values,
                                                   RUN_RRD_POINTS_PER_S))
            _style(self.rec, path, f"{case} twin [bar]", style.lighter(colour), 2.5)
            self.twin_done.add(case)
        if meas is None or not len(meas):
            return
        acc = self.sums.setdefault(case, {"rate_hz": meas.rate_hz, "reps": 0})
        rep = kr.run.get("repetition") or acc["reps"] + 1
        path = f"/fig4/{case}/r{rep}/p2v_bar"
        t = meas.t_s - kr.t_knock_s
        send_knock_relative(self.rec, path, *envelope(t, meas.values, RUN_RRD_POINTS_PER_S))
        _style(self.rec, path, f"{case} r{rep} measured [bar]", colour, 1.5)
        grid = mean_grid(self.window, meas.rate_hz)
        v = np.interp(grid, t, meas.values, left=np.nan, right=np.nan)
        ok = np.isfinite(v)
        s = acc.setdefault("sum", np.zeros(len(grid)))
        n = acc.setdefault("n", np.zeros(len(grid)))
        s[ok] += v[ok]
        n[ok] += 1
        acc["reps"] += 1

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def mean_grid(window: tuple[float, float], rate_hz: float) -> np.ndarray:
    """The figures' common time grid (s from the knock) at the sample rate."""
    return np.arange(math.ceil(window[0] * rate_hz), math.floor(window[1] * rate_hz) + 1
                     ) / rate_hz


def finish_overlay(out: Path, run_name: str, figures: list[OverlayFigure],
                   cases: list[str], sums: dict[str, dict], window: tuple[float, float]
                   ) -> list[str]:
    """The overlay's last part: each figure's case means, its name and blueprint."""
    rec = overlay_stream(out, run_name)
    rec.send_recording_name(f"{run_name}: Fig.4 / Fig.6 overlay (p2V by case)")
    written = []
    for fig in figures:
        have = [c for c in fig.labels if c in sums]
        if len(have) < 2:
            continue
        for c in have:
            acc = sums[c]
            grid = mean_grid(window, acc["rate_hz"])
            with np.errstate(invalid="ignore", divide="ignore"):
                mean = np.where(acc["n"] > 0, acc["sum"] / np.maximum(acc["n"], 1), np.nan)
            ok = np.isfinite(mean)
            path = f"/{fig.root}/{c}/p2v_bar"
            send_knock_relative(rec, path, *envelope(grid[ok], mean[ok], RUN_RRD_POINTS_PER_S))
            _style(rec, path, f"{fig.labels[c]} (mean of {acc['reps']}) [bar]",
                   case_colour(c, cases), 2.0)
        written.append(fig)
    rec.send_blueprint(style.overlay_blueprint([c for c in cases if c in sums],
                                               {f.root: f.title for f in written}),
                       make_active=True, make_default=True)
    rec.flush()
    rec.disconnect()
    return [f.root for f in written]


PARTS_PER_WORKER = 50    # rerun-sdk keeps ~0.45 MB per RecordingStream until its process
                         # ends: the parts are written by a worker process this often


def write_parts(job: dict) -> dict:
    """A worker's batch (``python -m recordings.rrd_parts``): each recording's part, the
    batch's overlay part, the sums, the first recording's blueprint inputs."""
    tmp, window = Path(job["tmp"]), tuple(job["window"])
    overlay_part = tmp / f"overlay_{job['first']:05d}.rrd"
    overlay = OverlayPart(overlay_part, job["run_name"], job["cases"],
                          set(job["twin_done"]), window)
    out = {"parts": [], "errors": {}, "blueprint": None, "sums": {},
           "overlay": str(overlay_part)}
    for i, p in enumerate(map(Path, job["recordings"]), job["first"]):
        try:
            with Recording(p) as rec:
                kr = read_replay(rec, window)
                if job["per_knock"]:
                    to_rrd(rec, p.with_suffix(".rrd"))
        except RecordingError as e:
            out["errors"][str(p)] = str(e)
            continue
        part = tmp / f"{i:05d}.rrd"
        write_replay(kr, part, recording_id=p.stem, points_per_s=job["points_per_s"],
                     blueprint=False)
        out["parts"].append(str(part))
        overlay.add(kr)
        if out["blueprint"] is None:
            out["blueprint"] = blueprint_inputs(kr)
    overlay.close()
    out["twin_done"] = sorted(overlay.twin_done)
    out["sums"] = {c: {"rate_hz": a["rate_hz"], "reps": a["reps"],
                       "sum": a.get("sum", np.zeros(0)).tolist(),
                       "n": a.get("n", np.zeros(0)).tolist()}
                   for c, a in overlay.sums.items()}
    return out


class RunRrdWriter:
    """The run's .rrd: each knock's capture window as its own named recording (a min/max
    envelope of ``points_per_s``, None for every sample), the knocks' blueprint once, and
    the overlay recording (``cases``: the plan's order, for colours), merged by `rerun rrd
    merge` (.rrd files cannot be concatenated). Parts are written by worker processes
    (``python -m recordings.rrd_parts``, PARTS_PER_WORKER recordings each), so memory does
    not grow with the campaign; parts are deleted. ``per_knock``: also each recording's
    full .rrd beside it. Damaged recordings are skipped (analysis reports them).

    The constructor starts the first batch's worker, so the caller can do other work (the
    run's report) while it runs; :meth:`finish` collects it, writes the rest and merges.
    Use as a context manager: leaving it unfinished (an error, Ctrl-C) stops the worker
    and removes the parts."""

    def __init__(self, recordings: list[Path], out: Path, *, run_name: str = "run",
                 cases: list[str] = (), per_knock: bool = False,
                 window: tuple[float, float] = style.CAPTURE_S,
                 points_per_s: float | None = RUN_RRD_POINTS_PER_S):
        self.out = Path(out)
        self.recordings = [Path(p) for p in recordings]
        self.run_name, self.cases = run_name, list(cases)
        self.per_knock, self.window, self.points_per_s = per_knock, window, points_per_s
        self._tmp = tempfile.TemporaryDirectory(prefix=".rrd-parts-", dir=self.out.parent)
        self.tmp = Path(self._tmp.name)
        self._worker: tuple[subprocess.Popen, Path] | None = None
        if self.recordings:
            try:
                self._worker = self._start(0, [])
            except BaseException:          # a full disk: no parts folder left behind
                self._tmp.cleanup()
                raise

    def _start(self, b0: int, twin_done: list[str]) -> tuple[subprocess.Popen, Path]:
        """A worker for the batch from recording ``b0``: its job and result are files in
        the parts' folder (no pipe to fill while the caller is busy elsewhere)."""
        import json

        job = {"tmp": str(self.tmp), "window": list(self.window), "run_name": self.run_name,
               "cases": self.cases, "twin_done": twin_done, "first": b0,
               "recordings": [str(p) for p in self.recordings[b0:b0 + PARTS_PER_WORKER]],
               "per_knock": self.per_knock, "points_per_s": self.points_per_s}
        job_file, result = self.tmp / f"job_{b0:05d}.json", self.tmp / f"result_{b0:05d}.json"
        job_file.write_text(json.dumps(job))
        proc = subprocess.Popen([sys.executable, "-m", "recordings.rrd_parts", str(job_file),
                                 str(result)], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        return proc, result

    def _collect(self) -> dict:
        import json

        assert self._worker is not None
        proc, result = self._worker
        self._worker = None
        try:
            _, err = proc.communicate(timeout=3600)
        except subprocess.TimeoutExpired as e:
            proc.kill()
            proc.communicate()
            raise RecordingError(f"{self.out}: writing the .rrd parts took over an hour") from e
        if proc.returncode != 0:
            text = err.decode(errors="replace").strip()
            last = (text.splitlines() or [f"exit {proc.returncode}"])[-1]
            raise RecordingError(f"{self.out}: writing the .rrd parts failed: {last}")
        return json.loads(result.read_text())

    def finish(self, figures: list[OverlayFigure] = ()) -> Path | None:
        """Every batch's parts, the overlay of ``figures``, merged into ``out``; None if
        no recording could be read."""
        parts, overlays, blueprint = [], [], None
        sums: dict[str, dict] = {}
        cases = list(self.cases)
        b0 = 0
        while self._worker is not None:
            res = self._collect()
            b0 += PARTS_PER_WORKER
            if b0 < len(self.recordings):
                self._worker = self._start(b0, res["twin_done"])
            parts += map(Path, res["parts"])
            overlays.append(Path(res["overlay"]))
            for c, a in res["sums"].items():
                acc = sums.setdefault(c, {"rate_hz": a["rate_hz"], "reps": 0,
                                          "sum": np.zeros(len(a["sum"])),
                                          "n": np.zeros(len(a["n"]))})
                acc["reps"] += a["reps"]
                acc["sum"] += np.asarray(a["sum"])
                acc["n"] += np.asarray(a["n"])
                if c not in cases:
                    cases.append(c)
            if blueprint is None and res["blueprint"] is not None:
                blueprint = self.tmp / "knocks.rbl"
                knock_blueprint_from(res["blueprint"]).save(style.APP, blueprint)
        if not parts:
            return None
        final = self.tmp / "overlay_final.rrd"
        finish_overlay(final, self.run_name, list(figures), cases, sums, self.window)
        return merge_rrd([blueprint, *parts, *overlays, final], self.out)

    def close(self) -> None:
        """Stop a worker still running and remove the parts."""
        if self._worker is not None:
            proc, _ = self._worker
            self._worker = None
            proc.kill()
            proc.communicate()
        self._tmp.cleanup()

    def __enter__(self) -> RunRrdWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def merge_rrd(parts: list[Path], out: Path) -> Path:
    tmp_out = out.with_name(out.name + ".partial")
    with open(tmp_out, "wb") as fh:
        r = subprocess.run([rerun_cli(), "rrd", "merge", *map(str, parts)], stdout=fh,
                           stderr=subprocess.PIPE, timeout=1800)
    if r.returncode != 0:
        tmp_out.unlink(missing_ok=True)
        raise RecordingError(f"{out}: rerun rrd merge failed: "
                             f"{r.stderr.decode(errors='replace')[-2000:]}")
    os.replace(tmp_out, out)
    return out


# -- the viewer ------------------------------------------------------------------------

def rerun_cli() -> str:
    """The `rerun` viewer installed beside this Python (the venv's, even when the venv is
    not on PATH), else the one on PATH."""
    beside = Path(sys.executable).with_name("rerun")
    exe = str(beside) if beside.exists() else shutil.which("rerun")
    if not exe or not Path(exe).exists():
        raise RecordingError(f"the `rerun` viewer (from rerun-sdk) was found neither beside "
                             f"{sys.executable} nor on PATH: pip install rerun-sdk")
    return exe


def serve(rrd: str | Path, web_port: int = 9090, grpc_port: int = 9876) -> subprocess.Popen:
    """Serve the web viewer for ``rrd`` on 127.0.0.1 only (rerun binds all by default).

    The viewer runs in its own process group (the `rerun` script starts the binary as a
    child); stop it with :func:`stop_serving`, which ends the whole group."""
    return subprocess.Popen([rerun_cli(), "--serve-web", "--bind", "127.0.0.1",
                             "--port", str(grpc_port), "--web-viewer-port", str(web_port),
                             str(rrd)], start_new_session=True)


def viewer_link(web_port: int, grpc_port: int) -> str:
    """The web viewer's address with the data source in it: the bare address opens
    Rerun's welcome page, not the data."""
    from urllib.parse import quote

    url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    return f"http://127.0.0.1:{web_port}/?url={quote(url, safe='')}"


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _StopSignalError(Exception):
    pass


def serve_until_stopped(proc: subprocess.Popen) -> int | None:
    """Wait while the viewer serves; on SIGINT, SIGTERM or SIGHUP (or the viewer's own
    exit) stop its whole process group, so nothing is left listening. Returns the signal
    that stopped it, if any."""
    def stop(signum, _frame):
        raise _StopSignalError(signum)

    old = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
    try:
        proc.wait()
        return None
    except _StopSignalError as e:
        return int(e.args[0])
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        stop_serving(proc)


def stop_serving(proc: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """Terminate the viewer's process group, then kill it if it lingers."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=timeout_s)
    except ProcessLookupError:
        pass


__all__ = ["KnockReplay", "OverlayFigure", "OverlayPart", "RunRrdWriter", "knock_time_s",
           "merge_rrd", "read_replay", "recording_name", "rerun_cli", "residuals",
           "send_events", "send_scalars", "serve", "serve_until_stopped", "stop_serving",
           "to_rrd", "viewer_link"]
