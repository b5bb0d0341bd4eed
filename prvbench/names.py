"""Names that become parts of file names: a plan's name and its case ids name every
recording, the run's .rrd and the report's figures; a rig's device names its lock.

A plan's names are checked where they are read (``Name`` in ``prvbench.schema``): letters,
digits, '.', '_' and '-', starting with a letter or digit, so that no plan can write
outside its output folder ('../x'), hide a file ('.x') or make a name another system's
file system or a shell cannot take ('a b:c*?'). Names read from elsewhere (a recording's
metadata, a device string) are made into such a part by ``file_part``. A label a person
types (a valve's serial, its type) is checked by ``check_label``: it files the valve's
history, so blank, overlong or control-character text is refused rather than filed.
"""

from __future__ import annotations

import hashlib
import re

CHARS = "A-Za-z0-9_.-"
MAX_LENGTH = 64
_NAME = re.compile(f"[A-Za-z0-9][{CHARS}]{{0,{MAX_LENGTH - 1}}}")
_NOT_NAME = re.compile(f"[^{CHARS}]+")


def check_name(value: str) -> str:
    """``value`` if it can name files; else ValueError saying what is allowed."""
    if _NAME.fullmatch(value):
        return value
    raise ValueError(f"must be 1-{MAX_LENGTH} letters, digits, '.', '_' or '-', starting "
                     f"with a letter or digit (it names the run's files), got {value!r}")


def file_part(text: str) -> str:
    """``text`` as it is when it is a valid name; else made into one, with a short hash
    of the original so that two different texts never become the same file."""
    if _NAME.fullmatch(text):
        return text
    slug = _NOT_NAME.sub("_", text).strip("._-")[:MAX_LENGTH - 9] or "x"
    return f"{slug}-{hashlib.sha256(text.encode()).hexdigest()[:8]}"


LABEL_MAX = {"serial": 64, "type": 120}


def check_label(text: str, what: str = "serial") -> str:
    """A typed label (``what``: serial or type) with its surrounding blanks dropped: 1 to
    LABEL_MAX[what] printable characters, else ValueError saying why."""
    s = text.strip()
    if not s:
        raise ValueError(f"empty {what}: give it, or leave the option out")
    if len(s) > LABEL_MAX[what]:
        raise ValueError(f"a {what} of at most {LABEL_MAX[what]} characters, got {len(s)}")
    if not s.isprintable():
        raise ValueError(f"control characters in the {what} {s!r}")
    return s


# A quantity's name ends in its unit (p2v_bar, x_mm, oil_temp_degc, knock_line_v): each
# suffix and the ways its unit is written (a config's `unit`, a DBC signal's unit)
UNIT_SUFFIXES: dict[str, tuple[str, ...]] = {
    "bar": ("bar",), "mm": ("mm",), "um": ("um", "µm"), "v": ("V",), "degc": ("degC", "°C"),
    "lpm": ("l/min", "lpm"), "s": ("s",)}


def units_of_name(name: str) -> tuple[str, ...] | None:
    """The units ``name``'s suffix says (the usual spelling first), or None when it ends
    in no known unit."""
    return UNIT_SUFFIXES.get(name.rsplit("_", 1)[-1].lower()) if "_" in name else None


def unit_is_one_of(unit: str, units: tuple[str, ...]) -> bool:
    """``unit`` is one of ``units``, case and blanks aside (a config's "v" is V)."""
    return unit.strip().lower() in {u.lower() for u in units}
