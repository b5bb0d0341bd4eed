"""A CAN database from the bytes of a DBC file: one reading for the gateway that decodes
with it and for a recording that keeps those bytes (FORMAT.md, Attachments)."""

from __future__ import annotations

import functools

from recordings.schemas import DBC_ENCODING


@functools.lru_cache(maxsize=16)
def parse_dbc(data: bytes):
    """``data`` (a DBC file's bytes) as a cantools database; cantools' errors pass.

    One parse per distinct DBC: a run read the same file four times (its config check,
    the device check, the simulated gateway, the bench's gateway) and every recording
    opened parsed its attached copy again (4 ms a parse on this machine when idle; in the
    test suite, 11 s of its CPU).
    The database is shared, so nothing may change it: prvbench only reads it (encode,
    decode, look-ups), from any thread."""
    import cantools

    return cantools.database.load_string(data.decode(DBC_ENCODING), database_format="dbc")


__all__ = ["parse_dbc"]
