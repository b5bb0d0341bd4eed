"""What an engineer sees in Rerun, read back from the written .rrd with Rerun's reader:
knock-relative time, named recordings, the Fig.4 overlay, styles, the blueprints' views
and time ranges; the live view's sender; viewers stopped by signals; and a headless
Chromium screenshot of a replay (WebGL, software renderer)."""

from __future__ import annotations

import colorsys
import os
import signal
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

import recordings
from bench.plan import load_plan
from bench.run import run, write_run_rrd
from drivers.config import load_rig_config
from recordings import rerun_style as style
from recordings.rerun_export import (
    envelope,
    knock_time_s,
    recording_name,
    rerun_cli,
    serve,
    stop_serving,
    to_rrd,
    viewer_link,
)
from tests.browser_helpers import Chromium, chromium, png_pixels
from tests.cli_process import cli_process
from tests.net_helpers import free_port, listening
from tests.rrd_helpers import recordings_of, views_of

CASES = ("V105_q10", "V250_q10")


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    """Two cases of the default plan (two repetitions of the first), .rrd included."""
    plan = load_plan()
    by_id = {c.id: c for c in plan.cases}
    plan = replace(plan, cases=(replace(by_id[CASES[0]], repetitions=2),
                                replace(by_id[CASES[1]], repetitions=1)))
    out = tmp_path_factory.mktemp("rv") / "run"
    r = run(plan, load_rig_config("sim").with_sim(speed="max"), out, report=False,
            catalogue=False)
    assert r.outcome == "done" and r.rrd is not None
    return plan, r


def _hue(rgb) -> float:
    return colorsys.rgb_to_hsv(*(c / 255 for c in rgb[:3]))[0]


def _hue_gap(a, b) -> float:
    """Distance of two colours' hues on the hue circle (0 .. 0.5)."""
    d = abs(_hue(a) - _hue(b)) % 1.0
    return min(d, 1.0 - d)


