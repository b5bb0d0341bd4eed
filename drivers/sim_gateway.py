"""The reference gateway's counterpart on python-can's virtual bus, fed by the rig model.

It sends what the real gateway sends (fig2_gateway.dbc): heartbeat and aux at 10 Hz,
pressures and displacements at 1 kHz, each with its alive counter. Like a real
interface, it stamps frames on its own clock, not on the DAQ's: epoch seconds of the
host's clock with an offset and a slow drift (``sim.can_clock_offset_s``,
``sim.can_clock_drift_ppm``), and a frame goes out after the samples it carries exist
(up to a chunk of bus and gateway latency). Its own transducers read with a static,
seeded gain and offset error each (READING_ERROR_BOUNDS) and white noise of their own
(READING_NOISE_RMS, a new draw each case and run), quantised by the DBC's scaling, as a
real gateway's do. It
obeys BENCH_Command (pump, dump, knock) and echoes it in GW_CommandAck. Faults:
``can_silence`` (nothing sent), ``can_bus_off`` (a last heartbeat in fault state with
the bus-off flag, then nothing),
``can_data_silence`` (data frames stop, the heartbeat goes on), ``can_gateway_flags``
(error flags raised in a 'ready' heartbeat), ``can_gateway_reset`` (a restart: 'boot'
heartbeats, no data, no commands, alive counters from 0), ``can_command_deaf``
(commands neither obeyed nor acknowledged, heartbeat and data on), ``can_frozen``
(hung firmware: the controller's cyclic transmission repeats each message's last frame,
alive counter and values frozen, and commands are neither obeyed nor acknowledged), and
the error frames a controller reports on ``can_error_passive`` / ``can_adapter_bus_off``.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can
import numpy as np

from drivers.can_codec import SIM_GATEWAY_CYCLIC as CYCLIC
from drivers.can_codec import cycle_time_s, load_dbc
from drivers.can_gateway import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_RX_PASSIVE,
    CAN_ERR_CRTL_TX_PASSIVE,
    GATEWAY_BOOT,
    GATEWAY_READY,
)
from drivers.config import RigConfig, SimConfig
from drivers.errors import CanGatewayError
from drivers.fault_kinds import magnitude_of
from drivers.rig_model import RigModel

DATA_MESSAGES = ("GW_Pressures", "GW_Displacements", "GW_Aux")
GATEWAY_BOOT_S = 0.3    # a restarted gateway's boot (assumed: firmware and CAN start-up)
# The gateway's own transducers are no better than the DAQ's: each reading carries a
# static gain and offset error, drawn once per rig (sim.seed) within these bounds (gain
# as a fraction, offset in the signal's unit; assumed: a 0.25 % class pressure
# transducer, an LVDT of the DAQ's class). A simulated world "twin" reads them exactly.
READING_ERROR_BOUNDS: dict[str, tuple[float, float]] = {
    "p1_bar": (0.0025, 0.05), "p2v_bar": (0.0025, 0.03), "p3_bar": (0.0025, 0.03),
    "x_mm": (0.003, 0.002), "x_rv_mm": (0.003, 0.001),
    # a Pt100 of class B in the tank: +-(0.3 + 0.005 t) C, 0.5 K near 40 C
    "oil_temp_degc": (0.0, 0.5),
    # the flow meter behind the PRV (assumed: a gear flow meter of the 0.5 % class, its
    # zero within 0.03 l/min); drawn last, so the other readings' errors stay the same
    "q_lpm": (0.005, 0.03)}
# ... and each reading's white noise, rms in the signal's unit (assumed: no quieter than
# the DAQ's transducers of the shipped rig, 1.5 mV on 25 and 10 bar/V; an LVDT's
# demodulated ripple; a Pt100's 4-wire measurement), drawn per frame
READING_NOISE_RMS: dict[str, float] = {
    "p1_bar": 0.03, "p2v_bar": 0.015, "p3_bar": 0.015, "x_mm": 0.0005, "x_rv_mm": 0.0005,
    "oil_temp_degc": 0.05, "q_lpm": 0.01}
NOISE_BLOCK = 4096     # standard normals drawn at a time (a draw a reading costs ~1 us)


def reading_errors(sim: SimConfig) -> dict[str, tuple[float, float]]:
    """Each gateway reading's (gain error, offset), seeded by the rig's ``sim.seed``."""
    if sim.world == "twin":
        return {name: (0.0, 0.0) for name in READING_ERROR_BOUNDS}
    rng = np.random.default_rng([sim.seed, 0x6A7E])     # its own stream: the rig's stay
    return {name: (float(rng.uniform(-g, g)), float(rng.uniform(-o, o)))
            for name, (g, o) in READING_ERROR_BOUNDS.items()}


def _clamp(x: float, lo: float, hi: float) -> float:
    """A value into its DBC signal's range, as the gateway saturates (scalar: np.clip
    costs ~10 us a call, and a gateway sends thousands of frames a second); NaN stays
    NaN."""
    return min(max(x, lo), hi)


class _Frame(can.Message):
    """A frame as sent, whose deep copy is cheap. python-can's virtual bus deep-copies
    each frame for each receiver, and ``Message.__deepcopy__`` runs ``copy.deepcopy`` on
    its data and channel: 10.5 of the ~48 us the gateway spent on a frame, at 1,500
    frames a knock (2 us this way). Every field but the data is immutable, so a copy
    with its own bytearray is as deep; the receiver gets a plain ``can.Message``, as
    from any bus."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict | None) -> can.Message:
        return can.Message(timestamp=self.timestamp, arbitration_id=self.arbitration_id,
                           is_extended_id=self.is_extended_id,
                           is_remote_frame=self.is_remote_frame,
                           is_error_frame=self.is_error_frame, channel=self.channel,
                           dlc=self.dlc, data=bytearray(self.data), is_fd=self.is_fd,
                           is_rx=self.is_rx, bitrate_switch=self.bitrate_switch,
                           error_state_indicator=self.error_state_indicator, check=False)


