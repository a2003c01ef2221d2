"""The implicit gradient's refusal: an equilibrium where the implicit function theorem does not apply."""
from __future__ import annotations


class EquilibriumError(RuntimeError):
    """The gradient through this equilibrium would be meaningless, and is refused.

    Raised where the Hessian in the free unknowns is singular or indefinite (the message names its
    smallest eigenvalue), where the adjoint system J^T lambda = dL/du cannot be solved, where the forward
    solve did not converge, or where a contact sits at a change of its terms' branch (a tether's cap).
    ``reason`` is one of "indefinite", "singular", "adjoint", "not_converged", "branch".
    """

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason
