"""Obstacle terms: pushing barbed ends (section 3.1, Penalty 1) and breakable tethers (eq. 2).

Both read the signed distances d_i (nm, > 0 inside the cell) of EnergyInputs.distances,
computed by :meth:`Membrane.signed_distance`; the energies are in pN nm.

Tether law.  The paper's ``min(mu_tether d^2, F_max^2)`` adds pN nm to pN^2, and its
rupture rule F_i = mu_tether d > F_max (section 5.2) is the force of a spring with
energy mu_tether d^2 / 2.  We use that spring, capped where its force reaches F_max:

    E(d) = k/2 min(d_+, d_c)^2,   d_c = F_max / k,   k = mu_tether (pN/nm), F_max (pN).

The energy is continuous (k d_c^2 / 2 = F_max^2 / (2k) at and beyond d_c), the force
-dE/dd grows as k d up to F_max at d_c and drops to zero beyond (the tether is broken).
Only d > 0 stretches a tether (the paper's d_+): it pulls the membrane towards an
obstacle inside the cell; an obstacle outside (d < 0) is the job of :class:`Push`.
"""
from __future__ import annotations

import torch
from torch import nn

from .. import _checks
from .base import EnergyInputs, required


def push_penalty(distances: torch.Tensor, mu_push: float) -> torch.Tensor:
    """mu_push (d_-)^2 per obstacle (M,), pN nm for mu_push in pN/nm; zero inside the cell."""
    return mu_push * torch.clamp(distances, max=0.0) ** 2


def tether_energy(distances: torch.Tensor, mu_tether: float, f_max: float | torch.Tensor) -> torch.Tensor:
    """The capped spring k/2 min(d_+, F_max/k)^2 per obstacle (M,), pN nm; f_max a number or (M,)."""
    cap = torch.as_tensor(f_max / mu_tether, dtype=distances.dtype, device=distances.device)
    stretch = torch.minimum(torch.clamp(distances, min=0.0), cap)
    return 0.5 * mu_tether * stretch**2


def tether_force(distances: torch.Tensor, mu_tether: float) -> torch.Tensor:
    """Spring tension k d_+ per obstacle (M,) in pN; a tether with tension > F_max breaks."""
    return mu_tether * torch.clamp(distances, min=0.0)


def _distances(inputs: EnergyInputs, term: str) -> torch.Tensor:
    d = required(inputs, "distances", term)
    if not isinstance(d, torch.Tensor) or d.dim() != 1:
        raise ValueError(f"{term}: EnergyInputs.distances must be an (M,) tensor, got {getattr(d, 'shape', type(d))}")
    return d


def _tether_mask(tethered, distances: torch.Tensor) -> torch.Tensor:
    if not isinstance(tethered, torch.Tensor) or tethered.dtype != torch.bool:
        raise TypeError(f"tethered must be a bool tensor, got {getattr(tethered, 'dtype', type(tethered).__name__)}")
    if tethered.shape != distances.shape:
        raise ValueError(
            f"tethered must have one entry per obstacle, shape {tuple(distances.shape)}, got {tuple(tethered.shape)}"
        )
    return tethered


class Push(nn.Module):
    """P_push = mu_push sum_i (d_i)_-^2 over all obstacles: barbed ends outside the cell cost.

    Args:
        mu_push: penalty weight in pN/nm (Table 2: 1).
    """

    requires = frozenset({"distances"})

    def __init__(self, mu_push: float):
        super().__init__()
        self.mu_push = _checks.positive("mu_push", mu_push)

    def forward(self, inputs: EnergyInputs) -> torch.Tensor:
        return push_penalty(_distances(inputs, "Push"), self.mu_push).sum()

    def extra_repr(self) -> str:
        return f"mu_push={self.mu_push}"


class Tether(nn.Module):
    """E_tether = sum over tethered i of k/2 min((d_i)_+, d_c)^2 (see the module docstring).

    Args:
        mu_tether: spring constant k in pN/nm.
        f_max: force in pN at which a tether breaks; d_c = f_max / mu_tether.
        limits: optional (M,) per-obstacle F_max in pN, overriding ``f_max`` (a buffer).
    """

    requires = frozenset({"distances", "tethered"})

    def __init__(self, mu_tether: float, f_max: float, limits: torch.Tensor | None = None):
        super().__init__()
        self.mu_tether = _checks.positive("mu_tether", mu_tether)
        self.f_max = _checks.positive("f_max", f_max)
        if limits is not None:
            limits = torch.as_tensor(limits, dtype=torch.float64)
            if limits.dim() != 1 or not bool(torch.isfinite(limits).all()) or not bool((limits > 0).all()):
                raise ValueError("limits must be an (M,) tensor of positive finite forces in pN")
        self.register_buffer("limits", torch.zeros(0, dtype=torch.float64) if limits is None else limits.clone())

    @property
    def breaking_distance(self) -> float:
        """d_c = F_max / k in nm for the scene-wide F_max, where the spring force reaches it."""
        return self.f_max / self.mu_tether

    def f_max_of(self, distances: torch.Tensor, limits: torch.Tensor | None = None) -> torch.Tensor:
        """F_max (M,) in pN of each obstacle.

        ``limits`` (M,), e.g. ``Obstacles.f_max``, gives per-obstacle values, NaN where the
        scene-wide ``f_max`` holds; without it the ``limits`` buffer, else ``f_max``.
        """
        if limits is not None:
            if limits.shape != distances.shape:
                raise ValueError(f"Tether got limits for {limits.numel()} obstacles but {distances.numel()} distances")
            limits = limits.to(distances)
            return torch.where(torch.isnan(limits), self.f_max + torch.zeros_like(distances), limits)
        if self.limits.numel():
            if self.limits.shape != distances.shape:
                raise ValueError(f"Tether has limits for {self.limits.numel()} obstacles but got {distances.numel()}")
            return self.limits.to(distances)
        return self.f_max + torch.zeros_like(distances)  # f_max may be a tensor (torchmembrane.implicit)

    def breaking_distances(self, distances: torch.Tensor, limits: torch.Tensor | None = None) -> torch.Tensor:
        """d_c (M,) in nm of each obstacle (``limits`` as in :meth:`f_max_of`)."""
        return self.f_max_of(distances, limits) / self.mu_tether

    def forward(self, inputs: EnergyInputs) -> torch.Tensor:
        d = _distances(inputs, "Tether")
        mask = _tether_mask(required(inputs, "tethered", "Tether"), d)
        limits = getattr(inputs.obstacles, "f_max", None) if isinstance(inputs, EnergyInputs) else None
        energy = tether_energy(d, self.mu_tether, self.f_max_of(d, limits))
        return torch.where(mask, energy, torch.zeros_like(energy)).sum()

    def force(self, distances: torch.Tensor, tethered: torch.Tensor) -> torch.Tensor:
        """Tension k d_+ (M,) in pN of each tether (zero for untethered obstacles), uncapped."""
        mask = _tether_mask(tethered, distances)
        force = tether_force(distances, self.mu_tether)
        return torch.where(mask, force, torch.zeros_like(force))

    def ruptured(self, distances: torch.Tensor, tethered: torch.Tensor,
                 limits: torch.Tensor | None = None) -> torch.Tensor:
        """(M,) bool: tethered obstacles whose tension exceeds F_max (to untether)."""
        return self.force(distances, tethered) > self.f_max_of(distances, limits)

    def extra_repr(self) -> str:
        return f"mu_tether={self.mu_tether}, f_max={self.f_max}"
