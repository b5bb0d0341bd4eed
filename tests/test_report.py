"""Reports: every case, figure and table row; summary.json; bad inputs; parallel and
Dask; and the page as a person sees it, rendered in headless Chromium."""

from __future__ import annotations

import hashlib
import html
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from analysis.features import FEATURES
from analysis.report import write_report
from bench.run import run
from drivers.config import load_rig_config
from recordings import Recorder
from tests.cli_helpers import cli_in_process


@pytest.fixture(scope="module")
def fig4_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fig4r")
    r = run("fig4", load_rig_config("sim").with_sim(speed="max"), out, rrd=False)
    assert r.outcome == "done" and r.report is not None
    return r


def test_a_figure_drawn_after_others_is_the_figure_drawn_alone(fig4_run, tmp_path):
    """The report's figures are drawn on kept axes (analysis.figures._Canvas); nothing of
    an earlier figure (its traces, legend, title, limits, a panel's data another case
    lacks) may reach the next: each figure is pixel for pixel the one drawn on new axes,
    whatever was drawn before it, in any order."""
    import copy
    import threading

    from PIL import Image

    import analysis.figures as figures
    from analysis.knock import analyse

    knocks = [analyse(p) for p in fig4_run.recordings]
    cases: dict[str, list] = {}
    for k in knocks:
        cases.setdefault(k.case_id, []).append(k)
    no_x = [copy.copy(cases["V105_q10"][0])]     # a knock without displacements: one
    for attr in ("traces", "twin_traces"):        # panel empty, no legend, no limits
        setattr(no_x[0], attr, {n: t for n, t in getattr(no_x[0], attr).items()
                                if not n.startswith("x")})
    drawings = [("case", cid, ks) for cid, ks in cases.items()] + [("case", "no_x", no_x)]
    drawings += [("overlay", "fig4", {c: cases[c] for c in list(cases)[:3]}),
                 ("overlay", "two", {c: cases[c] for c in list(cases)[2:]})]

    def draw(kind: str, name: str, what, path: Path) -> np.ndarray:
        if kind == "case":
            figures.case_figure(name, what, path)
        else:
            figures.overlay_figure(what, name, path)
        return np.asarray(Image.open(path))

    alone = {}
    for kind, name, what in drawings:
        figures._canvases = threading.local()          # new axes for each
        alone[name] = draw(kind, name, what, tmp_path / f"alone_{name}.png")
    figures._canvases = threading.local()
    for kind, name, what in drawings[::-1] + drawings:   # each after every other
        again = draw(kind, name, what, tmp_path / f"again_{name}.png")
        assert again.shape == alone[name].shape and np.array_equal(again, alone[name]), name
    assert not np.array_equal(alone["no_x"], alone["V105_q10"])    # the check can see
    # and a kept canvas holds none of a report's traces once its figure is written
    for kind in ("case", "overlay"):
        axes = getattr(figures._canvases, kind).axes
        assert not [a for ax in axes for a in (*ax.collections, *ax.lines)], kind


