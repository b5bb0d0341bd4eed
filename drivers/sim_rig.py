"""The ``sim`` DAQ backend: the simulated rig behind the NI-style interface.

Paced to the wall clock (samples exist when their time has come; reading later than
the buffer raises an overflow exactly as hardware does) or as fast as possible
(``speed="max"``: tests and ``--speed max``). Every output write is recorded in the
base class's line log, so tests assert on the safe state without hardware.
"""

from __future__ import annotations

import time

import numpy as np

from drivers.config import RigConfig
from drivers.daq import DAQBackend
from drivers.errors import DaqOverflowError
from drivers.rig_model import RigModel
from sim import Case, Parameters


class SimRigBackend(DAQBackend):
    def __init__(self, config: RigConfig, case: Case | None = None,
                 params: Parameters | None = None, speed: str | None = None,
                 gateway: bool = True):
        super().__init__(config)
        if config.product is not None:     # what NI-DAQmx would refuse at task start
            from drivers.products import check_rig, product

            check_rig(config.origin, product(config.product, config.origin), config.rate_hz,
                      config.channels)
        from sim.solvers.fast import warm_up

        warm_up()  # compile before the (simulated) hardware clock starts
        self.speed = speed or config.sim.speed
        if self.speed not in ("realtime", "max"):
            raise ValueError(f"speed must be 'realtime' or 'max', got {self.speed!r}")
        self.model = RigModel(config, case, params)
        self._t0 = 0.0
        self.gateway = None
        if gateway and config.can is not None:
            from drivers.sim_gateway import SimGateway

            self.gateway = SimGateway(config, self.model)
        self._overflow_done = False

    def _start_impl(self) -> None:
        self._t0 = time.monotonic()
        if self.gateway is not None:
            self.gateway.start()

    def available(self) -> int:
        """Samples acquired so far on the (simulated) hardware clock."""
        if self.speed == "max":
            return self.read_index + self.buffer_samples
        return int((time.monotonic() - self._t0) * self.rate_hz)

    def _read_volts_impl(self, first_index: int, n: int, out: np.ndarray) -> None:
        f = self.model.fault_active("daq_overflow", first_index / self.rate_hz)
        if f is not None and not self._overflow_done:
            self._overflow_done = True
            lost = int(f.magnitude) or self.buffer_samples
            raise DaqOverflowError(lost, f"DAQ buffer overflow (injected): {lost} samples "
                                         "per channel lost; the task must be restarted")
        end = first_index + n
        if self.speed == "realtime":
            while True:
                avail = self.available()
                if avail - first_index > self.buffer_samples:
                    raise DaqOverflowError(avail - first_index - self.buffer_samples)
                if avail >= end:
                    break
                time.sleep(min(0.002, (end - avail) / self.rate_hz))
        if self.gateway is not None:
            self.gateway.before_chunk(first_index)
        self.model.produce(first_index, n, out)
        if self.gateway is not None:
            self.gateway.after_chunk(first_index, n)

    def _write_line_impl(self, line: str, state: bool) -> None:
        k = self.read_index
        if line == "knock":
            self.model.set_knock_line(state, k)
        elif line == "pump":
            self.model.set_pump(state, k)
        elif line == "dump":
            self.model.set_dump(state, k)

    def faults_not_fired(self) -> list[str]:
        end = self.read_index / self.rate_hz
        return [f"{f.kind}{' on ' + f.channel if f.channel else ''} at start_s = "
                f"{f.start_s:g} s never acted (the case ended at {end:.2f} s)"
                for f in self.model.faults_not_fired()]

    def wait_for_reader(self, frames_received, timeout_s: float = 1.0) -> None:
        """Block until a bench-side reader has counted every frame the simulated gateway
        sent (``frames_received()`` returns its count). At full speed the rig outruns
        the reader thread; waiting here makes CAN checks independent of scheduling."""
        if self.gateway is None:
            return
        deadline = time.monotonic() + timeout_s
        while frames_received() < self.gateway.sent and time.monotonic() < deadline:
            time.sleep(0.0002)

    def _close_impl(self) -> None:
        if self.gateway is not None:
            self.gateway.stop()
