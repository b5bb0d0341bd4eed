"""Calibration recovers the simulated rig's known true parameters within its intervals."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import pytest

import recordings
from analysis.calibrate import DEFAULT_PARAMS, CalibrationError, calibrate
from bench.plan import load_plan
from bench.run import run
from drivers.config import load_rig_config
from drivers.errors import ConfigError
from drivers.rig_model import perturbed_parameters
from sim import load_parameters
from tests.cli_helpers import cli_in_process
from tests.rig_helpers import matching_rig_recordings

SEED, SPREAD = 3, 0.05
# One draw is checked at 3 sigma (1.53x the 95 % half-width): at 95 % one of this file's
# ~20 interval checks would fail in most draws even if every interval were honest. The
# coverage itself (90-99 % of seeds, normalised-error std ~0.5) is measured over 100
# seeds by tests/benchmarks/calibration.py; the rigs' noise is pinned (sim.noise_run) so
# a check does not depend on what ran before it in the process.
K3 = 3.0 / 1.96


def covers(est: float, truth: float, ci95: float) -> bool:
    return abs(est - truth) <= K3 * ci95


@pytest.fixture(scope="module")
def rig_recordings(tmp_path_factory):
    """One knock at each Fig.4 volume from a rig of the twin's structure, noise and
    quantisation only (tests.rig_helpers.matching_rig_recordings)."""
    return matching_rig_recordings(tmp_path_factory.mktemp("cal"), seed=SEED, spread=SPREAD,
                                   params=DEFAULT_PARAMS, sensor_errors=False)[1]


@pytest.fixture(scope="module")
def matching_fit(rig_recordings):
    return calibrate(rig_recordings, DEFAULT_PARAMS)


def test_true_parameters_are_inside_the_reported_intervals(matching_fit):
    res = matching_fit
    true = perturbed_parameters(load_parameters(), SEED, SPREAD, DEFAULT_PARAMS)
    nominal = load_parameters()
    for n in DEFAULT_PARAMS:
        assert covers(res.values[n], true.si(n), res.ci95[n]), (
            f"{n}: fit {res.values[n]:.5g}, true {true.si(n):.5g}, 95 % interval "
            f"+-{res.ci95[n]:.3g}")
    # The intervals are informative: narrower than the rig's deviation from nominal.
    for n in ("fluid.K", "prv.r_d", "prv.Cd2"):
        assert res.ci95[n] < abs(true.si(n) - nominal.si(n)), n
    assert all(0.0008 < d < 0.0022 for d in res.delays_s.values())   # actuator delays
    assert res.explained, res.model_error          # the structure matches: no flag


def test_the_pre_knock_state_is_fitted_with_its_uncertainty(rig_recordings, matching_fit):
    """p10 and p20 come from the fit, with intervals that cover the rig's set points
    (the pre-knock mean alone carries its noise into relief.b without saying so)."""
    res = matching_fit
    assert set(res.pre_knock) == set(rig_recordings)
    for path, st in res.pre_knock.items():
        assert 0 < st["p10_ci95_bar"] < 0.5 and 0 < st["p20_ci95_bar"] < 0.5, path
        assert covers(st["p10_bar"], 80.0, st["p10_ci95_bar"]), (path, st)
        assert covers(st["p20_bar"], 20.0, st["p20_ci95_bar"]), (path, st)
    # ideal transducers on these recordings' datasheets: nothing of theirs is fitted
    assert res.transducers == {}
    # white noise only: the residual is the noise, the model-error estimate near zero
    for k in ("p2v_bar", "p1_bar"):
        assert res.residual_by_signal[k] == pytest.approx(res.noise_by_signal[k], rel=0.1)
        assert res.model_error_by_signal[k] < 0.5 * res.noise_by_signal[k]


@pytest.fixture(scope="module")
def rig_with_transducer_errors(tmp_path_factory):
    """As rig_recordings, but the shipped transducers' gain, offset and bandwidth errors
    stay on, and their datasheets (uncertainties, response) are in the recordings."""
    return matching_rig_recordings(tmp_path_factory.mktemp("caltr"), seed=SEED,
                                   spread=SPREAD, params=DEFAULT_PARAMS, sensor_errors=True)


def test_transducer_errors_are_estimated_not_absorbed(rig_with_transducer_errors):
    """Gain and offset within the certificate's uncertainty and the response within the
    datasheet's tolerance are fitted beside the valve: the valve's parameters stay
    inside their intervals, and each transducer's estimate covers the simulated truth."""
    rig, recs = rig_with_transducer_errors
    res = calibrate(recs, DEFAULT_PARAMS)
    true = perturbed_parameters(load_parameters(), SEED, SPREAD, DEFAULT_PARAMS)
    for n in DEFAULT_PARAMS:
        assert covers(res.values[n], true.si(n), res.ci95[n]), n
    assert res.explained, res.model_error
    by_name = {c.name: c for c in rig.channels}
    for sig in ("p2v_bar", "p1_bar", "x_mm"):
        ch = by_name[sig]
        est = res.transducers[f"{sig} {ch.calibration.serial}"]
        slope = ch.calibration.coeffs[1]
        truth = {"gain": ch.sensor.gain_error, "offset": ch.sensor.offset_v * slope,
                 "bandwidth": 0.0}       # the datasheet's bandwidth is the rig's
        for term, v in truth.items():
            assert covers(est[term], v, est[f"{term}_ci95"]), (sig, term, est)
    # the gain of a 100 bar transducer is pinned far below its certificate's 0.5 %
    assert res.transducers["p2v_bar HM20-100-1187"]["gain_ci95"] < 0.001


