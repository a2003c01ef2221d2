"""Breakable tethers (paper eq. 2 and section 5.2): capped springs to the tethered obstacles.

The energy is :class:`torchmembrane.energies.Tether`, k/2 min(d_+, d_c)^2 with
d_c = F_max / k; an obstacle's own F_max (``obstacles.f_max``, NaN for the scene-wide
``f_max``) overrides it.  The effect brings two processes:

* :class:`TetherRupture` (after every solve): a tether whose tension k d exceeds its
  F_max breaks; all such tethers break at once and the solve repeats until none does.
  With ``[time] refine_events`` it also cuts a step into ``REFINE_SUBSTEPS`` while a
  tether is above ``REFINE_FRACTION`` of F_max (so the rupture time is resolved finer
  than dt), and into as many as it takes for the obstacle of an engaged tether
  (0 < d < d_c) to move at most d_c / 2 per step: a longer move can carry the descent
  past the cap, where the tether exerts no force, and break it although its
  equilibrium tension is below F_max.
* :class:`TetherPredictor` (before the obstacles move, ``predictor = true``): the
  surface at every engaged tether moves with its obstacle, so the next solve starts
  with the tether as stretched as it was (see :func:`follow_engaged_tethers`).
"""
from __future__ import annotations

import math

import torch

from pydantic import Field

from ..config import Config, Flag, Positive
from ..energies import Tether
from ..process import Event, Process, StepContext
from .base import Effect, HessianShare, register_effect
from .contacts import contact_gram, move_surface_at_contacts

REFINE_FRACTION = 0.8  # cut steps while a tether's tension is above this fraction of F_max
REFINE_SUBSTEPS = 4  # into this many


class TetherConfig(Config):
    """[effects.tether]: mu_tether (spring constant k, pN/nm), f_max (pN); predictor (see the module)."""

    mu_tether: Positive = Field(description="spring constant k of the tether springs, pN/nm")
    f_max: Positive = Field(description="rupture force F_max: a tether whose tension k d exceeds it breaks, pN "
                                        "(an obstacle's own f_max overrides it)")
    predictor: Flag = Field(True, description="before the obstacles move, move the surface at every engaged "
                                              "tether with its obstacle (the next solve starts as stretched)")


def _state(problem, term: Tether):
    """Distances d (M,), the tethered mask, per-obstacle F_max (M,) and d_c (M,) at the frozen contacts."""
    obstacles = problem.obstacles
    d = problem.distances()
    return d, obstacles.tethered, obstacles.f_max, term.breaking_distances(d, obstacles.f_max)


@torch.no_grad()
def follow_engaged_tethers(problem, term: Tether, new_points: torch.Tensor) -> int:
    """Move the surface at every engaged tether by its obstacle's coming move; returns how many moved.

    A tether is engaged when it is tethered and 0 < d < d_c at the contact point s*
    (re-projected here).  For an obstacle moving by Delta, r(s*) moves by Delta
    (contacts.move_surface_at_contacts), a predictor that keeps the shape on the branch that depends continuously on time
    (paper, section 2) when an obstacle moves further in one step than the cap length.
    """
    obstacles = problem.obstacles
    if obstacles is None or not bool(obstacles.tethered.any()):
        return 0
    problem.freeze()  # contact points of the current shape (a re-parametrization may have moved s*)
    d, tethered, _, d_c = _state(problem, term)
    engaged = tethered & (d > 0) & (d < d_c)
    delta = new_points - obstacles.points
    engaged &= torch.linalg.vector_norm(delta, dim=-1) > 0
    return move_surface_at_contacts(problem, engaged, delta)


class TetherPredictor(Process):
    """Before the obstacles move: the surface follows every engaged tether (:func:`follow_engaged_tethers`)."""

    name = "tether_predictor"
    phase = "before"
    order = 20  # after the re-parametrization, before the motion

    def __init__(self, term: Tether):
        super().__init__()
        self.term = term

    def step(self, ctx: StepContext) -> list[Event]:
        if ctx.targets is not None:
            follow_engaged_tethers(ctx.problem, self.term, ctx.targets)
        return []


