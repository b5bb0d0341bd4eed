"""Test plans (TOML): cases, trigger windows, steady-state criteria, test conditions
(the oil's temperature), interlock limits and report tolerances, validated against one
declared schema (``prvbench.schema``).

``load_plan("fig4")`` is the shipped default. Unknown tables and keys, wrong types,
non-finite numbers and values outside the declared ranges are errors naming the file,
the key path and the reason; nothing is silently defaulted.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from analysis.feature_specs import (
    KNOCK_WINDOW_S,
    TOLERANCE_NAMES,
    UNITS,
    unfailable_tolerances,
)
from prvbench.errors import PrvbenchError
from prvbench.files import read_toml, shipped_or_path
from prvbench.schema import Name, Text, integer, number, schema, validate
from sim.case import CASE_RANGES

SHIPPED = {"fig4": "fig4.toml"}


class PlanError(PrvbenchError, ValueError):
    """A test plan is invalid; the message names file, key and reason."""


# a case's set-up: the range a plan may ask (sim.case.CASE_RANGES: low, high, unit)
CASE_BOUNDS = {k: (lo, hi) for k, (lo, hi, _) in CASE_RANGES.items()}


@schema
class PlanCase:
    """One case of a plan: the circuit's set-up and how often it is knocked."""

    id: Name          # names the case's recordings and figures
    volume_cm3: number(*CASE_BOUNDS["volume_cm3"])
    q20_lpm: number(*CASE_BOUNDS["q20_lpm"])
    p10_bar: number(*CASE_BOUNDS["p10_bar"]) = 80.0
    p20_bar: number(*CASE_BOUNDS["p20_bar"]) = 20.0
    repetitions: integer(1, 100_000) = 1   # endurance and life tests knock thousands of times

    def case(self):
        from sim import Case

        return Case(volume_cm3=self.volume_cm3, q20_lpm=self.q20_lpm, p10_bar=self.p10_bar,
                    p20_bar=self.p20_bar)

    def prompts(self) -> list[str]:
        """Manual steps a technician does on a real rig before this case."""
        return [f"Install the {self.volume_cm3:g} cm3 cylinder volume V.",
                f"Set the flow regulator to q20 = {self.q20_lpm:g} l/min.",
                f"Set the relief valve to p10 = {self.p10_bar:g} bar and the reducing valve "
                f"to p20 = {self.p20_bar:g} bar."]


@schema
class CaseDefaults:
    """[defaults]: values every case takes unless it gives its own."""

    volume_cm3: number(*CASE_BOUNDS["volume_cm3"]) | None = None
    q20_lpm: number(*CASE_BOUNDS["q20_lpm"]) | None = None
    p10_bar: number(*CASE_BOUNDS["p10_bar"]) | None = None
    p20_bar: number(*CASE_BOUNDS["p20_bar"]) | None = None
    repetitions: integer(1, 100_000) | None = None


@schema
class Windows:
    pre_trigger_s: number(0.005, 5.0) = 0.05
    post_trigger_s: number(0.05, 30.0) = 0.25
    knock_detect_timeout_s: number(0.005, 5.0) = 0.1
    release_wait_s: number(0.0, 30.0) = 0.3


@schema
class SteadyState:
    band_p1_bar: number(0.01, 50.0) = 1.5
    band_p2v_bar: number(0.01, 50.0) = 0.7
    # |q - q20| within this where the rig reads the flow (q_lpm): the flow regulator the
    # technician sets (a knock at 9 l/min is no test of the 10 l/min case)
    band_q20_lpm: number(0.01, 20.0) = 0.5
    hold_s: number(0.0, 60.0) = 0.1
    timeout_s: number(0.1, 3600.0) = 10.0
    settle_band_fraction: number(0.001, 0.5) = 0.05


