"""The stochastic filament step (paper section 5.2), vectorized over filaments, in place.

Shape legend: F filaments (it grows within the step), K branching events of a sub-step.

The membrane gives, per filament and frozen for the whole step, the signed normal force
F_i (pN, > 0: the end pushes the membrane, < 0: a tether pulls it), the outward normal n
at the end's contact point, the signed distance d (nm, > 0 inside the cell) and whether
the contact point lies in the IRSp53 band.  The step of length dt is cut into
n = ceil(max rate x dt / substep_limit) sub-steps of length h; each sub-step, in order:

  (a) polymerization: every uncapped end moves by k_p l h f_i (explicit Euler at the frozen
      force), or, given a force law F(d), by the g that solves g = h l k_p(F(d - g n . f))
      (backward Euler in the end's own force, the membrane frozen);
  (b) untethering: a tethered end with -F_i > F_max, or outside the band, becomes untethered;
  (c, d) tethering and capping, drawn together as competing events of an untethered end:
      it tethers at k_tether if in the band with |d| <= capture_distance, and is capped at
      p_cap; P(tether) = k_t / (k_t + p_cap) (1 - exp(-(k_t + p_cap) h)), P(cap) likewise;
  (e) branching of the untethered ends: Poisson(k_br,i h) events each, a daughter per event
      at the mother's barbed end, born at the end of the sub-step;
  (f) periodic wrap in x.

A filament changes its status at most once per sub-step.  Within the step the distance
follows the end, d <- d - (grown . n) (exact for the frozen tangent plane of the grid
distance), a tether broken in the step stops pulling (F_i <- max(F_i, 0)), and a daughter
takes her mother's contact (force, normal, distance, band).  Every draw comes from the
generator, so the same generator state repeats the step bitwise.
"""
from __future__ import annotations

import dataclasses

import torch

from .. import _checks
from ..process import Event
from .config import ActinConfig
from .growth import optimal_growth
from .rates import (branch_directions, branching_rate, event_probability, polymerization_rate, substeps_needed,
                    tethered_density)
from .state import CAPPED, TETHERED, UNTETHERED, Filaments

FEW = 8  # events list the ids of the filaments concerned up to this many


@dataclasses.dataclass(frozen=True)
class StepCounts:
    """What one :func:`filament_step` did.

    Attributes:
        substeps: n, the number of sub-steps the step was cut into.
        polymerized: total length added to the filaments, nm.
        tethered, untethered_force, untethered_band, capped, branched: counts of each event
            (branched: daughters born).
        events: the same as :class:`~torchmembrane.process.Event` s, one per kind that happened,
            with ``count`` and, for at most FEW filaments, their ``ids`` (branch: daughters' ids
            and ``parents``).
    """

    substeps: int
    polymerized: float
    tethered: int
    untethered_force: int
    untethered_band: int
    capped: int
    branched: int
    events: list[Event] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class _Contact:
    """The membrane's view of each end, frozen for the step; rows follow the filaments."""

    force: torch.Tensor  # (F,) pN
    normal: torch.Tensor  # (F, 3)
    distance: torch.Tensor  # (F,) nm, moved with the end
    in_band: torch.Tensor  # (F,) bool

    def extend(self, mothers: torch.Tensor) -> None:
        """Daughters (K,) of ``mothers`` take their mothers' rows (a daughter is not tethered: F >= 0)."""
        self.force = torch.cat([self.force, self.force[mothers].clamp_min(0)])
        self.normal = torch.cat([self.normal, self.normal[mothers]])
        self.distance = torch.cat([self.distance, self.distance[mothers]])
        self.in_band = torch.cat([self.in_band, self.in_band[mothers]])


class _Tally:
    """Ids of the filaments of each event kind and the grown length, summed over the sub-steps."""

    KINDS = ("tethered", "untethered_force", "untethered_band", "capped", "branched", "parents")

    def __init__(self, like: torch.Tensor):
        self.ids = {kind: [] for kind in self.KINDS}
        self.polymerized = like.new_zeros(())

    def add(self, kind: str, ids: torch.Tensor) -> None:
        self.ids[kind].append(ids)

    def counts(self, substeps: int) -> StepCounts:
        ids = {kind: torch.cat(parts).tolist() if parts else [] for kind, parts in self.ids.items()}
        n = {kind: len(ids[kind]) for kind in self.KINDS}
        events = []

        def event(kind: str, data: dict, listed: dict) -> None:
            if data["count"]:
                events.append(Event(kind, {**data, **(listed if data["count"] <= FEW else {})}))

        event("tether", {"count": n["tethered"]}, {"ids": ids["tethered"]})
        event("untether", {"count": n["untethered_force"] + n["untethered_band"], "force": n["untethered_force"],
                           "band": n["untethered_band"]}, {"ids": ids["untethered_force"] + ids["untethered_band"]})
        event("cap", {"count": n["capped"]}, {"ids": ids["capped"]})
        event("branch", {"count": n["branched"]}, {"ids": ids["branched"], "parents": ids["parents"]})
        return StepCounts(substeps, float(self.polymerized), n["tethered"], n["untethered_force"],
                          n["untethered_band"], n["capped"], n["branched"], events)


