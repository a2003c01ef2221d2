"""Optimizers for the quasistatic flow: a pure line search and a preconditioned L-BFGS."""
from .lbfgs import PreconditionedLBFGS, SolveResult
from .linesearch import LineSearchResult, backtracking

__all__ = ["LineSearchResult", "PreconditionedLBFGS", "SolveResult", "backtracking"]
