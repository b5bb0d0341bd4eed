"""Strict inputs: plans, rig configs and parameter files refuse misspelt tables and keys
(naming the closest known one), wrong types, NaN/inf/huge numbers and lists where tables
belong, each with the file and key path; property-based fuzzing of the loaders."""

from __future__ import annotations

import copy
import math
import tomllib
from importlib import resources

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import bench
import drivers
from bench.plan import PlanError, parse_plan
from drivers.config import ConfigError, parse_rig_config
from prvbench.errors import PrvbenchError
from sim.parameters import ParameterError, parse_parameters
from tests.cli_process import cli_run


def shipped(package: str, name: str) -> dict:
    return tomllib.loads((resources.files(package) / "data" / name).read_text())


PLAN = shipped("bench", "fig4.toml")
RIG = shipped("drivers", "sim_rig.toml")
PARAMS = shipped("sim", "fig2_parameters.toml")


def edited(base: dict, edit) -> dict:
    d = copy.deepcopy(base)
    edit(d)
    return d


def rename(d: dict, old: str, new: str) -> None:
    d[new] = d.pop(old)


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda d: rename(d, "interlocks", "interlock"),
     "p.toml: interlock: unknown key; did you mean 'interlocks'?"),
    (lambda d: rename(d, "windows", "window"),
     "p.toml: window: unknown key; did you mean 'windows'?"),
    (lambda d: rename(d, "report", "reports"),
     "p.toml: reports: unknown key; did you mean 'report'?"),
    (lambda d: rename(d, "steady_state", "steady"),
     "p.toml: steady: unknown key; did you mean 'steady_state'?"),
    (lambda d: rename(d["defaults"], "repetitions", "repetitionz"),
     "p.toml: defaults.repetitionz: unknown key; did you mean 'repetitions'?"),
    (lambda d: d.update(bogus_key=1), "p.toml: bogus_key: unknown key"),
    (lambda d: d["plan"].update(volume_cm3=105), "p.toml: plan.volume_cm3: unknown key"),
    (lambda d: d["cases"][1].update(volume=250), "p.toml: cases[1].volume: unknown key; did "
                                                 "you mean 'volume_cm3'?"),
    (lambda d: d["report"].update(p2v_maxx_bar=5.0),
     "p.toml: report.p2v_maxx_bar: unknown key; did you mean 'p2v_max_bar'?"),
    (lambda d: d.update(plan=[1, 2]), "p.toml: plan: expected a table, got list [1, 2]"),
    (lambda d: d.update(defaults=[1, 2]), "p.toml: defaults: expected a table"),
    (lambda d: d.update(cases=[1, 2]), "p.toml: cases[0]: expected a table"),
    (lambda d: d["cases"][0].update(volume_cm3="big"),
     "p.toml: cases[0].volume_cm3: expected a number, got str 'big'"),
    (lambda d: d["defaults"].update(repetitions=True),
     "p.toml: defaults.repetitions: expected an integer, got bool True"),
    (lambda d: d["interlocks"].update(p2v_max_bar=19.0),
     "p.toml: interlocks.p2v_max_bar: 19 bar would trip at case V105_q10's steady p2V"),
    # no [report], or an empty one: `plan check` said "ok", every run of it read FAIL
    (lambda d: d.pop("report"), "p.toml: report: no tolerances: each knock is judged on "
                                "them (measured vs twin), so a run of this plan could never "
                                "PASS"),
    (lambda d: d.update(report={}), "p.toml: report: no tolerances"),
])
def test_plan_mistakes_are_named(edit, expected):
    with pytest.raises(PlanError) as e:
        parse_plan(edited(PLAN, edit), "p.toml")
    assert expected in str(e.value)


@pytest.mark.parametrize("where", ["plan.name", "cases[1].id"])
@pytest.mark.parametrize("name", ["../up", "a/b", ".hidden", "a b", "c:d*?", "", "x" * 65])
def test_a_name_that_names_files_is_a_file_name(where, name):
    """A plan's name and its case ids name the recordings, the .rrd and the figures: a
    '../' once wrote a run's recordings beside its output folder, not in it."""
    def named(value: str):
        def edit(d):
            (d["plan"] if where == "plan.name" else d["cases"][1]).update(
                {where.rsplit(".", 1)[-1]: value})
        return edited(PLAN, edit)

    with pytest.raises(PlanError) as e:
        parse_plan(named(name), "p.toml")
    assert str(e.value).startswith(f"p.toml: {where}: must be 1-64 letters, digits, ")
    assert repr(name) in str(e.value)
    for fine in ("V999_q10", "fig4.b-2", "x" * 64):
        parse_plan(named(fine), "p.toml")


