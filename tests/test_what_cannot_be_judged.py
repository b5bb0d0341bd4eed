"""Data that cannot be judged is never PASS: a plan whose over-pressure limit the rig
cannot read is refused, a transducer driven past its range trips the rig, a recording
whose signal clipped in the knock window or whose twin covers only part of it is FAIL."""

from __future__ import annotations

import json
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import recordings
from analysis.knock import analyse
from analysis.verdict import Verdict
from bench.interlocks import check_limits_readable
from bench.plan import PlanError, load_plan
from bench.run import run
from drivers.calibration import RAIL_MARGIN_V, Calibration
from drivers.config import load_rig_config
from tests.cli_helpers import cli_in_process
from tests.plan_helpers import first_case
from tests.recording_helpers import rewrite

SHIPPED_RIG = Path(load_rig_config("sim").origin)


def rig_with(tmp_path: Path, old: str, new: str, name: str = "rig.toml"):
    """The shipped simulated rig with one text replaced (a calibration), as a user edits it."""
    text = SHIPPED_RIG.read_text()
    assert old in text
    path = tmp_path / name
    path.write_text(text.replace(old, new).replace('speed = "realtime"', 'speed = "max"'))
    return load_rig_config(path)


P2V_60_BAR = ('points = [[0.0, 0.0], [10.0, 100.0]], serial = "HM20-100-1187"',
              'points = [[0.0, 0.0], [10.0, 60.0]], serial = "HM20-060-1187"')


def test_a_limit_beyond_what_the_transducer_reads_is_refused_before_the_run(tmp_path):
    rig = rig_with(tmp_path, *P2V_60_BAR)           # a 0-60 bar transducer on p2V
    plan = load_plan()                                # p2V interlock at 90 bar
    with pytest.raises(PlanError) as e:
        check_limits_readable(plan, rig)
    msg = str(e.value)
    for part in (plan.origin, "interlocks.p2v_max_bar: 90 bar", "p2v_bar", str(rig.origin),
                 "Dev1/ai1", "at most 59.7 bar", "could never trip"):
        assert part in msg, (part, msg)
    with pytest.raises(PlanError):                   # run() refuses before any output
        run(plan, rig, tmp_path / "out", report=False, rrd=False)
    assert not (tmp_path / "out").exists()
    check_limits_readable(replace(plan, interlocks=replace(plan.interlocks, p2v_max_bar=55.0)),
                          rig)                       # a limit it can read is accepted
    check_limits_readable(plan, load_rig_config("sim"))   # the shipped pair is consistent