@schema
class Conditions:
    """[conditions]: what each knock must be fired in. The oil's temperature sets its
    viscosity (ISO VG 46: ~3 % a kelvin near 40 C: the spool's damping orifice, the
    pipes), so a knock in oil far from the plan's temperature tests the valve in another
    fluid than the twin's. The bench waits (pump on: the relief valve's loss warms the
    oil) until the oil is inside the band, and a knock outside it is never a PASS."""

    oil_temp_degc: number(-20.0, 120.0) | None = None    # None: not a test condition
    oil_temp_band_degc: number(0.1, 50.0) = 4.0
    oil_temp_timeout_s: number(0.0, 7200.0) = 600.0      # waiting for the band, per knock

    def oil_edges_degc(self) -> tuple[float, ...]:
        """The band's two edges, where a knock may arm in the coldest or warmest oil it
        allows (the twin is checked and its peaks predicted there); () with no oil
        condition."""
        if self.oil_temp_degc is None:
            return ()
        return (self.oil_temp_degc - self.oil_temp_band_degc,
                self.oil_temp_degc + self.oil_temp_band_degc)


@schema
class Interlocks:
    p1_max_bar: number(1.0, 400.0) = 120.0
    p2v_max_bar: number(1.0, 400.0) = 90.0
    heartbeat_grace_s: number(0.0, 60.0) = 0.5
    # After every stop each pressure must read below relieved_bar within relieve_within_s
    # of the safe state (bench.relief): a dump valve that did not open with a pump that
    # still delivers is never called safe. 2 bar: above a healthy transducer's zero
    # offset at rest, far below the working pressures (assumed).
    relieved_bar: number(0.1, 50.0) = 2.0
    relieve_within_s: number(0.1, 60.0) = 1.5
    # Predictive interlock: what the clamped part and the cylinder can take. Before each
    # knock the twin predicts its peaks from the measured state; a knock whose predicted
    # peak plus the margin exceeds a limit is not fired (the case is REFUSED).
    p2v_peak_limit_bar: number(1.0, 400.0) | None = None
    p1_peak_limit_bar: number(1.0, 400.0) | None = None
    # the twin's known peak error (the default run's p2V,max error on the simulated rig
    # was <= 1 bar with the twin at 40 C, <= 0.3 bar in the oil measured at arm: twice
    # the first)
    prediction_margin_bar: number(0.0, 100.0) = 2.0


# the over-pressure interlocks: (channel, field of [interlocks]); one list for the check
# on every chunk (bench.interlocks), the check of a plan against a rig and the widest
# report tolerance a signal can have (as wide as its limit, it could never fail)
PRESSURE_LIMITS = (("p1_bar", "p1_max_bar"), ("p2v_bar", "p2v_max_bar"))


# [report]: tolerance of measured vs twin per feature (or rmse_<signal>), each > 0.
Tolerances = schema(type("Tolerances", (), {
    "__annotations__": {n: number(0.0, 1e6, above=True) | None for n in TOLERANCE_NAMES},
    **dict.fromkeys(TOLERANCE_NAMES)}))


@schema
class PlanMeta:
    name: Name | None = None    # names the recordings and the run's .rrd (default: the
    description: Text = ""      # file's name)
    valve_type: Text = "NG6 three-way PRV"    # of the valve under test, unless --valve-type


