"""Rig configs shared by the benchmarks (loaded by file path: the scripts keep their
own folder off sys.path, because two of them share names with packages)."""

from __future__ import annotations

from dataclasses import replace

from drivers.calibration import Calibration
from drivers.config import ChannelConfig, RigConfig, SensorModel

EXTRA = (("p2_bar", "bar", 250.0), ("p3_bar", "bar", 100.0), ("q2_lpm", "l/min", 100.0))


def eight_channels(cfg: RigConfig, rate_hz: float | None = None) -> RigConfig:
    """The simulated rig's 5 channels plus p2, p3 and q2: 8 differential channels on a
    simultaneous-sampling PCIe-6356 (a USB-6009 refuses 8 x 100 kS/s, as NI-DAQmx would)."""
    chans = [replace(c, terminal="DIFF") for c in cfg.channels]
    for i, (name, unit, fs) in enumerate(EXTRA):
        chans.append(ChannelConfig(name, f"Dev1/ai{5 + i}", unit, -10.0, 10.0, "DIFF",
                                   Calibration.two_point(0.0, 0.0, 10.0, fs, unit),
                                   name, SensorModel(0.001, 0.002, 0.0015, 3000.0)))
    return replace(cfg, channels=tuple(chans), rate_hz=rate_hz or cfg.rate_hz,
                   product="PCIe-6356")
