"""Checks behind ``prvbench devices``: is each configured backend usable here?"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.config import RigConfig
from drivers.errors import DriverError


@dataclass(frozen=True)
class DeviceCheck:
    part: str
    ok: bool
    detail: str
    info: bool = False   # informational row: never makes the check fail


def check_nidaqmx(config: RigConfig | None = None) -> DeviceCheck:
    from drivers.nidaqmx_backend import RUNTIME_HINT, import_nidaqmx

    try:
        nx = import_nidaqmx()
    except DriverError as e:
        return DeviceCheck("daq: nidaqmx", False, str(e))
    try:
        names = [d.name for d in nx.system.System.local().devices]
    except nx.errors.Error as e:  # DaqNotFoundError derives from Error, not DaqError
        return DeviceCheck("daq: nidaqmx", False,
                           f"NI-DAQmx runtime not usable here ({type(e).__name__}: {e}); "
                           + RUNTIME_HINT)
    if config is not None and config.device not in names:
        return DeviceCheck("daq: nidaqmx", False, f"device {config.device!r} not found "
                                                  f"(present: {', '.join(names) or 'none'})")
    return DeviceCheck("daq: nidaqmx", True, f"devices: {', '.join(names) or 'none'}")


def check_daq(config: RigConfig) -> DeviceCheck:
    if config.backend == "nidaqmx":
        return check_nidaqmx(config)
    try:
        if config.backend == "sim":
            from drivers.sim_rig import SimRigBackend

            d = SimRigBackend(config, speed="max", gateway=False)
            with d:
                c = d.read()
            return DeviceCheck("daq: sim", True,
                               f"simulated rig, {len(c.names)} channels at {config.rate_hz:g} "
                               f"S/s; operating point p1 {d.model.op_point['p1_bar']:.1f} bar, "
                               f"p2V {d.model.op_point['p2v_bar']:.1f} bar")
        from drivers.replay import ReplayBackend

        r = ReplayBackend(config)
        return DeviceCheck("daq: replay", True, f"{r.recording.path}: {r.n_samples} samples")
    except Exception as e:
        return DeviceCheck(f"daq: {config.backend}", False, f"{type(e).__name__}: {e}")


def check_can(config: RigConfig) -> list[DeviceCheck]:
    if config.can is None:
        return [DeviceCheck("can", True, "no [can] section: no gateway configured")]
    from drivers.can_codec import check_map, load_dbc
    from drivers.can_gateway import open_bus

    out = []
    try:
        db = load_dbc(config.can.dbc)
        check_map(db, config.can.map, config.origin)
        out.append(DeviceCheck("can: dbc", True, f"{config.can.dbc.name}: {len(db.messages)} "
                                                 f"messages, map of {len(config.can.map)} "
                                                 "channels matches"))
    except Exception as e:
        out.append(DeviceCheck("can: dbc", False, str(e)))
    try:
        bus = open_bus(config.can)
        bus.shutdown()
        out.append(DeviceCheck(f"can: {config.can.interface}", True,
                               f"channel {config.can.channel} opens"))
    except Exception as e:
        out.append(DeviceCheck(f"can: {config.can.interface}", False, str(e)))
    return out


def check_all(config: RigConfig) -> list[DeviceCheck]:
    checks = [check_daq(config), *check_can(config)]
    if config.backend != "nidaqmx":  # say what a real rig would need, without failing
        ni = check_nidaqmx()
        checks.append(DeviceCheck("daq: nidaqmx (not configured)", True,
                                  ("usable: " if ni.ok else "not usable here: ") + ni.detail,
                                  info=True))
    return checks
