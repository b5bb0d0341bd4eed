"""The NI-style DAQ abstraction: an analog-input task with named, calibrated channels,
hardware-timed continuous sampling, buffered reads into preallocated arrays that carry
the index of their first sample, and digital output lines with a safe state.

A backend (python-can's BusABC pattern) subclasses :class:`DAQBackend` and writes only
``_start_impl``, ``_read_volts_impl``, ``_write_line_impl`` and ``_close_impl``; the
base owns scaling, overflow bookkeeping, the line log and the safe state, which the
context manager applies on exit whatever the reason. Backends are found by name and
imported lazily, so ``nidaqmx`` loads only when chosen.
"""

from __future__ import annotations

import contextlib
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from drivers.backends import BACKENDS
from drivers.config import SAFE_STATE, RigConfig
from drivers.errors import ConfigError, DaqError, DaqOverflowError

# a digital output line's high level as an analog input reads its loop-back (5 V TTL /
# CMOS: the shipped rigs' USB-6009 DO); the simulated line and the bench's knock
# detection both take it from here
DO_HIGH_V = 5.0


@dataclass
class Chunk:
    """One buffered read: ``n`` samples per channel from sample index ``first_index``."""

    names: tuple[str, ...]
    units: tuple[str, ...]
    rate_hz: float
    volts: np.ndarray      # (n_channels, capacity)
    values: np.ndarray     # (n_channels, capacity), engineering units
    first_index: int = 0
    n: int = 0

    @staticmethod
    def allocate(config: RigConfig, capacity: int | None = None) -> Chunk:
        cap = capacity or config.chunk_samples
        nch = len(config.channels)
        return Chunk(tuple(c.name for c in config.channels),
                     tuple(c.unit for c in config.channels), config.rate_hz,
                     np.zeros((nch, cap)), np.zeros((nch, cap)))

    @property
    def capacity(self) -> int:
        return self.volts.shape[1]

    @property
    def index(self) -> np.ndarray:
        return self.first_index + np.arange(self.n, dtype=np.int64)

    @property
    def t_s(self) -> np.ndarray:
        """Sample-clock time (s since the task started)."""
        return self.index / self.rate_hz

    def __getitem__(self, name: str) -> np.ndarray:
        return self.values[self.names.index(name), : self.n]

    def volts_of(self, name: str) -> np.ndarray:
        return self.volts[self.names.index(name), : self.n]


@dataclass(frozen=True)
class LineWrite:
    """A digital output write: the next sample the loop will read, and the sample the
    hardware had acquired when the write was issued (``hw_index``: where the command
    really is on the sample clock; a software-timed output acts a little after it)."""

    sample_index: int
    line: str
    state: bool
    wall_time: float
    hw_index: int = -1


