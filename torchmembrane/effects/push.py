"""Pushing barbed ends (paper section 3.1, Penalty 1): mu_push sum (d_-)^2 over all obstacles."""
from __future__ import annotations

import torch

from pydantic import Field

from ..config import Config, Positive, choice
from ..energies import Push
from ..process import Event, Process, StepContext
from .base import Effect, HessianShare, register_effect
from .contacts import contact_gram, move_surface_at_contacts


class PushConfig(Config):
    """[effects.push]: mu_push in pN/nm (Table 1: 1e3)."""

    mu_push: Positive = Field(description="an obstacle outside the cell (signed distance d < 0) costs mu_push d^2, "
                                          "pN/nm (Table 1: 1e3)")
    predictor: choice("off", "touch", "elastic") = Field("off", description=(
        'before the obstacles move, move the surface along its normal with every obstacle that pushes it or '
        'holds an engaged tether, and to touch every other one that would end up outside it, so that the '
        'next solve starts in contact: "touch" moves the contact element alone (least-norm), "elastic" the '
        'whole surface at least bending cost (one solve with the exact Hessian; use it with the tether '
        'predictor off); "off" leaves the penalties to do it'))


@torch.no_grad()
def contact_moves(problem, new_points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Which contacts the surface should follow as the obstacles move to ``new_points``, and how far.

    At the contact point s* (re-projected here) an obstacle moving by Delta changes its distance
    d by -Delta . n, to d' = d - Delta . n.  The surface moves along n by delta, so that

    * an obstacle that pushes (d < 0) or holds an engaged tether (tethered, 0 < d < d_c, when
      the scene has a tether term) keeps its distance: delta = Delta . n;
    * any other obstacle that would end outside (d' < 0) just touches: delta = -d';
    * the rest are left alone.

    Returns the mask (M,) of the contacts that move, delta (M,) in nm and the normals n (M, 3).
    """
    obstacles = problem.obstacles
    problem.freeze()
    d, normals = problem.contact_distances()
    along = ((new_points - obstacles.points) * normals).sum(-1)
    keep = d < 0
    tether = problem.energy.terms["tether"] if "tether" in problem.energy.terms else None
    if tether is not None:
        keep |= obstacles.tethered & (d > 0) & (d < tether.breaking_distances(d, obstacles.f_max))
    touch = ~keep & (d - along < 0)
    delta = torch.where(keep, along, torch.where(touch, along - d, torch.zeros_like(d)))
    return (keep | touch) & (delta != 0), delta, normals


@torch.no_grad()
def touch_pushing_obstacles(problem, new_points: torch.Tensor, elastic: bool = False) -> int:
    """Move the surface with the obstacles it is in contact with or would let through; how many moved.

    The targets are :func:`contact_moves`: the solve then starts in contact instead of with the push
    penalty's force 2 mu_push |d'|, far from the equilibrium, where Newton's quadratic model is poor.

    * ``elastic=False``: r(s*) moves by delta n, the contact element alone
      (contacts.move_surface_at_contacts), a sharp bump;
    * ``elastic=True``: the normal displacements w of all control points that move the
      contacts by delta at least cost in the exact Hessian H at the current shape,

          min 1/2 w^T H w  subject to  J w = delta,   w = H^-1 J^T (J H^-1 J^T)^-1 delta,

      with J_kj = phi_j(s*_k) (nu_j . n_k), the first-order change of d_k: the linear
      response of the membrane, one factorization and one solve per contact.
    """
    obstacles = problem.obstacles
    if obstacles is None or len(obstacles) == 0:
        return 0
    mask, delta, normals = contact_moves(problem, new_points)
    if not bool(mask.any()):
        return 0
    if not elastic:
        return move_surface_at_contacts(problem, mask, delta[:, None] * normals)
    from ..simulation.coordinates import NormalCoordinates  # effects sit below simulation: no cycle at import

    coords = NormalCoordinates(problem.membrane)
    apply = problem.exact_hessian(coords.directions(), coords.reduction()).factorize(coords.w)
    index, phi = problem.contact.index[mask], problem.contact.phi[0][mask]  # (K, 12)
    nu = coords.normals.reshape(-1, 3)[index]  # (K, 12, 3)
    jac = torch.zeros(index.shape[0], coords.w.numel(), dtype=phi.dtype, device=phi.device)
    jac.scatter_add_(1, index, phi * (nu * normals[mask][:, None, :]).sum(-1))  # (K, C)
    y = torch.stack([apply(row) for row in jac], dim=1)  # (C, K) H^-1 J^T
    w = y @ torch.linalg.solve(jac @ y, delta[mask])
    coords.w.copy_(w.view_as(coords.w))
    coords.apply()
    return int(mask.sum())


class PushPredictor(Process):
    """Before the obstacles move: the surface touches the obstacles it would have let through."""

    name = "push_predictor"
    phase = "before"
    order = 25  # after the tether predictor, before the motion

    def __init__(self, elastic: bool):
        super().__init__()
        self.elastic = elastic

    def step(self, ctx: StepContext) -> list[Event]:
        if ctx.targets is not None:
            touch_pushing_obstacles(ctx.problem, ctx.targets, elastic=self.elastic)
        return []


@register_effect
class PushEffect(Effect):
    """An obstacle outside the cell (d < 0) costs mu_push d^2 and pushes with 2 mu_push |d|."""

    name = "push"
    Config = PushConfig
    contact_local = True

    def build(self, context):
        return {"push": Push(self.config.mu_push)}

    def processes(self) -> list[Process]:
        if self.config.predictor == "off":
            return []
        return [PushPredictor(elastic=self.config.predictor == "elastic")]

    def hessian(self, problem) -> HessianShare:
        """Gauss-Newton blocks 2 mu_push (phi phi^T) kron (n n^T) at the contacts with d < 0."""
        d, normals = problem.contact_distances()
        weight = torch.where(d < 0, 2 * self.config.mu_push, 0.0)
        return contact_gram(problem, weight, normals)

    def branch_distances(self, problem, distances):
        """|d|: the penalty's second derivative jumps from 2 mu_push to 0 at d = 0."""
        return distances.abs()

    def obstacle_forces(self, problem, distances):
        return 2 * self.config.mu_push * torch.clamp(-distances, min=0.0)
