"""``prvbench`` in a process of its own, forked from a warm interpreter.

Tests of signals, exit codes, tracebacks and what a killed process leaves need the CLI in
a process of its own. Exec'ing ``python -m bench.cli`` for each one costs 2-3 s of CPU in
imports and in loading the twin's compiled kernels, most of a short run's cost. Here each
test process keeps one warm process (the zygote) that has imported prvbench's modules
once; each call forks a child of it that sets itself up as ``python -m bench.cli ARGS``
would be (its own stdin/stdout/stderr, environment, folder, default signal handlers)
and runs ``bench.cli`` as ``__main__``: a real process with its own pid, signals, pipes,
exit status and children, that only skipped the interpreter's start-up.

Not preloaded: rerun and the modules that import it (its import starts a tokio runtime
whose threads a fork does not carry) and nidaqmx (tests check what a missing runtime
does). Tests of start-up itself (``--help`` times, what is imported, Python's own
flags) exec a fresh interpreter.
``CliProcess`` is ``subprocess.Popen``'s subset that the tests use.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# what `prvbench run`, `report`, `replay` and `recordings` import, and the twin's kernels
PRELOAD = ("numpy", "scipy.linalg", "scipy.signal", "scipy.optimize", "scipy.stats",
           "numba", "cantools", "can", "sqlalchemy", "matplotlib", "matplotlib.pyplot",
           "mcap", "rich", "bench.cli", "bench.run", "bench.cli_run", "bench.plan_on_rig",
           "drivers.sim_rig", "drivers.can_gateway", "analysis.report",
           "analysis.catalogue")
NOT_PRELOADED = ("rerun", "nidaqmx")
_RESPONSE = 4096


# -- the zygote -------------------------------------------------------------------------
def _serve(path: str) -> None:
    """Import, warm, then fork a child per request on ``path``; returns only in a child,
    set up to run the CLI."""
    import gc
    import importlib

    gc.disable()
    for name in PRELOAD:
        importlib.import_module(name)
    from sim.solvers.fast import warm_up

    warm_up()
    loaded = [m for m in NOT_PRELOADED if m in sys.modules]
    assert not loaded, f"the zygote must not import {loaded}"
    # the children's collector never walks (nor copies, by touching) the preloaded heap
    gc.freeze()
    parent = os.getppid()
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    # bound and listening before ``path`` exists: the test side waits for the path, and
    # a connect between bind and listen was refused (a flake under load)
    listener.bind(path + ".new")
    listener.listen(16)
    os.rename(path + ".new", path)
    sel = selectors.DefaultSelector()
    sel.register(listener, selectors.EVENT_READ)
    waiting: dict[int, socket.socket] = {}
    while os.getppid() == parent:
        for _ready in sel.select(timeout=0.01):
            conn, _ = listener.accept()
            msg, fds, _, _ = socket.recv_fds(conn, 1 << 20, 3)
            pid = os.fork()
            if pid == 0:
                sel.close()
                listener.close()
                for c in waiting.values():
                    c.close()
                conn.close()
                _become_cli(json.loads(msg), fds)
                return
            for fd in fds:
                os.close(fd)
            conn.send(json.dumps({"pid": pid}).encode())
            waiting[pid] = conn
        while waiting:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            conn = waiting.pop(pid, None)
            if conn is not None:
                with contextlib.suppress(OSError):
                    # as subprocess reports it: the exit status, or minus the signal
                    conn.send(json.dumps(
                        {"returncode": os.waitstatus_to_exitcode(status)}).encode())
                conn.close()
    os._exit(0)


def _become_cli(req: dict, fds: list[int]) -> None:
    """This forked child as a fresh ``python -m bench.cli ARGS`` would be."""
    if req["new_session"]:
        os.setsid()
    for target, fd in enumerate(fds):
        os.dup2(fd, target)
    for fd in set(fds):
        if fd > 2:
            os.close(fd)
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    for sig in signal.valid_signals():
        if sig in (signal.SIGKILL, signal.SIGSTOP):
            continue
        with contextlib.suppress(OSError, ValueError):
            signal.signal(sig, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)   # as Python starts
    signal.signal(signal.SIGPIPE, signal.SIG_IGN)
    for sig in req["ignore_signals"]:
        signal.signal(sig, signal.SIG_IGN)
    for res, (soft, hard) in req["rlimits"].items():
        import resource

        resource.setrlimit(getattr(resource, res), (soft, hard))
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    enc = sys.stdout.encoding
    sys.stdin = sys.__stdin__ = open(0, encoding=enc, closefd=False)  # noqa: SIM115
    sys.stdout = sys.__stdout__ = open(1, "w", encoding=enc, closefd=False)  # noqa: SIM115
    sys.stderr = sys.__stderr__ = open(2, "w", encoding=enc, errors="backslashreplace",  # noqa: SIM115
                                       closefd=False)
    sys.stderr.reconfigure(line_buffering=True)
    import gc

    gc.enable()
    import bench.cli

    sys.argv = [bench.cli.__file__, *req["args"]]      # as `python -m bench.cli` sets it


# -- the test's side ----------------------------------------------------------------------
class _Zygote:
    """The test process's warm interpreter, started at its first use."""

    def __init__(self) -> None:
        # a socket's path has at most 107 bytes: a long TMPDIR (CI) would not bind
        short = None if len(tempfile.gettempdir()) < 60 else "/tmp"
        self.dir = tempfile.mkdtemp(prefix="prvbench-zygote-", dir=short)
        self.path = os.path.join(self.dir, "sock")
        code = (f"import sys; sys.path.insert(0, {str(ROOT)!r})\n"
                "from tests.cli_process import _serve\n"
                f"_serve({self.path!r})\n"
                "import bench.cli\n"
                "sys.exit(bench.cli.main())\n")
        self.proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT,
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=open(os.path.join(self.dir, "log"), "wb"))  # noqa: SIM115
        deadline = time.monotonic() + 120
        while not os.path.exists(self.path):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                log = Path(self.dir, "log").read_text(errors="replace")
                raise RuntimeError(f"the CLI zygote did not start:\n{log}")
            time.sleep(0.02)
        atexit.register(self.close)

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()
        with contextlib.suppress(OSError):
            os.unlink(self.path)


