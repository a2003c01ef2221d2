"""The filament step as a process of the time loop: the splitting of paper section 5.2.

Each time step alternates the two halves: this process runs before the quasistatic solve
and moves the filaments on the membrane of the last solve (frozen for the whole step);
then the membrane is solved against the new barbed ends.  The obstacles the push and
tether terms see are the barbed ends, row for row (``Obstacles.ids`` = ``Filaments.ids``).

The ruptures of a solve (the tether effect untethers an obstacle whose force exceeds F_max,
after every solve) are taken over by :class:`FilamentRuptures`, an "after" process that marks
those filaments untethered, so that the filament buffers of every recorded step agree with
the obstacles.

A filament whose barbed end falls behind the rear boundary (r . d below the lowest point of
the rear lines, d the rear term's direction) has left the simulated frontal piece: it is
capped, if it was not, and drops out of the obstacles for good (``inside``).  Its closest
point on the membrane would be on the rear edge, where the normal-plane distance is no
distance (docs/model.md); what happens behind the piece is not modelled.
"""
from __future__ import annotations

import math

import torch

from ..process import Event, Process, StepContext
from .config import ActinConfig
from .growth import ContactLaw
from .state import CAPPED, UNTETHERED, Filaments, mean_azimuth
from .step import filament_step


def contact_law(effects) -> ContactLaw:
    """The push and tether laws of an end (filaments.growth.ContactLaw) with the weights of a scene's [effects]."""
    active = effects.active
    mu_push = effects.push.mu_push if "push" in active else 0.0
    tether = effects.tether if "tether" in active else None
    return ContactLaw(mu_push, None if tether is None else tether.mu_tether,
                      math.inf if tether is None else tether.f_max)


