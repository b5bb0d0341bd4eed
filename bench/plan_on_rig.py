"""What a plan needs of a rig, checked before any hardware or operator step (`prvbench
plan check --rig`, `prvbench run`, :func:`bench.run.run`): a rig that cannot measure
what the bench reads, or what the plan judges, is refused by name, not found out mid-run
with the pump on (a traceback) or at the report (a knock that cannot be judged)."""

from __future__ import annotations

from analysis.conditions import OIL
from analysis.feature_specs import (
    FEATURES,
    reading_reach,
    tolerance_signal,
    unfailable_tolerances,
)
from bench.interlocks import PRESSURE_LIMITS, check_limits_readable
from bench.live_twin import TWIN_SIGNALS
from bench.plan import Plan
from bench.relief import check_relief_readable
from drivers.config import RigConfig
from drivers.daq import DO_HIGH_V
from drivers.errors import ConfigError

# the DO line's loop-back on an analog input: the knock is detected and timed on it (a
# 5 V line, high above the threshold), and read released after it and after every stop
KNOCK_LINE = "knock_line_v"
KNOCK_THRESHOLD_V = 2.5
KNOCK_HIGH_V = DO_HIGH_V
# read on every chunk: the over-pressure interlocks' channels, the twin alongside's and
# the knock line
BENCH_READS = tuple(dict.fromkeys([name for name, _ in PRESSURE_LIMITS] + list(TWIN_SIGNALS)
                                  + [KNOCK_LINE]))


def check_signals_measured(plan: Plan, rig: RigConfig) -> None:
    """Refuse a rig without a DAQ channel the bench reads (interlocks, the twin) or a
    plan tolerance is judged on, naming the channel and what needs it."""
    have = {c.name for c in rig.channels}
    needs: dict[str, list[str]] = {s: [] for s in BENCH_READS}
    for name in plan.tolerances:
        needs.setdefault(tolerance_signal(name), []).append(name)
    missing = [s for s in needs if s not in have]
    if not missing:
        return
    s = missing[0]
    why = [w for w, on in (("the over-pressure interlock", any(n == s for n, _ in
                                                                  PRESSURE_LIMITS)),
                           ("the twin alongside", s in TWIN_SIGNALS),
                           ("the knock's detection and timing (the knock line read back)",
                            s == KNOCK_LINE)) if on]
    if needs[s]:
        why.append(f"the plan's tolerance{'s' if len(needs[s]) > 1 else ''} "
                   f"{', '.join(needs[s])} ({plan.origin})")
    raise ConfigError(f"{rig.origin}: daq.channels: no channel {s}"
                      + (f" (nor {', '.join(missing[1:])})" if len(missing) > 1 else "")
                      + f": {_listed(why)} need{'s' if len(why) == 1 else ''} it; the "
                      f"rig has {', '.join(sorted(have))}")


# the flow through the PRV before the knock, read where the rig reads it: the plan's
# q20, which the technician sets on the flow regulator, is checked at steady state
FLOW = "q_lpm"


def reading_source(rig: RigConfig, name: str) -> str | None:
    """Where the rig reads the condition ``name`` (the oil's temperature, the flow):
    "daq" (a channel, preferred, as the loop reads it), "can" (a can.map entry), or
    None."""
    if name in {c.name for c in rig.channels}:
        return "daq"
    return "can" if rig.can is not None and name in rig.can.map else None


def reading_label(rig: RigConfig, name: str, src: str) -> str:
    """Where ``name`` is read, as the recording's conditions and the technician see it:
    ``daq/oil_temp_degc`` or ``can GW_Aux.OilTemp`` (``src`` from
    :func:`reading_source`)."""
    return f"daq/{name}" if src == "daq" else f"can {rig.can.map[name]}"


def conditions_on_rig(plan: Plan, rig: RigConfig) -> str | None:
    """What the plan's oil condition asks of this rig's reading, for a technician (`plan
    check --rig`): the band less the reading's uncertainty; None: no condition."""
    cond = plan.conditions
    src = reading_source(rig, OIL)
    if cond.oil_temp_degc is None or src is None:
        return None
    u95 = rig.reading_u95(OIL, cond.oil_temp_degc, src)
    return (f"conditions on this rig: the oil read by {reading_label(rig, OIL, src)} "
            f"(U95 {u95:.3g} K); a knock is armed only with it reading "
            f"{cond.oil_temp_degc:g} +- {cond.oil_temp_band_degc - u95:.3g} C")


def _u95_stated_in(name: str, src: str) -> str:
    """Where a rig states the uncertainty of reading ``name`` read from ``src``."""
    return f"daq.channels {name} [transducer]" if src == "daq" else f"can.u95.{name}"


def _require_stated(rig: RigConfig, name: str, u95: float, src: str, judged: str) -> None:
    """On a rig that measures a valve, refuse a condition's reading whose uncertainty
    ``u95`` (as the rig states it: RigConfig.reading_u95) is none: taken as exact, a
    reading at the band's edge shows the condition met where the sensor alone could put
    it there (the simulated rig's world "twin" reads exactly; a replay judges software)."""
    from drivers.backends import BACKENDS

    if BACKENDS[rig.backend].measures_a_valve and u95 == 0.0:
        raise ConfigError(f"{rig.origin}: {_u95_stated_in(name, src)}: the {name} reading "
                          f"states no uncertainty (0 or not given), so {judged} cannot be "
                          "shown met: no sensor is exact; enter its datasheet's")


