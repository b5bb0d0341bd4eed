"""Helpers for driver tests: a simulated rig brought up to its operating point."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from drivers.config import RigConfig, SensorModel, TransducerSpec, load_rig_config
from drivers.daq import Chunk
from drivers.rig_model import RISE_SETTLE_S
from drivers.sim_rig import SimRigBackend
from sim import Case


def rig_config(faults=(), channel: str | None = None, **sim_kw) -> RigConfig:
    """The shipped simulated rig at full speed with ``faults`` (any sequence of
    FaultConfig) and, if given, its own CAN ``channel`` (a virtual bus of its own)."""
    cfg = load_rig_config("sim").with_sim(speed="max", **sim_kw)
    cfg = replace(cfg, sim=replace(cfg.sim, faults=tuple(faults)))
    return replace(cfg, can=replace(cfg.can, channel=channel)) if channel else cfg


def days(n: int) -> str:
    """The ISO date ``n`` days from today (certificates relative to today mean the same
    on any day the tests run)."""
    import datetime as dt

    return (dt.date.today() + dt.timedelta(days=n)).isoformat()


def ni_rig(tmp_path, p2v_cert: str | None = None, name: str = "rig.toml") -> RigConfig:
    """The shipped NI rig written to ``tmp_path / name``, its transducers certified 30
    days ago (due in a year) and, if given, p2V's certificate replaced by ``p2v_cert``
    (TOML keys), as a lab enters them."""
    from pathlib import Path

    text = Path(load_rig_config("ni").origin).read_text()
    text = text.replace('date = "2026-11-02"', f'date = "{days(-30)}"')
    if p2v_cert is not None:
        old = f'serial = "HM20-100-1187", date = "{days(-30)}"'
        assert old in text
        text = text.replace(old, f'serial = "HM20-100-1187", {p2v_cert}')
    path = tmp_path / name
    path.write_text(text)
    return load_rig_config(path)


def bring_up(daq: SimRigBackend) -> list[Chunk]:
    """Pump on, dump closed, read until the rise has settled; returns the chunks read."""
    daq.write_line("dump", False)
    daq.write_line("pump", True)
    chunks = []
    n = int((RISE_SETTLE_S + 0.1) * daq.rate_hz / daq.config.chunk_samples) + 1
    for _ in range(n):
        chunks.append(_copy(daq.read()))
    return chunks


def read_for(daq: SimRigBackend, seconds: float) -> list[Chunk]:
    n = round(seconds * daq.rate_hz / daq.config.chunk_samples)
    return [_copy(daq.read()) for _ in range(n)]


def _copy(c: Chunk) -> Chunk:
    return Chunk(c.names, c.units, c.rate_hz, c.volts[:, : c.n].copy(), c.values[:, : c.n].copy(),
                 c.first_index, c.n)


def joined(chunks: list[Chunk], name: str) -> tuple[np.ndarray, np.ndarray]:
    return (np.concatenate([c.t_s for c in chunks]), np.concatenate([c[name] for c in chunks]))


def make_rig(case: Case | None = None, faults=(), gateway: bool = False, **sim_kw
             ) -> SimRigBackend:
    return SimRigBackend(rig_config(faults, **sim_kw), case=case, gateway=gateway)


def sync_gateway(gw, daq, timeout: float = 5.0) -> None:
    """The reader has taken every frame the simulated gateway sent (as the loop waits)."""
    daq.wait_for_reader(lambda: gw.counters.frames, timeout)


def matching_rig_recordings(out, *, seed: int, spread: float, params: tuple[str, ...],
                            sensor_errors: bool) -> tuple[RigConfig, list[str]]:
    """One knock at each Fig.4 volume from a rig whose structure matches the twin's (world
    "twin": no friction, air, temperature or scatter) but whose ``params`` deviate by a
    seeded ``spread``; its noise draws pinned. ``sensor_errors``: the shipped
    transducers' gain, offset and bandwidth errors with their datasheets; else noise and
    ADC quantisation only, on ideal datasheets (errors a fit does not model would bias
    it). For the calibration tests and tests/benchmarks/calibration.py."""
    from bench.plan import load_plan
    from bench.run import run

    rig = load_rig_config("sim").with_sim(speed="max", perturbed=params, perturbation=spread,
                                          seed=seed, world="twin", noise_run=0)
    if not sensor_errors:
        rig = replace(rig, channels=tuple(
            replace(c, sensor=SensorModel(noise_v=c.sensor.noise_v),
                    transducer=TransducerSpec()) for c in rig.channels))
    plan = load_plan()
    plan = replace(plan, cases=tuple(replace(c, repetitions=1) for c in plan.cases[:3]))
    r = run(plan, rig, out, report=False, rrd=False, catalogue=False)
    if r.outcome != "done":
        raise RuntimeError(f"seed {seed}: the run ended {r.outcome}: {r.message}")
    return rig, [str(p) for p in r.recordings]
