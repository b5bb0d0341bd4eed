"""The reference gateway's counterpart on python-can's virtual bus, fed by the rig model.

It sends what the real gateway sends (fig2_gateway.dbc): heartbeat and aux at 10 Hz,
pressures and displacements at 1 kHz, each with its alive counter, stamped on the rig's
sample clock; it obeys BENCH_Command (pump, dump, knock) and echoes it in
GW_CommandAck. Faults: ``can_silence`` (nothing sent), ``can_bus_off`` (a last
heartbeat in fault state with the bus-off flag, then nothing).
"""

from __future__ import annotations

import can
import numpy as np

from drivers.can_codec import load_dbc
from drivers.config import RigConfig
from drivers.errors import CanGatewayError
from drivers.rig_model import RigModel

FAST_HZ = 1000.0
SLOW_HZ = 10.0


class SimGateway:
    def __init__(self, config: RigConfig, model: RigModel):
        if config.can is None:
            raise CanGatewayError(f"{config.origin}: no [can] section for the gateway")
        if config.can.interface != "virtual":
            raise CanGatewayError(f"{config.origin}: can.interface: the simulated gateway "
                                  f"runs on 'virtual', not {config.can.interface!r}")
        self.config = config
        self.model = model
        self.db = load_dbc(config.can.dbc)
        self.rate = config.rate_hz
        self.bus: can.BusABC | None = None
        self._counters = {"GW_Heartbeat": 0, "GW_Pressures": 0, "GW_Displacements": 0}
        self._cmd = {"KnockRequest": 0, "PumpEnable": 0, "Dump": 0, "Counter": 0}
        self._next_fast = 0
        self._next_slow = 0
        self.sent = 0
        self._bus_off_sent = False
        self.oil_temp_degc = 42.0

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
            self._apply(cmd, k0)

    def _apply(self, cmd: dict, k: int) -> None:
        m = self.model
        if int(cmd["Dump"]) != self._cmd["Dump"]:
            m.set_dump(bool(cmd["Dump"]), k)
        if int(cmd["PumpEnable"]) != self._cmd["PumpEnable"]:
            m.set_pump(bool(cmd["PumpEnable"]), k)
        if int(cmd["KnockRequest"]) != self._cmd["KnockRequest"]:
            m.set_knock_line(bool(cmd["KnockRequest"]), k)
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

    def _tick(self, name: str) -> int:
        c = self._counters[name]
        self._counters[name] = (c + 1) % 16
        return c

    def _send(self, name: str, data: dict, t: float) -> None:
        if not self._silent(t):
            self._send_raw(name, data, t)

    def _send_raw(self, name: str, data: dict, t: float) -> None:
        msg = self.db.get_message_by_name(name)
        frame = can.Message(arbitration_id=msg.frame_id, is_extended_id=False,
                            data=msg.encode(data, strict=False), timestamp=t)
        self.bus.send(frame)
        self.sent += 1

    def after_chunk(self, k0: int, n: int) -> None:
        if self.bus is None:
            return
        true = self.model.chunk_true
        step_fast = self.rate / FAST_HZ
        step_slow = self.rate / SLOW_HZ
        while self._next_fast * step_fast < k0 + n:
            k = round(self._next_fast * step_fast)
            self._next_fast += 1
            if k < k0:
                continue
            i = k - k0
            t = k / self.rate
            val = {name: float(arr[i]) for name, arr in true.items()}
            self._send("GW_Pressures", {
                "p1": float(np.clip(val["p1_bar"], 0, 655.35)),
                "p2V": float(np.clip(val["p2v_bar"], 0, 655.35)),
                "p3": float(np.clip(val["p3_bar"], 0, 655.35)),
                "AliveCounter": self._counters["GW_Pressures"]}, t)
            self._tick("GW_Pressures")
            self._send("GW_Displacements", {
                "x_prv": float(np.clip(val["x_mm"], -3.2768, 3.2767)),
                "x_rv": float(np.clip(val["x_rv_mm"], -3.2768, 3.2767)),
                "AliveCounter": self._counters["GW_Displacements"]}, t)
            self._tick("GW_Displacements")
        while self._next_slow * step_slow < k0 + n:
            k = round(self._next_slow * step_slow)
            self._next_slow += 1
            if k < k0:
                continue
            t = k / self.rate
            running = self.model.mode in ("starting", "running")
            self._send("GW_Heartbeat", {"State": 1, "ErrorFlags": 0,
                                        "AliveCounter": self._counters["GW_Heartbeat"]}, t)
            self._tick("GW_Heartbeat")
            q = float(true["q2_lpm"][k - k0]) if running else 0.0
            self._send("GW_Aux", {"OilTemp": self.oil_temp_degc,
                                  "Flow": float(np.clip(q, 0, 655.35)),
                                  "PumpRunning": int(running)}, t)