def test_a_rig_the_twin_cannot_explain_is_flagged(tmp_path):
    """The default simulated rig (friction, air, oil temperature, scatter, transducer
    dynamics): calibration says the twin does not explain everything."""
    plan = load_plan()
    plan = replace(plan, cases=(replace(plan.cases[0], repetitions=1),))
    r = run(plan, load_rig_config("sim").with_sim(speed="max"), tmp_path, report=False,
            rrd=False)
    res = calibrate([str(p) for p in r.recordings], ("fluid.K", "prv.r_d"))
    assert not res.explained and "does not explain these recordings" in res.model_error
    assert res.residual_by_signal["p2v_bar"] > 3 * res.noise_by_signal["p2v_bar"]
    assert res.model_error_by_signal["p2v_bar"] > 2 * res.noise_by_signal["p2v_bar"]
    # the free fit bends the transducers beyond their certificates to cover what the twin
    # lacks: they are held at their datasheets and the warning says so
    assert "so the transducers are held at their datasheets" in res.model_error
    assert "sigma of its datasheet" in res.model_error and res.transducers == {}


def test_cli_writes_a_fitted_parameter_file_with_provenance(rig_recordings, tmp_path):
    out = tmp_path / "fitted.toml"
    r = cli_in_process("calibrate", *rig_recordings, "--params", "fluid.K,prv.Cd2", "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert "fluid.K" in r.stdout and "95 % interval" in r.stdout
    p = load_parameters(out)
    assert p["fluid.K"].source == "fitted" and p["prv.Cd2"].source == "fitted"
    fit = p.meta["fit"]
    assert fit["command"] == "prvbench calibrate" and fit["recordings"] == rig_recordings
    assert set(fit["parameters"]) == {"fluid.K", "prv.Cd2"}
    with recordings.open(rig_recordings[0]) as rec:    # the simulated valve, as filed
        serial = rec.metadata["prvbench.run"]["valve"]["serial"]
    assert serial and fit["valves"] == [f"sim:{serial}"]
    # an existing parameter file (an earlier calibration) is replaced only when asked
    before = out.read_text()
    r = cli_in_process("calibrate", *rig_recordings, "--params", "fluid.K", "-o", str(out))
    assert r.returncode == 2 and "fitted.toml: exists" in r.stderr
    assert out.read_text() == before
    # the run's folder, as report takes it: its recordings (the run.json beside them not)
    folder = Path(rig_recordings[0]).parent
    assert (folder / "run.json").exists()
    r = cli_in_process("calibrate", str(folder), "--params", "fluid.K", "-o", str(out),
                       "--overwrite")
    assert r.returncode == 0, r.stderr
    fit = load_parameters(out).meta["fit"]
    assert fit["parameters"] == ["fluid.K"]
    assert sorted(Path(f).name for f in fit["recordings"]) == sorted(
        Path(f).name for f in rig_recordings) and len(rig_recordings) > 1


def test_bad_inputs_name_the_file_or_parameter(tmp_path, rig_recordings):
    from tests.recording_helpers import write_synthetic

    f = write_synthetic(tmp_path / "noknock.mcap")
    with pytest.raises(CalibrationError, match=r"noknock\.mcap: no knock_detected"):
        calibrate([str(f)])
    with pytest.raises(CalibrationError, match=r"prv\.nope: unknown parameter"):
        calibrate(rig_recordings[:1], ("prv.nope",))
    # a name given twice was fitted as two free parameters of one value and filed so;
    # a wrong case or an empty name (two commas) is named, with the closest
    with pytest.raises(CalibrationError, match=r"fluid\.K: given twice"):
        calibrate(rig_recordings[:1], ("fluid.K", "prv.r_d", "fluid.K"))
    with pytest.raises(CalibrationError, match=r"fluid\.k: unknown parameter; did you "
                                               r"mean 'fluid\.K'\?"):
        calibrate(rig_recordings[:1], ("fluid.k",))
    with pytest.raises(CalibrationError, match=r"an empty name in 'fluid\.K,,prv\.r_d'"):
        calibrate(rig_recordings[:1], ("fluid.K", "", "prv.r_d"))
    r = cli_in_process("calibrate", rig_recordings[0], "--params", "fluid.K,fluid.K",
                       "-o", tmp_path / "twice.toml")
    assert r.returncode == 2 and "--params: fluid.K: given twice" in r.stderr, r.stderr
    assert not (tmp_path / "twice.toml").exists()
    r = cli_in_process("calibrate", rig_recordings[0], "--params", "", "-o",
                       tmp_path / "none.toml")     # it fitted the default set
    assert r.returncode == 2 and "--params: no parameter to fit" in r.stderr, r.stderr
    assert not (tmp_path / "none.toml").exists()


def test_each_knock_is_fitted_once_however_many_files_hold_it(tmp_path, rig_recordings):
    """The same recording given twice was fitted as two measurements: the fluid.K
    interval shrank by sqrt(2) (3.23e7 -> 2.28e7 Pa on a Fig.4 knock) with no new
    information. So were a copy and a codec-converted copy (the same samples)."""
    import shutil

    first = Path(rig_recordings[0])
    copy = shutil.copy(first, tmp_path / "copy.mcap")
    small = tmp_path / "small.mcap"
    r = cli_in_process("recordings", "convert", first, "-o", small, "--sample-codec",
                       "f32delta")
    assert r.returncode == 0, r.stderr
    one = ("fluid.K",)
    with pytest.raises(CalibrationError, match=r"given twice; give each knock once"):
        calibrate([str(first), str(first)], one)
    for other in (copy, small):
        with pytest.raises(CalibrationError, match=rf"{Path(other).name}: the same knock as "
                                                   rf".*{first.name} \(a copy"):
            calibrate([str(first), str(other)], one)
    r = cli_in_process("calibrate", first, small, "--params", "fluid.K",
                       "-o", tmp_path / "twice.toml")
    assert r.returncode == 2 and "the same knock as" in r.stderr, r.stderr
    assert not (tmp_path / "twice.toml").exists()
    assert calibrate([str(first), str(rig_recordings[1])], one).ci95["fluid.K"] > 0


def test_run_takes_the_twin_parameters_a_calibration_wrote(tmp_path):
    """`prvbench run --params`: the twin beside the rig runs on the file given (a valve's
    calibrated one), and the recording says which; a bad file is refused before any
    prompt, naming the file, with nothing written."""
    from sim.parameters import default_parameter_path

    text = default_parameter_path().read_text()
    old = re.search(r"\[prv\.r_d\]\nvalue = [^\n]+", text).group()
    fitted = tmp_path / "valve_fit.toml"
    fitted.write_text(text.replace(old, "[prv.r_d]\nvalue = 3.1e+11"))
    plan = tmp_path / "one.toml"
    from tests.plan_helpers import one_case_plan

    plan.write_text(one_case_plan(1, "one", "one knock"))
    out = tmp_path / "run"
    r = cli_in_process("run", plan, "--params", fitted, "--speed", "max", "--yes",
                       "--no-catalogue", "--no-report", "--out", out)
    assert r.returncode in (0, 1), r.stderr
    with recordings.open(next(out.glob("*.mcap"))) as rec:
        tw = rec.metadata["prvbench.twin_parameters"]
    assert tw["origin"] == str(fitted)
    assert next(p for p in tw["parameters"] if p["name"] == "prv.r_d")["value"] == 3.1e11
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(old, "[prv.r_d]\nvalue = nan"))
    out2 = tmp_path / "run2"
    r = cli_in_process("run", plan, "--params", bad, "--speed", "max", "--yes",
                       "--no-catalogue", "--out", out2)
    assert r.returncode == 2 and str(bad) in r.stderr and "prv.r_d" in r.stderr, r.stderr
    assert not out2.exists()


