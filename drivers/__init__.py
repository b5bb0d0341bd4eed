"""prvbench drivers room: the DAQ abstraction and its backends, the CAN gateway.

Public surface (imported on first use, so a backend's vendor SDK loads only when chosen):
    load_rig_config, RigConfig, ConfigError     the rig config, strictly validated
    open_daq, DAQBackend, Chunk                 the NI-style DAQ abstraction
    CanGateway                                  the bench side of the CAN gateway
"""

from __future__ import annotations

import importlib

_EXPORTS = {"load_rig_config": "drivers.config", "RigConfig": "drivers.config",
            "ConfigError": "drivers.errors", "DriverError": "drivers.errors",
            "open_daq": "drivers.daq", "DAQBackend": "drivers.daq", "Chunk": "drivers.daq",
            "CanGateway": "drivers.can_gateway"}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'drivers' has no attribute {name!r}")


__all__ = sorted(_EXPORTS)
