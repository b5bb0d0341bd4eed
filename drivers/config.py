"""Rig configs (TOML): DAQ channels with calibrations, digital lines, CAN, the sim rig.

``load_rig_config("sim")`` loads the shipped simulated rig; a path loads a user's file.
The file is validated against the schema below (``prvbench.schema``): unknown tables or
keys, wrong types, non-finite numbers and out-of-range values raise
:class:`ConfigError` naming the file, the key path and the reason.
"""

from __future__ import annotations

import datetime
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field

from drivers.backends import BACKENDS
from drivers.calibration import Calibration, level_u95, slope_at
from drivers.calibration_due import Certificate, check_dates
from drivers.errors import ConfigError
from drivers.fault_kinds import FAULT_KINDS
from drivers.products import PRODUCTS, check_rig, product
from prvbench.files import read_toml, shipped_or_path
from prvbench.names import unit_is_one_of, units_of_name
from prvbench.schema import Flag, Text, integer, number, schema, unknown_key, validate
from recordings.encoding import DEFAULT_SAMPLE_CODEC, SAMPLE_CODECS, sample_codec

TERMINALS = ("RSE", "NRSE", "DIFF", "PSEUDO_DIFF", "DEFAULT")
CHANNEL_FAULTS = tuple(k for k, kind in FAULT_KINDS.items() if kind.on_channel)
LINES = ("knock", "dump", "pump", "watchdog")
# The bench's safe state, in logical terms: knock released, dump open, pump off. What
# each means at the terminal is the line's polarity (LineSpec).
SAFE_STATE = {"knock": False, "dump": True, "pump": False}
SHIPPED = {"sim": "sim_rig.toml", "ni": "ni_rig.toml"}
PRODUCT_NEEDED = ("sim", "nidaqmx")    # backends that stand for a real device
Volts = number(-100.0, 100.0)
EngValue = number(-1e9, 1e9)


@schema
class SensorModel:
    """Non-idealities of a simulated transducer + signal path."""

    gain_error: number(-0.5, 0.5) = 0.0      # relative
    offset_v: number(-10.0, 10.0) = 0.0      # V
    noise_v: number(0.0, 5.0) = 0.0          # V rms
    bandwidth_hz: number(0.0, 1e6) = 0.0     # 0 = ideal
    order: integer(1, 2) = 1                  # 1: first order; 2: natural freq, damping
    damping: number(0.05, 2.0) = 0.7          # second order only


@schema
class TransducerSpec:
    """What a transducer's certificate and datasheet state (``[...transducer]``): the
    uncertainty left after its calibration and its dynamic response. Calibration
    estimates the gain and offset actually present within these (priors) and filters
    the twin's signal through the response, because a fit that takes the transducer as
    ideal puts its errors into the valve's parameters. Zero uncertainty: taken as exact
    (the simulated rig's ideal datasheets; a rig that measures a valve refuses a plan
    tolerance judged on it: bench.plan_on_rig.check_tolerances_provable)."""

    gain_u95: number(0.0, 0.5) = 0.0         # relative, 95 % (k = 2)
    offset_u95_v: number(0.0, 10.0) = 0.0    # V, 95 % (k = 2)
    bandwidth_hz: number(0.0, 1e6) = 0.0     # 0 = ideal (faster than the DAQ can see)
    order: integer(1, 2) = 1
    damping: number(0.05, 2.0) = 0.7
    bandwidth_u95: number(0.0, 0.9) = 0.0    # relative, 95 %


@schema
class CalibrationSpec:
    """A channel's calibration as written on its certificate (``[...calibration]``)."""

    kind: Literal["linear", "polynomial"]
    points: Annotated[list[Annotated[list[EngValue], Field(min_length=2, max_length=2)]],
                      Field(min_length=2, max_length=2)] | None = None
    coeffs: Annotated[list[EngValue], Field(min_length=2, max_length=12)] | None = None
    serial: Text = ""
    date: Text | datetime.date = ""     # the certificate's date
    due: Text | datetime.date = ""      # when it is due (else date + INTERVAL_DAYS)

    def build(self, unit: str, range_v: tuple[float, float]) -> Calibration:
        check_dates(self.date, self.due)
        date, due = str(self.date), str(self.due)
        if self.kind == "linear":
            if self.points is None:
                raise ConfigError("points: missing (a linear calibration needs "
                                  "[[V1, value1], [V2, value2]])")
            (v1, e1), (v2, e2) = self.points
            return Calibration.two_point(v1, e1, v2, e2, unit, self.serial, date, range_v, due)
        if self.coeffs is None:
            raise ConfigError("coeffs: missing (a polynomial calibration needs [c0, c1, ...])")
        return Calibration.polynomial(tuple(self.coeffs), unit, self.serial, date, range_v,
                                      due)


