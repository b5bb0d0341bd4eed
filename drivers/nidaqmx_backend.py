"""The ``nidaqmx`` backend: real NI hardware through NI's nidaqmx package (extra ``ni``).

Mapping: one AI task (``ai_channels.add_ai_voltage_chan`` per channel, terminal
configuration and range from the rig config), ``timing.cfg_samp_clk_timing`` with
``AcquisitionType.CONTINUOUS``, reads with ``stream_readers.AnalogMultiChannelReader
.read_many_sample`` into the preallocated chunk, and one DO task
(``do_channels.add_do_chan``, one channel per line, levels from each line's polarity).
Scaling to engineering units is prvbench's calibration, not NI's custom scales, so sim
and hardware share one path.

What the hardware does that the code must not assume away:
- Start: the DO task starts first and writes the safe levels before the AI task is even
  created; a failed start writes them again and closes both tasks.
- Rates: DAQmx coerces the sample rate and buffer size; both are read back
  (``timing.samp_clk_rate``, ``in_stream.input_buf_size``) and the actual values used.
- Overflow: under DAQmx's default "do not overwrite" the acquisition *stops* when the
  buffer fills (-200279), so the acquired count stops too: the samples lost are those
  the clock would have taken since, from the wall clock. A device FIFO overflow
  (-200361, common on USB) is an overflow too, not a generic error.
- A read waits at most a few chunk periods, so the interlocks run on time.
- Close: AI stop may raise; the DO task is closed whatever happens.

A machine without the NI-DAQmx runtime gets :class:`DaqNotAvailableError` saying so:
nidaqmx raises ``DaqNotFoundError``, which derives from ``nidaqmx.errors.Error``, not
from ``DaqError``, and is caught here for that reason.
"""

from __future__ import annotations

import time

import numpy as np

from drivers.config import RigConfig
from drivers.daq import DAQBackend
from drivers.daqmx_codes import FIFO_OVERFLOW, OVERWRITE_ERROR, READ_TIMEOUT, read_timeout_s
from drivers.errors import DaqError, DaqNotAvailableError, DaqOverflowError

RUNTIME_HINT = ("install the NI-DAQmx runtime from NI (it is not a pip package), or use "
                "the simulated rig (daq.backend = \"sim\")")


def import_nidaqmx():
    try:
        import nidaqmx
        import nidaqmx.constants
        import nidaqmx.errors
        import nidaqmx.stream_readers
        import nidaqmx.system
    except ImportError:
        raise DaqNotAvailableError(
            "the nidaqmx package is not installed: pip install 'prvbench[ni]', then "
            + RUNTIME_HINT) from None
    return nidaqmx