class SimGateway:
    def __init__(self, config: RigConfig, model: RigModel,
                 host_time: Callable[[], float] = time.monotonic):
        if config.can is None:
            raise CanGatewayError(f"{config.origin}: no [can] section for the gateway")
        if config.can.interface != "virtual":
            raise CanGatewayError(f"{config.origin}: can.interface: the simulated gateway "
                                  f"runs on 'virtual', not {config.can.interface!r}")
        self.config = config
        self.model = model
        self.db = load_dbc(config.can.dbc)
        # an open Pt100: the gateway's input at the top of its range, the signal's maximum
        self._open_sensor_degc = float(self.db.get_message_by_name("GW_Aux")
                                       .get_signal_by_name("OilTemp").maximum)
        # each message, its id and its signals' ranges from the DBC (what a value
        # saturates to), looked up once: a frame costs tens of microseconds in all
        self._messages = {m.name: (m, m.frame_id, tuple(
            (sg.name, sg.minimum, sg.maximum) for sg in m.signals
            if sg.minimum is not None and sg.maximum is not None))
            for m in self.db.messages}
        self.rate = config.rate_hz
        self.bus: can.BusABC | None = None
        self._counters = {"GW_Heartbeat": 0, "GW_Pressures": 0, "GW_Displacements": 0}
        self._cmd = {"KnockRequest": 0, "PumpEnable": 0, "Dump": 0, "Counter": 0}
        # each cyclic message's period in DAQ samples, from the DBC (GenMsgCycleTime)
        self._steps = {name: self.rate * cycle_time_s(self.db.get_message_by_name(name),
                                                      config.can.dbc)
                       for name in CYCLIC}
        self._next = dict.fromkeys(CYCLIC, 0)
        self.sent = 0
        self._bus_off_sent = False
        self._restarted: set[float] = set()     # the restarts whose counters were reset
        self._last: dict[str, dict] = {}     # each message's last frame (can_frozen repeats)
        self._error_frames_sent: set[str] = set()
        self.reading_error = reading_errors(config.sim)
        self._noisy = config.sim.world != "twin"     # world "twin" reads exactly
        self._noise_key: tuple | None = None      # whose stream _rng draws (draw_key)
        self._rng: np.random.Generator | None = None
        self._noise = np.zeros(0)
        self._noise_i = 0
        self.host_time = host_time
        # the adapter's clock: epoch seconds, offset and drifting against the host
        self._epoch = time.time() - time.monotonic() + config.sim.can_clock_offset_s
        self._drift = config.sim.can_clock_drift_ppm * 1e-6

    def adapter_time(self) -> float:
        """The interface's timestamp now (what python-can puts in msg.timestamp)."""
        h = self.host_time()
        return self._epoch + h * (1.0 + self._drift)

    def start(self) -> None:
        self.bus = can.Bus(interface="virtual", channel=self.config.can.channel,
                           preserve_timestamps=True)

    def stop(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    # -- commands from the bench ----------------------------------------------------
    def before_chunk(self, k0: int) -> None:
        if self.bus is None:
            return
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                break
            if msg.arbitration_id != self.db.get_message_by_name("BENCH_Command").frame_id:
                continue
            try:
                cmd = self.db.decode_message(msg.arbitration_id, msg.data)
            except Exception:
                continue
            t = k0 / self.rate
            if self.model.fault_active("can_frozen", t) or self._booting(t) or \
                    self.model.fault_active("can_command_deaf", t):
                continue        # hung, booting or deaf firmware: none obeyed, none acked
            self._apply(cmd, k0)

    def _apply(self, cmd: dict, k: int) -> None:
        """Pump and dump follow the CAN command too (the second path to the safe state);
        the knock actuator hangs on the DAQ's DO line only, whose loop-back times it, so
        a KnockRequest is acknowledged, not acted on: one edge, one time."""
        m = self.model
        if int(cmd["Dump"]) != self._cmd["Dump"]:
            m.schedule("dump", bool(cmd["Dump"]), k)
        if int(cmd["PumpEnable"]) != self._cmd["PumpEnable"]:
            m.schedule("pump", bool(cmd["PumpEnable"]), k)
        self._cmd = {k2: int(v) for k2, v in cmd.items()}
        self._send("GW_CommandAck", dict(self._cmd), k / self.rate)

    # -- frames from the gateway ----------------------------------------------------
    def _silent(self, t: float) -> bool:
        m = self.model
        if m.fault_active("can_silence", t):
            return True
        f = m.fault_active("can_bus_off", t)
        if f is not None:
            if not self._bus_off_sent:
                self._bus_off_sent = True
                self._send_raw("GW_Heartbeat", {"State": 2, "ErrorFlags": 1,
                                                "AliveCounter": self._tick("GW_Heartbeat")}, t)
            return True
        return False

    def _data_silent(self, name: str, t: float) -> bool:
        """A can_data_silence fault stops every data message, or (its ``channel`` a bench
        channel of can.map) that channel's message only."""
        f = self.model.fault_active("can_data_silence", t)
        return f is not None and (not f.channel or
                                  self.config.can.map[f.channel].split(".")[0] == name)

    def _booting(self, t: float) -> bool:
        """Within a restart's boot: its alive counters start again from 0 once."""
        f = self.model.fault_active("can_gateway_reset", t)
        if f is None or t - f.start_s >= (f.duration_s or GATEWAY_BOOT_S):
            return False
        if f.start_s not in self._restarted:
            self._restarted.add(f.start_s)
            self._counters = dict.fromkeys(self._counters, 0)
        return True

    def _tick(self, name: str) -> int:
        c = self._counters[name]
        self._counters[name] = (c + 1) % 16
        return c

    def _send(self, name: str, data: dict, t: float) -> None:
        if self._silent(t):
            return
        if name in DATA_MESSAGES and (self._data_silent(name, t) or self._booting(t)):
            return                 # its acquisition task died (or has not started yet)
        if self.model.fault_active("can_frozen", t):
            if name in self._last:        # the controller's mailbox, sent again as it was
                self._send_raw(name, self._last[name], t)
            return
        self._last[name] = data
        self._send_raw(name, data, t)

    def _send_raw(self, name: str, data: dict, t: float) -> None:
        msg, frame_id, ranges = self._messages[name]
        data = dict(data)
        for k, lo, hi in ranges:
            if k in data:
                data[k] = _clamp(data[k], lo, hi)
        frame = _Frame(arbitration_id=frame_id, is_extended_id=False,
                       data=msg.encode(data, strict=False), timestamp=self.adapter_time())
        self.bus.send(frame)
        self.sent += 1

    def _error_frames(self, t: float) -> None:
        """What the bench's controller reports when the bus goes bad (SocketCAN's
        error-frame encoding), once per fault."""
        for kind, can_id, d1 in (
                ("can_error_passive", CAN_ERR_CRTL,
                 CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE),
                ("can_adapter_bus_off", CAN_ERR_BUSOFF, 0)):
            if kind not in self._error_frames_sent and self.model.fault_active(kind, t):
                self._error_frames_sent.add(kind)
                self.bus.send(can.Message(arbitration_id=can_id, is_error_frame=True,
                                          is_extended_id=False,
                                          data=bytes([0, d1, 0, 0, 0, 0, 0, 0]),
                                          timestamp=self.adapter_time()))
                self.sent += 1

    def after_chunk(self, k0: int, n: int) -> None:
        """Every cyclic message due in samples k0 .. k0+n, each at its DBC cycle time,
        sent in time order as a real gateway's controller interleaves them."""
        if self.bus is None:
            return
        self._error_frames((k0 + n) / self.rate)
        due: list[tuple[int, int, str]] = []
        for order, (name, step) in enumerate(self._steps.items()):
            nxt = self._next[name]
            while (k := round(nxt * step)) < k0 + n:   # rounded first: never past the chunk
                nxt += 1
                if k >= k0:
                    due.append((k, order, name))
            self._next[name] = nxt
        due.sort()
        true = self.model.chunk_true
        for k, _, name in due:
            self._send(name, self._payload(name, true, k - k0, k / self.rate), k / self.rate)

    def read(self, signal: str, true: dict, i: int) -> float:
        """What the gateway's transducer of ``signal`` reads at sample ``i``."""
        return self._reads(signal, float(true[signal][i]))

    def _reads(self, signal: str, value: float) -> float:
        """``value`` through the gateway's transducer of ``signal``: its static error and a
        draw of its noise."""
        gain, offset = self.reading_error[signal]
        if not self._noisy:
            return value * (1.0 + gain) + offset
        return value * (1.0 + gain) + offset + READING_NOISE_RMS[signal] * self._normal()

    def _normal(self) -> float:
        """The next standard normal of this case's noise stream (the rig model's draw key:
        independent per case and run, pinned with ``sim.noise_run``)."""
        key = self.model.draw_key
        if key != self._noise_key:
            self._noise_key = key
            self._rng = np.random.default_rng([*key, 3000])
            self._noise_i = len(self._noise)
        if self._noise_i >= len(self._noise):
            self._noise = self._rng.standard_normal(NOISE_BLOCK)
            self._noise_i = 0
        self._noise_i += 1
        return float(self._noise[self._noise_i - 1])

    def _payload(self, name: str, true: dict, i: int, t: float) -> dict:
        """A cyclic message's signals at sample ``i`` of the chunk, time ``t`` (alive
        counters advanced)."""
        r = self.read
        if name == "GW_Pressures":
            return {"p1": r("p1_bar", true, i), "p2V": r("p2v_bar", true, i),
                    "p3": r("p3_bar", true, i), "AliveCounter": self._tick(name)}
        if name == "GW_Displacements":
            return {"x_prv": r("x_mm", true, i), "x_rv": r("x_rv_mm", true, i),
                    "AliveCounter": self._tick(name)}
        if name == "GW_Heartbeat":
            flags = self.model.fault_active("can_gateway_flags", t)
            return {"State": GATEWAY_BOOT if self._booting(t) else GATEWAY_READY,
                    "ErrorFlags": int(magnitude_of(flags)) if flags else 0,
                    "AliveCounter": self._tick(name)}
        running = self.model.mode in ("starting", "running")
        # the motor's contactor, energised or not, whatever the dump does with its flow
        motor = self.model.pump_on and not self.model.fault_active("pump_feedback_lost", t)
        oil = self._open_sensor_degc if self.model.fault_active("oil_sensor_open", t) else \
            self._reads("oil_temp_degc", self.model.oil_temp_degc)
        return {"OilTemp": oil,
                # the flow meter reads as the others do (it read the truth exactly: the
                # steady state's flow band was never judged through a real reading)
                "Flow": self._reads("q_lpm", float(true["q2_lpm"][i])) if running else 0.0,
                "PumpRunning": int(motor)}