@schema
class ChannelSpec:
    name: Text
    physical_channel: Text
    unit: Text
    calibration: CalibrationSpec
    min_v: Volts = -10.0
    max_v: Volts = 10.0
    terminal: Literal[TERMINALS] = "RSE"
    signal: Text | None = None
    sensor: SensorModel = field(default_factory=SensorModel)      # sim: the truth
    transducer: TransducerSpec = field(default_factory=TransducerSpec)   # its datasheet


@schema
class FaultConfig:
    """One injected fault of the simulated rig (``[[sim.faults]]``)."""

    kind: Literal[tuple(FAULT_KINDS)]
    start_s: number(0.0, 1e6)
    duration_s: number(0.0, 1e6, above=True) | None = None   # None: until the end
    channel: Text = ""
    magnitude: number(-1e6, 1e6) = 0.0    # kind-specific: drift V/s, noise V rms, lost

    @property
    def end_s(self) -> float:
        return float("inf") if self.duration_s is None else self.start_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s


@schema
class CanConfig:
    interface: Text = "virtual"
    channel: Text | integer(0, 1024) = "prvbench"
    bitrate: integer(1_000, 8_000_000) = 500_000
    dbc: Path = Path()
    map: dict[Text, Text] = field(default_factory=dict)   # bench channel -> "Message.Signal"
    # [can.u95]: a mapped reading's expanded uncertainty (95 %), in its channel's unit,
    # from its sensor's datasheet (the gateway's transducers have no [transducer] table)
    u95: dict[Text, number(0.0, 1e6)] = field(default_factory=dict)
    heartbeat_timeout_s: number(0.01, 60.0) = 0.35
    receive_own_messages: Flag = False
    max_send_failures: integer(1, 1000) = 5       # in a row, then the interlocks trip
    max_receive_errors: integer(1, 10000) = 10    # in a row (10 ms apart), then trip
    # [can.bus]: passed to can.Bus unchanged (fd, data_bitrate, app_name, serial, ...)
    bus: dict[Text, Text | Flag | integer(-2**31, 2**63) | number(-1e12, 1e12)] = field(
        default_factory=dict)


@schema
class LineSpec:
    """One digital output (``[daq.lines] dump = { line = "Dev1/port0/line1", ... }``).

    ``safe`` says whether the load (solenoid, contactor, relay) is energised in the
    bench's safe state; "de-energised" is fail-safe: a dead process, an unplugged USB
    cable or a power cut leaves it safe (README, "Wiring the rig safely").
    ``active_low``: the driver energises the load when the line is low (a sinking
    driver; a USB-6009's lines float high through pull-ups at power-up, so only
    active-low loads stay de-energised then)."""

    line: Text
    active_low: Flag = False
    safe: Literal["de-energised", "energised"] = "de-energised"


# the knock's nominal actuator delay (knock line to the valve starting to close), s
NOMINAL_KNOCK_DELAY_S = 0.0015


