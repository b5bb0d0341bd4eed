"""A CAN database from the bytes of a DBC file: one reading for the gateway that decodes
with it and for a recording that keeps those bytes (FORMAT.md, Attachments)."""

from __future__ import annotations

from recordings.schemas import DBC_ENCODING


def parse_dbc(data: bytes):
    """``data`` (a DBC file's bytes) as a cantools database; cantools' errors pass."""
    import cantools

    return cantools.database.load_string(data.decode(DBC_ENCODING), database_format="dbc")


__all__ = ["parse_dbc"]
