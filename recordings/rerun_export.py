"""Replay a recording in Rerun: an .rrd file written with ``send_columns`` (one call per
signal, never per sample) and a blueprint with the bench's standard views."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from recordings.errors import RecordingError
from recordings.reader import Channel, Recording

TIMELINE = "time"  # s since acquisition start (sample clock)
PRESSURES = ("p1_bar", "p2v_bar")
DISPLACEMENTS = ("x_mm", "x_rv_mm")


def blueprint() -> rrb.Blueprint:
    """p1 and p2V measured vs twin; x and x_rv; residuals; the event log."""
    press = [f"/{src}/{n}" for n in PRESSURES for src in ("daq", "twin")] + ["/markers/**"]
    disp = [f"/{src}/{n}" for n in DISPLACEMENTS for src in ("daq", "twin")]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(name="Pressures p1, p2V (bar): measured vs twin",
                               origin="/", contents=press),
            rrb.TimeSeriesView(name="Spool displacements x, x_rv (mm)", origin="/",
                               contents=disp),
            rrb.Horizontal(
                rrb.TimeSeriesView(name="Residuals (measured - twin)", origin="/residual"),
                rrb.TextLogView(name="Events", origin="/events"),
            ),
            row_shares=[3, 2, 2],
        ),
        collapse_panels=True,
    )


def residuals(channels: dict[str, Channel]) -> dict[str, Channel]:
    """measured - twin on the samples both have (same rate and index), per signal."""
    out = {}
    for key, meas in channels.items():
        src, name = key.split("/", 1)
        twin = channels.get(f"twin/{name}")
        if src != "daq" or twin is None or twin.rate_hz != meas.rate_hz:
            continue
        common, im, it = np.intersect1d(meas.index, twin.index, return_indices=True)
        if common.size:
            out[f"residual/{name}"] = Channel(name, "residual", meas.unit, meas.rate_hz,
                                              meas.values[im] - twin.values[it], common)
    return out


def send_scalars(rec: rr.RecordingStream, path: str, t_s: np.ndarray, values: np.ndarray
                 ) -> None:
    """One signal as one columnar send on the sample-clock timeline (never per sample)."""
    rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=t_s)],
                     columns=rr.Scalars.columns(scalars=values))


def send_events(rec: rr.RecordingStream, t_s, text, level=None) -> None:
    """Events as a text log on the same timeline."""
    rec.send_columns("/events", indexes=[rr.TimeColumn(TIMELINE, duration=t_s)],
                     columns=rr.TextLog.columns(text=text, level=level))


def to_rrd(recording: Recording, out: str | Path) -> Path:
    """Convert ``recording`` to an .rrd file with the standard blueprint."""
    out = Path(out)
    chans = dict(recording.channels)
    if not chans:
        raise RecordingError(f"{recording.path}: no sample channels to replay")
    if not any(k.startswith("residual/") for k in chans):
        chans.update(residuals(chans))
    rec = rr.RecordingStream("prvbench", recording_id=str(recording.path.stem))
    rec.save(out, default_blueprint=blueprint())
    for key, ch in chans.items():
        if len(ch):
            send_scalars(rec, f"/{key}", ch.t_s, ch.values)
        unit = ch.unit
        rec.log(f"/{key}", rr.SeriesLines(names=f"{ch.source} {ch.name} [{unit}]"),
                static=True)
    ev = recording.events
    if ev:
        t = np.array([e.t_s for e in ev])
        text = [f"{e.kind}: {e.message}" if e.message else e.kind for e in ev]
        level = ["WARN" if e.kind in ("interlock_trip", "abort", "fault") else "INFO"
                 for e in ev]
        send_events(rec, t, text, level)
        ref = chans.get("daq/p2v_bar") or chans.get("twin/p2v_bar")
        if ref is not None and len(ref):
            y = np.interp(t, ref.t_s, ref.values)
            send_scalars(rec, "/markers/events", t, y)
            rec.log("/markers/events", rr.SeriesPoints(names="events", marker_sizes=6.0),
                    static=True)
    rec.flush()
    rec.disconnect()
    return out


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
