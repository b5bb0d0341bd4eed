"""The digital twin of the Fig.2 bench (paper.md section 3, MODEL-NOTES.md).

Public surface:
    load_parameters, Parameters, ParameterError   the documented parameter file
    Case                                          scenario overrides of one run
    simulate, SimResult                           one knock, arrays with units
    prepare                                       operating point + kernel vectors
    solve_steady_state, SteadyState               the state before the knock
    FastSolver, ReferenceSolver                   the advance protocol's two solvers
    paper_table                                   the H1-H13 acceptance table
"""

from sim.acceptance import paper_table
from sim.case import Case
from sim.parameters import ParameterError, Parameters, load_parameters
from sim.simulate import SimResult, prepare, simulate
from sim.solvers import FastSolver, ReferenceSolver
from sim.steady_state import SteadyState, SteadyStateError, solve_steady_state

__all__ = [
    "Case", "FastSolver", "ParameterError", "Parameters", "ReferenceSolver", "SimResult",
    "SteadyState", "SteadyStateError", "load_parameters", "paper_table", "prepare",
    "simulate", "solve_steady_state",
]
