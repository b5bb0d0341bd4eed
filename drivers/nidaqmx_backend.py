"""The ``nidaqmx`` backend: real NI hardware through NI's nidaqmx package (extra ``ni``).

Mapping: one AI task (``ai_channels.add_ai_voltage_chan`` per channel, terminal
configuration and range from the rig config), ``timing.cfg_samp_clk_timing`` with
``AcquisitionType.CONTINUOUS``, reads with ``stream_readers.AnalogMultiChannelReader
.read_many_sample`` into the preallocated chunk, and one DO task
(``do_channels.add_do_chan``, one channel per line). Scaling to engineering units is
prvbench's calibration, not NI's custom scales, so sim and hardware share one path.

A machine without the NI-DAQmx runtime gets :class:`DaqNotAvailableError` saying so:
nidaqmx raises ``DaqNotFoundError``, which derives from ``nidaqmx.errors.Error``, not
from ``DaqError``, and is caught here for that reason.
"""

from __future__ import annotations

import numpy as np

from drivers.config import RigConfig
from drivers.daq import DAQBackend
from drivers.errors import DaqError, DaqNotAvailableError, DaqOverflowError

OVERWRITE_ERROR = -200279      # DAQmxErrors.SAMPLES_NO_LONGER_AVAILABLE
RUNTIME_HINT = ("install the NI-DAQmx runtime from NI (it is not a pip package), or use "
                "the simulated rig (daq.backend = \"sim\")")


def import_nidaqmx():
    try:
        import nidaqmx
        import nidaqmx.constants
        import nidaqmx.errors
        import nidaqmx.stream_readers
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

    def _start_impl(self) -> None:
        nx = self._nx
        C = nx.constants
        try:
            self._ai = nx.Task("prvbench_ai")
            for ch in self.config.channels:
                self._ai.ai_channels.add_ai_voltage_chan(
                    ch.physical_channel, name_to_assign_to_channel=ch.name,
                    terminal_config=getattr(C.TerminalConfiguration, ch.terminal),
                    min_val=ch.min_v, max_val=ch.max_v, units=C.VoltageUnits.VOLTS)
            self._ai.timing.cfg_samp_clk_timing(
                self.rate_hz, sample_mode=C.AcquisitionType.CONTINUOUS,
                samps_per_chan=self.buffer_samples)
            self._reader = nx.stream_readers.AnalogMultiChannelReader(self._ai.in_stream)
            if self._line_order:
                self._do = nx.Task("prvbench_do")
                for line in self._line_order:
                    self._do.do_channels.add_do_chan(
                        self.config.lines[line], name_to_assign_to_lines=line,
                        line_grouping=C.LineGrouping.CHAN_PER_LINE)
                self._do.start()
            self._ai.start()
        except nx.errors.DaqNotFoundError as e:
            self._close_impl()
            raise DaqNotAvailableError(f"NI-DAQmx runtime not found on this machine ({e}); "
                                       + RUNTIME_HINT) from None
        except nx.errors.DaqError as e:
            self._close_impl()
            raise DaqError(f"NI-DAQmx could not start the task on {self.config.device}: {e} "
                           f"(error {e.error_code})") from None

    def _read_volts_impl(self, first_index: int, n: int, out: np.ndarray) -> None:
        dst = out if out.flags.c_contiguous else np.empty(out.shape)
        timeout = max(10.0, 2 * n / self.rate_hz)
        try:
            self._reader.read_many_sample(dst, number_of_samples_per_channel=n,
                                          timeout=timeout)
        except self._nx.errors.DaqError as e:
            if e.error_code == OVERWRITE_ERROR:
                acquired = int(self._ai.in_stream.total_samp_per_chan_acquired)
                raise DaqOverflowError(max(acquired - first_index - self.buffer_samples, 1)
                                       ) from None
            raise DaqError(f"NI-DAQmx read failed: {e} (error {e.error_code})") from None
        if dst is not out:
            out[...] = dst

    def _write_line_impl(self, line: str, state: bool) -> None:
        if self._do is None:
            return
        data = [bool(self.line_state[k]) for k in self._line_order]
        try:
            self._do.write(data if len(data) > 1 else data[0])
        except self._nx.errors.DaqError as e:
            raise DaqError(f"NI-DAQmx write to {line} failed: {e} (error {e.error_code})"
                           ) from None

    def _close_impl(self) -> None:
        for task in (self._ai, self._do):
            if task is not None:
                try:
                    task.stop()
                finally:
                    task.close()
        self._ai = self._do = None
