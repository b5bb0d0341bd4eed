"""Interlocks, checked on every chunk in the acquisition path.

A trip names its cause in plain words; the loop then drives the safe state before the
next read, so the outputs are safe within one chunk period of the chunk that showed
the fault (the requirement is two).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from bench.plan import PRESSURE_LIMITS, Interlocks, Plan, PlanError
from drivers.can_codec import said_flags
from drivers.can_gateway import GATEWAY_FAULT, CanGateway
from drivers.config import RigConfig
from drivers.daq import Chunk
from drivers.health import DRIFT_HOLD_CHUNKS, ChannelHealth, HealthFault, RedundancyCheck

SENSOR_FAULTS = ("open_wire", "stuck")


def check_limits_readable(plan: Plan, rig: RigConfig) -> None:
    """Refuse a plan whose over-pressure limit lies beyond what the rig's transducer and
    input range can read: the reading clips below the limit, so the interlock could never
    trip (and a clipped peak would pass for a measured one)."""
    channels = {c.name: c for c in rig.channels}
    for name, key in PRESSURE_LIMITS:
        ch = channels.get(name)
        if ch is None:
            continue
        limit = getattr(plan.interlocks, key)
        _, top = ch.calibration.readable_range()
        if not limit < top:
            raise PlanError(
                f"{plan.origin}: interlocks.{key}: {limit:g} bar is beyond what {name} can "
                f"read on {rig.origin} ({ch.physical_channel}, {ch.min_v:g} .. {ch.max_v:g} V: "
                f"at most {top:.1f} bar before the input's rail): the over-pressure "
                f"interlock could never trip; lower the limit below {top:.1f} bar, or widen "
                f"the input range or the transducer's")


@dataclass(frozen=True)
class Trip:
    cause: str            # over_pressure | sensor_fault | heartbeat_lost | daq_overflow |
    #                       gateway_fault | can_bus_off | can_error_passive | can_receive |
    #                       can_send
    channel: str
    value: float
    sample_index: int     # first sample showing the fault (onset)
    message: str
    detected_index: int = -1   # first sample of the chunk in which the trip was decided


class InterlockTripError(RuntimeError):
    def __init__(self, trip: Trip):
        self.trip = trip
        super().__init__(trip.message)


class InterlockMonitor:
    def __init__(self, rig: RigConfig, limits: Interlocks, gateway: CanGateway | None):
        self.limits = limits
        self.gateway = gateway
        self.health = ChannelHealth(rig)
        self.redundancy = RedundancyCheck(rig)
        self._names = {c.name for c in rig.channels}
        # the gateway's readings of what the DAQ reads too: the ones the interlocks check
        self._redundant = () if gateway is None else tuple(
            ch for ch in gateway.mapping if ch in self._names)
        self._start_t: float | None = None
        # health faults that are no trip (a noise burst: the outputs are safe, the data in
        # it are not the valve's): ("start" | "end", fault) as a burst begins and ends;
        # the loop records them and the analysis will not judge a knock on one
        self.warnings: list[tuple[str, HealthFault]] = []
        self._noisy: dict[str, HealthFault] = {}

    def bursts_now(self) -> list[HealthFault]:
        """The noise bursts going on (each as it began): a recording opened during one
        starts with them, so no burst is lost between two recordings."""
        return list(self._noisy.values())

    def check(self, c: Chunk) -> Trip | None:
        trip = self._check(c)
        if trip is not None:
            from dataclasses import replace

            trip = replace(trip, detected_index=c.first_index)
        return trip

    def _check(self, c: Chunk) -> Trip | None:
        if c.n == 0:
            return None
        if self._start_t is None:
            self._start_t = float(c.t_s[0])
        view = ChunkView(self, c)
        for check in CHUNK_CHECKS + (GATEWAY_CHECKS if self.gateway is not None else ()):
            if (trip := check(self, view)) is not None:
                return trip
        return None


class ChunkView:
    """One chunk as the checks see it, and what the gateway said when it came (read
    once per chunk, by the first check that asks)."""

    def __init__(self, monitor: InterlockMonitor, c: Chunk):
        self.c = c
        self._m = monitor

    @property
    def last_index(self) -> int:
        return self.c.first_index + self.c.n - 1

    @cached_property
    def waited_s(self) -> float:
        """Since this case's first chunk."""
        return float(self.c.t_s[-1]) - self._m._start_t

    @cached_property
    def past_grace(self) -> bool:
        return self.waited_s >= self._m.limits.heartbeat_grace_s

    @cached_property
    def host_now(self) -> float:
        return self._m.gateway.clock()      # heartbeats are compared on arrival time

    @cached_property
    def latest(self) -> dict:
        return self._m.gateway.latest()