def check_conditions_measured(plan: Plan, rig: RigConfig) -> None:
    """Refuse a plan whose test conditions the rig cannot read: a knock it could never
    show to have been fired in the plan's oil would wait for ever or never PASS; nor at
    the plan's flow, when the rig reads it with an uncertainty as wide as the band."""
    src = reading_source(rig, FLOW)
    if src is not None:
        for case in plan.cases:
            u95 = rig.reading_u95(FLOW, case.q20_lpm, src)
            _require_stated(rig, FLOW, u95, src,
                            "the steady state's flow band (steady_state.band_q20_lpm)")
            if u95 >= plan.steady.band_q20_lpm:
                raise ConfigError(
                    f"{rig.origin}: {_u95_stated_in(FLOW, src)}: the flow reading's "
                    f"uncertainty ({u95:.3g} l/min at q20 = {case.q20_lpm:g} l/min, case "
                    f"{case.id}) is no smaller than the plan's band "
                    f"(steady_state.band_q20_lpm = {plan.steady.band_q20_lpm:g} l/min, "
                    f"{plan.origin}): no reading could show the flow inside it; widen the "
                    "band or read the flow better")
    cond = plan.conditions
    if cond.oil_temp_degc is None:
        return
    src = reading_source(rig, OIL)
    if src is not None:
        # the reading must be its uncertainty inside the band: one as wide leaves none
        u95 = rig.reading_u95(OIL, cond.oil_temp_degc, src)
        _require_stated(rig, OIL, u95, src,
                        "the plan's oil condition (conditions.oil_temp_band_degc)")
        if u95 >= cond.oil_temp_band_degc:
            raise ConfigError(
                f"{rig.origin}: {_u95_stated_in(OIL, src)}: the oil reading's "
                f"uncertainty ({u95:.3g} K) is no smaller than the plan's band "
                f"(conditions.oil_temp_band_degc = {cond.oil_temp_band_degc:g} C, "
                f"{plan.origin}): no reading could show the oil inside it; widen the band "
                f"or read the oil with a better sensor")
        return
    raise ConfigError(f"{rig.origin}: the plan's conditions.oil_temp_degc ({plan.origin}) "
                      f"needs the oil's temperature, and the rig reads none: give it a "
                      f"daq.channels entry or a can.map entry named {OIL}, or leave "
                      f"conditions.oil_temp_degc out of the plan (no test condition)")


def transducer_reach(rig: RigConfig) -> dict[str, tuple[float, str]]:
    """How far each channel can be measured from the twin's: no further than the span its
    calibration reads short of the rails (for unfailable_tolerances)."""
    return {ch.name: reading_reach(ch.name, *ch.calibration.readable_range(), ch.unit,
                                   f"{rig.origin}: daq.channels {ch.name}: its calibration "
                                   f"over {ch.min_v:g} .. {ch.max_v:g} V")
            for ch in rig.channels}


def check_tolerances_judge(plan: Plan, rig: RigConfig) -> None:
    """Refuse a plan tolerance that no reading of this rig could fail (as wide as its
    transducer reads): every knock would pass it whatever the valve did."""
    if wide := unfailable_tolerances(plan.tolerances, transducer_reach(rig)):
        raise ConfigError("\n".join(f"{plan.origin}: report.{line}; a tolerance must be "
                                     "narrower than that to judge a knock" for line in wide))


def check_tolerances_provable(plan: Plan, rig: RigConfig) -> None:
    """On a rig that measures a valve, refuse a plan tolerance whose measured feature its
    transducer's datasheet gives no uncertainty (``[transducer]`` left out, or all
    zero): no transducer is exact, and a knock judged with none passes on errors the
    transducer alone could make (a guard band of 0: analysis.uncertainty). The simulated
    rig and a replay judge software, not a valve; rmse tolerances carry no guard band."""
    from analysis.uncertainty import feature_u95
    from drivers.backends import BACKENDS

    if not BACKENDS[rig.backend].measures_a_valve:
        return
    sheets = rig.datasheets()
    have = {c.name for c in rig.channels}
    bare: dict[str, list[str]] = {}
    times = {f.name for f in FEATURES if f.kind == "time"}
    for f in FEATURES:
        if f.name in plan.tolerances and f.signal in have:
            nominal = {f.name: 1.0, **({f.level_of: 1.0} if f.level_of else {})}
            if feature_u95(f.name, nominal, sheets, rig.rate_hz) == 0.0:
                bare.setdefault(f.signal, []).append(f.name)
    if bare:
        raise ConfigError("\n".join(
            f"{rig.origin}: daq.channels {sig} [transducer]: no uncertainty stated "
            f"(gain_u95, offset_u95_v{', bandwidth_hz' if times & set(names) else ''}"
            f" 0 or not given), so the plan's tolerance{'s' if len(names) > 1 else ''} "
            f"{', '.join(names)} ({plan.origin}) cannot be proven met: no transducer is "
            "exact; enter its certificate's and datasheet's uncertainty"
            for sig, names in bare.items()))


def _listed(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def check_plan_on_rig(plan: Plan, rig: RigConfig) -> None:
    """Every check of a plan against a rig: what it measures, and what it can read."""
    check_signals_measured(plan, rig)
    check_tolerances_judge(plan, rig)
    check_tolerances_provable(plan, rig)
    check_conditions_measured(plan, rig)
    check_limits_readable(plan, rig)
    check_relief_readable(plan, rig)


__all__ = [
    "BENCH_READS",
    "FLOW",
    "KNOCK_HIGH_V",
    "KNOCK_LINE",
    "KNOCK_THRESHOLD_V",
    "check_conditions_measured",
    "check_plan_on_rig",
    "check_signals_measured",
    "check_tolerances_judge",
    "check_tolerances_provable",
    "conditions_on_rig",
    "reading_label",
    "reading_source",
    "transducer_reach",
]
