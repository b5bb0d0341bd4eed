"""The twin's parameter file: loading, validation and overrides.

One TOML file (``sim/data/fig2_parameters.toml``, shipped in the package) holds every
parameter with value, unit, source and note. The schema below says which names exist,
their SI dimension and a plausible range; a file that breaks it raises
:class:`ParameterError` naming the file, the key and the reason.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Literal

from prvbench.errors import PrvbenchError
from prvbench.files import read_toml
from prvbench.schema import Text, number, schema, unknown_key, validate
from sim.units import UNITS, dimension, from_si, to_si

SOURCES = ("paper", "derived", "assumed", "fitted")


class ParameterError(PrvbenchError, ValueError):
    """A parameter file or override is invalid; the message names file, key and reason."""


@dataclass(frozen=True)
class Spec:
    """What a parameter must be: SI dimension and plausible range (SI, inclusive)."""

    dim: str
    lo: float
    hi: float


# name -> Spec.  Ranges are wide plausibility bounds, not fit bounds.
SCHEMA: dict[str, Spec] = {
    "fluid.rho": Spec("kg/m3", 700.0, 1100.0),
    "fluid.mu": Spec("Pa s", 1e-3, 0.5),
    "fluid.K": Spec("Pa", 2e8, 2.5e9),
    "fluid.K_tank": Spec("Pa", 1e7, 2.5e9),
    "fluid.dp_lam": Spec("Pa", 1e2, 5e5),
    "pump.q0": Spec("m3/s", 0.0, 200 / 60e3),
    "inlet.V1": Spec("m3", 1e-6, 1e-2),
    "relief.p10": Spec("Pa", 1e5, 400e5),
    "relief.p1e": Spec("Pa", 1e5, 400e5),
    "relief.d_seat": Spec("m", 1e-3, 20e-3),
    "relief.Cd": Spec("1", 0.3, 1.0),
    "relief.m": Spec("kg", 1e-3, 0.5),
    "relief.b": Spec("N s/m", 0.0, 1e4),
    "contact.k": Spec("N/m", 1e5, 1e9),
    "contact.b": Spec("N s/m", 0.0, 1e5),
    "prv.p20": Spec("Pa", 1e5, 300e5),
    "prv.q20": Spec("m3/s", 0.0, 60 / 60e3),
    "prv.p2e": Spec("Pa", 1e5, 300e5),
    "prv.x0": Spec("m", -3e-3, 0.0),
    "prv.l0": Spec("m", 0.0, 1e-3),
    "prv.r0": Spec("m", 0.5e-3, 10e-3),
    "prv.a": Spec("m", 0.05e-3, 3e-3),
    "prv.b": Spec("m", 0.05e-3, 3e-3),
    "prv.segment_coeff": Spec("1", 0.5, 2.0),
    "prv.n_notches": Spec("1", 1.0, 8.0),
    "prv.d_k": Spec("m", 2e-3, 40e-3),
    "prv.c": Spec("N/m", 1e3, 1e6),
    "prv.m": Spec("kg", 1e-3, 0.5),
    "prv.r_d": Spec("Pa s/m3", 0.0, 1e13),
    "prv.L_d": Spec("kg/m4", 0.0, 1e11),
    "prv.Cd2": Spec("1", 0.3, 1.0),
    "prv.theta2": Spec("rad", 0.0, math.pi / 2),
    "prv.x_stop": Spec("m", 0.2e-3, 5e-3),
    "prv.V_A": Spec("m3", 0.1e-6, 500e-6),
    "prv.V_T": Spec("m3", 0.1e-6, 500e-6),
    "pipe_A.d": Spec("m", 1e-3, 50e-3),
    "pipe_A.l": Spec("m", 0.01, 20.0),
    "pipe_A.zeta": Spec("1", 0.0, 50.0),
    "pipe_T.d": Spec("m", 1e-3, 50e-3),
    "pipe_T.l": Spec("m", 0.01, 20.0),
    "pipe_T.zeta": Spec("1", 0.0, 50.0),
    "pipe_T.r_return": Spec("Pa s/m3", 0.0, 1e12),
    "load.V": Spec("m3", 1e-6, 1e-2),
    "load.t1": Spec("s", 1e-4, 1.0),
    "load.r_throttle": Spec("Pa s/m3", 1e9, 1e16),
    "load.dp_regulator": Spec("Pa", 0.1e5, 50e5),
    "prv.F_coulomb": Spec("N", 0.0, 50.0),
    "prv.b_friction": Spec("N s/m", 0.0, 1e4),
    "fluid.air_fraction": Spec("1", 0.0, 0.1),
}

# Sections of the file that are not parameters (provenance of the fit).
META_SECTIONS = ("fit",)


@schema
class Entry:
    """One parameter's table in the file; the range check is SI, per :data:`SCHEMA`."""

    value: number(-1e30, 1e30)
    unit: Text
    source: Literal[SOURCES]
    note: Text = ""


@dataclass(frozen=True)
class Parameter:
    """One parameter: SI value plus what the file said about it."""

    name: str
    value: float  # SI
    unit: str  # unit as written in the file
    file_value: float  # value in ``unit``
    source: str
    note: str = ""


