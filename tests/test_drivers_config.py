"""Calibration arithmetic and rig-config validation."""

from __future__ import annotations

import re
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from drivers.calibration import Calibration
from drivers.config import load_rig_config, parse_rig_config
from drivers.errors import ConfigError


def test_two_point_calibration_is_exact():
    cal = Calibration.two_point(1.0, 0.0, 9.0, 200.0, "bar")
    assert cal.coeffs == pytest.approx((-25.0, 25.0))
    v = np.array([1.0, 5.0, 9.0])
    assert np.allclose(cal.to_eng(v), [0.0, 100.0, 200.0])
    assert np.allclose(cal.to_volts(cal.to_eng(v)), v)
    out = np.empty(3)
    assert cal.to_eng(v, out=out) is out and np.allclose(out, [0, 100, 200])


def test_polynomial_calibration_round_trips_and_rejects_non_monotonic():
    cal = Calibration.polynomial((0.5, 10.0, 0.2), "bar", range_v=(0.0, 10.0))
    v = np.linspace(0.0, 10.0, 11)
    e = cal.to_eng(v)
    assert np.allclose(e, 0.5 + 10.0 * v + 0.2 * v * v)
    assert np.allclose(cal.to_volts(e), v, atol=1e-3)
    with pytest.raises(ConfigError, match="not monotonic"):
        Calibration.polynomial((0.0, 1.0, -1.0), "bar", range_v=(0.0, 10.0))


def test_shipped_rigs_load():
    sim = load_rig_config("sim")
    assert sim.backend == "sim" and sim.chunk_samples == 96 and sim.product == "USB-6009"
    assert {c.name for c in sim.channels} >= {"p1_bar", "p2v_bar", "x_mm", "x_rv_mm",
                                              "knock_line_v"}
    assert sim.can is not None and sim.can.dbc.name == "fig2_gateway.dbc"
    ni = load_rig_config("ni")
    assert ni.backend == "nidaqmx" and ni.can.interface == "socketcan"


