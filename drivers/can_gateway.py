"""The bench side of the CAN gateway: a python-can Bus from config, the DBC (cantools)
mapped to bench channels, a background reader that never dies on a bad frame, fault
counters, every raw frame kept for the recording, and the BENCH_Command sender.

Time: each frame keeps its interface timestamp (python-can's ``msg.timestamp``: epoch
on socketcan, an adapter clock elsewhere) as data, and is stamped with its arrival on
the host's monotonic clock (``clock``). Heartbeat and silence checks compare arrival
times with the same clock, never an interface timestamp with anything else; the loop
places frames on the DAQ sample clock through ``drivers.clock.ClockMap``.

Faults are counted, never raised out of the loop: a failed send is retried briefly and
counted (the interlocks trip after ``can.max_send_failures`` in a row); error frames are
counted apart from unknown ids and classified (SocketCAN's error-frame encoding,
linux/can/error.h); the adapter's own state (python-can ``bus.state``) and runs of
receive errors reach the interlocks through :meth:`CanGateway.health`.

python-can's Notifier thread stops on a receive exception; this reader is its own
thread and guards every receive and every decode, counting what went wrong instead.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can

from drivers.can_codec import (
    HEARTBEAT,
    PUMP_FEEDBACK,
    check_map,
    data_timeout_s,
    error_flag_names,
    pump_feedback,
    read_dbc,
    stated_cycle_s,
)
from drivers.config import CanConfig
from drivers.errors import CanGatewayError

COMMAND = "BENCH_Command"
ALIVE_SIGNALS = ("AliveCounter",)
SEND_TIMEOUT_S = 0.005
SEND_ATTEMPTS = 3
# SocketCAN error frames (linux/can/error.h): class bits in the id, details in data
CAN_ERR_CRTL, CAN_ERR_BUSOFF, CAN_ERR_RESTARTED = 0x004, 0x040, 0x100
CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_CRTL_TX_PASSIVE = 0x10, 0x20
CAN_ERR_CRTL_RX_WARNING, CAN_ERR_CRTL_TX_WARNING = 0x04, 0x08
CAN_ERR_CRTL_RX_OVERFLOW = 0x01     # the controller's receive buffer overran: frames lost
ALIVE_MODULO = 16                   # the DBC's 4-bit alive counters
BUS_STATES = ("active", "error_passive", "bus_off")


@dataclass
class RawFrame:
    """A frame as received (or sent), kept whether or not it decoded."""

    host_t_s: float                # arrival (or send) on the host's monotonic clock
    arbitration_id: int
    is_extended_id: bool
    data: bytes
    direction: str
    decoded: bool
    interface_t_s: float | None = None   # the interface's own timestamp (python-can)
    error_frame: bool = False


@dataclass(frozen=True)
class Drained:
    """What a drain took (:meth:`CanGateway.drain`)."""

    frames: list[RawFrame]
    decoded: list[tuple[float, str, dict]]      # (host arrival, message, {signal: value})
    counters: dict[str, int]                     # the counters after the last of them


@dataclass
class CanCounters:
    frames: int = 0
    decoded: int = 0
    unknown_ids: int = 0
    wrong_dlc: int = 0
    decode_errors: int = 0
    counter_gaps: int = 0
    # frames the alive counters say never arrived: the counter's gap, plus the whole
    # turns of its 16 that the adapter's timestamps say passed (with no timestamps, a
    # lower bound: 16 or more of one message's frames read as fewer)
    frames_lost: int = 0
    stale_frames: int = 0       # alive counter not advanced: a repeat, no sign of life
    heartbeat_timeouts: int = 0
    receive_errors: int = 0
    consecutive_receive_errors: int = 0
    gateway_faults: int = 0
    error_frames: int = 0
    bus_off_events: int = 0
    error_passive_events: int = 0
    rx_overflows: int = 0       # error frames: the receive buffer overran (frames lost)
    sent: int = 0
    send_failures: int = 0
    consecutive_send_failures: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)

    def since(self, before: dict[str, int], now: dict[str, int] | None = None
              ) -> dict[str, int]:
        """What was counted after ``before`` (an earlier :meth:`as_dict`) until ``now``
        (a later one; default: this moment); the running ``consecutive_*`` counts as
        they are then."""
        now = self.as_dict() if now is None else now
        return {k: v if k.startswith("consecutive_") else v - before.get(k, 0)
                for k, v in now.items()}


@dataclass
class Latest:
    value: float
    host_t_s: float


# the heartbeat's State values (the DBC's VAL_ table: 0 boot, 1 ready, 2 fault)
GATEWAY_BOOT, GATEWAY_READY, GATEWAY_FAULT = 0, 1, 2


@dataclass
class GatewayState:
    values: dict[str, Latest] = field(default_factory=dict)   # bench channel -> latest
    heartbeat_t_s: float | None = None     # arrival of the last fresh heartbeat (host)
    stale_heartbeats: int = 0     # repeats with a frozen alive counter since that one
    gateway_state: int | None = None
    error_flags: int = 0
    error_flags_seen: int = 0     # latched OR of every heartbeat's flags since start
    # the gateway's heartbeat went from ready back to boot (a watchdog reset, a brown-out):
    # what it read and obeyed since is not the run's
    restarts: int = 0
    ack: dict[str, int] = field(default_factory=dict)
    pump_running: Latest | None = None    # the pump's feedback (PUMP_FEEDBACK), 1 or 0
    bus_state: str = "active"     # the bench adapter: active | error_passive | bus_off
    last_receive_error: str = ""
    last_send_error: str = ""


@dataclass(frozen=True)
class CanHealth:
    """What the interlocks need to know about the bench's own CAN path."""

    problem: str | None        # None: healthy
    cause: str = ""            # can_bus_off | can_error_passive | can_receive | can_send


