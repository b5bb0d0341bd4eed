"""A report tolerance no knock could fail judges nothing: `p2v_max_bar = 5000` in a plan
passed every knock of every valve (the comparison reads |error| + U95 <= tolerance), so
the run read PASS whatever the valve did. Such a tolerance is refused where it is given
(the plan, the plan on its rig) and never read as a pass where it arrives unchecked (a
recording's own tolerances, a tolerance handed to the analysis)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from analysis.feature_specs import TIME_REACH_S, unfailable_tolerances
from analysis.knock import analyse
from analysis.verdict import Verdict
from bench.plan import PlanError, load_plan, parse_plan
from bench.plan_on_rig import check_plan_on_rig
from bench.run import run
from drivers.config import load_rig_config
from drivers.errors import ConfigError
from tests.cli_helpers import cli_in_process
from tests.plan_helpers import first_case

FIG4_TEXT = Path(load_plan().origin).read_text(encoding="utf-8")


def fig4_with(**report) -> dict:
    data = tomllib.loads(FIG4_TEXT)
    data["report"] = {**data["report"], **report}
    return data


@pytest.mark.parametrize(("name", "value", "why"), [
    ("p2v_max_bar", 5000.0, r"reads p2v_bar up to 90 bar \(interlocks\.p2v_max_bar"),
    ("rmse_p1_bar", 120.0, r"reads p1_bar up to 120 bar \(interlocks\.p1_max_bar"),
    ("settled_s", 0.3, r"inside the knock window \(-0\.02 \.\. 0\.25 s\)"),
])
def test_a_plan_tolerance_that_could_never_fail_is_refused_naming_it(name, value, why):
    with pytest.raises(PlanError) as e:
        parse_plan(fig4_with(**{name: value}), "edited.toml")
    msg = str(e.value)
    assert msg.startswith(f"edited.toml: report.{name}: {value:g} ")
    assert "could never fail" in msg and re.search(why, msg)


def test_a_plan_tolerance_just_inside_its_reach_is_kept():
    """The bound is the reach itself, not a guess at a sensible tolerance: a wide one
    that a knock could still fail is the plan's to choose."""
    plan = parse_plan(fig4_with(p2v_max_bar=89.0, settled_s=TIME_REACH_S * 0.99),
                      "wide.toml")
    assert plan.tolerances["p2v_max_bar"] == 89.0


def test_a_tolerance_as_wide_as_its_transducer_reads_is_refused_on_the_rig():
    """x has no interlock; its reach is what its transducer reads on this rig (the
    shipped rig's LVDT: -2 .. 2 mm less the rail margin)."""
    rig = load_rig_config("sim")
    wide = parse_plan(fig4_with(x_max_mm=30.0), "wide_x.toml")   # no rig: not known yet
    with pytest.raises(ConfigError) as e:
        check_plan_on_rig(wide, rig)
    msg = str(e.value)
    assert msg.startswith("wide_x.toml: report.x_max_mm: 30 mm could never fail: x_mm reads "
                          "-1.99 .. 1.99 mm")
    assert f"{rig.origin}: daq.channels x_mm" in msg
    check_plan_on_rig(parse_plan(fig4_with(x_max_mm=3.9), "x.toml"), rig)   # 3.9 < 3.98


def test_every_unfailable_tolerance_is_said_at_once():
    lines = unfailable_tolerances({"settled_s": 1.0, "t_x_zero_s": 0.001, "x_max_mm": 9.0,
                                   "p2e_bar": 1.5},
                                  {"x_mm": (4.0, "x reads -2 .. 2 mm")})
    assert [ln.split(":")[0] for ln in lines] == ["settled_s", "x_max_mm"]


def test_the_cli_refuses_such_a_plan_before_the_rig_is_touched(tmp_path):
    plan = tmp_path / "wide.toml"
    text = FIG4_TEXT.replace("x_max_mm = 0.08", "x_max_mm = 30.0")
    assert text != FIG4_TEXT
    plan.write_text(text)
    out = tmp_path / "out"
    r = cli_in_process("run", plan, "--speed", "max", "--yes", "--no-catalogue", "-o", out)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "report.x_max_mm: 30 mm could never fail" in r.stderr
    assert not list(tmp_path.rglob("*.mcap")) and "PASS" not in r.stdout + r.stderr


@pytest.fixture(scope="module")
def one_knock(tmp_path_factory):
    r = run(first_case(1), load_rig_config("sim").with_sim(speed="max"),
            tmp_path_factory.mktemp("unfailable"), report=False, rrd=False, catalogue=False)
    assert r.outcome == "done"
    return r.recordings[0]


def test_a_knock_judged_on_a_tolerance_it_could_not_fail_is_never_a_pass(one_knock):
    """The recording's own tolerances are the plan's; one handed to the analysis (or a
    recording's, edited) that no reading of its transducers could fail is a problem."""
    assert analyse(one_knock).judgement.verdict is Verdict.PASS   # the same knock, judged
    a = analyse(one_knock, tolerances={"x_max_mm": 5.0})
    assert a.judgement.verdict is not Verdict.PASS
    assert any(p.startswith("tolerance x_max_mm: 5 mm could never fail: x_mm reads -1.99 .. "
                            "1.99 mm (the recording's calibration") for p in a.problems)
    a = analyse(one_knock, tolerances={"t_x_zero_s": 0.5})
    assert a.judgement.verdict is not Verdict.PASS and "t_x_zero_s: 0.5 s" in a.judgement.cause