def test_run_ends_with_a_complete_report(fig4_run):
    index = fig4_run.report
    page = index.read_text()
    s = json.loads((index.parent / "summary.json").read_text())
    assert set(s) >= {"generated", "software_version", "plan", "overall_pass", "cases",
                      "recordings", "figures", "problems", "events", "calibration",
                      "twin_parameters", "tolerances"}
    assert list(s["cases"]) == ["V105_q10", "V250_q10", "V700_q10", "V105_q5"]
    assert s["n_knocks_analysed"] == 12 and s["problems"] == []
    assert s["overall_pass"] is True
    for cid, c in s["cases"].items():
        assert f'id="case-{cid}"' in page
        assert c["repetitions"] == 3 and c["passed"] is True
        assert (index.parent / c["figure"]).exists()
        assert c["comparison"]["p2v_max_bar"]["tolerance"] == 5.0
    assert s["cases"]["V105_q10"]["comparison"]["p2v_max_bar"]["paper"] == 60.0
    # the simulated rig is a different world (friction, air, oil temperature, scatter,
    # transducer dynamics): a real, non-zero model error that still passes
    for c in s["cases"].values():
        me = c["model_error"]
        assert 0.1 < me["p2v_rmse_bar"] < 3.0 and 0.05 < abs(me["p2v_peak_error_bar"]) < 5.0
    assert "Model error (measured &minus; twin): p2V RMSE" in page
    assert s["cases"]["V105_q5"]["comparison"]["p2v_max_bar"]["paper"] == 42.0
    for spec in FEATURES:                                  # every table row, every case
        assert page.count(f"<code>{spec.name}</code>") == 4
    # cases + Fig.4 + Fig.6 + the valve's history (the run was catalogued)
    assert page.count("data:image/png;base64,") == 4 + 2 + 1
    assert "fig4_volumes" in page and "fig6_flow" in page
    assert '<section id="history"><h2>History of valve sim:R900-0001</h2>' in page
    assert s["history"]["valve"] == "sim:R900-0001" and "V105_q10/p2v_max_bar" in \
        s["history"]["features"]
    # "no drift" only where a chart judged it (this session's catalogue holds however many
    # runs of the valve the tests made so far: either way is one of the two)
    assert not s["history"]["signals"]
    assert ("<li>no drift</li>" in page) == s["history"]["charted"] != \
        ("<li>not charted yet: a chart starts after 5 judged runs of a case" in page)
    assert "src=\"http" not in page and "<link" not in page   # self-contained
    figs = sorted(p.name for p in (index.parent / "figures").glob("*.png"))
    assert "fig4_volumes.png" in figs and "fig6_flow.png" in figs and len(figs) == 7


def _bad_recordings(tmp: Path, good: Path) -> list[Path]:
    from tests.recording_helpers import write_synthetic

    no_knock = write_synthetic(tmp / "no_knock.mcap")
    cut = tmp / "truncated.mcap"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    no_twin = tmp / "no_twin.mcap"
    with Recorder(no_twin) as rec:
        rec.metadata("prvbench.run", {"case_id": "V105_q10", "repetition": 9,
                                      "case": {"volume_cm3": 105.0, "q20_lpm": 10.0,
                                               "p20_bar": 20.0}})
        t = np.arange(0, 0.5, 1e-4)
        sig = {"p1_bar": 80 + 8 * (t > 0.2), "p2v_bar": 20 + 30 * np.exp(-(t - 0.21) ** 2 /
                                                                        1e-5) + 10 * (t > 0.2),
               "x_mm": -0.75 + 0.75 * (t > 0.2), "x_rv_mm": 0.45 + 0 * t}
        for name, v in sig.items():
            rec.write_block(rec.add_channel(name, name.split("_")[-1], 1e4), 0, v)
        rec.event("knock_detected", 0.2, "knock", sample_index=2000, t_knock_s=0.2)
    return [no_knock, cut, no_twin]


def test_a_case_id_read_from_a_recording_never_writes_outside_the_report(tmp_path,
                                                                         fig4_run):
    """A recording's case id is anyone's text: its figure is named inside figures/."""
    from recordings import open as open_recording
    from tests.recording_helpers import rewrite

    with open_recording(fig4_run.recordings[0]) as rec:
        md = dict(rec.metadata["prvbench.run"])
    md["case_id"] = "../../escaped"
    src = tmp_path / "in"
    src.mkdir()
    rewrite(fig4_run.recordings[0], src / "odd.mcap", run_metadata=md)
    out = tmp_path / "deep" / "er" / "report"
    write_report([src / "odd.mcap"], out)
    # before: figures/case_../../escaped.png, i.e. deep/escaped.png beside the report
    assert all(p.parent == out / "figures" for p in tmp_path.rglob("*.png"))
    figures = sorted(p.name for p in (out / "figures").glob("case_*.png"))
    assert len(figures) == 1 and figures[0].startswith("case_escaped-"), figures
    page = (out / "index.html").read_text()
    assert f'title="{figures[0][:-4]}"' in page and "../../escaped" in page