class DAQBackend(ABC):
    """Public contract of every DAQ backend."""

    def __init__(self, config: RigConfig):
        self.config = config
        self.rate_hz = config.rate_hz
        self.buffer_samples = max(config.chunk_samples, round(config.buffer_s * config.rate_hz))
        self.read_index = 0          # next sample index to hand out
        self.samples_lost = 0
        self.line_state: dict[str, bool] = dict(SAFE_STATE)
        self.line_log: list[LineWrite] = []
        self._watchdog = False
        self.watchdog_toggles = 0
        self._running = False
        self._failed: DaqOverflowError | None = None
        self._closed = False
        self.safe_state_error: str | None = None   # the last safe state that failed

    # -- lifecycle ------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def start(self) -> None:
        if self._closed:
            raise DaqError("the DAQ task is closed")
        self._start_impl()
        self.read_index = 0
        self._failed = None
        for line in self.config.lines:   # the safe state, before the clock counts
            if line in self.line_state:
                self._write_line_impl(line, self.line_state[line], 0)
        self._running = True

    def close(self) -> None:
        """Drive every output to the safe state, then release the device (idempotent)."""
        if self._closed:
            return
        try:
            self.safe_state()
        finally:
            self._closed = True
            self._running = False
            self._close_impl()

    def __enter__(self) -> DAQBackend:
        self.start()
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.close()
            return
        # already failing (a device gone): a safe state that cannot be written must not
        # replace the error that says why; it stays in safe_state_error for the caller
        with contextlib.suppress(DaqError):
            self.close()

    # -- acquisition ----------------------------------------------------------------
    def read(self, out: Chunk | None = None, n: int | None = None) -> Chunk:
        """Read the next ``n`` samples per channel (default: a chunk) into ``out``.

        Blocks until the samples exist on the hardware clock. If the reader fell behind
        by more than the buffer, raises :class:`DaqOverflowError` with the samples
        lost; the task must then be restarted (stale data is never returned).
        """
        if not self._running:
            raise DaqError("read() before start()")
        if self._failed is not None:
            raise self._failed
        out = out or Chunk.allocate(self.config, n)
        n = n or out.capacity
        if n > out.capacity:
            raise ValueError(f"n={n} exceeds the chunk's capacity {out.capacity}")
        try:
            self._read_volts_impl(self.read_index, n, out.volts[:, :n])
        except DaqOverflowError as e:
            self.samples_lost += e.lost
            self._failed = e
            raise
        for i, ch in enumerate(self.config.channels):
            ch.calibration.to_eng(out.volts[i, :n], out=out.values[i, :n])
        out.first_index = self.read_index
        out.n = n
        out.rate_hz = self.rate_hz          # the device's actual (coerced) rate
        self.read_index += n
        return out

    # -- digital outputs ------------------------------------------------------------
    def write_line(self, line: str, state: bool) -> LineWrite:
        """Command a line (logical state; its polarity is the config's). Returns the
        write with the hardware's sample index at the time it was issued."""
        if line not in self.line_state:
            raise ConfigError(f"{self.config.origin}: daq.lines: no line {line!r} "
                              f"(known: {', '.join(self.line_state)})")
        self.line_state[line] = bool(state)
        hw = self.hardware_index() if self._running else self.read_index
        w = LineWrite(self.read_index, line, bool(state), time.monotonic(), hw)
        self.line_log.append(w)
        if line in self.config.lines and not self._closed:
            self._write_line_impl(line, bool(state), hw)
        return w

    def toggle_watchdog(self) -> None:
        """Flip the watchdog output (once per chunk): an external retriggerable watchdog
        relay drops the pump contactor and opens the dump valve when it stops toggling,
        the only guard against a dead or hung process (README, "Wiring the rig safely")."""
        if "watchdog" in self.config.lines and not self._closed:
            self._watchdog = not self._watchdog
            self.watchdog_toggles += 1
            self._write_line_impl("watchdog", self._watchdog, self.read_index)

    def safe_state(self) -> None:
        """Knock released, dump open, pump off: every line, even if one write fails."""
        errors: dict[str, list[str]] = {}      # error -> the lines it failed
        for line, state in SAFE_STATE.items():
            try:
                self.write_line(line, state)
            except Exception as e:  # keep going: the other outputs must still be safe
                errors.setdefault(str(e), []).append(line)
        if errors:
            self.safe_state_error = "safe state incomplete: " + "; ".join(
                f"{', '.join(lines)}: {err}" for err, lines in errors.items())
            raise DaqError(self.safe_state_error)
        self.safe_state_error = None

    def is_safe(self) -> bool:
        return all(self.line_state[k] == v for k, v in SAFE_STATE.items())

    # -- optional hooks (no-op defaults; the loop never asks which backend it has) ------
    def configure_case(self, case, plant: dict | None = None) -> None:
        """Told the case before start (the simulated rig plays it; hardware ignores it).
        ``plant``: what the previous case's session left (:meth:`plant_state`)."""
        return None

    def plant_state(self) -> dict:
        """What of the rig outlives this session and the next case's must start from (a
        simulated tank's oil temperature); a real rig keeps its own: {}."""
        return {}

    def host_time(self) -> float:
        """The host's monotonic clock, on which CAN arrival times are taken."""
        return time.monotonic()

    def hardware_index(self) -> int:
        """Samples the device has acquired by now (at least what was read)."""
        return self.read_index

    def can_bus(self):
        """A CAN bus the backend provides (the simulated rig's adapter), or None to open
        the configured interface."""
        return None

    def convert_interval_s(self) -> tuple[float, str]:
        """(time from one channel's conversion to the next within a scan, where that
        figure comes from): the declared product's NI-DAQmx default
        (drivers.products.convert_interval_s); 0 for an undeclared product."""
        from drivers.products import PRODUCTS, convert_interval_s

        prod = PRODUCTS.get(self.config.product or "")
        if prod is None:
            return 0.0, "no product declared: channels taken as simultaneous"
        dt = convert_interval_s(prod, self.rate_hz, len(self.config.channels))
        return dt, (f"{prod.name}: " + ("simultaneous sampling" if prod.simultaneous else
                                        "NI-DAQmx's default convert clock (assumed)"))

    def sample_offsets_s(self) -> dict[str, float]:
        """How much later than its index says each channel's samples are taken: a
        multiplexed ADC converts the scan list in order, channel k at k convert intervals
        after the sample clock. A recording keeps these; its reader adds them to t_s."""
        from drivers.products import scan_offsets_s

        return scan_offsets_s([c.name for c in self.config.channels],
                              self.convert_interval_s()[0])

    def sync(self, frames_received) -> None:
        """Wait for consumers the backend outruns (the simulated rig at full speed)."""
        return None

    def faults_not_fired(self) -> list[str]:
        """Injected faults configured for this backend that never acted (simulated rig)."""
        return []

    def faults_acted(self) -> list[str]:
        """Injected faults that acted in this case (a simulated rig's; none elsewhere)."""
        return []

    @classmethod
    def probe(cls, config: RigConfig):
        """Is this backend usable here? A ``drivers.devices.DeviceCheck``."""
        from drivers.devices import DeviceCheck

        return DeviceCheck(f"daq: {config.backend}", True, "no check for this backend")

    # -- hooks ----------------------------------------------------------------------
    @abstractmethod
    def _start_impl(self) -> None: ...

    @abstractmethod
    def _read_volts_impl(self, first_index: int, n: int, out: np.ndarray) -> None:
        """Fill ``out`` (n_channels, n) with volts of samples first_index..first_index+n-1;
        block until they exist; raise DaqOverflowError if they were overwritten."""

    @abstractmethod
    def _write_line_impl(self, line: str, state: bool, hw_index: int) -> None:
        """Drive ``line`` to logical ``state`` (``self.config.level`` gives the electrical
        level); ``hw_index`` is the hardware's sample when the write was issued."""

    def _close_impl(self) -> None:
        return None


def open_daq(config: RigConfig, **kwargs) -> DAQBackend:
    """Instantiate the backend named in the config (imported only when chosen)."""
    try:
        entry = BACKENDS[config.backend]
    except KeyError:
        raise ConfigError(f"{config.origin}: daq.backend: unknown backend "
                          f"{config.backend!r} (known: {', '.join(BACKENDS)})") from None
    return entry.load()(config, **kwargs)
