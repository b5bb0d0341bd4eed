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
    # what a recording made on this backend is, as a report states it beside its verdict
    data_source: str = "measured on the bench"
    measures_a_valve: bool = True   # its verdict is about a valve, not the software
    # it brings its own CAN gateway counterpart (drivers.sim_gateway), which sends the
    # DBC's cyclic messages at their stated cycle times: a DBC for it must state them
    simulates_gateway: bool = False

    def load(self) -> type:
        mod, cls = self.target.split(":")
        return getattr(importlib.import_module(mod), cls)


BACKENDS: dict[str, BackendEntry] = {
    "sim": BackendEntry("drivers.sim_rig:SimRigBackend",
                        "simulated Fig.2 rig (the twin behind an NI-style DAQ)", physical=False,
                        data_source="simulated rig: a model of the bench, not a measurement "
                                    "of a valve", measures_a_valve=False,
                        simulates_gateway=True),
    "nidaqmx": BackendEntry("drivers.nidaqmx_backend:NidaqmxBackend",
                            "NI hardware through NI-DAQmx (extra `ni`)",
                            data_source="measured on the bench (NI hardware)"),
    "replay": BackendEntry("drivers.replay:ReplayBackend",
                           "a recording played back through the DAQ interface",
                           data_source="a replay of an earlier recording: its data again, "
                                       "not a new test of a valve", measures_a_valve=False),
}
UNKNOWN_SOURCE = "unknown: the recording does not say which rig made it"

__all__ = ["BACKENDS", "UNKNOWN_SOURCE", "BackendEntry"]