def test_bad_inputs_are_reported_not_fatal(tmp_path, fig4_run):
    bad = _bad_recordings(tmp_path, fig4_run.recordings[0])
    index = write_report([fig4_run.recordings[0], *bad], tmp_path / "rep")
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    probs = {Path(p["recording"]).name: p["problem"] for p in s["problems"]}
    assert "no knock" in probs["no_knock.mcap"]
    assert "cannot read the recording" in probs["truncated.mcap"] and "recover" in \
        probs["truncated.mcap"]
    assert "no twin signals" in probs["no_twin.mcap"]
    assert s["overall_pass"] is False
    page = index.read_text()
    for name in ("no_knock.mcap", "truncated.mcap", "no_twin.mcap"):
        assert name in page
    # an unreadable recording has no case: the verdict's cause names its file, not "case : r0"
    write_report([bad[1]], tmp_path / "rep_cut")
    s = json.loads((tmp_path / "rep_cut" / "summary.json").read_text())
    assert s["verdict"] == "INCOMPLETE"
    assert s["verdict_cause"].startswith("cannot read the recording: ") and \
        "truncated.mcap" in s["verdict_cause"], s["verdict_cause"]


def test_a_copied_recording_never_stands_in_for_a_missing_knock(tmp_path, fig4_run):
    folder = tmp_path / "run"
    shutil.copytree(fig4_run.out_dir, folder, ignore=shutil.ignore_patterns("report"))
    (folder / "fig4_V105_q10_r3.mcap").unlink()
    shutil.copy(folder / "fig4_V105_q10_r1.mcap", folder / "fig4_V105_q10_r1 copy.mcap")
    write_report([folder], tmp_path / "rep")
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("INCOMPLETE", 11, 12)
    # the knock that ran is named as missing (run.json lists it), not as one not run
    assert s["verdict_cause"] == (
        "case V105_q10: r3: the recording is missing: run.json lists fig4_V105_q10_r3.mcap "
        f"for case V105_q10 r3 (a knock the run recorded), and {folder} has no such file"
    ), s["verdict_cause"]
    # the copy is the newer file (its name sorts first here: the age decides, not it)
    pair = {Path(r["path"]).name: r for r in s["recordings"]
            if Path(r["path"]).name.startswith("fig4_V105_q10_r1")}
    name, other = "fig4_V105_q10_r1 copy.mcap", "fig4_V105_q10_r1.mcap"
    assert (pair[name]["verdict"], pair[other]["verdict"]) == ("FAIL", "PASS")
    assert pair[name]["verdict_cause"] == f"{name} is the same knock as {other} (a copy): " \
        "counted once"
    # and it is not a repetition of its own in the case's features
    assert s["n_knocks_analysed"] == 11 and s["cases"]["V105_q10"]["repetitions"] == 2
    assert [p["problem"] for p in s["problems"] if p["recording"].endswith(name)] == [
        f"the same knock as {other} (a copy): counted once, left out of the case's features"]


def test_one_file_given_twice_is_one_recording_not_a_copy_of_itself(tmp_path, fig4_run):
    """`prvbench report run/a.mcap run` (a file and its folder, or a path twice) read the
    file twice and failed the run: "a.mcap is the same knock as a.mcap (a copy)". One
    file is one recording, by its inode (a hard link too); a copy stays a copy (above)."""
    folder = fig4_run.out_dir
    first = folder / "fig4_V105_q10_r1.mcap"
    linked = tmp_path / "linked.mcap"
    os.link(first, linked)
    r = cli_in_process("report", first, folder, f"{folder}/./{first.name}", linked,
                       "-o", tmp_path / "rep")
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("PASS", 12, 12), \
        s["verdict_cause"]
    assert len(s["recordings"]) == 12 and not s["problems"]


def test_a_glob_of_a_run_folder_reports_its_recordings_and_leaves_the_rest(tmp_path,
                                                                            fig4_run):
    """`prvbench report run/*` took run.json and the run's .rrd as recordings that
    cannot be read: INCOMPLETE, "cannot read the recording: run/fig4.rrd". Files that are
    no recording (not .mcap, no MCAP magic) are left out, and said so."""
    folder = tmp_path / "run"
    shutil.copytree(fig4_run.out_dir, folder, ignore=shutil.ignore_patterns("report"))
    assert (folder / "run.json").exists()
    (folder / "notes.txt").write_text("oil changed on Monday\n")
    r = cli_in_process("report", *sorted(folder.iterdir()), "-o", tmp_path / "rep")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "note: left out, not recordings: " in r.stderr and "notes.txt" in r.stderr
    assert f"; read as the run's record: {folder / 'run.json'}" in r.stderr, r.stderr
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert (s["verdict"], s["knocks_done"]) == ("PASS", 12) and not s["problems"]


