"""Every fault the simulated rig can inject, in one place: what it acts on and how the
bench sees it (drivers/health.py, bench/interlocks.py). A rig config names them in
``[[sim.faults]]``; ``on_channel`` kinds need a ``channel``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np


@dataclass
class Wire:
    """What a transducer fault acts on: one channel's volts over a chunk, before the
    ADC's range clip and quantisation (so a rail or a frozen value is what it reads)."""

    v: np.ndarray          # volts, changed in place
    active: np.ndarray     # the samples the fault is active at (bool)
    t_s: np.ndarray        # their times on the sample clock
    max_v: float           # the input range's top
    rng: np.random.Generator
    held: dict[str, float]   # this fault's own state from chunk to chunk


def _open_wire(w: Wire, fault: Any) -> None:
    w.v[w.active] = w.max_v + 0.5          # a floating input rails high


def _stuck(w: Wire, fault: Any) -> None:
    if "v" not in w.held:                  # frozen at the value when it stuck
        w.held["v"] = float(w.v[w.active.argmax()])
    w.v[w.active] = w.held["v"]


def _noise_burst(w: Wire, fault: Any) -> None:
    w.v[w.active] += w.rng.normal(0.0, magnitude_of(fault), int(w.active.sum()))


def _drift(w: Wire, fault: Any) -> None:
    w.v[w.active] += magnitude_of(fault) * (w.t_s[w.active] - fault.start_s)


@dataclass(frozen=True)
class FaultKind:
    name: str
    on_channel: bool
    acts_on: str          # transducer | daq | gateway | adapter | actuator
    seen_as: str
    # the range ``magnitude`` must lie in, and what 0 (not given) stands for; None: any
    magnitude: tuple[float, float] | None = None
    default_magnitude: float = 0.0
    whole_magnitude: bool = False     # a count or a bit mask, not a measure
    can_channel: bool = False         # ``channel`` may name a channel of can.map
    # a transducer fault: what it does to its channel's volts (the simulated rig)
    distort: Callable[[Wire, Any], None] | None = None