class FilamentProcess(Process):
    """Polymerization, untethering, tethering, capping and branching of the filaments (filaments.step).

    Args:
        filaments: the filament buffers (owned by the process, checkpointed with it).
        config: the actin parameters.
        x_max: the period in x, nm.
        band: (centre, width) of the leading-edge band in s2 (nm), or None: the whole membrane.
        band_width: L (nm) in the branching rate (the band's width, or L2 without a band).
        steer_rear: set the rear term's direction from the mean azimuth (paper eq. 9) every step.
        steer_relaxation: tau (s) of the steered azimuth: omega_s += (1 - exp(-dt / tau)) (omega - omega_s)
            each step, from omega_s = omega at the first; 0: omega_s = omega (eq. 9 as written).
        leave_at_rear: filaments behind the rear boundary leave the piece (the module docstring).
        force_law: the ContactLaw of the implicit growth (:func:`contact_law`); None: explicit.
        growth_term: the coupled growth's term (filaments.growth), which then grows the ends in the solve.
    """

    name = "filaments"
    phase = "before"
    order = 40  # after the re-parametrization (10) and the predictors (20, 25)

    def __init__(self, filaments: Filaments, config: ActinConfig, x_max: float, band: tuple[float, float] | None,
                 band_width: float, steer_rear: bool = True, leave_at_rear: bool = True, force_law=None,
                 growth_term=None, steer_relaxation: float = 0.0):
        super().__init__()
        self.filaments = filaments
        self.config = config
        self.x_max = float(x_max)
        self.band = band
        self.band_width = float(band_width)
        self.steer_rear = steer_rear
        if not (steer_relaxation >= 0 and math.isfinite(steer_relaxation)):
            raise ValueError(f"steer_relaxation must be a finite number >= 0, got {steer_relaxation!r}")
        self.steer_relaxation = float(steer_relaxation)
        #: () the steered azimuth omega_s (rad) the rear's direction is set from; nan until the first step
        self.register_buffer("omega", torch.full((), math.nan, dtype=filaments.ends.dtype,
                                                 device=filaments.ends.device))
        self.leave_at_rear = leave_at_rear
        self.force_law = force_law
        self.growth_term = growth_term
        #: (F,) bool: the rows that are obstacles (False: the filament has left the piece at its rear)
        self.register_buffer("inside", torch.ones(len(filaments), dtype=torch.bool, device=filaments.ends.device))

    def in_band(self, s2: torch.Tensor) -> torch.Tensor:
        """(F,) whether parameter values s2 (F,) lie in the band."""
        if self.band is None:
            return torch.ones_like(s2, dtype=torch.bool)
        centre, width = self.band
        return (s2 - centre).abs() <= width / 2

    def rows(self) -> torch.Tensor:
        """(M,) int64 the filament rows that are the obstacles, in order."""
        return torch.nonzero(self.inside).flatten()

    def sync_obstacles(self, problem) -> None:
        """The obstacles become the barbed ends inside the piece (positions, tethered mask, ids)."""
        f, rows = self.filaments, self.rows()
        problem.obstacles.replace(f.ends[rows], f.tethered[rows], ids=f.ids[rows])

    def contact(self, problem) -> tuple[torch.Tensor, ...]:
        """Per filament (F,): force, normal (F, 3), distance, in-band, from the contacts of the obstacle rows.

        A filament that has left the piece is capped: it reads no force and lies far from the membrane.
        """
        f, rows = self.filaments, self.rows()
        problem.freeze()  # the contact points on the membrane of the last solve
        with torch.no_grad():
            distances, normals = problem.contact_distances()
            forces = problem.net_obstacle_forces()
        far = torch.finfo(f.ends.dtype).max
        full_forces = f.ends.new_zeros(len(f)).index_copy_(0, rows, forces)
        full_normals = f.directions.clone().index_copy_(0, rows, normals)
        full_distances = f.ends.new_full((len(f),), far).index_copy_(0, rows, distances)
        in_band = torch.zeros(len(f), dtype=torch.bool, device=f.ends.device)
        in_band[rows] = self.in_band(problem.contact.params[:, 1])
        return full_forces, full_normals, full_distances, in_band

    def leave(self, problem) -> Event | None:
        """Filaments behind the rear boundary leave the piece: capped, no longer obstacles; their Event."""
        terms = problem.energy.terms
        if not (self.leave_at_rear and "rear" in terms):
            return None
        f = self.filaments
        with torch.no_grad():
            direction = terms["rear"].direction.to(f.ends)
            lowest = (problem.membrane.boundary(problem.points_per_cell).points @ direction).min()
            behind = self.inside & (f.ends @ direction < lowest)  # (F,)
        if not bool(behind.any()):
            return None
        capped = behind & f.uncapped
        f.status[capped] = CAPPED
        self.inside &= ~behind
        return Event("leave", {"count": int(behind.sum()), "capped": int(capped.sum())})

    def steered_direction(self, dt: float) -> torch.Tensor:
        """d = (0, cos w_s, sin w_s) (3,), w_s the mean azimuth relaxed over ``steer_relaxation`` (its step).

        The mean over the piece's N ends fluctuates by about its spread / sqrt(N) from step to step:
        0.2-0.3 degrees with 70-100 ends.  A rigid turn of the piece by that much about its front moves
        the band's edges 90 nm away by 0.4 nm against ends held by tethers that break at 2 nm; a cell's
        edge, some 10 um with thousands of ends, has a mean that fluctuates sqrt(20) times less.  The
        relaxation averages over tau / dt steps (docs/model.md).
        """
        omega = mean_azimuth(self.filaments.directions, self.filaments.uncapped).to(self.omega)
        if self.steer_relaxation == 0 or not bool(torch.isfinite(self.omega)):
            self.omega.copy_(omega)
        else:
            self.omega.add_((1 - math.exp(-dt / self.steer_relaxation)) * (omega - self.omega))
        return torch.stack([torch.zeros_like(self.omega), torch.cos(self.omega), torch.sin(self.omega)])

    def step(self, ctx: StepContext) -> list[Event]:
        problem, f = ctx.problem, self.filaments
        forces, normals, distances, in_band = self.contact(problem)
        counts = filament_step(f, forces=forces, normals=normals, distances=distances, in_band=in_band,
                               dt=ctx.dt, t=ctx.t, config=self.config, x_max=self.x_max,
                               generator=ctx.generator, band_width=self.band_width, force_law=self.force_law,
                               polymerize=self.growth_term is None)
        f.wrap(self.x_max)
        born = len(f) - self.inside.shape[0]  # daughters are born at their mothers' ends, inside
        self.inside = torch.cat([self.inside, self.inside.new_ones(born)])
        events = list(counts.events)
        left = self.leave(problem)
        if left is not None:
            events.append(left)
        self.sync_obstacles(problem)
        if self.growth_term is not None:  # the ends grow in the solve, along n . f of this step's contacts
            problem.freeze()
            _, normals = problem.contact_distances()
            rows = self.rows()
            self.growth_term.set_step(f.ends[rows], f.directions[rows], f.uncapped[rows],
                                      (normals * f.directions[rows]).sum(-1), ctx.dt)
        rear = problem.energy.terms["rear"] if "rear" in problem.energy.terms else None
        if self.steer_rear and rear is not None:
            rear.set_direction(self.steered_direction(ctx.dt))
        return events

    def state(self) -> dict[str, torch.Tensor]:
        return {**self.filaments.state(), "inside": self.inside.detach().cpu().clone(),
                "omega": self.omega.detach().cpu().clone()}

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        omega = state.get("omega")  # a checkpoint from before the relaxation: start it afresh
        self.omega.fill_(math.nan if omega is None else float(omega))
        self.filaments.load_state(state)
        inside = state.get("inside")  # a checkpoint from before the rule: every row an obstacle
        self.inside = (torch.ones(len(self.filaments), dtype=torch.bool) if inside is None
                       else torch.as_tensor(inside, dtype=torch.bool)).to(self.filaments.ends.device)

    def extra_repr(self) -> str:
        return f"{self.filaments.extra_repr()}, band={self.band}"


class FilamentRuptures(Process):
    """After each solve: a filament whose obstacle lost its tether (the tether effect's rupture) is untethered.

    It reports no events (the rupture process already did), so it never asks for another solve.
    """

    name = "filament_ruptures"
    phase = "after"
    order = 90  # after the tether's rupture

    def __init__(self, process: FilamentProcess):
        super().__init__()
        self.process = process

    def step(self, ctx: StepContext) -> list[Event]:
        f, rows = self.process.filaments, self.process.rows()
        broken = f.tethered[rows] & ~ctx.problem.obstacles.tethered.to(f.status.device)
        f.status[rows[broken]] = UNTETHERED
        return []

    def state(self) -> dict[str, torch.Tensor]:
        return {}  # the buffers belong to the FilamentProcess

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        pass
