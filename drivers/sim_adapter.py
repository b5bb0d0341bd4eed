"""The bench's CAN adapter on the simulated rig: python-can's virtual bus behind the
adapter faults a real one has (python-can's BusABC pattern: ``send`` and
``_recv_internal`` only).

Faults, by the rig's sample time (``[[sim.faults]]``): ``can_tx_full`` (socketcan's
"Transmit buffer full" on send), ``can_adapter_bus_off`` (state ERROR, sends fail),
``can_error_passive`` (state PASSIVE), ``can_unplugged`` (every receive fails as a downed
network interface does), ``can_rx_overrun`` (the receive buffer overruns: frames lost in
bursts, each burst reported by an error frame as SocketCAN's drivers do). The error
frames of the bus itself come from the gateway counterpart (``drivers.sim_gateway``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import can
import numpy as np

from drivers.can_gateway import CAN_ERR_CRTL, CAN_ERR_CRTL_RX_OVERFLOW
from drivers.config import CanConfig, FaultConfig
from drivers.fault_kinds import magnitude_of

# An overrun loses a run of frames, not single ones (the host was late for a while):
# a two-state (Gilbert) loss model with bursts of this many frames on average.
OVERRUN_BURST_FRAMES = 8.0


class SimAdapterBus(can.BusABC):
    def __init__(self, cfg: CanConfig, fault: Callable[[str], FaultConfig | None],
                 seed: Sequence[int] = (0,)):
        self._bus = can.Bus(interface="virtual", channel=cfg.channel,
                            receive_own_messages=cfg.receive_own_messages,
                            preserve_timestamps=True)
        self._fault = fault
        self._rng = np.random.default_rng([*seed, 0xCA7])   # new draws per case and run
        self._overrun = False       # inside a burst of lost frames
        self.dropped = 0            # frames the overruns lost
        self.reported = 0           # error frames that said so (each one received)
        self.down_lost = 0          # frames sent while the interface was down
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
            # a downed interface receives nothing: what the bus carried meanwhile is
            # lost, never delivered late once it is up again
            while self._bus._recv_internal(0.0)[0] is not None:
                self.down_lost += 1
            raise can.CanOperationError("Error receiving: [Errno 100] Network is down")
        msg, filtered = self._bus._recv_internal(timeout)
        f = self._fault("can_rx_overrun") if msg is not None else None
        if f is None:
            self._overrun = False
            return msg, filtered
        if not self._lost(magnitude_of(f)):
            return msg, filtered
        self.dropped += 1
        if not self._overrun:        # a burst starts: the driver says so once
            self._overrun = True
            self.reported += 1
            return can.Message(timestamp=msg.timestamp, arbitration_id=CAN_ERR_CRTL,
                               is_error_frame=True,
                               data=bytes([0, CAN_ERR_CRTL_RX_OVERFLOW, 0, 0, 0, 0, 0, 0]),
                               channel=msg.channel), filtered
        return None, filtered

    @property
    def never_delivered(self) -> int:
        """Frames the bus carried that the host will never receive: those an overrun
        lost (less the error frames received in their place) and those sent while the
        interface was down."""
        return self.dropped - self.reported + self.down_lost

    def _lost(self, fraction: float) -> bool:
        """Whether this frame is lost: the Gilbert model's state, its mean loss
        ``fraction`` and mean burst OVERRUN_BURST_FRAMES."""
        leave = 1.0 / OVERRUN_BURST_FRAMES
        if fraction >= 1.0:
            return True
        enter = leave * fraction / (1.0 - fraction)
        stay_lost = self._rng.random() >= leave if self._overrun else \
            self._rng.random() < enter
        if not stay_lost:
            self._overrun = False
        return stay_lost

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
