"""The nidaqmx backend against a double that enforces the real nidaqmx signatures."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.config import load_rig_config
from drivers.daq import SAFE_STATE, open_daq
from drivers.errors import DaqError, DaqNotAvailableError, DaqOverflowError
from tests.cli_helpers import cli_in_process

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
        do, ai = dbl.FakeTask.instances       # the outputs' task first
        assert [a["physical_channel"] for a in ai.ai] == [c.physical_channel
                                                          for c in cfg.channels]
        assert ai.ai[0]["terminal_config"] == nidaqmx.constants.TerminalConfiguration.RSE
        assert ai.ai[1]["min_val"] == -10.0 and ai.ai[1]["max_val"] == 10.0
        assert ai.timing_args["sample_mode"] == nidaqmx.constants.AcquisitionType.CONTINUOUS
        assert ai.timing_args["rate"] == cfg.rate_hz
        assert [d["lines"] for d in do.do] == [s.line for s in cfg.lines.values()]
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
        # electrical levels, active-low loads: knock energised = low; dump (still open:
        # de-energised) and pump (off) high; the watchdog as last toggled
        assert do.writes[-1][:3] == [False, True, True]
    safe = [cfg.level(k, SAFE_STATE[k]) for k in cfg.lines if k != "watchdog"]
    assert do.writes[-1][:3] == safe == [True, True, True]     # all de-energised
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
    r = cli_in_process("devices", "--rig", "ni")
    assert r.returncode == 1
    assert "NI-DAQmx runtime not usable here" in r.stdout
    ok = cli_in_process("devices")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "simulated rig" in ok.stdout


def test_outputs_are_safe_before_the_ai_task_exists_and_after_a_failed_start(monkeypatch):
    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    dbl.FakeTask.fail_ai_start = True
    daq = open_daq(load_rig_config("ni"))
    with pytest.raises(DaqError, match="could not start the task on Dev1") as e:
        daq.start()
    assert not isinstance(e.value, nidaqmx.errors.DaqError)
    calls = dbl.CALLS
    first_ai = calls.index(("prvbench_ai", "Task"))
    assert calls.index(("prvbench_do", "start")) < first_ai
    assert calls.index(("prvbench_do", "write")) < first_ai      # safe levels first
    do, ai = dbl.FakeTask.instances
    assert ai.closed and do.closed
    after_fail = calls[calls.index(("prvbench_ai", "start")):]
    assert ("prvbench_do", "write") in after_fail                # written safe again


def test_the_do_task_is_closed_even_when_ai_stop_raises(monkeypatch):
    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    daq = open_daq(load_rig_config("ni"))
    daq.start()
    daq.read()
    dbl.FakeTask.fail_ai_stop = True
    with pytest.raises(DaqError, match="NI-DAQmx close: stop: Device not present") as e:
        daq.close()
    assert not isinstance(e.value, nidaqmx.errors.DaqError)
    do, ai = dbl.FakeTask.instances
    assert ai.closed and do.stopped and do.closed
    assert daq.is_safe()


def test_coerced_rate_and_buffer_are_read_back_and_used(monkeypatch):
    from dataclasses import replace

    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    cfg = replace(load_rig_config("ni"), rate_hz=9_000.0 + 1 / 3)   # not a divisor rate
    daq = open_daq(cfg)
    with daq:
        ai = dbl.FakeTask.instances[1]
        assert daq.rate_hz == ai.timing.samp_clk_rate != cfg.rate_hz
        assert daq.buffer_samples == ai.in_stream.input_buf_size >= round(cfg.buffer_s *
                                                                          cfg.rate_hz)
        c = daq.read()
        assert c.rate_hz == daq.rate_hz and c.t_s[1] == pytest.approx(1 / daq.rate_hz)


def test_reads_wait_a_few_chunks_at_most(monkeypatch):
    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    cfg = load_rig_config("ni")
    with open_daq(cfg) as daq:
        daq.read()
    timeouts = [float(c.split()[1]) for _, c in dbl.CALLS if c.startswith("read")]
    assert timeouts and all(t <= max(0.1, 5 * cfg.chunk_s) + 1e-9 for t in timeouts)


@pytest.mark.parametrize("code", [-200279, -200361])
def test_overflow_counts_the_samples_the_stopped_acquisition_missed(monkeypatch, code):
    import time

    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    dbl.FakeTask.overflow_at_read = 3
    dbl.FakeTask.overflow_code = code
    daq = open_daq(load_rig_config("ni"))
    with daq:
        daq.read()
        daq.read()
        time.sleep(0.3)
        with pytest.raises(DaqOverflowError) as e:
            daq.read()
    acquired = 2 * daq.config.chunk_samples + dbl.FakeTask.instances[1].in_stream.input_buf_size
    expected_lost = 0.3 * daq.rate_hz - acquired
    assert e.value.lost >= max(1, 0.5 * expected_lost)
    assert ("FIFO" in str(e.value)) == (code == -200361)


def test_a_read_that_times_out_asks_whether_the_sample_clock_stopped(monkeypatch):
    """DAQmx -200284 (no samples within the read's timeout: a lost external clock, a
    hung device) is not an overflow and loses nothing counted; it says what to look at."""
    from drivers.errors import DaqError
    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    dbl.FakeTask.stall_at_read = 2
    daq = open_daq(load_rig_config("ni"))
    with daq:
        daq.read()
        with pytest.raises(DaqError) as e:
            daq.read()
    assert not isinstance(e.value, DaqOverflowError)
    assert "(error -200284): no samples came within the read's 0.1 s (has the sample " \
           "clock stopped?)" in str(e.value), str(e.value)


def test_probe_reads_the_product_type_and_verifies_the_task(monkeypatch):
    from drivers.devices import check_nidaqmx
    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch, product_type="USB-6001")
    bad = check_nidaqmx(load_rig_config("ni"))
    assert not bad.ok and "daq.product: the config says USB-6009 but Dev1 is a USB-6001" in \
        bad.detail
    dbl.install(monkeypatch, product_type="USB-6009")
    ok = check_nidaqmx(load_rig_config("ni"))
    assert ok.ok and "tasks verified" in ok.detail
    modes = [m for t in dbl.FakeTask.instances for m in t.controls]
    assert modes == [nidaqmx.constants.TaskMode.TASK_VERIFY] * 2
    assert all(t.closed and not t.started for t in dbl.FakeTask.instances)


def test_the_scan_offsets_are_the_tasks_convert_clock_or_the_products(monkeypatch):
    """Each channel's conversion after the sample clock: from the convert rate NI-DAQmx
    set (ai_conv_rate, an M-series) when the device reports one, else the product's
    default (a USB-6009 reports none: 1 / 48 kS/s apart at 5 x 9.6 kS/s)."""
    from tests import nidaqmx_double as dbl

    dbl.install(monkeypatch)
    cfg = load_rig_config("ni")
    names = [c.name for c in cfg.channels]
    monkeypatch.setattr(dbl.FakeTiming, "conv_rate", 40_000.0)
    with open_daq(cfg) as daq:
        off = daq.sample_offsets_s()
        assert [off[n] for n in names] == pytest.approx([k / 40_000 for k in range(len(names))])
        assert daq.convert_interval_s()[1] == "NI-DAQmx ai_conv_rate 40000 Hz (read from the task)"
    monkeypatch.setattr(dbl.FakeTiming, "conv_rate", None)
    with open_daq(cfg) as daq:
        off = daq.sample_offsets_s()
        assert (cfg.product, cfg.rate_hz * len(names)) == ("USB-6009", 48_000.0)
        assert [off[n] for n in names] == pytest.approx([k / 48_000 for k in range(len(names))])
        assert daq.convert_interval_s()[1].startswith("USB-6009: NI-DAQmx's default")