def test_a_twin_calibrated_on_one_valve_never_judges_another(rig_recordings, tmp_path):
    """A calibrated parameter file named its recordings but not their valve: `prvbench
    run --valve B --params a_fit.toml` held valve B to valve A's twin without a word.
    Refused before any prompt or output, naming both valves; the valve's own run and the
    shipped twin go on."""
    from tests.rig_helpers import ni_rig

    fitted = tmp_path / "a_fit.toml"
    r = cli_in_process("calibrate", *rig_recordings, "--params", "fluid.K", "-o", fitted)
    assert r.returncode == 0, r.stderr
    params = load_parameters(fitted)
    (valve,) = params.meta["fit"]["valves"]
    out = tmp_path / "run"                 # an earlier run there: --overwrite keeps it
    out.mkdir()
    (out / "run.json").write_text("{}")
    r = cli_in_process("run", "--params", fitted, "--valve", "B-2", "--speed", "max",
                       "--yes", "--no-catalogue", "--overwrite", "--out", out)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"a twin calibrated on valve {valve}; this run tests valve sim:B-2" in r.stderr
    assert str(fitted) in r.stderr and "prompt" not in r.stdout.lower()
    assert sorted(p.name for p in out.iterdir()) == ["run.json"]
    # a real rig asks the serial after clearing the folder: the valve's own twin needs
    # --valve there, refused before any output
    r = cli_in_process("run", "--rig", ni_rig(tmp_path, name="ni.toml").origin, "--params",
                       fitted, "--yes", "--no-catalogue", "--overwrite", "--out", out)
    assert r.returncode == 2 and "a valve it does not name (give --valve)" in r.stderr, \
        r.stdout + r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["run.json"]
    from bench.run import check_twin_for_valve

    with pytest.raises(ConfigError, match="this run tests valve sim:B-2"):
        run("fig4", "sim", tmp_path / "api", params=params, valve=("B-2", None))
    assert not (tmp_path / "api").exists()
    sim_rig, real = load_rig_config("sim"), ni_rig(tmp_path)
    check_twin_for_valve(params, valve.removeprefix("sim:"), sim_rig)   # its own valve
    # a real valve of the simulated one's serial is another valve; an unnamed one unknown
    with pytest.raises(ConfigError, match=rf"tests valve {valve.removeprefix('sim:')}:"):
        check_twin_for_valve(params, valve.removeprefix("sim:"), real)
    with pytest.raises(ConfigError, match=r"a valve it does not name \(give --valve\)"):
        check_twin_for_valve(params, "", real)
    for generic in (load_parameters(), None):   # the shipped twin: any valve's type
        check_twin_for_valve(generic, "B-2", real)
    # nor does a calibration of valve B start from valve A's: its values not refitted
    # would be A's, filed as B's
    from tests.recording_helpers import rewrite

    with recordings.open(rig_recordings[0]) as rec:
        md = dict(rec.metadata["prvbench.run"], valve={"serial": "B-2", "type": "NG6"})
    b = rewrite(Path(rig_recordings[0]), tmp_path / "b.mcap", run_metadata=md)
    r = cli_in_process("calibrate", b, "--base", fitted, "--params", "prv.r_d", "-o",
                       tmp_path / "b_fit.toml")
    assert r.returncode == 2 and f"--base {fitted}: a twin calibrated on valve {valve}" in \
        r.stderr and "measured valve sim:B-2" in r.stderr, r.stderr
    assert not (tmp_path / "b_fit.toml").exists()
    # nor a paper fit from it: that kept valve A's values under a [fit] naming no valve,
    # so the result was taken for any valve
    r = cli_in_process("fit-paper", "--params", fitted, "-o", tmp_path / "paper.toml",
                       "--iterations", "1")
    assert r.returncode == 2 and f"a twin calibrated on valve {valve}" in r.stderr, r.stderr
    assert not (tmp_path / "paper.toml").exists() and "evaluations" not in r.stdout


