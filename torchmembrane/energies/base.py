"""Integration of densities, the inputs energy terms read, and the named sum of terms."""
from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import nn

from ..geometry.surface import Geometry


def integrate(density: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """int f d sigma ~ sum_i f_i w_i for a density (N,) and quadrature weights (N,)."""
    if density.shape != weights.shape:
        raise ValueError(f"density has shape {tuple(density.shape)} but weights {tuple(weights.shape)}")
    return (density * weights).sum()


@dataclasses.dataclass(frozen=True)
class EnergyInputs:
    """Everything an energy term may read for one evaluation of the total energy.

    Only ``geometry`` is always present; the other fields are filled by whoever builds
    the energy (a scene) only when a term lists them in its ``requires``, so nothing a
    scene does not call for is computed.

    Attributes:
        geometry: Geometry at the quadrature points (differentiable).
        boundary: LineSamples of the rear boundary (differentiable), for ``"boundary"``.
        distances: (M,) signed obstacle distances (> 0 inside the cell), for ``"distances"``.
        tethered: (M,) bool mask of tethered obstacles, with ``distances``.
        frozen_geometry: Geometry of the frozen shape M* (no gradient), for ``"frozen_geometry"``.
        frozen_boundary: LineSamples of the rear boundary of M* (no gradient), for ``"frozen_boundary"``.
        obstacles: the Obstacles (per-obstacle data such as ``f_max``), with ``distances``.
        extra: further named inputs of terms added later (for example a leading-edge line).
        frozen_grad: keep the gradient of ``frozen_geometry`` and ``frozen_boundary`` (default
            False: the frozen terms detach them); the implicit differentiation of the fixed point
            (torchmembrane.implicit) sets it to differentiate the frozen forces in M*.
    """

    geometry: Geometry
    boundary: Any = None
    distances: torch.Tensor | None = None
    tethered: torch.Tensor | None = None
    frozen_geometry: Geometry | None = None
    frozen_boundary: Any = None
    obstacles: Any = None
    extra: dict = dataclasses.field(default_factory=dict)
    frozen_grad: bool = False


def geometry_of(inputs: Geometry | EnergyInputs) -> Geometry:
    """The Geometry of a term's argument: a Geometry itself or EnergyInputs.geometry."""
    if isinstance(inputs, Geometry):
        return inputs
    if isinstance(inputs, EnergyInputs):
        return inputs.geometry
    raise TypeError(f"energy terms take a Geometry or EnergyInputs, got {type(inputs).__name__}")


def required(inputs: Geometry | EnergyInputs, field: str, term: str):
    """The named field of EnergyInputs, or a clear error saying which term needs it."""
    value = getattr(inputs, field, None) if isinstance(inputs, EnergyInputs) else None
    if value is None:
        raise ValueError(f"{term} needs EnergyInputs.{field}; build the inputs with it")
    return value


class EnergySum(nn.Module):
    """A named sum of energy terms.

    ``EnergySum(bending=Bending(82.0), area=AreaGlobal(1e-3, A0))(geo)`` returns the
    total and a dict of the individual values (for logging and diagnostics), in the
    order given.  Every term is called with the same argument (a Geometry or
    EnergyInputs); ``requires`` is the union of what the terms need.
    """

    def __init__(self, **terms: nn.Module):
        super().__init__()
        if not terms:
            raise ValueError("EnergySum needs at least one term")
        for name, term in terms.items():
            if not isinstance(term, nn.Module):
                raise TypeError(f"term {name!r} must be an nn.Module, got {type(term).__name__}")
        self.terms = nn.ModuleDict(terms)

    @property
    def requires(self) -> frozenset:
        return frozenset().union(*(getattr(t, "requires", frozenset()) for t in self.terms.values()))

    def forward(self, inputs: Geometry | EnergyInputs) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        parts = {name: term(inputs) for name, term in self.terms.items()}
        total = torch.stack(list(parts.values())).sum()
        return total, parts
