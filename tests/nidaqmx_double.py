"""A test double of the nidaqmx API that enforces the real package's signatures.

Every call is bound against ``inspect.signature`` of the real nidaqmx method, so a
backend call with a wrong name, argument or keyword fails here as it would on a rig.
Only the hardware is simulated (the NI-DAQmx runtime cannot be installed here), with
what a USB-6009 does that a kind double would hide: a coerced sample rate (12 MHz
timebase divided by an integer) and buffer size read back, "do not overwrite" overflow
(the acquisition stops and the acquired count with it), a device FIFO overflow
(-200361), an AI task that fails to start or to stop, a product type, and
``TaskMode.TASK_VERIFY``. Every call is logged in order (``CALLS``).
"""

from __future__ import annotations

import inspect
import time
from typing import ClassVar

import nidaqmx
import numpy as np
from nidaqmx.stream_readers import AnalogMultiChannelReader
from nidaqmx.task._timing import Timing
from nidaqmx.task.collections._ai_channel_collection import AIChannelCollection
from nidaqmx.task.collections._do_channel_collection import DOChannelCollection

RealTask = nidaqmx.Task          # the real class, kept before install() patches the module
TIMEBASE_HZ = 12e6              # USB-6009: rates are the timebase over an integer
CALLS: list[tuple] = []         # (task name, call) in order


def bind(real, *args, **kwargs) -> inspect.BoundArguments:
    b = inspect.signature(real).bind(None, *args, **kwargs)   # None stands for self
    b.apply_defaults()
    return b


