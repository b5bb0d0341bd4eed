"""The DBC and the bench-channel map, loaded and checked together."""

from __future__ import annotations

import difflib
from pathlib import Path

from drivers.errors import CanGatewayError, ConfigError
from prvbench.names import unit_is_one_of, units_of_name
from recordings.dbc import parse_dbc

# a stopped sender is one silent for this many of its cycles (the heartbeat's own
# ratio: a 0.35 s timeout on its 100 ms cycle)
DATA_TIMEOUT_CYCLES = 3.5
# what the simulated gateway sends cyclically, each at its DBC cycle time (so a DBC for
# the simulated rig must state them)
SIM_GATEWAY_CYCLIC = ("GW_Pressures", "GW_Displacements", "GW_Heartbeat", "GW_Aux")
HEARTBEAT = "GW_Heartbeat"      # the gateway's sign of life
# the pump's feedback (its contactor's auxiliary contact): what confirms the safe state's
# "pump off" on the plant, not only on the outputs written
PUMP_FEEDBACK = ("GW_Aux", "PumpRunning")
# a heartbeat timeout shorter than this many of its cycles trips on one late frame ...
HEARTBEAT_MIN_CYCLES = 2.0
# ... and one longer than this many lets the gateway (and its readings, whose data timeout
# is the heartbeat's) go silent for that long untripped (assumed: 1 s on a 100 ms cycle)
HEARTBEAT_MAX_CYCLES = 10.0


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


# The share of a bus the DBC's cyclic frames may take before the lowest-priority ones
# are delayed past their cycle (a common CAN design limit; assumed, not a standard's).
BUS_LOAD_WARN = 0.8


def frame_bits(length: int, extended: bool = False) -> int:
    """Bits a classic CAN data frame of ``length`` bytes takes on the bus at worst:
    SOF, arbitration, control, data, CRC, ACK, EOF and the 3-bit intermission, plus the
    most stuff bits its stuffed part can need (Davis et al., Real-Time Systems 35, 2007:
    frame 8n + 47 bits standard, 8n + 67 extended; stuffed 34 + 8n or 54 + 8n bits,
    one stuff bit per 4 at worst)."""
    fixed, stuffed = (67, 54) if extended else (47, 34)
    return 8 * length + fixed + (stuffed + 8 * length - 1) // 4


def bus_load(db, bitrate: int) -> tuple[float, list[tuple[str, float]]]:
    """(share of ``bitrate`` the DBC's cyclic messages take at worst, [(message, bits per
    second)] largest first). A message over 8 bytes (CAN FD) is counted as classic bits
    at the nominal rate: an upper bound."""
    per = []
    for m in db.messages:
        cycle = stated_cycle_s(m)
        if cycle is not None:
            per.append((m.name, frame_bits(m.length, bool(m.is_extended_frame)) / cycle))
    per.sort(key=lambda x: -x[1])
    return sum(b for _, b in per) / bitrate, per


def check_bus_load(db, bitrate: int, origin: str) -> float:
    """The share the cyclic messages take; a DBC whose frames cannot all fit the bus at
    ``bitrate`` is refused: its lowest-priority messages would never go out on time (the
    bench's own commands among them)."""
    load, per = bus_load(db, bitrate)
    if load > 1.0:
        top = ", ".join(f"{n} {b / 1e3:.0f} kbit/s" for n, b in per[:3])
        raise ConfigError(f"{origin}: can.bitrate: the DBC's cyclic messages need "
                          f"{load * bitrate / 1e3:.0f} kbit/s at worst ({100 * load:.0f} % of "
                          f"{bitrate / 1e3:g} kbit/s: {top}); the bus cannot carry them, so "
                          "the gateway's frames would arrive late or not at all")
    return load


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


def error_flag_names(db) -> dict[int, str]:
    """Bit -> name of the heartbeat's ErrorFlags, as the DBC's comment on the signal
    states them ("bit0 bus-off, bit1 sensor fault, ..."): the DBC is their one
    definition; a bit it does not name is said as "bit N"."""
    import re

    try:
        sig = db.get_message_by_name(HEARTBEAT).get_signal_by_name("ErrorFlags")
    except KeyError:
        return {}
    return {int(b): name.strip() for b, name in
            re.findall(r"bit\s*(\d+)\s*[:=]?\s*([^,;]+)", sig.comment or "")}