def _rgb(packed: int) -> tuple[int, int, int]:
    return ((packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255)


def test_replay_is_on_knock_time_named_and_opens_on_the_capture_window(tmp_path, bench_run):
    _, r = bench_run
    mcap = r.recordings[0]
    rec = recordings.open(mcap)
    t_knock = knock_time_s(rec)
    detected = [e for e in rec.events if e.kind == "knock_detected"]
    assert t_knock == pytest.approx(detected[0].data["t_knock_s"])
    rrd = to_rrd(rec, tmp_path / "one.rrd")
    (back,) = recordings_of(rrd)
    run_md = rec.metadata["prvbench.run"]
    assert back.name == recording_name(rec)
    for part in (run_md["plan"], run_md["case_id"], f"r{run_md['repetition']}",
                 run_md["valve"]["serial"], "(sim)"):        # a simulated knock says so
        assert part in back.name
    # every signal on both timelines; t_knock = acquisition time - the detected knock
    for key in rec.channels:
        assert back.timelines(f"/{key}") == {style.TIMELINE, style.KNOCK_TIMELINE}, key
    t = back.column("/daq/p2v_bar", style.TIMELINE)
    tk = back.column("/daq/p2v_bar", style.KNOCK_TIMELINE)
    assert len(t) == len(rec.signal("p2v_bar"))
    assert np.max(np.abs((t - tk) - t_knock)) < 2e-9
    # the detected knock is marked on the knock line's view, at t_knock = 0
    assert back.column("/markers/knock", style.KNOCK_TIMELINE) == pytest.approx([0.0],
                                                                                 abs=1e-9)
    # events sit on the time axis (y = 0), not on a pressure curve
    assert np.all(back.column("/markers/events", "Scalars:scalars") == 0.0)
    texts = back.column("/events", "TextLog:text")
    assert any("knock_detected" in str(x) for x in texts)

    bp = views_of(rrd)[style.APP]
    assert bp["timeline"] == style.KNOCK_TIMELINE
    series = [v for v in bp["views"] if v.kind == "TimeSeries"]
    window_ns = {"start": -50_000_000, "end": 250_000_000}
    for v in series:          # every view on one time range: the capture window
        assert v.time_ranges == [{"timeline": style.KNOCK_TIMELINE, "range": window_ns}], v
    names = {v.name: v for v in series}
    bar_res = next(v for n, v in names.items() if n.startswith("residual") and "[bar]" in n)
    mm_res = next(v for n, v in names.items() if n.startswith("residual") and "[mm]" in n)
    assert set(bar_res.contents) == {"/residual/p1_bar", "/residual/p2v_bar"}
    assert set(mm_res.contents) == {"/residual/x_mm", "/residual/x_rv_mm"}
    knock_view = next(v for v in series if "/daq/knock_line_v" in v.contents)
    assert "/markers/knock" in knock_view.contents
    # the p1 and mm views show their signals over the capture window on a range whose
    # ends are grid lines the viewer labels (its own range labelled one tick: "0", "80")
    for first, names_ in (("/daq/x_mm", ("x_mm", "x_rv_mm")), ("/daq/p1_bar", ("p1_bar",))):
        view = next(v for v in series if first in v.contents)
        lo, hi = view.y_range
        x = np.concatenate([rec.signal(n).values[np.abs(rec.signal(n).t_s - t_knock - 0.1)
                                                 <= 0.15] for n in names_])
        slack = 0.021 * (x.max() - x.min())
        assert lo <= x.min() + slack and hi >= x.max() - slack, (first, lo, hi)
        assert labelled_ends(lo, hi) and hi - lo <= 30 * (x.max() - x.min()), (lo, hi)
    # the knock line's view: its marker inside the range, not on the edge; legends where
    # they hide none of the curves after the knock
    kv_lo, kv_hi = knock_view.y_range
    k = rec.signal("knock_line_v").values
    assert kv_lo < k.min() and kv_hi > k.max()
    corner = {v.name: v.legend_corner for v in series}
    assert corner[knock_view.name] == rr.blueprint.Corner2D.RightBottom.value
    for name in ("p2V [bar]: measured vs twin", "p1 [bar]: measured vs twin"):
        assert corner[name] == rr.blueprint.Corner2D.RightTop.value, name
    assert any(v.kind == "TextLog" for v in bp["views"])


def labelled_ends(lo: float, hi: float) -> bool:
    """Both ends on multiples of one power of ten, 1-10 of its steps apart."""
    for k in range(-6, 7):
        step = 10.0 ** k
        n = (hi - lo) / step
        if (1 <= round(n) <= 10 and abs(n - round(n)) < 1e-9
                and abs(lo / step - round(lo / step)) < 1e-6):
            return True
    return False


def test_readable_ranges_label_both_ends():
    for lo, hi in ((-0.82, 0.52), (79.6, 88.3), (-0.0024, 5.004), (20.0, 50.0),
                   (0.0012, 0.0031), (-3e-4, 2e-4), (5.0, 5.0), (0.0, 0.0), (-88.0, -80.5)):
        a, b = style.readable_range(lo, hi)
        assert a < b and labelled_ends(a, b), (lo, hi, a, b)
        slack = 0.021 * (hi - lo)
        assert a <= lo + slack and b >= hi - slack, (lo, hi, a, b)


def test_measured_and_twin_share_a_hue_events_have_their_own(tmp_path, bench_run):
    _, r = bench_run
    (back,) = recordings_of(to_rrd(recordings.open(r.recordings[0]), tmp_path / "s.rrd"))
    colours = {}
    for src in ("daq", "twin", "residual"):
        for name, st in style.SIGNALS.items():
            path = f"/{src}/{name}"
            if path not in back.batches:
                continue
            names = back.static(path, "SeriesLines:names")
            label = {"daq": "measured"}.get(src, src)
            assert names == [f"{st.label} {label} [{st.unit}]"], path
            colours[path] = _rgb(back.static(path, "SeriesLines:colors")[0])
            # zoomed out, the viewer keeps each pixel's min and max: spikes keep height
            assert back.static(path, "SeriesLines:aggregation_policy") == [
                rr.components.AggregationPolicy.MinMax.value], path
    for name in ("p1_bar", "p2v_bar", "x_mm", "x_rv_mm"):
        m, t = colours[f"/daq/{name}"], colours[f"/twin/{name}"]
        assert m != t and _hue_gap(m, t) < 0.01, (name, m, t)
    event = _rgb(back.static("/markers/events", "SeriesPoints:colors")[0])
    assert min(_hue_gap(event, c) for p, c in colours.items()
               if not p.startswith("/residual") and "knock_line" not in p) > 0.04
    # the two pressure residuals (one view) do not look alike
    a, b = colours["/residual/p1_bar"], colours["/residual/p2v_bar"]
    assert _hue_gap(a, b) > 0.2


def test_run_rrd_holds_capture_windows_and_the_fig4_overlay(bench_run):
    plan, r = bench_run
    v = subprocess.run([rerun_cli(), "rrd", "verify", str(r.rrd)], capture_output=True,
                       text=True, timeout=120)
    assert v.returncode == 0, v.stderr
    back = recordings_of(r.rrd)
    knocks = [b for b in back if b.application_id == style.APP]
    (overlay,) = [b for b in back if b.application_id == style.OVERLAY_APP]
    assert sorted(k.name for k in knocks) == sorted(
        recording_name(recordings.open(p)) for p in r.recordings)
    assert len({k.name for k in knocks}) == len(r.recordings) == 3
    for k in knocks:
        mcap = recordings.open(next(p for p in r.recordings if p.stem == k.recording_id))
        tk = k.column("/daq/p2v_bar", style.KNOCK_TIMELINE)
        w = plan.windows
        assert tk.min() >= -w.pre_trigger_s - 1e-6 and tk.max() <= w.post_trigger_s + 1e-6
        assert tk.min() < -0.9 * w.pre_trigger_s and tk.max() > 0.9 * w.post_trigger_s
        # the min/max envelope keeps the peak exactly
        assert k.column("/daq/p2v_bar", "Scalars:scalars").max() == pytest.approx(
            float(mcap.signal("p2v_bar").values.max()), abs=1e-4)
    paths = set(overlay.batches)
    for rep in (1, 2):
        assert f"/fig4/{CASES[0]}/r{rep}/p2v_bar" in paths
    assert f"/fig4/{CASES[1]}/r1/p2v_bar" in paths
    for c in CASES:
        assert f"/fig4/{c}/twin/p2v_bar" in paths
        assert f"/fig4_volumes/{c}/p2v_bar" in paths
    for path in paths:                  # the overlay is on knock time only
        if path.startswith(("/fig4/", "/fig4_volumes/")):
            assert overlay.timelines(path) == {style.KNOCK_TIMELINE}, path
            tk = overlay.column(path, style.KNOCK_TIMELINE)
            if len(tk):
                assert tk.min() >= -0.0501 and tk.max() <= 0.2501, path
    blueprints = views_of(r.rrd)
    kb = blueprints[style.APP]         # the knocks' views, once for all of them
    assert kb["timeline"] == style.KNOCK_TIMELINE
    assert {v.name for v in kb["views"]} >= {"p2V [bar]: measured vs twin", "Events"}
    ov = blueprints[style.OVERLAY_APP]
    titles = [v.name for v in ov["views"]]
    assert any(t.startswith("Fig.4") for t in titles)
    assert sum(t.startswith("Case ") for t in titles) == len(CASES)
    assert ov["timeline"] == style.KNOCK_TIMELINE
    # legends top right, where the curves have settled low (bottom left hid the dip)
    assert all(v.legend_corner == rr.blueprint.Corner2D.RightTop.value for v in ov["views"]
               if v.kind == "TimeSeries")
    # no per-knock .rrd unless asked; the run's .rrd holds capture windows, not whole
    # recordings: 1.50x its MCAP on these 3 knocks (the overlay and blueprints are a
    # fixed part; 1.04x on the default plan's 12), where whole recordings were ~8x. The
    # bound had been 1.5, which run-to-run MCAP size differences of ~0.1 % crossed.
    assert not list(r.out_dir.glob(f"{plan.name}_*.rrd"))
    mcap_bytes = sum(p.stat().st_size for p in r.recordings)
    assert r.rrd.stat().st_size < 2.0 * mcap_bytes


def test_the_gateways_redundant_readings_are_drawn_beside_the_daqs(tmp_path, bench_run):
    """A drift trip says "DAQ 22.1 vs CAN 20.0 bar": the CAN readings the interlock
    compared are in the replay, in the measured signal's own view, on both timelines, with
    the values the recording decoded; in the run's .rrd over the capture window."""
    _, r = bench_run
    rec = recordings.open(r.recordings[0])
    want = [(d["t_s"], d["signals"]["p2V"]) for d in rec.can_signals
            if d["message"] == "GW_Pressures"]
    (back,) = recordings_of(to_rrd(rec, tmp_path / "one.rrd"))
    assert {p for p in back.batches if p.startswith(style.CAN_ROOT)} == {
        "/can/p1_bar", "/can/p2v_bar", "/can/x_mm", "/can/x_rv_mm"}   # the DAQ's signals
    assert back.timelines("/can/p2v_bar") == {style.TIMELINE, style.KNOCK_TIMELINE}
    assert list(back.column("/can/p2v_bar", style.TIMELINE)) == pytest.approx(
        [t for t, _ in want], abs=1e-9)
    assert list(back.column("/can/p2v_bar", "Scalars:scalars")) == pytest.approx(
        [v for _, v in want])
    assert back.static("/can/p2v_bar", "SeriesLines:names") == ["p2V CAN gateway [bar]"]
    series = {v.name: v for v in views_of(tmp_path / "one.rrd")[style.APP]["views"]}
    assert "/can/p2v_bar" in series[style.P2V_VIEW].contents
    assert "/can/p1_bar" in series[style.P1_VIEW].contents
    assert {"/can/x_mm", "/can/x_rv_mm"} <= set(series[style.MM_VIEW].contents)
    for k in (b for b in recordings_of(r.rrd) if b.application_id == style.APP):
        tk = k.column("/can/p2v_bar", style.KNOCK_TIMELINE)
        assert len(tk) > 10 and tk.min() >= -0.0501 and tk.max() <= 0.2501, k.name


def test_a_recording_without_a_gateway_map_replays_without_can_views(tmp_path):
    from tests.recording_helpers import write_synthetic

    rec = recordings.open(write_synthetic(tmp_path / "syn.mcap"))
    assert rec.can_signals                       # decoded signals, but no prvbench.can map
    rrd = to_rrd(rec, tmp_path / "syn.rrd")
    (back,) = recordings_of(rrd)
    assert not [p for p in back.batches if p.startswith(style.CAN_ROOT)]
    views = views_of(rrd)[style.APP]["views"]
    assert not [c for v in views for c in v.contents if c.startswith(style.CAN_ROOT)]


def test_per_knock_rrd_only_on_request(tmp_path, bench_run):
    plan, r = bench_run
    import shutil

    copies = [Path(shutil.copy(p, tmp_path / p.name)) for p in r.recordings]
    out = write_run_rrd(plan, copies, tmp_path / "run.rrd", per_knock=True)
    assert out.exists()
    for p in copies:
        full = recordings_of(p.with_suffix(".rrd"))[0]
        assert len(full.column("/daq/p2v_bar", style.TIMELINE)) == len(
            recordings.open(p).signal("p2v_bar"))


def _rrd_workers(wait_s: float = 0.0) -> list[int]:
    """This process's children running the .rrd's parts worker (Linux /proc), waited for
    up to ``wait_s`` (a child's command line reads empty for its first moments)."""
    deadline = time.monotonic() + wait_s
    while not (found := _rrd_workers_now()) and time.monotonic() < deadline:
        time.sleep(0.01)
    return found


def _rrd_workers_now() -> list[int]:
    pids = []
    for task in Path(f"/proc/{os.getpid()}/task").iterdir():
        for pid in (task / "children").read_text().split():
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue                 # ended meanwhile
            if b"recordings.rrd_parts" in cmd:
                pids.append(int(pid))
    return pids


def test_the_run_rrd_is_written_while_the_caller_goes_on_and_an_unfinished_one_leaves_nothing(
        tmp_path, bench_run):
    """The run's .rrd worker starts at once and runs beside the caller (the run's verdict
    and report); finished, the file verifies; left unfinished (an error, Ctrl-C), the
    worker is stopped and no parts or .rrd are left."""
    from bench.run import finish_run_rrd, start_run_rrd

    plan, r = bench_run
    out = tmp_path / "run.rrd"
    with start_run_rrd(plan, r.recordings, out) as writer:
        assert _rrd_workers(wait_s=1.0)            # writing before finish() is asked
        assert finish_run_rrd(plan, writer) == out
    v = subprocess.run([rerun_cli(), "rrd", "verify", str(out)], capture_output=True,
                       text=True, timeout=120)
    assert v.returncode == 0, v.stderr
    assert len(recordings_of(out)) == len(r.recordings) + 1 and not _rrd_workers()
    assert not list(tmp_path.glob(".rrd-parts-*"))
    gone = tmp_path / "gone.rrd"
    with pytest.raises(KeyboardInterrupt), start_run_rrd(plan, r.recordings, gone):
        workers = _rrd_workers(wait_s=1.0)
        assert workers
        raise KeyboardInterrupt
    assert not _rrd_workers() and not gone.exists()
    assert not list(tmp_path.glob(".rrd-parts-*"))
    for pid in workers:
        assert not Path(f"/proc/{pid}").exists() or \
            Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"


def test_envelope_keeps_extremes_and_bounds_points():
    t = np.arange(96_000) / 9600.0
    v = np.sin(2 * np.pi * 3 * t)
    v[12_345] = 60.0
    v[50_001] = -9.0
    te, ve = envelope(t, v, 1200.0)
    assert len(te) <= 1200 * 10 + 2 and np.all(np.diff(te) > 0)
    assert ve.max() == 60.0 and ve.min() == -9.0
    assert set(np.round(te * 9600).astype(int)) <= set(range(96_000))


# -- the live view ---------------------------------------------------------------------

def test_live_view_envelope_keeps_spikes_on_one_time_base():
    from bench.live_sender import view_envelope

    rate = 100_000.0
    t = np.arange(1000) / rate
    v = np.vstack((np.zeros(1000), np.linspace(50.0, 20.0, 1000)))
    v[0, 437] = 60.0                                       # a 10 us spike
    te, ve = view_envelope(t, v, rate, points_per_s=500.0)
    assert ve.shape == (2, 4) and len(te) == 4 and np.all(np.diff(te) > 0)  # 10 ms: 2 bins
    assert ve[0].max() == 60.0 and ve[1].max() == 50.0 and ve[1].min() == 20.0
    assert np.all(np.diff(ve[1]) <= 0)      # a falling signal stays monotonic (max first)


def test_live_sender_coalesces_and_drops_oldest_first():
    """The sender's core: a stalled sender keeps the newest pending samples and counts
    the rest; what it sends is one columnar send per entity however many batches."""
    from bench.live_sender import SenderCore

    rec = rr.RecordingStream(style.LIVE_APP)
    sink = rec.memory_recording()  # noqa: F841 (kept: a dropped sink discards the data)
    s = SenderCore(rec, max_pending_s=0.5)
    for k in range(200):          # 2 s of 10 ms chunks while the sender is stalled
        t = (k * 10 + np.arange(10)) / 1000.0
        s.block("/daq/", ("p2v_bar", "p1_bar"), t, np.full((2, 10), float(k)), 0.0)
    assert s.stats.samples_dropped == 2 * 1500       # oldest first: the newest 0.5 s kept
    s.send_pending()
    assert s.stats.samples_sent == 2 * 500 and s.stats.sends == 1
    assert not s.stats.send_errors


@pytest.fixture()
def viewer_client(tmp_path):
    """A real Rerun gRPC server and a client saving what it receives from it."""
    port, cport = free_port(), free_port()
    srv = subprocess.Popen([rerun_cli(), "--serve-grpc", "--bind", "127.0.0.1", "--port",
                            str(port)], start_new_session=True, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not listening(port):
        time.sleep(0.1)
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    saved = tmp_path / "client.rrd"
    cli = subprocess.Popen([rerun_cli(), "--connect", url, "--bind", "127.0.0.1", "--port",
                            str(cport), "--save", str(saved)], start_new_session=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    yield url, saved, cli
    for p in (cli, srv):
        stop_serving(p)


def test_live_run_reaches_a_viewer_client_with_events_and_continuous_time(viewer_client,
                                                                          tmp_path):
    from bench.live_view import LiveView

    url, saved, cli = viewer_client
    plan = load_plan()
    by_id = {c.id: c for c in plan.cases}
    plan = replace(plan, cases=(replace(by_id[CASES[0]], repetitions=1),
                                replace(by_id[CASES[1]], repetitions=1)))
    live = LiveView(url)
    t0 = time.monotonic()
    try:
        # at the pace a bench runs (the sender and the viewer run at idle priority: at
        # full speed a loaded machine starves them, and they drop samples, as designed)
        r = run(plan, load_rig_config("sim").with_sim(speed="realtime"), tmp_path / "o",
                live=live, report=False, rrd=False, catalogue=False)
    finally:
        live.close()
    wall = time.monotonic() - t0
    assert r.outcome == "done"
    st = live.stats
    assert st["samples_dropped"] == 0 and st["queue_dropped"] == 0 and not st["send_errors"]
    assert 0 < st["sends"] <= 10 * wall + 3     # coalesced: ~10 sends per second
    size, stable = -1, 0
    while stable < 3:                     # until the client has written everything
        time.sleep(0.3)
        now = saved.stat().st_size if saved.exists() else 0
        stable = stable + 1 if now == size else 0
        size = now
    stop_serving(cli)
    (back,) = [b for b in recordings_of(saved) if b.application_id == style.LIVE_APP]
    t = back.column("/daq/p2v_bar", style.TIMELINE)
    durations = [recordings.open(p).duration_s() for p in r.recordings]
    # run time continues across cases: the second case's samples come after the first's
    assert t.max() > sum(durations)
    assert np.all(np.diff(t) > 0), "a case's samples overlap another's run time"
    assert (np.diff(t) > 0.4).sum() == len(CASES) - 1   # one gap between cases, no other
    # and no line drawn across it: a recursive Clear of every sample root inside the gap
    # (the viewer breaks a series at a Clear; a NaN sample lost the next case's samples)
    i = int(np.flatnonzero(np.diff(t) > 0.4)[0])
    for root in (*style.SAMPLE_ROOTS, style.CAN_ROOT):
        (t_clear,) = back.column(root, style.TIMELINE)
        assert t[i] < t_clear < t[i + 1], root
        assert back.column(root, "Clear:is_recursive").tolist() == [True], root
    tk = back.column("/daq/p2v_bar", style.KNOCK_TIMELINE)
    assert tk.min() < -0.03 and tk.max() > 0.2        # each knock's window, pre-trigger too
    texts = [str(x) for x in back.column("/events", "TextLog:text")]
    assert sum("knock_detected" in x for x in texts) == 2
    assert "/twin/p2v_bar" in back.batches and "/residual/p2v_bar" in back.batches
    # the gateway's redundant readings as the interlocks compared them: one a chunk, at
    # its last sample, within the p2V range the DAQ saw, named as the replay names them
    tc = back.column("/can/p2v_bar", style.TIMELINE)
    vc = back.column("/can/p2v_bar", "Scalars:scalars").astype(float)
    assert len(tc) > 0.8 * sum(durations) / 0.01 and np.all(np.diff(tc) > 0)
    daq = back.column("/daq/p2v_bar", "Scalars:scalars").astype(float)
    ok = np.isfinite(vc)
    # the knocks show: above the 20 bar set point, at the ~30 bar each settles at for
    # 0.25 s (the spikes, ~10 ms above 40 bar, fall between one-a-chunk samples when the
    # gateway's reader thread lags a loaded machine's loop: CI saw 31.4 bar at most)
    assert ok.mean() > 0.95 and vc[ok].max() > 25.0
    assert daq.min() - 1.0 <= vc[ok].min() and vc[ok].max() <= daq.max() + 1.0
    assert back.static("/can/p2v_bar", "SeriesLines:names") == ["p2V CAN gateway [bar]"]
    # the hand-over rings (the chunks', the twin's, the gateway's) are removed at close
    segments = [w.shm.name.lstrip("/") for w in live.sender.rings.values()]
    assert len(segments) == 3
    assert not any((Path("/dev/shm") / n).exists() for n in segments)


# -- links and processes ---------------------------------------------------------------

def _wait_listening(ports, proc, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(listening(p) for p in ports):
            return
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else proc.returncode
        time.sleep(0.2)
    raise AssertionError(f"nothing listens on {ports}")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_replay_serve_stops_its_viewer_on_signals(tmp_path, bench_run, sig):
    _, r = bench_run
    web, grpc = free_port(), free_port()
    p = cli_process("replay", str(r.rrd), "--serve",
                    "--web-port", str(web), "--grpc-port", str(grpc),
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_listening((web, grpc), p)
        first = p.stdout.readline() + p.stdout.readline()
        assert viewer_link(web, grpc) in first and "?url=rerun%2Bhttp%3A%2F%2F" in first
        p.send_signal(sig)
        code = p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert code == (130 if sig == signal.SIGINT else 128 + sig)
    time.sleep(0.5)
    assert not listening(web) and not listening(grpc), "the viewer outlived the replay"


def test_run_live_serve_stops_its_viewer_on_sigterm(tmp_path):
    web, grpc = free_port(), free_port()
    env = {**os.environ, "XDG_DATA_HOME": str(tmp_path / "data")}
    p = cli_process("run", "--live", "serve",
                    "--web-port", str(web), "--grpc-port", str(grpc), "--speed",
                    "realtime", "--no-catalogue", "-o", str(tmp_path / "o"),
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        _wait_listening((web, grpc), p)
        head = "".join(p.stdout.readline() for _ in range(2))
        assert f"live view: {viewer_link(web, grpc)}" in head, head
        time.sleep(1.0)
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:      # SIGTERM first: a kill would orphan the viewer
            p.terminate()
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    time.sleep(0.5)
    assert not listening(web) and not listening(grpc), "the live viewer outlived the run"


@pytest.mark.slow
@pytest.mark.skipif(chromium() is None, reason="chromium not installed")
def test_headless_chromium_renders_the_replay(tmp_path, bench_run):
    """The web viewer draws the knock (WebGL on the software rasteriser): the p2V and p1
    curves' colours are on screen, not a blank or loading page."""
    _, r = bench_run
    rrd = to_rrd(recordings.open(r.recordings[0]), tmp_path / "one.rrd")
    web, grpc = free_port(), free_port()
    proc = serve(rrd, web_port=web, grpc_port=grpc)
    browser = None
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (listening(web) and listening(grpc)):
            time.sleep(0.2)
        browser = Chromium()
        png = browser.screenshot(viewer_link(web, grpc), wait_s=4)
        # poll until drawn: the wasm loads first, and the software rasteriser of a loaded
        # 2-core machine once needed more than 40 s (246 of the 300 pixels asked, then);
        # drawn, it returns at once (1,490 pixels from the second second on when idle)
        deadline = time.monotonic() + 90
        while not drawn(png) and time.monotonic() < deadline:
            time.sleep(1.0)
            png = browser.capture()
    finally:
        if browser is not None:
            browser.close()
        stop_serving(proc)
    (tmp_path / "replay.png").write_bytes(png)
    px = png_pixels(png).astype(int)
    assert px.shape[0] >= 900 and px.std() > 10
    for name in ("p2v_bar", "p1_bar"):
        assert near(px, style.SIGNALS[name].measured) > 300, name
    assert near(px, style.EVENT_COLOUR) > 20


def near(px: np.ndarray, rgb, tol: int = 40) -> int:
    """Pixels within ``tol`` (sum of channel differences) of a colour."""
    return int((np.abs(px - np.array(rgb)).sum(axis=2) < tol).sum())


def drawn(png: bytes) -> bool:
    px = png_pixels(png).astype(int)
    return all(near(px, style.SIGNALS[n].measured) > 300 for n in ("p2v_bar", "p1_bar"))
