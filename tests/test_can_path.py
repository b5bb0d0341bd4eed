"""A CAN path that loses frames, as a busy USB adapter's receive buffer does: the loss is
counted from the alive counters, kept in each recording (metadata prvbench.can_path) and
warned in the report and `recordings info`, never part of the verdict; a loss the
heartbeat cannot outlive trips it; a clean path shows its counts and warns nothing."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

import recordings
from analysis.report import write_report
from analysis.verdict import Verdict
from bench.run import run
from drivers.config import FaultConfig
from recordings.schemas import CAN_PATH_METADATA
from tests.cli_helpers import cli_in_process
from tests.plan_helpers import first_case
from tests.rig_helpers import rig_config

DATA_IDS = (0x180, 0x181)       # GW_Pressures, GW_Displacements: 1 kHz each (the DBC)


@pytest.fixture(scope="module")
def lossy(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lossy")
    # the draws pinned: a 5 % loss can, rarely, take three heartbeats in a row (a trip)
    r = run(first_case(2), rig_config([FaultConfig("can_rx_overrun", start_s=0.0,
                                                   magnitude=0.05)], noise_run=0), out,
            rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.PASS, r.verdict.line()   # the DAQ is untouched
    # the technician hears of it at the run's end (and run.json keeps it)
    assert any(w.startswith("CAN path: ") and "(in 2 of 2 recordings; the report lists "
               "each)" in w for w in r.warnings), r.warnings
    return out


def test_lost_frames_are_counted_as_many_as_were_sent_and_not_received(lossy):
    from recordings.reader import frame_bytes

    for f in sorted(lossy.glob("*.mcap")):
        with recordings.open(f) as rec:
            c = {k: int(v) for k, v in rec.metadata[CAN_PATH_METADATA].items()}
            frames, db = rec.can_frames, rec.can_database
        assert c["rx_overflows"] > 0 and c["error_frames"] >= c["rx_overflows"]
        # the raw frames kept say the same: each message's alive counter skips the lost
        lost = 0
        for fid in (0x80, *DATA_IDS):
            m = db.get_message_by_frame_id(fid)
            alive = np.array([m.decode(frame_bytes(x))["AliveCounter"]
                              for x in frames[frames["arbitration_id"] == fid]])
            lost += int(((np.diff(alive) - 1) % 16).sum())
        # the count may add what was lost between the recording's opening and its first
        # frame of each message (at most a wrap of its 4-bit counter each), no more
        assert lost > 0 and lost <= c["frames_lost"] <= lost + 3 * 15, (c, lost)
        data = int(np.isin(frames["arbitration_id"], DATA_IDS).sum())
        assert 0.01 < c["frames_lost"] / (data + c["frames_lost"]) < 0.15, c


def test_the_report_warns_of_them_and_the_verdict_ignores_them(lossy, tmp_path):
    write_report([lossy], tmp_path / "rep")
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert s["verdict"] == "PASS" and not s["problems"]
    assert sorted(Path(w["recording"]).name for w in s["warnings"]) == \
        sorted(f.name for f in lossy.glob("*.mcap"))
    w = s["warnings"][0]["warning"]
    assert w.startswith("CAN path: ") and "frames lost (alive-counter gaps)" in w and \
        "receive-buffer overruns" in w
    case = s["cases"]["V105_q10"]["can_path"]
    assert case["frames_lost"] == sum(r["can_path"]["frames_lost"] for r in s["recordings"])
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "Warnings (not part of the verdict)" in page and "CAN path over the case" in page
    cli = cli_in_process("report", str(lossy), "--out", str(tmp_path / "rep2"))
    assert cli.returncode == 0 and "  warning: fig4_V105_q10_r1.mcap: CAN path: " in cli.stdout
    info = cli_in_process("recordings", "info", str(lossy / "fig4_V105_q10_r1.mcap"))
    assert "CAN path while recording: " in info.stdout and "warning: CAN path: " in \
        info.stdout


def test_a_clean_path_is_counted_and_warns_nothing(tmp_path):
    r = run(first_case(1), rig_config(), tmp_path / "clean", rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.PASS
    with recordings.open(r.recordings[0]) as rec:
        c = {k: int(v) for k, v in rec.metadata[CAN_PATH_METADATA].items()}
    assert c["frames"] > 1000 and c["frames_lost"] == c["rx_overflows"] == 0
    assert c["decoded"] == c["frames"] and c["sent"] > 0
    assert not any("CAN path" in w for w in r.warnings)
    s = json.loads((tmp_path / "clean" / "report" / "summary.json").read_text())
    assert s["warnings"] == [] and s["recordings"][0]["can_path"]["frames"] == c["frames"]


def _held(rec) -> dict[str, int]:
    """What a recording holds, counted as the gateway's counters count it."""
    f = rec.can_frames
    return {"frames": int(f["rx"].sum()), "sent": int((~f["rx"]).sum()),
            "decoded": len(rec.can_signals), "error_frames": int(f["error_frame"].sum())}