@schema
class SimConfig:
    seed: integer(0, 2**32 - 1) = 1
    perturbation: number(0.0, 0.5) = 0.03
    knock_delay_s: number(0.0, 1.0) = 0.0015
    knock_jitter_s: number(0.0, 0.1) = 0.0002
    adc_bits: integer(8, 24) | None = None     # None: the product's resolution
    speed: Literal["realtime", "max"] = "realtime"
    do_latency_s: number(0.0, 1.0) | None = None   # software-timed DO; None: the product's
    do_jitter_s: number(0.0, 0.1) = 0.001
    can_clock_offset_s: number(-1e6, 1e6) = 0.137  # gateway adapter clock vs host epoch
    can_clock_drift_ppm: number(-1000.0, 1000.0) = 30.0
    daq_clock_drift_ppm: number(-1000.0, 1000.0) = 40.0   # the DAQ crystal vs the host
    faults: tuple[FaultConfig, ...] = ()
    perturbed: tuple[Text, ...] = ()   # twin parameters the rig deviates in (default set)
    world: Literal["rig", "twin"] = "rig"    # rig: effects the twin lacks (drivers.rig_model)
    oil_temp_degc: number(5.0, 90.0) = 42.0     # the tank's oil when the run starts
    # the flow regulator as the technician set it: this far off each case's q20 (l/min)
    q20_error_lpm: number(-20.0, 20.0) = 0.0
    # while the pump runs, its flow throttled to tank warms the oil (assumed: ~5 kW into a
    # tank of ~100 l with its cooler taking most of it) up to the cooler's thermostat
    oil_warming_degc_per_min: number(0.0, 6000.0) = 0.5
    oil_cooler_degc: number(5.0, 120.0) = 42.0
    valve_serial: Text = "R900-0001"          # seeds the valve's scatter
    # None: every run draws new noise and actuator jitter, as a real rig never repeats
    # itself; a number: the draws are reproducible (with seed and case), for tests and
    # benchmarks that must not depend on what ran before them in the process
    noise_run: integer(0, 2**32 - 1) | None = None
    # [sim.true_parameters]: the rig's true value of a twin parameter as a factor on the
    # twin's (e.g. "prv.r_d" = 0.85: 15 % less damping); replaces the seeded deviation
    # and the scatter of the parameters it names. A series of runs with a slowly
    # changing factor is a worn valve.
    true_parameters: dict[Text, number(0.01, 100.0)] = field(default_factory=dict)


@schema
class DaqSpec:
    backend: Literal[tuple(BACKENDS)]
    rate_hz: number(1.0, 2e6)
    channels: list[ChannelSpec]
    product: Text | None = None        # e.g. "USB-6009": checked against drivers.products
    device: Text = "Dev1"
    chunk_s: number(0.0, 10.0, above=True) = 0.01
    buffer_s: number(0.0, 3600.0, above=True) = 1.0
    lines: dict[Text, Text | LineSpec] = field(default_factory=dict)
    replay_file: Text | None = None


@schema
class RigMeta:
    name: Text | None = None
    # nominal actuator delay from the knock line to the valve starting to close: the
    # twin's, on every rig (the simulated rig's true delay is sim.knock_delay_s)
    knock_delay_s: number(0.0, 1.0) = NOMINAL_KNOCK_DELAY_S


@schema
class RecordingSpec:
    """How this bench writes its recordings (``[recording]``)."""

    # float32: any protobuf reader (Foxglove) decodes the samples; f32delta: lossless,
    # samples ~1.5x smaller, read by prvbench (`prvbench recordings convert` turns one
    # into the other)
    sample_codec: Literal[tuple(SAMPLE_CODECS)] = DEFAULT_SAMPLE_CODEC


@schema
class RigFile:
    daq: DaqSpec
    rig: RigMeta = field(default_factory=RigMeta)
    recording: RecordingSpec = field(default_factory=RecordingSpec)
    can: CanConfig | None = None
    sim: SimConfig = field(default_factory=SimConfig)


@dataclass(frozen=True)
class ChannelConfig:
    name: str                    # bench signal name, unit in it (p2v_bar)
    physical_channel: str        # Dev1/ai0
    unit: str
    min_v: float
    max_v: float
    terminal: str
    calibration: Calibration
    signal: str = ""             # sim: which twin signal this transducer measures
    sensor: SensorModel = field(default_factory=SensorModel)
    transducer: TransducerSpec = field(default_factory=TransducerSpec)