def test_each_run_in_a_folder_is_held_to_its_own_plan(tmp_path, fig4_run):
    """Recordings of two runs in one folder: one run's missing knock is not covered by
    the other's knocks of the same case."""
    from tests.plan_helpers import first_case

    second = run(first_case(2), load_rig_config("sim").with_sim(speed="max"), tmp_path / "b",
                 report=False, rrd=False, catalogue=False)
    assert second.verdict.verdict.value == "PASS"
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for tag, r in (("a", fig4_run), ("b", second)):
        for p in r.recordings:
            shutil.copy(p, mixed / f"{tag}_{p.name}")
    write_report([mixed], tmp_path / "all")
    s = json.loads((tmp_path / "all" / "summary.json").read_text())
    assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("PASS", 14, 14)
    (mixed / "b_fig4_V105_q10_r2.mcap").unlink()
    write_report([mixed], tmp_path / "one_missing")
    s = json.loads((tmp_path / "one_missing" / "summary.json").read_text())
    assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("INCOMPLETE", 13, 14)
    assert "1 of 5 planned knocks of case V105_q10 did not run" in s["verdict_cause"]


def test_parallel_and_dask_give_the_same_summary(tmp_path, fig4_run):
    from distributed import LocalCluster

    recs = fig4_run.recordings[:4]
    write_report(recs, tmp_path / "serial")
    write_report(recs, tmp_path / "procs", workers=2)
    with LocalCluster(protocol="tcp://", host="127.0.0.1", n_workers=1, threads_per_worker=2,
                      processes=False,
                      dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        write_report(recs, tmp_path / "dask", dask=cluster.scheduler_address)

    def cases(d):
        return json.loads((tmp_path / d / "summary.json").read_text())["cases"]

    assert cases("serial") == cases("procs") == cases("dask")


def test_cli_report_folder(tmp_path, fig4_run):
    r = cli_in_process("report", str(fig4_run.out_dir),
                       "-o", str(tmp_path / "cli"), "--plan", "fig4", "--workers", "2")
    assert r.returncode == 0, r.stderr
    assert "12 knocks, 4 cases, 0 problems)" in r.stdout
    assert "verdict: PASS: 12/12 knocks" in r.stdout
    assert "warning" not in r.stdout     # the run's own plan: nothing changed
    r = cli_in_process("report", str(tmp_path / "none"), "-o", str(tmp_path / "x"))
    assert r.returncode == 2 and "not found" in r.stderr


def test_a_report_against_looser_tolerances_says_so(tmp_path, fig4_run):
    """Re-judging a run against another plan's tolerances is allowed, but a PASS against
    looser ones than the run was planned with is never silent."""
    from bench.plan import load_plan

    shipped = Path(load_plan("fig4").origin).read_text()
    loose = tmp_path / "loose.toml"
    assert "\nsettled_s = 0.01\n" in shipped and "\np2e_bar = 1.5\n" in shipped
    loose.write_text(shipped.replace("\nsettled_s = 0.01\n", "\nsettled_s = 0.2\n")
                     .replace("\np2e_bar = 1.5\n", "\np2e_bar = 1.0\n"))
    r = cli_in_process("report", str(fig4_run.out_dir), "-o", str(tmp_path / "rep"),
                       "--plan", str(loose))
    note = ("warning: judged against the tolerances of loose.toml, not the run's plan: "
            "settled_s 0.2 s (the run's plan: 0.01, looser); p2e_bar 1 bar (the run's plan: "
            "1.5, tighter)")
    assert note in r.stdout, r.stdout
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert {c["name"]: (c["planned"], c["applied"], c["looser"])
            for c in s["tolerances_changed"]} == {"settled_s": (0.01, 0.2, True),
                                                  "p2e_bar": (1.5, 1.0, False)}
    assert html.escape(s["tolerances_note"]) in (tmp_path / "rep" / "index.html").read_text()


def test_a_plan_without_the_recordings_cases_is_said(tmp_path, fig4_run):
    """`report --plan` of a plan whose case ids are not the recordings' (a plan of other
    cases, a renamed id) judged them on its tolerances and said nothing; it says so now.
    The run's own plan, and fig4 for its own run, say nothing."""
    from bench.plan import load_plan

    shipped = Path(load_plan("fig4").origin).read_text()
    other = tmp_path / "other.toml"
    assert 'id = "V105_q10"' in shipped
    other.write_text(shipped.replace('id = "V105_q10"', 'id = "V105_old"'))
    r = cli_in_process("report", str(fig4_run.out_dir), "-o", str(tmp_path / "rep"),
                       "--plan", str(other))
    said = ("warning: other.toml: the recordings' case(s) V105_q10 are not in this plan (its "
            "cases: V105_old, V250_q10, V700_q10, V105_q5): judged on its tolerances all the "
            "same; is it their plan?")
    assert said in r.stdout, r.stdout
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert [w["warning"] for w in s["warnings"] if "not in this plan" in w["warning"]] == \
        [said.split("other.toml: ", 1)[1]]
    r = cli_in_process("report", str(fig4_run.out_dir), "-o", str(tmp_path / "own"),
                       "--plan", "fig4")
    assert "not in this plan" not in r.stdout, r.stdout


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (.ci/run "
                                             "installs it)")
def test_report_renders_in_headless_chromium(tmp_path, fig4_run):
    from PIL import Image

    shot = tmp_path / "report.png"
    r = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                        "--disable-quic", "--no-first-run", "--disable-background-networking",
                        "--disable-component-update", "--disable-sync", "--hide-scrollbars",
                        f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,2400",
                        f"--screenshot={shot}", fig4_run.report.as_uri()],
                       capture_output=True, text=True, timeout=120)
    assert shot.exists(), r.stderr
    img = np.asarray(Image.open(shot).convert("RGB")).astype(float)
    assert img.shape[0] == 2400 and img.shape[1] == 1200
    # Not a blank page: text and plots give dark pixels and colour throughout.
    dark = (img.sum(axis=2) < 300).mean()
    assert dark > 0.005
    top, bottom = img[:1200], img[1200:]
    assert top.std() > 20 and bottom.std() > 20
    green = ((img[..., 1] > 100) & (img[..., 0] < 80) & (img[..., 2] < 100)).sum()
    assert green > 50                                     # the PASS verdict is rendered
    shutil.copy(shot, fig4_run.report.parent / "screenshot.png")