def _inputs(filaments: Filaments, forces, normals, distances, in_band) -> _Contact:
    """The per-filament inputs, checked, as working copies on the filaments' dtype and device."""
    f, like = len(filaments), filaments.ends
    values = {}
    for name, value, shape in (("forces", forces, (f,)), ("normals", normals, (f, 3)), ("distances", distances, (f,))):
        value = value.detach() if isinstance(value, torch.Tensor) else torch.as_tensor(value, dtype=like.dtype)
        if value.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, one per filament, got {tuple(value.shape)}")
        values[name] = _checks.finite_tensor(name, value.to(like, copy=True))
    band = torch.as_tensor(in_band).detach()
    if band.dtype != torch.bool:
        raise TypeError(f"in_band must be a bool mask, got dtype {band.dtype}")
    if band.shape != (f,):
        raise ValueError(f"in_band must have shape ({f},), one per filament, got {tuple(band.shape)}")
    return _Contact(values["forces"], values["normals"], values["distances"], band.to(like.device, copy=True))


def _polymerize(fil: Filaments, contact: _Contact, h: float, config: ActinConfig, force_law=None) -> torch.Tensor:
    """(a) Growth of the uncapped ends along f_i; returns the lengths (F,) grown, nm.

    Explicit (no ``force_law``): F_i += k_p(F_i) l h f_i at the step's frozen force.  Implicit
    (``force_law``, a growth.ContactLaw): the length solves g = h l k_p(F(d - g n . f)), the end's own
    force after the growth: growth.optimal_growth, whose stationarity is that equation.
    """
    l = config.monomer_length
    cosine = (contact.normal * fil.directions).sum(-1)  # (F,) n . f_i; delta_i = l (n . f_i)
    if force_law is None:
        k_p = polymerization_rate(contact.force, l * cosine, config.k_p_max, config.gamma, config.f_stall,
                                  config.kT)
        length = k_p * (l * h)
    else:
        length, _ = optimal_growth(force_law, contact.distance, fil.tethered, cosine, h, config)
    length = torch.where(fil.uncapped, length, 0.0)  # (F,)
    grown = length[:, None] * fil.directions  # (F, 3)
    fil.ends += grown
    contact.distance -= (grown * contact.normal).sum(-1)  # d = (r0 - F) . n0 is linear in F
    return length


def _untether(fil: Filaments, contact: _Contact, config: ActinConfig, tally: _Tally) -> torch.Tensor:
    """(b) Tethers break under a pull above F_max or outside the band; returns the mask (F,) of those."""
    tethered = fil.tethered
    by_force = tethered & (-contact.force > config.f_max)
    by_band = tethered & ~by_force & ~contact.in_band
    lost = by_force | by_band
    fil.status.masked_fill_(lost, UNTETHERED)
    contact.force = torch.where(lost, contact.force.clamp_min(0), contact.force)  # a broken tether stops pulling
    tally.add("untethered_force", fil.ids[by_force])
    tally.add("untethered_band", fil.ids[by_band])
    return lost


def _tether_or_cap(fil: Filaments, contact: _Contact, changed: torch.Tensor, h: float, config: ActinConfig,
                   generator: torch.Generator, tally: _Tally) -> None:
    """(c, d) Untethered ends tether (k_t) or are capped (p_cap), as competing events, exact for h.

        P(any) = 1 - exp(-(k_t + p_cap) h),  P(tether) = P(any) k_t / (k_t + p_cap),
        P(cap) = P(any) p_cap / (k_t + p_cap),  one uniform u: tether if u < P(tether),
        capped if P(tether) <= u < P(any).
    """
    ends = fil.ends
    free = fil.untethered & ~changed  # (F,)
    near = contact.in_band & (contact.distance.abs() <= config.capture_distance)
    k_t = (free & near).to(ends.dtype) * config.k_tether  # (F,) s^-1
    k_c = free.to(ends.dtype) * config.p_cap  # (F,) s^-1
    total = k_t + k_c
    p_any = event_probability(total, h)
    p_tether = p_any * (k_t / total.clamp_min(torch.finfo(total.dtype).tiny))
    u = torch.rand(ends.shape[0], generator=generator, device=ends.device, dtype=ends.dtype)
    tether = u < p_tether
    cap = ~tether & (u < p_any)
    fil.status.masked_fill_(tether, TETHERED)
    fil.status.masked_fill_(cap, CAPPED)
    tally.add("tethered", fil.ids[tether])
    tally.add("capped", fil.ids[cap])