@dataclass(frozen=True)
class RigConfig:
    name: str
    origin: str
    backend: str
    device: str
    rate_hz: float
    chunk_s: float
    buffer_s: float
    channels: tuple[ChannelConfig, ...]
    lines: dict[str, LineSpec]
    can: CanConfig | None
    sim: SimConfig
    replay_file: Path | None = None
    product: str | None = None
    knock_delay_s: float = NOMINAL_KNOCK_DELAY_S
    sample_codec: str = DEFAULT_SAMPLE_CODEC

    @property
    def chunk_samples(self) -> int:
        return max(1, round(self.chunk_s * self.rate_hz))

    def channel(self, name: str) -> ChannelConfig:
        for c in self.channels:
            if c.name == name:
                return c
        raise KeyError(name)

    def datasheets(self) -> dict[str, dict]:
        """Each DAQ channel's transducer datasheet and calibration coefficients, as a
        recording keeps them (metadata prvbench.run: ``transducers``, ``calibrations``'
        ``coeffs``): what a feature's uncertainty is computed from
        (analysis.uncertainty)."""
        return {"transducers": {c.name: asdict(c.transducer) for c in self.channels},
                "calibrations": {c.name: {"coeffs": list(c.calibration.coeffs)}
                                 for c in self.channels}}

    def reading_u95(self, name: str, value: float, source: str) -> float:
        """The expanded uncertainty (95 %) of reading ``name`` at ``value``, in its unit:
        from the DAQ channel's ``[transducer]`` (gain and offset, root-sum-square, the
        offset's volts through the calibration's slope there) for ``source`` "daq", from
        ``[can.u95]`` for "can". 0.0 where the rig states none (taken as exact, as a
        transducer table's zeros are)."""
        if source == "can":
            return float(self.can.u95.get(name, 0.0)) if self.can is not None else 0.0
        ch = self.channel(name)
        volts = float(ch.calibration.to_volts(value))
        t = ch.transducer
        return level_u95(value, t.gain_u95,
                         t.offset_u95_v * slope_at(ch.calibration.coeffs, volts))

    def level(self, name: str, state: bool) -> bool:
        """The electrical level to write so that line ``name`` is in logical ``state``."""
        spec = self.lines[name]
        if name == "watchdog":
            return state
        energised = (state == SAFE_STATE[name]) == (spec.safe == "energised")
        return energised != spec.active_low

    def certificates(self) -> list[Certificate]:
        """Each channel's calibration certificate (drivers.calibration_due judges them)."""
        return [Certificate(c.name, c.unit, c.calibration.serial, c.calibration.date,
                            c.calibration.due) for c in self.channels]

    def energised_in_safe_state(self) -> list[str]:
        """Lines whose load the safe state energises (not fail-safe)."""
        return [n for n, s in self.lines.items() if n != "watchdog" and s.safe == "energised"]

    def with_sim(self, **kw: Any) -> RigConfig:
        return replace(self, sim=replace(self.sim, **kw))

    def with_sample_codec(self, name: str) -> RigConfig:
        """This rig writing its recordings' samples with codec ``name``."""
        try:
            return replace(self, sample_codec=sample_codec(name).name)
        except ValueError as e:
            raise ConfigError(str(e)) from None

    def with_backend(self, backend: str, **kw: Any) -> RigConfig:
        return replace(self, backend=backend, **kw)


def _distinct(spec: ChannelSpec, i: int, origin: str, before: list[ChannelConfig]) -> None:
    """A channel table copied and left as it was: a name already used, two channels on one
    input (the simulated rig read both as their own signals, a real one reads one
    transducer twice), or one transducer's serial on two channels (whose certificate is
    which?)."""
    where = f"{origin}: daq.channels[{i}]"
    serial = spec.calibration.serial.strip()
    for j, c in enumerate(before):
        if c.name == spec.name:
            raise ConfigError(f"{where}.name: duplicate channel name {spec.name!r}")
        if c.physical_channel.strip().lower() == spec.physical_channel.strip().lower():
            raise ConfigError(f"{where}.physical_channel: {spec.physical_channel} is also "
                              f"daq.channels[{j}]'s ({c.name}): one input reads one transducer")
        if serial and c.calibration.serial.strip() == serial:
            raise ConfigError(f"{where}.calibration.serial: {serial!r} is also daq.channels"
                              f"[{j}]'s ({c.name}): one transducer, one channel; enter each "
                              "transducer's own certificate")