@schema
class PlanFile:
    """The whole plan file; ``cases`` are validated one by one after [defaults] apply."""

    plan: PlanMeta = field(default_factory=PlanMeta)
    defaults: CaseDefaults = field(default_factory=CaseDefaults)
    cases: list[dict[str, Any]] | None = None
    windows: Windows = field(default_factory=Windows)
    steady_state: SteadyState = field(default_factory=SteadyState)
    conditions: Conditions = field(default_factory=Conditions)
    interlocks: Interlocks = field(default_factory=Interlocks)
    report: Tolerances = field(default_factory=Tolerances)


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
    valve_type: str = "NG6 three-way PRV"
    conditions: Conditions = field(default_factory=Conditions)

    def knocks(self) -> int:
        return sum(c.repetitions for c in self.cases)

    def describe(self) -> list[str]:
        """The resolved plan in lines a technician reads (``prvbench plan check``)."""
        w, s, i = self.windows, self.steady, self.interlocks
        out = [f"plan {self.name} ({self.origin}): {self.knocks()} knocks in "
               f"{len(self.cases)} cases" + (f" - {self.description}" if self.description
                                              else "")]
        out += [f"  case {c.id}: V = {c.volume_cm3:g} cm3, q20 = {c.q20_lpm:g} l/min, "
                f"p10 = {c.p10_bar:g} bar, p20 = {c.p20_bar:g} bar, {c.repetitions} knock(s)"
                for c in self.cases]
        out.append(f"  windows: {w.pre_trigger_s:g} s before, {w.post_trigger_s:g} s after "
                   f"the knock; knock detected within {w.knock_detect_timeout_s:g} s; "
                   f"{w.release_wait_s:g} s after release")
        out.append(f"  steady: |p1 - p10| <= {s.band_p1_bar:g} bar and |p2V - p20| <= "
                   f"{s.band_p2v_bar:g} bar for {s.hold_s:g} s (timeout {s.timeout_s:g} s); "
                   f"settled within {100 * s.settle_band_fraction:g} % of p2e")
        if (c := self.conditions).oil_temp_degc is not None:
            out.append(f"  conditions: oil {c.oil_temp_degc:g} +- {c.oil_temp_band_degc:g} C "
                       f"at each knock (waits up to {c.oil_temp_timeout_s:g} s for it)")
        out.append(f"  interlocks: p1 <= {i.p1_max_bar:g} bar, p2V <= {i.p2v_max_bar:g} bar, "
                   f"CAN heartbeat checked after {i.heartbeat_grace_s:g} s; after every stop "
                   f"the pressures below {i.relieved_bar:g} bar within "
                   f"{i.relieve_within_s:g} s")
        tol = ", ".join(f"{k} {v:g} {_tol_unit(k)}" for k, v in self.tolerances.items())
        out.append(f"  tolerances (measured vs twin): {tol or 'none'}")
        return out


def interlock_reach(limits: Interlocks) -> dict[str, tuple[float, str]]:
    """How far each pressure can be measured from the twin's: no further than its
    over-pressure limit, past which the run stops (for unfailable_tolerances)."""
    return {name: (getattr(limits, key),
                   f"the bench reads {name} up to {getattr(limits, key):g} bar "
                   f"(interlocks.{key}: above it the run stops), so no knock is measured "
                   f"that far from the twin") for name, key in PRESSURE_LIMITS}


def _tol_unit(name: str) -> str:
    return UNITS.get(name) or name.rsplit("_", 1)[-1]


def _cases(data: Any, defaults: dict, origin: str) -> tuple[list[PlanCase], list[str]]:
    """Each [[cases]] entry with [defaults] applied; every problem of every case."""
    raw = data.get("cases") if isinstance(data, dict) else None
    out, errors = [], []
    for i, c in enumerate(raw if isinstance(raw, list) else []):
        if not isinstance(c, dict):
            continue      # reported by the file's own schema
        try:
            out.append(validate(PlanCase, {"id": f"case{i + 1}", **defaults, **c}, origin,
                                PlanError, prefix=("cases", i)))
        except PlanError as e:
            errors.append(str(e))
    return out, errors


