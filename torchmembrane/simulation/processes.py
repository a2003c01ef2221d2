"""The processes every scene with obstacles or a re-parametrization has: prescribed motion, re-parametrization."""
from __future__ import annotations

import torch

from ..process import Event, Process, StepContext
from .remesh import Reparametrizer


class PrescribedMotion:
    """``motion(t, obstacles) -> (M, 3)``: the scene's motions for its own obstacles, the others where they are.

    Obstacle k of the scene file has id k; an obstacle a process added (another id) keeps
    its position.

    Args:
        obstacles: the scene's ObstacleConfig entries (their ``position_at(t)``).
    """

    def __init__(self, obstacles):
        self.configs = tuple(obstacles)

    def __call__(self, t: float, obstacles) -> torch.Tensor:
        table = torch.tensor([o.position_at(t) for o in self.configs], dtype=obstacles.points.dtype,
                             device=obstacles.points.device)  # (n, 3)
        ids = obstacles.ids
        if ids.shape[0] == table.shape[0] and bool((ids == torch.arange(len(ids), device=ids.device)).all()):
            return table
        known = ids < table.shape[0]
        picked = table[ids.clamp(max=max(table.shape[0] - 1, 0))] if table.shape[0] else obstacles.points
        return torch.where(known[:, None], picked, obstacles.points)


class ObstacleMotion(Process):
    """Moves the obstacles to their prescribed positions at the end of the step."""

    name = "motion"
    phase = "before"
    order = 30

    def step(self, ctx: StepContext) -> list[Event]:
        targets = ctx.targets
        if targets is not None:
            ctx.obstacles.move_to(targets)
        return []


class Reparametrize(Process):
    """Before every ``every``-th time step: regular elements again, the shape kept (simulation.remesh).

    Its count of steps is a buffer, so a resumed run re-parametrizes before the same steps.
    """

    name = "reparametrize"
    phase = "before"
    order = 10

    def __init__(self, reparametrizer: Reparametrizer, every: int = 1):
        super().__init__()
        if not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an integer >= 1, got {every!r}")
        self.__dict__["reparametrizer"] = reparametrizer  # not a submodule: its buffers are built, not state
        self.every = every
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))  # steps seen so far

    def step(self, ctx: StepContext) -> list[Event]:
        if int(self.steps) % self.every == 0:
            self.reparametrizer.step(ctx.problem.membrane)
        self.steps += 1
        return []
