"""Helpers for testing energy terms (used by the test suite; public for users' own terms)."""
from __future__ import annotations

import math
from typing import Callable

import torch

from .membrane import Membrane


def perturbed_membrane(n1: int = 5, n2: int = 5, *, x_max: float = 100.0, L2: float = 100.0, amplitude: float = 5.0,
                       seed: int = 0, **kwargs) -> Membrane:
    """A small float64 membrane whose flat control points are moved by random amounts (nm)."""
    mem = Membrane(n1, n2, x_max, L2, **kwargs)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        noise = torch.randn(mem.control_points.shape, generator=gen, dtype=torch.float64)
        mem.control_points.add_(amplitude * noise.to(mem.control_points))
    return mem


class _Call(torch.nn.Module):
    def __init__(self, membrane: Membrane, energy):
        super().__init__()
        self.membrane = membrane
        self.energy = energy

    def forward(self):
        return self.energy(self.membrane)


def gradcheck_energy(membrane: Membrane, energy: Callable[[Membrane], torch.Tensor], **kwargs) -> bool:
    """torch.autograd.gradcheck of ``energy(membrane)`` with respect to the control points.

    ``energy`` receives the membrane with its parameter replaced by the gradcheck input,
    so it can build any inputs it needs (geometry, lines, distances).
    """
    x0 = membrane.control_points.detach().clone().requires_grad_(True)
    wrapper = _Call(membrane, energy)

    def fn(x):
        return torch.func.functional_call(wrapper, {"membrane.control_points": x}, ())

    kwargs.setdefault("eps", 1e-6)
    kwargs.setdefault("atol", 1e-6)
    kwargs.setdefault("rtol", 1e-4)
    return torch.autograd.gradcheck(fn, (x0,), **kwargs)


def autograd_nodes(tensor: torch.Tensor) -> set:
    """Every autograd node of ``tensor``'s graph (its grad_fn and all it reaches); empty for a leaf."""
    nodes, stack = set(), [tensor.grad_fn]
    while stack:
        node = stack.pop()
        if node is not None and node not in nodes:
            nodes.add(node)
            stack.extend(next_node for next_node, _ in node.next_functions)
    return nodes


def rotate_about_x(points: torch.Tensor, angle: float) -> torch.Tensor:
    """Rotate (..., 3) points about the x axis (keeps the x-periodic shift)."""
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=points.dtype, device=points.device)
    return points @ rot.T


def rigidly_moved(membrane: Membrane, angle: float, shift) -> Membrane:
    """A copy of ``membrane`` rotated about x by ``angle`` and translated by ``shift`` (3,)."""
    x = rotate_about_x(membrane.control_points.detach(), angle) + torch.as_tensor(shift, dtype=membrane.control_points.dtype)
    return membrane.like(x)


def pushed_minimal_data(n: int = 9) -> dict:
    """The minimal scene (experiments/scenes/minimal.toml, a source checkout) as a dict on an n x n grid, q = 2,
    the obstacle pushing from the start (z = 3 nm), a softer push (mu_push = 10 pN/nm) and a rear pull
    (mu_pull = 0.05 pN/nm): every kind of term the implicit gradient differentiates (tests, benchmarks)."""
    import tomllib
    from pathlib import Path

    data = tomllib.loads((Path(__file__).resolve().parents[1] / "experiments" / "scenes" / "minimal.toml").read_text())
    data["membrane"].update(n1=n, n2=n, q=2)
    data["obstacles"][0]["position"] = [200.0, 200.0, 3.0]
    data["effects"]["push"]["mu_push"] = 10.0
    data["effects"]["pull"] = {"mu_pull": 0.05}
    data.pop("output", None)
    return data
