"""Reading the project's TOML files (parameters, rig configs, plans) with one error
style: the file, then what is wrong. ``tomllib`` only ever parses data (no code runs)."""

from __future__ import annotations

import contextlib
import copy
import functools
import hashlib
import os
import tomllib
from collections.abc import Iterable, Iterator
from importlib import resources
from pathlib import Path

from prvbench.errors import OutputError


def shipped_or_path(name_or_path: str | Path, package: str, shipped: dict[str, str],
                    error: type[Exception] | None = None, what: str = "file") -> Path:
    """A shipped file by short name (package data under ``data/``) or a user's path. With
    ``error``: a bare name (no folder, no suffix) that is neither is refused naming the
    shipped ones (``fig5``: a misspelt plan, not a missing file called fig5)."""
    if isinstance(name_or_path, str) and name_or_path in shipped:
        return Path(str(resources.files(package) / "data" / shipped[name_or_path]))
    p = Path(name_or_path)
    if error is not None and isinstance(name_or_path, str) and not p.exists() and \
            p.name == name_or_path and not p.suffix:
        import difflib

        near = difflib.get_close_matches(name_or_path, list(shipped), n=1, cutoff=0.5)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise error(f"{name_or_path}: no shipped {what} of that name ({', '.join(shipped)}) "
                    f"and no such file{hint}")
    return p


@functools.lru_cache(maxsize=32)
def _parsed_toml(text: str) -> dict:
    """One parse per distinct text (a run read the shipped parameter file six times and
    its rig config and plan again: 2 ms a parse against 0.2 ms for the copy each caller
    gets). Keyed on the text, so a file edited in place is read as edited; an invalid
    text raises every time (errors are not cached)."""
    return tomllib.loads(text)


def read_toml(path: Path, error: type[Exception], what: str) -> dict:
    """Parse ``path``; an unreadable or invalid file raises ``error`` naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise error(f"{path}: cannot read {what} ({e.strerror})") from None
    except UnicodeDecodeError as e:     # a recording or an image given for a TOML file
        kind = " (it is an MCAP recording)" if e.object[:5] == b"\x89MCAP" else ""
        raise error(f"{path}: not a {what} (TOML is UTF-8 text; byte {e.start} is "
                    f"0x{e.object[e.start]:02x}){kind}") from None
    try:
        return copy.deepcopy(_parsed_toml(text))
    except tomllib.TOMLDecodeError as e:
        raise error(f"{path}: not valid TOML ({e})") from None


def ensure_writable_dir(path: Path) -> Path:
    """Create ``path`` (and parents) and check a file can be written there, before any
    long work starts; raises :class:`OutputError` naming it."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".prvbench-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise OutputError(f"{path}: cannot write output here ({e.strerror or e})") from None
    return path


def ensure_writable_file(path: Path) -> Path:
    """Check that the file ``path`` can be written (its folder created, the file not a
    folder or read-only) before any long work; :class:`OutputError` names the file."""
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; expected the name of a file to write")
    parent = path.parent if str(path.parent) else Path(".")
    try:
        ensure_writable_dir(parent)
    except OutputError as e:
        raise OutputError(f"{path}: cannot be written ({e})") from None
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{path}: exists and is not writable")
    return path


def refuse_input_as_output(out: Path, inputs: Iterable[str | Path], what: str,
                           error: type[Exception] = OutputError) -> None:
    """``out`` must not be one of the files the command reads (by path or, for a link,
    by inode): ``--overwrite`` asks to replace an earlier output, never the input (a
    calibration written over its recording lost the measurement)."""
    for src in inputs:
        src = Path(src)
        same = src.resolve() == out.resolve()
        if not same and out.exists() and src.exists():
            same = os.path.samefile(src, out)
        if same:
            raise error(f"{out}: {what} needs a different output file than its input")


def refuse_existing(path: Path, overwrite: bool, error: type[Exception] = OutputError) -> None:
    """An existing ``path`` is replaced only when asked (it may be another run's file)."""
    if path.exists() and not overwrite:
        raise error(f"{path}: exists; choose another output or add --overwrite to "
                    "replace it")


@contextlib.contextmanager
def written_then_renamed(path: Path) -> Iterator[Path]:
    """A file beside ``path`` to write; renamed onto ``path`` when the block ends
    without error, removed otherwise: a failure never leaves a half-written file under
    the name a user reads."""
    partial = path.with_name(path.name + ".partial")
    try:
        yield partial
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def file_hash(path: str | Path) -> str:
    """The file's SHA-256 (hex): what a report judged and a catalogue filed, byte for
    byte (one definition for both)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
