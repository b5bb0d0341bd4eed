"""Test plans (TOML): cases, trigger windows, steady-state criteria, interlock limits and
report tolerances. ``load_plan("fig4")`` is the shipped default; errors name the file,
the key and the reason."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from sim import Case
from sim.toml_files import read_toml, shipped_or_path

SHIPPED = {"fig4": "fig4.toml"}


class PlanError(ValueError):
    """A test plan is invalid; the message names file, key and reason."""


@dataclass(frozen=True)
class PlanCase:
    id: str
    volume_cm3: float
    q20_lpm: float
    p10_bar: float
    p20_bar: float
    repetitions: int

    def case(self) -> Case:
        return Case(volume_cm3=self.volume_cm3, q20_lpm=self.q20_lpm, p10_bar=self.p10_bar,
                    p20_bar=self.p20_bar)

    def prompts(self) -> list[str]:
        """Manual steps a technician does on a real rig before this case."""
        return [f"Install the {self.volume_cm3:g} cm3 cylinder volume V.",
                f"Set the flow regulator to q20 = {self.q20_lpm:g} l/min.",
                f"Set the relief valve to p10 = {self.p10_bar:g} bar and the reducing valve "
                f"to p20 = {self.p20_bar:g} bar."]


@dataclass(frozen=True)
class Windows:
    pre_trigger_s: float = 0.05
    post_trigger_s: float = 0.25
    knock_detect_timeout_s: float = 0.1
    release_wait_s: float = 0.3


@dataclass(frozen=True)
class SteadyState:
    band_p1_bar: float = 1.5
    band_p2v_bar: float = 0.7
    hold_s: float = 0.1
    timeout_s: float = 10.0
    settle_band_fraction: float = 0.05


@dataclass(frozen=True)
class Interlocks:
    p1_max_bar: float = 120.0
    p2v_max_bar: float = 90.0
    heartbeat_grace_s: float = 0.5


@dataclass(frozen=True)
class Plan:
    name: str
    origin: str
    description: str
    cases: tuple[PlanCase, ...]
    windows: Windows
    steady: SteadyState
    interlocks: Interlocks
    tolerances: dict[str, float] = field(default_factory=dict)

    def knocks(self) -> int:
        return sum(c.repetitions for c in self.cases)


def _num(tbl: dict, key: str, origin: str, where: str, default=..., lo=None, hi=None) -> float:
    if key not in tbl:
        if default is ...:
            raise PlanError(f"{origin}: {where}.{key}: missing")
        return default
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise PlanError(f"{origin}: {where}.{key}: expected a number, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise PlanError(f"{origin}: {where}.{key}: {v:g} outside {lo:g} .. {hi:g}")
    return float(v)


def _section(cls, data: dict, name: str, origin: str, limits: dict):
    tbl = data.get(name, {})
    if not isinstance(tbl, dict):
        raise PlanError(f"{origin}: {name}: expected a table")
    known = {f for f in cls.__dataclass_fields__}
    for k in tbl:
        if k not in known:
            raise PlanError(
                f"{origin}: {name}.{k}: unknown key (known: {', '.join(sorted(known))})")
    kw = {k: _num(tbl, k, origin, name, getattr(cls(), k), *limits.get(k, (None, None)))
          for k in known}
    return cls(**kw)


def parse_plan(data: dict, origin: str) -> Plan:
    meta = data.get("plan", {})
    defaults = data.get("defaults", {})
    raw = data.get("cases")
    if not isinstance(raw, list) or not raw:
        raise PlanError(f"{origin}: cases: at least one [[cases]] entry is needed")
    cases = []
    ids = set()
    for i, c in enumerate(raw):
        where = f"cases[{i}]"
        if not isinstance(c, dict):
            raise PlanError(f"{origin}: {where}: expected a table")
        merged = {**defaults, **c}
        cid = str(merged.get("id", f"case{i + 1}"))
        if cid in ids:
            raise PlanError(f"{origin}: {where}.id: duplicate case id {cid!r}")
        ids.add(cid)
        unknown = set(c) - {"id", "volume_cm3", "q20_lpm", "p10_bar", "p20_bar", "repetitions"}
        if unknown:
            raise PlanError(f"{origin}: {where}: unknown key(s) {', '.join(sorted(unknown))}")
        reps = merged.get("repetitions", 1)
        if isinstance(reps, bool) or not isinstance(reps, int) or not 1 <= reps <= 100:
            raise PlanError(f"{origin}: {where}.repetitions: expected an integer 1 .. 100, "
                            f"got {reps!r}")
        cases.append(PlanCase(
            cid, _num(merged, "volume_cm3", origin, where, lo=10, hi=5000),
            _num(merged, "q20_lpm", origin, where, lo=0.5, hi=40),
            _num(merged, "p10_bar", origin, where, 80.0, lo=10, hi=300),
            _num(merged, "p20_bar", origin, where, 20.0, lo=2, hi=200), reps))
        if cases[-1].p20_bar >= cases[-1].p10_bar:
            raise PlanError(f"{origin}: {where}.p20_bar: must be below p10_bar")
    windows = _section(Windows, data, "windows", origin, {
        "pre_trigger_s": (0.005, 5), "post_trigger_s": (0.05, 30),
        "knock_detect_timeout_s": (0.005, 5), "release_wait_s": (0, 30)})
    steady = _section(SteadyState, data, "steady_state", origin, {
        "band_p1_bar": (0.01, 50), "band_p2v_bar": (0.01, 50), "hold_s": (0, 60),
        "timeout_s": (0.1, 3600), "settle_band_fraction": (0.001, 0.5)})
    inter = _section(Interlocks, data, "interlocks", origin, {
        "p1_max_bar": (1, 400), "p2v_max_bar": (1, 400), "heartbeat_grace_s": (0, 60)})
    tol = data.get("report", {})
    if not isinstance(tol, dict) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and v > 0
            for v in tol.values()):
        raise PlanError(f"{origin}: report: expected positive numbers per feature")
    return Plan(str(meta.get("name", Path(origin).stem)), origin,
                str(meta.get("description", "")), tuple(cases), windows, steady, inter,
                {k: float(v) for k, v in tol.items()})


def load_plan(name_or_path: str | Path = "fig4") -> Plan:
    """A shipped plan by name ("fig4") or a plan TOML."""
    p = shipped_or_path(name_or_path, "bench", SHIPPED)
    return parse_plan(read_toml(p, PlanError, "test plan"), str(p))
