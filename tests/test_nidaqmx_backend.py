"""The nidaqmx backend against a double that enforces the real nidaqmx signatures."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from drivers.config import load_rig_config
from drivers.daq import SAFE_STATE, open_daq
from drivers.errors import DaqNotAvailableError, DaqOverflowError

nidaqmx = pytest.importorskip("nidaqmx")


def test_without_the_runtime_the_message_says_so():
    """Real nidaqmx, real missing runtime: DaqNotFoundError (not a DaqError) is mapped."""
    daq = open_daq(load_rig_config("ni"))
    with pytest.raises(DaqNotAvailableError, match="NI-DAQmx runtime not found"):
        daq.start()


def test_tasks_channels_timing_and_reads_map_onto_nidaqmx(monkeypatch):
    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    cfg = load_rig_config("ni")
    daq = open_daq(cfg)
    with daq:
        ai, do = dbl.FakeTask.instances
        assert [a["physical_channel"] for a in ai.ai] == [c.physical_channel
                                                          for c in cfg.channels]
        assert ai.ai[0]["terminal_config"] == nidaqmx.constants.TerminalConfiguration.RSE
        assert ai.ai[1]["min_val"] == -10.0 and ai.ai[1]["max_val"] == 10.0
        assert ai.timing_args["sample_mode"] == nidaqmx.constants.AcquisitionType.CONTINUOUS
        assert ai.timing_args["rate"] == cfg.rate_hz
        assert [d["lines"] for d in do.do] == list(cfg.lines.values())
        assert ai.started and do.started
        c = daq.read()
        assert c.first_index == 0 and c.n == cfg.chunk_samples
        # volts -> engineering units through prvbench's calibration (p1: 25 bar/V)
        assert np.allclose(c["p1_bar"], 25.0 * (1.0 + 0.001 * (np.arange(c.n) % 100)))
        c = daq.read(c, n=10)  # a partial read into the chunk: a non-contiguous view
        assert c.first_index == cfg.chunk_samples and c.n == 10
        n0 = cfg.chunk_samples
        assert np.allclose(c.volts[0, :10], 1.0 + 0.001 * (np.arange(n0, n0 + 10) % 100))
        daq.write_line("knock", True)
        assert do.writes[-1] == [True, True, False]     # knock, dump (still safe), pump
    assert do.writes[-1] == [SAFE_STATE[k] for k in cfg.lines]
    assert ai.closed and do.closed


def test_overwritten_buffer_is_an_overflow_with_lost_samples(monkeypatch):
    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    dbl.FakeTask.overflow_at_read = 2
    daq = open_daq(load_rig_config("ni"))
    with daq:
        daq.read()
        with pytest.raises(DaqOverflowError) as e:
            daq.read()
        assert e.value.lost > 0


def test_devices_reports_the_missing_runtime_and_exits_non_zero():
    r = subprocess.run([sys.executable, "-m", "bench.cli", "devices", "--rig", "ni"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1
    assert "NI-DAQmx runtime not usable here" in r.stdout
    ok = subprocess.run([sys.executable, "-m", "bench.cli", "devices"], capture_output=True,
                        text=True, timeout=120)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "simulated rig" in ok.stdout
