"""Interlocks, checked on every chunk in the acquisition path.

A trip names its cause in plain words; the loop then drives the safe state before the
next read, so the outputs are safe within one chunk period of the chunk that showed
the fault (the requirement is two).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.plan import Interlocks, Plan, PlanError
from drivers.can_codec import said_flags
from drivers.can_gateway import GATEWAY_FAULT, CanGateway
from drivers.config import RigConfig
from drivers.daq import Chunk
from drivers.health import DRIFT_HOLD_CHUNKS, ChannelHealth, HealthFault, RedundancyCheck

SENSOR_FAULTS = ("open_wire", "stuck")
# the over-pressure interlocks: (channel, field of the plan's [interlocks]) (one list for
# the check on every chunk and the check of a plan against a rig)
PRESSURE_LIMITS = (("p1_bar", "p1_max_bar"), ("p2v_bar", "p2v_max_bar"))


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
        # A reading that is not a number compares as under every limit: a blind
        # interlock. No ADC gives one; a backend that does (a replayed damaged file, a
        # driver's error value) is a sensor fault, never a safe reading.
        bad = ~np.isfinite(c.values[:, : c.n])
        if bad.any():
            ch, i = (int(k[0]) for k in np.nonzero(bad))
            return Trip("sensor_fault", c.names[ch], float("nan"), c.first_index + i,
                        f"sensor fault (not a number): {c.names[ch]} read {c.values[ch, i]} "
                        f"at t = {c.t_s[i]:.4f} s: no limit can be checked on it")
        # Sensor faults first: a railed input is a broken wire, not an over-pressure.
        faults = self.health.check(c)
        for f in faults:
            if f.kind in SENSOR_FAULTS:
                idx = round(f.t_s * c.rate_hz)
                return Trip("sensor_fault", f.channel, float("nan"), idx,
                            f"sensor fault ({f.kind.replace('_', ' ')}): {f.detail}")
        noisy = {f.channel: f for f in faults if f.kind == "noise_burst"}
        self.warnings += [("start", f) for ch, f in noisy.items() if ch not in self._noisy]
        self.warnings += [("end", HealthFault("noise_burst", ch, float(c.t_s[0]),
                                              f"{ch} noise back to normal"))
                          for ch in sorted(set(self._noisy) - set(noisy))]
        self._noisy = {ch: self._noisy.get(ch, f) for ch, f in noisy.items()}
        for name, key in PRESSURE_LIMITS:
            if name not in self._names:
                continue
            limit = getattr(self.limits, key)
            v = c[name]
            over = np.flatnonzero(v > limit)
            if over.size:
                i = int(over[0])
                return Trip("over_pressure", name, float(v[i]), c.first_index + i,
                            f"over-pressure: {name} = {v[i]:.1f} bar exceeds the interlock "
                            f"limit {limit:g} bar at t = {c.t_s[i]:.4f} s")
        if self.gateway is not None:
            health = self.gateway.health()
            if health.problem is not None:
                return Trip(health.cause, "can", float("nan"), c.first_index + c.n - 1,
                            f"CAN: {health.problem}")
            waited = float(c.t_s[-1]) - self._start_t      # since this case's first chunk
            past_grace = waited >= self.limits.heartbeat_grace_s
            host_now = self.gateway.clock()   # heartbeats are compared on arrival time
            alive = self.gateway.check_heartbeat(host_now)
            if not alive and past_grace:
                hb = self.gateway.state.heartbeat_t_s
                last = "never" if hb is None else f"{host_now - hb:.3f} s ago"
                stale = self.gateway.state.stale_heartbeats
                frozen = (f"; {stale} repeated since with a frozen alive counter: the "
                          "gateway hangs while its controller repeats its last frames"
                          if stale else "")
                return Trip("heartbeat_lost", "can", float("nan"), c.first_index + c.n - 1,
                            f"CAN gateway heartbeat lost (last heartbeat {last}, timeout "
                            f"{self.gateway.cfg.heartbeat_timeout_s:g} s{frozen})")
            # a gateway whose command task died answers nothing while its heartbeat and
            # data go on: the CAN path to the safe state (pump off, dump open) is gone
            waiting = self.gateway.unanswered_s(host_now)
            if waiting is not None and waiting > self.gateway.cfg.heartbeat_timeout_s and \
                    past_grace:
                return Trip("gateway_fault", "can", float("nan"), c.first_index + c.n - 1,
                            f"CAN gateway does not answer the bench's commands (none "
                            f"acknowledged in {waiting:.3f} s, timeout "
                            f"{self.gateway.cfg.heartbeat_timeout_s:g} s) while its heartbeat "
                            "goes on: the CAN path to the safe state (pump off, dump open) is "
                            "gone")
            latest = self.gateway.latest()
            timeouts = self.gateway.data_timeout_s
            # the redundant reading most overdue for its own message's timeout
            late = max(((age / timeouts[ch], ch, age) for ch, (_, age) in latest.items()
                        if ch in self._names), default=None)
            if late is not None and late[0] > 1.0 and past_grace:
                _, ch, age = late
                return Trip("gateway_fault", "can", float("nan"), c.first_index + c.n - 1,
                            f"CAN gateway's data stopped ({ch} last {age:.3f} s ago, "
                            f"timeout {timeouts[ch]:g} s) while its heartbeat goes on: the "
                            "redundant readings the interlocks check against are gone")
            # ... or that never came: a gateway whose data frames the bench cannot take
            # (another firmware's ids or lengths) while its heartbeat is fine left the
            # redundancy check nothing to compare, and the run read PASS without it
            never = [ch for ch in self._redundant
                     if ch not in latest and waited >= timeouts[ch]] if past_grace else []
            if never:
                msgs = ", ".join(f"{ch} ({self.gateway.cfg.map[ch]})" for ch in never)
                return Trip("gateway_fault", "can", float("nan"), c.first_index + c.n - 1,
                            f"CAN gateway's data never came ({msgs}: no value in "
                            f"{waited:.3f} s since the start, timeout "
                            f"{max(timeouts[ch] for ch in never):g} s) while its heartbeat "
                            "goes on: the redundant readings the interlocks check against "
                            "are missing")
            drift = self.redundancy.check(c, latest)
            if drift is not None:
                idx = round(drift.t_s * c.rate_hz)
                return Trip("sensor_fault", drift.channel, float("nan"), idx,
                            f"sensor fault (drift): {drift.detail}: the DAQ and the CAN "
                            f"gateway's redundant reading disagree for "
                            f"{DRIFT_HOLD_CHUNKS} chunks in a row")
            st = self.gateway.state
            if st.restarts:
                return Trip("gateway_fault", "can", float("nan"), c.first_index + c.n - 1,
                            "CAN gateway restarted (its heartbeat said boot after ready: a "
                            "watchdog reset or a brown-out): what it read and the commands "
                            "it obeyed since are not the run's")
            if st.gateway_state == GATEWAY_FAULT or st.error_flags:
                flags = said_flags(st.error_flags, self.gateway.flag_names)
                in_state = "in its fault state" if st.gateway_state == GATEWAY_FAULT else \
                    "while its state says ready"
                return Trip("gateway_fault", "can", float(st.error_flags),
                            c.first_index + c.n - 1,
                            f"CAN gateway reports {flags or 'a fault'} {in_state} (error "
                            f"flags 0x{st.error_flags:02x})")
        return None
