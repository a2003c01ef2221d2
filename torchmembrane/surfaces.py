"""Reference surfaces with independently computed exact values (lengths in nm).

Each surface is a frozen record with the periodic parametrization ``fn(s1, s2)``
expected by :meth:`Membrane.fit`, its parameter lengths, and exact values of the
area and of the Willmore integral  int H^2 d sigma,  computed without the spline.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import torch


@dataclasses.dataclass(frozen=True)
class FlatSheet:
    """The plane r = (s1, s2, 0): H = K = 0, area L1 L2."""

    L1: float = 1000.0
    L2: float = 1000.0

    def fn(self, s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
        return torch.stack([s1, s2, torch.zeros_like(s1)], -1)

    @property
    def willmore(self) -> float:
        return 0.0

    @property
    def area(self) -> float:
        return self.L1 * self.L2


@dataclasses.dataclass(frozen=True)
class SinusoidalSheet:
    """r = (s1, s2, A sin(2 pi s1 / L1)).

    For the graph z = f(x): H = f'' / (2 (1 + f'^2)^(3/2)) and d sigma = sqrt(1 + f'^2) dx dy,
    so int H^2 d sigma = L2 int_0^L1 f''^2 / (4 (1 + f'^2)^(5/2)) dx (evaluated by adaptive quadrature).
    """

    L1: float = 1000.0
    L2: float = 1000.0
    amplitude: float = 100.0

    def fn(self, s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
        k = 2 * math.pi / self.L1
        return torch.stack([s1, s2, self.amplitude * torch.sin(k * s1)], -1)

    def _profile(self, x: float):
        k = 2 * math.pi / self.L1
        return self.amplitude * k * math.cos(k * x), -self.amplitude * k * k * math.sin(k * x)

    @functools.cached_property
    def willmore(self) -> float:
        def f(x):
            d1, d2 = self._profile(x)
            return d2**2 / (4 * (1 + d1**2) ** 2.5)

        from scipy.integrate import quad

        return self.L2 * quad(f, 0, self.L1, epsabs=0, epsrel=1e-13, limit=400)[0]

    @functools.cached_property
    def area(self) -> float:
        from scipy.integrate import quad

        return self.L2 * quad(lambda x: math.sqrt(1 + self._profile(x)[0] ** 2), 0, self.L1, epsabs=0, epsrel=1e-13, limit=400)[0]


@dataclasses.dataclass(frozen=True)
class Hairpin:
    """A lamellipodium-like hairpin r = (s1, y(s2), z(s2)), s2 the arc length.

    The profile runs in +y for ``flat`` nm, turns by pi towards -z with curvature
    kappa(t) = (2 pi / turn) sin^2(pi t / turn), t = s2 - flat in [0, turn] (``profile =
    "smooth"``, C^2 where it meets the flat parts) or kappa = pi / turn (``"circular"``, a
    half circle, C^1), and runs back in -y for ``flat`` nm.  The cell is inside the
    hairpin, so the outward normal r_1 x r_2 points away from it.  Exact:  int H^2 d sigma
    = L1 int kappa^2/4 dt = L1 3 pi^2 / (8 turn) (smooth), L1 pi^2 / (4 turn) (circular);
    area = L1 L2.
    """

    L1: float = 400.0
    flat: float = 150.0
    turn: float = 300.0
    profile: str = "smooth"

    def __post_init__(self):
        if self.profile not in ("smooth", "circular"):
            raise ValueError(f'profile must be "smooth" or "circular", got {self.profile!r}')

    @property
    def L2(self) -> float:
        return 2 * self.flat + self.turn

    def angle(self, t: torch.Tensor) -> torch.Tensor:
        """Tangent angle theta(t) = int_0^t kappa for t in [0, turn]."""
        x = t / self.turn
        if self.profile == "circular":
            return math.pi * x
        return math.pi * x - 0.5 * torch.sin(2 * math.pi * x)

    def curvature(self, s2: torch.Tensor) -> torch.Tensor:
        """Profile curvature kappa(s2) (1/nm); the surface's k2 equals it, k1 = 0."""
        t = torch.clamp(s2 - self.flat, 0.0, self.turn)
        if self.profile == "circular":
            inside = (s2 >= self.flat) & (s2 <= self.flat + self.turn)
            return torch.where(inside, torch.full_like(t, math.pi / self.turn), torch.zeros_like(t))
        return (2 * math.pi / self.turn) * torch.sin(math.pi * t / self.turn) ** 2

    def _turn_integrals(self, t: torch.Tensor, nodes: int = 48):
        """(int_0^t cos theta, int_0^t sin theta) by Gauss-Legendre (exact to rounding)."""
        x, w = np.polynomial.legendre.leggauss(nodes)
        x = torch.as_tensor(x, dtype=t.dtype)
        w = torch.as_tensor(w, dtype=t.dtype)
        tau = t[..., None] * (x + 1) / 2  # (..., nodes)
        theta = self.angle(tau)
        half = t[..., None] / 2
        return (half * w * torch.cos(theta)).sum(-1), (half * w * torch.sin(theta)).sum(-1)

    def fn(self, s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
        s1 = torch.as_tensor(s1, dtype=torch.float64)
        s2 = torch.as_tensor(s2, dtype=torch.float64)
        t = torch.clamp(s2 - self.flat, 0.0, self.turn)
        cy, sz = self._turn_integrals(t)
        tail = torch.clamp(s2 - self.flat - self.turn, min=0.0)
        y = torch.minimum(s2, torch.full_like(s2, self.flat)) + cy - tail
        z = -sz
        return torch.stack([s1, y, z], -1)

    @property
    def willmore(self) -> float:
        if self.profile == "circular":
            return self.L1 * math.pi**2 / (4 * self.turn)
        return self.L1 * 3 * math.pi**2 / (8 * self.turn)

    @property
    def area(self) -> float:
        return self.L1 * self.L2


@dataclasses.dataclass(frozen=True)
class CylinderPatch:
    """Part of a cylinder of radius R around the x axis: r = (s1, R cos(s2/R), R sin(s2/R)).

    The outward normal r_1 x r_2 points towards the axis (the cell lies outside the
    cylinder), so by the package's sign convention k1 = -1/R, k2 = 0, H = -1/(2R).
    Exact: int H^2 d sigma = L1 L2 / (4 R^2), area L1 L2.
    """

    L1: float = 400.0
    radius: float = 200.0
    L2: float = 600.0

    def fn(self, s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
        phi = s2 / self.radius
        return torch.stack([s1, self.radius * torch.cos(phi), self.radius * torch.sin(phi)], -1)

    @property
    def willmore(self) -> float:
        return self.L1 * self.L2 / (4 * self.radius**2)

    @property
    def area(self) -> float:
        return self.L1 * self.L2