def test_the_report_with_such_a_plan_does_not_pass(one_knock, tmp_path):
    """`prvbench report --plan` with a plan that could only be checked on a rig (x has no
    interlock): the recording's calibration shows the tolerance judges nothing."""
    plan = tmp_path / "wide.toml"
    plan.write_text(FIG4_TEXT.replace("x_max_mm = 0.08", "x_max_mm = 30.0"))
    r = cli_in_process("report", one_knock, "--plan", plan, "-o", tmp_path / "rep")
    assert r.returncode != 0
    verdict = [ln for ln in r.stdout.splitlines() if ln.startswith("verdict:")]
    assert verdict and not verdict[0].startswith("verdict: PASS"), r.stdout
    assert "x_max_mm: 30 mm could never fail" in r.stdout


def test_the_shipped_plan_judges_on_every_tolerance():
    plan = load_plan()
    for rig in ("sim", "ni"):
        check_plan_on_rig(plan, load_rig_config(rig))


def _ni_rig_with(tmp_path, channel: str, transducer: str | None):
    """The shipped NI rig with ``channel``'s [transducer] replaced by ``transducer``
    (TOML inline table) or left out (None)."""
    from tests.rig_helpers import ni_rig

    rig = ni_rig(tmp_path)
    out, current = [], None
    for line in Path(rig.origin).read_text().splitlines():
        if line.startswith("name = "):
            current = line.split('"')[1]
        if line.startswith("transducer =") and current == channel:
            if transducer is None:
                continue
            line = f"transducer = {transducer}"
        out.append(line)
    path = tmp_path / f"{channel}_bare.toml"
    path.write_text("\n".join(out) + "\n")
    return load_rig_config(path)


@pytest.mark.parametrize(("channel", "transducer", "refused"), [
    ("p2v_bar", None, "p2v_max_bar, p2e_bar, settled_s"),        # left out
    ("x_mm", "{ gain_u95 = 0.0, offset_u95_v = 0.0 }", "t_x_zero_s, x_max_mm"),  # zeros
    # an offset alone: the p1 swing is a span, its offset cancels, its gain is not stated
    ("p1_bar", "{ offset_u95_v = 0.01 }", "p1_swing_bar"),
])
def test_a_real_rig_transducer_taken_as_exact_cannot_judge_a_tolerance(tmp_path, channel,
                                                                       transducer, refused):
    """A lab's rig file without a transducer's uncertainty judged its knocks with a guard
    band of 0: a PASS the transducer alone could have made. Refused on a rig that
    measures a valve, naming the channel and the tolerances, before anything runs."""
    rig = _ni_rig_with(tmp_path, channel, transducer)
    with pytest.raises(ConfigError) as e:
        check_plan_on_rig(load_plan(), rig)
    assert str(e.value) == (
        f"{rig.origin}: daq.channels {channel} [transducer]: no uncertainty stated "
        f"(gain_u95, offset_u95_v{'' if channel == 'p1_bar' else ', bandwidth_hz'} 0 or not "
        f"given), so the plan's tolerance{'' if ',' not in refused else 's'} {refused} "
        f"({load_plan().origin}) cannot be proven met: no transducer is exact; enter its "
        "certificate's and datasheet's uncertainty")
    plan = load_plan()                       # without those tolerances: nothing to prove
    keep = {k: v for k, v in plan.tolerances.items() if k not in refused.split(", ")}
    from dataclasses import replace

    check_plan_on_rig(replace(plan, tolerances=keep), rig)


def test_the_simulated_rig_and_a_replay_judge_software_with_exact_transducers_too():
    """The simulated rig's verdict, and a replay's, is about the software and the twin,
    not a valve (the calibration tests run the rig with ideal datasheets): not refused;
    the same rig file as a valve's rig is."""
    from dataclasses import replace

    from drivers.config import TransducerSpec

    sim = load_rig_config("sim")
    ideal = replace(sim, channels=tuple(replace(c, transducer=TransducerSpec())
                                        for c in sim.channels))
    check_plan_on_rig(load_plan(), ideal)
    check_plan_on_rig(load_plan(), replace(ideal, backend="replay"))
    with pytest.raises(ConfigError, match=r"daq\.channels p1_bar \[transducer\]: no "):
        check_plan_on_rig(load_plan(), replace(ideal, backend="nidaqmx"))


def test_the_cli_says_which_transducer_states_no_uncertainty(tmp_path):
    rig = _ni_rig_with(tmp_path, "p2v_bar", None)
    r = cli_in_process("plan", "check", "fig4", "--rig", rig.origin)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "daq.channels p2v_bar [transducer]: no uncertainty stated" in r.stderr
