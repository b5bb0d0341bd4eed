"""A multiplexed ADC (the paper's USB-6009) converts the scan list in order, so each
channel's samples are later than their index says: the recording keeps each channel's
offset (metadata prvbench.run sample_offsets_s), the reader's times include it, and a
replay keeps the offsets its source was taken with."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import recordings
from bench.run import run
from drivers.config import load_rig_config
from drivers.daq import open_daq
from recordings import RecordingError
from tests.plan_helpers import first_case
from tests.recording_helpers import rewrite

SCAN = ("p1_bar", "p2v_bar", "x_mm", "x_rv_mm", "knock_line_v")   # the shipped scan list


@pytest.fixture(scope="module")
def knock(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("scan")
    r = run(first_case(1), load_rig_config("sim").with_sim(speed="max"), out,
            report=False, rrd=False, catalogue=False)
    return r.recordings[0]


def test_the_recording_keeps_each_channels_conversion_and_the_reader_applies_it(knock):
    with recordings.open(knock) as rec:
        off = rec.sample_offsets_s
        md = rec.metadata["prvbench.run"]
        meas, twin = rec.channels["daq/x_rv_mm"], rec.channels["twin/x_mm"]
    assert [off[n] for n in SCAN] == pytest.approx([k / 48_000 for k in range(5)])
    assert md["sample_offsets_source"] == "USB-6009: NI-DAQmx's default convert clock " \
                                          "(assumed)"
    assert meas.offset_s == pytest.approx(3 / 48_000)
    assert meas.t_s[:3] == pytest.approx(meas.index[:3] / 9600 + 3 / 48_000)
    assert twin.offset_s == 0.0 and twin.t_s[0] == twin.index[0] / twin.rate_hz
    # a window keeps the offset (the report reads windows), and is cut on the sample
    # clock's ticks: every channel the same samples, whatever the window's width
    with recordings.open(knock) as rec:
        win = {k: v for k, v in rec.read_window(0.2, 0.30007).items()
               if k.startswith("daq/")}
    assert win["daq/x_rv_mm"].offset_s == meas.offset_s
    assert len({(len(c), int(c.index[0])) for c in win.values()}) == 1
    # the last tick is inside the window; the knock line, converted last, was read after it
    assert win["daq/p1_bar"].t_s[0] >= 0.2 and win["daq/knock_line_v"].t_s[-1] > 0.30007


@pytest.mark.parametrize("bad", [{"p1_bar": "soon"}, {"p1_bar": -1e-5}, ["p1_bar"],
                                 {"p1_bar": float("nan")}])
def test_an_offset_that_is_not_a_time_in_the_scan_names_itself(knock, tmp_path, bad):
    with recordings.open(knock) as rec:
        md = dict(rec.metadata["prvbench.run"])
    f = rewrite(knock, tmp_path / "bad.mcap", run_metadata={**md, "sample_offsets_s": bad})
    with recordings.open(f) as rec, pytest.raises(
            RecordingError, match=r"bad\.mcap: metadata prvbench\.run: malformed "
                                  r"sample_offsets_s"):
        rec.channels  # noqa: B018


def test_a_recording_that_does_not_say_is_taken_as_simultaneous(knock, tmp_path):
    with recordings.open(knock) as rec:
        md = {k: v for k, v in rec.metadata["prvbench.run"].items()
              if k != "sample_offsets_s"}
    f = rewrite(knock, tmp_path / "old.mcap", run_metadata=md)
    with recordings.open(f) as rec:
        ch = rec.channels["daq/knock_line_v"]
        assert rec.sample_offsets_s == {} and ch.offset_s == 0.0


def test_a_replay_keeps_the_offsets_its_source_was_taken_with(knock):
    cfg = load_rig_config("sim")
    daq = open_daq(replace(cfg, backend="replay", replay_file=knock), speed="max")
    with daq:
        off = daq.sample_offsets_s()
        assert [off[n] for n in SCAN] == pytest.approx([k / 48_000 for k in range(5)])
        assert daq.convert_interval_s()[1] == f"as recorded in {knock.name}"
    assert np.isfinite(list(off.values())).all()


def test_the_replays_residual_takes_the_twin_when_the_sample_was_taken():
    """A measured ramp converted 62.5 us after its tick, against the twin's ramp on the
    ticks: its residual is zero, not the ramp's slope times the offset."""
    from recordings.reader import Channel
    from recordings.rerun_export import residuals

    rate, off = 9600.0, 62.5e-6
    idx = np.arange(100, 200)
    twin = Channel("p2v_bar", "twin", "bar", rate, (idx / rate * 1e4).astype(np.float32),
                   idx)
    meas = Channel("p2v_bar", "daq", "bar", rate,
                   ((idx / rate + off) * 1e4).astype(np.float32), idx, offset_s=off)
    res = residuals({"daq/p2v_bar": meas, "twin/p2v_bar": twin})["residual/p2v_bar"]
    assert len(res) == len(idx) - 1          # the last has no twin sample after it
    assert np.abs(res.values).max() < 1e-3 < off * 1e4
    assert res.offset_s == off and res.t_s[0] == pytest.approx(100 / rate + off)


