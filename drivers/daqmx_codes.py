"""The NI-DAQmx error codes the bench tells apart, and how long a read waits: one
definition for the real backend (drivers.nidaqmx_backend) and the simulated rig that
raises them (drivers.sim_rig)."""

from __future__ import annotations

OVERWRITE_ERROR = -200279      # DAQmxErrors.SAMPLES_NO_LONGER_AVAILABLE (read too late)
FIFO_OVERFLOW = -200361        # DAQmxErrors.DEVICE_FIFO_OVERFLOW ("onboard memory overflow")
READ_TIMEOUT = -200284         # DAQmxErrors.SAMPLES_NOT_YET_AVAILABLE (the read timed out)
DEVICE_NOT_PRESENT = -201003   # the device is not present (USB removed, device reset)
READ_TIMEOUT_CHUNKS = 5        # a read waits this many chunks before it times out


def read_timeout_s(chunk_s: float, n_samples: int, rate_hz: float) -> float:
    """How long one read of ``n_samples`` waits for them (at least 0.1 s)."""
    return max(0.1, READ_TIMEOUT_CHUNKS * chunk_s, 2 * n_samples / rate_hz)


__all__ = ["DEVICE_NOT_PRESENT", "FIFO_OVERFLOW", "OVERWRITE_ERROR", "READ_TIMEOUT",
           "READ_TIMEOUT_CHUNKS", "read_timeout_s"]
