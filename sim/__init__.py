"""The digital twin of the Fig.2 bench (paper.md section 3, MODEL-NOTES.md).

Public surface (imported on first use: ``import sim.features`` costs numpy only, while
the solvers bring numba and scipy):
    load_parameters, Parameters, ParameterError   the documented parameter file
    Case                                          scenario overrides of one run
    simulate, SimResult                           one knock, arrays with units
    prepare                                       operating point + kernel vectors
    solve_steady_state, SteadyState               the state before the knock
    FastSolver, ReferenceSolver                   the advance protocol's two solvers
    paper_table                                   the H1-H13 acceptance table
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "paper_table": "sim.acceptance", "Case": "sim.case",
    "ParameterError": "sim.parameters", "Parameters": "sim.parameters",
    "load_parameters": "sim.parameters", "SimResult": "sim.simulation",
    "prepare": "sim.simulation", "simulate": "sim.simulation", "FastSolver": "sim.solvers",
    "ReferenceSolver": "sim.solvers", "SteadyState": "sim.steady_state",
    "SteadyStateError": "sim.steady_state", "solve_steady_state": "sim.steady_state",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'sim' has no attribute {name!r}")


__all__ = sorted(_EXPORTS)
