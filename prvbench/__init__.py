"""prvbench's foundation, shared by every room and importing none of them: the error
base class, strict loading of the user's TOML files, and the version. It is not a room:
it holds no bench, twin or recording logic.
"""

from __future__ import annotations


def version() -> str:
    """The installed distribution's version ("unknown" when run from a bare checkout)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as _v

    try:
        return _v("prvbench")
    except PackageNotFoundError:
        return "unknown"


__all__ = ["version"]
