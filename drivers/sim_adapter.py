"""The bench's CAN adapter on the simulated rig: python-can's virtual bus behind the
adapter faults a real one has (python-can's BusABC pattern: ``send`` and
``_recv_internal`` only).

Faults, by the rig's sample time (``[[sim.faults]]``): ``can_tx_full`` (socketcan's
"Transmit buffer full" on send), ``can_adapter_bus_off`` (state ERROR, sends fail),
``can_error_passive`` (state PASSIVE), ``can_unplugged`` (every receive fails as a downed
network interface does). The error frames a real controller reports come from the
gateway counterpart on the bus (``drivers.sim_gateway``).
"""

from __future__ import annotations

from collections.abc import Callable

import can

from drivers.config import CanConfig, FaultConfig


class SimAdapterBus(can.BusABC):
    def __init__(self, cfg: CanConfig, fault: Callable[[str], FaultConfig | None]):
        self._bus = can.Bus(interface="virtual", channel=cfg.channel,
                            receive_own_messages=cfg.receive_own_messages,
                            preserve_timestamps=True)
        self._fault = fault
        self.channel_info = f"simulated adapter on virtual:{cfg.channel}"
        super().__init__(channel=cfg.channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._fault("can_adapter_bus_off"):
            raise can.CanOperationError("Transmit failed: the controller is bus-off")
        if self._fault("can_tx_full"):
            raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space "
                                        "available (Transmit buffer full)")
        self._bus.send(msg, timeout)

    def _recv_internal(self, timeout: float | None):
        if self._fault("can_unplugged"):
            raise can.CanOperationError("Error receiving: [Errno 100] Network is down")
        return self._bus._recv_internal(timeout)

    @property
    def state(self) -> can.BusState:
        if self._fault("can_adapter_bus_off"):
            return can.BusState.ERROR
        if self._fault("can_error_passive"):
            return can.BusState.PASSIVE
        return can.BusState.ACTIVE

    def shutdown(self) -> None:
        super().shutdown()
        self._bus.shutdown()


__all__ = ["SimAdapterBus"]