def test_each_recordings_counts_are_of_the_frames_it_holds(lossy, tmp_path):
    """A case's first recording holds the frames the gateway received before it
    opened, and its counters were taken at its opening: it said 1,706 frames received,
    0 lost, over the 1,728 it holds (and 8 of its 10 sent), so a loss among the others
    was in no recording's count. Clean and lossy, every recording's counts are its own."""
    r = run(first_case(2), rig_config(), tmp_path / "clean", rrd=False, report=False,
            catalogue=False)
    files = [*r.recordings, *sorted(lossy.glob("*.mcap"))]
    assert len(files) == 4
    for f in files:
        with recordings.open(f) as rec:
            c = {k: int(v) for k, v in rec.metadata[CAN_PATH_METADATA].items()}
            held = _held(rec)
        assert held["frames"] > 1000 and held == {k: c[k] for k in held}, (f.name, held, c)
    # `recordings info` says which of the raw frames were the bench's own commands
    info = cli_in_process("recordings", "info", str(files[0])).stdout
    with recordings.open(files[0]) as rec:
        held, n = _held(rec), len(rec.can_frames)
    assert f"CAN frames: {n} raw ({held['frames']} received, {held['sent']} sent), " \
        f"{held['decoded']} of those received decoded;" in info, info


def test_an_overrun_the_heartbeat_cannot_outlive_trips(tmp_path):
    r = run(first_case(2), rig_config([FaultConfig("can_rx_overrun", start_s=1.0,
                                                   magnitude=1.0)]), tmp_path / "deaf",
            rrd=False, report=False, catalogue=False)
    assert r.exit_code == 3 and r.verdict.verdict is Verdict.INCOMPLETE
    assert "heartbeat_lost" in r.verdict.cause, r.verdict.cause



def test_where_frames_were_lost_is_on_the_replay_timeline(lossy, tmp_path):
    """Each recording's can_path events (at most one per 0.5 s) add up to no more than
    its metadata's count, and `prvbench replay` puts them on the timeline as warnings."""
    from tests.rrd_helpers import recordings_of

    f = lossy / "fig4_V105_q10_r1.mcap"
    with recordings.open(f) as rec:
        ev = [e for e in rec.events if e.kind == "can_path"]
        total = int(rec.metadata[CAN_PATH_METADATA]["frames_lost"])
    assert ev and all(e.message.startswith("CAN path: ") for e in ev)
    assert all(b.t_s - a.t_s >= 0.5 - 1e-9 for a, b in itertools.pairwise(ev))
    assert 0 < sum(int(e.data.get("frames_lost", 0)) for e in ev) <= total + 3 * 15
    out = tmp_path / "r.rrd"
    assert cli_in_process("replay", str(f), "-o", str(out)).returncode == 0
    [back] = recordings_of(out)
    texts = [str(t) for t in back.column("/events", "TextLog:text")]
    levels = [str(x) for x in back.column("/events", "TextLog:level")]
    shown = [lv for t, lv in zip(texts, levels, strict=True) if "can_path: CAN path: " in t]
    assert len(shown) == len(ev) and set(shown) == {"WARN"}, shown