def shipped() -> dict:
    p = resources.files("drivers") / "data" / "sim_rig.toml"
    return tomllib.loads(p.read_text())


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda d: d["daq"].update(backend="labview"),
     "daq.backend: must be one of sim, nidaqmx, replay, got 'labview'"),
    (lambda d: d["daq"].update(rate_hz=0), "daq.rate_hz: must be >= 1, got 0"),
    (lambda d: d["daq"].update(chunk_s=2.0), "daq.chunk_s: must be below daq.buffer_s"),
    (lambda d: d["daq"]["lines"].update(horn="Dev1/port0/line7"), "daq.lines.horn: unknown key"),
    # a rig without its dump line ran and read PASS while every safe state it claimed
    # ("dump open") was never written
    (lambda d: d["daq"]["lines"].pop("dump"),
     "daq.lines: no dump line: the knock is fired, and the safe state (knock released, "
     "dump open, pump off) driven, through the knock, dump and pump lines; name each"),
    (lambda d: d["daq"]["channels"][1].update(terminal="SINGLE"),
     "daq.channels[1].terminal: must be one of RSE"),
    (lambda d: d["daq"]["channels"][0]["calibration"].update(points=[[1, 2]]),
     "daq.channels[0].calibration.points: expected at least 2"),
    (lambda d: d["daq"]["channels"][0]["calibration"].update(kind="spline"),
     "calibration.kind: must be one of linear, polynomial, got 'spline'"),
    (lambda d: d["daq"]["channels"][2].update(name="p1_bar"), "duplicate channel name"),
    (lambda d: d["can"]["map"].update(p1_bar="NoDot"), "can.map.p1_bar: expected"),
    # checked against the DBC at load, not when the first case opens the gateway
    (lambda d: d["can"]["map"].update(p1_bar="GW_Pressures.p1x"),
     "can.map.p1_bar: signal 'p1x' is not in message GW_Pressures; did you mean 'p1'?"),
    (lambda d: d["can"]["map"].update(p1_bar="GW_Pressure.p1"),
     "can.map.p1_bar: message 'GW_Pressure' is not in the DBC; did you mean "
     "'GW_Pressures'?"),
    (lambda d: d["can"].update(dbc="missing.dbc"), "can.dbc: file"),
    (lambda d: d["can"]["u95"].update(oil_temp=0.5),
     "can.u95.oil_temp: not a channel of can.map (mapped: p1_bar, p2v_bar"),
    (lambda d: d["can"]["u95"].update(oil_temp_degc=float("nan")), "can.u95.oil_temp_degc: "),
    (lambda d: d["sim"].update(faults=[{"kind": "gremlins", "start_s": 1}]),
     "sim.faults[0].kind: must be one of open_wire"),
    (lambda d: d["sim"].update(faults=[{"kind": "stuck", "start_s": 1, "channel": "nope"}]),
     "sim.faults[0].channel: stuck needs one of the channels"),
    # a bus too slow for the DBC's cyclic frames (a gateway set to 125 kbit/s)
    (lambda d: d["can"].update(bitrate=125000),
     "can.bitrate: the DBC's cyclic messages need 233 kbit/s at worst (186 % of 125 "
     "kbit/s: GW_Pressures 125 kbit/s, GW_Displacements 105 kbit/s, GW_Aux 1 kbit/s)"),
    (lambda d: d["sim"].update(faults=[{"kind": "can_rx_overrun", "start_s": 0,
                                        "magnitude": 1.5}]),
     "sim.faults[0].magnitude: can_rx_overrun takes 0 .. 1 (0: 0.3), got 1.5"),
    # a negative noise: the rig's noise draw raised mid-run (numpy: scale < 0)
    (lambda d: d["sim"].update(faults=[{"kind": "noise_burst", "start_s": 0,
                                        "channel": "p1_bar", "magnitude": -0.5}]),
     "sim.faults[0].magnitude: noise_burst takes 0 .. 100 (0: 0.5), got -0.5"),
    (lambda d: d["sim"].update(speed="warp"),
     "sim.speed: must be one of realtime, max, got 'warp'"),
    (lambda d: d["daq"]["channels"][1]["transducer"].update(gain_u95=float("nan")),
     "daq.channels[1].transducer.gain_u95: "),
    (lambda d: d["daq"]["channels"][1]["transducer"].update(bandwith_hz=4000.0),
     "daq.channels[1].transducer.bandwith_hz: unknown key"),
    (lambda d: d["sim"].update(noise_run=-1), "sim.noise_run: "),
    # found by the loader fuzz: a subnormal voltage step made the slope infinite
    (lambda d: d["daq"]["channels"][3]["calibration"].update(
        points=[[0.0, 0.0], [1.1125369292536007e-308, 2.0]]),
     "daq.channels[3].calibration: two-point calibration [[0.0, 0.0], "
     "[1.1125369292536007e-308, 2.0]]: the slope is not a finite, non-zero number"),
    (lambda d: d["daq"]["channels"][3]["calibration"].update(points=[[0.0, 1.0], [10.0, 1.0]]),
     "the slope is not a finite, non-zero number"),
])
def test_bad_rig_configs_name_file_key_and_reason(edit, expected):
    data = shipped()
    edit(data)
    with pytest.raises(ConfigError) as e:
        parse_rig_config(data, "rig.toml")
    assert str(e.value).startswith("rig.toml: ") and expected in str(e.value)


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.toml: cannot read rig config"):
        load_rig_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[daq\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_rig_config(bad)


def test_the_shipped_ni_rig_is_feasible_on_a_usb_6009():
    ni = load_rig_config("ni")
    assert ni.product == "USB-6009" and len(ni.channels) == 5 and ni.rate_hz <= 9600
    assert {c.terminal for c in ni.channels} == {"RSE"}
    assert all((c.min_v, c.max_v) == (-10.0, 10.0) for c in ni.channels)
    from drivers.products import PRODUCTS, resolution_bits

    assert resolution_bits(PRODUCTS["USB-6009"], "RSE") == 13


def test_a_differential_only_card_takes_its_eight_differential_channels():
    """The PCIe-6356 has no single-ended inputs: 8 differential channels fit, 9 do not
    (the loop benchmark's rig; once refused by the single-ended count)."""
    from drivers.products import PRODUCTS, check_rig

    def chans(n, term="DIFF"):
        return [type("C", (), {"terminal": term, "min_v": -10.0, "max_v": 10.0})()
                for _ in range(n)]

    check_rig("rig.toml", PRODUCTS["PCIe-6356"], 100_000.0, chans(8))
    with pytest.raises(ConfigError, match=r"9 channels \(9 differential\) exceed"):
        check_rig("rig.toml", PRODUCTS["PCIe-6356"], 100_000.0, chans(9))
    with pytest.raises(ConfigError, match="exceed"):
        check_rig("rig.toml", PRODUCTS["PCIe-6356"], 100_000.0, chans(1, "RSE"))
    # a USB-6009: 4 differential pairs leave no single-ended line
    with pytest.raises(ConfigError, match="exceed"):
        check_rig("rig.toml", PRODUCTS["USB-6009"], 1000.0, chans(4) + chans(1, "RSE"))
    check_rig("rig.toml", PRODUCTS["USB-6009"], 1000.0, chans(3) + chans(2, "RSE"))


@pytest.mark.parametrize(("edit", "expected"), [
    # the case: 8 x 100 kS/s on a USB-6009
    (lambda d: (d["daq"].update(rate_hz=100_000.0),
                d["daq"]["channels"].extend([dict(
                    d["daq"]["channels"][0], name=f"e{i}", physical_channel=f"Dev1/ai{5 + i}",
                    calibration=dict(d["daq"]["channels"][0]["calibration"], serial=f"E{i}"))
                    for i in range(3)])),
     "daq.rate_hz: 8 channels x 100000 S/s = 800000 S/s exceeds the USB-6009: 48000 S/s "
     "aggregate (one multiplexed ADC), so at most 6000 S/s per channel for 8 channels"),
    (lambda d: d["daq"].update(rate_hz=10_000.0),
     "daq.rate_hz: 5 channels x 10000 S/s = 50000 S/s exceeds the USB-6009: 48000"),
    (lambda d: d["daq"]["channels"][0].update(terminal="NRSE"),
     "daq.channels[0].terminal: the USB-6009 has no NRSE mode (it has RSE, DIFF)"),
    (lambda d: d["daq"]["channels"][1].update(min_v=-5.0, max_v=5.0),
     "daq.channels[1].min_v/max_v: -5 .. 5 V is not a USB-6009 RSE range (+-10 V)"),
    (lambda d: d["daq"].update(product="USB-6008x"),
     "daq.product: 'USB-6008x' is not in the capability table"),
    (lambda d: d["daq"].pop("product"), "daq.product: missing (the sim backend needs"),
])
def test_device_limits_of_the_declared_product(edit, expected):
    data = shipped()
    edit(data)
    with pytest.raises(ConfigError) as e:
        parse_rig_config(data, "rig.toml")
    assert str(e.value).startswith("rig.toml: ") and expected in str(e.value), str(e.value)


def test_a_heartbeat_timeout_shorter_than_two_heartbeats_is_refused_at_load(tmp_path):
    """The DBC says the heartbeat comes every 0.1 s: a 0.15 s timeout would trip every
    run on one late frame; a 30 s one (raised to stop nuisance trips) was taken, the
    gateway and its readings silent 300 heartbeats before the interlock tripped."""
    text = Path(load_rig_config("sim").origin).read_text()
    assert "heartbeat_timeout_s" in text
    dbc = 'dbc = "' + str(load_rig_config("sim").can.dbc) + '"'

    def rig_with(timeout: str, name: str) -> Path:
        edited = re.sub(r"heartbeat_timeout_s = [0-9.]+", f"heartbeat_timeout_s = {timeout}",
                        text)
        (tmp_path / name).write_text(edited.replace('dbc = "fig2_gateway.dbc"', dbc))
        return tmp_path / name

    with pytest.raises(ConfigError, match=r"rig\.toml: can\.heartbeat_timeout_s: 0\.15 s is "
                                          r"shorter than 2 cycles of the gateway's heartbeat "
                                          r"\(GW_Heartbeat every 0\.1 s in the DBC\)"):
        load_rig_config(rig_with("0.15", "rig.toml"))
    with pytest.raises(ConfigError, match=r"long\.toml: can\.heartbeat_timeout_s: 30 s is "
                                          r"longer than 10 cycles of the gateway's heartbeat "
                                          r".*would not trip the interlock; at most 1 s"):
        load_rig_config(rig_with("30", "long.toml"))
    assert load_rig_config(rig_with("0.2", "ok.toml")).can.heartbeat_timeout_s == 0.2


@pytest.mark.parametrize(("drop", "said"), [
    (r"( SG_ ErrorFlags |CM_ SG_ 128 ErrorFlags).*\n",
     "GW_Heartbeat has no ErrorFlags: the interlocks read the gateway's state, error flags "
     "and alive counter from it"),
    (r"( SG_ State |VAL_ 128 State).*\n", "GW_Heartbeat has no State"),
    (r"(BO_ 128 GW_Heartbeat.*\n( SG_ .*\n)*|.*\b128\b.*\n)",
     "no message GW_Heartbeat: the interlocks need the gateway's heartbeat")])
def test_a_dbc_whose_heartbeat_the_interlocks_cannot_read_is_refused(tmp_path, drop, said):
    """A heartbeat without ErrorFlags was decoded up to the missing signal on every
    frame: its arrival counted (the heartbeat interlock content), the gateway's fault
    state never read, a decode error counted, and the run read PASS."""
    shipped_dbc = Path(load_rig_config("sim").can.dbc)
    (tmp_path / "gw.dbc").write_text(re.sub(drop, "", shipped_dbc.read_text()))
    text = Path(load_rig_config("sim").origin).read_text()
    (tmp_path / "rig.toml").write_text(text.replace('dbc = "fig2_gateway.dbc"',
                                                    'dbc = "gw.dbc"'))
    with pytest.raises(ConfigError) as e:
        load_rig_config(tmp_path / "rig.toml")
    assert str(e.value).startswith(f"{tmp_path / 'rig.toml'}: can.dbc: gw.dbc: ") and \
        said in str(e.value), str(e.value)


def test_worst_case_frame_lengths_and_the_bus_load_a_device_check_shows():
    """Bits of a classic frame at worst (Davis et al. 2007: 135 for 8 bytes standard,
    160 extended, 55 for none) and the shipped DBC's load: 46.5 % of 500 kbit/s (info),
    93 % of 250 kbit/s (a warning: commands wait behind the cyclic frames)."""
    from drivers.can_codec import frame_bits, load_dbc
    from drivers.devices import bus_load_check

    assert (frame_bits(8), frame_bits(8, extended=True), frame_bits(0)) == (135, 160, 55)
    db = load_dbc(load_rig_config("sim").can.dbc)
    ok = bus_load_check(db, 500_000)
    assert ok.ok and ok.info and ok.detail.startswith(
        "the DBC's cyclic frames take 46.5 % of 500 kbit/s at worst")
    busy = bus_load_check(db, 250_000)
    assert busy.ok and not busy.info and "93.0 % of 250 kbit/s" in busy.detail and \
        "above 80 %" in busy.detail
    assert not bus_load_check(db, 125_000).ok