def _channel(spec: ChannelSpec, i: int, origin: str) -> ChannelConfig:
    where = f"{origin}: daq.channels[{i}]"
    allowed = units_of_name(spec.name)     # p2v_bar in psi was read as bar
    if allowed and not unit_is_one_of(spec.unit, allowed):
        raise ConfigError(f"{where}.unit: {spec.unit!r}, but the channel {spec.name} is in "
                          f"{allowed[0]} (its name says so, and the bench reads it so)")
    if not spec.min_v < spec.max_v:
        raise ConfigError(f"{where}.min_v: must be below max_v ({spec.max_v:g} V), "
                          f"got {spec.min_v:g}")
    try:
        cal = spec.calibration.build(spec.unit, (spec.min_v, spec.max_v))
    except ConfigError as e:
        raise ConfigError(f"{where}.calibration.{e}" if str(e).startswith(
            ("points", "coeffs", "date", "due"))
                          else f"{where}.calibration: {e}") from None
    return ChannelConfig(spec.name, spec.physical_channel, spec.unit, spec.min_v, spec.max_v,
                         spec.terminal, cal, spec.signal or spec.name, spec.sensor,
                         spec.transducer)


def _resolve_dbc(can: CanConfig, origin: str, base_dir: Path | None,
                 cyclic: tuple[str, ...] = ()) -> CanConfig:
    """The DBC found and checked: every mapped signal in it and, for ``cyclic`` messages
    (what the simulated gateway sends), the cycle time they are sent at."""
    dbc = can.dbc
    if not dbc.is_absolute():
        cand = (base_dir / dbc) if base_dir else dbc
        dbc = cand if cand.is_file() else Path(str(resources.files("drivers") / "data" / dbc))
    if not dbc.is_file():
        raise ConfigError(f"{origin}: can.dbc: file {can.dbc} not found (looked beside the "
                          "rig config and among the shipped DBCs)")
    for k, v in can.map.items():
        if v.count(".") != 1:
            raise ConfigError(f"{origin}: can.map.{k}: expected 'Message.Signal', got {v!r}")
    for k in can.u95:
        if k not in can.map:
            raise ConfigError(f"{origin}: can.u95.{k}: not a channel of can.map (mapped: "
                              f"{', '.join(can.map) or 'none'})")
    # every mapped signal in the DBC, checked at load: before, a misspelt one passed
    # `plan check` and stopped the run at its first case, the pump already asked for
    from drivers.can_codec import (
        check_bus_load,
        check_heartbeat,
        check_map,
        cycle_time_s,
        load_dbc,
    )
    from drivers.errors import CanGatewayError

    try:
        db = load_dbc(dbc)
        check_map(db, can.map, origin)
        check_heartbeat(db, can.heartbeat_timeout_s, dbc.name, origin)
        check_bus_load(db, can.bitrate, origin)
        for name in cyclic:
            cycle_time_s(db.get_message_by_name(name), dbc.name)
    except KeyError as e:
        raise ConfigError(f"{origin}: can.dbc: {dbc.name}: no message {e}: the simulated "
                          "gateway sends it") from None
    except CanGatewayError as e:
        raise ConfigError(f"{origin}: can.dbc: {e}") from None
    return replace(can, dbc=dbc)


