"""The one way prvbench connects to a Dask scheduler (``--dask ADDRESS``).

dask.distributed retries a refused connection until its timeout, so a mistyped port kept
the technician waiting 8 s for an answer the first refusal already gave. A TCP address is
probed first: nothing listening there is said at once; a scheduler that listens but does
not answer (a firewall dropping packets, a hung scheduler) still gets the full timeout.
"""

from __future__ import annotations

import socket
from urllib.parse import urlsplit

from prvbench.errors import PrvbenchError

DASK_CONNECT_TIMEOUT_S = 8.0
PROBE_TIMEOUT_S = 2.0


class DaskUnavailableError(PrvbenchError):
    """The Dask scheduler named by ``--dask`` cannot be reached."""


def _tcp_url(address: str):
    """The split URL of a plain ``tcp://`` (or scheme-less) address, else None (tls://,
    ws://, inproc:// are left to dask)."""
    url = urlsplit(address if "://" in address else f"tcp://{address}")
    return url if url.scheme == "tcp" else None


def _tcp_endpoint(address: str) -> tuple[str, int] | None:
    """(host, port) of a well-formed tcp address, else None."""
    url = _tcp_url(address)
    if url is None:
        return None
    try:
        port = url.port
    except ValueError:          # out of range, or not a number
        return None
    return (url.hostname, port) if url.hostname and port else None


def address_problem(address: str) -> str | None:
    """What is wrong with the form of a ``tcp://`` (or scheme-less) address, if anything:
    dask raised a bare ValueError for ``--dask garbage`` (a traceback). Other schemes are
    dask's to judge."""
    if _tcp_url(address) is not None and _tcp_endpoint(address) is None:
        return f"{address!r} is not a scheduler address: expected tcp://HOST:PORT"
    return None


def probe(address: str) -> None:
    """Raise DaskUnavailableError at once when nothing listens at a TCP ``address``."""
    endpoint = _tcp_endpoint(address)
    if endpoint is None:
        return
    try:
        with socket.create_connection(endpoint, timeout=PROBE_TIMEOUT_S):
            pass
    except ConnectionRefusedError:
        raise DaskUnavailableError(f"cannot reach the Dask scheduler at {address}: nothing "
                                   f"listens on {endpoint[0]} port {endpoint[1]} "
                                   "(connection refused); is the scheduler started, and "
                                   "is the port right?") from None
    except socket.gaierror as e:
        raise DaskUnavailableError(f"cannot reach the Dask scheduler at {address}: the host "
                                   f"{endpoint[0]!r} is unknown ({e})") from None
    except OSError:
        return          # slow or filtered: the client's own timeout decides


def connect(address: str):
    """A ``distributed.Client`` on ``address``, or DaskUnavailableError saying why not."""
    try:
        from distributed import Client
    except ImportError:
        raise DaskUnavailableError("--dask needs dask.distributed: pip install "
                                   "'prvbench[dask]'") from None
    problem = address_problem(address)
    if problem:
        raise DaskUnavailableError(f"--dask: {problem}")
    probe(address)
    try:
        return Client(address, timeout=DASK_CONNECT_TIMEOUT_S)
    except ValueError as e:          # a form dask itself refuses (its own schemes)
        raise DaskUnavailableError(f"--dask: {address!r} is not a scheduler address "
                                   f"({e})") from None
    except (OSError, TimeoutError) as e:
        raise DaskUnavailableError(
            f"cannot reach the Dask scheduler at {address} within "
            f"{DASK_CONNECT_TIMEOUT_S:g} s ({type(e).__name__}: {e})") from None


__all__ = ["DASK_CONNECT_TIMEOUT_S", "DaskUnavailableError", "address_problem", "connect",
           "probe"]
