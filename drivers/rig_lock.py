"""One run at a time on a real rig: an exclusive lock on its DAQ device and CAN bus.

A second ``prvbench run`` started on a rig already running (a second technician, a
script) would send its own BENCH_Command frames on the shared CAN bus and, on any error,
its safe command (pump off, dump open): the first run's pressure dumped mid-knock.
NI-DAQmx refuses a second task on reserved lines only when it starts; the CAN bus
refuses nothing. So a run on a physical backend holds an advisory lock (``flock``) on
each hardware resource it drives, taken before its preflight touches the device, and a
second run is refused naming who holds it. The kernel drops the lock when the holding
process ends, however it ends (a kill -9 leaves no stale lock). Simulated and replayed
rigs are each their process's own: they take none. Every run also holds its output
folder the same way (:func:`output_resource`), on any rig; that lock file is removed as
its run ends (a killed run's stays, harmless: a lock file is only locked by a process).
"""

from __future__ import annotations

import contextlib
import fcntl
import getpass
import json
import os
import stat
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from drivers.backends import BACKENDS
from drivers.config import RigConfig
from prvbench.errors import PrvbenchError
from prvbench.names import file_part


class RigBusyError(PrvbenchError):
    """The rig's hardware is held by another prvbench run (``key``, ``holder``: which
    resource and who holds it; empty when the lock itself could not be opened)."""

    def __init__(self, message: str, key: str = "", holder: str = ""):
        super().__init__(message)
        self.key, self.holder = key, holder

    @classmethod
    def held(cls, key: str, holder: str) -> RigBusyError:
        return cls(_in_use(key, holder, "refused before any output or CAN frame is sent"),
                   key, holder)

    def in_use(self, consequence: str) -> str:
        """Who holds which resource, and what this caller did about it."""
        return _in_use(self.key, self.holder, consequence)


def _in_use(key: str, holder: str, consequence: str) -> str:
    what = f"the {key}" if key.startswith(OUTPUT) else f"the rig's {key}"
    return (f"{what} is in use by another prvbench run ({holder}): {consequence}; "
            "wait for it to end or stop it")


OUTPUT = "output folder "


def output_resource(out: str | Path) -> str:
    """A run's output folder, held like hardware on every rig, simulated too: a second
    run into it (with --overwrite) removed the first one's recordings while it wrote
    them, and two runs started together wrote each other's files."""
    return OUTPUT + str(Path(out).resolve())


_HELD: dict[str, tuple[int, int]] = {}     # key -> (fd, depth): re-entrant in a process


def lock_dir() -> Path:
    """Where the locks live: one folder for every user of this machine (a rig is one
    piece of hardware whoever runs it)."""
    return Path(os.environ.get("PRVBENCH_LOCK_DIR") or Path(tempfile.gettempdir()) /
                "prvbench-rig-locks")


def resources(rig: RigConfig) -> list[str]:
    """The hardware a run on ``rig`` drives: its DAQ device and its CAN bus (none for a
    rig that is not physical)."""
    if not BACKENDS[rig.backend].physical:
        return []
    out = [f"daq {rig.backend} {rig.device}"]
    if rig.can is not None:
        out.append(f"can {rig.can.interface} {rig.can.channel}")
    return out


def _path(key: str) -> Path:
    return lock_dir() / (file_part(key) + ".lock")


def _holder(fd: int) -> str:
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError):
        return "another process"
    when = time.strftime("%H:%M:%S", time.localtime(info.get("since", 0)))
    return (f"pid {info.get('pid', '?')} of {info.get('user', '?')}, since {when}, "
            f"writing {info.get('out', '?')}")


def _same_file(fd: int, path: Path) -> bool:
    """Whether ``path`` is still the file ``fd`` has open (its last holder removes an
    output folder's lock file on release: a lock taken on the removed file locks
    nothing anyone else will open)."""
    try:
        a, b = os.fstat(fd), os.stat(path, follow_symlinks=False)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _acquire(key: str, out: str) -> None:
    if key in _HELD:
        fd, depth = _HELD[key]
        _HELD[key] = (fd, depth + 1)
        return
    for _ in range(100):          # a lock file removed under us: open the new one
        fd = _locked(key, out)
        if fd is not None:
            _HELD[key] = (fd, 1)
            return
    raise RigBusyError(f"the lock {_path(key)} was removed and made again 100 times while "
                       "it was taken: whether another run holds it is unknown")


def _locked(key: str, out: str) -> int | None:
    """The lock file of ``key`` opened and locked (its descriptor), None if it was
    removed between the open and the lock (take it again), or RigBusyError."""
    d = lock_dir()
    path = _path(key)
    try:
        d.mkdir(parents=True, exist_ok=True)
        if d.is_symlink() or not d.is_dir():
            raise OSError(f"{d} is not a folder of its own (a symlink?)")
        with contextlib.suppress(OSError):
            d.chmod(0o1777)                  # shared by every user, each owning its files
        # in a folder every user may write: never follow a planted symlink, and write
        # only into a plain file of this user's (a link to another file is not ours)
        nofollow = os.O_NOFOLLOW | os.O_NONBLOCK
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | nofollow, 0o666)
        except PermissionError:              # another user's file: flock needs no write
            fd = os.open(path, os.O_RDONLY | nofollow)
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            os.close(fd)
            raise OSError(f"{path} is not a plain lock file (a device, a fifo or a link)")
        if st.st_uid == os.geteuid():
            with contextlib.suppress(OSError):
                os.fchmod(fd, 0o666)         # past the umask: the next user may write it
    except OSError as e:
        raise RigBusyError(f"the rig's lock {path} cannot be made or opened ({e}): whether "
                           "another run holds the rig is unknown, so it is not touched "
                           "(PRVBENCH_LOCK_DIR names a writable folder for the locks)"
                           ) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(fd)
        os.close(fd)
        raise RigBusyError.held(key, holder) from None
    except OSError:
        os.close(fd)
        raise
    if not _same_file(fd, path):
        os.close(fd)
        return None
    with contextlib.suppress(OSError):       # who holds it, for the next one refused
        if os.fstat(fd).st_uid != os.geteuid():
            raise OSError("another user's file: not written")
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "user": getpass.getuser(),
                                  "since": time.time(), "out": out}).encode(), 0)
    return fd


def _release(key: str) -> None:
    fd, depth = _HELD[key]
    if depth > 1:
        _HELD[key] = (fd, depth - 1)
        return
    del _HELD[key]
    # an output folder's lock file goes with its run, removed while still locked (one
    # per folder ever written piled up in the lock folder); a run that opened it in the
    # meantime sees it removed and takes the next (_same_file). A rig's few stay.
    path = _path(key)
    if key.startswith(OUTPUT) and _same_file(fd, path):
        with contextlib.suppress(OSError):   # another user's, in a sticky folder
            path.unlink()
    os.close(fd)                             # closing the descriptor drops the flock


@contextlib.contextmanager
def holding(rig: RigConfig, out: str | Path = "") -> Iterator[None]:
    """Hold every resource of ``rig``, and the output folder ``out``, for the block, or
    raise RigBusyError at once."""
    taken: list[str] = []
    try:
        for key in resources(rig) + ([output_resource(out)] if out else []):
            _acquire(key, str(out))
            taken.append(key)
        yield
    finally:
        for key in reversed(taken):
            _release(key)


__all__ = ["RigBusyError", "holding", "lock_dir", "output_resource", "resources"]
