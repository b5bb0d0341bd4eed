"""Strict schemas for the user's files (plans, rig configs, parameter files), on pydantic.

A schema is a frozen dataclass declared with :func:`schema` (a pydantic dataclass, so
``dataclasses.replace`` and ``asdict`` keep working and re-validate). A file is parsed
by tomllib, then validated against one declared schema: unknown tables and keys are
errors (with the closest known name suggested), wrong types are errors (no silent
coercion of "10" to 10 or of true to 1), and every number is finite and inside the
range its field declares. :func:`validate` turns pydantic's errors into one line per
problem, each naming the file, the key path (``cases[2].volume_cm3``) and the reason.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import re
import types
import typing
from typing import Annotated, Any, TypeVar

from pydantic import AfterValidator, ConfigDict, Field, TypeAdapter, ValidationError
from pydantic.dataclasses import dataclass as _pydantic_dataclass

from prvbench.errors import PrvbenchError
from prvbench.names import check_name

T = TypeVar("T")
MAX_LISTED = 8
STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
_EXTRA = ("extra_forbidden", "unexpected_keyword_argument")
_TABLE = ("model_type", "dict_type", "dataclass_type", "model_attributes_type")

Text = Annotated[str, Field(strict=True)]
# a text that names files (a plan's name, a case id): prvbench.names says what it may hold
Name = Annotated[str, Field(strict=True), AfterValidator(check_name)]
Flag = Annotated[bool, Field(strict=True)]


def number(lo: float, hi: float, *, above: bool = False) -> Any:
    """A finite float in [lo, hi] (or (lo, hi] with ``above``); an int is accepted."""
    bound = {"gt": lo} if above else {"ge": lo}
    return Annotated[float, Field(strict=True, le=hi, **bound)]


def integer(lo: int, hi: int) -> Any:
    """An integer in [lo, hi]; a bool or a float is refused."""
    return Annotated[int, Field(strict=True, ge=lo, le=hi)]


def schema(cls: type[T]) -> type[T]:
    """Declare a file table: a frozen, validated dataclass with no unknown keys."""
    return _pydantic_dataclass(frozen=True, config=STRICT)(cls)


def _unwrap(tp: Any) -> list[Any]:
    """The candidate types behind an annotation (Optional/Union/Annotated unwrapped)."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _unwrap(typing.get_args(tp)[0])
    if origin in (typing.Union, types.UnionType):
        return [t for a in typing.get_args(tp) for t in _unwrap(a)]
    return [tp]


def _fields(t: Any) -> dict[str, Any]:
    """name -> annotation of a schema dataclass (or pydantic model)."""
    if isinstance(t, type) and dataclasses.is_dataclass(t):
        hints = typing.get_type_hints(t, include_extras=True)
        return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(t)}
    mf = getattr(t, "model_fields", None)
    return {n: f.annotation for n, f in mf.items()} if isinstance(mf, dict) else {}


def _child(tp: Any, key: str | int) -> Any:
    """The annotation reached from ``tp`` by one step of an error location."""
    for t in _unwrap(tp):
        origin = typing.get_origin(t)
        fields = _fields(t)
        if fields and isinstance(key, str) and key in fields:
            return fields[key]
        if origin in (list, tuple) and isinstance(key, int):
            return typing.get_args(t)[0]
        if origin is dict:
            return typing.get_args(t)[1]
    return None


def known_keys(tp: Any, loc: tuple) -> list[str]:
    """Key names of the table at ``loc`` (empty if it is not a declared table)."""
    for key in loc:
        tp = _child(tp, key)
        if tp is None:
            return []
    return [n for t in _unwrap(tp) for n in _fields(t)]


def key_path(loc: tuple) -> str:
    out = ""
    for k in loc:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else str(k))
    return out or "(top level)"


def closest(name: str, known: list[str] | tuple[str, ...], n: int = 1) -> list[str]:
    """The known names ``name`` most likely meant: those equal but for case, else the
    ``n`` closest by difflib (a misspelt case id, feature or parameter)."""
    same = [k for k in known if k.lower() == name.lower()]
    return same or difflib.get_close_matches(name, list(known), n=n, cutoff=0.6)


