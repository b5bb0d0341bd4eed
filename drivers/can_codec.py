"""The DBC and the bench-channel map, loaded and checked together."""

from __future__ import annotations

import difflib
from pathlib import Path

import cantools

from drivers.errors import CanGatewayError, ConfigError


def load_dbc(path: Path):
    try:
        return cantools.database.load_file(str(path))
    except FileNotFoundError:
        raise CanGatewayError(f"{path}: DBC file not found") from None
    except Exception as e:
        raise CanGatewayError(f"{path}: cannot load DBC ({type(e).__name__}: {e})") from None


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
