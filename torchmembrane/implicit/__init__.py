"""Gradients of solved shapes with respect to the model's parameters, by the implicit function theorem.

    Equilibrium      X*(theta, start): the quasistatic solve as a differentiable function
    trajectory       a chain of equilibria, the gradient carried back through the steps
    EquilibriumError the refusal where the gradient would be meaningless
    directional_difference  central finite differences of full solves (for checks)
    local_root       the residual's root by Newton's method, no solver path (for checks on small problems)

The derivation is in docs/implicit.md (and docs/model.md, "Differentiating through the equilibrium").
"""
from .equilibrium import Equilibrium, trajectory
from .errors import EquilibriumError
from .finite_difference import directional_difference, local_root

__all__ = ["Equilibrium", "EquilibriumError", "directional_difference", "local_root", "trajectory"]