class NidaqmxBackend(DAQBackend):
    def __init__(self, config: RigConfig, **_ignored):
        super().__init__(config)
        self._nx = import_nidaqmx()
        self._ai = None
        self._do = None
        self._reader = None
        self._line_order = list(config.lines)
        self._t_start = 0.0

    @classmethod
    def probe(cls, config: RigConfig):
        from drivers.devices import check_nidaqmx

        return check_nidaqmx(config)

    # -- tasks ----------------------------------------------------------------------
    def _add_ai(self, task) -> None:
        C = self._nx.constants
        for ch in self.config.channels:
            task.ai_channels.add_ai_voltage_chan(
                ch.physical_channel, name_to_assign_to_channel=ch.name,
                terminal_config=getattr(C.TerminalConfiguration, ch.terminal),
                min_val=ch.min_v, max_val=ch.max_v, units=C.VoltageUnits.VOLTS)
        task.timing.cfg_samp_clk_timing(self.config.rate_hz,
                                        sample_mode=C.AcquisitionType.CONTINUOUS,
                                        samps_per_chan=self.buffer_samples)

    def _add_do(self, task) -> None:
        C = self._nx.constants
        for line in self._line_order:
            task.do_channels.add_do_chan(self.config.lines[line].line,
                                         name_to_assign_to_lines=line,
                                         line_grouping=C.LineGrouping.CHAN_PER_LINE)

    def verify(self) -> None:
        """Build both tasks and let DAQmx verify them (``TaskMode.TASK_VERIFY``) without
        starting anything: the preflight before any operator prompt."""
        nx = self._nx
        tasks = []
        try:
            ai = nx.Task("prvbench_verify_ai")
            tasks.append(ai)
            self._add_ai(ai)
            ai.control(nx.constants.TaskMode.TASK_VERIFY)
            if self._line_order:
                do = nx.Task("prvbench_verify_do")
                tasks.append(do)
                self._add_do(do)
                do.control(nx.constants.TaskMode.TASK_VERIFY)
        except nx.errors.DaqNotFoundError as e:
            raise DaqNotAvailableError(f"NI-DAQmx runtime not found on this machine ({e}); "
                                       + RUNTIME_HINT) from None
        except nx.errors.DaqError as e:
            raise DaqError(f"NI-DAQmx refuses the configured task on {self.config.device}: "
                           f"{e} (error {e.error_code})") from None
        finally:
            for t in tasks:
                t.close()

    def _read_conv_rate(self, task) -> float | None:
        """The convert clock the task got (multiplexed devices), or None where the device
        does not report one (a USB-600x, a simultaneous device)."""
        try:
            rate = float(task.timing.ai_conv_rate)
        except Exception:      # not supported by this device or driver: the product's
            return None
        return rate if rate > 0 and rate == rate else None

    def convert_interval_s(self) -> tuple[float, str]:
        """The interval between the scan's conversions as NI-DAQmx set it (ai_conv_rate,
        read when the task starts), else the product's default."""
        rate = getattr(self, "_conv_rate_hz", None)
        if rate is None or len(self.config.channels) <= 1:
            return super().convert_interval_s()
        return 1.0 / rate, f"NI-DAQmx ai_conv_rate {rate:g} Hz (read from the task)"

    def _start_impl(self) -> None:
        nx = self._nx
        try:
            if self._line_order:      # outputs first, in the safe state, before any AI
                self._do = nx.Task("prvbench_do")
                self._add_do(self._do)
                self._do.start()
                self._write_levels()
            self._ai = nx.Task("prvbench_ai")
            self._add_ai(self._ai)
            self.rate_hz = float(self._ai.timing.samp_clk_rate)       # as coerced
            self._conv_rate_hz = self._read_conv_rate(self._ai)
            self.buffer_samples = int(self._ai.in_stream.input_buf_size)
            self._reader = nx.stream_readers.AnalogMultiChannelReader(self._ai.in_stream)
            self._ai.start()
            self._t_start = time.monotonic()
        except nx.errors.DaqNotFoundError as e:
            self._fail_start()
            raise DaqNotAvailableError(f"NI-DAQmx runtime not found on this machine ({e}); "
                                       + RUNTIME_HINT) from None
        except nx.errors.DaqError as e:
            self._fail_start()
            raise DaqError(f"NI-DAQmx could not start the task on {self.config.device}: {e} "
                           f"(error {e.error_code})") from None

    def _fail_start(self) -> None:
        """Outputs safe again (if the DO task exists), then both tasks closed."""
        try:
            if self._do is not None:
                self._write_levels()
        except Exception:        # closing must go on; the start error is what is raised
            pass
        finally:
            self._close_tasks()

    # -- reads ----------------------------------------------------------------------
    def hardware_index(self) -> int:
        if self._ai is None:
            return self.read_index
        try:
            return int(self._ai.in_stream.total_samp_per_chan_acquired)
        except self._nx.errors.DaqError:
            return self.read_index

    def _read_volts_impl(self, first_index: int, n: int, out: np.ndarray) -> None:
        dst = out if out.flags.c_contiguous else np.empty(out.shape)
        timeout = read_timeout_s(self.config.chunk_s, n, self.rate_hz)
        try:
            self._reader.read_many_sample(dst, number_of_samples_per_channel=n,
                                          timeout=timeout)
        except self._nx.errors.DaqError as e:
            if e.error_code in (OVERWRITE_ERROR, FIFO_OVERFLOW):
                raise DaqOverflowError(self._lost(first_index), self._overflow_text(e)
                                       ) from None
            stalled = (f": no samples came within the read's {timeout:g} s (has the sample "
                       "clock stopped?)") if e.error_code == READ_TIMEOUT else ""
            raise DaqError(f"NI-DAQmx read failed: {e} (error {e.error_code}){stalled}"
                           ) from None
        if dst is not out:
            out[...] = dst

    def _lost(self, first_index: int) -> int:
        """Samples the clock would have taken that the stopped acquisition did not."""
        expected = int((time.monotonic() - self._t_start) * self.rate_hz)
        try:
            acquired = int(self._ai.in_stream.total_samp_per_chan_acquired)
        except self._nx.errors.DaqError:
            acquired = first_index + self.buffer_samples
        return max(expected - acquired, 1)

    def _overflow_text(self, e) -> str:
        what = ("the device FIFO overflowed (error -200361: USB bandwidth or host load)"
                if e.error_code == FIFO_OVERFLOW else
                f"the buffer of {self.buffer_samples} samples filled and the acquisition "
                "stopped (error -200279: read too late)")
        return f"DAQ overflow: {what}; the task must be restarted"

    # -- outputs --------------------------------------------------------------------
    def _write_levels(self) -> None:
        levels = [self._watchdog if k == "watchdog" else self.config.level(k, self.line_state[k])
                  for k in self._line_order]
        self._do.write(levels if len(levels) > 1 else levels[0])

    def _write_line_impl(self, line: str, state: bool, hw_index: int) -> None:
        if self._do is None:
            return
        try:
            self._write_levels()
        except self._nx.errors.DaqError as e:
            raise DaqError(f"NI-DAQmx write to {line} failed: {e} (error {e.error_code})"
                           ) from None

    # -- close ----------------------------------------------------------------------
    def _close_impl(self) -> None:
        self._close_tasks()

    def _close_tasks(self) -> None:
        """Stop and close AI, then DO; every step runs even if an earlier one raised,
        and the first error is raised as a DaqError."""
        errors = []
        for task in (self._ai, self._do):
            if task is None:
                continue
            for step in (task.stop, task.close):
                try:
                    step()
                except Exception as e:
                    errors.append(f"{step.__name__}: {e}")
        self._ai = self._do = None
        if errors:
            raise DaqError("NI-DAQmx close: " + "; ".join(errors))
