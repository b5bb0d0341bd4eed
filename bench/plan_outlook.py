"""What the twin says a plan's knocks will do against its own limits, before a run.

`plan check` called a plan "ok" whose over-pressure interlock sat below the peak every
knock of a case makes (p2V <= 50 bar at V = 105 cm3, where the spike is ~58 bar): the
run tripped and stopped at its first knock. The predictive interlock refuses such a
knock at the bench; this says it before anyone installs a cylinder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.config import NOMINAL_KNOCK_DELAY_S as DEFAULT_KNOCK_DELAY_S
from sim.fluid import REFERENCE_DEGC


@dataclass(frozen=True)
class CaseOutlook:
    case_id: str
    p2v_max_bar: float            # the highest over the plan's oil band
    p1_max_bar: float
    warnings: tuple[str, ...]
    # each peak at each oil the twin predicted in (the band's edges; one: the file's own)
    p2v_bar: tuple[float, ...] = ()
    p1_bar: tuple[float, ...] = ()
    oil_degc: tuple[float, ...] = ()

    def line(self) -> str:
        if not (math.isfinite(self.p2v_max_bar) and math.isfinite(self.p1_max_bar)):
            return f"case {self.case_id}: the twin gives no prediction (see its warning)"
        if len(self.oil_degc) < 2:
            return (f"case {self.case_id}: the twin predicts p2V,max {self.p2v_max_bar:.1f} "
                    f"bar, p1 max {self.p1_max_bar:.1f} bar (in its parameter file's oil, "
                    f"{REFERENCE_DEGC:g} C: the plan asks for none)")
        return (f"case {self.case_id}: the twin predicts p2V,max {_span(self.p2v_bar)} bar, "
                f"p1 max {_span(self.p1_bar)} bar in the plan's oil "
                f"({min(self.oil_degc):g} .. {max(self.oil_degc):g} C)")


def _span(values: tuple[float, ...]) -> str:
    return f"{min(values):.1f} .. {max(values):.1f}"


def _highest(values: tuple[float, ...], oils: tuple[float, ...]) -> tuple[float, str]:
    """The highest peak and where ("in oil at 36 C"); NaN if any is not finite (a NaN
    compares as under every limit)."""
    if not all(math.isfinite(v) for v in values):
        return math.nan, ""
    i = max(range(len(values)), key=values.__getitem__)
    return values[i], (f" in oil at {oils[i]:g} C" if oils else "")


def plan_outlook(plan, params=None, knock_delay_s: float = DEFAULT_KNOCK_DELAY_S,
                 rig=None) -> list[CaseOutlook]:
    """Each case's predicted peaks (the twin from the case's nominal p10 and p20, at each
    edge of the plan's oil band: the 40 C of the file alone said "ok" for a plan at
    28 +- 4 C whose knocks at 24 C peak 13 bar higher) and what the highest mean for the
    plan's limits: an interlock limit below a predicted peak by more than the
    prediction margin (the twin's known peak error) trips the run at that case's first
    knock; within the margin it may; a predictive peak limit under the peak plus the
    margin refuses the case. With the ``rig``, a tolerance its transducers cannot prove
    met (:func:`unprovable_tolerances`) is a warning of the case too."""
    from sim import load_parameters
    from sim.fluid import in_oil
    from sim.predict import predict

    params = params or load_parameters()
    # the band's edges, where the knocks may arm: the peaks move monotonically with the
    # oil's viscosity (at V = 105 cm3 the twin's p2V,max is 62.0 bar at 36 C, 57.1 at 44
    # C, 59.4 at 40; p1's rises with the heat); none asked, the file's own oil
    oils = plan.conditions.oil_edges_degc()
    twins = [in_oil(params, t) for t in oils] or [params]
    lim = plan.interlocks
    m = lim.prediction_margin_bar
    out = []
    limited = any(getattr(lim, k) is not None
                  for k in ("p2v_peak_limit_bar", "p1_peak_limit_bar"))
    refused = "; under the predictive peak limit they will be refused (REFUSED)" \
        if limited else ""
    for c in plan.cases:
        try:
            preds = [predict(c.case(), p, c.p10_bar, c.p20_bar, knock_delay_s)
                     for p in twins]
        except Exception as e:   # a case the twin cannot run: said, never a crash
            out.append(CaseOutlook(c.id, math.nan, math.nan, (
                f"case {c.id}: the twin could not predict its knocks ({type(e).__name__}: "
                f"{e}): nothing says how they compare with the limits{refused}",)))
            continue
        p2v = tuple(float(r.p2v_max_bar) for r in preds)
        p1 = tuple(float(r.p1_max_bar) for r in preds)
        highest = {"p2V": _highest(p2v, oils), "p1": _highest(p1, oils)}
        peaks = {n: v for n, (v, _) in highest.items()}
        said = {n: f"case {c.id}: the predicted {n} peak {v:.1f} bar{at}"
                for n, (v, at) in highest.items()}
        warn = []
        blind = [n for n, v in peaks.items() if not math.isfinite(v)]
        if blind:        # a NaN compares as under every limit: never a silent "ok"
            warn.append(f"case {c.id}: the twin predicts no finite {' or '.join(blind)} "
                        "peak: nothing says how its knocks compare with the limits"
                        + refused)
        for name, key in (("p2V", "p2v_max_bar"), ("p1", "p1_max_bar")):
            limit = getattr(lim, key)
            if peaks[name] - m > limit:
                warn.append(f"{said[name]} is "
                            f"over the interlock's {name} limit {limit:g} bar by more than the "
                            f"twin's {m:g} bar margin (interlocks.{key}): its first knock "
                            "will trip the run")
            elif peaks[name] + m > limit:
                warn.append(f"{said[name]} is "
                            f"within the twin's {m:g} bar margin of the interlock's {name} "
                            f"limit {limit:g} bar (interlocks.{key}): a knock may trip the run")
        for name, key in (("p2V", "p2v_peak_limit_bar"), ("p1", "p1_peak_limit_bar")):
            limit = getattr(lim, key)
            if limit is not None and peaks[name] + m > limit:
                warn.append(f"{said[name]} plus "
                            f"the {m:g} bar margin exceeds the peak limit {limit:g} bar "
                            f"(interlocks.{key}): its knocks will be refused (REFUSED)")
        if rig is not None:
            warn += unprovable_tolerances(plan, c, twins, rig, knock_delay_s)
        out.append(CaseOutlook(c.id, peaks["p2V"], peaks["p1"], tuple(warn), p2v, p1, oils))
    return out


def unprovable_tolerances(plan, case, twins, rig, knock_delay_s: float) -> list[str]:
    """The plan's feature tolerances no knock of ``case`` can be proven to meet on
    ``rig``: a knock passes a tolerance only when |error| + U stays inside it (U: the
    measured feature's expanded uncertainty from its transducer's datasheet,
    analysis.uncertainty), so a tolerance no wider than U fails every knock, error or
    none: a campaign that could only end FAIL. U at the twin's predicted knock in each
    twin (the oil band's edges), the smallest: said only where no knock could pass."""
    from analysis.feature_specs import FEATURES
    from analysis.features import knock_features
    from analysis.uncertainty import feature_u95
    from sim.predict import RATE_HZ, predicted_traces

    specs = {f.name: f for f in FEATURES}
    judged = {n: tol for n, tol in plan.tolerances.items() if n in specs}
    if not judged:
        return []
    md = rig.datasheets()
    u: dict[str, float] = dict.fromkeys(judged, math.inf)
    values: dict[str, float] = {}
    for p in twins:
        t, sig = predicted_traces(case.case(), p, case.p10_bar, case.p20_bar, knock_delay_s)
        f = knock_features(t, sig["p1_bar"], sig["p2v_bar"], sig["x_mm"], rate_hz=RATE_HZ,
                           l0_mm=p.si("prv.l0") * 1e3, p20_bar=case.p20_bar,
                           settle_band=plan.steady.settle_band_fraction)
        for name in judged:
            if (ui := feature_u95(name, f, md, rig.rate_hz)) < u[name]:
                u[name], values[name] = ui, f[name]
    out = []
    for name, tol in judged.items():
        if math.isfinite(u[name]) and u[name] >= tol:
            s = specs[name]
            out.append(f"case {case.id}: the tolerance {name} = {tol:g} {s.unit} cannot be "
                       f"proven met on this rig: the measured {s.description} carries an "
                       f"expanded uncertainty of {u[name]:.3g} {s.unit} (95 %, the "
                       f"{s.signal} transducer's datasheet in {rig.origin}, at the twin's "
                       f"{values[name]:.4g} {s.unit}); a knock passes only when its error "
                       "plus that stays inside the tolerance, so every knock will FAIL it")
    return out


def outlook_warnings(plan, params=None, knock_delay_s: float = DEFAULT_KNOCK_DELAY_S,
                     rig=None) -> list[str]:
    """Every case's warnings of :func:`plan_outlook`, in the plan's order: what a run
    says before its preflight and keeps in run.json (the terminal's lines were read by
    no automation). A case the twin cannot predict ahead is a warning too, never a
    reason not to run: each knock's own prediction then says what it says."""
    return [w for o in plan_outlook(plan, params, knock_delay_s, rig) for w in o.warnings]


__all__ = ["CaseOutlook", "outlook_warnings", "plan_outlook", "unprovable_tolerances"]
