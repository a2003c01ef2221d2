"""The preconditioner block of a point contact, shared by the obstacle effects."""
from __future__ import annotations

import torch

from ..optim.preconditioner import point_gram
from .base import HessianShare


def contact_gram(problem, weight: torch.Tensor, normals: torch.Tensor) -> HessianShare:
    """sum_i w_i (phi_i phi_i^T) kron (n_i n_i^T) at the frozen contact points s*_i (empty if all w_i = 0).

    Args:
        problem: the QuasistaticProblem (its frozen contact points).
        weight: (M,) weights in pN/nm; normals: (M, 3) unit normals at the contacts.
    """
    if not bool((weight > 0).any()):
        return HessianShare()
    params = problem.contact.params.cpu().double().numpy()
    matrix = point_gram(problem.membrane.grid, params, weight.cpu().double().numpy(),
                        normals.cpu().double().numpy())
    return HessianShare(matrices=[matrix])