FAULT_KINDS: dict[str, FaultKind] = {k.name: k for k in (
    FaultKind("open_wire", True, "transducer",
              "input at the range rail for >= 5 samples: sensor_fault trip",
              distort=_open_wire),
    FaultKind("stuck", True, "transducer",
              "raw volts exactly constant for >= 50 ms: sensor_fault trip", distort=_stuck),
    FaultKind("noise_burst", True, "transducer",
              "noise estimate from the mean |second difference| far above the channel's: "
              "sensor_warning events at its start and end; a knock window it overlaps is "
              "not judged (FAIL); magnitude: the noise, V rms",
              magnitude=(0.0, 100.0), default_magnitude=0.5, distort=_noise_burst),
    FaultKind("drift", True, "transducer",
              "DAQ and CAN gateway readings of the same quantity disagree on 5 steady "
              "chunks in a row: sensor_fault trip; magnitude: the drift, V/s (negative: "
              "downwards)", magnitude=(-100.0, 100.0), default_magnitude=0.2,
              distort=_drift),
    FaultKind("daq_overflow", False, "daq",
              "the host read too late: acquisition stops (DAQmx do-not-overwrite), "
              "DaqOverflowError with the exact samples lost: daq_overflow trip"),
    FaultKind("daq_fifo_overflow", False, "daq",
              "device FIFO overflow (DAQmx -200361, common on USB): daq_overflow trip"),
    FaultKind("daq_backlog", False, "daq",
              "the loop reads ``magnitude`` s (default 0.5) behind what the device has "
              "acquired (a host that fell behind; the buffer holds the backlog): every "
              "output it writes acts that far ahead of the samples it is reading; nothing "
              "it times from its reads may ignore that (a backlog longer than the buffer "
              "is an overflow: daq_overflow trip)", magnitude=(0.0, 60.0),
              default_magnitude=0.5),
    FaultKind("daq_unplugged", False, "daq",
              "the USB device is gone (DAQmx -201003): reads and line writes fail; the run "
              "stops as a procedure failure saying the outputs could not be written (the "
              "watchdog relay is the guard then), never that they are safe"),
    FaultKind("daq_stalled", False, "daq",
              "the acquisition's sample clock stops (an external clock or its cable lost, "
              "a hung USB device) while its outputs can still be written: every read times "
              "out (DAQmx -200284, after the read's timeout in real time): the case stops "
              "as a procedure failure with the safe state written, and the stop's "
              "confirmations (the pump's feedback, the relief, the knock's release) said "
              "unread, never confirmed"),
    FaultKind("can_silence", False, "gateway",
              "no heartbeat arrives within can.heartbeat_timeout_s: heartbeat_lost trip"),
    FaultKind("can_frozen", False, "gateway",
              "the gateway's firmware hangs while its CAN controller's cyclic transmission "
              "repeats its last frames, alive counters frozen, and CAN commands go "
              "unanswered: heartbeat_lost trip (a repeat is no sign of life)"),
    FaultKind("can_data_silence", False, "gateway",
              "the gateway's data frames (pressures, displacements, aux; with ``channel`` a "
              "bench channel of can.map, only its message) stop while its "
              "heartbeat goes on (its acquisition task died): gateway_fault trip once a "
              "value is older than its data timeout (can.heartbeat_timeout_s, or 3.5 of "
              "its message's DBC cycles when longer)", can_channel=True),
    FaultKind("can_command_deaf", False, "gateway",
              "the gateway's command task dies while its heartbeat and data go on: "
              "BENCH_Command neither obeyed nor acknowledged (GW_CommandAck): gateway_fault "
              "trip once no command is answered within can.heartbeat_timeout_s"),
    FaultKind("can_bus_off", False, "gateway",
              "a heartbeat in fault state with the gateway's bus-off flag, then silence: "
              "gateway_fault trip"),
    FaultKind("can_gateway_flags", False, "gateway",
              "the gateway's heartbeat goes on saying 'ready' but raises error flags "
              "(``magnitude``: the ErrorFlags bits, 1..255, default 2 = sensor fault; "
              "named as the DBC's comment on ErrorFlags names them): gateway_fault trip "
              "naming them", magnitude=(0.0, 255.0), default_magnitude=2.0,
              whole_magnitude=True),
    FaultKind("can_gateway_reset", False, "gateway",
              "the gateway restarts (a watchdog reset, a brown-out): its heartbeat says "
              "'boot' for duration_s (default 0.3 s), its data frames stop, commands go "
              "unanswered and its alive counters start again from 0, then it is 'ready' "
              "again: gateway_fault trip on its first heartbeat in boot"),
    FaultKind("can_error_passive", False, "adapter",
              "error frames (controller error-passive) and adapter state PASSIVE: "
              "can_error_passive trip"),
    FaultKind("can_adapter_bus_off", False, "adapter",
              "a bus-off error frame, adapter state ERROR, sends fail: can_bus_off trip"),
    FaultKind("can_rx_overrun", False, "adapter",
              "the adapter's receive buffer overruns (the host takes frames too late, a "
              "busy USB adapter): frames lost in bursts, the fraction ``magnitude`` of them "
              "(0 < m <= 1), each burst reported as an error frame (controller problem: RX "
              "buffer overflow); counted (frames lost from the alive counters, overflows) "
              "in each recording (metadata prvbench.can_path) and warned in the report; a "
              "heartbeat lost for can.heartbeat_timeout_s trips heartbeat_lost as any "
              "silence does", magnitude=(0.0, 1.0), default_magnitude=0.3),
    FaultKind("can_tx_full", False, "adapter",
              "sends fail with 'Transmit buffer full': retried, counted, can_send trip after "
              "can.max_send_failures in a row"),
    FaultKind("can_unplugged", False, "adapter",
              "every receive fails (network down): can_receive trip after "
              "can.max_receive_errors in a row"),
    FaultKind("oil_sensor_open", False, "gateway",
              "the tank's temperature sensor is open (a broken Pt100 or its wire): "
              "GW_Aux.OilTemp reads its DBC maximum (6513.5 C): refused at its first "
              "reading as no temperature the oil can have, never waited on as oil too hot, "
              "and the twin is never set up in it"),
    FaultKind("pump_welded", False, "actuator",
              "the pump contactor's contacts weld: pump off is written (DO line, CAN "
              "PumpEnable) and the motor runs on, GW_Aux.PumpRunning 1: the case stops as "
              "a procedure failure saying the pump still runs, never that the rig is safe; "
              "from start_s = 0 the motor runs before the case begins: refused before "
              "pump on"),
    FaultKind("pump_feedback_lost", False, "gateway",
              "the gateway's pump feedback (GW_Aux.PumpRunning) reads 0 whatever the pump "
              "does (a broken auxiliary contact): the pressures come up with the feedback "
              "saying stopped, so the stop it would confirm cannot be: procedure failure "
              "once the rig is steady"),
    FaultKind("dump_stuck", False, "actuator",
              "the dump valve does not open when the safe state is written (a burnt "
              "solenoid, a stuck spool): a stopped pump's circuit still bleeds down "
              "through the PRV and the open directional valve (nothing seen); with the "
              "pump still delivering (pump_welded too) the pressures stay: the circuit "
              "is not read relieved, safe_state_failed, procedure failure"),
    FaultKind("knock_stuck_on", False, "actuator",
              "the knock output fails on (a welded relay, a shorted driver): once high it "
              "stays high whatever is written, and the directional valve stays closed: "
              "its loop-back still high when the release has had time is a procedure "
              "failure (the knock it captured counts), and after a stop the outputs are "
              "never called safe while it reads high"),
    FaultKind("knock_no_fire", False, "actuator",
              "knock line high but p2V does not rise within the response window: procedure "
              "failure"),
)}

def magnitude_of(fault) -> float:
    """A fault's magnitude, or its kind's default when the config gives none (0)."""
    return fault.magnitude or FAULT_KINDS[fault.kind].default_magnitude


__all__ = ["FAULT_KINDS", "FaultKind", "Wire", "magnitude_of"]