def classify_error_frame(msg: can.Message) -> str:
    """'bus_off', 'error_passive', 'rx_overflow', 'error_warning' or 'other' (SocketCAN
    encoding)."""
    cls = msg.arbitration_id
    d = bytes(msg.data)
    if cls & CAN_ERR_BUSOFF:
        return "bus_off"
    if cls & CAN_ERR_CRTL and len(d) > 1:
        if d[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            return "error_passive"
        if d[1] & CAN_ERR_CRTL_RX_OVERFLOW:
            return "rx_overflow"
        if d[1] & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
            return "error_warning"
    return "other"


def signal_ranges(msg) -> tuple[tuple[str, float, float], ...]:
    """Each signal's [min|max] range the DBC declares (open ends infinite), with the
    1e-9 a decoded float may stray past it."""
    inf = float("inf")
    return tuple((s.name, -inf if s.minimum is None else s.minimum - 1e-9,
                  inf if s.maximum is None else s.maximum + 1e-9) for s in msg.signals)


def _in_range(ranges: tuple[tuple[str, float, float], ...], values: dict) -> bool:
    """Every decoded value inside its signal's range (``signal_ranges``: a heartbeat
    State of 7 in a 0..2 signal is corruption, not a gateway state)."""
    for name, lo, hi in ranges:
        v = values.get(name)
        if v is not None and not lo <= v <= hi:
            return False
    return True


def bus_kwargs(cfg: CanConfig) -> dict[str, Any]:
    """The arguments of ``can.Bus``: interface, channel, bitrate, receive_own_messages and
    the ``[can.bus]`` table passed through unchanged (fd, data_bitrate, app_name, serial,
    tty_baudrate, index, ... as the interface documents them)."""
    kw: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel,
                          "receive_own_messages": cfg.receive_own_messages}
    if cfg.interface not in ("virtual", "socketcan"):   # socketcan: set with `ip link`
        kw["bitrate"] = cfg.bitrate
    kw.update(cfg.bus)
    return kw