def test_the_bench_records_the_residual_the_report_judges(knock):
    """The live twin's recorded residual takes the twin when each sample was converted
    (20.8-62.5 us after its tick here), as the report compares them (the measurement at
    its own times on the twin's clock): within 0.08 bar through the knock (0.016-0.048 in
    8 runs: the report interpolates the noisy measurement, the twin extrapolates), where
    the residual on the ticks is 0.24-0.25 bar off at p2V's steepest."""
    from bench.live_twin import at_conversion

    assert at_conversion(np.array([1.0, 3.0]), 0.0, 0.25) == pytest.approx([1.25, 3.5])
    with recordings.open(knock) as rec:
        tk = next(e for e in rec.events if e.kind == "knock_detected").data["t_knock_s"]
        w = rec.read_window(tk - 0.005, tk + 0.03)
    for name, tol, tick_off in (("p2v_bar", 0.08, 0.2), ("x_mm", 0.003, 0.005)):
        m, tw, res = w[f"daq/{name}"], w[f"twin/{name}"], w[f"residual/{name}"]
        common = np.intersect1d(np.intersect1d(m.index, tw.index), res.index)[1:-1]
        mi, ti, ri = (np.searchsorted(c.index, common) for c in (m, tw, res))
        judged = np.interp(tw.t_s[ti], m.t_s, m.values) - tw.values[ti]
        on_ticks = m.values[mi] - tw.values[ti]
        assert np.abs(res.values[ri] - judged).max() < tol, name
        assert np.abs(on_ticks - judged).max() > tick_off, name     # what it was before


def test_devices_says_how_the_scan_is_converted():
    from drivers.devices import check_scan

    cfg = load_rig_config("sim")
    row = check_scan(cfg)
    assert row.ok and row.info and "USB-6009: one ADC, the channels converted in turn " \
        "20.8 us apart" in row.detail and "knock_line_v +83.3 us" in row.detail
    assert check_scan(replace(cfg, product="PCIe-6356")).detail == \
        "PCIe-6356: every channel sampled at once"


def test_an_export_says_its_times_are_the_ticks_and_parquet_keeps_the_offsets(knock,
                                                                             tmp_path):
    import pyarrow.parquet as pq

    from tests.cli_helpers import cli_in_process

    csv = cli_in_process("recordings", "export", str(knock), "--format", "csv", "-o",
                         str(tmp_path / "csv"))
    assert csv.returncode == 0 and "note: t_s is the sample clock's tick; each measured " \
        "channel was converted later in the scan by p1_bar 0.0 us, p2v_bar 20.8 us" in \
        csv.stdout and "knock_line_v 83.3 us (kept in each table's .json beside it)" in \
        csv.stdout
    # a CSV holds no metadata: its sidecar says what each column is and when it was taken
    [table_csv] = sorted((tmp_path / "csv").glob("*Hz.csv"))
    side = json.loads(table_csv.with_suffix(".json").read_text())
    header = table_csv.read_text().split("\n", 1)[0].split(",")
    assert list(side["columns"]) == header and side["recording"] == knock.name
    assert side["columns"]["daq_p2v_bar"] == {"unit": "bar", "source": "daq",
                                              "sample_offset_s": pytest.approx(20.833e-6,
                                                                               rel=1e-3)}
    assert side["columns"]["twin_p2v_bar"]["sample_offset_s"] == 0.0
    assert side["rate_hz"] == 9600.0 and "sample clock's tick" in side["time_base"]
    pqt = cli_in_process("recordings", "export", str(knock), "--format", "parquet", "-o",
                         str(tmp_path / "pq"))
    assert "(kept in the Parquet metadata, prvbench.table)" in pqt.stdout
    [table] = sorted((tmp_path / "pq").glob("*Hz.parquet"))
    meta = pq.read_schema(table).metadata
    assert json.loads(meta[b"prvbench.table"]) == side      # one description, both formats
    assert json.loads(meta[b"prvbench.sample_offsets_s"])["knock_line_v"] == \
        pytest.approx(83.33e-6, rel=1e-3)
    with recordings.open(knock) as rec:
        md = {k: v for k, v in rec.metadata["prvbench.run"].items()
              if k != "sample_offsets_s"}
    old = rewrite(knock, tmp_path / "old.mcap", run_metadata=md)
    said = cli_in_process("recordings", "export", str(old), "-o", str(tmp_path / "o"))
    assert said.returncode == 0 and "note: t_s" not in said.stdout