# every numeric field family of a plan, with each non-finite or absurd value
PLAN_NUMBERS = [("cases", 0, "volume_cm3"), ("cases", 0, "q20_lpm"), ("defaults", "p10_bar"),
                ("defaults", "p20_bar"), ("windows", "post_trigger_s"),
                ("windows", "knock_detect_timeout_s"), ("steady_state", "hold_s"),
                ("steady_state", "timeout_s"), ("steady_state", "band_p2v_bar"),
                ("interlocks", "p1_max_bar"), ("interlocks", "heartbeat_grace_s"),
                ("report", "p2e_bar")]
BAD_NUMBERS = [math.nan, math.inf, -math.inf, 1e300]


def _set(d: dict, path: tuple, value) -> None:
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value


def _key(path: tuple) -> str:
    out = ""
    for k in path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else k)
    return out


@pytest.mark.parametrize("path", PLAN_NUMBERS, ids=_key)
@pytest.mark.parametrize("value", BAD_NUMBERS, ids=repr)
def test_every_plan_number_must_be_finite_and_in_range(path, value):
    with pytest.raises(PlanError) as e:
        parse_plan(edited(PLAN, lambda d: _set(d, path, value)), "p.toml")
    assert str(e.value).startswith(f"p.toml: {_key(path)}: must be ")


def test_volume_nan_is_refused_at_load_naming_the_file(tmp_path):
    f = tmp_path / "plan.toml"
    f.write_text((resources.files("bench") / "data" / "fig4.toml").read_text().replace(
        "volume_cm3 = 105.0", "volume_cm3 = nan", 1))
    r = cli_run("run", str(f), "--out",
                str(tmp_path / "out"), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"{f}: cases[0].volume_cm3: must be a finite number, got nan" in r.stderr
    assert not (tmp_path / "out").exists()          # refused before anything ran


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda d: rename(d["daq"]["channels"][0], "sensor", "sensox"),
     "daq.channels[0].sensox: unknown key; did you mean 'sensor'?"),
    (lambda d: rename(d["daq"]["channels"][0], "physical_channel", "channex"),
     "daq.channels[0].channex: unknown key"),
    (lambda d: rename(d, "can", "cann"), "cann: unknown key; did you mean 'can'?"),
    (lambda d: d["daq"]["channels"][0]["calibration"].update(points=[[0.0], 0.0]),
     "daq.channels[0].calibration.points[0]: expected at least 2 item(s)"),
    (lambda d: d["daq"].update(channels={"a": 1}), "daq.channels: expected a list"),
    (lambda d: d["sim"].update(faults=[{"kind": "open_wyre", "start_s": 1}]),
     "sim.faults[0].kind: must be one of open_wire"),
    (lambda d: d["sim"].update(faults=[{"kind": "can_data_silence", "start_s": 1,
                                        "channel": "oil"}]),
     "sim.faults[0].channel: can_data_silence acts on the message of a channel of can.map "
     "(p1_bar, p2v_bar, p3_bar, x_mm, x_rv_mm, oil_temp_degc, q_lpm), got 'oil'"),
    (lambda d: d["sim"].update(perturbed=["prv.rd"]),
     "sim.perturbed[0]: 'prv.rd' is not a twin parameter; unknown key; did you mean "
     "'prv.r_d'?"),
    # a channel table copied and left as it was: each of these ran and read PASS
    (lambda d: d["daq"]["channels"][1].update(physical_channel="dev1/AI0"),
     "daq.channels[1].physical_channel: dev1/AI0 is also daq.channels[0]'s (p1_bar): one "
     "input reads one transducer"),
    (lambda d: d["daq"]["channels"][1]["calibration"].update(
        serial=d["daq"]["channels"][0]["calibration"]["serial"]),
     "daq.channels[1].calibration.serial: 'HM20-250-0412' is also daq.channels[0]'s "
     "(p1_bar): one transducer, one channel"),
    (lambda d: d["daq"]["channels"][1].update(unit="psi"),
     "daq.channels[1].unit: 'psi', but the channel p2v_bar is in bar"),
    (lambda d: d["daq"]["channels"][2].update(unit="um"),
     "daq.channels[2].unit: 'um', but the channel x_mm is in mm"),
    # a gateway signal of another quantity: the oil read from the flow waited 600 s for
    # a temperature, the flow read from the oil went unnoticed (no DAQ channel to compare)
    (lambda d: d["can"]["map"].update(oil_temp_degc="GW_Aux.Flow", q_lpm="GW_Aux.OilTemp"),
     "can.map.oil_temp_degc: GW_Aux.Flow is in l/min (the DBC), the channel in degC: a "
     "signal of another quantity"),
    (lambda d: d["can"]["map"].update(p2v_bar="GW_Displacements.x_prv"),
     "can.map.p2v_bar: GW_Displacements.x_prv is in mm (the DBC), the channel in bar"),
])
def test_rig_mistakes_are_named(edit, expected):
    with pytest.raises(ConfigError) as e:
        parse_rig_config(edited(RIG, edit), "r.toml")
    assert str(e.value).startswith("r.toml: ") and expected in str(e.value)


