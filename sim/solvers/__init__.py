"""Solvers of the twin behind one advance protocol (see :class:`sim.solvers.base.Solver`)."""

from sim.solvers.base import Samples, Solver
from sim.solvers.fast import FastSolver
from sim.solvers.reference import ReferenceSolver

__all__ = ["FastSolver", "ReferenceSolver", "Samples", "Solver"]
