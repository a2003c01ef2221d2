"""The initial filament set on a membrane (see filaments.scene for the rule)."""
from __future__ import annotations

import torch

from .state import UNTETHERED, Filaments


def hemisphere_directions(normals: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """(K, 3) unit vectors uniform on the half sphere f . n > 0 of each normal (K, 3)."""
    v = torch.randn(normals.shape, generator=generator, dtype=normals.dtype, device=normals.device)
    v = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    flip = (v * normals).sum(-1, keepdim=True) < 0
    return torch.where(flip, -v, v)


def planar_directions(normals: torch.Tensor, generator: torch.Generator, plane_normal=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """(K, 3) unit vectors in the plane normal to ``plane_normal``, of uniform angle, on the side f . n >= 0."""
    p = torch.as_tensor(plane_normal, dtype=normals.dtype, device=normals.device)
    p = p / torch.linalg.vector_norm(p)
    helper = torch.tensor([1.0, 0.0, 0.0], dtype=normals.dtype, device=normals.device)
    if float(torch.linalg.vector_norm(torch.linalg.cross(p, helper))) < 1e-6:
        helper = torch.tensor([0.0, 1.0, 0.0], dtype=normals.dtype, device=normals.device)
    e1 = torch.linalg.cross(p, helper)
    e1 = e1 / torch.linalg.vector_norm(e1)
    e2 = torch.linalg.cross(p, e1)
    phi = 2 * torch.pi * torch.rand(normals.shape[0], generator=generator, dtype=normals.dtype, device=normals.device)
    v = torch.cos(phi)[:, None] * e1 + torch.sin(phi)[:, None] * e2  # (K, 3)
    flip = (v * normals).sum(-1, keepdim=True) < 0
    return torch.where(flip, -v, v)


def place_filaments(geometry, count: int, depth: float, generator: torch.Generator,
                    band: tuple[float, float] | None = None, plane=None) -> Filaments:
    """``count`` untethered filaments at random points of ``geometry`` (by area), ``depth`` nm inside.

    Args:
        geometry: the membrane's Geometry at its quadrature points (no gradients).
        count: the number of filaments, >= 1.
        depth: distance inside the cell (along -n), nm, >= 0.
        generator: the run's generator (the only source of randomness).
        band: (centre, width) in s2: only points with |s2 - centre| <= width/2; None: anywhere.
        plane: the normal (3,) of a plane the directions lie in (uniform angle in it, facing the
            membrane); None: uniform on the half sphere facing the membrane.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    weights = geometry.weights.detach().clone()
    if band is not None:
        centre, width = band
        weights = torch.where((geometry.params[:, 1] - centre).abs() <= width / 2, weights, torch.zeros_like(weights))
    if not bool((weights > 0).any()):
        raise ValueError("no quadrature point lies where the filaments are to be placed")
    pick = torch.multinomial(weights, count, replacement=True, generator=generator)  # (K,)
    normals = geometry.normals[pick]
    ends = geometry.points[pick] - depth * normals
    directions = hemisphere_directions(normals, generator) if plane is None else \
        planar_directions(normals, generator, plane)
    return Filaments(ends, directions, torch.full((count,), UNTETHERED),
                     dtype=geometry.points.dtype, device=geometry.points.device)
