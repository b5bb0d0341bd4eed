"""Checks behind ``prvbench devices`` and the preflight of ``prvbench run``: is each
configured part usable here, and is it the device the config declares?"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

from drivers.backends import BACKENDS
from drivers.calibration_due import due_date, today, traceability_problems
from drivers.config import RigConfig
from drivers.errors import DriverError


@dataclass(frozen=True)
class DeviceCheck:
    part: str
    ok: bool
    detail: str
    info: bool = False   # informational row: never makes the check fail


def check_nidaqmx(config: RigConfig | None = None, verify: bool = True) -> DeviceCheck:
    """The runtime, the device by name, its product type against ``daq.product``, and
    (``verify``) the configured tasks verified by DAQmx without starting them."""
    from drivers.nidaqmx_backend import RUNTIME_HINT, NidaqmxBackend, import_nidaqmx

    try:
        nx = import_nidaqmx()
    except DriverError as e:
        return DeviceCheck("daq: nidaqmx", False, str(e))
    try:
        devices = {d.name: d for d in nx.system.System.local().devices}
    except nx.errors.Error as e:  # DaqNotFoundError derives from Error, not DaqError
        return DeviceCheck("daq: nidaqmx", False,
                           f"NI-DAQmx runtime not usable here ({type(e).__name__}: {e}); "
                           + RUNTIME_HINT)
    if config is None:
        return DeviceCheck("daq: nidaqmx", True, f"devices: {', '.join(devices) or 'none'}")
    dev = devices.get(config.device)
    if dev is None:
        return DeviceCheck("daq: nidaqmx", False, f"device {config.device!r} not found "
                                                  f"(present: {', '.join(devices) or 'none'})")
    try:
        product = str(dev.product_type)
    except nx.errors.Error as e:
        return DeviceCheck("daq: nidaqmx", False, f"{config.device}: product type unreadable "
                                                  f"({e})")
    if config.product is not None and product != config.product:
        return DeviceCheck("daq: nidaqmx", False,
                           f"{config.origin}: daq.product: the config says {config.product} "
                           f"but {config.device} is a {product}")
    if verify:
        try:
            NidaqmxBackend(config).verify()
        except DriverError as e:
            return DeviceCheck("daq: nidaqmx", False, str(e))
    return DeviceCheck("daq: nidaqmx", True, f"{config.device} is a {product}; "
                                             + ("tasks verified" if verify else "found"))


def check_daq(config: RigConfig) -> DeviceCheck:
    """The configured backend's own probe (the registry's, one per backend)."""
    try:
        return BACKENDS[config.backend].load().probe(config)
    except Exception as e:   # a probe reports, it never raises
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
    else:
        out.append(bus_load_check(db, config.can.bitrate))
    try:
        bus = open_bus(config.can)
        bus.shutdown()
        out.append(DeviceCheck(f"can: {config.can.interface}", True,
                               f"channel {config.can.channel} opens"))
    except Exception as e:
        out.append(DeviceCheck(f"can: {config.can.interface}", False, str(e)))
    return out


def check_scan(config: RigConfig) -> DeviceCheck:
    """When each channel is converted after the sample clock on the declared product (a
    multiplexed ADC converts the scan list in turn; information: the recordings keep the
    offsets the task really had, and their times include them)."""
    from drivers.products import PRODUCTS, convert_interval_s, scan_offsets_s

    prod = PRODUCTS.get(config.product or "")
    if prod is None:
        return DeviceCheck("daq: scan", True, "no product declared: channels taken as "
                           "sampled at once", info=True)
    dt = convert_interval_s(prod, config.rate_hz, len(config.channels))
    if dt == 0.0:
        return DeviceCheck("daq: scan", True, f"{prod.name}: every channel sampled at once",
                           info=True)
    order = ", ".join(f"{n} +{v * 1e6:.1f} us" for n, v in scan_offsets_s(
        [c.name for c in config.channels], dt).items())
    return DeviceCheck("daq: scan", True, f"{prod.name}: one ADC, the channels converted in "
                       f"turn {dt * 1e6:.1f} us apart (NI-DAQmx's default; a task's own is "
                       f"recorded): {order}", info=True)


def bus_load_check(db, bitrate: int) -> DeviceCheck:
    """How much of the bus the DBC's cyclic frames take at worst: past BUS_LOAD_WARN the
    lowest-priority frames are delayed past their cycle (a warning), past the bus it
    cannot work (refused at load already)."""
    from drivers.can_codec import BUS_LOAD_WARN, bus_load

    load, per = bus_load(db, bitrate)
    top = ", ".join(f"{n} {b / 1e3:.1f}" for n, b in per[:3])
    detail = (f"the DBC's cyclic frames take {100 * load:.1f} % of {bitrate / 1e3:g} kbit/s "
              f"at worst (bit stuffing counted; kbit/s: {top})")
    if load > BUS_LOAD_WARN:
        return DeviceCheck("can: bus load", load <= 1.0, detail + f": above "
                           f"{100 * BUS_LOAD_WARN:.0f} %, the lowest-priority frames "
                           "(commands, acks) wait behind the cyclic ones")
    return DeviceCheck("can: bus load", True, detail, info=True)


def check_calibrations(config: RigConfig, on: dt.date | None = None) -> DeviceCheck:
    """Every transducer's certificate valid on ``on`` (today): on a rig that measures a
    valve a failure; on a simulated one there is no certificate to keep, so information."""
    on = on or today()
    problems = traceability_problems(config.certificates(), on)
    real = BACKENDS[config.backend].measures_a_valve
    if not real:
        return DeviceCheck("calibration", True, "simulated transducers: no certificate "
                           "is checked", info=True)
    if problems:
        return DeviceCheck("calibration", False, "; ".join(problems))
    dues = [(due_date(c.date, c.due), c.channel) for c in config.certificates()
            if c.is_transducer]
    first, who = min(dues) if dues else (None, "")
    return DeviceCheck("calibration", True, "every transducer's certificate is valid" + (
        f" (the first due: {who} on {first.isoformat()}, in {(first - on).days} days)"
        if first else ""))


def check_outputs(config: RigConfig) -> list[DeviceCheck]:
    """Informational: lines the safe state energises (not fail-safe), the watchdog."""
    out = []
    bad = config.energised_in_safe_state()
    if bad:
        out.append(DeviceCheck("outputs", True, f"the safe state ENERGISES {', '.join(bad)}: "
                               "a dead process or unplugged USB leaves it as it was; wire it "
                               "de-energise-to-safe (README, 'Wiring the rig safely')",
                               info=True))
    if "watchdog" not in config.lines:
        out.append(DeviceCheck("outputs", True, "no watchdog output: nothing outside the PC "
                               "notices a hung or killed process", info=True))
    return out


def check_all(config: RigConfig) -> list[DeviceCheck]:
    from drivers.rig_lock import RigBusyError, holding

    try:       # a rig in use is not probed: verifying its tasks could disturb the run
        with holding(config):
            checks = [check_daq(config), check_scan(config), check_calibrations(config),
                      *check_can(config), *check_outputs(config)]
    except RigBusyError as e:
        checks = [DeviceCheck("rig", False, e.in_use("not probed") if e.holder else str(e)),
                  check_calibrations(config)]
    if config.backend != "nidaqmx":  # say what a real rig would need, without failing
        ni = check_nidaqmx()
        checks.append(DeviceCheck("daq: nidaqmx (not configured)", True,
                                  ("usable: " if ni.ok else "not usable here: ") + ni.detail,
                                  info=True))
    return checks


__all__ = ["DeviceCheck", "check_all", "check_calibrations", "check_can", "check_daq",
           "check_nidaqmx", "check_outputs"]
