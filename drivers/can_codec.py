"""The DBC and the bench-channel map, loaded and checked together."""

from __future__ import annotations

import difflib
from pathlib import Path

from drivers.errors import CanGatewayError, ConfigError
from recordings.dbc import parse_dbc

# a stopped sender is one silent for this many of its cycles (the heartbeat's own
# ratio: a 0.35 s timeout on its 100 ms cycle)
DATA_TIMEOUT_CYCLES = 3.5
# what the simulated gateway sends cyclically, each at its DBC cycle time (so a DBC for
# the simulated rig must state them)
SIM_GATEWAY_CYCLIC = ("GW_Pressures", "GW_Displacements", "GW_Heartbeat", "GW_Aux")
HEARTBEAT = "GW_Heartbeat"      # the gateway's sign of life
# a heartbeat timeout shorter than this many of its cycles trips on one late frame
HEARTBEAT_MIN_CYCLES = 2.0


def read_dbc(path: Path):
    """The DBC at ``path`` parsed, and the bytes it was parsed from (a recording keeps
    those bytes, so its frames decode later with exactly this database)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise CanGatewayError(f"{path}: DBC file not found") from None
    except OSError as e:
        raise CanGatewayError(f"{path}: cannot read DBC ({e.strerror})") from None
    try:
        return parse_dbc(data), data
    except Exception as e:
        raise CanGatewayError(f"{path}: cannot load DBC ({type(e).__name__}: {e})") from None


def load_dbc(path: Path):
    return read_dbc(path)[0]


def stated_cycle_s(msg) -> float | None:
    """The message's period (s) as its DBC states it (GenMsgCycleTime, ms); None when
    it states none."""
    ms = getattr(msg, "cycle_time", None)
    return ms / 1e3 if ms and ms > 0 else None


def cycle_time_s(msg, dbc: Path | str = "the DBC") -> float:
    """A cyclic message's period (s): one the DBC must state."""
    cycle = stated_cycle_s(msg)
    if cycle is None:
        raise CanGatewayError(f"{dbc}: {msg.name}: no GenMsgCycleTime (ms): a cyclic "
                              "message needs the period it is sent at")
    return cycle


def data_timeout_s(msg, heartbeat_timeout_s: float) -> float:
    """How old a value of ``msg`` may be before its sender counts as stopped: the
    heartbeat timeout, or DATA_TIMEOUT_CYCLES of the message's own cycle when that is
    longer (a slow message is not stopped for being slow)."""
    cycle = stated_cycle_s(msg)
    return heartbeat_timeout_s if cycle is None else \
        max(heartbeat_timeout_s, DATA_TIMEOUT_CYCLES * cycle)


def check_heartbeat_timeout(db, timeout_s: float, origin: str) -> None:
    """ConfigError when ``can.heartbeat_timeout_s`` is shorter than HEARTBEAT_MIN_CYCLES
    of the heartbeat's DBC cycle: every run would trip on a frame a little late."""
    try:
        msg = db.get_message_by_name(HEARTBEAT)
    except KeyError:
        return
    cycle = stated_cycle_s(msg)
    if cycle is not None and timeout_s < HEARTBEAT_MIN_CYCLES * cycle:
        raise ConfigError(f"{origin}: can.heartbeat_timeout_s: {timeout_s:g} s is shorter "
                          f"than {HEARTBEAT_MIN_CYCLES:g} cycles of the gateway's heartbeat "
                          f"({HEARTBEAT} every {cycle:g} s in the DBC): every run would "
                          "trip on one late frame")


def check_map(db, mapping: dict[str, str], origin: str) -> dict[str, tuple[int, str]]:
    """bench channel -> (frame id, signal); every entry must exist in the DBC."""
    out = {}
    for chan, ref in mapping.items():
        msg_name, sig = ref.split(".")
        try:
            msg = db.get_message_by_name(msg_name)
        except KeyError:
            close = difflib.get_close_matches(msg_name, [m.name for m in db.messages], n=1)
            raise ConfigError(f"{origin}: can.map.{chan}: message {msg_name!r} is not in the "
                              "DBC" + (f"; did you mean {close[0]!r}?" if close else "")
                              ) from None
        names = [s.name for s in msg.signals]
        if sig not in names:
            close = difflib.get_close_matches(sig, names, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f" ({', '.join(names)})"
            raise ConfigError(f"{origin}: can.map.{chan}: signal {sig!r} is not in message "
                              f"{msg_name}{hint}") from None
        out[chan] = (msg.frame_id, sig)
    return out