def test_a_report_that_fails_leaves_no_earlier_verdict_behind(tmp_path, fig4_run, monkeypatch):
    import analysis.report as report

    out = tmp_path / "rep"
    write_report(fig4_run.recordings, out)
    assert json.loads((out / "summary.json").read_text())["verdict"] == "PASS"

    drawn, draw = [], report.case_figure

    def stopped(*args, **kwargs):
        if drawn:
            raise KeyboardInterrupt   # Ctrl-C while the figures are drawn: after the first
        drawn.append(draw(*args, **kwargs))
    monkeypatch.setattr(report, "case_figure", stopped)
    killed = out / f"{report.STAGE_PREFIX}killed"      # what a SIGKILLed report left
    (killed / "figures").mkdir(parents=True)
    (killed / "figures" / "case_x.png").write_bytes(b"png")
    with pytest.raises(KeyboardInterrupt):
        write_report(fig4_run.recordings, out, workers=1)
    assert drawn and drawn[0].name.startswith("case_")   # one figure was drawn whole
    assert not (out / "summary.json").exists() and not (out / "index.html").exists()
    assert not (out / "junit.xml").exists()
    assert not list((out / "figures").glob("*.png"))      # neither it nor the earlier ones
    assert not list(out.glob("*.partial")) and not list(out.glob(f"{report.STAGE_PREFIX}*"))
    monkeypatch.undo()
    write_report(fig4_run.recordings, out)         # and the next report is whole
    assert json.loads((out / "summary.json").read_text())["verdict"] == "PASS"
    assert sorted(p.name for p in out.iterdir()) == ["figures", "index.html", "junit.xml",
                                                    "summary.json"]
    assert len(list((out / "figures").glob("*.png"))) == 6