def test_plan_check_and_run_on_the_cli_refuse_it_by_name(tmp_path):
    rig = rig_with(tmp_path, *P2V_60_BAR)
    for args in (("plan", "check", "fig4", "--rig", rig.origin),
                 ("run", "--rig", rig.origin, "--out", tmp_path / "o", "--yes")):
        r = cli_in_process(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        assert "interlocks.p2v_max_bar: 90 bar is beyond what p2v_bar can read" in r.stderr
        assert "Traceback" not in r.stderr and "ok" not in r.stdout.split()
    assert not (tmp_path / "o").exists()


def test_the_readable_range_stops_short_of_the_rail():
    cal = Calibration.two_point(0.0, 0.0, 10.0, 60.0, "bar")
    lo, hi = cal.readable_range()
    assert hi == pytest.approx(6.0 * (10.0 - RAIL_MARGIN_V))
    assert lo == pytest.approx(6.0 * (-10.0 + RAIL_MARGIN_V))
    # a falling calibration (negative slope) still gives (low, high)
    assert Calibration.two_point(0.0, 10.0, 10.0, 0.0, "mm").readable_range()[0] < 0.1


def test_a_stroke_beyond_the_lvdt_range_trips_the_rig_and_says_so(tmp_path):
    # an LVDT that reads -0.8 .. 0.3 mm: the relief stroke (~0.36 mm) rails it
    rig = rig_with(tmp_path, "points = [[-10.0, -2.0], [10.0, 2.0]]",
                   "points = [[-10.0, -0.8], [10.0, 0.3]]")
    r = run(first_case(), rig, tmp_path / "out", report=False, rrd=False)
    assert r.exit_code == 3 and r.verdict.verdict is Verdict.INCOMPLETE
    assert "x_mm at the input rail" in r.verdict.cause
    assert "beyond what the transducer and range can read" in r.verdict.cause


@pytest.fixture(scope="module")
def one_knock(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("knock")
    r = run(first_case(), load_rig_config("sim").with_sim(speed="max"), out, report=False,
            rrd=False)
    assert r.verdict.verdict is Verdict.PASS, r.verdict.line()
    return r.recordings[0]


def declared_p2v_full_scale(src: Path, dst: Path, full_scale_bar: float, clip: bool,
                            **run_changes) -> Path:
    """``src`` with its p2V transducer declared as 0..``full_scale_bar`` (at 10 V) and, if
    ``clip``, the measured p2V clipped at that full scale as the ADC would;
    ``run_changes``: other prvbench.run metadata (``run_uid``: the knock of another
    run)."""
    with recordings.open(src) as rec:
        run_md = {**rec.metadata["prvbench.run"], **run_changes}
    cal = {**run_md["calibrations"]["p2v_bar"], "coeffs": [0.0, full_scale_bar / 10.0]}
    run_md["calibrations"] = {**run_md["calibrations"], "p2v_bar": cal}

    def clipped(key, ch):
        return np.minimum(ch.values, full_scale_bar) if clip and key == "daq/p2v_bar" \
            else ch.values
    return rewrite(src, dst, run_metadata=run_md, values=clipped)


def test_a_clipped_peak_is_never_pass(tmp_path, one_knock):
    with recordings.open(one_knock) as rec:
        peak = float(rec.read_window(-1e9, 1e9)["daq/p2v_bar"].values.max())
    full_scale = peak - 1.0           # 1 bar under the peak: inside the p2V,max tolerance
    fine = analyse(declared_p2v_full_scale(one_knock, tmp_path / "wide.mcap", 100.0,
                                           clip=False))
    assert fine.judgement.verdict is Verdict.PASS, fine.judgement.cause
    cut = analyse(declared_p2v_full_scale(one_knock, tmp_path / "clipped.mcap", full_scale,
                                          clip=True))
    # the clipped peak is within the p2V,max tolerance of the twin ...
    assert cut.feature_errors["p2v_max_bar"]["passed"] is True
    # ... but it is the range's end, not the valve's peak: FAIL, saying why
    j = cut.judgement
    assert j.verdict is Verdict.FAIL
    assert j.cause.startswith("p2v_bar clipped: ") and "at the top of its readable range" in \
        j.cause and "Dev1/ai1" in j.cause, j.cause


@pytest.mark.parametrize("lost", ["end", "middle"])
def test_a_twin_that_covers_part_of_the_knock_is_never_pass(tmp_path, one_knock, lost):
    """The twin stopped 60 ms after the knock, or lost 80 ms in the middle: what it
    covers matches the rig (that part alone PASSed before), the rest is not judged."""
    with recordings.open(one_knock) as rec:
        tk = next(e for e in rec.events if e.kind == "knock_detected").data["t_knock_s"]

    def keep(key, ch):
        if not key.startswith("twin/"):
            return np.ones(len(ch), bool)
        t = ch.t_s - tk
        return t <= 0.06 if lost == "end" else ~((t > 0.02) & (t < 0.10))
    a = analyse(rewrite(one_knock, tmp_path / "part.mcap", keep=keep))
    assert a.feature_errors["p2v_max_bar"]["passed"] is True   # the peak is covered
    j = a.judgement
    assert j.verdict is Verdict.FAIL
    assert j.cause.startswith("the twin's p1_bar misses ") and \
        "the comparison would judge part of the knock" in j.cause, j.cause
    whole = analyse(rewrite(one_knock, tmp_path / "whole.mcap"))
    assert whole.judgement.verdict is Verdict.PASS, whole.judgement.cause


def test_a_capture_shorter_than_the_knock_window_is_refused_or_never_pass(tmp_path):
    shipped = Path(load_plan().origin).read_text()
    short = tmp_path / "short.toml"
    assert "post_trigger_s = 0.25" in shipped
    short.write_text(shipped.replace("post_trigger_s = 0.25", "post_trigger_s = 0.1"))
    with pytest.raises(PlanError) as e:
        load_plan(short)
    assert str(e.value).startswith(f"{short}: windows.post_trigger_s: 0.1 s is shorter "
                                   "than the knock window the analysis measures on (0.25 s)")
    # a plan built in code (or a recording from elsewhere) is judged on what it covers
    plan = first_case(post_trigger_s=0.05, release_wait_s=0.05)
    r = run(plan, load_rig_config("sim").with_sim(speed="max"), tmp_path / "o",
            report=False, rrd=False, catalogue=False)
    assert r.verdict.verdict is Verdict.FAIL, r.verdict.line()
    assert "not the knock window (-20 .. +250 ms): the final pressure and the settling " \
           "time cannot be measured on it" in r.verdict.cause, r.verdict.cause


def _x_samples_nan(key, ch):
    return np.full(len(ch), np.nan, np.float32) if key == "daq/x_mm" else ch.values


def test_calibration_refuses_what_the_report_would_not_judge(tmp_path, one_knock):
    from analysis.calibrate import CalibrationError, load_target

    load_target(str(one_knock))                      # a whole, unclipped knock
    with recordings.open(one_knock) as rec:
        peak = float(rec.read_window(-1e9, 1e9)["daq/p2v_bar"].values.max())
    clipped = declared_p2v_full_scale(one_knock, tmp_path / "clipped.mcap", peak - 1.0, True)
    with pytest.raises(CalibrationError, match=r"clipped\.mcap: p2v_bar clipped: "):
        load_target(str(clipped))
    tripped = rewrite(one_knock, tmp_path / "tripped.mcap", end_metadata={
        "status": "interlock", "cause": "over-pressure: p2v_bar = 91.0 bar"})
    with pytest.raises(CalibrationError, match=r"tripped\.mcap: the recording ended early "
                                               r"\(interlock: over-pressure"):
        load_target(str(tripped))
    holed = rewrite(one_knock, tmp_path / "holed.mcap", values=_x_samples_nan)
    with pytest.raises(CalibrationError, match=r"holed\.mcap: measured x_mm: \d+ of \d+ "
                                               r"samples in the knock window are not finite"):
        load_target(str(holed))
    no_x = rewrite(one_knock, tmp_path / "no_x.mcap",
                   keep=lambda key, ch: np.full(len(ch), key != "daq/x_mm"))
    with pytest.raises(CalibrationError, match=r"no_x\.mcap: no measured x_mm in the knock "
                                               r"window"):
        load_target(str(no_x))


def test_the_catalogue_keeps_a_clipped_knocks_verdict_not_its_features(tmp_path, one_knock):
    from analysis.catalogue import Catalogue

    with recordings.open(one_knock) as rec:
        peak = float(rec.read_window(-1e9, 1e9)["daq/p2v_bar"].values.max())
    folder = tmp_path / "recs"
    folder.mkdir()
    # two knocks (of two runs: one knock is catalogued once, whatever files hold it)
    declared_p2v_full_scale(one_knock, folder / "clipped.mcap", peak - 1.0, True,
                            run_uid="clipped-run")
    declared_p2v_full_scale(one_knock, folder / "whole.mcap", 100.0, False,
                            run_uid="whole-run")
    with Catalogue(f"sqlite:///{tmp_path / 'cat.sqlite'}") as cat:
        assert cat.ingest([folder]) == (2, 0, [], [], [])
        rows = {Path(r["recording_path"]).name: r for r in cat.knocks("sim:R900-0001")}
    assert rows["clipped.mcap"]["verdict"] == "FAIL"
    assert rows["clipped.mcap"]["p2v_max_bar"] is None        # not a measurement
    assert rows["whole.mcap"]["verdict"] == "PASS"
    assert rows["whole.mcap"]["p2v_max_bar"] == pytest.approx(peak, abs=0.5)


def test_a_run_that_does_not_say_what_it_planned_never_fills_another_runs_gap(
        tmp_path, one_knock):
    from analysis.report import write_report

    with recordings.open(one_knock) as rec:
        md = dict(rec.metadata["prvbench.run"])
    folder = tmp_path / "recs"
    folder.mkdir()
    # run A planned two knocks of the case and recorded one; run B (an older recording
    # without planned_cases) recorded the case's second repetition
    rewrite(one_knock, folder / "a_r1.mcap", run_metadata={
        **md, "run_uid": "A", "planned_cases": {"V105_q10": 2}, "planned_knocks": 2})
    b = {k: v for k, v in md.items() if k not in ("planned_cases", "planned_knocks")}
    rewrite(one_knock, folder / "b_r2.mcap", run_metadata={**b, "run_uid": "B",
                                                           "repetition": 2})
    write_report([folder], tmp_path / "rep")
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("INCOMPLETE", 2, 3)
    assert s["verdict_cause"] == "case V105_q10: 1 of 3 planned knocks of case V105_q10 " \
                                 "did not run"


# -- a signal a tolerance needs, missing or not finite ---------------------------------
@pytest.mark.parametrize("how", ["no x channel", "x channel empty", "no twin x",
                                 "x not on p2V's clock"])
def test_a_knock_without_the_spool_displacement_is_never_pass(tmp_path, one_knock, how):
    """The plan's tolerances t_x_zero_s and x_max_mm are judged on x: a recording without
    it PASSed on its pressures alone (no channel), or crashed the report (no samples)."""
    every = lambda key, ch: np.ones(len(ch), bool)   # noqa: E731
    kw = {"no x channel": {"without": ("daq/x_mm",)},
          "x channel empty": {"keep": lambda key, ch: every(key, ch) & (key != "daq/x_mm")},
          "no twin x": {"without": ("twin/x_mm",)},
          "x not on p2V's clock": {"keep": lambda key, ch: every(key, ch) if key !=
                                   "daq/x_mm" else np.arange(len(ch)) % 2 == 0}}[how]
    a = analyse(rewrite(one_knock, tmp_path / "x.mcap", **kw))
    j = a.judgement
    assert j.verdict is Verdict.FAIL, j.cause
    assert j.cause.endswith("the plan's tolerances t_x_zero_s, x_max_mm cannot be judged"), \
        j.cause
    assert ("twin x_mm" if how == "no twin x" else "measured x_mm") in j.cause
    # the pressures alone would pass: it is x, and only x, that is not judged
    assert all(a.feature_errors[n]["passed"] for n in ("p2v_max_bar", "p2e_bar"))


def test_a_twin_channel_with_no_samples_in_the_window_is_never_pass(tmp_path, one_knock):
    """The twin's x_rv (no tolerance judges it) recorded, but none of it in the knock
    window: the twin lost that signal. Stop 22 called it a gap; this stop's filter of
    empty channels made that branch dead and the knock read PASS."""
    a = analyse(rewrite(one_knock, tmp_path / "xrv.mcap",
                        keep=lambda key, ch: np.full(len(ch), key != "twin/x_rv_mm")))
    assert a.judgement.verdict is Verdict.FAIL
    assert a.judgement.cause == "no twin samples of x_rv_mm in the knock window"


@pytest.mark.parametrize("key", ["daq/x_mm", "daq/p2v_bar", "twin/p2v_bar"])
def test_samples_that_are_not_finite_are_never_pass(tmp_path, one_knock, key):
    with recordings.open(one_knock) as rec:
        tk = next(e for e in rec.events if e.kind == "knock_detected").data["t_knock_s"]

    def holed(k, ch):
        v = ch.values.copy()
        if k == key:
            v[(ch.t_s > tk) & (ch.t_s < tk + 0.003)] = np.nan    # 3 ms of NaN
        return v
    holed_file = rewrite(one_knock, tmp_path / "nan.mcap", values=holed)
    with warnings.catch_warnings():
        warnings.simplefilter("error")     # no numpy warning reaches the report's user
        a = analyse(holed_file)
    j = a.judgement
    whose, name = key.split("/")
    assert j.verdict is Verdict.FAIL
    assert j.cause.startswith(f"{'twin' if whose == 'twin' else 'measured'} {name}: ") and \
        "samples in the knock window are not finite (NaN or inf)" in j.cause, j.cause


def test_a_tolerance_one_side_lacks_is_not_evaluated_never_passed():
    from analysis.compare import feature_errors
    from analysis.verdict import knock_verdict

    tol = {"p2v_max_bar": 5.0, "t_relief_start_s": 0.003}
    done = {"status": "complete"}
    # the twin went into relief mode, the valve did not: not a pass of the others
    one = feature_errors({"p2v_max_bar": 58.0, "t_relief_start_s": float("nan")},
                         {"p2v_max_bar": 59.0, "t_relief_start_s": 0.008}, tol)
    assert one["t_relief_start_s"]["passed"] is None
    j = knock_verdict(done, [], one)
    assert j.verdict is Verdict.FAIL
    assert j.cause == "tolerance not evaluated: t_relief_start_s (measured nan, twin " \
                      "0.008 s)", j.cause
    # neither went into relief mode: they agree
    both = feature_errors({"p2v_max_bar": 58.0, "t_relief_start_s": float("nan")},
                          {"p2v_max_bar": 59.0, "t_relief_start_s": float("nan")}, tol)
    assert both["t_relief_start_s"]["passed"] is True
    assert knock_verdict(done, [], both).verdict is Verdict.PASS
    # a failed tolerance keeps its line first and names the one not evaluated too
    bad = {**one, "p2v_max_bar": {**one["p2v_max_bar"], "error": 9.0, "passed": False}}
    assert knock_verdict(done, [], bad).cause == (
        "tolerance failed: p2v_max_bar error 9 exceeds 5 bar (measured 58, twin 59); not "
        "evaluated: t_relief_start_s (measured nan, twin 0.008 s)")


def test_the_report_of_a_knock_without_x_fails_it_naming_the_file(tmp_path, one_knock):
    folder = tmp_path / "recs"
    folder.mkdir()
    rewrite(one_knock, folder / "fig4_V105_q10_r1.mcap",
            keep=lambda key, ch: np.full(len(ch), key != "daq/x_mm"))
    r = cli_in_process("report", folder, "-o", tmp_path / "rep")
    assert r.returncode == 1, r.stderr                 # FAIL, not a traceback
    assert "Traceback" not in r.stderr
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith("verdict: FAIL: 1/1 knocks; case V105_q10: r1: no measured "
                           "x_mm in the knock window"), last


def _rig_without(tmp_path: Path, channel: str) -> Path:
    """The shipped simulated rig with one DAQ channel's table removed, as a user's rig
    file without that transducer."""
    text = SHIPPED_RIG.read_text()
    start = text.index(f'[[daq.channels]]\nname = "{channel}"')
    nxt = text.find("[[daq.channels]]", start + 1)
    end = nxt if nxt > 0 else text.index("\n[", start + 1) + 1     # the last channel
    path = tmp_path / f"no_{channel}.toml"
    path.write_text(text[:start] + text[end:])
    return path


def test_a_rig_without_a_channel_the_bench_or_plan_needs_is_refused_before_the_run(
        tmp_path):
    """A rig without the spool's LVDT ran until the twin read x (a traceback with the
    pump on); one without p2V would have run the knock with no over-pressure interlock."""
    from drivers.errors import ConfigError

    no_x = _rig_without(tmp_path, "x_mm")
    out = tmp_path / "run"
    for args in (("plan", "check", "fig4", "--rig", no_x),
                 ("run", "--rig", no_x, "--speed", "max", "--yes", "--no-catalogue",
                  "--out", out)):
        r = cli_in_process(*args)
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip() == (
            f"prvbench: error: {no_x}: daq.channels: no channel x_mm: the twin alongside "
            f"and the plan's tolerances t_x_zero_s, x_max_mm ({load_plan().origin}) need "
            "it; the rig has knock_line_v, p1_bar, p2v_bar, x_rv_mm"), r.stderr
    assert not out.exists()
    with pytest.raises(ConfigError, match=r"no channel p2v_bar: the over-pressure interlock, "
                                          r"the twin alongside and the plan's tolerances "
                                          r"p2v_max_bar, p2e_bar, settled_s, rmse_p2v_bar "):
        run("fig4", load_rig_config(_rig_without(tmp_path, "p2v_bar")), out)
    assert not out.exists()
    # a plan that judges nothing on x_rv still needs it: the twin alongside compares it
    with pytest.raises(ConfigError, match=r"no channel x_rv_mm: the twin alongside needs "
                                          r"it;"):
        run("fig4", load_rig_config(_rig_without(tmp_path, "x_rv_mm")), out)
    # without the knock line read back, every run stopped at its first knock, the pump
    # on and the pressures steady: "knock not detected on knock_line_v"
    with pytest.raises(ConfigError, match=r"no channel knock_line_v: the knock's detection "
                                          r"and timing \(the knock line read back\) needs "
                                          r"it; the rig has p1_bar, p2v_bar, x_mm, x_rv_mm"):
        run("fig4", load_rig_config(_rig_without(tmp_path, "knock_line_v")), out)
    assert not out.exists()
    run_check = cli_in_process("plan", "check", "fig4", "--rig", SHIPPED_RIG)
    assert run_check.returncode == 0 and run_check.stdout.strip().endswith("ok")


def test_an_unreadable_recording_is_not_a_planned_knock_of_its_own(tmp_path, one_knock):
    """A run of two planned knocks whose second recording is cut off (a full disk, a
    kill) read 'INCOMPLETE: 1/3 knocks': the damaged file counted as a third plan."""
    from analysis.report import write_report

    with recordings.open(one_knock) as rec:
        md = dict(rec.metadata["prvbench.run"])
    folder = tmp_path / "recs"
    folder.mkdir()
    rewrite(one_knock, folder / "fig4_V105_q10_r1.mcap", run_metadata={
        **md, "planned_cases": {"V105_q10": 2}, "planned_knocks": 2})
    second = rewrite(one_knock, tmp_path / "r2.mcap", run_metadata={
        **md, "repetition": 2, "planned_cases": {"V105_q10": 2}, "planned_knocks": 2})
    data = second.read_bytes()
    (folder / "fig4_V105_q10_r2.mcap").write_bytes(data[: len(data) // 2])
    write_report([folder], tmp_path / "rep")
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("INCOMPLETE", 1, 2)
    assert s["verdict_cause"] == "case V105_q10: 1 of 2 planned knocks of case V105_q10 " \
                                 "did not run"
    assert [Path(p["recording"]).name for p in s["problems"]] == ["fig4_V105_q10_r2.mcap"]
    assert s["problems"][0]["problem"].startswith("cannot read the recording: ")


def test_a_knock_that_ran_is_never_reported_as_one_that_did_not(tmp_path):
    """A run folder whose second recording is cut off read 'INCOMPLETE: ... 1 of 2
    planned knocks did not run', though run.json lists the knock and its file: the
    technician was sent to look for a knock that never fired. The case's cause now names
    the file and its damage; a recording deleted from the folder is named as missing."""
    from analysis.report import write_report

    out = tmp_path / "run"
    r = run(first_case(2), load_rig_config("sim").with_sim(speed="max"), out, report=False,
            rrd=False)
    assert r.verdict.verdict is Verdict.PASS, r.verdict.line()
    second = out / "fig4_V105_q10_r2.mcap"
    data = second.read_bytes()
    second.write_bytes(data[: len(data) // 2])
    # the run's own judgement at its end (a file cut by a full disk) says the same
    from bench.run import _judge

    _judge(first_case(2), r)
    assert r.verdict.verdict is Verdict.INCOMPLETE and r.verdict.cause.startswith(
        "case V105_q10: r2: cannot read the recording: "), r.verdict.cause
    write_report([out], tmp_path / "rep")
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("INCOMPLETE", 1, 2)
    assert s["verdict_cause"].startswith(
        "case V105_q10: r2: cannot read the recording: "), s["verdict_cause"]
    assert "no closing magic" in s["verdict_cause"] and "did not run" not in s["verdict_cause"]
    rec2 = next(x for x in s["recordings"] if x["path"].endswith("_r2.mcap"))
    assert (rec2["case_id"], rec2["repetition"], rec2["verdict"]) == ("V105_q10", 2,
                                                                      "INCOMPLETE")

    # recovered under another name, the cut file removed: the recovered recording holds
    # the knock (its own cause), and the name run.json lists is no problem of its own
    from recordings.recovery import recover

    recover(second, out / "fig4_V105_q10_r2_recovered.mcap")
    second.unlink()
    write_report([out], tmp_path / "rep")
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("INCOMPLETE", 1, 2)
    assert s["verdict_cause"].startswith("case V105_q10: r2: "), s["verdict_cause"]
    assert "missing" not in s["verdict_cause"] and "did not run" not in s["verdict_cause"]
    assert not any("is missing" in p["problem"] for p in s["problems"])

    (out / "fig4_V105_q10_r2_recovered.mcap").unlink()
    write_report([out], tmp_path / "rep")
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert (s["verdict"], s["knocks_done"], s["knocks_planned"]) == ("INCOMPLETE", 1, 2)
    assert s["verdict_cause"] == (
        "case V105_q10: r2: the recording is missing: run.json lists fig4_V105_q10_r2.mcap "
        f"for case V105_q10 r2 (a knock the run recorded), and {out} has no such file")
    assert s["n_recordings"] == 1 and len(s["recordings"]) == 1
    assert [Path(p["recording"]).name for p in s["problems"]] == ["fig4_V105_q10_r2.mcap"]


DAMAGED_RECORDS = {
    "cut off": lambda text: text[: len(text) // 2],
    "not an object": lambda text: "[" + text + "]",
    "no end": lambda text: json.dumps({k: v for k, v in json.loads(text).items()
                                       if k != "end"}),
    "end without a status": lambda text: json.dumps({**json.loads(text), "end": {}}),
    # fields it reads that are not what bench.run writes: a traceback (exit 70) before
    "planned not a count": lambda text: json.dumps({**json.loads(text),
                                                    "planned": {"V105_q10": "x"}}),
    "a knock without its case": lambda text: json.dumps({**json.loads(text), "knocks": [
        {k: v for k, v in kn.items() if k != "case_id"} for kn in json.loads(text)["knocks"]]}),
    "a tolerance not a number": lambda text: json.dumps({**json.loads(text), "tolerances": {
        **json.loads(text)["tolerances"], "p2v_max_bar": "5"}}),
}


@pytest.mark.parametrize("damage", DAMAGED_RECORDS)
def test_a_damaged_run_record_is_said_and_its_run_never_passes(tmp_path, one_knock, damage):
    """A run writes run.json once, whole, at its end: one that does not read, or says no
    end, was damaged since, and how the run ended (a trip after its last knock) is not
    known. The report and the catalogue took such a folder for recordings without a
    record, without a word: its knocks alone read PASS."""
    import shutil

    from analysis.catalogue import Catalogue
    from analysis.report import write_report

    folder = tmp_path / "run"
    shutil.copytree(one_knock.parent, folder)
    write_report([folder], tmp_path / "intact")          # the run as it ended: PASS
    assert json.loads((tmp_path / "intact" / "summary.json").read_text())["verdict"] == "PASS"
    record = folder / "run.json"
    record.write_text(DAMAGED_RECORDS[damage](record.read_text()))
    write_report([folder], tmp_path / "rep")
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert s["verdict"] == "INCOMPLETE", s["verdict_cause"]
    assert s["verdict_cause"].startswith(f"{record}: the run record")
    assert "how that run ended is not known" in s["verdict_cause"]
    assert [Path(p["recording"]).name for p in s["problems"]] == ["run.json"]
    with Catalogue(f"sqlite:///{tmp_path / 'c.sqlite'}") as cat:
        got = cat.ingest([folder])
        assert (got.added, got.unreadable) == (1, [])
        assert [(Path(p).name, why.startswith("the run record")) for p, why in
                got.damaged_records] == [("run.json", True)]
        (row,) = cat.runs()
        assert row["verdict"] == "INCOMPLETE" and "not known" in row["cause"], row
    r = cli_in_process("catalogue", "ingest", str(folder), "--catalogue",
                       f"sqlite:///{tmp_path / 'c2.sqlite'}")
    assert r.returncode == 1 and f"{record}: the run record" in r.stderr, r.stderr
    assert "its run is catalogued INCOMPLETE" in r.stderr


def _written_again(offset_bar: float):
    """``also`` for rewrite: every measured channel around p2V's peak written a second
    time, ``offset_bar`` added to p2V (0: the same blocks repeated, as a copy or merge
    tool does; p2V alone written twice was a FAIL: its sample count was not p1's)."""
    def also(out, handles, chans):
        at = int(np.argmax(chans["daq/p2v_bar"].values))
        part = slice(max(at - 40, 0), at + 40)
        for key, ch in chans.items():
            if key.startswith("daq/"):
                out.write_block(handles[key], int(ch.index[part][0]), ch.values[part] +
                                (offset_bar if key == "daq/p2v_bar" else 0.0))
    return also


def test_samples_recorded_twice_are_read_once_or_refused_never_both(tmp_path, one_knock):
    """A recording holding some of p2V's samples twice was read with both, its time
    running backwards in the knock window, and analysed so (a PASS with p2V 3 bar off
    in its peak's 80 samples, every channel written twice). The same samples
    repeated are read once (nothing in doubt); other values for the same samples are a
    RecordingError naming the channel and the samples: the knock is INCOMPLETE in the
    report, and `recordings check` says so (no recovery can choose the measurement)."""
    base = analyse(one_knock)
    same = rewrite(one_knock, tmp_path / "repeat.mcap", also=_written_again(0.0))
    with recordings.open(same) as a, recordings.open(one_knock) as b:
        for key, ch in b.channels.items():
            assert np.array_equal(a.channels[key].index, ch.index), key
            assert np.array_equal(a.channels[key].values, ch.values), key
    again = analyse(same)
    assert again.judgement.verdict is Verdict.PASS
    assert again.features == base.features
    other = rewrite(one_knock, tmp_path / "twice.mcap", also=_written_again(3.0))
    with pytest.raises(recordings.RecordingError, match=r"twice\.mcap: /daq/p2v_bar: samples"
                       r" \d+ \.\. \d+ are recorded twice with different values"):
        recordings.open(other).channels  # noqa: B018
    check = cli_in_process("recordings", "check", str(other))
    assert check.returncode == 1 and "INCOMPLETE" in check.stdout
    assert "/daq/p2v_bar: samples " in check.stdout and "recover with" not in check.stdout
    said = cli_in_process("recordings", "check", str(same))
    assert said.returncode == 0 and "complete" in said.stdout
    assert "samples written more than once, the same values each time (read once; a copy " \
        "or merge tool repeated them): /daq/" in said.stdout and "/daq/p2v_bar 80" in \
        said.stdout, said.stdout
    info = " ".join(cli_in_process("recordings", "info", str(same)).stdout.split())
    assert "note: samples written more than once, the same values each time" in info and \
        "/daq/p2v_bar 80" in info, info
    for cmd in ("check", "info"):
        assert "more than once" not in cli_in_process("recordings", cmd,
                                                      str(one_knock)).stdout
    rep = cli_in_process("report", str(other), "--out", str(tmp_path / "rep"))
    assert rep.returncode != 0 and "PASS" not in rep.stdout.replace("verdict: ", ""), rep.stdout
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert s["verdict"] == "INCOMPLETE", s["verdict"]
    assert "recorded twice with different values" in json.dumps(s)