def unknown_key(name: str, known: list[str] | tuple[str, ...]) -> str:
    """'unknown key; did you mean ...? (known here: ...)' for a misspelt key."""
    close = difflib.get_close_matches(str(name), list(known), n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    listed = ", ".join(list(known)[:MAX_LISTED]) + (", ..." if len(known) > MAX_LISTED else "")
    return f"unknown key{hint} (known here: {listed})" if known else "unknown key"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _reason(err: dict, tp: Any, loc: tuple) -> str:
    kind = err["type"]
    value = err.get("input")
    if kind in _EXTRA:
        return unknown_key(str(loc[-1]), known_keys(tp, loc[:-1]))
    if kind == "missing" or kind == "missing_argument":
        return "missing (required)"
    if kind == "finite_number":
        return f"must be a finite number, got {value!r}"
    if kind in _TABLE:
        return f"expected a table, got {type(value).__name__} {_short(value)}"
    if kind in ("list_type", "tuple_type"):
        return f"expected a list, got {type(value).__name__} {_short(value)}"
    if kind in ("float_type", "int_type", "string_type", "bool_type"):
        want = {"float_type": "a number", "int_type": "an integer",
                "string_type": "a string", "bool_type": "true or false"}[kind]
        return f"expected {want}, got {type(value).__name__} {_short(value)}"
    if kind == "literal_error":
        allowed = re.findall(r"'([^']*)'", str(err.get("ctx", {}).get("expected", "")))
        close = difflib.get_close_matches(str(value), allowed, n=1, cutoff=0.6)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        return f"must be one of {', '.join(allowed)}, got {_short(value)}{hint}"
    if kind in ("too_short", "too_long"):
        ctx = err.get("ctx", {})
        n = ctx.get("min_length") if kind == "too_short" else ctx.get("max_length")
        word = "at least" if kind == "too_short" else "at most"
        return f"expected {word} {n} item(s), got {_short(value)}"
    bounds = {"less_than_equal": "<=", "greater_than_equal": ">=", "less_than": "<",
              "greater_than": ">"}
    if kind in bounds:
        ctx = err.get("ctx", {})
        limit = next(iter(ctx.values()), "?")
        return f"must be {bounds[kind]} {limit:g}, got {value!r}" if isinstance(
            limit, int | float) else f"must be {bounds[kind]} {limit}, got {value!r}"
    msg = err["msg"]
    msg = msg[0].lower() + msg[1:] if msg else kind
    if msg.startswith("value error, "):
        return msg[len("value error, "):]
    return f"{msg}, got {_short(value)}"


def _clean(loc: tuple, tp: Any, keep_last: bool) -> tuple:
    """The location as key path: pydantic also puts union members' tags ('str',
    'constrained-int', ...) into it; a step that is not a key of the table reached so far
    is such a tag. An unknown key (``keep_last``) is the last step and always kept."""
    out: list = []
    for i, k in enumerate(loc):
        if keep_last and i == len(loc) - 1:
            out.append(k)
            break
        nxt = _child(tp, k)
        if nxt is None:
            continue
        out.append(k)
        tp = nxt
    return tuple(out)


def messages(e: ValidationError, tp: Any, origin: str, prefix: tuple = ()) -> list[str]:
    out = []
    for err in e.errors():
        loc = _clean(tuple(err["loc"]), tp, err["type"] in _EXTRA)
        out.append(f"{origin}: {key_path(prefix + loc)}: {_reason(err, tp, loc)}")
    return list(dict.fromkeys(out))


@functools.cache
def _adapter(tp: Any) -> TypeAdapter:
    return TypeAdapter(tp)


def validate(tp: type[T], data: Any, origin: str, error: type[PrvbenchError],
             prefix: tuple = ()) -> T:
    """``tp`` validated from ``data``, or ``error`` listing every problem (each line
    names ``origin``, the key path under ``prefix`` and the reason)."""
    try:
        return _adapter(tp).validate_python(data)
    except ValidationError as e:
        raise error("\n".join(messages(e, tp, origin, prefix))) from None


__all__ = ["STRICT", "Flag", "Name", "Text", "closest", "integer", "key_path", "known_keys",
           "number", "schema", "unknown_key", "validate"]