def said_flags(flags: int, names: dict[int, str]) -> str:
    """``flags`` as the names of its set bits: 'sensor fault, over-pressure'."""
    return ", ".join(names.get(b, f"bit {b}") for b in range(flags.bit_length())
                     if flags >> b & 1)


def pump_feedback(db):
    """The DBC's message and signal of the pump's feedback (PUMP_FEEDBACK), or None when
    it has none (then a stop cannot be confirmed, and the bench says so)."""
    try:
        msg = db.get_message_by_name(PUMP_FEEDBACK[0])
        msg.get_signal_by_name(PUMP_FEEDBACK[1])
    except KeyError:
        return None
    return msg


# what the interlocks read from every heartbeat (drivers/can_gateway.py)
HEARTBEAT_SIGNALS = ("State", "ErrorFlags", "AliveCounter")


def check_heartbeat(db, timeout_s: float, dbc_name: str, origin: str) -> None:
    """ConfigError when the DBC has no heartbeat, one without a signal the interlocks read
    (a heartbeat without ErrorFlags was decoded up to the missing signal, its arrival
    counted, the gateway's fault state never read, and runs read PASS), or when
    ``can.heartbeat_timeout_s`` is shorter than HEARTBEAT_MIN_CYCLES of its DBC cycle
    (every run would trip on a frame a little late) or longer than HEARTBEAT_MAX_CYCLES
    (a timeout raised to stop nuisance trips: 30 s was taken, 300 heartbeats missed
    before the interlock tripped)."""
    try:
        msg = db.get_message_by_name(HEARTBEAT)
    except KeyError:
        raise ConfigError(f"{origin}: can.dbc: {dbc_name}: no message {HEARTBEAT}: the "
                          "interlocks need the gateway's heartbeat") from None
    have = {sg.name for sg in msg.signals}
    missing = [n for n in HEARTBEAT_SIGNALS if n not in have]
    if missing:
        raise ConfigError(f"{origin}: can.dbc: {dbc_name}: {HEARTBEAT} has no "
                          f"{', '.join(missing)}: the interlocks read the gateway's state, "
                          f"error flags and alive counter from it "
                          f"({', '.join(HEARTBEAT_SIGNALS)})")
    cycle = stated_cycle_s(msg)
    if cycle is None:
        return
    if timeout_s < HEARTBEAT_MIN_CYCLES * cycle:
        raise ConfigError(f"{origin}: can.heartbeat_timeout_s: {timeout_s:g} s is shorter "
                          f"than {HEARTBEAT_MIN_CYCLES:g} cycles of the gateway's heartbeat "
                          f"({HEARTBEAT} every {cycle:g} s in the DBC): every run would "
                          "trip on one late frame")
    if timeout_s > HEARTBEAT_MAX_CYCLES * cycle:
        raise ConfigError(f"{origin}: can.heartbeat_timeout_s: {timeout_s:g} s is longer "
                          f"than {HEARTBEAT_MAX_CYCLES:g} cycles of the gateway's heartbeat "
                          f"({HEARTBEAT} every {cycle:g} s in the DBC): a gateway silent "
                          f"that long, its readings as old, would not trip the interlock; "
                          f"at most {HEARTBEAT_MAX_CYCLES * cycle:g} s")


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
        # a signal of another quantity (oil_temp_degc mapped to the flow) has no drift
        # check to catch it when no DAQ channel reads the same: its unit must be the name's
        unit = (msg.get_signal_by_name(sig).unit or "").strip()
        allowed = units_of_name(chan)
        if unit and allowed and not unit_is_one_of(unit, allowed):
            raise ConfigError(f"{origin}: can.map.{chan}: {ref} is in {unit} (the DBC), the "
                              f"channel in {allowed[0]}: a signal of another quantity")
        out[chan] = (msg.frame_id, sig)
    return out