Check = Callable[[InterlockMonitor, ChunkView], "Trip | None"]


def not_a_number(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    """A reading that is not a number compares as under every limit: a blind interlock.
    No ADC gives one; a backend that does (a replayed damaged file, a driver's error
    value) is a sensor fault, never a safe reading."""
    c = v.c
    bad = ~np.isfinite(c.values[:, : c.n])
    if not bad.any():
        return None
    ch, i = (int(k[0]) for k in np.nonzero(bad))
    return Trip("sensor_fault", c.names[ch], float("nan"), c.first_index + i,
                f"sensor fault (not a number): {c.names[ch]} read {c.values[ch, i]} "
                f"at t = {c.t_s[i]:.4f} s: no limit can be checked on it")


def sensor_health(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    """Broken wires and frozen inputs trip (before the limits: a railed input is a broken
    wire, not an over-pressure); a noise burst is no trip (the outputs are safe, the data
    in it are not the valve's): its start and end go to ``m.warnings``."""
    c = v.c
    faults = m.health.check(c)
    for f in faults:
        if f.kind in SENSOR_FAULTS:
            idx = round(f.t_s * c.rate_hz)
            return Trip("sensor_fault", f.channel, float("nan"), idx,
                        f"sensor fault ({f.kind.replace('_', ' ')}): {f.detail}")
    noisy = {f.channel: f for f in faults if f.kind == "noise_burst"}
    m.warnings += [("start", f) for ch, f in noisy.items() if ch not in m._noisy]
    m.warnings += [("end", HealthFault("noise_burst", ch, float(c.t_s[0]),
                                       f"{ch} noise back to normal"))
                   for ch in sorted(set(m._noisy) - set(noisy))]
    m._noisy = {ch: m._noisy.get(ch, f) for ch, f in noisy.items()}
    return None


def over_pressure(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    c = v.c
    for name, key in PRESSURE_LIMITS:
        if name not in m._names:
            continue
        limit = getattr(m.limits, key)
        values = c[name]
        over = np.flatnonzero(values > limit)
        if over.size:
            i = int(over[0])
            return Trip("over_pressure", name, float(values[i]), c.first_index + i,
                        f"over-pressure: {name} = {values[i]:.1f} bar exceeds the interlock "
                        f"limit {limit:g} bar at t = {c.t_s[i]:.4f} s")
    return None


def gateway_link(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    """The bus and the adapter (bus off, error passive, receive and send errors)."""
    health = m.gateway.health()
    if health.problem is None:
        return None
    return Trip(health.cause, "can", float("nan"), v.last_index, f"CAN: {health.problem}")


def heartbeat(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    alive = m.gateway.check_heartbeat(v.host_now)
    if alive or not v.past_grace:
        return None
    hb = m.gateway.state.heartbeat_t_s
    last = "never" if hb is None else f"{v.host_now - hb:.3f} s ago"
    stale = m.gateway.state.stale_heartbeats
    frozen = (f"; {stale} repeated since with a frozen alive counter: the gateway hangs "
              "while its controller repeats its last frames" if stale else "")
    return Trip("heartbeat_lost", "can", float("nan"), v.last_index,
                f"CAN gateway heartbeat lost (last heartbeat {last}, timeout "
                f"{m.gateway.cfg.heartbeat_timeout_s:g} s{frozen})")


def commands_answered(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    """A gateway whose command task died answers nothing while its heartbeat and data go
    on: the CAN path to the safe state (pump off, dump open) is gone."""
    waiting = m.gateway.unanswered_s(v.host_now)
    timeout = m.gateway.cfg.heartbeat_timeout_s
    if waiting is None or not waiting > timeout or not v.past_grace:
        return None
    return Trip("gateway_fault", "can", float("nan"), v.last_index,
                f"CAN gateway does not answer the bench's commands (none acknowledged in "
                f"{waiting:.3f} s, timeout {timeout:g} s) while its heartbeat goes on: the "
                "CAN path to the safe state (pump off, dump open) is gone")


def data_overdue(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    """The redundant reading most overdue for its own message's timeout."""
    timeouts = m.gateway.data_timeout_s
    late = max(((age / timeouts[ch], ch, age) for ch, (_, age) in v.latest.items()
                if ch in m._names), default=None)
    if late is None or not late[0] > 1.0 or not v.past_grace:
        return None
    _, ch, age = late
    return Trip("gateway_fault", "can", float("nan"), v.last_index,
                f"CAN gateway's data stopped ({ch} last {age:.3f} s ago, timeout "
                f"{timeouts[ch]:g} s) while its heartbeat goes on: the redundant readings "
                "the interlocks check against are gone")


def data_never_came(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    """A gateway whose data frames the bench cannot take (another firmware's ids or
    lengths) while its heartbeat is fine left the redundancy check nothing to compare,
    and the run read PASS without it."""
    if not v.past_grace:
        return None
    timeouts = m.gateway.data_timeout_s
    never = [ch for ch in m._redundant if ch not in v.latest and v.waited_s >= timeouts[ch]]
    if not never:
        return None
    msgs = ", ".join(f"{ch} ({m.gateway.cfg.map[ch]})" for ch in never)
    return Trip("gateway_fault", "can", float("nan"), v.last_index,
                f"CAN gateway's data never came ({msgs}: no value in {v.waited_s:.3f} s "
                f"since the start, timeout {max(timeouts[ch] for ch in never):g} s) while "
                "its heartbeat goes on: the redundant readings the interlocks check "
                "against are missing")


def redundancy(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    """The DAQ's reading against the gateway's of the same quantity (a drifting
    transducer); it counts chunks in a row, so it sees every chunk that gets this far."""
    drift = m.redundancy.check(v.c, v.latest)
    if drift is None:
        return None
    return Trip("sensor_fault", drift.channel, float("nan"), round(drift.t_s * v.c.rate_hz),
                f"sensor fault (drift): {drift.detail}: the DAQ and the CAN gateway's "
                f"redundant reading disagree for {DRIFT_HOLD_CHUNKS} chunks in a row")


def gateway_restarted(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    if not m.gateway.state.restarts:
        return None
    return Trip("gateway_fault", "can", float("nan"), v.last_index,
                "CAN gateway restarted (its heartbeat said boot after ready: a watchdog "
                "reset or a brown-out): what it read and the commands it obeyed since are "
                "not the run's")


def gateway_says_fault(m: InterlockMonitor, v: ChunkView) -> Trip | None:
    st = m.gateway.state
    if not (st.gateway_state == GATEWAY_FAULT or st.error_flags):
        return None
    flags = said_flags(st.error_flags, m.gateway.flag_names)
    in_state = "in its fault state" if st.gateway_state == GATEWAY_FAULT else \
        "while its state says ready"
    return Trip("gateway_fault", "can", float(st.error_flags), v.last_index,
                f"CAN gateway reports {flags or 'a fault'} {in_state} (error flags "
                f"0x{st.error_flags:02x})")


# Every interlock, in the order they are decided on a chunk (the first trip wins). A new
# check is one function above and its place in a list; the gateway's run with one only.
CHUNK_CHECKS: tuple[Check, ...] = (not_a_number, sensor_health, over_pressure)
GATEWAY_CHECKS: tuple[Check, ...] = (
    gateway_link, heartbeat, commands_answered, data_overdue, data_never_came, redundancy,
    gateway_restarted, gateway_says_fault)