def open_bus(cfg: CanConfig) -> can.BusABC:
    try:
        return can.Bus(**bus_kwargs(cfg))
    except Exception as e:
        raise CanGatewayError(f"CAN interface {cfg.interface!r} channel {cfg.channel!r} "
                              f"cannot be opened: {type(e).__name__}: {e}") from None


class CanGateway:
    def __init__(self, cfg: CanConfig, origin: str = "rig config",
                 bus: can.BusABC | None = None, max_frames: int = 2_000_000,
                 clock: Callable[[], float] = time.monotonic, own_bus: bool = False):
        self.cfg = cfg
        self.clock = clock
        self.db, self.dbc_bytes = read_dbc(cfg.dbc)
        self.mapping = check_map(self.db, cfg.map, origin)
        self.flag_names = error_flag_names(self.db)     # its heartbeat's ErrorFlags bits
        fb = pump_feedback(self.db)
        self._pump_fb_id = None if fb is None else fb.frame_id
        # how long the pump's feedback may take to come (its message's data timeout)
        self.pump_feedback_timeout_s = None if fb is None else \
            data_timeout_s(fb, cfg.heartbeat_timeout_s)
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self._ranges_by_id = {fid: signal_ranges(m) for fid, m in self._by_id.items()}
        self._cycle_by_id = {fid: stated_cycle_s(m) for fid, m in self._by_id.items()}
        self._map_by_id: dict[int, list[tuple[str, str]]] = {}
        for chan, (fid, sig) in self.mapping.items():
            self._map_by_id.setdefault(fid, []).append((chan, sig))
        # how old each channel's value may be before the gateway's data count as stopped
        self.data_timeout_s = {chan: data_timeout_s(self._by_id[fid], cfg.heartbeat_timeout_s)
                               for chan, (fid, _) in self.mapping.items()}
        # each channel's message cycle (s) where the DBC states one
        self.cycle_s = {chan: stated_cycle_s(self._by_id[fid])
                        for chan, (fid, _) in self.mapping.items()}
        self.bus = bus
        self._own_bus = bus is None or own_bus    # shut down on stop
        self.counters = CanCounters()
        self.state = GatewayState()
        self._alive: dict[int, int] = {}
        self._alive_t: dict[int, float | None] = {}   # adapter time of each id's last one
        self._frames: deque[RawFrame] = deque(maxlen=max_frames)
        self._decoded: deque[tuple[float, str, dict]] = deque(maxlen=max_frames)
        # the reader thread's frames and counts against the recorder's drains (re-entrant:
        # an acknowledgement answers commands under it)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cmd = {"KnockRequest": 0, "PumpEnable": 0, "Dump": 0, "Counter": 0}
        # BENCH_Command counters sent and not yet echoed in GW_CommandAck -> send time
        self._unanswered: dict[int, float] = {}
        self._cmd_msg = self.db.get_message_by_name(COMMAND)
        self._last_cmd_t: float | None = None
        self._in_timeout = False

    # -- lifecycle ------------------------------------------------------------------
    def start(self) -> None:
        if self.bus is None:
            self.bus = open_bus(self.cfg)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="prvbench-can-reader",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        if self._own_bus and self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    def __enter__(self) -> CanGateway:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- receiving ------------------------------------------------------------------
    def _run(self) -> None:
        c = self.counters
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.02)
            except Exception as e:       # a driver error must not end the reader
                c.receive_errors += 1
                c.consecutive_receive_errors += 1
                self.state.last_receive_error = f"{type(e).__name__}: {e}"
                time.sleep(0.01)
                continue
            c.consecutive_receive_errors = 0
            if msg is None:
                continue
            try:
                self.handle(msg)
            except Exception:            # never die on a frame, whatever is in it
                c.decode_errors += 1

    def handle(self, msg: can.Message) -> None:
        """Decode one frame, update values and counters, keep the raw frame: all under
        the lock a drain takes, so the counters a drain returns count exactly the frames
        it returns."""
        with self._lock:
            self._handle(msg)

    def _handle(self, msg: can.Message) -> None:
        c = self.counters
        arrival = self.clock()
        c.frames += 1
        data = bytes(msg.data)
        fid = msg.arbitration_id
        iface_t = float(msg.timestamp) if msg.timestamp else None
        if msg.is_error_frame:
            self._on_error_frame(msg)
            self._frames.append(RawFrame(arrival, fid, bool(msg.is_extended_id), data,
                                         "rx", False, iface_t, True))
            return
        ok = False
        m = self._by_id.get(fid) if not msg.is_extended_id else None
        if m is None:
            c.unknown_ids += 1
        elif len(data) != m.length:
            c.wrong_dlc += 1
        else:
            try:
                sig = m.decode(data, decode_choices=False)
                ok = _in_range(self._ranges_by_id[fid], sig)
            except Exception:
                ok = False
            if not ok:     # undecodable, or a value outside the DBC's range: not state
                c.decode_errors += 1
        self._frames.append(RawFrame(arrival, fid, bool(msg.is_extended_id), data, "rx",
                                     ok, iface_t))
        if ok:   # numbers only: decoded with decode_choices off
            self._decoded.append((arrival, m.name, sig))
        if ok:
            c.decoded += 1
            self._on_decoded(fid, m.name, sig, arrival, iface_t)

    def _lost(self, fid: int, cnt: int, prev: int, iface_t: float | None) -> int:
        """Frames of one message lost between alive counts ``prev`` and ``cnt``: the
        counter's gap, plus 16 for each whole turn of the counter the time since the last
        frame holds (its DBC cycle; the adapter's timestamps only, since frames reach the
        host in bursts). A repeat (cnt == prev) is not a loss: it never comes here."""
        gap = (cnt - prev - 1) % ALIVE_MODULO
        cycle, t0 = self._cycle_by_id.get(fid), self._alive_t.get(fid)
        if cycle is None or t0 is None or iface_t is None or not iface_t > t0:
            return gap
        periods = (iface_t - t0) / cycle        # frames due since the last: lost + 1
        turns = round((periods - 1 - gap) / ALIVE_MODULO)
        return gap + ALIVE_MODULO * max(0, turns)

    def _on_error_frame(self, msg: can.Message) -> None:
        c = self.counters
        c.error_frames += 1
        kind = classify_error_frame(msg)
        if kind == "bus_off":
            c.bus_off_events += 1
            self.state.bus_state = "bus_off"
        elif kind == "error_passive":
            c.error_passive_events += 1
            if self.state.bus_state != "bus_off":
                self.state.bus_state = "error_passive"
        elif kind == "rx_overflow":
            c.rx_overflows += 1
        elif msg.arbitration_id & CAN_ERR_RESTARTED:
            self.state.bus_state = "active"

    def _on_decoded(self, fid: int, name: str, sig: dict, t: float,
                    iface_t: float | None = None) -> None:
        st = self.state
        if name == HEARTBEAT and st.gateway_state == GATEWAY_READY and \
                int(sig["State"]) == GATEWAY_BOOT:
            st.restarts += 1
            self._alive.clear()     # its counters start again from 0: no frames were lost
        if "AliveCounter" in sig:
            cnt = int(sig["AliveCounter"])
            prev = self._alive.get(fid)
            if prev is not None and cnt == prev:
                # A hung gateway whose controller repeats its last frames (hardware
                # cyclic transmission) sends them on, counter frozen: neither a
                # heartbeat nor a value, or the heartbeat interlock would never trip.
                self.counters.stale_frames += 1
                if name == HEARTBEAT:
                    st.stale_heartbeats += 1
                return
            if prev is not None and (cnt - prev) % ALIVE_MODULO != 1:
                self.counters.counter_gaps += 1
                self.counters.frames_lost += self._lost(fid, cnt, prev, iface_t)
            self._alive[fid] = cnt
            self._alive_t[fid] = iface_t
        if name == HEARTBEAT:
            st.stale_heartbeats = 0
            st.heartbeat_t_s = t
            st.gateway_state = int(sig["State"])
            st.error_flags = int(sig["ErrorFlags"])
            st.error_flags_seen |= st.error_flags
            if st.gateway_state == GATEWAY_FAULT or st.error_flags:
                self.counters.gateway_faults += 1
            self._in_timeout = False
        elif name == "GW_CommandAck":
            st.ack = {k: int(v) for k, v in sig.items()}
            self._answered(int(sig.get("Counter", -1)))
        if fid == self._pump_fb_id:
            st.pump_running = Latest(float(sig[PUMP_FEEDBACK[1]]), t)
        for chan, s in self._map_by_id.get(fid, ()):
            st.values[chan] = Latest(float(sig[s]), t)

    @property
    def pump_feedback_name(self) -> str:
        return ".".join(PUMP_FEEDBACK)

    def pump_running_since(self, t_s: float) -> bool | None:
        """What the pump's feedback said in its last frame that arrived at or after
        ``t_s`` (host clock): running or not; None when none came since (or the DBC has
        no feedback: ``pump_feedback_timeout_s`` is None then)."""
        fb = self.state.pump_running
        if fb is None or fb.host_t_s < t_s:
            return None
        return fb.value >= 0.5

    def check_heartbeat(self, now_s: float | None = None) -> bool:
        """True if a heartbeat *arrived* within the timeout before ``now_s`` (host
        monotonic clock; default: now); counts each outage once."""
        now = self.clock() if now_s is None else now_s
        hb = self.state.heartbeat_t_s
        alive = hb is not None and now - hb <= self.cfg.heartbeat_timeout_s
        if not alive and hb is not None and not self._in_timeout:
            self.counters.heartbeat_timeouts += 1
            self._in_timeout = True
        return alive

    def health(self) -> CanHealth:
        """The bench adapter's own state: bus-off or error-passive (from error frames or
        the interface's state), runs of receive errors or of failed sends."""
        c, st = self.counters, self.state
        adapter = self._adapter_state()
        if BUS_STATES.index(adapter) > BUS_STATES.index(st.bus_state):
            st.bus_state = adapter       # only worse: error frames may know more
        if st.bus_state == "bus_off":
            return CanHealth("the bench's CAN adapter is bus-off (error frames: "
                             f"{c.error_frames})", "can_bus_off")
        if st.bus_state == "error_passive":
            return CanHealth("the bench's CAN adapter is error-passive (error frames: "
                             f"{c.error_frames})", "can_error_passive")
        if c.consecutive_receive_errors >= self.cfg.max_receive_errors:
            return CanHealth(f"{c.consecutive_receive_errors} CAN receive errors in a row "
                             f"(adapter unplugged or down?): {st.last_receive_error}",
                             "can_receive")
        if c.consecutive_send_failures >= self.cfg.max_send_failures:
            return CanHealth(f"{c.consecutive_send_failures} CAN sends failed in a row: "
                             f"{st.last_send_error}", "can_send")
        return CanHealth(None)

    def _adapter_state(self) -> str:
        if self.bus is None:
            return "active"
        try:
            s = self.bus.state
        except (NotImplementedError, AttributeError, can.CanError, OSError):
            return "active"   # the interface cannot say; error frames still can
        return {can.BusState.ERROR: "bus_off", can.BusState.PASSIVE: "error_passive"}.get(
            s, "active")

    def drain(self) -> Drained:
        """Every raw frame and decoded row since the last drain, and the counters as
        they stood after the last of them, in one step: a recording's CAN counts are
        the difference of two drains' counters, so they count the frames it holds (its
        first frames came before it opened; counts taken at its opening missed them)."""
        with self._lock:
            out = Drained(list(self._frames), list(self._decoded), self.counters.as_dict())
            self._frames.clear()
            self._decoded.clear()
        return out

    def value(self, channel: str) -> float | None:
        v = self.state.values.get(channel)
        return None if v is None else v.value

    def latest(self) -> dict[str, tuple[float, float]]:
        """Every mapped channel's last value and its age (s, host clock)."""
        now = self.clock()
        return {ch: (v.value, now - v.host_t_s) for ch, v in list(self.state.values.items())}

    # -- sending --------------------------------------------------------------------
    def command(self, *, knock: bool | None = None, pump: bool | None = None,
                dump: bool | None = None) -> bool:
        """Change BENCH_Command bits and send it now; False if the send failed."""
        for key, val in (("KnockRequest", knock), ("PumpEnable", pump), ("Dump", dump)):
            if val is not None:
                self._cmd[key] = int(bool(val))
        return self._send_command()

    def service(self) -> None:
        """Send the periodic BENCH_Command (10 Hz of host time) when due; once per chunk."""
        now = self.clock()
        if self._last_cmd_t is None or now - self._last_cmd_t >= 0.1:
            self._send_command()

    def _send_command(self) -> bool:
        """Send with a short timeout, retried; a failure is counted, never raised (the
        interlocks act on a run of them)."""
        self._cmd["Counter"] = (self._cmd["Counter"] + 1) % 16
        data = self._cmd_msg.encode(self._cmd)
        now = self.clock()
        frame = can.Message(arbitration_id=self._cmd_msg.frame_id, is_extended_id=False,
                            data=data, timestamp=now)
        c = self.counters
        self._last_cmd_t = now
        for attempt in range(SEND_ATTEMPTS):
            try:
                self.bus.send(frame, timeout=SEND_TIMEOUT_S)
                break
            except Exception as e:       # can.CanOperationError, OSError: buffer full
                self.state.last_send_error = f"{type(e).__name__}: {e}"
                if attempt == SEND_ATTEMPTS - 1:
                    c.send_failures += 1
                    c.consecutive_send_failures += 1
                    return False
                time.sleep(SEND_TIMEOUT_S)
        with self._lock:
            c.sent += 1
            c.consecutive_send_failures = 0
            self._frames.append(RawFrame(now, frame.arbitration_id, False, bytes(data), "tx",
                                         True, now))
            self._unanswered[self._cmd["Counter"]] = now
        return True

    def _answered(self, counter: int) -> None:
        """The gateway echoed command ``counter``: it and every command sent before it
        are answered (an echo of one not outstanding, a repeat, answers nothing)."""
        with self._lock:
            sent = self._unanswered.get(counter)
            if sent is not None:
                self._unanswered = {k: t for k, t in self._unanswered.items() if t > sent}

    def unanswered_s(self, now_s: float | None = None) -> float | None:
        """How long the oldest command the gateway has not echoed has waited (host
        clock), or None when every one sent is answered."""
        now = self.clock() if now_s is None else now_s
        with self._lock:
            oldest = min(self._unanswered.values(), default=None)
        return None if oldest is None else now - oldest


def play_log(path: str, cfg: CanConfig, realtime: bool = False) -> int:
    """Play a .asc/.blf/... log (python-can LogReader + MessageSync) onto the configured
    virtual bus, exactly as live frames arrive; returns the frames sent.

    ``realtime`` keeps the log's own timing; otherwise frames follow each other with no
    gap (the frames keep their logged timestamps either way)."""
    bus = can.Bus(interface="virtual", channel=cfg.channel, preserve_timestamps=True)
    n = 0
    try:
        reader = can.LogReader(path)
        msgs = can.MessageSync(reader, timestamps=realtime, gap=0.0)
        for msg in msgs:
            bus.send(msg)
            n += 1
    finally:
        bus.shutdown()
    return n
