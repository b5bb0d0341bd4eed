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


@dataclass(frozen=True)
class CaseOutlook:
    case_id: str
    p2v_max_bar: float
    p1_max_bar: float
    warnings: tuple[str, ...]

    def line(self) -> str:
        if not (math.isfinite(self.p2v_max_bar) and math.isfinite(self.p1_max_bar)):
            return f"case {self.case_id}: the twin gives no prediction (see its warning)"
        return (f"case {self.case_id}: the twin predicts p2V,max {self.p2v_max_bar:.1f} bar, "
                f"p1 max {self.p1_max_bar:.1f} bar")


def plan_outlook(plan, params=None, knock_delay_s: float = DEFAULT_KNOCK_DELAY_S
                 ) -> list[CaseOutlook]:
    """Each case's predicted peaks (the twin from the case's nominal p10 and p20) and
    what they mean for the plan's limits: an interlock limit below a predicted peak by
    more than the prediction margin (the twin's known peak error) trips the run at that
    case's first knock; within the margin it may; a
    predictive peak limit under the peak plus the margin refuses the case."""
    from sim import load_parameters
    from sim.predict import predict

    params = params or load_parameters()
    lim = plan.interlocks
    m = lim.prediction_margin_bar
    out = []
    limited = any(getattr(lim, k) is not None
                  for k in ("p2v_peak_limit_bar", "p1_peak_limit_bar"))
    refused = "; under the predictive peak limit they will be refused (REFUSED)" \
        if limited else ""
    for c in plan.cases:
        try:
            pred = predict(c.case(), params, c.p10_bar, c.p20_bar, knock_delay_s)
        except Exception as e:   # a case the twin cannot run: said, never a crash
            out.append(CaseOutlook(c.id, math.nan, math.nan, (
                f"case {c.id}: the twin could not predict its knocks ({type(e).__name__}: "
                f"{e}): nothing says how they compare with the limits{refused}",)))
            continue
        peaks = {"p2V": pred.p2v_max_bar, "p1": pred.p1_max_bar}
        warn = []
        blind = [n for n, v in peaks.items() if not math.isfinite(v)]
        if blind:        # a NaN compares as under every limit: never a silent "ok"
            warn.append(f"case {c.id}: the twin predicts no finite {' or '.join(blind)} "
                        "peak: nothing says how its knocks compare with the limits"
                        + refused)
        for name, key in (("p2V", "p2v_max_bar"), ("p1", "p1_max_bar")):
            limit = getattr(lim, key)
            if peaks[name] - m > limit:
                warn.append(f"case {c.id}: the predicted {name} peak {peaks[name]:.1f} bar is "
                            f"over the interlock's {name} limit {limit:g} bar by more than the "
                            f"twin's {m:g} bar margin (interlocks.{key}): its first knock "
                            "will trip the run")
            elif peaks[name] + m > limit:
                warn.append(f"case {c.id}: the predicted {name} peak {peaks[name]:.1f} bar is "
                            f"within the twin's {m:g} bar margin of the interlock's {name} "
                            f"limit {limit:g} bar (interlocks.{key}): a knock may trip the run")
        for name, key in (("p2V", "p2v_peak_limit_bar"), ("p1", "p1_peak_limit_bar")):
            limit = getattr(lim, key)
            if limit is not None and peaks[name] + m > limit:
                warn.append(f"case {c.id}: the predicted {name} peak {peaks[name]:.1f} bar plus "
                            f"the {m:g} bar margin exceeds the peak limit {limit:g} bar "
                            f"(interlocks.{key}): its knocks will be refused (REFUSED)")
        out.append(CaseOutlook(c.id, pred.p2v_max_bar, pred.p1_max_bar, tuple(warn)))
    return out


def outlook_warnings(plan, params=None, knock_delay_s: float = DEFAULT_KNOCK_DELAY_S
                     ) -> list[str]:
    """Every case's warnings of :func:`plan_outlook`, in the plan's order: what a run
    says before its preflight and keeps in run.json (the terminal's lines were read by
    no automation). A case the twin cannot predict ahead is a warning too, never a
    reason not to run: each knock's own prediction then says what it says."""
    return [w for o in plan_outlook(plan, params, knock_delay_s) for w in o.warnings]


__all__ = ["CaseOutlook", "outlook_warnings", "plan_outlook"]
