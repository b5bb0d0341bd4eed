"""Plan files for tests and benchmarks that run the CLI on a plan of their own, and the
shipped plan cut to its first case for tests that run the bench in-process."""

from __future__ import annotations

from dataclasses import replace

ONE_CASE_PLAN = """[plan]
name = "{name}"
description = "{description}"

[defaults]
p10_bar = 80.0
p20_bar = 20.0
repetitions = {repetitions}

[[cases]]
id = "V105_q10"
volume_cm3 = 105.0
q20_lpm = 10.0

[report]
p2v_max_bar = 5.0
p2e_bar = 1.5
settled_s = 0.01
rmse_p2v_bar = 3.0
"""


def one_case_plan(repetitions: int, name: str, description: str) -> str:
    """A plan TOML: case V105_q10 knocked ``repetitions`` times, with report tolerances
    (a plan without them ends FAIL: no tolerance could be evaluated)."""
    return ONE_CASE_PLAN.format(repetitions=repetitions, name=name, description=description)


def first_case(repetitions: int = 1, **windows):
    """The shipped plan with only its first case (V105_q10), knocked ``repetitions``
    times; ``windows`` replaces fields of its trigger windows."""
    from bench.plan import load_plan

    plan = load_plan()
    return replace(plan, cases=(replace(plan.cases[0], repetitions=repetitions),),
                   windows=replace(plan.windows, **windows))