def test_the_report_says_what_made_its_data(tmp_path, fig4_run):
    """A PASS on the simulated rig or a replay is about the software and the twin: the
    report says which rig, backend and valve made the data, and when it is not a
    measurement of a valve."""
    import recordings
    from tests.recording_helpers import rewrite

    s = json.loads((fig4_run.report.parent / "summary.json").read_text())
    assert s["verdict"] == "PASS" and s["measures_a_valve"] is False
    [src] = s["data"]
    assert (src["backend"], src["rig"], src["valve_serial"], src["run_uid"]) == (
        "sim", "Fig.2 bench, simulated", "R900-0001", fig4_run.run_uid)
    assert src["data_source"].startswith("simulated rig: ") and src["started"]
    with recordings.open(fig4_run.recordings[0]) as rec:   # the DBC its frames decode with
        sha = hashlib.sha256(rec.dbc.data).hexdigest()
    assert src["can_database"] == {"name": "fig2_gateway.dbc", "sha256": sha}
    page = fig4_run.report.read_text()
    assert f"CAN database fig2_gateway.dbc (SHA-256 {sha[:12]})" in page
    assert "Not a measurement of a valve" in page and "Data: Fig.2 bench, simulated (sim)" \
        in page
    one = fig4_run.recordings[0]
    with recordings.open(one) as rec:
        md = dict(rec.metadata["prvbench.run"])
    for backend, extra, measured, says in (
            ("nidaqmx", {}, True, "measured on the bench (NI hardware)"),
            ("replay", {"replay_file": "/data/run7/fig4_V105_q10_r1.mcap"}, False,
             "a replay of an earlier recording: its data again, not a new test of a valve "
             "(/data/run7/fig4_V105_q10_r1.mcap)"),
            (None, {}, False, "unknown: the recording does not say which rig made it")):
        run_md = {**md, **extra, "backend": backend}
        d = tmp_path / str(backend)
        d.mkdir()
        rewrite(one, d / one.name, run_metadata=run_md)
        r = cli_in_process("report", str(d), "-o", str(d / "rep"))
        s = json.loads((d / "rep" / "summary.json").read_text())
        assert s["measures_a_valve"] is measured, backend
        assert says in r.stdout, (backend, r.stdout)
        assert ("note: not a measurement of a valve" in r.stdout) is not measured
        assert ("Not a measurement of a valve" in (d / "rep" / "index.html").read_text()) \
            is not measured


def test_the_summary_names_the_bytes_it_judged(fig4_run):
    """Each recording's SHA-256 and size, as the catalogue files it: an auditor can tell
    the files in hand are the ones the verdict is about (one edited byte shows)."""
    import hashlib

    summary = json.loads((fig4_run.report.parent / "summary.json").read_text())
    assert len(summary["recordings"]) == 12
    for r in summary["recordings"]:
        data = Path(r["path"]).read_bytes()
        assert r["sha256"] == hashlib.sha256(data).hexdigest() and r["size_bytes"] == len(data)