class Parameters(Mapping[str, Parameter]):
    """Validated parameter set; ``p["prv.c"].value`` is SI, ``p.si("prv.c")`` likewise."""

    def __init__(self, items: dict[str, Parameter], origin: str, meta: dict | None = None):
        self._items = dict(items)
        self.origin = origin
        self.meta = dict(meta or {})

    def __getitem__(self, key: str) -> Parameter:
        return self._items[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def si(self, key: str) -> float:
        return self._items[key].value

    def with_values(self, source: str = "override", **si_values: float) -> Parameters:
        """A copy with some values replaced (SI, keys with '.' written as '__')."""
        items = dict(self._items)
        for k, v in si_values.items():
            name = k.replace("__", ".")
            if name not in items:
                raise ParameterError(f"{self.origin}: {name}: unknown parameter")
            # the error names the value's source, not only the file it replaced: the
            # file's own value was fine (an oil's viscosity, a fit's or a study's step)
            items[name] = _validated(f"{self.origin} ({source} value, not the file's)",
                                     replace(items[name], value=float(v),
                                             file_value=from_si(float(v), items[name].unit),
                                             source=source))
        return Parameters(items, self.origin, self.meta)

    def to_table(self) -> list[dict]:
        """Rows (name, value, unit, source, note) in file units, for metadata and reports."""
        return [
            {"name": p.name, "value": p.file_value, "unit": p.unit, "source": p.source,
             "note": p.note}
            for p in self._items.values()
        ]


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return f"{v:.6g}" if isinstance(v, float) else str(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} to TOML")


def write_fitted_values(path: str | Path, params: Parameters, values_si: dict[str, float],
                        provenance: dict) -> None:
    """Rewrite ``path`` (a copy of a parameter file) with ``values_si`` marked "fitted",
    comments kept, and a ``[fit]`` table holding ``provenance`` (command, date, ...)."""
    import re

    p = Path(path)
    text = p.read_text(encoding="utf-8")
    for name, si in values_si.items():
        value = from_si(si, params[name].unit)
        section = re.escape(f"[{name}]")
        pat = re.compile(rf"({section}\s*\nvalue = )([^\n]+)(\nunit = [^\n]+\nsource = )"
                         rf"\"[a-z]+\"")
        if not pat.search(text):
            raise ParameterError(f"{p}: {name}: block not found to write the fitted value")
        text = pat.sub(lambda m, v=value: f'{m.group(1)}{v:.6g}{m.group(3)}"fitted"', text)
    text = text.split("\n[fit]\n", 1)[0].rstrip() + "\n\n[fit]\n"
    text += "".join(f"{k} = {_toml_value(v)}\n" for k, v in provenance.items())
    p.write_text(text, encoding="utf-8")
    load_parameters(p)  # what was written must load


def default_parameter_path() -> Path:
    return Path(str(resources.files("sim") / "data" / "fig2_parameters.toml"))


def _validated(origin: str, p: Parameter) -> Parameter:
    spec = SCHEMA[p.name]
    if not math.isfinite(p.value):
        raise ParameterError(f"{origin}: {p.name}: value must be a finite number")
    if not spec.lo <= p.value <= spec.hi:
        lo = from_si(spec.lo, p.unit)
        hi = from_si(spec.hi, p.unit)
        raise ParameterError(
            f"{origin}: {p.name}: {p.file_value:g} {p.unit} is outside the plausible range "
            f"{lo:g} .. {hi:g} {p.unit}")
    return p


def parse_parameters(data: dict, origin: str) -> Parameters:
    """Validate a parsed TOML document; ``origin`` names the file in every error."""
    items: dict[str, Parameter] = {}
    meta: dict = {}
    for section, body in data.items():
        if section in META_SECTIONS:
            meta[section] = body
            continue
        if not isinstance(body, dict):
            raise ParameterError(f"{origin}: {section}: expected a table of parameters")
        for pname, raw in body.items():
            key = f"{section}.{pname}"
            if key not in SCHEMA:
                raise ParameterError(f"{origin}: {key}: unknown parameter; "
                                     f"{unknown_key(key, tuple(SCHEMA))}")
            if not isinstance(raw, dict):
                raise ParameterError(
                    f"{origin}: {key}: expected a table with value, unit, source")
            entry = validate(Entry, raw, origin, ParameterError, prefix=(section, pname))
            value, unit, source = entry.value, entry.unit, entry.source
            if unit not in UNITS:
                raise ParameterError(f"{origin}: {key}: unknown unit {unit!r}")
            if dimension(unit) != SCHEMA[key].dim:
                allowed = sorted(u for u, (d, _) in UNITS.items() if d == SCHEMA[key].dim)
                raise ParameterError(
                    f"{origin}: {key}: unit {unit!r} has the wrong dimension, "
                    f"expected one of {', '.join(allowed)}")
            items[key] = _validated(origin, Parameter(
                key, to_si(float(value), unit), unit, float(value), source,
                entry.note))
    missing = [k for k in SCHEMA if k not in items]
    if missing:
        raise ParameterError(f"{origin}: missing parameter(s): {', '.join(missing)}")
    return Parameters(items, origin, meta)


def load_parameters(path: str | Path | None = None) -> Parameters:
    """Load and validate a parameter file (the shipped one by default)."""
    p = Path(path) if path is not None else default_parameter_path()
    return parse_parameters(read_toml(p, ParameterError, "parameter file"), str(p))