def parse_plan(data: Any, origin: str) -> Plan:
    try:
        f = validate(PlanFile, data, origin, PlanError)
    except PlanError as e:   # report the cases' problems too: every error at once
        raw = data.get("defaults") if isinstance(data, dict) else None
        known = {f.name for f in dataclasses.fields(CaseDefaults)}
        # a default's own problem is reported once, not again by every case inheriting it
        head = f"{origin}: defaults."
        bad = {ln[len(head):].split(":")[0].split(".")[0].split("[")[0]
               for ln in str(e).splitlines() if ln.startswith(head)}
        defaults = {k: v for k, v in raw.items() if k in known and k not in bad} \
            if isinstance(raw, dict) else {}
        _, more = _cases(data, defaults, origin)
        raise PlanError("\n".join(dict.fromkeys([str(e), *more]))) from None
    if not f.cases:
        raise PlanError(f"{origin}: cases: at least one [[cases]] entry is needed")
    defaults = {k: v for k, v in dataclasses.asdict(f.defaults).items() if v is not None}
    validated, errors = _cases(data, defaults, origin)
    if errors:
        raise PlanError("\n".join(errors))
    w = f.windows
    if w.pre_trigger_s < -KNOCK_WINDOW_S[0] or w.post_trigger_s < KNOCK_WINDOW_S[1]:
        key, got, need = (("pre_trigger_s", w.pre_trigger_s, -KNOCK_WINDOW_S[0])
                          if w.pre_trigger_s < -KNOCK_WINDOW_S[0] else
                          ("post_trigger_s", w.post_trigger_s, KNOCK_WINDOW_S[1]))
        raise PlanError(f"{origin}: windows.{key}: {got:g} s is shorter than the knock "
                        f"window the analysis measures on ({need:g} s): every knock's final "
                        f"pressure and settling time would be unmeasurable")
    cases: list[PlanCase] = []
    for i, c in enumerate(validated):
        where = f"{origin}: cases[{i}]"
        if any(c.id == o.id for o in cases):
            raise PlanError(f"{where}.id: duplicate case id {c.id!r}")
        if c.p20_bar >= c.p10_bar:
            raise PlanError(f"{where}.p20_bar: must be below p10_bar ({c.p10_bar:g} bar), "
                            f"got {c.p20_bar:g}")
        if f.interlocks.p1_max_bar <= c.p10_bar + f.steady_state.band_p1_bar:
            raise PlanError(f"{origin}: interlocks.p1_max_bar: {f.interlocks.p1_max_bar:g} bar "
                            f"would trip at case {c.id}'s steady p1 ({c.p10_bar:g} bar)")
        if f.interlocks.p2v_max_bar <= c.p20_bar + f.steady_state.band_p2v_bar:
            raise PlanError(f"{origin}: interlocks.p2v_max_bar: {f.interlocks.p2v_max_bar:g} "
                            f"bar would trip at case {c.id}'s steady p2V ({c.p20_bar:g} bar)")
        for key, steady in (("p2v_peak_limit_bar", c.p20_bar), ("p1_peak_limit_bar",
                                                                 c.p10_bar)):
            limit = getattr(f.interlocks, key)
            if limit is not None and limit <= steady:
                raise PlanError(f"{origin}: interlocks.{key}: {limit:g} bar is below case "
                                f"{c.id}'s steady pressure ({steady:g} bar)")
        cases.append(c)
    tol = {k: v for k, v in dataclasses.asdict(f.report).items() if v is not None}
    if not tol:     # `plan check` said "ok" of it, and every run of it read FAIL
        raise PlanError(f"{origin}: report: no tolerances: each knock is judged on them "
                        "(measured vs twin), so a run of this plan could never PASS; give "
                        "at least one in [report] (`prvbench plan check fig4` shows the "
                        "shipped plan's)")
    if wide := unfailable_tolerances(tol, interlock_reach(f.interlocks)):
        raise PlanError("\n".join(f"{origin}: report.{line}; a tolerance must be narrower "
                                  "than that to judge a knock" for line in wide))
    return Plan(f.plan.name or Path(origin).stem, origin, f.plan.description, tuple(cases),
                f.windows, f.steady_state, f.interlocks, tol, f.plan.valve_type,
                f.conditions)


def load_plan(name_or_path: str | Path = "fig4") -> Plan:
    """A shipped plan by name ("fig4") or a plan TOML; raises :class:`PlanError`."""
    p = shipped_or_path(name_or_path, "bench", SHIPPED, PlanError, "plan")
    if p.is_dir():
        raise PlanError(f"{p}: is a folder; expected a plan TOML or a shipped plan name "
                        f"({', '.join(SHIPPED)})")
    return parse_plan(read_toml(p, PlanError, "test plan"), str(p))


def shipped_plans() -> list[Plan]:
    """Every plan shipped with prvbench (``prvbench plan list``)."""
    return [load_plan(n) for n in SHIPPED]


__all__ = ["PRESSURE_LIMITS", "Conditions", "Interlocks", "Plan", "PlanCase", "PlanError",
           "SteadyState", "Windows", "interlock_reach", "load_plan", "parse_plan",
           "shipped_plans"]