class TetherRupture(Process):
    """After a solve: tethers whose tension exceeds F_max break (see the module docstring)."""

    name = "tether_rupture"
    phase = "after"

    def __init__(self, term: Tether):
        super().__init__()
        self.term = term

    def substeps(self, ctx: StepContext) -> int:
        obstacles = ctx.obstacles
        if obstacles is None or not bool(obstacles.tethered.any()):
            return 1
        with torch.no_grad():
            d, tethered, limits, d_c = _state(ctx.problem, self.term)
            load = (self.term.force(d, tethered) / self.term.f_max_of(d, limits)).max().item()  # tension / F_max
            engaged = tethered & (d > 0) & (d < d_c)
            move = 0.0  # the largest coming move of an engaged tether's obstacle, in units of d_c
            if ctx.targets is not None and bool(engaged.any()):
                step_move = torch.linalg.vector_norm(ctx.targets - obstacles.points, dim=-1)
                move = float((step_move / d_c)[engaged].max())
        substeps = REFINE_SUBSTEPS if load > REFINE_FRACTION else 1
        return max(substeps, math.ceil(move / 0.5))

    def step(self, ctx: StepContext) -> list[Event]:
        obstacles = ctx.obstacles
        if obstacles is None or len(obstacles) == 0:
            return []
        with torch.no_grad():
            broken = self.term.ruptured(ctx.problem.distances(), obstacles.tethered, obstacles.f_max)
        if not bool(broken.any()):
            return []
        index = torch.nonzero(broken).flatten().tolist()
        ids = obstacles.ids[broken].tolist()
        obstacles.untether(broken)
        return [Event("rupture", {"obstacle": i, "id": k}) for i, k in zip(index, ids)]


@register_effect
class TetherEffect(Effect):
    """The springs' energy, their rupture after every solve and the predictor before the obstacles move."""

    name = "tether"
    Config = TetherConfig
    contact_local = True

    def build(self, context):
        return {"tether": Tether(self.config.mu_tether, self.config.f_max)}

    def processes(self) -> list[Process]:
        rupture = [TetherRupture(self.term)]
        return ([TetherPredictor(self.term)] if self.config.predictor else []) + rupture

    def hessian(self, problem) -> HessianShare:
        """Gauss-Newton blocks k (phi phi^T) kron (n n^T) of the stretched tethers (0 < d < d_c)."""
        d, normals = problem.contact_distances()
        obstacles = problem.obstacles
        active = obstacles.tethered & (d > 0) & (d < self.term.breaking_distances(d, obstacles.f_max))
        return contact_gram(problem, torch.where(active, self.config.mu_tether, 0.0), normals)

    def force_scale(self, grid) -> float:
        return self.config.f_max

    def branch_distances(self, problem, distances):
        """|d| and |d - d_c| for the tethered obstacles (the spring starts and is capped there), inf for the rest."""
        obstacles = problem.obstacles
        d_c = self.term.breaking_distances(distances, obstacles.f_max)
        gap = torch.minimum(distances.abs(), (distances - d_c).abs())
        return torch.where(obstacles.tethered, gap, torch.full_like(gap, float("inf")))

    def obstacle_forces(self, problem, distances):
        return -self.term.force(distances, problem.obstacles.tethered)

    def record(self, problem, events: list) -> dict:
        tethered = problem.obstacles.tethered if problem.obstacles is not None else torch.zeros(0, dtype=torch.bool)
        return {"tethered": int(tethered.sum()),
                "ruptures": [e.data["obstacle"] for e in events if e.kind == "rupture"]}

    def scalars(self, record: dict) -> dict[str, float]:
        return {"tethers/count": record["tethered"]}
