"""Every fault the simulated rig can inject, in one place: what it acts on and how the
bench sees it (drivers/health.py, bench/interlocks.py). A rig config names them in
``[[sim.faults]]``; ``on_channel`` kinds need a ``channel``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FaultKind:
    name: str
    on_channel: bool
    acts_on: str          # transducer | daq | gateway | adapter | actuator
    seen_as: str


FAULT_KINDS: dict[str, FaultKind] = {k.name: k for k in (
    FaultKind("open_wire", True, "transducer",
              "input at the range rail for >= 5 samples: sensor_fault trip"),
    FaultKind("stuck", True, "transducer",
              "raw volts exactly constant for >= 50 ms: sensor_fault trip"),
    FaultKind("noise_burst", True, "transducer",
              "noise estimate from the mean |second difference| far above the channel's: "
              "sensor_warning events at its start and end; a knock window it overlaps is "
              "not judged (FAIL)"),
    FaultKind("drift", True, "transducer",
              "DAQ and CAN gateway readings of the same quantity disagree on 5 steady "
              "chunks in a row: sensor_fault trip"),
    FaultKind("daq_overflow", False, "daq",
              "the host read too late: acquisition stops (DAQmx do-not-overwrite), "
              "DaqOverflowError with the exact samples lost: daq_overflow trip"),
    FaultKind("daq_fifo_overflow", False, "daq",
              "device FIFO overflow (DAQmx -200361, common on USB): daq_overflow trip"),
    FaultKind("daq_unplugged", False, "daq",
              "the USB device is gone (DAQmx -201003): reads and line writes fail; the run "
              "stops as a procedure failure saying the outputs could not be written (the "
              "watchdog relay is the guard then), never that they are safe"),
    FaultKind("can_silence", False, "gateway",
              "no heartbeat arrives within can.heartbeat_timeout_s: heartbeat_lost trip"),
    FaultKind("can_frozen", False, "gateway",
              "the gateway's firmware hangs while its CAN controller's cyclic transmission "
              "repeats its last frames, alive counters frozen, and CAN commands go "
              "unanswered: heartbeat_lost trip (a repeat is no sign of life)"),
    FaultKind("can_data_silence", False, "gateway",
              "the gateway's data frames (pressures, displacements, aux) stop while its "
              "heartbeat goes on (its acquisition task died): gateway_fault trip once a "
              "value is older than its data timeout (can.heartbeat_timeout_s, or 3.5 of "
              "its message's DBC cycles when longer)"),
    FaultKind("can_bus_off", False, "gateway",
              "a heartbeat in fault state with the gateway's bus-off flag, then silence: "
              "gateway_fault trip"),
    FaultKind("can_error_passive", False, "adapter",
              "error frames (controller error-passive) and adapter state PASSIVE: "
              "can_error_passive trip"),
    FaultKind("can_adapter_bus_off", False, "adapter",
              "a bus-off error frame, adapter state ERROR, sends fail: can_bus_off trip"),
    FaultKind("can_tx_full", False, "adapter",
              "sends fail with 'Transmit buffer full': retried, counted, can_send trip after "
              "can.max_send_failures in a row"),
    FaultKind("can_unplugged", False, "adapter",
              "every receive fails (network down): can_receive trip after "
              "can.max_receive_errors in a row"),
    FaultKind("knock_no_fire", False, "actuator",
              "knock line high but p2V does not rise within the response window: procedure "
              "failure"),
)}

__all__ = ["FAULT_KINDS", "FaultKind"]
