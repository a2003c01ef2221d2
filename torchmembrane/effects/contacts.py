"""The preconditioner block of a point contact, shared by the obstacle effects."""
from __future__ import annotations

import torch

from ..optim.preconditioner import point_gram
from .base import HessianShare


@torch.no_grad()
def move_surface_at_contacts(problem, mask: torch.Tensor, delta: torch.Tensor) -> int:
    """Move r(s*) of the masked contacts by ``delta`` (M, 3); returns how many moved.

    The control points of each contact's element get the least-norm change that moves
    r(s*) by Delta (a predictor's warm start; the next solve corrects the rest),

        Delta X_j = phi_j(s*) Delta / sum_k phi_k(s*)^2.
    """
    if not bool(mask.any()):
        return 0
    phi = problem.contact.phi[0][mask]  # (K, 12) basis values at s*
    index = problem.contact.index[mask]  # (K, 12)
    change = phi[..., None] * (delta[mask] / (phi**2).sum(-1, keepdim=True))[:, None, :]  # (K, 12, 3)
    flat = problem.membrane.control_points.view(-1, 3)
    flat.index_add_(0, index.reshape(-1), change.reshape(-1, 3))
    return int(mask.sum())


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
