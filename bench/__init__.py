"""prvbench bench room: the real-time loop, test plans, interlocks, the ``prvbench`` CLI.

Public surface (imported on first use):
    load_plan, Plan, PlanError     test plans, strictly validated
    run, RunResult                 a whole plan on a rig, with its verdict
"""

from __future__ import annotations

import importlib

_EXPORTS = {"load_plan": "bench.plan", "Plan": "bench.plan", "PlanError": "bench.plan",
            "run": "bench.run", "RunResult": "bench.run"}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'bench' has no attribute {name!r}")


__all__ = sorted(_EXPORTS)