def test_a_knock_measured_untraceably_or_through_a_noise_burst_is_not_fitted(
        tmp_path, rig_recordings):
    """The same refusals as the report's: an uncalibrated transducer's error or a burst's
    noise would be fitted into the valve's parameters."""
    from drivers.config import FaultConfig
    from tests.plan_helpers import first_case
    from tests.recording_helpers import rewrite
    from tests.rig_helpers import days, rig_config

    src = rig_recordings[0]
    with recordings.open(src) as f:
        md = dict(f.metadata["prvbench.run"])
    cals = {k: {**v, "date": days(-400), "due": days(-1)} for k, v in md["calibrations"].items()}
    late = tmp_path / "late.mcap"
    rewrite(src, late, run_metadata={**md, "backend": "nidaqmx", "calibrations": cals})
    with pytest.raises(CalibrationError, match=r"late\.mcap: p1_bar \(HM20-250-0412\): its "
                                               r"calibration was due"):
        calibrate([str(late)])
    burst = FaultConfig("noise_burst", start_s=0.95, duration_s=0.2, channel="p1_bar",
                        magnitude=0.2)
    r = run(first_case(2), rig_config([burst]), tmp_path / "noisy", report=False,
            rrd=False, catalogue=False)
    with pytest.raises(CalibrationError, match=r"_r2\.mcap: p1_bar noise .* a noise burst"):
        calibrate([str(r.recordings[1])])