def _branch(fil: Filaments, contact: _Contact, h: float, t_born: float, config: ActinConfig, x_max: float,
            band_width: float, generator: torch.Generator, tally: _Tally) -> None:
    """(e) Untethered ends branch: Poisson(k_br,i h) daughters each, appended as rows."""
    window = config.density_window or band_width
    rho = tethered_density(fil.ends, fil.tethered, x_max, window)  # (F,)
    may = fil.untethered  # (F,) tethered and capped filaments do not branch
    if config.branch_distance is not None:  # nor, then, ends far from the membrane
        may = may & (contact.distance.abs() <= config.branch_distance)
    k_br = torch.where(may, branching_rate(rho, config.k_br_max, band_width, config.n_ref), 0.0)
    events = torch.poisson(k_br * h, generator=generator).long()  # (F,)
    mothers = torch.repeat_interleave(torch.arange(len(fil), device=events.device), events)  # (K,)
    if mothers.numel() == 0:
        return
    directions = branch_directions(fil.directions[mothers], config.branch_angle_rad, generator,
                                   plane_normal=config.branch_plane, spread=config.branch_spread_rad)
    first = len(fil)
    fil.append(fil.ends[mothers], directions, UNTETHERED, parents=fil.ids[mothers], birth=t_born)
    contact.extend(mothers)
    tally.add("branched", fil.ids[first:])
    tally.add("parents", fil.parents[first:])


def _substep(fil: Filaments, contact: _Contact, h: float, t_end: float, config: ActinConfig, x_max: float,
             band_width: float, generator: torch.Generator, tally: _Tally, force_law=None,
             polymerize: bool = True) -> None:
    """One sub-step of length h ending at t_end, (a) to (f) of the module docstring."""
    if polymerize:
        tally.polymerized += _polymerize(fil, contact, h, config, force_law).sum()
    changed = _untether(fil, contact, config, tally)
    _tether_or_cap(fil, contact, changed, h, config, generator, tally)
    _branch(fil, contact, h, t_end, config, x_max, band_width, generator, tally)
    fil.wrap(x_max)


@torch.no_grad()
def filament_step(filaments: Filaments, *, forces: torch.Tensor, normals: torch.Tensor, distances: torch.Tensor,
                  in_band: torch.Tensor, dt: float, t: float, config: ActinConfig, x_max: float,
                  generator: torch.Generator, band_width: float, force_law=None,
                  polymerize: bool = True) -> StepCounts:
    """Advance the filaments from t to t + dt in place (module docstring: the order, the rules).

    Args:
        filaments: the F filaments; rows are appended for daughters.
        forces: (F,) signed normal force between end and membrane, pN (> 0 push, < 0 tether pull).
        normals: (F, 3) the membrane's outward unit normal at each end's contact point.
        distances: (F,) signed distance d of each end to the membrane, nm (> 0 inside the cell).
        in_band: (F,) bool, whether the contact point lies in the IRSp53 band.
        dt: step length, s (>= 0); t: time at its start, s.
        config: the rates and rules.
        x_max: period in x, nm.
        generator: the run's torch.Generator, on the filaments' device.
        band_width: L, nm (the branching rate's L and the default density window).
        force_law: the push and tether laws of an end (growth.ContactLaw); given, the growth is
            implicit in the end's own force (:func:`_polymerize`), else explicit.
        polymerize: False skips (a): the growth is the membrane solve's (filaments.growth).
    Returns:
        the counts of the step and its events.
    """
    dt = _checks.positive("dt", dt, allow_zero=True)
    t = _checks.finite_real("t", t)
    x_max = _checks.positive("x_max", x_max)
    band_width = _checks.positive("band_width", band_width)
    contact = _inputs(filaments, forces, normals, distances, in_band)
    n = substeps_needed(config.max_event_rate, dt, config.substep_limit)
    h = dt / n
    tally = _Tally(filaments.ends)
    for j in range(n):
        _substep(filaments, contact, h, t + dt * (j + 1) / n, config, x_max, band_width, generator, tally,
                 force_law, polymerize)
    return tally.counts(n)