class FakeInStream:
    def __init__(self, task):
        self.task = task
        self.total_samp_per_chan_acquired = 0

    @property
    def input_buf_size(self):
        # DAQmx rounds the buffer up (to a multiple of 512 samples here)
        req = int(self.task.timing_args.get("samps_per_chan", 1000))
        return -(-req // 512) * 512


class FakeAI:
    def __init__(self, task):
        self.task = task

    def add_ai_voltage_chan(self, *args, **kwargs):
        b = bind(AIChannelCollection.add_ai_voltage_chan, *args, **kwargs)
        self.task.ai.append(dict(b.arguments))


class FakeDO:
    def __init__(self, task):
        self.task = task

    def add_do_chan(self, *args, **kwargs):
        b = bind(DOChannelCollection.add_do_chan, *args, **kwargs)
        self.task.do.append(dict(b.arguments))


class FakeTiming:
    def __init__(self, task):
        self.task = task

    def cfg_samp_clk_timing(self, *args, **kwargs):
        b = bind(Timing.cfg_samp_clk_timing, *args, **kwargs)
        self.task.timing_args = dict(b.arguments)
        CALLS.append((self.task.name, "cfg_samp_clk_timing"))

    conv_rate: ClassVar[float | None] = None   # None: the device reports none (a USB-600x)

    @property
    def ai_conv_rate(self):
        if FakeTiming.conv_rate is None:      # as DAQmx errs on a device without the property
            raise nidaqmx.errors.DaqError("Specified property is not supported by the "
                                          "device or is not applicable to the task.", -200452)
        return FakeTiming.conv_rate

    @property
    def samp_clk_rate(self):
        rate = float(self.task.timing_args["rate"])
        return TIMEBASE_HZ / round(TIMEBASE_HZ / rate)   # coerced, as the device does


class FakeTask:
    instances: ClassVar[list[FakeTask]] = []
    overflow_at_read: ClassVar[int | None] = None
    overflow_code: ClassVar[int] = -200279
    stall_at_read: ClassVar[int | None] = None      # from this read on: -200284 (timeout)
    fail_ai_start: ClassVar[bool] = False
    fail_ai_stop: ClassVar[bool] = False

    def __init__(self, *args, **kwargs):
        bind(RealTask.__init__, *args, **kwargs)
        self.name = args[0] if args else kwargs.get("new_task_name", "")
        self.ai: list[dict] = []
        self.do: list[dict] = []
        self.writes: list = []
        self.timing_args: dict = {}
        self.ai_channels = FakeAI(self)
        self.do_channels = FakeDO(self)
        self.timing = FakeTiming(self)
        self.in_stream = FakeInStream(self)
        self.started = self.stopped = self.closed = False
        self.reads = 0
        self.controls: list = []
        self.t_start = 0.0
        FakeTask.instances.append(self)
        CALLS.append((self.name, "Task"))

    def start(self):
        CALLS.append((self.name, "start"))
        if self.ai and FakeTask.fail_ai_start:
            raise nidaqmx.errors.DaqError("Device cannot be configured for input or output "
                                          "because lines and/or terminals on this device "
                                          "are in use by another task.", -50103)
        self.started = True
        self.t_start = time.monotonic()

    def stop(self):
        CALLS.append((self.name, "stop"))
        if self.ai and FakeTask.fail_ai_stop:
            raise nidaqmx.errors.DaqError("Device not present (USB unplugged).", -201003)
        self.stopped = True

    def close(self):
        CALLS.append((self.name, "close"))
        self.closed = True

    def control(self, *args, **kwargs):
        b = bind(RealTask.control, *args, **kwargs)
        self.controls.append(b.arguments["action"])
        CALLS.append((self.name, f"control {b.arguments['action'].name}"))

    def write(self, *args, **kwargs):
        b = bind(RealTask.write, *args, **kwargs)
        self.writes.append(b.arguments["data"])
        CALLS.append((self.name, "write"))


class FakeReader:
    def __init__(self, *args, **kwargs):
        b = bind(AnalogMultiChannelReader.__init__, *args, **kwargs)
        self.stream = b.arguments["task_in_stream"]
        self.task = next(t for t in FakeTask.instances if t.in_stream is self.stream)

    def read_many_sample(self, *args, **kwargs):
        b = bind(AnalogMultiChannelReader.read_many_sample, *args, **kwargs)
        data = b.arguments["data"]
        n = b.arguments["number_of_samples_per_channel"]
        if not (isinstance(data, np.ndarray) and data.dtype == np.float64
                and data.flags.c_contiguous and data.shape == (len(self.task.ai), n)):
            raise TypeError("read_many_sample needs a C-contiguous float64 (channels, n) array")
        t = self.task
        t.reads += 1
        CALLS.append((t.name, f"read {kwargs.get('timeout')}"))
        if FakeTask.stall_at_read is not None and t.reads >= FakeTask.stall_at_read:
            raise nidaqmx.errors.DaqReadError(   # the sample clock stopped: nothing comes
                "Some or all of the samples requested have not yet been acquired.",
                -200284, 0)
        if FakeTask.overflow_at_read is not None and t.reads == FakeTask.overflow_at_read:
            # do not overwrite: the device stopped when its buffer filled
            t.in_stream.total_samp_per_chan_acquired += t.in_stream.input_buf_size
            msg = ("The application is not able to keep up with the hardware acquisition."
                   if FakeTask.overflow_code == -200279 else
                   "Onboard device memory overflow. Because of system and/or bus-bandwidth "
                   "limitations, the driver could not read data from the device fast "
                   "enough to keep up with the device throughput.")
            raise nidaqmx.errors.DaqReadError(msg, FakeTask.overflow_code, 0)
        start = t.in_stream.total_samp_per_chan_acquired
        idx = start + np.arange(n)
        for i in range(len(t.ai)):
            data[i, :] = 1.0 + i + 0.001 * (idx % 100)
        t.in_stream.total_samp_per_chan_acquired += n
        return n


class FakeDevice:
    def __init__(self, name: str, product_type: str):
        self.name = name
        self.product_type = product_type


class FakeSystem:
    devices: ClassVar[list[FakeDevice]] = []

    @classmethod
    def local(cls):
        return cls()


def install(monkeypatch, product_type: str = "USB-6009") -> None:
    FakeTask.instances = []
    FakeTask.overflow_at_read = None
    FakeTask.overflow_code = -200279
    FakeTask.stall_at_read = None
    FakeTask.fail_ai_start = FakeTask.fail_ai_stop = False
    FakeSystem.devices = [FakeDevice("Dev1", product_type)]
    CALLS.clear()
    monkeypatch.setattr(nidaqmx, "Task", FakeTask)
    monkeypatch.setattr(nidaqmx.stream_readers, "AnalogMultiChannelReader", FakeReader)
    monkeypatch.setattr(nidaqmx.system.System, "local", FakeSystem.local)
