"""The ``sim`` DAQ backend: the simulated rig behind the NI-style interface, as awkward
as the hardware it stands for.

- Clocks: paced to the wall clock (samples exist when their time has come) or as fast
  as possible (``speed="max"``: tests and ``--speed max``), where the host's monotonic
  clock is simulated too (:meth:`host_time` advances with the acquisition, plus the USB
  transfer latency), so every time-based check behaves as in real time. The DAQ's
  sample clock drifts against the host's (``sim.daq_clock_drift_ppm``), as a crystal
  does.
- Overflow: DAQmx's default "do not overwrite": when the buffer fills the acquisition
  stops, the read fails with the exact count of samples the hardware could not take,
  and the task must be restarted. ``daq_fifo_overflow`` raises the device-FIFO error a
  USB device gives (-200361).
- Outputs: DO writes are software-timed as on a USB-6009: they take effect at the
  hardware's current sample plus a latency with jitter (``sim.do_latency_s``,
  ``sim.do_jitter_s``; default the product's), not at the next sample the loop reads; at
  full speed the hardware also runs ahead of the reader by a seeded lag of up to two
  chunks, as a loaded host does.
- CAN: the gateway counterpart stamps frames on an adapter clock (epoch seconds, offset
  and drift) and the bench's adapter (:class:`drivers.sim_adapter.SimAdapterBus`) has
  the faults a real one has.
- Device limits of the declared product are enforced at construction, as NI-DAQmx
  refuses a task it cannot run.
Every output write is recorded in the base class's line log, so tests assert on the
safe state without hardware.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from drivers.config import RigConfig
from drivers.daq import DAQBackend
from drivers.daqmx_codes import DEVICE_NOT_PRESENT, FIFO_OVERFLOW, READ_TIMEOUT, read_timeout_s
from drivers.errors import DaqError, DaqOverflowError
from drivers.fault_kinds import magnitude_of
from drivers.rig_model import RigModel
from sim import Case

USB_LATENCY_S = 0.001     # a chunk reaches the host this long after its last sample


class SimRigBackend(DAQBackend):
    def __init__(self, config: RigConfig, case: Case | None = None,
                 speed: str | None = None, gateway: bool = True):
        super().__init__(config)
        if config.product is not None:     # what NI-DAQmx would refuse at task start
            from drivers.products import check_rig, product

            self.product = product(config.product, config.origin)
            check_rig(config.origin, self.product, config.rate_hz, config.channels)
        else:
            self.product = None
        from sim.solvers.fast import warm_up

        warm_up()  # compile before the (simulated) hardware clock starts
        self.speed = speed or config.sim.speed
        if self.speed not in ("realtime", "max"):
            raise ValueError(f"speed must be 'realtime' or 'max', got {self.speed!r}")
        self._want_gateway = gateway
        self._t0 = 0.0
        self._host0 = time.monotonic()
        self._produced = 0
        self._io_rng = np.random.default_rng(config.sim.seed + 3000)
        self._lag = 0
        self._last_do = 0.0        # USB transfers arrive in order (samples)
        # the DAQ's crystal is off from the host's clock by a few tens of ppm
        self._clock_hz = self.rate_hz * (1.0 + config.sim.daq_clock_drift_ppm * 1e-6)
        self.gateway = None
        self._adapter = None       # the bench's CAN adapter, once can_bus() made it
        self.configure_case(case)

    # -- optional hooks of DAQBackend ------------------------------------------------
    @classmethod
    def probe(cls, config: RigConfig):
        from drivers.devices import DeviceCheck

        d = cls(config, speed="max", gateway=False)
        with d:
            c = d.read()
        return DeviceCheck("daq: sim", True,
                           f"simulated {config.product or 'DAQ'}, {len(c.names)} channels at "
                           f"{config.rate_hz:g} S/s; operating point p1 "
                           f"{d.model.op_point['p1_bar']:.1f} bar, p2V "
                           f"{d.model.op_point['p2v_bar']:.1f} bar")

    def configure_case(self, case: Case | None, plant: dict | None = None) -> None:
        """Play ``case`` with the rig's own true parameters (before start), its oil as
        the previous case left it (``plant``, else this session's model, else the run's
        starting ``sim.oil_temp_degc``).

        The simulated valve is the shipped design (the twin's own file) with this
        config's deviations (``[sim]``): the twin's parameter file (``--params``) never
        moves it, as a real valve does not follow the file it is judged against; a wrong
        twin file shows as a model error here too."""
        before = getattr(self, "model", None)
        oil = (plant or {}).get("oil_temp_degc", None if before is None
                                else before.oil_temp_degc)
        self.model = RigModel(self.config, case, oil)
        # a multiplexed ADC converts the scan list in order: each channel a little later
        self.model.shift = {k: v * self.rate_hz for k, v in self.sample_offsets_s().items()}
        if self.gateway is not None:
            self.gateway.model = self.model
        elif self._want_gateway and self.config.can is not None:
            from drivers.sim_gateway import SimGateway

            self.gateway = SimGateway(self.config, self.model, self.host_time)

    def plant_state(self) -> dict:
        return {"oil_temp_degc": self.model.oil_temp_degc}

    def host_time(self) -> float:
        """The host's monotonic clock; simulated at full speed (the acquisition's time
        plus the transfer latency), so heartbeats and timeouts are on one time base."""
        if self.speed == "realtime":
            return time.monotonic()
        return self._host0 + self._produced / self._clock_hz + USB_LATENCY_S

    def hardware_index(self) -> int:
        """Samples the device has acquired now: ahead of what the loop has read (in real
        time by the wall clock, at full speed by a seeded loop lag)."""
        if self.speed == "realtime":
            return max(self.read_index, int((time.monotonic() - self._t0) * self._clock_hz))
        return self.read_index + self._lag

    def can_bus(self):
        """The bench's CAN adapter, with the adapter faults of ``[[sim.faults]]``."""
        if self.config.can is None:
            return None
        from drivers.sim_adapter import SimAdapterBus

        self._adapter = SimAdapterBus(self.config.can, lambda kind: self.model.fault_active(
            kind, self._produced / self.rate_hz), seed=self.model.draw_key)
        return self._adapter

    def sync(self, frames_received: Callable[[], int], timeout_s: float = 1.0) -> None:
        """At full speed, wait until the bench's reader has taken every frame the
        gateway counterpart sent (in real time it keeps up by itself), so CAN checks do
        not depend on thread scheduling."""
        if self.gateway is None or self.speed != "max":
            return
        deadline = time.monotonic() + timeout_s
        adapter = self._adapter

        def lost() -> int:
            return 0 if adapter is None else adapter.never_delivered
        while frames_received() + lost() < self.gateway.sent and time.monotonic() < deadline:
            time.sleep(0.0002)

    wait_for_reader = sync      # the name the driver tests use

    def faults_acted(self) -> list[str]:
        return [f"{_named(f)} from {f.start_s:g} s" for f in self.model.faults_acted()]

    def faults_not_fired(self) -> list[str]:
        end = self.read_index / self.rate_hz
        return [f"{_named(f)} at start_s = {f.start_s:g} s never acted (the case ended at "
                f"{end:.2f} s)"
                for f in self.model.faults_not_fired()]

    # -- the DAQBackend hooks --------------------------------------------------------
    def _start_impl(self) -> None:
        self._t0 = time.monotonic()
        self._host0 = self._t0
        self._produced = 0
        if self.gateway is not None:
            self.gateway.start()

    def available(self) -> int:
        """Samples acquired so far on the (simulated) hardware clock."""
        if self.speed == "max":
            return self.read_index + self.buffer_samples
        return int((time.monotonic() - self._t0) * self._clock_hz)

    def _unplugged(self, t: float) -> None:
        if self.model.fault_active("daq_unplugged", t) is not None:
            raise DaqError(f"NI-DAQmx: device {self.config.device} is not present (error "
                           f"{DEVICE_NOT_PRESENT}, injected): USB cable removed or the "
                           "device reset")

    def _read_volts_impl(self, first_index: int, n: int, out: np.ndarray) -> None:
        t = first_index / self.rate_hz
        self._unplugged(t)
        if self.model.fault_active("daq_stalled", t) is not None:
            if self.speed == "realtime":      # DAQmx waits out the read's timeout first
                time.sleep(read_timeout_s(self.config.chunk_s, n, self.rate_hz))
            raise DaqError(f"NI-DAQmx read failed: some or all of the samples requested "
                           f"have not yet been acquired (error {READ_TIMEOUT}, injected): "
                           "the sample clock stopped")
        f = self.model.fault_active("daq_overflow", t)
        if f is not None:
            lost = int(f.magnitude) or self.buffer_samples
            raise DaqOverflowError(lost, f"DAQ buffer overflow (injected): the acquisition "
                                         f"stopped, {lost} samples per channel lost; the "
                                         "task must be restarted")
        f = self.model.fault_active("daq_fifo_overflow", t)
        if f is not None:
            lost = int(f.magnitude) or 1
            raise DaqOverflowError(lost, f"device FIFO overflow (DAQmx error {FIFO_OVERFLOW},"
                                         " injected): the device could not move samples to "
                                         "the host in time; the task must be restarted")
        end = first_index + n
        if self.speed == "realtime":
            while True:
                avail = self.available()
                if avail - first_index > self.buffer_samples:
                    # do not overwrite: the device stopped when the buffer filled
                    stopped_at = first_index + self.buffer_samples
                    raise DaqOverflowError(
                        avail - stopped_at, f"DAQ buffer overflow: the buffer of "
                        f"{self.buffer_samples} samples filled at sample {stopped_at} and the "
                        f"acquisition stopped; {avail - stopped_at} samples per channel "
                        "lost (read too late); the task must be restarted")
                if avail >= end:
                    break
                time.sleep(min(0.002, (end - avail) / self.rate_hz))
        if self.gateway is not None:
            self.gateway.before_chunk(first_index)
        self.model.produce(first_index, n, out)
        self._produced = end
        # at full speed, how far the (simulated) hardware runs ahead of this read
        self._lag = int(self._io_rng.integers(0, 2 * self.config.chunk_samples))
        if (f := self.model.fault_active("daq_backlog", t)) is not None:
            self._lag = max(self._lag, round(magnitude_of(f) * self.rate_hz))
            if self._lag > self.buffer_samples:
                raise DaqOverflowError(self._lag - self.buffer_samples, (
                    f"DAQ buffer overflow: the loop fell {magnitude_of(f):g} s behind the "
                    f"device, beyond its buffer of {self.buffer_samples} samples; the task "
                    "must be restarted"))
        if self.gateway is not None:
            self.gateway.after_chunk(first_index, n)

    def _write_line_impl(self, line: str, state: bool, hw_index: int) -> None:
        """Software-timed: the line changes at the hardware's sample when the write was
        issued plus the USB latency and its jitter."""
        self._unplugged(self._produced / self.rate_hz)
        sim = self.config.sim
        latency = sim.do_latency_s if sim.do_latency_s is not None else (
            self.product.do_latency_s if self.product is not None else 0.0)
        jitter = sim.do_jitter_s * float(self._io_rng.random())
        # when the line really changes (between two samples), never before an earlier write
        at = max(hw_index + (latency + jitter) * self.rate_hz, self._last_do) \
            if self._running else 0.0      # written before the acquisition started
        self._last_do = at
        if line == "knock":      # its loop-back input sees it at its own conversion time
            self.model.schedule(line, state, max(self.model.line_index(at), 0), at=at)
        elif line in ("pump", "dump"):
            self.model.schedule(line, state, round(at))

    def _close_impl(self) -> None:
        if self.gateway is not None:
            self.gateway.stop()


def _named(fault) -> str:
    """An injected fault as the run's warnings name it: its kind and channel."""
    return f"{fault.kind}{' on ' + fault.channel if fault.channel else ''}"