def test_sigterm_ends_prvbench_report_as_ctrl_c_does_leaving_no_half_report(
        fig4_run, tmp_path):
    """SIGTERM (a service stopped, a CI job's timeout) unwinds the command like Ctrl-C:
    exit 143 with a message, the report's staging folder removed; its default action
    ended the process where it stood, leaving that folder and no word."""
    out = tmp_path / "rep"
    probe = ("import signal, sys\nimport analysis.report as r\nimport bench.cli\n"
             "draw = r.case_figure\n"
             "def stopped(*a, **k):\n    signal.raise_signal(signal.SIGTERM)\n"
             "    return draw(*a, **k)\n"
             "r.case_figure = stopped\n"
             "sys.exit(bench.cli.main(['report', sys.argv[1], '-o', sys.argv[2], "
             "'--workers', '1']))\n")
    p = subprocess.run([sys.executable, "-c", probe, str(fig4_run.out_dir), str(out)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 143, p.stderr
    assert p.stderr.strip().splitlines()[-1] == "prvbench: stopped by SIGTERM"
    assert "Traceback" not in p.stderr
    assert sorted(x.name for x in out.iterdir()) == ["figures"]
    assert not list((out / "figures").iterdir())


def test_each_valve_of_a_case_has_its_own_verdict(fig4_run, tmp_path):
    """A case's verdict over two valves' knocks said which case failed, never which
    valve: each valve's own (on all its knocks, against what its own run planned) is in
    summary.json's by_valve and on the page; a valve short of a knock is INCOMPLETE even
    where the other valve's knocks make up the case's count."""
    import recordings
    from tests.recording_helpers import rewrite

    mine = sorted(p for p in fig4_run.recordings if "V105_q10" in Path(p).name)
    valve_a = f"sim:{fig4_run.valve[0]}"

    def valve_b(name: str, shift_bar: float, keep: int) -> Path:
        d = tmp_path / name
        d.mkdir()
        for p in mine[:keep]:
            with recordings.open(p) as rec:
                md = dict(rec.metadata["prvbench.run"])
            md.update(run_uid=name[0] * 32, valve={"serial": "B-2", "type": md["valve"]["type"]})
            rewrite(Path(p), d / Path(p).name, run_metadata=md,
                    values=lambda key, ch: ch.values + shift_bar if key == "daq/p2v_bar"
                    else ch.values)
        return d

    def case(*sources) -> dict:
        out = tmp_path / f"rep{len(list(tmp_path.iterdir()))}"
        write_report(list(sources), out)
        return json.loads((out / "summary.json").read_text())["cases"]["V105_q10"], \
            (out / "index.html").read_text()

    high, page = case(*mine, valve_b("high", 8.0, 3))    # 8 bar over the 5 bar tolerance
    assert high["verdict"] == "FAIL"
    assert high["by_valve"][valve_a]["verdict"] == "PASS", high["by_valve"][valve_a]
    assert high["by_valve"]["sim:B-2"]["verdict"] == "FAIL"
    assert "p2v_max_bar" in high["by_valve"]["sim:B-2"]["verdict_cause"]
    assert "valve sim:B-2: " in page and "valve " + valve_a + ": " in page
    short, _ = case(*mine, valve_b("short", 0.0, 2))     # B's run planned 3, recorded 2
    assert short["verdict"] == "INCOMPLETE"
    assert short["by_valve"][valve_a]["verdict"] == "PASS"
    assert short["by_valve"]["sim:B-2"]["verdict"] == "INCOMPLETE", short["by_valve"]
    assert "1 of 3 planned knocks" in short["by_valve"]["sim:B-2"]["verdict_cause"]
    # and for a CI server: a testcase per valve in the case's suite, read as JUnit XML
    import xml.etree.ElementTree as ET

    last = max(tmp_path.glob("rep*"), key=lambda d: int(d.name[3:]))
    suite = next(s for s in ET.parse(last / "junit.xml").getroot()
                 if s.get("name", "").endswith(".V105_q10"))
    valves = {tc.get("name"): [c.tag for c in tc] for tc in suite
              if tc.tag == "testcase" and tc.get("name", "").startswith("valve ")}
    assert valves == {f"valve {valve_a}": [], "valve sim:B-2": ["error"]}, valves
    err = next(tc for tc in suite if tc.get("name") == "valve sim:B-2")[0]
    assert err.get("type") == "INCOMPLETE" and "1 of 3 planned knocks" in err.get("message")
    assert int(suite.get("tests")) == len(list(suite.iter("testcase")))
    # one valve, a recording missing from its run folder: no second "valve" of nothing
    gone = tmp_path / "one_valve"
    shutil.copytree(fig4_run.out_dir, gone, ignore=shutil.ignore_patterns("report", "*.rrd"))
    (gone / Path(mine[0]).name).unlink()
    alone, _ = case(gone)
    assert alone["verdict"] == "INCOMPLETE" and "by_valve" not in alone, alone.keys()


def test_two_valves_knocks_of_a_case_are_summarised_per_valve(fig4_run, tmp_path,
                                                               monkeypatch):
    """A report of two valves' runs pooled a case's knocks into one mean and standard
    deviation: valve B's 2 bar higher peak read as valve A's repeatability (a 1 bar
    spread from knocks 0.01 bar apart). Each valve's mean and spread are shown, and kept
    in summary.json beside the pooled figures, which say what they pool."""
    import recordings
    from tests.recording_helpers import rewrite

    mine = sorted(p for p in fig4_run.recordings if "V105_q10" in Path(p).name)
    assert len(mine) == 3
    other = tmp_path / "valve_b"
    other.mkdir()
    for p in mine:
        with recordings.open(p) as rec:
            md = dict(rec.metadata["prvbench.run"])
        md.update(run_uid="b" * 32, valve={"serial": "B-2", "type": md["valve"]["type"]})
        rewrite(Path(p), other / Path(p).name, run_metadata=md,
                values=lambda key, ch: ch.values + 2.0 if key == "daq/p2v_bar" else ch.values)
    write_report([*mine, other], tmp_path / "rep")
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    case = s["cases"]["V105_q10"]
    valve_a = f"sim:{fig4_run.valve[0]}"
    assert case["features_pooled_over_valves"] == sorted([valve_a, "sim:B-2"])
    a, b = (case["by_valve"][v] for v in (valve_a, "sim:B-2"))
    assert a["repetitions"] == b["repetitions"] == 3 and case["repetitions"] == 6
    peak_a, peak_b = a["features"]["p2v_max_bar"], b["features"]["p2v_max_bar"]
    assert abs(peak_b["mean"] - peak_a["mean"] - 2.0) < 0.2
    assert max(peak_a["std"], peak_b["std"]) < 0.1 < 0.5 < case["features"]["p2v_max_bar"]["std"]
    page = (tmp_path / "rep" / "index.html").read_text()
    for v in (valve_a, "sim:B-2"):
        assert f"<th>measured, valve {v} (mean &plusmn; std)</th>" in page
    # ... and drawn apart: a line style and a legend entry per valve
    from analysis import figures
    from analysis.knock import analyse

    drawn = []          # (legend labels, title) of each figure's top panel, as saved

    def save(fig, path):
        ax = fig.axes[0]
        drawn.append((ax.get_legend_handles_labels()[1], ax.get_title()))
        return path

    monkeypatch.setattr(figures, "_save", save)
    figures.case_figure("V105_q10", [analyse(p) for p in [*mine, *sorted(other.iterdir())]],
                        tmp_path / "f.png")
    labels, title = drawn[0]
    assert [x for x in labels if "measured" in x] == [
        f"p2V measured, valve {valve_a}", "p2V measured, valve sim:B-2"]
    assert "of 2 valves" in title
    ks = [analyse(p) for p in [*mine, *sorted(other.iterdir())]]
    figures.overlay_figure({"V105_q10": ks}, "Fig.4", tmp_path / "o.png")  # a mean per valve
    assert [x for x in drawn[1][0] if "measured" in x] \
        == [f"V105_q10 measured, valve {valve_a}", "V105_q10 measured, valve sim:B-2"]
    monkeypatch.undo()
    # one valve: one column, and no per-valve entry
    write_report(mine, tmp_path / "one")
    one = json.loads((tmp_path / "one" / "summary.json").read_text())["cases"]["V105_q10"]
    assert "by_valve" not in one and "features_pooled_over_valves" not in one
    assert "measured, valve" not in (tmp_path / "one" / "index.html").read_text()


def test_another_plan_brings_tolerances_never_fewer_knocks(fig4_run, tmp_path):
    """`report --plan` replaced each run's planned knocks with the plan's: ten of a
    twelve-knock run's recordings (a run stopped between knocks, its run.json not
    copied) reported against a plan of one knock a case read PASS 10/4."""
    from dataclasses import replace

    from bench.plan import load_plan

    plan = load_plan()
    one_each = replace(plan, cases=tuple(replace(c, repetitions=1) for c in plan.cases))
    kept = sorted(fig4_run.recordings)[:10]
    write_report(kept, tmp_path / "rep", plan=one_each)
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert s["verdict"] == "INCOMPLETE" and s["knocks_planned"] == 12, s["verdict_cause"]
    assert s["knocks_done"] == 10
    # recordings that do not say what their run planned take the plan's counts
    bare = tmp_path / "bare"
    bare.mkdir()
    import recordings
    from tests.recording_helpers import rewrite

    p = next(r for r in kept if "V105_q10" in Path(r).name)
    with recordings.open(p) as rec:
        md = {k: v for k, v in rec.metadata["prvbench.run"].items() if k != "planned_cases"}
    rewrite(Path(p), bare / Path(p).name, run_metadata=md)
    write_report([bare], tmp_path / "rep_bare", plan=one_each)
    s = json.loads((tmp_path / "rep_bare" / "summary.json").read_text())
    assert s["knocks_planned"] == 4 and s["verdict"] == "INCOMPLETE", s
