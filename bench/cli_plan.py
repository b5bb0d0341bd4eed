"""``prvbench plan check`` and ``prvbench plan list``: test plans before a run."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plan", help="check a test plan, list the shipped plans")
    ps = p.add_subparsers(dest="plan_command", required=True, metavar="ACTION")
    c = ps.add_parser("check", help="validate a plan (and a rig config); print it resolved",
                      description="Validate PLAN (and --rig) against their schemas and print "
                                  "the resolved plan: cases, knocks, limits, tolerances. "
                                  "Exit 2 with every problem named if either is invalid.")
    c.add_argument("plan", help="shipped plan name or a plan TOML")
    c.add_argument("--rig", default=None, help="also validate this rig (sim, ni or a TOML)")
    c.add_argument("--params", type=Path, default=None, metavar="TOML",
                   help="the twin parameter file the run will use, for the predicted peaks "
                        "(default: the shipped one)")
    c.set_defaults(func=run_check)
    ls = ps.add_parser("list", help="the plans shipped with prvbench, a line each")
    ls.set_defaults(func=run_list)


def run_check(args: argparse.Namespace) -> int:
    from bench.plan import load_plan
    from bench.plan_outlook import DEFAULT_KNOCK_DELAY_S, plan_outlook

    plan = load_plan(args.plan)
    params = None
    if args.params is not None:
        from sim import load_parameters

        params = load_parameters(args.params)
    for line in plan.describe():
        print(line)
    from bench.run import check_twin_in_conditions

    check_twin_in_conditions(plan, params)      # the twin in the plan's oil
    delay_s, rig = DEFAULT_KNOCK_DELAY_S, None
    if args.rig:
        from bench.plan_on_rig import check_plan_on_rig, conditions_on_rig
        from drivers.config import load_rig_config

        rig = load_rig_config(args.rig)
        delay_s = rig.knock_delay_s
        check_plan_on_rig(plan, rig)
        if line := conditions_on_rig(plan, rig):
            print(f"  {line}")
        from bench.relief import relief_on_rig

        if line := relief_on_rig(plan, rig):
            print(f"  {line}")
        from bench.run import require_traceable

        require_traceable(rig)            # no hardware needed: the rig file and today
        if rig.can is not None:       # said before the run, not only at its bring-up
            from drivers.can_gateway import CanGateway
            from drivers.health import RedundancyCheck

            for w in RedundancyCheck(rig).blind_to(CanGateway(rig.can, rig.origin).cycle_s):
                print(f"warning: {w}")
        print(f"rig {rig.name} ({rig.origin}): backend {rig.backend}, "
              f"{len(rig.channels)} channels at {rig.rate_hz:g} S/s, chunk {rig.chunk_s:g} s, "
              f"CAN {rig.can.interface + ':' + str(rig.can.channel) if rig.can else 'none'}")
    # the twin ahead of the bench: a limit a case's peak is over, said before the run
    outlook = plan_outlook(plan, params, delay_s, rig)
    warnings = [w for o in outlook for w in o.warnings]
    for o in outlook:
        print(f"  {o.line()}")
    for w in warnings:
        print(f"warning: {w}")
    print(f"ok ({len(warnings)} warning(s): the plan is valid, but see above)" if warnings
          else "ok")
    return 0


def run_list(args: argparse.Namespace) -> int:
    from bench.plan import SHIPPED, load_plan

    for name in SHIPPED:
        p = load_plan(name)
        print(f"{name:10s} {p.knocks():3d} knocks in {len(p.cases)} cases  {p.description}")
    return 0
