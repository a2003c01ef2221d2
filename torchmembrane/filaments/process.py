"""The filament step as a process of the time loop: the splitting of paper section 5.2.

Each time step alternates the two halves: this process runs before the quasistatic solve
and moves the filaments on the membrane of the last solve (frozen for the whole step);
then the membrane is solved against the new barbed ends.  The obstacles the push and
tether terms see are the barbed ends, row for row (``Obstacles.ids`` = ``Filaments.ids``).

The ruptures of a solve (the tether effect untethers an obstacle whose force exceeds F_max,
after every solve) are taken over by :class:`FilamentRuptures`, an "after" process that marks
those filaments untethered, so that the filament buffers of every recorded step agree with
the obstacles.
"""
from __future__ import annotations

import torch

from ..process import Event, Process, StepContext
from .config import ActinConfig
from .state import UNTETHERED, Filaments, mean_azimuth
from .step import filament_step


class FilamentProcess(Process):
    """Polymerization, untethering, tethering, capping and branching of the filaments (filaments.step).

    Args:
        filaments: the filament buffers (owned by the process, checkpointed with it).
        config: the actin parameters.
        x_max: the period in x, nm.
        band: (centre, width) of the leading-edge band in s2 (nm), or None: the whole membrane.
        band_width: L (nm) in the branching rate (the band's width, or L2 without a band).
        steer_rear: set the rear term's direction from the mean azimuth (paper eq. 9) every step.
    """

    name = "filaments"
    phase = "before"
    order = 40  # after the re-parametrization (10) and the predictors (20, 25)

    def __init__(self, filaments: Filaments, config: ActinConfig, x_max: float, band: tuple[float, float] | None,
                 band_width: float, steer_rear: bool = True):
        super().__init__()
        self.filaments = filaments
        self.config = config
        self.x_max = float(x_max)
        self.band = band
        self.band_width = float(band_width)
        self.steer_rear = steer_rear

    def in_band(self, s2: torch.Tensor) -> torch.Tensor:
        """(F,) whether parameter values s2 (F,) lie in the band."""
        if self.band is None:
            return torch.ones_like(s2, dtype=torch.bool)
        centre, width = self.band
        return (s2 - centre).abs() <= width / 2

    def sync_obstacles(self, problem) -> None:
        """The obstacles become the barbed ends (positions, tethered mask, ids)."""
        f = self.filaments
        problem.obstacles.replace(f.ends, f.tethered, ids=f.ids)

    def direction(self) -> torch.Tensor:
        """d = (0, cos w, sin w) (3,), w the mean azimuth of the uncapped filaments."""
        omega = mean_azimuth(self.filaments.directions, self.filaments.uncapped)
        return torch.stack([torch.zeros_like(omega), torch.cos(omega), torch.sin(omega)])

    def step(self, ctx: StepContext) -> list[Event]:
        problem, f = ctx.problem, self.filaments
        problem.freeze()  # the contact points on the membrane of the last solve
        with torch.no_grad():
            distances, normals = problem.contact_distances()
            forces = problem.net_obstacle_forces()
        counts = filament_step(f, forces=forces, normals=normals, distances=distances,
                               in_band=self.in_band(problem.contact.params[:, 1]), dt=ctx.dt, t=ctx.t,
                               config=self.config, x_max=self.x_max, generator=ctx.generator,
                               band_width=self.band_width)
        f.wrap(self.x_max)
        self.sync_obstacles(problem)
        rear = problem.energy.terms["rear"] if "rear" in problem.energy.terms else None
        if self.steer_rear and rear is not None:
            rear.set_direction(self.direction())
        return list(counts.events)

    def state(self) -> dict[str, torch.Tensor]:
        return self.filaments.state()

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        self.filaments.load_state(state)

    def extra_repr(self) -> str:
        return f"{self.filaments.extra_repr()}, band={self.band}"


class FilamentRuptures(Process):
    """After each solve: a filament whose obstacle lost its tether (the tether effect's rupture) is untethered.

    It reports no events (the rupture process already did), so it never asks for another solve.
    """

    name = "filament_ruptures"
    phase = "after"
    order = 90  # after the tether's rupture

    def __init__(self, filaments: Filaments):
        super().__init__()
        self.filaments = filaments

    def step(self, ctx: StepContext) -> list[Event]:
        f = self.filaments
        broken = f.tethered & ~ctx.problem.obstacles.tethered.to(f.status.device)
        f.status[broken] = UNTETHERED
        return []

    def state(self) -> dict[str, torch.Tensor]:
        return {}  # the buffers belong to the FilamentProcess

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        pass
