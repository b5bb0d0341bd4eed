"""Rig configs (TOML): DAQ channels with calibrations, digital lines, CAN, the sim rig.

``load_rig_config("sim")`` loads the shipped simulated rig; a path loads a user's file.
Every problem raises :class:`ConfigError` naming the file, the key and the reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from drivers.calibration import Calibration
from drivers.errors import ConfigError
from sim.toml_files import read_toml, shipped_or_path

BACKENDS = ("sim", "nidaqmx", "replay")
TERMINALS = ("RSE", "NRSE", "DIFF", "PSEUDO_DIFF", "DEFAULT")
FAULT_KINDS = ("open_wire", "stuck", "noise_burst", "drift", "daq_overflow", "can_silence",
               "can_bus_off", "knock_no_fire")
CHANNEL_FAULTS = ("open_wire", "stuck", "noise_burst", "drift")
LINES = ("knock", "dump", "pump")
SHIPPED = {"sim": "sim_rig.toml", "ni": "ni_rig.toml"}


@dataclass(frozen=True)
class SensorModel:
    """Non-idealities of a simulated transducer + signal path."""

    gain_error: float = 0.0      # relative
    offset_v: float = 0.0        # V
    noise_v: float = 0.0         # V rms
    bandwidth_hz: float = 0.0    # first-order; 0 = ideal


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
    sensor: SensorModel = SensorModel()


@dataclass(frozen=True)
class FaultConfig:
    kind: str
    start_s: float
    duration_s: float = float("inf")
    channel: str = ""
    magnitude: float = 0.0       # kind-specific: drift V/s, noise V rms, lost samples


@dataclass(frozen=True)
class CanConfig:
    interface: str = "virtual"
    channel: str = "prvbench"
    bitrate: int = 500_000
    dbc: Path = Path()
    map: dict[str, str] = field(default_factory=dict)   # bench channel -> "Message.Signal"
    heartbeat_timeout_s: float = 0.35
    receive_own_messages: bool = False


@dataclass(frozen=True)
class SimConfig:
    seed: int = 1
    perturbation: float = 0.03
    knock_delay_s: float = 0.0015
    knock_jitter_s: float = 0.0002
    adc_bits: int = 14
    speed: str = "realtime"       # realtime | max
    faults: tuple[FaultConfig, ...] = ()
    perturbed: tuple[str, ...] = ()   # twin parameters the rig deviates in (default set)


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
    lines: dict[str, str]
    can: CanConfig | None
    sim: SimConfig
    replay_file: Path | None = None

    @property
    def chunk_samples(self) -> int:
        return max(1, round(self.chunk_s * self.rate_hz))

    def channel(self, name: str) -> ChannelConfig:
        for c in self.channels:
            if c.name == name:
                return c
        raise KeyError(name)

    def with_sim(self, **kw: Any) -> RigConfig:
        from dataclasses import replace

        return replace(self, sim=replace(self.sim, **kw))

    def with_backend(self, backend: str, **kw: Any) -> RigConfig:
        from dataclasses import replace

        return replace(self, backend=backend, **kw)


def _get(tbl: dict, key: str, origin: str, where: str, typ: type | tuple, default: Any = ...):
    if key not in tbl:
        if default is ...:
            raise ConfigError(f"{origin}: {where}.{key}: missing")
        return default
    v = tbl[key]
    ok = isinstance(v, typ) and not (isinstance(v, bool) and typ in (int, float, (int, float)))
    if not ok:
        raise ConfigError(f"{origin}: {where}.{key}: expected {getattr(typ, '__name__', typ)}, "
                          f"got {v!r}")
    return v


NUM = (int, float)


def _calibration(tbl: dict, origin: str, where: str, unit: str, rng: tuple) -> Calibration:
    kind = _get(tbl, "kind", origin, where, str)
    serial = _get(tbl, "serial", origin, where, str, "")
    date = str(_get(tbl, "date", origin, where, (str, object), ""))
    if kind == "linear":
        pts = _get(tbl, "points", origin, where, list)
        if len(pts) != 2 or not all(isinstance(p, list) and len(p) == 2 for p in pts):
            raise ConfigError(f"{origin}: {where}.points: expected [[V1, value1], [V2, value2]]")
        (v1, e1), (v2, e2) = pts
        try:
            return Calibration.two_point(float(v1), float(e1), float(v2), float(e2), unit,
                                         serial, date, rng)
        except ConfigError as e:
            raise ConfigError(f"{origin}: {where}: {e}") from None
    if kind == "polynomial":
        coeffs = _get(tbl, "coeffs", origin, where, list)
        try:
            return Calibration.polynomial(tuple(float(c) for c in coeffs), unit, serial, date,
                                          rng)
        except (ConfigError, TypeError, ValueError) as e:
            raise ConfigError(f"{origin}: {where}: {e}") from None
    raise ConfigError(f"{origin}: {where}.kind: must be 'linear' or 'polynomial', got {kind!r}")


def parse_rig_config(data: dict, origin: str, base_dir: Path | None = None) -> RigConfig:
    rig = _get(data, "rig", origin, "", dict, {})
    daq = _get(data, "daq", origin, "", dict)
    backend = _get(daq, "backend", origin, "daq", str)
    if backend not in BACKENDS:
        raise ConfigError(f"{origin}: daq.backend: must be one of {', '.join(BACKENDS)}, "
                          f"got {backend!r}")
    rate = float(_get(daq, "rate_hz", origin, "daq", NUM))
    if not 1.0 <= rate <= 2e6:
        raise ConfigError(f"{origin}: daq.rate_hz: {rate:g} outside 1 .. 2e6 S/s")
    chunk_s = float(_get(daq, "chunk_s", origin, "daq", NUM, 0.01))
    buffer_s = float(_get(daq, "buffer_s", origin, "daq", NUM, 1.0))
    if not 0 < chunk_s < buffer_s:
        raise ConfigError(f"{origin}: daq.chunk_s: must be > 0 and below daq.buffer_s")
    lines = _get(daq, "lines", origin, "daq", dict, {})
    for k in lines:
        if k not in LINES:
            raise ConfigError(f"{origin}: daq.lines.{k}: unknown line (known: {', '.join(LINES)})")
    chans = []
    names = set()
    for i, ch in enumerate(_get(daq, "channels", origin, "daq", list)):
        where = f"daq.channels[{i}]"
        if not isinstance(ch, dict):
            raise ConfigError(f"{origin}: {where}: expected a table")
        name = _get(ch, "name", origin, where, str)
        where = f"daq.channels[{i}] ({name})"
        if name in names:
            raise ConfigError(f"{origin}: {where}.name: duplicate channel name")
        names.add(name)
        unit = _get(ch, "unit", origin, where, str)
        min_v = float(_get(ch, "min_v", origin, where, NUM, -10.0))
        max_v = float(_get(ch, "max_v", origin, where, NUM, 10.0))
        if not min_v < max_v:
            raise ConfigError(f"{origin}: {where}.min_v: must be below max_v")
        term = _get(ch, "terminal", origin, where, str, "RSE")
        if term not in TERMINALS:
            raise ConfigError(f"{origin}: {where}.terminal: must be one of {', '.join(TERMINALS)}")
        cal = _calibration(_get(ch, "calibration", origin, where, dict), origin,
                           f"{where}.calibration", unit, (min_v, max_v))
        s = _get(ch, "sensor", origin, where, dict, {})
        sensor = SensorModel(**{k: float(_get(s, k, origin, f"{where}.sensor", NUM, 0.0))
                                for k in ("gain_error", "offset_v", "noise_v", "bandwidth_hz")})
        extra = set(s) - {"gain_error", "offset_v", "noise_v", "bandwidth_hz"}
        if extra:
            raise ConfigError(f"{origin}: {where}.sensor: unknown key(s) {', '.join(extra)}")
        chans.append(ChannelConfig(name, _get(ch, "physical_channel", origin, where, str), unit,
                                   min_v, max_v, term, cal, _get(ch, "signal", origin, where,
                                                                 str, name), sensor))
    if not chans:
        raise ConfigError(f"{origin}: daq.channels: at least one channel is needed")
    can_cfg = None
    if "can" in data:
        c = _get(data, "can", origin, "", dict)
        dbc = Path(_get(c, "dbc", origin, "can", str))
        if not dbc.is_absolute():
            cand = (base_dir / dbc) if base_dir else dbc
            dbc = cand if cand.exists() else Path(str(resources.files("drivers") / "data" / dbc))
        if not dbc.exists():
            raise ConfigError(f"{origin}: can.dbc: file {dbc} not found")
        cmap = _get(c, "map", origin, "can", dict, {})
        for k, v in cmap.items():
            if not isinstance(v, str) or v.count(".") != 1:
                raise ConfigError(f"{origin}: can.map.{k}: expected 'Message.Signal', got {v!r}")
        can_cfg = CanConfig(
            interface=_get(c, "interface", origin, "can", str, "virtual"),
            channel=str(_get(c, "channel", origin, "can", (str, int), "prvbench")),
            bitrate=int(_get(c, "bitrate", origin, "can", int, 500_000)), dbc=dbc,
            map=dict(cmap),
            heartbeat_timeout_s=float(_get(c, "heartbeat_timeout_s", origin, "can", NUM, 0.35)))
    s = _get(data, "sim", origin, "", dict, {})
    faults = []
    for i, f in enumerate(_get(s, "faults", origin, "sim", list, [])):
        where = f"sim.faults[{i}]"
        kind = _get(f, "kind", origin, where, str)
        if kind not in FAULT_KINDS:
            raise ConfigError(f"{origin}: {where}.kind: must be one of {', '.join(FAULT_KINDS)}")
        chan = _get(f, "channel", origin, where, str, "")
        if kind in CHANNEL_FAULTS and chan not in names:
            raise ConfigError(f"{origin}: {where}.channel: {kind} needs one of the channels "
                              f"({', '.join(sorted(names))}), got {chan!r}")
        faults.append(FaultConfig(kind, float(_get(f, "start_s", origin, where, NUM)),
                                  float(_get(f, "duration_s", origin, where, NUM, float("inf"))),
                                  chan, float(_get(f, "magnitude", origin, where, NUM, 0.0))))
    speed = _get(s, "speed", origin, "sim", str, "realtime")
    if speed not in ("realtime", "max"):
        raise ConfigError(f"{origin}: sim.speed: must be 'realtime' or 'max', got {speed!r}")
    sim = SimConfig(seed=int(_get(s, "seed", origin, "sim", int, 1)),
                    perturbation=float(_get(s, "perturbation", origin, "sim", NUM, 0.03)),
                    knock_delay_s=float(_get(s, "knock_delay_s", origin, "sim", NUM, 0.0015)),
                    knock_jitter_s=float(_get(s, "knock_jitter_s", origin, "sim", NUM, 0.0002)),
                    adc_bits=int(_get(s, "adc_bits", origin, "sim", int, 14)), speed=speed,
                    faults=tuple(faults),
                    perturbed=tuple(_get(s, "perturbed", origin, "sim", list, [])))
    replay = daq.get("replay_file")
    return RigConfig(
        name=_get(rig, "name", origin, "rig", str, Path(origin).stem), origin=origin,
        backend=backend, device=_get(daq, "device", origin, "daq", str, "Dev1"), rate_hz=rate,
        chunk_s=chunk_s, buffer_s=buffer_s, channels=tuple(chans), lines=dict(lines),
        can=can_cfg, sim=sim, replay_file=Path(replay) if replay else None)


def load_rig_config(name_or_path: str | Path = "sim") -> RigConfig:
    """A shipped rig by name ("sim", "ni") or a TOML file."""
    p = shipped_or_path(name_or_path, "drivers", SHIPPED)
    return parse_rig_config(read_toml(p, ConfigError, "rig config"), str(p), p.parent)
