"""Errors of the recordings room, and the first check every file gets."""

from pathlib import Path

from prvbench.errors import PrvbenchError

MAGIC = b"\x89MCAP0\r\n"


class RecordingError(PrvbenchError):
    """A recording cannot be read or written; the message names the file and the problem."""


def not_a_recording(path: Path) -> bool:
    """A file that is no recording, whole or damaged: not named .mcap and not starting
    with the MCAP magic (a run's run.json or .rrd in a shell glob of its folder). A
    missing file or a folder is not judged here (the caller says "not found")."""
    if path.suffix.lower() == ".mcap" or not path.is_file():
        return False
    try:
        with path.open("rb") as fh:
            return fh.read(len(MAGIC)) != MAGIC
    except OSError:
        return False


# a Rerun .rrd file's first bytes (its stream header: "RRF" and a version, "RRF2" from
# the rerun-sdk this project uses)
RRD_MAGIC = b"RRF"


def require_mcap_file(path: Path) -> None:
    """The file exists, is not empty and starts with the MCAP magic, or RecordingError."""
    if path.is_dir():
        raise RecordingError(f"{path}: is a folder; expected an .mcap recording"
                             f"{_in_folder(path)} (`prvbench report` and `prvbench "
                             "catalogue ingest` take a folder of recordings)")
    try:
        size = path.stat().st_size
    except OSError as e:
        raise RecordingError(f"{path}: cannot open recording ({e.strerror})") from None
    if size == 0:
        raise RecordingError(f"{path}: empty file, not an MCAP recording")
    with path.open("rb") as fh:
        head = fh.read(len(MAGIC))
    if head != MAGIC:
        raise RecordingError(f"{path}: not an MCAP file (bad magic bytes)" + (
            ": a Rerun recording (.rrd), not a prvbench one; open it with `rerun "
            f"{path}` or serve it with `prvbench replay {path} --serve`"
            if head.startswith(RRD_MAGIC) else ""))


def _in_folder(folder: Path) -> str:
    """What a folder given for a recording holds that was likely meant: its first
    recording, how many, and a run's Rerun file (what `prvbench replay` serves)."""
    try:
        mcaps = sorted(folder.glob("*.mcap"))
        rrds = sorted(folder.glob("*.rrd"))
    except OSError:
        return ""
    said = [f"such as {mcaps[0]} (1 of {len(mcaps)} in it)"] if mcaps else []
    said += [f"the run's Rerun file is {rrds[0]}"] if rrds else []
    return f": {'; '.join(said)}" if said else ""
