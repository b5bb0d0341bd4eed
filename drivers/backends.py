"""The DAQ backend registry: the one place that names every backend.

A rig config's ``daq.backend`` is a key of :data:`BACKENDS`; the class is imported only
when chosen (python-can's interface registry), so ``nidaqmx`` loads only on a real rig.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class BackendEntry:
    target: str          # "module:Class"
    description: str
    physical: bool = True    # a real rig: its operator steps need a person, no --speed

    def load(self) -> type:
        mod, cls = self.target.split(":")
        return getattr(importlib.import_module(mod), cls)


BACKENDS: dict[str, BackendEntry] = {
    "sim": BackendEntry("drivers.sim_rig:SimRigBackend",
                        "simulated Fig.2 rig (the twin behind an NI-style DAQ)", physical=False),
    "nidaqmx": BackendEntry("drivers.nidaqmx_backend:NidaqmxBackend",
                            "NI hardware through NI-DAQmx (extra `ni`)"),
    "replay": BackendEntry("drivers.replay:ReplayBackend",
                           "a recording played back through the DAQ interface"),
}

__all__ = ["BACKENDS", "BackendEntry"]