_zygote: _Zygote | None = None


def _the_zygote() -> _Zygote:
    global _zygote
    if _zygote is None or _zygote.proc.poll() is not None:
        _zygote = _Zygote()
    return _zygote


class CliProcess:
    """``subprocess.Popen([python, -m, bench.cli, *args], ...)``, forked from the zygote:
    ``stdin``/``stdout``/``stderr`` take PIPE, DEVNULL, STDOUT (stderr), None (this
    process's own) or a file; ``rlimits`` maps resource names (``RLIMIT_FSIZE``) to the
    child's (soft, hard) limits and ``ignore_signals`` are ignored in it (what a
    ``preexec_fn`` would set)."""

    def __init__(self, args, *, stdin=None, stdout=None, stderr=None, text: bool = False,
                 env: dict[str, str] | None = None, cwd=None,
                 start_new_session: bool = False,
                 rlimits: dict[str, tuple[int, int]] | None = None,
                 ignore_signals: tuple[int, ...] = ()) -> None:
        self.args = [str(a) for a in args]
        self.returncode: int | None = None
        self._text = text
        child_fds, mine, self._close_after = [], [None, None, None], []
        for i, spec in enumerate((stdin, stdout, stderr)):
            if spec is subprocess.PIPE:
                r, w = os.pipe()
                ours, theirs = (w, r) if i == 0 else (r, w)
                mine[i] = ours
                child_fds.append(theirs)
                self._close_after.append(theirs)
            elif spec is subprocess.DEVNULL:
                fd = os.open(os.devnull, os.O_RDWR)
                child_fds.append(fd)
                self._close_after.append(fd)
            elif spec is subprocess.STDOUT and i == 2:
                child_fds.append(child_fds[1])
            elif spec is None:
                child_fds.append(i)
            else:
                child_fds.append(spec if isinstance(spec, int) else spec.fileno())
        self.stdin = self._wrap(mine[0], "w")
        self.stdout = self._wrap(mine[1], "r")
        self.stderr = self._wrap(mine[2], "r")
        req = {"args": self.args, "env": dict(os.environ if env is None else env),
               "cwd": str(cwd or os.getcwd()), "new_session": start_new_session,
               "rlimits": rlimits or {}, "ignore_signals": [int(s) for s in ignore_signals]}
        self._conn = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._conn.connect(_the_zygote().path)
            socket.send_fds(self._conn, [json.dumps(req).encode()], child_fds)
            self.pid = json.loads(self._conn.recv(_RESPONSE))["pid"]
        finally:
            for fd in self._close_after:
                os.close(fd)
        self._out: dict[int, list[bytes]] = {}

    def _wrap(self, fd: int | None, mode: str):
        if fd is None:
            return None
        f = open(fd, mode + "b")  # noqa: SIM115
        # newline="\n": a carriage return the CLI prints stays one (Popen would turn it
        # into a line end, hiding it from a test that looks for it)
        return io.TextIOWrapper(f, encoding="utf-8", newline="\n",
                                write_through=True) if self._text else f

    # -- Popen's methods the tests use ----------------------------------------------------
    def poll(self) -> int | None:
        if self.returncode is None:
            self._conn.setblocking(False)
            with contextlib.suppress(BlockingIOError):
                self._status(self._conn.recv(_RESPONSE))
            if self.returncode is None:
                self._conn.setblocking(True)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            self._conn.settimeout(timeout)
            try:
                self._status(self._conn.recv(_RESPONSE))
            except TimeoutError:
                raise subprocess.TimeoutExpired(self.args, timeout) from None
            finally:
                if self.returncode is None:
                    self._conn.settimeout(None)
        return self.returncode

    def _status(self, msg: bytes) -> None:
        if not msg:
            raise RuntimeError("the CLI zygote went away before the child's exit")
        self.returncode = json.loads(msg)["returncode"]
        self._conn.close()

    def communicate(self, input=None, timeout: float | None = None):
        """Stdin written and closed, stdout and stderr read to their end, the exit
        awaited; a timeout raises TimeoutExpired and keeps what was read for the next
        call, as Popen does."""
        deadline = None if timeout is None else time.monotonic() + timeout
        if self.stdin is not None and not self.stdin.closed:
            if input:
                with contextlib.suppress(BrokenPipeError):
                    self.stdin.write(input)
            with contextlib.suppress(BrokenPipeError):
                self.stdin.close()
        streams = [s for s in (self.stdout, self.stderr) if s is not None and not s.closed]
        raw = {s: (s.buffer if self._text else s) for s in streams}
        with selectors.DefaultSelector() as sel:
            for s in streams:
                sel.register(raw[s], selectors.EVENT_READ, s)
                self._out.setdefault(id(s), [])
            while sel.get_map():
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise subprocess.TimeoutExpired(self.args, timeout)
                for key, _ in sel.select(left):
                    chunk = os.read(key.fileobj.fileno(), 1 << 16)
                    if chunk:
                        self._out[id(key.data)].append(chunk)
                    else:
                        sel.unregister(key.fileobj)
        left = None if deadline is None else max(0.0, deadline - time.monotonic())
        self.wait(left)
        got = []
        for s in (self.stdout, self.stderr):
            if s is None:
                got.append(None)
                continue
            data = b"".join(self._out.get(id(s), []))
            s.close()
            got.append(data.decode("utf-8") if self._text else data)
        return tuple(got)

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)

    def __enter__(self) -> CliProcess:
        return self

    def __exit__(self, *exc) -> None:
        for s in (self.stdin, self.stdout, self.stderr):
            if s is not None:
                s.close()
        self.wait()


def cli_process(*args, **kw) -> CliProcess:
    """``prvbench ARGS`` as a child process (``subprocess.Popen``'s keywords)."""
    return CliProcess(args, **kw)


def cli_run(*args, timeout: float | None = None, input=None, capture_output: bool = True,
            text: bool = True, **kw) -> subprocess.CompletedProcess:
    """``subprocess.run([python, -m, bench.cli, *ARGS], ...)``: killed at ``timeout``."""
    if capture_output:
        kw.setdefault("stdout", subprocess.PIPE)
        kw.setdefault("stderr", subprocess.PIPE)
    if input is not None:
        kw["stdin"] = subprocess.PIPE
    p = CliProcess(args, text=text, **kw)
    try:
        out, err = p.communicate(input, timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        raise
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)