def parse_rig_config(data: Any, origin: str, base_dir: Path | None = None) -> RigConfig:
    f = validate(RigFile, data, origin, ConfigError)
    daq = f.daq
    if not daq.chunk_s < daq.buffer_s:
        raise ConfigError(f"{origin}: daq.chunk_s: must be below daq.buffer_s "
                          f"({daq.buffer_s:g} s), got {daq.chunk_s:g}")
    lines: dict[str, LineSpec] = {}
    for k, v in daq.lines.items():
        if k not in LINES:
            raise ConfigError(f"{origin}: daq.lines.{k}: {unknown_key(k, LINES)}")
        # a bare line name is the unchanged old form: active high, load energised when on
        lines[k] = v if isinstance(v, LineSpec) else LineSpec(
            v, False, "energised" if SAFE_STATE.get(k) else "de-energised")
    missing = [k for k in SAFE_STATE if k not in lines]
    if missing:      # else a knock never fires, or a "safe state" is claimed, never driven
        raise ConfigError(f"{origin}: daq.lines: no {' or '.join(missing)} line: the knock "
                          "is fired, and the safe state (knock released, dump open, pump "
                          "off) driven, through the knock, dump and pump lines; name each")
    if not daq.channels:
        raise ConfigError(f"{origin}: daq.channels: at least one channel is needed")
    chans: list[ChannelConfig] = []
    for i, spec in enumerate(daq.channels):
        _distinct(spec, i, origin, chans)
        chans.append(_channel(spec, i, origin))
    if daq.product is None and daq.backend in PRODUCT_NEEDED:
        raise ConfigError(f"{origin}: daq.product: missing (the {daq.backend} backend needs "
                          f"the device's product to check what it can do; one of "
                          f"{', '.join(PRODUCTS)})")
    if daq.product is not None:
        check_rig(origin, product(daq.product, origin), daq.rate_hz, chans)
    names = [c.name for c in chans]
    for i, fault in enumerate(f.sim.faults):
        kind = FAULT_KINDS[fault.kind]
        if kind.can_channel and fault.channel and (
                f.can is None or fault.channel not in f.can.map):
            raise ConfigError(f"{origin}: sim.faults[{i}].channel: {fault.kind} acts on "
                              f"the message of a channel of can.map "
                              f"({', '.join(f.can.map) if f.can else 'none'}), got "
                              f"{fault.channel!r}")
        if kind.on_channel and fault.channel not in names:
            raise ConfigError(f"{origin}: sim.faults[{i}].channel: {fault.kind} needs one of "
                              f"the channels ({', '.join(names)}), got {fault.channel!r}")
        if kind.magnitude is not None and not \
                kind.magnitude[0] <= fault.magnitude <= kind.magnitude[1]:
            raise ConfigError(f"{origin}: sim.faults[{i}].magnitude: {fault.kind} takes "
                              f"{kind.magnitude[0]:g} .. {kind.magnitude[1]:g} (0: "
                              f"{kind.default_magnitude:g}), got {fault.magnitude:g}")
        if kind.whole_magnitude and fault.magnitude != int(fault.magnitude):
            raise ConfigError(f"{origin}: sim.faults[{i}].magnitude: {fault.kind} takes a "
                              f"whole number, got {fault.magnitude:g}")
    if f.sim.perturbed or f.sim.true_parameters:
        from sim.parameters import SCHEMA

        for i, name in enumerate(f.sim.perturbed):
            if name not in SCHEMA:
                raise ConfigError(f"{origin}: sim.perturbed[{i}]: {name!r} is not a twin "
                                  f"parameter; {unknown_key(name, tuple(SCHEMA))}")
        for name in f.sim.true_parameters:
            if name not in SCHEMA:
                raise ConfigError(f"{origin}: sim.true_parameters.{name}: not a twin "
                                  f"parameter; {unknown_key(name, tuple(SCHEMA))}")
    if f.can is None:
        can = None
    else:
        from drivers.can_codec import SIM_GATEWAY_CYCLIC

        can = _resolve_dbc(f.can, origin, base_dir,
                           SIM_GATEWAY_CYCLIC if BACKENDS[daq.backend].simulates_gateway
                           else ())
    return RigConfig(
        name=f.rig.name or Path(origin).stem, origin=origin, backend=daq.backend,
        device=daq.device, rate_hz=daq.rate_hz, chunk_s=daq.chunk_s, buffer_s=daq.buffer_s,
        channels=tuple(chans), lines=lines, can=can, sim=f.sim,
        replay_file=Path(daq.replay_file) if daq.replay_file else None, product=daq.product,
        knock_delay_s=f.rig.knock_delay_s, sample_codec=f.recording.sample_codec)


def load_rig_config(name_or_path: str | Path = "sim") -> RigConfig:
    """A shipped rig by name ("sim", "ni") or a TOML file; raises :class:`ConfigError`."""
    p = shipped_or_path(name_or_path, "drivers", SHIPPED, ConfigError, "rig")
    if p.is_dir():
        raise ConfigError(f"{p}: is a folder; expected a rig TOML or a shipped rig name "
                          f"({', '.join(SHIPPED)})")
    return parse_rig_config(read_toml(p, ConfigError, "rig config"), str(p), p.parent)


__all__ = ["SAFE_STATE", "CanConfig", "ChannelConfig", "ConfigError", "FaultConfig",
           "LineSpec", "RigConfig",
           "SensorModel", "SimConfig", "load_rig_config", "parse_rig_config"]
