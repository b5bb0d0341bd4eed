"""A test double of the nidaqmx API that enforces the real package's signatures.

Every call is bound against ``inspect.signature`` of the real nidaqmx method, so a
backend call with a wrong name, argument or keyword fails here as it would on a rig.
Only the hardware is simulated (the NI-DAQmx runtime cannot be installed here).
"""

from __future__ import annotations

import inspect
from typing import ClassVar

import nidaqmx
import numpy as np
from nidaqmx.stream_readers import AnalogMultiChannelReader
from nidaqmx.task._timing import Timing
from nidaqmx.task.collections._ai_channel_collection import AIChannelCollection
from nidaqmx.task.collections._do_channel_collection import DOChannelCollection

RealTask = nidaqmx.Task          # the real class, kept before install() patches the module


def bind(real, *args, **kwargs) -> inspect.BoundArguments:
    b = inspect.signature(real).bind(None, *args, **kwargs)   # None stands for self
    b.apply_defaults()
    return b


class FakeInStream:
    def __init__(self):
        self.total_samp_per_chan_acquired = 0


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


class FakeTask:
    instances: ClassVar[list[FakeTask]] = []
    overflow_at_read: ClassVar[int | None] = None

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
        self.in_stream = FakeInStream()
        self.started = self.stopped = self.closed = False
        self.reads = 0
        FakeTask.instances.append(self)

    def start(self):
        self.started = True

    def stop(self):
        self.stopped = True

    def close(self):
        self.closed = True

    def write(self, *args, **kwargs):
        b = bind(RealTask.write, *args, **kwargs)
        self.writes.append(b.arguments["data"])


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
        if FakeTask.overflow_at_read is not None and t.reads == FakeTask.overflow_at_read:
            t.in_stream.total_samp_per_chan_acquired += 5 * n + 12_000
            raise nidaqmx.errors.DaqReadError("Attempted to read samples that are no longer "
                                              "available.", -200279, 0)
        start = t.in_stream.total_samp_per_chan_acquired
        idx = start + np.arange(n)
        for i in range(len(t.ai)):
            data[i, :] = 1.0 + i + 0.001 * (idx % 100)
        t.in_stream.total_samp_per_chan_acquired += n
        return n


def install(monkeypatch) -> None:
    FakeTask.instances = []
    FakeTask.overflow_at_read = None
    monkeypatch.setattr(nidaqmx, "Task", FakeTask)
    monkeypatch.setattr(nidaqmx.stream_readers, "AnalogMultiChannelReader", FakeReader)