def test_a_unit_may_be_written_as_its_name_says_it():
    d = edited(RIG, lambda d: d["daq"]["channels"][4].update(unit="v"))
    assert parse_rig_config(d, "r.toml").channels[4].unit == "v"
    for ch in parse_rig_config(RIG, "r.toml").channels:     # the shipped rig as it is
        assert ch.unit in ("bar", "mm", "V"), ch


RIG_NUMBERS = [("daq", "rate_hz"), ("daq", "chunk_s"), ("daq", "buffer_s"),
               ("daq", "channels", 0, "min_v"),
               ("daq", "channels", 0, "sensor", "gain_error"),
               ("daq", "channels", 1, "sensor", "noise_v"),
               ("daq", "channels", 2, "sensor", "bandwidth_hz"),
               ("daq", "channels", 3, "sensor", "offset_v"),
               ("daq", "channels", 0, "calibration", "points", 1, 1),
               ("can", "heartbeat_timeout_s"), ("sim", "perturbation"),
               ("sim", "knock_delay_s"), ("sim", "knock_jitter_s")]


@pytest.mark.parametrize("path", RIG_NUMBERS, ids=_key)
@pytest.mark.parametrize("value", BAD_NUMBERS, ids=repr)
def test_every_rig_number_must_be_finite_and_in_range(path, value):
    with pytest.raises(ConfigError) as e:
        parse_rig_config(edited(RIG, lambda d: _set(d, path, value)), "r.toml")
    assert str(e.value).startswith(f"r.toml: {_key(path)}: must be ")


@pytest.mark.parametrize("value", BAD_NUMBERS, ids=repr)
def test_parameter_values_must_be_finite(value):
    with pytest.raises(ParameterError, match=r"^p\.toml: prv\.m\.value: must be |^p\.toml: "
                                             r"prv\.m: .* outside"):
        parse_parameters(edited(PARAMS, lambda d: d["prv"]["m"].update(value=value)),
                         "p.toml")


def test_public_loaders_raise_the_projects_errors(tmp_path):
    assert issubclass(PlanError, PrvbenchError) and issubclass(ConfigError, PrvbenchError)
    with pytest.raises(PrvbenchError, match="cannot read test plan"):
        bench.load_plan(tmp_path / "missing.toml")
    with pytest.raises(PrvbenchError, match="is a folder"):
        drivers.load_rig_config(tmp_path)


# -- property-based: any mutation loads an equivalent valid config or names the file ----
LEAF = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6),
                 st.booleans(), st.text(max_size=8), st.lists(st.integers(), max_size=3),
                 st.dictionaries(st.text(max_size=5), st.integers(), max_size=2))


def _paths(d, prefix=()):
    if isinstance(d, dict):
        for k, v in d.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield (*prefix, i)
            yield from _paths(v, (*prefix, i))


def _mutate(base: dict, draw) -> dict:
    d = copy.deepcopy(base)
    paths = list(_paths(d))
    path = draw(st.sampled_from(paths))
    parent = d
    for k in path[:-1]:
        parent = parent[k]
    how = draw(st.sampled_from(("replace", "delete", "rename")))
    key = path[-1]
    if how == "replace" or isinstance(parent, list):
        parent[key] = draw(LEAF)
    elif how == "delete":
        del parent[key]
    else:
        parent[draw(st.text(min_size=1, max_size=12))] = parent.pop(key)
    return d