def test_a_catalogued_calibration_is_filed_in_file_units_under_its_valve(
        rig_recordings, tmp_path):
    """`calibrate --catalogue` filed SI values under file units (prv.V_A 4.8e-06 "cm3")
    and a simulated valve's calibration under the bare serial a real valve has; nothing
    read them back. `catalogue calibrations` lists them; a --valve the recordings
    contradict is refused before the fit."""
    url = f"sqlite:///{tmp_path / 'cal.sqlite'}"
    out = tmp_path / "fit.toml"
    r = cli_in_process("calibrate", *rig_recordings, "--params", "fluid.K,prv.V_A", "-o", out,
                       "--catalogue", url)
    assert r.returncode == 0, r.stderr
    fitted = load_parameters(out)
    (valve,) = fitted.meta["fit"]["valves"]
    assert valve.startswith("sim:") and f"calibration of valve {valve}" in r.stdout
    rows = json.loads(cli_in_process("catalogue", "calibrations", "--valve", valve, "--json",
                                     "--catalogue", url).stdout)
    got = {row["parameter"]: row for row in rows}
    assert set(got) == {"fluid.K", "prv.V_A"}
    for name, row in got.items():
        assert row["unit"] == fitted[name].unit and row["n_recordings"] == len(rig_recordings)
        assert row["value"] == pytest.approx(fitted[name].file_value, rel=1e-5), name
    assert 1.0 <= got["prv.V_A"]["value"] <= 20.0          # cm3, not m3
    bare = cli_in_process("catalogue", "calibrations", "--valve", valve.removeprefix("sim:"),
                          "--catalogue", url)
    assert bare.returncode == 2 and f"did you mean {valve!r}" in bare.stderr, bare.stderr
    r = cli_in_process("calibrate", rig_recordings[0], "--valve", "B-2", "-o",
                       tmp_path / "b.toml")
    assert r.returncode == 2 and f"measured valve {valve}" in r.stderr, r.stderr
    assert not (tmp_path / "b.toml").exists() and "evaluations" not in r.stdout
