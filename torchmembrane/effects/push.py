"""Pushing barbed ends (paper section 3.1, Penalty 1): mu_push sum (d_-)^2 over all obstacles."""
from __future__ import annotations

import torch

from pydantic import Field

from ..config import Config, Flag, Positive
from ..energies import Push
from ..process import Event, Process, StepContext
from .base import Effect, HessianShare, register_effect
from .contacts import contact_gram, move_surface_at_contacts


class PushConfig(Config):
    """[effects.push]: mu_push in pN/nm (Table 1: 1e3)."""

    mu_push: Positive = Field(description="an obstacle outside the cell (signed distance d < 0) costs mu_push d^2, "
                                          "pN/nm (Table 1: 1e3)")
    predictor: Flag = Field(False, description="before the obstacles move, move the surface along its normal "
                                               "ahead of every obstacle that would end up outside it (the next "
                                               "solve starts in contact instead of with the penalty's full force)")


@torch.no_grad()
def touch_pushing_obstacles(problem, new_points: torch.Tensor) -> int:
    """Move the surface to touch every obstacle that its coming move would carry outside; how many moved.

    At the contact point s* (re-projected here) an obstacle moving from F to F' has the
    distance d' = d - (F' - F) . n.  Where d' < 0 the surface point r(s*) moves by -d' n
    (contacts.move_surface_at_contacts), so the solve starts at d' = 0 instead of with the
    push penalty's force 2 mu_push |d'|, far from the equilibrium, where its exact Hessian is
    indefinite.
    """
    obstacles = problem.obstacles
    if obstacles is None or len(obstacles) == 0:
        return 0
    problem.freeze()
    d, normals = problem.contact_distances()
    ahead = d - ((new_points - obstacles.points) * normals).sum(-1)
    return move_surface_at_contacts(problem, ahead < 0, -ahead.clamp(max=0.0)[:, None] * normals)


class PushPredictor(Process):
    """Before the obstacles move: the surface touches the obstacles it would have let through."""

    name = "push_predictor"
    phase = "before"
    order = 25  # after the tether predictor, before the motion

    def step(self, ctx: StepContext) -> list[Event]:
        if ctx.targets is not None:
            touch_pushing_obstacles(ctx.problem, ctx.targets)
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
        return [PushPredictor()] if self.config.predictor else []

    def hessian(self, problem) -> HessianShare:
        """Gauss-Newton blocks 2 mu_push (phi phi^T) kron (n n^T) at the contacts with d < 0."""
        d, normals = problem.contact_distances()
        weight = torch.where(d < 0, 2 * self.config.mu_push, 0.0)
        return contact_gram(problem, weight, normals)

    def obstacle_forces(self, problem, distances):
        return 2 * self.config.mu_push * torch.clamp(-distances, min=0.0)
