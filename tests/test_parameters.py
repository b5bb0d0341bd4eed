"""The parameter file: every entry documented, and bad files rejected with a clear error."""

from __future__ import annotations

import math
import tomllib

import pytest

from sim.parameters import (
    SCHEMA,
    SOURCES,
    ParameterError,
    default_parameter_path,
    load_parameters,
    parse_parameters,
)


def shipped() -> dict:
    return tomllib.loads(default_parameter_path().read_text(encoding="utf-8"))


def test_shipped_file_has_every_parameter_with_unit_and_source(params):
    assert set(params) == set(SCHEMA)
    for p in params.values():
        assert p.source in SOURCES
        assert p.unit and p.note, p.name
        assert math.isfinite(p.value)


def test_fitted_values_record_their_command(params):
    fitted = [p.name for p in params.values() if p.source == "fitted"]
    assert fitted, "the shipped file has fitted parameters"
    assert params.meta["fit"]["command"] == "prvbench fit-paper"
    assert set(fitted) == set(params.meta["fit"]["parameters"])


def test_units_convert_to_si(params):
    assert params.si("prv.c") == pytest.approx(83.65e3)      # N/mm -> N/m
    assert params.si("load.V") == pytest.approx(105e-6)      # cm3 -> m3
    assert params.si("pump.q0") == pytest.approx(40e-3 / 60)  # l/min -> m3/s
    assert params.si("relief.p10") == pytest.approx(80e5)    # bar -> Pa


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (lambda d: d["prv"].update(bogus={"value": 1, "unit": "1", "source": "paper"}),
         "prv.bogus: unknown parameter"),
        (lambda d: d["prv"]["c"].pop("unit"), "prv.c.unit: missing (required)"),
        (lambda d: d["prv"]["c"].update(unit="bar"), "prv.c: unit 'bar' has the wrong dimension"),
        (lambda d: d["prv"]["c"].update(unit="furlong"), "prv.c: unknown unit 'furlong'"),
        (lambda d: d["prv"]["c"].update(value=-5.0), "prv.c: -5 N/mm is outside"),
        (lambda d: d["prv"]["c"].update(value="stiff"),
         "prv.c.value: expected a number, got str 'stiff'"),
        (lambda d: d["prv"]["c"].update(source="guessed"),
         "prv.c.source: must be one of paper, derived, assumed, fitted, got 'guessed'"),
        (lambda d: d["prv"]["c"].update(colour="red"), "prv.c.colour: unknown key"),
        (lambda d: d["prv"].pop("c"), "missing parameter(s): prv.c"),
        (lambda d: d["fluid"]["K"].update(value=float("nan")),
         "fluid.K.value: must be a finite number, got nan"),
    ],
)
def test_bad_entries_name_file_key_and_reason(edit, expected):
    data = shipped()
    edit(data)
    with pytest.raises(ParameterError) as e:
        parse_parameters(data, "bad.toml")
    assert str(e.value).startswith("bad.toml: ")
    assert expected in str(e.value)


def test_bad_toml_and_missing_file(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[prv.c\nvalue = 1\n")
    with pytest.raises(ParameterError, match=r"broken\.toml: not valid TOML"):
        load_parameters(f)
    with pytest.raises(ParameterError, match=r"nope\.toml: cannot read parameter file"):
        load_parameters(tmp_path / "nope.toml")


def test_overrides_validate_and_mark_source(params):
    p2 = params.with_values(fluid__K=1.2e9)
    assert p2.si("fluid.K") == 1.2e9 and p2["fluid.K"].source == "override"
    assert params.si("fluid.K") != 1.2e9  # the original is untouched
    # named as the value it is, not as the file's (whose own value is fine)
    with pytest.raises(ParameterError, match=r"fig2_parameters\.toml \(override value, not "
                       r"the file's\): fluid\.K: 9e\+09 Pa is outside the plausible range"):
        params.with_values(fluid__K=9e9)
    with pytest.raises(ParameterError, match=r"nope\.x: unknown parameter"):
        params.with_values(nope__x=1.0)