def _finite(obj) -> bool:
    """Every number reachable in a loaded config is finite."""
    import dataclasses

    if isinstance(obj, float):
        return math.isfinite(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return all(_finite(getattr(obj, f.name)) for f in dataclasses.fields(obj))
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, list | tuple):
        return all(_finite(v) for v in obj)
    return True


LOADERS = settings(max_examples=300, deadline=None,
                   suppress_health_check=[HealthCheck.too_slow])


@LOADERS
@given(st.data())
def test_fuzz_plan_loader(data):
    d = _mutate(PLAN, data.draw)
    try:
        plan = parse_plan(d, "fuzz.toml")
    except PlanError as e:
        assert str(e).startswith("fuzz.toml: "), e
        return
    assert _finite(plan) and plan == parse_plan(copy.deepcopy(d), "fuzz.toml")
    assert plan.knocks() >= 1 and all(c.p20_bar < c.p10_bar for c in plan.cases)


@LOADERS
@given(st.data())
def test_fuzz_rig_loader(data):
    d = _mutate(RIG, data.draw)
    try:
        rig = parse_rig_config(d, "fuzz.toml")
    except ConfigError as e:
        assert str(e).startswith("fuzz.toml: "), e
        return
    again = parse_rig_config(copy.deepcopy(d), "fuzz.toml")
    assert _finite(rig.sim) and _finite(rig.can) and rig.sim == again.sim
    assert [c.name for c in rig.channels] == [c.name for c in again.channels]
    assert all(math.isfinite(c.min_v) and c.min_v < c.max_v for c in rig.channels)
    assert all(all(math.isfinite(x) for x in c.calibration.coeffs) for c in rig.channels)
    assert 0 < rig.chunk_s < rig.buffer_s


def test_a_misspelt_default_is_reported_once_not_per_case():
    with pytest.raises(PlanError) as e:
        parse_plan(edited(PLAN, lambda d: rename(d["defaults"], "repetitions",
                                                 "repetitionz")), "p.toml")
    assert str(e.value).count("repetitionz") == 1


def test_a_misspelt_shipped_name_is_named_with_the_shipped_ones(tmp_path, monkeypatch):
    from analysis.study import StudyError, load_study
    from bench.plan import load_plan
    from drivers.config import load_rig_config

    monkeypatch.chdir(tmp_path)                 # no file of that name here
    with pytest.raises(PlanError, match=r"^fig5: no shipped plan of that name \(fig4\) and "
                                        r"no such file; did you mean 'fig4'\?$"):
        load_plan("fig5")
    with pytest.raises(ConfigError, match=r"^simm: no shipped rig of that name \(sim, ni\) "
                                          r"and no such file; did you mean 'sim'\?$"):
        load_rig_config("simm")
    with pytest.raises(StudyError, match=r"^nonesuch: no shipped study of that name"):
        load_study("nonesuch")
    (tmp_path / "fig5").write_text("not toml [")     # a file of that name is read as one
    with pytest.raises(PlanError, match=r"fig5: not valid TOML"):
        load_plan("fig5")


def test_a_bad_default_is_named_once_not_once_per_case():
    """[defaults] repetitions = 0 was reported five times: for the table and again for
    every case inheriting it."""
    with pytest.raises(PlanError) as e:
        parse_plan(edited(PLAN, lambda d: d["defaults"].update(repetitions=0)), "p.toml")
    assert str(e.value).splitlines() == ["p.toml: defaults.repetitions: must be >= 1, got 0"]


def test_a_toml_file_read_again_is_read_as_it_is_now_and_each_caller_gets_its_own(tmp_path):
    """read_toml parses a text once (a run reads the same files several times): a file
    edited in place is read as edited, a caller that changes what it got changes nothing
    another caller gets, and an invalid text is refused every time, naming the file."""
    from prvbench.files import read_toml

    f = tmp_path / "x.toml"
    f.write_text('[a]\nb = 1\nc = [1, 2]\n')
    first = read_toml(f, ValueError, "test file")
    first["a"]["c"].append(3)
    first["a"]["b"] = 99
    assert read_toml(f, ValueError, "test file") == {"a": {"b": 1, "c": [1, 2]}}
    f.write_text('[a]\nb = 2\n')
    assert read_toml(f, ValueError, "test file") == {"a": {"b": 2}}
    f.write_text('[a\n')
    for _ in range(2):
        with pytest.raises(ValueError, match=r"x\.toml: not valid TOML"):
            read_toml(f, ValueError, "test file")
