"""Errors of the recordings room, and the first check every file gets."""

from pathlib import Path

MAGIC = b"\x89MCAP0\r\n"


class RecordingError(Exception):
    """A recording cannot be read or written; the message names the file and the problem."""


def require_mcap_file(path: Path) -> None:
    """The file exists, is not empty and starts with the MCAP magic, or RecordingError."""
    try:
        size = path.stat().st_size
    except OSError as e:
        raise RecordingError(f"{path}: cannot open recording ({e.strerror})") from None
    if size == 0:
        raise RecordingError(f"{path}: empty file, not an MCAP recording")
    with path.open("rb") as fh:
        if fh.read(len(MAGIC)) != MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (bad magic bytes)")
