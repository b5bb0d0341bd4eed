"""The bench side of the CAN gateway: a python-can Bus from config, the DBC (cantools)
mapped to bench channels, a background reader that never dies on a bad frame, fault
counters, every raw frame kept for the recording, and the BENCH_Command sender.

python-can's Notifier thread stops on a receive exception; this reader is its own
thread and guards every receive and every decode, counting what went wrong instead.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import can

from drivers.can_codec import check_map, load_dbc
from drivers.config import CanConfig
from drivers.errors import CanGatewayError

HEARTBEAT = "GW_Heartbeat"
COMMAND = "BENCH_Command"
ALIVE_SIGNALS = ("AliveCounter",)


@dataclass
class RawFrame:
    """A frame as received (or sent), kept whether or not it decoded."""

    t_s: float
    arbitration_id: int
    is_extended_id: bool
    data: bytes
    direction: str
    decoded: bool


@dataclass
class CanCounters:
    frames: int = 0
    decoded: int = 0
    unknown_ids: int = 0
    wrong_dlc: int = 0
    decode_errors: int = 0
    counter_gaps: int = 0
    heartbeat_timeouts: int = 0
    receive_errors: int = 0
    gateway_faults: int = 0
    sent: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class Latest:
    value: float
    t_s: float


@dataclass
class GatewayState:
    values: dict[str, Latest] = field(default_factory=dict)   # bench channel -> latest
    heartbeat_t_s: float | None = None
    gateway_state: int | None = None
    error_flags: int = 0
    error_flags_seen: int = 0     # latched OR of every heartbeat's flags since start
    ack: dict[str, int] = field(default_factory=dict)


def _in_range(msg, values: dict) -> bool:
    """Every decoded value inside the [min|max] range the DBC declares for its signal (a
    heartbeat State of 7 in a 0..2 signal is corruption, not a gateway state)."""
    for s in msg.signals:
        v = values.get(s.name)
        if v is None:
            continue
        lo, hi = s.minimum, s.maximum
        if (lo is not None and v < lo - 1e-9) or (hi is not None and v > hi + 1e-9):
            return False
    return True


def open_bus(cfg: CanConfig) -> can.BusABC:
    kw: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel}
    if cfg.interface != "virtual":
        kw["bitrate"] = cfg.bitrate
    try:
        return can.Bus(**kw)
    except Exception as e:
        raise CanGatewayError(f"CAN interface {cfg.interface!r} channel {cfg.channel!r} "
                              f"cannot be opened: {type(e).__name__}: {e}") from None


class CanGateway:
    def __init__(self, cfg: CanConfig, origin: str = "rig config",
                 bus: can.BusABC | None = None, max_frames: int = 2_000_000):
        self.cfg = cfg
        self.db = load_dbc(cfg.dbc)
        self.mapping = check_map(self.db, cfg.map, origin)
        self._by_id = {m.frame_id: m for m in self.db.messages}
        self._map_by_id: dict[int, list[tuple[str, str]]] = {}
        for chan, (fid, sig) in self.mapping.items():
            self._map_by_id.setdefault(fid, []).append((chan, sig))
        self.bus = bus
        self._own_bus = bus is None
        self.counters = CanCounters()
        self.state = GatewayState()
        self._alive: dict[int, int] = {}
        self._frames: deque[RawFrame] = deque(maxlen=max_frames)
        self._decoded: deque[tuple[float, str, dict]] = deque(maxlen=max_frames)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cmd = {"KnockRequest": 0, "PumpEnable": 0, "Dump": 0, "Counter": 0}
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
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.02)
            except Exception:            # a driver error must not end the reader
                self.counters.receive_errors += 1
                time.sleep(0.01)
                continue
            if msg is None:
                continue
            try:
                self.handle(msg)
            except Exception:            # never die on a frame, whatever is in it
                self.counters.decode_errors += 1

    def handle(self, msg: can.Message) -> None:
        """Decode one frame, update values and counters, keep the raw frame."""
        c = self.counters
        c.frames += 1
        data = bytes(msg.data)
        fid = msg.arbitration_id
        ok = False
        m = self._by_id.get(fid) if not msg.is_extended_id and not msg.is_error_frame else None
        if m is None:
            c.unknown_ids += 1
        elif len(data) != m.length:
            c.wrong_dlc += 1
        else:
            try:
                sig = m.decode(data, decode_choices=False)
                ok = _in_range(m, sig)
            except Exception:
                ok = False
            if not ok:     # undecodable, or a value outside the DBC's range: not state
                c.decode_errors += 1
        t = float(msg.timestamp)
        with self._lock:   # the recorder drains from another thread
            self._frames.append(RawFrame(t, fid, bool(msg.is_extended_id), data, "rx", ok))
            if ok:   # numbers only: decoded with decode_choices off
                self._decoded.append((t, m.name, sig))
        if ok:
            c.decoded += 1
            self._on_decoded(fid, m.name, sig, t)

    def _on_decoded(self, fid: int, name: str, sig: dict, t: float) -> None:
        if "AliveCounter" in sig:
            cnt = int(sig["AliveCounter"])
            prev = self._alive.get(fid)
            if prev is not None and (cnt - prev) % 16 != 1:
                self.counters.counter_gaps += 1
            self._alive[fid] = cnt
        st = self.state
        if name == HEARTBEAT:
            st.heartbeat_t_s = t
            st.gateway_state = int(sig["State"])
            st.error_flags = int(sig["ErrorFlags"])
            st.error_flags_seen |= st.error_flags
            if st.gateway_state == 2:
                self.counters.gateway_faults += 1
            self._in_timeout = False
        elif name == "GW_CommandAck":
            st.ack = {k: int(v) for k, v in sig.items()}
        for chan, s in self._map_by_id.get(fid, ()):
            st.values[chan] = Latest(float(sig[s]), t)

    def check_heartbeat(self, now_s: float) -> bool:
        """True if a heartbeat arrived within the timeout before ``now_s`` (the frames'
        clock); counts each outage once."""
        hb = self.state.heartbeat_t_s
        alive = hb is not None and now_s - hb <= self.cfg.heartbeat_timeout_s
        if not alive and hb is not None and not self._in_timeout:
            self.counters.heartbeat_timeouts += 1
            self._in_timeout = True
        return alive

    def drain_frames(self) -> list[RawFrame]:
        """Every frame since the last drain (for the recording)."""
        with self._lock:
            out = list(self._frames)
            self._frames.clear()
        return out

    def drain_decoded(self) -> list[tuple[float, str, dict]]:
        """Every decoded frame's signals (t_s, message, {signal: value}) since the last
        drain (for the recording's /can/signals)."""
        with self._lock:
            out = list(self._decoded)
            self._decoded.clear()
        return out

    def value(self, channel: str) -> float | None:
        v = self.state.values.get(channel)
        return None if v is None else v.value

    # -- sending --------------------------------------------------------------------
    def command(self, now_s: float, *, knock: bool | None = None, pump: bool | None = None,
                dump: bool | None = None) -> None:
        """Change BENCH_Command bits and send it now (on change)."""
        for key, val in (("KnockRequest", knock), ("PumpEnable", pump), ("Dump", dump)):
            if val is not None:
                self._cmd[key] = int(bool(val))
        self._send_command(now_s)

    def service(self, now_s: float) -> None:
        """Send the periodic BENCH_Command (10 Hz) when due; call once per chunk."""
        if self._last_cmd_t is None or now_s - self._last_cmd_t >= 0.1:
            self._send_command(now_s)

    def _send_command(self, now_s: float) -> None:
        self._cmd["Counter"] = (self._cmd["Counter"] + 1) % 16
        data = self._cmd_msg.encode(self._cmd)
        frame = can.Message(arbitration_id=self._cmd_msg.frame_id, is_extended_id=False,
                            data=data, timestamp=now_s)
        try:
            self.bus.send(frame)
        except Exception as e:
            raise CanGatewayError(f"cannot send {COMMAND} on {self.cfg.interface}:"
                                  f"{self.cfg.channel}: {type(e).__name__}: {e}") from None
        self.counters.sent += 1
        self._last_cmd_t = now_s
        with self._lock:
            self._frames.append(RawFrame(now_s, frame.arbitration_id, False, bytes(data), "tx",
                                         True))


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
